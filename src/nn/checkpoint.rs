//! Safetensors checkpoints of named variables: written to a temporary name and renamed into
//! place with a content checksum in their metadata, read back with the checksum verified, every
//! value checked finite, and every name and shape checked.

use candle_core::{DType, Device, Tensor, Var};
use safetensors::{SafeTensors, View};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use xxhash_rust::xxh3::Xxh3;

/// The metadata key under which a checkpoint records its content checksum.
const CHECKSUM_KEY: &str = "checksum";

/// A checkpoint file that could not be written or used.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct CheckpointError {
    pub path: PathBuf,
    pub message: String,
}

fn error(path: &Path, message: impl std::fmt::Display) -> CheckpointError {
    CheckpointError {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// `vars` named `<prefix>.<index>`.
pub fn named(prefix: &str, vars: &[Var]) -> Vec<(String, Var)> {
    vars.iter()
        .enumerate()
        .map(|(i, v)| (format!("{prefix}.{i}"), v.clone()))
        .collect()
}

/// The xxh3 of every tensor's name, dtype, shape and bytes, in the given (name) order, as 16
/// hex digits: what a checkpoint's `checksum` metadata records.
fn content_checksum<'a, V: View>(tensors: impl Iterator<Item = (&'a str, V)>) -> String {
    let mut hasher = Xxh3::new();
    for (name, view) in tensors {
        hasher.update(&(name.len() as u64).to_le_bytes());
        hasher.update(name.as_bytes());
        hasher.update(format!("{:?}", view.dtype()).as_bytes());
        hasher.update(&(view.shape().len() as u64).to_le_bytes());
        for &d in view.shape() {
            hasher.update(&(d as u64).to_le_bytes());
        }
        hasher.update(&view.data());
    }
    format!("{:016x}", hasher.digest())
}

/// Writes `tensors` to `path` atomically, its content checksum in the metadata.
pub fn save(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<(), CheckpointError> {
    let mut sorted: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    sorted.sort_by_key(|(name, _)| *name);
    let checksum = content_checksum(sorted.iter().copied());
    let metadata = HashMap::from([(CHECKSUM_KEY.to_string(), checksum)]);
    crate::fsio::write_atomic_with(
        path,
        |tmp| {
            safetensors::serialize_to_file(sorted, Some(metadata), tmp).map_err(|e| error(path, e))
        },
        |path, e| error(path, format!("rename: {e}")),
    )
}

/// The tensors of the named vars, plus `extra`.
pub fn collect(vars: &[(String, Var)], extra: Vec<(String, Tensor)>) -> HashMap<String, Tensor> {
    vars.iter()
        .map(|(name, v)| (name.clone(), v.as_tensor().clone()))
        .chain(extra)
        .collect()
}

/// Reads every tensor of a checkpoint written by [`save`]: a file without its checksum, whose
/// content disagrees with it, or holding a NaN or an infinity is an error naming the file (and
/// the tensor).
pub fn load(path: &Path) -> Result<HashMap<String, Tensor>, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|e| error(path, format!("cannot read: {e}")))?;
    let unreadable =
        |e: safetensors::SafeTensorError| error(path, format!("unreadable checkpoint: {e}"));
    let file = SafeTensors::deserialize(&bytes).map_err(unreadable)?;
    let (_, metadata) = SafeTensors::read_metadata(&bytes).map_err(unreadable)?;
    let recorded = metadata
        .metadata()
        .as_ref()
        .and_then(|m| m.get(CHECKSUM_KEY))
        .ok_or_else(|| {
            error(
                path,
                "records no content checksum (not written by this version): make it again",
            )
        })?;
    let mut views = file.tensors();
    views.sort_by(|a, b| a.0.cmp(&b.0));
    let computed = content_checksum(views.iter().map(|(name, view)| (name.as_str(), view)));
    if &computed != recorded {
        return Err(error(
            path,
            format!("corrupt: its content checksum is {computed}, the file records {recorded}"),
        ));
    }
    use candle_core::safetensors::Load;
    let tensors: HashMap<String, Tensor> = views
        .iter()
        .map(|(name, view)| Ok((name.clone(), view.load(&Device::Cpu)?)))
        .collect::<candle_core::Result<_>>()
        .map_err(|e| error(path, format!("unreadable checkpoint: {e}")))?;
    for (name, t) in &tensors {
        if !t.dtype().is_float() {
            continue;
        }
        let values = t
            .to_dtype(DType::F64)
            .and_then(|t| t.flatten_all()?.to_vec1::<f64>())
            .map_err(|e| error(path, e))?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(error(
                path,
                format!("tensor `{name}` holds {} at flat index {i}", values[i]),
            ));
        }
    }
    Ok(tensors)
}

/// Sets each named var from the tensor of the same name; a missing tensor or another shape
/// is an error naming it.
pub fn restore(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    vars: &[(String, Var)],
) -> Result<(), CheckpointError> {
    for (name, var) in vars {
        let t = tensors
            .get(name)
            .ok_or_else(|| error(path, format!("missing tensor `{name}`")))?;
        if t.shape() != var.shape() {
            return Err(error(
                path,
                format!(
                    "tensor `{name}` has shape {:?}, expected {:?}",
                    t.shape().dims(),
                    var.shape().dims()
                ),
            ));
        }
        var.set(&t.to_dtype(var.dtype()).map_err(|e| error(path, e))?)
            .map_err(|e| error(path, e))?;
    }
    Ok(())
}

/// A vector of f64 values stored under `name` (counters, figures).
pub fn values(name: &str, values: &[f64]) -> (String, Tensor) {
    (
        name.to_string(),
        Tensor::from_slice(values, values.len(), &Device::Cpu).expect("a 1-D tensor"),
    )
}

/// Reads back a vector stored by [`values`], checking its length.
pub fn read_values(
    path: &Path,
    tensors: &HashMap<String, Tensor>,
    name: &str,
    len: usize,
) -> Result<Vec<f64>, CheckpointError> {
    tensors
        .get(name)
        .and_then(|t| t.to_dtype(candle_core::DType::F64).ok())
        .and_then(|t| t.to_vec1::<f64>().ok())
        .filter(|v| v.len() == len)
        .ok_or_else(|| error(path, format!("missing or malformed record `{name}`")))
}
