//! A prepared dataset's manifest: the SHA-256 of every snippet file, so that a file
//! changed on disk or in a copy is found (the PNG strips' own CRCs catch some damage,
//! the text files' none). Written as `manifest.sha256` in the `sha256sum` format
//! (`<hex>  <path relative to the dataset>`, sorted by path), so that
//! `sha256sum -c manifest.sha256` checks it too; read by the loader, which checks each
//! snippet's files when it loads them, and by `prepare --verify`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::snippet::SnippetPaths;
use crate::error::{Error, Result};
use crate::io::sha256_hex;

/// File name of the manifest at a prepared dataset's root.
pub const MANIFEST_FILE: &str = "manifest.sha256";

/// The files of snippet `seq id` under `root` that exist, with their paths relative to
/// `root` (`/`-separated).
fn snippet_files(root: &Path, seq: &str, id: &str) -> Vec<(String, PathBuf)> {
    let p = SnippetPaths::new(root, seq, id);
    [p.image, p.cam, p.depth, p.pose]
        .into_iter()
        .filter(|f| f.is_file())
        .map(|f| (format!("{seq}/{}", f.file_name().expect("a snippet file name").to_string_lossy()), f))
        .collect()
}

/// Writes `root/manifest.sha256` (atomically) over the files of `entries` (`(seq, id)`
/// snippets). Returns the number of files listed.
pub fn write_manifest(root: &Path, entries: &[(String, String)]) -> Result<usize> {
    let mut lines: Vec<(String, String)> = Vec::new();
    for (seq, id) in entries {
        for (rel, path) in snippet_files(root, seq, id) {
            let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
            lines.push((rel, sha256_hex(&bytes)));
        }
    }
    lines.sort();
    let text: String = lines.iter().map(|(rel, hex)| format!("{hex}  {rel}\n")).collect();
    crate::io::write_atomic(&root.join(MANIFEST_FILE), |f| f.write_all(text.as_bytes()))?;
    Ok(lines.len())
}

/// A dataset's manifest as read: each listed file's digest by its relative path.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Manifest {
    digests: HashMap<String, String>,
}

impl Manifest {
    /// Reads `root/manifest.sha256`; `None` for a dataset prepared before manifests.
    /// A malformed line is an error naming the file and line.
    pub fn read(root: &Path) -> Result<Option<Self>> {
        let path = root.join(MANIFEST_FILE);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::io(&path, e))?;
        let mut digests = HashMap::new();
        for (k, line) in text.lines().enumerate() {
            let Some((hex, rel)) = line.split_once("  ") else {
                return Err(Error::format_at(&path, k + 1, "expected `<sha256>  <file>` (sha256sum's format)"));
            };
            if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) || rel.is_empty() {
                return Err(Error::format_at(&path, k + 1, format!("{hex:?} is not a SHA-256 in hex, or no file is named")));
            }
            digests.insert(rel.to_string(), hex.to_ascii_lowercase());
        }
        Ok(Some(Self { digests }))
    }

    /// Files listed.
    pub fn len(&self) -> usize {
        self.digests.len()
    }

    /// Whether the manifest lists no file.
    pub fn is_empty(&self) -> bool {
        self.digests.is_empty()
    }

    /// Checks the files of snippet `seq id` under `root` that the manifest lists; a
    /// listed file that is missing or differs is an error naming it.
    pub fn check_snippet(&self, root: &Path, seq: &str, id: &str) -> Result<()> {
        let p = SnippetPaths::new(root, seq, id);
        for path in [p.image, p.cam, p.depth, p.pose] {
            if self.lists(seq, &path) {
                self.read_checked(seq, &path)?;
            }
        }
        Ok(())
    }

    /// The manifest's name of sequence `seq`'s file `path` (`<seq>/<file name>`).
    fn relative(seq: &str, path: &Path) -> String {
        format!("{seq}/{}", path.file_name().map(|n| n.to_string_lossy()).unwrap_or_default())
    }

    /// Whether the manifest lists sequence `seq`'s file `path`.
    pub fn lists(&self, seq: &str, path: &Path) -> bool {
        self.digests.contains_key(&Self::relative(seq, path))
    }

    /// Reads sequence `seq`'s file `path` and checks the bytes read against the
    /// manifest where it lists the file (an error naming it when they differ): the
    /// loader decodes the very bytes it checked, so a file changed between a check and
    /// a second read cannot slip through.
    pub fn read_checked(&self, seq: &str, path: &Path) -> Result<Vec<u8>> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        if let Some(expected) = self.digests.get(&Self::relative(seq, path)) {
            check_bytes(path, &bytes, expected)?;
        }
        Ok(bytes)
    }

    /// Checks every listed file under `root`; the first missing or changed one is an
    /// error naming it. Returns the number of files checked.
    pub fn verify(&self, root: &Path) -> Result<usize> {
        let mut listed: Vec<(&String, &String)> = self.digests.iter().collect();
        listed.sort();
        for (rel, expected) in &listed {
            check_file(&root.join(rel), expected)?;
        }
        Ok(listed.len())
    }
}

