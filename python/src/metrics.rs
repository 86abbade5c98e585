//! The evaluation's metrics and point clouds on arrays: the functions `eval depth`,
//! `eval trajectory` and `predict --outputs ply` run, on data from Python.

use std::path::{Path, PathBuf};

use indoor_geonet::eval::{Crop, DepthEvalOptions, DepthStack, evaluate_depth_files, score_paired_trajectory};
use indoor_geonet::geometry::Intrinsics;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::arrays::{depth_maps, f32_bytes, images, matrices};
use crate::errors::guarded;

/// Eigen et al.'s depth metrics of `pred` against `gt` (float32 maps, metres; `shape`s
/// `[count, height, width]`, the predictions resized to the ground truth's size where
/// they differ), as `eval depth --json` prints them: `{"metrics": {...}, "count": N,
/// "skipped": [...]}`.
#[pyfunction]
#[pyo3(signature = (pred, pred_shape, gt, gt_shape, median_scaling, min_depth, max_depth, crop))]
pub fn evaluate_depth(
    py: Python<'_>,
    pred: &[u8],
    pred_shape: [usize; 3],
    gt: &[u8],
    gt_shape: [usize; 3],
    median_scaling: bool,
    min_depth: f64,
    max_depth: f64,
    crop: &str,
) -> PyResult<String> {
    let crop = match crop {
        "none" => Crop::None,
        "garg" => Crop::Garg,
        "eigen-nyu" => Crop::EigenNyu,
        other => return Err(PyValueError::new_err(format!("crop: expected \"none\", \"garg\" or \"eigen-nyu\", found {other:?}"))),
    };
    let options = DepthEvalOptions { min_depth_m: min_depth, max_depth_m: max_depth, median_scaling };
    let stack = |maps: Vec<_>, name: &str| {
        let sources = (0..maps.len()).map(|i| format!("{name}[{i}]")).collect();
        DepthStack { maps, sources }
    };
    let (p, g) = (stack(depth_maps(pred, pred_shape)?, "pred"), stack(depth_maps(gt, gt_shape)?, "gt"));
    let report = guarded(py, || {
        options.validate()?;
        evaluate_depth_files(&p, &g, &options, crop, Path::new("pred"))
    })?;
    Ok(serde_json::to_string(&report).expect("serialises"))
}

/// Full-trajectory ATE and RPE of camera-to-world poses already paired (float64
/// `[N, 4, 4]` each), as `eval trajectory --json` prints them.
#[pyfunction]
pub fn evaluate_trajectory(py: Python<'_>, pred: &[u8], gt: &[u8], with_scale: bool, delta: usize) -> PyResult<String> {
    let (p, g) = (matrices(pred)?, matrices(gt)?);
    let scores = guarded(py, || score_paired_trajectory(&p, &g, with_scale, delta))?;
    Ok(serde_json::to_string(&scores).expect("serialises"))
}

/// `eval trajectory --json` on two TUM files (poses paired by timestamp within 20 ms).
#[pyfunction]
pub fn evaluate_trajectory_files(py: Python<'_>, pred: PathBuf, gt: PathBuf, with_scale: bool, delta: usize) -> PyResult<String> {
    let scores = guarded(py, || indoor_geonet::eval::evaluate_trajectory_files(&pred, &gt, with_scale, delta))?;
    Ok(serde_json::to_string(&scores).expect("serialises"))
}

/// The coloured point cloud of an image (`[height, width, 3]` bytes of `kind`) and its
/// depth map (float32 `[height, width]`, metres) through the intrinsics `(fx, fy, cx,
/// cy)` (pixels), every pixel with a depth in (0, `max_depth`]: points float32 `[M, 3]`
/// in the camera frame (x right, y down, z forward, metres) and colours uint8 `[M, 3]`.
#[pyfunction]
#[pyo3(signature = (image, kind, height, width, depth, intrinsics, max_depth))]
pub fn point_cloud<'py>(
    py: Python<'py>,
    image: &[u8],
    kind: &str,
    height: usize,
    width: usize,
    depth: &[u8],
    intrinsics: [f64; 4],
    max_depth: f32,
) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>)> {
    if !(max_depth.is_finite() && max_depth > 0.0) {
        return Err(PyValueError::new_err(format!("max_depth: must be a positive number of metres, found {max_depth}")));
    }
    let [fx, fy, cx, cy] = intrinsics;
    let k = Intrinsics::new(fx, fy, cx, cy);
    let img = images(image, kind, [1, height, width])?.remove(0);
    let d = depth_maps(depth, [1, height, width])?.remove(0);
    let cloud = guarded(py, || Ok(indoor_geonet::infer::point_cloud(&d, &img, &k, max_depth)))?;
    let points: Vec<f32> = cloud.points.concat();
    let colours: Vec<u8> = cloud.colours.concat();
    Ok((f32_bytes(py, &points), PyBytes::new(py, &colours)))
}

/// The intrinsics `(fx, fy, cx, cy)` `predict` assumes for an image of `width x height`
/// pixels without any: a horizontal field of view of
/// [`indoor_geonet::infer::ASSUMED_HFOV_DEG`].
#[pyfunction]
pub fn assumed_intrinsics(width: usize, height: usize) -> (f64, f64, f64, f64) {
    let k = Intrinsics::from_hfov(width, height, indoor_geonet::infer::ASSUMED_HFOV_DEG);
    (k.fx, k.fy, k.cx, k.cy)
}
