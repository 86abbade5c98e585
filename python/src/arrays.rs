//! numpy arrays as the library's types: images, depth maps and poses from the bytes of
//! C-ordered arrays (the Python side checks dtype and shape first), results back as
//! bytes.

use indoor_geonet::io::{DepthMap, RgbImage};
use nalgebra::Matrix4;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// `count` images of `height x width x 3` (interleaved RGB, C order) as the library's
/// planar images in [0, 1]: `kind` "u8" values divided by 255 (as decoding a PNG does),
/// "f32" values as they are.
pub fn images(data: &[u8], kind: &str, [count, height, width]: [usize; 3]) -> PyResult<Vec<RgbImage>> {
    let n = height * width;
    let values: Vec<f32> = match kind {
        "u8" => data.iter().map(|&v| v as f32 / 255.0).collect(),
        "f32" => bytemuck::pod_collect_to_vec(data),
        other => return Err(PyValueError::new_err(format!("image kind must be \"u8\" or \"f32\", found {other:?}"))),
    };
    if values.len() != count * n * 3 {
        return Err(PyValueError::new_err(format!("{} values for {count} images of {height}x{width}x3", values.len())));
    }
    Ok(values
        .chunks(3 * n)
        .map(|hwc| {
            let mut planar = vec![0f32; 3 * n];
            for (i, px) in hwc.chunks(3).enumerate() {
                for c in 0..3 {
                    planar[c * n + i] = px[c];
                }
            }
            RgbImage { width, height, data: planar }
        })
        .collect())
}

/// `count` float32 maps of `height x width` (metres) from their bytes.
pub fn depth_maps(data: &[u8], [count, height, width]: [usize; 3]) -> PyResult<Vec<DepthMap>> {
    let values: Vec<f32> = bytemuck::pod_collect_to_vec(data);
    if values.len() != count * height * width {
        return Err(PyValueError::new_err(format!("{} depth values for {count} maps of {height}x{width}", values.len())));
    }
    Ok(values.chunks(height * width).map(|m| DepthMap { width, height, data_m: m.to_vec() }).collect())
}

/// 4x4 matrices (row-major float64, one after another) from their bytes.
pub fn matrices(data: &[u8]) -> PyResult<Vec<Matrix4<f64>>> {
    let values: Vec<f64> = bytemuck::pod_collect_to_vec(data);
    if !values.len().is_multiple_of(16) {
        return Err(PyValueError::new_err(format!("{} values are not a whole number of 4x4 matrices", values.len())));
    }
    Ok(values.chunks(16).map(Matrix4::from_row_slice).collect())
}

/// `matrices` as row-major float64 bytes.
pub fn matrix_bytes<'py>(py: Python<'py>, matrices: &[Matrix4<f64>]) -> Bound<'py, PyBytes> {
    let values: Vec<f64> = matrices.iter().flat_map(|m| m.transpose().as_slice().to_vec()).collect();
    PyBytes::new(py, bytemuck::cast_slice(&values))
}

/// float32 values as bytes.
pub fn f32_bytes<'py>(py: Python<'py>, values: &[f32]) -> Bound<'py, PyBytes> {
    PyBytes::new(py, bytemuck::cast_slice(values))
}

/// The image file at `path` (PNG or JPEG) decoded as the command line decodes it
/// (a truncated file is an error): 8-bit RGB `[height, width, 3]` bytes, height, width.
#[pyfunction]
pub fn read_image(py: Python<'_>, path: std::path::PathBuf) -> PyResult<(Bound<'_, PyBytes>, usize, usize)> {
    let img = crate::errors::guarded(py, || indoor_geonet::io::read_rgb(&path))?;
    let n = img.width * img.height;
    // The decoder's 8-bit values v became v / 255 in f32; times 255 rounds back to v.
    let interleaved: Vec<u8> =
        (0..n).flat_map(|i| (0..3).map(move |c| (i, c))).map(|(i, c)| (img.data[c * n + i] * 255.0).round() as u8).collect();
    Ok((PyBytes::new(py, &interleaved), img.height, img.width))
}
