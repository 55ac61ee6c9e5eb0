//! The DSRL-layout HDF5 file: created with its attributes, appended through a pending copy,
//! and read back with its checksum verified.

use super::{data_error, DataError, DatasetInfo, Transitions};
use hdf5::types::{FixedUnicode, TypeDescriptor, VarLenUnicode};
use ndarray::{s, Array1, Array2};
use std::path::{Path, PathBuf};

const FLAG_KEYS: [&str; 2] = ["terminals", "timeouts"];
/// The size of the string attributes (fixed-length, UTF-8).
const STRING_BYTES: usize = 1024;
const CHUNK_ROWS: usize = 4096;

/// An HDF5 result as a one-line error naming `path` and what was done.
fn h5<T>(path: &Path, what: &str, r: hdf5::Result<T>) -> Result<T, DataError> {
    r.map_err(|e| {
        let message = e
            .to_string()
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        data_error(path, format!("{what}: {message}"))
    })
}

/// An empty, resizable, gzip-compressed 1-D dataset.
fn column<T: hdf5::H5Type>(file: &hdf5::File, key: &str) -> hdf5::Result<hdf5::Dataset> {
    file.new_dataset::<T>()
        .chunk(CHUNK_ROWS)
        .deflate(4)
        .fletcher32()
        .shape(hdf5::Extent::resizable(0))
        .create(key)
}

/// Creates an empty dataset file with its attributes (replacing any file there). Written to a
/// temporary name and renamed, so a crash never leaves a half-made file.
pub fn create(path: &Path, info: &DatasetInfo) -> Result<(), DataError> {
    crate::fsio::write_atomic_with(
        path,
        |tmp| {
            seal(
                path,
                create_at(tmp, path, info)?,
                tmp,
                Transitions::default().checksum(),
            )
        },
        |path, e| data_error(path, format!("rename: {e}")),
    )
}

/// Finishes `file`, written at `at` (named `path` in errors): its `checksum` attribute set to
/// `checksum` (that of its whole content), flushed, closed with the close's own errors
/// reported (a dropped handle would swallow them: a full disk then left a file that could not
/// be opened), and synced to disk.
fn seal(path: &Path, file: hdf5::File, at: &Path, checksum: u64) -> Result<(), DataError> {
    let attr = h5(path, CHECKSUM, file.attr(CHECKSUM))?;
    h5(path, CHECKSUM, attr.write_scalar(&checksum))?;
    drop(attr);
    h5(path, "flush", file.flush())?;
    h5(path, "close", file.close())?;
    sync(at)
}

/// Writes the empty file of [`create`] at `tmp` (its `checksum` attribute made, for [`seal`]
/// to set) and returns it open; errors name `path`.
fn create_at(tmp: &Path, path: &Path, info: &DatasetInfo) -> Result<hdf5::File, DataError> {
    // The 1.10 file format: checksums on the superblock and on every metadata object, so a
    // damaged header is an HDF5 error rather than a misread; each chunk carries Fletcher-32.
    let file = h5(
        path,
        "create",
        hdf5::File::with_options()
            .with_fapl(|p| p.libver_v110())
            .create(tmp),
    )?;
    {
        let (o, a) = (info.obs_dim, info.act_dim);
        for (key, cols) in [
            ("observations", o),
            ("next_observations", o),
            ("actions", a),
        ] {
            h5(
                path,
                key,
                file.new_dataset::<f32>()
                    .chunk((CHUNK_ROWS, cols))
                    .deflate(4)
                    .fletcher32()
                    .shape((hdf5::Extent::resizable(0), hdf5::Extent::fixed(cols)))
                    .create(key),
            )?;
        }
        for key in ["rewards", "costs"] {
            h5(path, key, column::<f32>(&file, key))?;
        }
        for key in FLAG_KEYS {
            h5(path, key, column::<bool>(&file, key))?;
        }
        // Fixed-length strings live in the (checksummed) object header; variable-length ones
        // would live in a global heap, which has no checksum and which a damaged byte makes
        // HDF5 read out of bounds.
        let put_str = |name: &str, value: &str| -> Result<(), DataError> {
            let v: FixedUnicode<STRING_BYTES> = value.parse().map_err(|e| {
                data_error(
                    path,
                    format!("attribute {name} (at most {STRING_BYTES} bytes): {e:?}"),
                )
            })?;
            let attr = h5(
                path,
                name,
                file.new_attr::<FixedUnicode<STRING_BYTES>>().create(name),
            )?;
            h5(path, name, attr.write_scalar(&v))
        };
        put_str("env", &info.env)?;
        put_str("collector", &info.collector)?;
        put_str("schedule", &info.schedule)?;
        put_str("version", &info.version)?;
        for (name, value) in [
            ("task", info.task as u64),
            ("obs_dim", info.obs_dim as u64),
            ("act_dim", info.act_dim as u64),
            ("seed", info.seed),
        ] {
            let attr = h5(path, name, file.new_attr::<u64>().create(name))?;
            h5(path, name, attr.write_scalar(&value))?;
        }
        let attr = h5(path, "budget", file.new_attr::<f64>().create("budget"))?;
        h5(path, "budget", attr.write_scalar(&info.budget))?;
        h5(path, CHECKSUM, file.new_attr::<u64>().create(CHECKSUM))?;
    }
    Ok(file)
}

