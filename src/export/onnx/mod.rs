//! DepthNet and PoseNet as ONNX graphs (opset 17, IR version 8), batch norms folded, for
//! ONNX Runtime, TensorRT, OpenVINO and the like.
//!
//! Both graphs take images as float32 NCHW RGB in [-1, 1] (`2 * value / 255 - 1`, after
//! an area resize to the trained `H x W`, as `predict` does), with a dynamic batch axis
//! named `batch` and the trained input size fixed:
//! - `depth_net.onnx`: `image [batch, 3, H, W]` -> `disparity [batch, 1, H, W]` (1 / model
//!   unit) and `depth [batch, 1, H, W]` (`1 / disparity`, model units: metres for a
//!   weakly supervised model) at full resolution;
//! - `pose_net.onnx`: `frames [batch, N, 3, H, W]` (a snippet in time order; the reference
//!   is frame `N / 2`) -> `pose [batch, N - 1, 6]`, `[tx, ty, tz, rx, ry, rz]` of each other
//!   frame's `src_from_ref` in time order (the transform taking points from the reference
//!   camera's frame to that frame's camera frame; model units and radians,
//!   `R = Rx(rx) Ry(ry) Rz(rz)`).
//!
//! The same text is written into each file's `metadata_props` ([`metadata`]).

mod builder;
mod networks;

pub use builder::{BATCH_DIM, nearest_index_map};

use onnx_protobuf::{ModelProto, OperatorSetIdProto, StringStringEntryProto};

use crate::model::{CheckpointMeta, GeoNetModel};

/// The ONNX operator set the graphs are written for.
pub const OPSET: i64 = 17;
/// The ONNX IR version of the files (8: ONNX 1.10 and later read them).
pub const IR_VERSION: i64 = 8;
/// Input name of DepthNet's graph.
pub const DEPTH_INPUT: &str = "image";
/// Input name of PoseNet's graph.
pub const POSE_INPUT: &str = "frames";

/// The two exported graphs.
pub struct OnnxModels {
    /// DepthNet: `image` -> `disparity`, `depth`.
    pub depth: ModelProto,
    /// PoseNet: `frames` -> `pose`.
    pub pose: ModelProto,
}

/// Both networks of `model` (with the configuration and provenance in `meta`) as ONNX
/// models; batch norms are folded here (the model may be folded already or not).
pub fn onnx_models(model: &GeoNetModel, meta: &CheckpointMeta) -> OnnxModels {
    let folded = model.fold();
    let config = &meta.model;
    let depth = networks::depth_graph(&folded.depth, config);
    let pose = networks::pose_graph(&folded.pose, config);
    let common = metadata(meta);
    let wrap = |graph, doc: &str, extra: Vec<(&str, String)>| {
        let mut m = ModelProto::new();
        m.ir_version = IR_VERSION;
        let mut opset = OperatorSetIdProto::new();
        opset.version = OPSET;
        m.opset_import.push(opset);
        m.producer_name = "indoor-geonet".to_string();
        m.producer_version = env!("CARGO_PKG_VERSION").to_string();
        m.model_version = meta.step as i64;
        m.doc_string = doc.to_string();
        m.graph = protobuf::MessageField::some(graph);
        for (key, value) in common.iter().cloned().chain(extra.into_iter().map(|(k, v)| (k.to_string(), v))) {
            let mut e = StringStringEntryProto::new();
            e.key = key;
            e.value = value;
            m.metadata_props.push(e);
        }
        m
    };
    let (h, w, n) = (config.height, config.width, config.snippet_len);
    OnnxModels {
        depth: wrap(
            depth,
            "Indoor GeoNet DepthNet: disparity and depth at full resolution from one image.",
            vec![
                ("input", format!("{DEPTH_INPUT}: float32 [batch, 3, {h}, {w}], NCHW RGB in [-1, 1]")),
                (
                    "outputs",
                    format!(
                        "disparity: float32 [batch, 1, {h}, {w}], 1 / model unit; depth: float32 [batch, 1, {h}, {w}] = 1 / disparity, model units"
                    ),
                ),
            ],
        ),
        pose: wrap(
            pose,
            "Indoor GeoNet PoseNet: the relative camera motion of a snippet.",
            vec![
                (
                    "input",
                    format!(
                        "{POSE_INPUT}: float32 [batch, {n}, 3, {h}, {w}], a snippet in time order, NCHW RGB in [-1, 1]; the reference is frame {}",
                        n / 2
                    ),
                ),
                (
                    "outputs",
                    format!(
                        "pose: float32 [batch, {}, 6], [tx, ty, tz, rx, ry, rz] of src_from_ref for each other frame in time order",
                        n - 1
                    ),
                ),
            ],
        ),
    }
}

/// The key-value metadata both files carry: input convention, units, pose convention,
/// architecture and provenance.
pub fn metadata(meta: &CheckpointMeta) -> Vec<(String, String)> {
    let c = &meta.model;
    let pairs = [
        ("input_layout", "NCHW, RGB, float32".to_string()),
        (
            "input_range",
            "[-1, 1]: 2 * value / 255 - 1 of 8-bit RGB, after an area (box-filter) resize to input_height x input_width".to_string(),
        ),
        ("input_height", c.height.to_string()),
        ("input_width", c.width.to_string()),
        ("batch", "dynamic (the first axis, named batch)".to_string()),
        (
            "depth_units",
            "model units: metres for a weakly supervised model (training_mode wsup, or init_metric_scale); an unsupervised model's depth has an unknown scale (median-scale it)".to_string(),
        ),
        (
            "pose_convention",
            "src_from_ref: p_src = R p_ref + t for points in camera frames (x right, y down, z forward); [tx, ty, tz] in model units, [rx, ry, rz] in radians, R = Rx(rx) Ry(ry) Rz(rz), angles clipped to [-pi, pi]".to_string(),
        ),
        ("snippet_len", c.snippet_len.to_string()),
        ("reference_frame", (c.snippet_len / 2).to_string()),
        ("encoder", c.depth.encoder.to_string()),
        ("disp_scale", c.depth.disp_scale.to_string()),
        ("min_disp", c.depth.min_disp.to_string()),
        ("training_mode", meta.training_mode.clone()),
        ("step", meta.step.to_string()),
    ];
    pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
}

#[cfg(test)]
mod tests;
