//! File writes every layer shares, importing nothing of the crate: a file is written to a
//! temporary sibling and renamed into place, so it is whole or absent.

use std::path::{Path, PathBuf};

/// The temporary sibling of `path` used while it is written: `.<stem>.tmp.<ext>` (hidden from
/// globs such as `task*.hdf5`, and keeping the extension, which tells some writers the format).
pub fn temporary_sibling(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map_or_else(|| "file".into(), |s| s.to_string_lossy().into_owned());
    let name = match path.extension() {
        Some(ext) => format!(".{stem}.tmp.{}", ext.to_string_lossy()),
        None => format!(".{stem}.tmp"),
    };
    path.with_file_name(name)
}

/// Writes the file `path` all or nothing: `write` fills the temporary sibling, which is then
/// renamed into place; when `write` fails the temporary file is removed and `path` is left as
/// it was. `io_error` turns a failed rename into the caller's error.
pub fn write_atomic_with<E>(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), E>,
    io_error: impl FnOnce(&Path, std::io::Error) -> E,
) -> Result<(), E> {
    let tmp = temporary_sibling(path);
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_error(path, e)
    })
}

/// Writes `bytes` to `path` all or nothing (see [`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |tmp| std::fs::write(tmp, bytes), |_, e| e)
}