/// The attribute holding [`Transitions::checksum`] of a file's whole content.
const CHECKSUM: &str = "checksum";

/// Where the next state of the dataset `path` is written before it replaces it:
/// `.<name>.pending` beside it.
pub fn pending_path(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
    path.with_file_name(format!(".{name}.pending"))
}

/// Writes the dataset `path` with `new` appended to its pending file ([`pending_path`]), its
/// `checksum` attribute set to `checksum` (that of the whole new content), flushed to disk;
/// `path` itself is not touched. Returns the new number of transitions. On failure (a full
/// disk, say) the pending file is removed.
pub fn stage_append(path: &Path, new: &Transitions, checksum: u64) -> Result<usize, DataError> {
    let pending = pending_path(path);
    let staged = (|| {
        std::fs::copy(path, &pending)
            .map_err(|e| data_error(&pending, format!("copy of {}: {e}", path.display())))?;
        let file = h5(&pending, "open for append", hdf5::File::open_rw(&pending))?;
        let end = append_to(&pending, &file, new)?;
        seal(&pending, file, &pending, checksum)?;
        Ok(end)
    })();
    if staged.is_err() {
        let _ = std::fs::remove_file(&pending);
    }
    staged
}

/// Renames the pending file of `path` ([`stage_append`]) over it, durably.
pub fn commit_pending(path: &Path) -> Result<(), DataError> {
    std::fs::rename(pending_path(path), path)
        .map_err(|e| data_error(path, format!("commit: {e}")))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // The rename is durable once the directory is; an error here loses nothing.
        let _ = std::fs::File::open(dir).and_then(|d| d.sync_all());
    }
    Ok(())
}

fn sync(path: &Path) -> Result<(), DataError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| data_error(path, format!("sync: {e}")))
}

/// Appends transitions at the end of the open `file` (named `path` in errors); [`seal`]
/// finishes the file.
fn append_to(path: &Path, file: &hdf5::File, data: &Transitions) -> Result<usize, DataError> {
    let start = h5(path, "rewards", file.dataset("rewards"))?.shape()[0];
    let end = start + data.len();
    let rows = |key: &str, values: &[f32], cols: usize| -> Result<(), DataError> {
        let ds = h5(path, key, file.dataset(key))?;
        let arr = Array2::from_shape_vec((data.len(), cols), values.to_vec())
            .map_err(|e| data_error(path, format!("{key}: {e}")))?;
        h5(path, key, ds.resize((end, cols)))?;
        h5(path, key, ds.write_slice(&arr, s![start..end, ..]))
    };
    rows("observations", &data.observations, data.obs_dim)?;
    rows("next_observations", &data.next_observations, data.obs_dim)?;
    rows("actions", &data.actions, data.act_dim)?;
    for (key, values) in [("rewards", &data.rewards), ("costs", &data.costs)] {
        append_column(path, file, key, values, start)?;
    }
    for (key, values) in [("terminals", &data.terminals), ("timeouts", &data.timeouts)] {
        append_column(path, file, key, values, start)?;
    }
    Ok(end)
}

/// Writes `values` at rows `start..` of a 1-D dataset, extending it.
fn append_column<T: hdf5::H5Type + Clone>(
    path: &Path,
    file: &hdf5::File,
    key: &str,
    values: &[T],
    start: usize,
) -> Result<(), DataError> {
    let ds = h5(path, key, file.dataset(key))?;
    let end = start + values.len();
    h5(path, key, ds.resize(end))?;
    h5(
        path,
        key,
        ds.write_slice(&Array1::from_vec(values.to_vec()), s![start..end]),
    )
}

