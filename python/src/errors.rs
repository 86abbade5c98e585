//! The library's errors as Python exceptions, and panics caught at the boundary.

use std::panic::{AssertUnwindSafe, catch_unwind};

use indoor_geonet::Error;
use pyo3::exceptions::{PyFileNotFoundError, PyKeyboardInterrupt, PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

pyo3::create_exception!(
    _native,
    IndoorGeonetError,
    PyRuntimeError,
    "An error of the indoor-geonet library: a file's content not what its format needs, training that diverged, or an internal error (the message says which)."
);

/// `e` as the Python exception that fits it: a missing file `FileNotFoundError`, other
/// I/O `OSError`, an invalid option or field `ValueError`, a stop on request
/// `KeyboardInterrupt`, the rest [`IndoorGeonetError`]; the message is the library's.
pub fn to_py(e: Error) -> PyErr {
    let message = e.to_string();
    match &e {
        Error::Io { source, .. } if source.kind() == std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(message),
        Error::Io { .. } => PyOSError::new_err(message),
        Error::Invalid { .. } => PyValueError::new_err(message),
        Error::Interrupted { .. } => PyKeyboardInterrupt::new_err(message),
        _ => IndoorGeonetError::new_err(message),
    }
}

/// A panic's payload as an exception (the library panics only on a broken invariant).
pub fn panic_to_py(payload: Box<dyn std::any::Any + Send>) -> PyErr {
    let text = payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "(no message)".into());
    IndoorGeonetError::new_err(format!("internal error in indoor-geonet (a panic; please report it): {text}"))
}

/// Runs `f` with the GIL released, its panic (if any) and error turned into exceptions.
pub fn guarded<T: Send>(py: Python<'_>, f: impl FnOnce() -> indoor_geonet::Result<T> + Send) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(f))).map_err(panic_to_py)?.map_err(to_py)
}
