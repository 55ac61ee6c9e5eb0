//! `compute.isa` (assets/algos/compute.toml): the instruction set of the process's matrix
//! products, resolved like an algorithm section and applied once, before the first product.

use super::dnnl::{self, Isa};
use super::Precision;
use crate::config::{self, CommandLineSettings, ConfigError};
use std::path::{Path, PathBuf};

/// The `[compute]` settings of a dataset or a run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct ComputeConfig {
    /// The instruction set oneDNN's products may use.
    pub isa: Isa,
}

impl ComputeConfig {
    /// The section's name, in files and in `--set`.
    pub const SECTION: &'static str = "compute";

    /// Whether these are the defaults (not written into a run's `config.toml`, so runs made
    /// before the setting existed read as they were).
    pub fn is_default(&self) -> bool {
        self.isa.is_portable()
    }

    /// `assets/algos/compute.toml` < `--set compute.*` (a machine's choice, not an env's, a
    /// profile's or a method's).
    pub fn resolve(command_line: &CommandLineSettings) -> Result<Self, ConfigError> {
        Ok(config::layered(Self::SECTION, &Self::layers(command_line))?.0)
    }

    /// The file that sets `isa` for [`ComputeConfig::resolve`]: `--set` or compute.toml.
    pub fn source(command_line: &CommandLineSettings) -> PathBuf {
        config::source_of(Self::SECTION, &Self::layers(command_line), "isa")
    }

    fn layers(command_line: &CommandLineSettings) -> [config::OverrideLayer<'_>; 1] {
        [(command_line.path(), command_line.section(Self::SECTION))]
    }

    /// Holds this process's products to `isa`, once `precisions` (each setting's key and
    /// value) are known to fit it: bf16 needs native, since portable's AVX2 has no bf16
    /// product. `source` is the file that set `isa`, for the error.
    pub fn apply(
        &self,
        source: &Path,
        precisions: &[(&str, Precision)],
    ) -> Result<(), ConfigError> {
        let key = format!("{}.isa", Self::SECTION);
        if let Some((name, _)) = precisions
            .iter()
            .find(|(_, p)| *p == Precision::Bf16 && self.isa == Isa::Portable)
        {
            return Err(ConfigError::invalid(
                source,
                key,
                format!(
                    "\"portable\" holds oneDNN to AVX2, which has no bf16 product, and {name} \
                     is bf16: add --set compute.isa=native (or use fp32)"
                ),
            ));
        }
        dnnl::use_isa(self.isa)
            .map_err(|conflict| ConfigError::invalid(source, key, conflict.to_string()))
    }
}
