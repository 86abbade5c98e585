//! `model export`: a checkpoint's networks as ONNX files, with a reference set (inputs
//! and this program's outputs for them) that any ONNX runtime can be checked against.
//!
//! The folder it writes:
//! - `depth_net.onnx`, `pose_net.onnx` (see [`onnx`] for their inputs,
//!   outputs and conventions);
//! - `reference/frames.npy`: float32 `[S, N, 3, H, W]`, S snippets of N frames in time
//!   order, prepared as `predict` prepares an image (area resize to H x W, `2 v - 1`);
//! - `reference/disparity.npy`, `reference/depth.npy`: float32 `[S, N, 1, H, W]`,
//!   DepthNet's full-resolution outputs for every frame, computed by this program's
//!   inference network (the one `predict` runs, batch norms folded, f32);
//! - `reference/pose.npy`: float32 `[S, N - 1, 6]`, PoseNet's output for each snippet.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use protobuf::Message;

pub mod onnx;
use onnx::{OnnxModels, onnx_models};

use crate::data::synth::{SynthConfig, SynthSequence};
use crate::error::{Error, Result};
use crate::infer::{network_input, predict_poses};
use crate::io::{RgbImage, list_files, read_rgb, write_atomic, write_npy_f32};
use crate::model::{CheckpointMeta, GeoNetModel, Precision, load_checkpoint};

/// File name of the exported DepthNet.
pub const DEPTH_FILE: &str = "depth_net.onnx";
/// File name of the exported PoseNet.
pub const POSE_FILE: &str = "pose_net.onnx";
/// Folder of the reference set, under the export folder.
pub const REFERENCE_DIR: &str = "reference";

/// Where the reference set's images come from.
#[derive(Debug, Clone)]
pub enum ReferenceImages {
    /// Frames of the built-in synthetic corridor (seed 0), rendered at the model's size,
    /// every third frame (0.1 s apart).
    Synthetic,
    /// The first `S x N` images of a folder (sorted by name), read as `predict` reads them.
    Folder(PathBuf),
}

/// What [`export_onnx`] wrote.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    /// The files written, in order.
    pub files: Vec<PathBuf>,
    /// Sizes of the two ONNX files, bytes.
    pub onnx_bytes: [usize; 2],
    /// Snippets in the reference set.
    pub snippets: usize,
}

/// Exports `checkpoint` into `out` (created if missing): both ONNX files and a reference
/// set of `snippets` snippets from `images`. Every file is written atomically.
pub fn export_onnx(checkpoint: &Path, out: &Path, images: &ReferenceImages, snippets: usize) -> Result<ExportSummary> {
    if snippets == 0 {
        return Err(Error::invalid("--reference-snippets", "must be at least 1"));
    }
    let device = Device::flex();
    let (model, meta) = load_checkpoint(checkpoint, &device, None)?;
    let model = model.valid().for_inference(Precision::F32);
    // The reference set first: bad images are reported before anything is written.
    let reference = reference_arrays(&model, &meta, images, snippets, &device)?;
    let OnnxModels { depth, pose } = onnx_models(&model, &meta);
    std::fs::create_dir_all(out.join(REFERENCE_DIR)).map_err(|e| Error::io(out.join(REFERENCE_DIR), e))?;
    let mut files = Vec::new();
    let mut onnx_bytes = [0; 2];
    for (i, (name, proto)) in [(DEPTH_FILE, &depth), (POSE_FILE, &pose)].into_iter().enumerate() {
        let path = out.join(name);
        let bytes = proto.write_to_bytes().map_err(|e| Error::invalid(name, format!("ONNX serialisation failed: {e}")))?;
        write_atomic(&path, |w| w.write_all(&bytes))?;
        onnx_bytes[i] = bytes.len();
        files.push(path);
    }
    for (name, shape, data) in reference {
        let path = out.join(REFERENCE_DIR).join(name);
        write_npy_f32(&path, &shape, &data)?;
        files.push(path);
    }
    Ok(ExportSummary { files, onnx_bytes, snippets })
}

/// The reference set's arrays (file name, shape, values): inputs, and this program's
/// outputs for them.
fn reference_arrays(
    model: &GeoNetModel,
    meta: &CheckpointMeta,
    images: &ReferenceImages,
    snippets: usize,
    device: &Device,
) -> Result<Vec<(&'static str, Vec<usize>, Vec<f32>)>> {
    let (h, w, n) = (meta.model.height, meta.model.width, meta.model.snippet_len);
    let frames: Vec<Vec<f32>> = reference_images(images, snippets, n, [h, w])?.iter().map(|img| network_input(img, h, w)).collect();
    let flat: Vec<f32> = frames.concat();
    let all = Tensor::<4>::from_data(TensorData::new(flat.clone(), [snippets * n, 3, h, w]), device);
    let disparity = model.depth.forward(all.clone()).swap_remove(0);
    let depth = crate::geometry::disp_to_depth(disparity.clone());
    let mut poses = Vec::new();
    for s in 0..snippets {
        let snippet: Vec<Tensor<4>> = (0..n).map(|i| all.clone().narrow(0, s * n + i, 1)).collect();
        let (_, vecs) = predict_poses(model, &snippet);
        poses.extend(to_f32(vecs.reshape([n - 1, 6])));
    }
    Ok(vec![
        ("frames.npy", vec![snippets, n, 3, h, w], flat),
        ("disparity.npy", vec![snippets, n, 1, h, w], to_f32(disparity)),
        ("depth.npy", vec![snippets, n, 1, h, w], to_f32(depth)),
        ("pose.npy", vec![snippets, n - 1, 6], poses),
    ])
}

fn to_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("float tensor")
}

/// The `snippets x n` images of the reference set.
fn reference_images(images: &ReferenceImages, snippets: usize, n: usize, [h, w]: [usize; 2]) -> Result<Vec<RgbImage>> {
    let count = snippets * n;
    match images {
        ReferenceImages::Synthetic => {
            // Three frames apart (0.1 s at 30 Hz): a snippet with visible motion.
            let config = SynthConfig { frames: 3 * count, width: w, height: h, ..SynthConfig::default() };
            let seq = SynthSequence::new(config)?;
            Ok((0..count).map(|i| seq.render(3 * i).0).collect())
        }
        ReferenceImages::Folder(dir) => {
            let files = if dir.is_file() { vec![dir.clone()] } else { list_files(dir, &["png", "jpg", "jpeg"])? };
            if files.len() < count {
                return Err(Error::invalid(
                    "--reference-images",
                    format!(
                        "{} holds {} PNG/JPEG images; the reference set needs {count} ({snippets} snippets of the model's {n} frames)",
                        dir.display(),
                        files.len(),
                    ),
                ));
            }
            files[..count].iter().map(|p| read_rgb(p)).collect()
        }
    }
}
