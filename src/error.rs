//! The one error type of the library.
//!
//! Every variant that concerns user data carries the path (and, for text formats, the
//! line) it is about, so that a message reads `path:line: what failed`.

use std::path::{Path, PathBuf};

/// Errors returned by indoor-geonet for bad input, I/O failures and invalid options.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file could not be read, written or renamed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// An image file could not be decoded or encoded.
    #[error("{}: {source}", path.display())]
    Image {
        /// The image file concerned.
        path: PathBuf,
        /// The underlying codec error.
        #[source]
        source: image::ImageError,
    },
    /// The content of a file is not what its format requires.
    #[error("{}{}: {message}", path.display(), line.map(|l| format!(":{l}")).unwrap_or_default())]
    Format {
        /// The file concerned.
        path: PathBuf,
        /// The 1-based line number, for text formats.
        line: Option<usize>,
        /// What was found and what was expected.
        message: String,
    },
    /// Training stopped because a loss term or gradient became non-finite.
    #[error("training stopped at step {step}: {message}")]
    Diverged {
        /// The step that failed (1-based).
        step: u64,
        /// Which term or gradient, and which batch.
        message: String,
    },
    /// A command-line value or configuration field is invalid.
    #[error("invalid {field}: {message}")]
    Invalid {
        /// The option or field name, e.g. `--pose` or `loss.ssim_weight`.
        field: String,
        /// What was found and what was expected.
        message: String,
    },
    /// Work stopped at a safe point because a stop was requested ([`crate::stop`]).
    #[error("stopped on request: {message}")]
    Interrupted {
        /// Where the work stopped and how to go on.
        message: String,
    },
}

/// Result alias used across the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error about `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }

    /// A format error about `path`, without a line number.
    pub fn format(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Format { path: path.as_ref().to_path_buf(), line: None, message: message.into() }
    }

    /// A format error about line `line` (1-based) of `path`.
    pub fn format_at(path: impl AsRef<Path>, line: usize, message: impl Into<String>) -> Self {
        Error::Format { path: path.as_ref().to_path_buf(), line: Some(line), message: message.into() }
    }

    /// An invalid option or configuration field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Invalid { field: field.into(), message: message.into() }
    }
}

/// The one of `all` whose `name` is `s`, for the `FromStr` of an enum chosen by name
/// (`--encoder`, `--unsup-schedule`); else a message naming `what` and every name.
pub fn parse_by_name<T: Copy, const N: usize>(
    s: &str,
    all: [T; N],
    name: fn(T) -> &'static str,
    what: &str,
) -> std::result::Result<T, String> {
    all.into_iter().find(|&e| name(e) == s).ok_or_else(|| format!("unknown {what} {s:?}; expected one of {}", all.map(name).join(", ")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_error_names_path_and_line() {
        let e = Error::format_at("calib.txt", 3, "expected 4 numbers, found 3");
        assert_eq!(e.to_string(), "calib.txt:3: expected 4 numbers, found 3");
        let e = Error::format("d.npy", "expected float32");
        assert_eq!(e.to_string(), "d.npy: expected float32");
    }
}