/// Number of transitions in a dataset file.
pub fn count(path: &Path) -> Result<usize, DataError> {
    let file = open(path)?;
    Ok(h5(path, "rewards", file.dataset("rewards"))?.shape()[0])
}

fn open(path: &Path) -> Result<hdf5::File, DataError> {
    if !path.is_file() {
        return Err(data_error(path, "no such file"));
    }
    hdf5::File::open(path).map_err(|_| data_error(path, "not an HDF5 file, or truncated/damaged"))
}

/// The dataset `key` of `file`, refused when its shape claims more values than a file of
/// this size can hold even at deflate's largest ratio (1032:1): a damaged shape, which would
/// otherwise be allocated before any read could fail.
fn dataset(path: &Path, file: &hdf5::File, key: &str) -> Result<hdf5::Dataset, DataError> {
    let ds = file
        .dataset(key)
        .map_err(|_| data_error(path, format!("missing dataset `{key}`")))?;
    let file_bytes = std::fs::metadata(path).map_or(0, |m| m.len()) as u128;
    let claimed = ds.shape().iter().map(|&d| d as u128).product::<u128>();
    if claimed > 1100 * file_bytes + (1 << 20) {
        return Err(data_error(
            path,
            format!(
                "damaged: `{key}` claims shape {:?}, more values than a file of {file_bytes} bytes can hold",
                ds.shape()
            ),
        ));
    }
    Ok(ds)
}

fn read_floats(
    path: &Path,
    file: &hdf5::File,
    key: &str,
) -> Result<(Vec<f32>, Vec<usize>), DataError> {
    let ds = dataset(path, file, key)?;
    let values = h5(path, key, ds.read_raw::<f32>())?;
    Ok((values, ds.shape()))
}

/// Flags stored as bool (h5py's enum), integers or floats: non-zero is true.
fn read_flags(
    path: &Path,
    file: &hdf5::File,
    key: &str,
) -> Result<(Vec<bool>, Vec<usize>), DataError> {
    let ds = dataset(path, file, key)?;
    let descriptor = h5(path, key, ds.dtype().and_then(|t| t.to_descriptor()))?;
    let values = match descriptor {
        TypeDescriptor::Boolean => h5(path, key, ds.read_raw::<bool>())?,
        TypeDescriptor::Float(_) => h5(path, key, ds.read_raw::<f64>())?
            .into_iter()
            .map(|v| v != 0.0)
            .collect(),
        TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_) | TypeDescriptor::Enum(_) => {
            h5(path, key, ds.read_raw::<i64>())?
                .into_iter()
                .map(|v| v != 0)
                .collect()
        }
        other => {
            return Err(data_error(
                path,
                format!("`{key}` has unsupported type {other:?}"),
            ))
        }
    };
    Ok((values, ds.shape()))
}

/// Reads a DSRL-layout file; checks that the datasets exist and their shapes agree.
pub fn read(path: &Path) -> Result<(Transitions, DatasetInfo), DataError> {
    read_declaring(path).map(|(data, info, _)| (data, info))
}

/// [`read`], and the attributes the file declares about its own contents (one open).
pub fn read_declaring(path: &Path) -> Result<(Transitions, DatasetInfo, Declared), DataError> {
    let file = open(path)?;
    let (observations, obs_shape) = read_floats(path, &file, "observations")?;
    let (next_observations, next_shape) = read_floats(path, &file, "next_observations")?;
    let (actions, act_shape) = read_floats(path, &file, "actions")?;
    let (rewards, rew_shape) = read_floats(path, &file, "rewards")?;
    let (costs, cost_shape) = read_floats(path, &file, "costs")?;
    let (terminals, term_shape) = read_flags(path, &file, "terminals")?;
    let (timeouts, time_shape) = read_flags(path, &file, "timeouts")?;
    let n = rew_shape.first().copied().unwrap_or(0);
    let two_d = |key: &str, shape: &[usize]| -> Result<usize, DataError> {
        match shape {
            [rows, cols] if *rows == n => Ok(*cols),
            _ => Err(data_error(
                path,
                format!("`{key}` has shape {shape:?}, expected ({n}, dim) like `rewards` ({n})"),
            )),
        }
    };
    let obs_dim = two_d("observations", &obs_shape)?;
    if two_d("next_observations", &next_shape)? != obs_dim {
        return Err(data_error(
            path,
            format!("`next_observations` has shape {next_shape:?}, `observations` {obs_shape:?}"),
        ));
    }
    let act_dim = two_d("actions", &act_shape)?;
    for (key, shape) in [
        ("costs", &cost_shape),
        ("terminals", &term_shape),
        ("timeouts", &time_shape),
    ] {
        if shape.as_slice() != [n] {
            return Err(data_error(
                path,
                format!("`{key}` has shape {shape:?}, expected ({n}) like `rewards`"),
            ));
        }
    }
    let info = read_info(&file, obs_dim, act_dim);
    let declared = Declared::of(&file);
    let data = Transitions {
        obs_dim,
        act_dim,
        observations,
        next_observations,
        actions,
        rewards,
        costs,
        terminals,
        timeouts,
    };
    if let Some(stored) = declared.checksum {
        let actual = data.checksum();
        if actual != stored {
            return Err(data_error(
                path,
                format!("damaged: its content hashes to {actual:016x}, but its `checksum` attribute says {stored:016x}"),
            ));
        }
    }
    Ok((data, info, declared))
}

