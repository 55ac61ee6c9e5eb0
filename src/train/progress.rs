//! Resumable CSV learning curves of the training stages; their progress display is
//! [`crate::progress::StageBar`].

use crate::fsio::write_atomic;
pub use crate::progress::CsvRow;
use crate::run::{run_error, RunError};
use std::io::Write;
use std::path::{Path, PathBuf};

/// A per-epoch CSV whose first column is the epoch. A stage resumed after epoch `kept` drops
/// any rows written after that checkpoint, so no epoch appears twice; the header is the first
/// row's ([`CsvRow`]), written with it.
pub struct ProgressCsv {
    path: PathBuf,
    kept: usize,
    /// Open for appending once the first row has rewritten the file.
    file: Option<std::fs::File>,
}

impl ProgressCsv {
    /// The curve at `path` of a stage resumed after epoch `kept` (0: a fresh stage); nothing is
    /// written before the first row.
    pub fn open(path: &Path, kept: usize) -> Self {
        ProgressCsv {
            path: path.to_path_buf(),
            kept,
            file: None,
        }
    }

    /// Appends one row and flushes it; the first one rewrites the file as its header and the
    /// rows of epochs <= `kept`.
    pub fn row(&mut self, row: &CsvRow) -> Result<(), RunError> {
        let path = &self.path;
        let file = match &mut self.file {
            Some(file) => file,
            None => {
                let old = std::fs::read_to_string(path).unwrap_or_default();
                let text = format!(
                    "{}\n{}",
                    row.header(),
                    crate::progress::rows_through_epoch(&old, self.kept as u64)
                );
                write_atomic(path, text.as_bytes()).map_err(|e| run_error(path, e))?;
                let file = std::fs::OpenOptions::new()
                    .append(true)
                    .open(path)
                    .map_err(|e| run_error(path, e))?;
                self.file.insert(file)
            }
        };
        writeln!(file, "{}", row.line())
            .and_then(|_| file.flush())
            .map_err(|e| run_error(path, e))
    }
}
