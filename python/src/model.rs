//! A checkpoint loaded for inference: depth, poses and trajectories of images.

use std::path::PathBuf;

use indoor_geonet::infer::{depth_of_image, load_inference_model, odometry_of_frames, poses_of_snippets};
use indoor_geonet::model::{CheckpointMeta, GeoNetModel, Precision};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::arrays::{f32_bytes, images, matrix_bytes};
use crate::errors::guarded;

/// A checkpoint's networks ready for inference (batch norms folded), on one device.
#[pyclass(module = "indoor_geonet._native", frozen)]
pub struct NativeModel {
    model: GeoNetModel,
    meta: CheckpointMeta,
    device: burn::tensor::Device,
    device_name: String,
}

#[pymethods]
impl NativeModel {
    /// Loads the checkpoint at `path` on `device` (cpu, wgpu, wgpu:N, ...) with the
    /// convolutions at `precision` (f32 or bf16), as `predict` loads it.
    #[staticmethod]
    fn load(py: Python<'_>, path: PathBuf, device: &str, precision: &str) -> PyResult<Self> {
        let spec: indoor_geonet::device::DeviceSpec = device.parse().map_err(|e: String| PyValueError::new_err(format!("device: {e}")))?;
        let precision = match precision {
            "f32" => Precision::F32,
            "bf16" => Precision::Bf16,
            other => return Err(PyValueError::new_err(format!("precision: expected \"f32\" or \"bf16\", found {other:?}"))),
        };
        guarded(py, move || {
            let (device, device_name) = spec.open()?;
            let (model, meta) = load_inference_model(&path, &device, precision)?;
            Ok(Self { model, meta, device, device_name })
        })
    }

    /// The checkpoint's metadata (architecture, input size, snippet length, training
    /// mode, steps) as JSON, as the checkpoint's header holds it.
    #[getter]
    fn meta_json(&self) -> String {
        serde_json::to_string(&self.meta).expect("checkpoint metadata serialises")
    }

    /// The device the model runs on, in words.
    #[getter]
    fn device_name(&self) -> String {
        self.device_name.clone()
    }

    /// DepthNet's metric depth (float32 `[count, height, width]`, metres) of `count`
    /// images given as `[count, height, width, 3]` bytes of `kind` ("u8" or "f32").
    fn predict_depth<'py>(&self, py: Python<'py>, data: &[u8], kind: &str, shape: [usize; 3]) -> PyResult<Bound<'py, PyBytes>> {
        let imgs = images(data, kind, shape)?;
        let size = [self.meta.model.height, self.meta.model.width];
        let depth: Vec<f32> =
            guarded(py, || Ok(imgs.iter().flat_map(|img| depth_of_image(&self.model, img, size, &self.device).data_m).collect()))?;
        Ok(f32_bytes(py, &depth))
    }

    /// PoseNet's `src_from_ref` transforms (float64 `[batch, N-1, 4, 4]`) of `batch`
    /// snippets of N frames given as `[batch * N, height, width, 3]` bytes.
    fn predict_poses<'py>(&self, py: Python<'py>, data: &[u8], kind: &str, shape: [usize; 4]) -> PyResult<Bound<'py, PyBytes>> {
        let [batch, frames, height, width] = shape;
        let n = self.meta.model.snippet_len;
        if frames != n {
            return Err(PyValueError::new_err(format!("frames: the model's snippets have {n} frames, found {frames} per snippet")));
        }
        let imgs = images(data, kind, [batch * frames, height, width])?;
        let snippets: Vec<Vec<_>> = imgs.chunks(n).map(<[_]>::to_vec).collect();
        let size = [self.meta.model.height, self.meta.model.width];
        let poses = guarded(py, || Ok(poses_of_snippets(&self.model, &snippets, size, &self.device)))?;
        Ok(matrix_bytes(py, &poses.concat()))
    }

    /// Visual odometry as `indoor-geonet odometry` runs it on a recording's frames
    /// ([`odometry_of_frames`]): every `stride`-th of `count` frames, PoseNet's motion
    /// between consecutive centres of its snippets chained. Returns the camera-to-world
    /// poses (float64 `[M, 4, 4]`, the first camera the world).
    fn odometry<'py>(&self, py: Python<'py>, data: &[u8], kind: &str, shape: [usize; 3], stride: usize) -> PyResult<Bound<'py, PyBytes>> {
        if stride == 0 {
            return Err(PyValueError::new_err("stride: must be at least 1"));
        }
        let (n, h, w) = (self.meta.model.snippet_len, self.meta.model.height, self.meta.model.width);
        let needed = (n - 1) * stride + 1;
        if shape[0] < needed {
            return Err(PyValueError::new_err(format!(
                "frames: {} frames; at least {needed} are needed for {n}-frame snippets with stride {stride}",
                shape[0]
            )));
        }
        let imgs = images(data, kind, shape)?;
        let odometry =
            guarded(py, || odometry_of_frames(&self.model, shape[0], &|i| Ok(imgs[i].clone()), n, stride, [h, w], &self.device))?;
        Ok(matrix_bytes(py, &odometry.world_from_cam))
    }
}
