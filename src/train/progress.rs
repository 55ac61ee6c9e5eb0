//! Progress reporting of the training stages: resumable CSV learning curves and progress bars.

use crate::run::{run_error, write_atomic, RunError};
use indicatif::{ProgressBar, ProgressStyle};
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

/// A progress bar of one stage (hidden when stderr is not a terminal).
pub struct StageBar(ProgressBar);

impl StageBar {
    /// A bar over `len` units (epochs or tasks) labelled `stage`.
    pub fn new(stage: &str, len: u64) -> Self {
        let bar = ProgressBar::new(len);
        bar.set_style(
            ProgressStyle::with_template(&format!(
                "{stage:>16} [{{bar:30}}] {{pos}}/{{len}} {{elapsed_precise}} eta {{eta}} {{msg}}"
            ))
            .expect("a valid template")
            .progress_chars("=> "),
        );
        StageBar(bar)
    }
    /// Jumps to `pos` (a resumed stage).
    pub fn set_position(&self, pos: u64) {
        self.0.set_position(pos);
    }
    /// One unit done.
    pub fn inc(&self) {
        self.0.inc(1);
    }
    /// The latest figures, shown after the bar.
    pub fn message(&self, text: &str) {
        self.0.set_message(text.to_string());
    }
    /// Leaves the finished bar on screen.
    pub fn finish(&self) {
        self.0.finish();
    }
}
