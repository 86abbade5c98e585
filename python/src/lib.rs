//! `indoor_geonet._native`: the Rust library's functions for the Python package
//! (python/indoor_geonet), which checks and converts numpy arrays and gives the API its
//! shape. Arrays cross the boundary as `bytes` with their shape (C order); every error
//! is a Python exception carrying the library's message, and a panic becomes
//! [`errors::IndoorGeonetError`] rather than unwinding into Python.

mod arrays;
mod errors;
mod jobs;
mod metrics;
mod model;

use pyo3::prelude::*;

/// The library's version.
#[pyfunction]
fn version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

/// The module's contents.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("IndoorGeonetError", m.py().get_type::<errors::IndoorGeonetError>())?;
    m.add_class::<model::NativeModel>()?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    m.add_function(wrap_pyfunction!(arrays::read_image, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::point_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::assumed_intrinsics, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::evaluate_depth, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::evaluate_trajectory, m)?)?;
    m.add_function(wrap_pyfunction!(metrics::evaluate_trajectory_files, m)?)?;
    m.add_function(wrap_pyfunction!(jobs::prepare, m)?)?;
    m.add_function(wrap_pyfunction!(jobs::train, m)?)?;
    m.add_function(wrap_pyfunction!(jobs::experiment, m)?)?;
    Ok(())
}
