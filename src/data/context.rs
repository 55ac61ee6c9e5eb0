//! The one definition of a context row: a transition `[s, a, c, s']` (obs_dim + act_dim + 1 +
//! obs_dim values, f32; no reward). Offline contexts (drawn i.i.d. from a dataset), online
//! contexts (collected trajectories) and relabelled contexts are all built here.

use super::Transitions;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Width of one context row `[s, a, c, s']`.
pub fn transition_width(obs_dim: usize, act_dim: usize) -> usize {
    2 * obs_dim + act_dim + 1
}

/// Index of the cost column in a context row.
pub fn cost_column(obs_dim: usize, act_dim: usize) -> usize {
    obs_dim + act_dim
}

/// Appends one row `[s, a, c, s']` to `rows`.
pub fn push_row<T: Copy + Into<f64>>(rows: &mut Vec<f32>, s: &[T], a: &[T], c: f64, s_next: &[T]) {
    rows.extend(s.iter().map(|&v| v.into() as f32));
    rows.extend(a.iter().map(|&v| v.into() as f32));
    rows.push(c as f32);
    rows.extend(s_next.iter().map(|&v| v.into() as f32));
}

/// Indices of a context of `n` transitions drawn i.i.d. (with replacement) from `len` rows.
pub fn sample_indices(len: usize, n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    (0..n).map(|_| rng.random_range(0..len)).collect()
}

/// Context rows (n x width, row-major) of transitions `indices`, their cost column taken from
/// `costs` (the data's own costs, or another task's model's labels).
pub fn context_rows(data: &Transitions, indices: &[usize], costs: &[f32]) -> Vec<f32> {
    let (o, a) = (data.obs_dim, data.act_dim);
    let mut rows = Vec::with_capacity(indices.len() * transition_width(o, a));
    for &r in indices {
        push_row(
            &mut rows,
            &data.observations[r * o..(r + 1) * o],
            &data.actions[r * a..(r + 1) * a],
            f64::from(costs[r]),
            &data.next_observations[r * o..(r + 1) * o],
        );
    }
    rows
}

/// A context of `n` transitions drawn i.i.d. (with replacement) from `data` (n x width,
/// row-major).
pub fn sample_context(data: &Transitions, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    context_rows(data, &sample_indices(data.len(), n, rng), &data.costs)
}

/// Splits context rows (.., width) into the `[s, a, s']` inputs (.., width - 1) and the cost
/// column.
pub fn split_rows(rows: &[f32], obs_dim: usize, act_dim: usize) -> (Vec<f32>, Vec<f32>) {
    let width = transition_width(obs_dim, act_dim);
    let c = cost_column(obs_dim, act_dim);
    let mut inputs = Vec::with_capacity(rows.len() / width * (width - 1));
    let mut costs = Vec::with_capacity(rows.len() / width);
    for row in rows.chunks(width) {
        inputs.extend_from_slice(&row[..c]);
        inputs.extend_from_slice(&row[c + 1..]);
        costs.push(row[c]);
    }
    (inputs, costs)
}

/// Replaces the cost column of every row of `rows` by `labels`.
pub fn set_costs(rows: &mut [f32], obs_dim: usize, act_dim: usize, labels: &[f32]) {
    let (width, c) = (
        transition_width(obs_dim, act_dim),
        cost_column(obs_dim, act_dim),
    );
    for (row, &label) in rows.chunks_mut(width).zip(labels) {
        row[c] = label;
    }
}
