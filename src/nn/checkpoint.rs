//! Safetensors checkpoints of named variables: written to a temporary name and renamed into
//! place, read back with every name and shape checked.

use candle_core::{Device, Tensor, Var};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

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

/// Writes `tensors` to `path` atomically.
pub fn save(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<(), CheckpointError> {
    crate::run::write_atomic_with(
        path,
        |tmp| candle_core::safetensors::save(tensors, tmp).map_err(|e| error(path, e)),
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

/// Reads every tensor of a checkpoint.
pub fn load(path: &Path) -> Result<HashMap<String, Tensor>, CheckpointError> {
    candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| error(path, format!("unreadable checkpoint: {e}")))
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