/// An error naming `path` where its contents' SHA-256 is not `expected`.
fn check_file(path: &Path, expected: &str) -> Result<()> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    check_bytes(path, &bytes, expected)
}

/// An error naming `path` where the SHA-256 of `bytes`, read from it, is not `expected`.
fn check_bytes(path: &Path, bytes: &[u8], expected: &str) -> Result<()> {
    let actual = sha256_hex(bytes);
    if actual != expected {
        return Err(Error::format(
            path,
            format!(
                "damaged snippet file: its SHA-256 is {actual}, {MANIFEST_FILE} records {expected} (changed since `prepare` wrote it); \
                 re-run prepare on the recording into a new folder"
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_manifest_round_trips_and_names_a_changed_or_missing_file() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        std::fs::create_dir_all(root.join("seq")).unwrap();
        std::fs::write(root.join("seq/000001.png"), b"strip").unwrap();
        std::fs::write(root.join("seq/000001_cam.txt"), b"1 0 0\n0 1 0\n0 0 1\n").unwrap();
        let entries = vec![("seq".to_string(), "000001".to_string())];
        assert_eq!(write_manifest(root, &entries).unwrap(), 2);
        let text = std::fs::read_to_string(root.join(MANIFEST_FILE)).unwrap();
        // sha256sum's format: the digest of "strip", two spaces, the relative path.
        assert!(text.contains("  seq/000001.png\n") && text.contains(&sha256_hex(b"strip")), "{text}");
        let m = Manifest::read(root).unwrap().unwrap();
        assert_eq!((m.len(), m.verify(root).unwrap()), (2, 2));
        m.check_snippet(root, "seq", "000001").unwrap();
        // The bytes checked are the bytes handed back; unlisted files are read unchecked.
        assert_eq!(m.read_checked("seq", &root.join("seq/000001.png")).unwrap(), b"strip");
        assert!(m.lists("seq", &root.join("seq/000001.png")) && !m.lists("seq", &root.join("seq/000001_depth.png")));
        std::fs::write(root.join("seq/000001_depth.png"), b"unlisted").unwrap();
        assert_eq!(m.read_checked("seq", &root.join("seq/000001_depth.png")).unwrap(), b"unlisted");
        std::fs::write(root.join("seq/000001.png"), b"strip!").unwrap();
        let e = m.read_checked("seq", &root.join("seq/000001.png")).unwrap_err().to_string();
        assert!(e.contains("000001.png") && e.contains("damaged snippet file"), "{e}");
        std::fs::write(root.join("seq/000001.png"), b"strip").unwrap();
        std::fs::write(root.join("seq/000001_cam.txt"), b"1 0 0\n0 1 0\n0 0 2\n").unwrap();
        let e = m.check_snippet(root, "seq", "000001").unwrap_err().to_string();
        assert!(e.contains("000001_cam.txt") && e.contains("damaged snippet file"), "{e}");
        std::fs::remove_file(root.join("seq/000001.png")).unwrap();
        assert!(m.verify(root).unwrap_err().to_string().contains("000001.png"));
        std::fs::write(root.join(MANIFEST_FILE), "not a manifest\n").unwrap();
        assert!(Manifest::read(root).unwrap_err().to_string().contains("manifest.sha256:1"));
        std::fs::remove_file(root.join(MANIFEST_FILE)).unwrap();
        assert_eq!(Manifest::read(root).unwrap(), None, "a dataset from before manifests");
    }
}
