//! Listing the files of a folder.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// The files directly in `dir` whose extension is one of `extensions` (lower case,
/// matched case-insensitively), sorted by path. An empty result is an error naming the
/// folder and what was looked for.
pub fn list_files(dir: &Path, extensions: &[&str]) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file() && p.extension().and_then(|e| e.to_str()).is_some_and(|e| extensions.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        let wanted: Vec<String> = extensions.iter().map(|e| format!(".{e}")).collect();
        return Err(Error::format(dir, format!("no {} files here", wanted.join("/"))));
    }
    Ok(files)
}