/// The attributes a file declares about its own contents, where present.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Declared {
    pub task: Option<usize>,
    pub obs_dim: Option<usize>,
    pub act_dim: Option<usize>,
    /// The `checksum` attribute (files written by this program; verified by every read).
    pub checksum: Option<u64>,
}

impl Declared {
    /// The `task`, `obs_dim` and `act_dim` attributes of an open dataset file.
    fn of(file: &hdf5::File) -> Declared {
        let number = |name: &str| -> Option<usize> {
            file.attr(name)
                .and_then(|a| a.read_scalar::<u64>())
                .ok()
                .map(|v| v as usize)
        };
        Declared {
            task: number("task"),
            obs_dim: number("obs_dim"),
            act_dim: number("act_dim"),
            checksum: file
                .attr(CHECKSUM)
                .and_then(|a| a.read_scalar::<u64>())
                .ok(),
        }
    }

    /// Where the declared dims disagree with the data's columns.
    pub fn problems(&self, data: &Transitions) -> Vec<String> {
        let mut problems = Vec::new();
        for (key, declared, actual) in [
            ("obs_dim", self.obs_dim, data.obs_dim),
            ("act_dim", self.act_dim, data.act_dim),
        ] {
            if let Some(d) = declared.filter(|&d| d != actual) {
                problems.push(format!(
                    "attribute {key} = {d}, but the data have {actual} columns"
                ));
            }
        }
        problems
    }
}

/// Attributes, where present (files from elsewhere may have none).
fn read_info(file: &hdf5::File, obs_dim: usize, act_dim: usize) -> DatasetInfo {
    // Ours are fixed-length; h5py writes variable-length ones.
    let string = |name: &str| -> String {
        let Ok(attr) = file.attr(name) else {
            return String::new();
        };
        match attr.dtype().and_then(|t| t.to_descriptor()) {
            Ok(TypeDescriptor::VarLenUnicode | TypeDescriptor::VarLenAscii) => attr
                .read_scalar::<VarLenUnicode>()
                .map(|v| v.as_str().to_string())
                .unwrap_or_default(),
            _ => attr
                .read_scalar::<FixedUnicode<STRING_BYTES>>()
                .map(|v| v.as_str().to_string())
                .unwrap_or_default(),
        }
    };
    let number =
        |name: &str| -> Option<u64> { file.attr(name).and_then(|a| a.read_scalar::<u64>()).ok() };
    DatasetInfo {
        env: string("env"),
        task: number("task").unwrap_or(0) as usize,
        budget: file
            .attr("budget")
            .and_then(|a| a.read_scalar::<f64>())
            .unwrap_or(f64::NAN),
        obs_dim,
        act_dim,
        collector: string("collector"),
        schedule: string("schedule"),
        seed: number("seed").unwrap_or(0),
        version: string("version"),
    }
}

/// Writes a whole set to a new file (temporary name, then renamed).
pub fn write(path: &Path, data: &Transitions, info: &DatasetInfo) -> Result<(), DataError> {
    crate::fsio::write_atomic_with(
        path,
        // One open file from creation to the last row.
        |tmp| {
            let file = create_at(tmp, path, info)?;
            append_to(path, &file, data)?;
            seal(path, file, tmp, data.checksum())
        },
        |path, e| data_error(path, format!("rename: {e}")),
    )
}
