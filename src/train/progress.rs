//! Resumable CSV learning curves of the training stages; their progress display is
//! [`crate::progress::StageBar`].

use crate::run::{run_error, write_atomic, RunError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A per-epoch CSV whose first column is the epoch. Opening it for a stage resumed after
/// epoch `kept` drops any rows written after that checkpoint, so no epoch appears twice.
pub struct ProgressCsv {
    path: PathBuf,
    file: std::fs::File,
}

impl ProgressCsv {
    /// Opens (or creates) `path` with `header`, keeping the rows of epochs <= `kept`.
    pub fn open(path: &Path, header: &str, kept: usize) -> Result<Self, RunError> {
        let old = std::fs::read_to_string(path).unwrap_or_default();
        let mut text = format!("{header}\n");
        for line in old.lines().skip(1) {
            let epoch: Option<usize> = line.split(',').next().and_then(|f| f.parse().ok());
            if epoch.is_some_and(|e| e <= kept) {
                text += line;
                text.push('\n');
            }
        }
        write_atomic(path, text.as_bytes()).map_err(|e| run_error(path, e))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| run_error(path, e))?;
        Ok(ProgressCsv {
            path: path.to_path_buf(),
            file,
        })
    }

    /// Appends one row (without its newline) and flushes it.
    pub fn row(&mut self, line: &str) -> Result<(), RunError> {
        writeln!(self.file, "{line}")
            .and_then(|_| self.file.flush())
            .map_err(|e| run_error(&self.path, e))
    }
}
