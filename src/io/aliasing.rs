//! Refusing outputs that would overwrite a command's own inputs.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// `path` made absolute with symbolic links resolved: the path itself where it exists,
/// else its parent's (where that exists) joined with its file name; `None` where
/// neither resolves.
fn resolved(path: &Path) -> Option<PathBuf> {
    if let Ok(p) = path.canonicalize() {
        return Some(p);
    }
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    parent.canonicalize().ok().map(|p| p.join(name))
}

/// Whether `a` and `b` name the same file or folder (after resolving links and `..`).
pub fn same_path(a: &Path, b: &Path) -> bool {
    match (resolved(a), resolved(b)) {
        (Some(a), Some(b)) => a == b,
        _ => a == b,
    }
}

/// Whether `path` lies inside the folder `dir` (or is it), links and `..` resolved;
/// false where either does not resolve.
pub fn is_inside(path: &Path, dir: &Path) -> bool {
    matches!((resolved(path), resolved(dir)), (Some(p), Some(d)) if p.starts_with(&d))
}

/// Refuses when an output (option name, path) names an input or another output:
/// writing it would destroy the input, or one output the other. The error names both
/// options and the path.
pub fn refuse_aliased_outputs(inputs: &[(&str, &Path)], outputs: &[(&str, &Path)]) -> Result<()> {
    for (i, &(out_name, out)) in outputs.iter().enumerate() {
        let clash = inputs.iter().chain(&outputs[..i]).find(|&&(_, other)| same_path(out, other));
        if let Some(&(other_name, _)) = clash {
            return Err(Error::invalid(
                out_name,
                format!("{} is also {other_name}: writing it would overwrite that; choose another path", out.display()),
            ));
        }
    }
    Ok(())
}

/// Refuses an output (option name, path) that would overwrite a file of an input
/// folder (option name, path): `folder/<name>` for a name in `own_files`, or anything
/// in a subfolder of it (e.g. a report written over a dataset's `train.txt` or one of
/// its snippets). Other files directly in the folder (a report beside the data) are
/// allowed.
pub fn refuse_overwriting_inside(output: (&str, &Path), folder: (&str, &Path), own_files: &[&str]) -> Result<()> {
    let ((out_name, out), (folder_name, dir)) = (output, folder);
    let clash = match (resolved(out), resolved(dir)) {
        (Some(o), Some(d)) => match o.strip_prefix(&d) {
            Ok(rel) if rel.components().count() > 1 => true,
            Ok(rel) => own_files.iter().any(|f| rel == Path::new(f)),
            Err(_) => false,
        },
        _ => false,
    };
    if clash {
        return Err(Error::invalid(
            out_name,
            format!("{} is a file of {folder_name} {}: writing it would overwrite it; choose another path", out.display(), dir.display()),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aliases_are_found_through_other_spellings() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("src.png");
        std::fs::write(&src, b"x").unwrap();
        let other_spelling = dir.path().join("sub/../src.png");
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        assert!(same_path(&src, &other_spelling));
        assert!(!same_path(&src, &dir.path().join("out.png")));
        // Two spellings of a file that does not exist yet.
        assert!(same_path(&dir.path().join("new.png"), &dir.path().join("sub/../new.png")));
        let err = refuse_aliased_outputs(&[("--source", &src)], &[("--out", &other_spelling)]).unwrap_err().to_string();
        assert!(err.contains("--out") && err.contains("--source"), "{err}");
        let new = dir.path().join("new.png");
        let err = refuse_aliased_outputs(&[("--source", &src)], &[("--out", &new), ("--mask", &new)]).unwrap_err().to_string();
        assert!(err.contains("--mask") && err.contains("--out"), "{err}");
        assert!(refuse_aliased_outputs(&[("--source", &src)], &[("--out", &new)]).is_ok());
        // Inside a folder: its own files and anything in its subfolders are refused,
        // whether they exist yet or not; other files beside them are allowed.
        let own = ["src.png"];
        let err = refuse_overwriting_inside(("--json", &src), ("--data", dir.path()), &own).unwrap_err().to_string();
        assert!(err.contains("--json") && err.contains("--data"), "{err}");
        assert!(refuse_overwriting_inside(("--json", &dir.path().join("sub/x.json")), ("--data", dir.path()), &own).is_err());
        assert!(refuse_overwriting_inside(("--json", &new), ("--data", dir.path()), &own).is_ok());
        assert!(refuse_overwriting_inside(("--json", &src), ("--data", &dir.path().join("sub")), &own).is_ok());
    }
}
