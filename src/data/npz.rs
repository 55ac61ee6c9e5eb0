//! Import of the authors' per-task `.npz` datasets: keys `obs`, `action` (N x 1 x A),
//! `reward`, `cost`, `next_obs`, `terminal` (1 at every trajectory end).

use super::{data_error, DataError, Transitions};
use ndarray::{ArrayD, IxDyn};
use ndarray_npy::NpzReader;
use std::path::Path;

/// Reads one array as f64, whatever its float, integer or bool dtype.
fn read_any(
    npz: &mut NpzReader<std::fs::File>,
    path: &Path,
    key: &str,
) -> Result<ArrayD<f64>, DataError> {
    let names = npz
        .names()
        .map_err(|e| data_error(path, format!("not a readable npz archive: {e}")))?;
    if !names.iter().any(|n| n == key || n == &format!("{key}.npy")) {
        return Err(data_error(
            path,
            format!("missing key `{key}` (has {})", names.join(", ")),
        ));
    }
    macro_rules! try_as {
        ($t:ty) => {
            if let Ok(a) = npz.by_name::<ndarray::OwnedRepr<$t>, IxDyn>(key) {
                return Ok(a.mapv(|v| v as f64));
            }
        };
    }
    try_as!(f32);
    try_as!(f64);
    try_as!(i64);
    try_as!(i32);
    try_as!(u8);
    if let Ok(a) = npz.by_name::<ndarray::OwnedRepr<bool>, IxDyn>(key) {
        return Ok(a.mapv(|v| f64::from(u8::from(v))));
    }
    Err(data_error(
        path,
        format!("`{key}` has an unsupported dtype"),
    ))
}

/// Flattens `a` to rows of `cols` values after checking its shape is (n), (n, 1), (n, cols)
/// or (n, 1, cols) as `what` allows.
fn rows(
    path: &Path,
    key: &str,
    a: &ArrayD<f64>,
    n: usize,
    cols: usize,
) -> Result<Vec<f32>, DataError> {
    let shape = a.shape();
    let ok = match shape {
        [m] => *m == n && cols == 1,
        [m, c] => *m == n && *c == cols,
        [m, 1, c] => *m == n && *c == cols,
        _ => false,
    };
    if !ok {
        let expected = if cols == 1 {
            format!("({n})")
        } else {
            format!("({n}, {cols}) or ({n}, 1, {cols})")
        };
        return Err(data_error(
            path,
            format!("`{key}` has shape {shape:?}, expected {expected}"),
        ));
    }
    Ok(a.iter().map(|&v| v as f32).collect())
}

/// Reads an authors' npz file for an env with these dims. Trajectory ends come from
/// `terminal`; an end after exactly `max_episode_steps` steps is a timeout, any other a
/// failure (the npz files do not distinguish them).
pub fn import(
    path: &Path,
    obs_dim: usize,
    act_dim: usize,
    max_episode_steps: usize,
) -> Result<Transitions, DataError> {
    let file = std::fs::File::open(path).map_err(|e| data_error(path, e))?;
    let mut npz =
        NpzReader::new(file).map_err(|e| data_error(path, format!("not an npz archive: {e}")))?;
    let obs = read_any(&mut npz, path, "obs")?;
    let n = *obs
        .shape()
        .first()
        .ok_or_else(|| data_error(path, "`obs` is a scalar"))?;
    let observations = rows(path, "obs", &obs, n, obs_dim)?;
    let next_observations = rows(
        path,
        "next_obs",
        &read_any(&mut npz, path, "next_obs")?,
        n,
        obs_dim,
    )?;
    let actions = rows(
        path,
        "action",
        &read_any(&mut npz, path, "action")?,
        n,
        act_dim,
    )?;
    let rewards = rows(path, "reward", &read_any(&mut npz, path, "reward")?, n, 1)?;
    let costs = rows(path, "cost", &read_any(&mut npz, path, "cost")?, n, 1)?;
    let ends = rows(
        path,
        "terminal",
        &read_any(&mut npz, path, "terminal")?,
        n,
        1,
    )?;
    let (mut terminals, mut timeouts) = (vec![false; n], vec![false; n]);
    let mut start = 0;
    for i in 0..n {
        if ends[i] != 0.0 {
            if i + 1 - start == max_episode_steps {
                timeouts[i] = true;
            } else {
                terminals[i] = true;
            }
            start = i + 1;
        }
    }
    if start < n {
        return Err(data_error(
            path,
            format!(
                "the last {} transitions do not end with `terminal` = 1",
                n - start
            ),
        ));
    }
    Ok(Transitions {
        obs_dim,
        act_dim,
        observations,
        next_observations,
        actions,
        rewards,
        costs,
        terminals,
        timeouts,
    })
}
