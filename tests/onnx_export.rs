//! `model export --format onnx` end to end: the files read back as ONNX with the
//! documented inputs, outputs and metadata, and, where a Python with `onnxruntime`,
//! `onnx` and `numpy` is at hand (`INDOOR_GEONET_ONNX_PYTHON`, or tests/onnx/.venv made
//! by tests/onnx/venv.sh), ONNX Runtime reproduces `predict`'s depth within 1e-4
//! relative and the poses within 1e-5 absolute on a tiny and a ResNet-50 model, and
//! reports a failure on graphs made wrong on purpose. CI sets
//! `INDOOR_GEONET_REQUIRE_ONNX=1`, which turns a missing Python into a failure.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{bin, run_ok};

use onnx_protobuf::{Message, ModelProto};

/// The Python that runs tests/onnx/check_onnx.py, if there is one.
fn onnx_python() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let candidate = match std::env::var_os("INDOOR_GEONET_ONNX_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => root.join("tests/onnx/.venv/bin/python"),
    };
    let ok = Command::new(&candidate).args(["-c", "import onnxruntime, onnx, numpy"]).output().map(|o| o.status.success()).unwrap_or(false);
    if ok {
        return Some(candidate);
    }
    assert!(
        std::env::var_os("INDOOR_GEONET_REQUIRE_ONNX").is_none_or(|v| v == "0"),
        "INDOOR_GEONET_REQUIRE_ONNX is set but {} cannot import onnxruntime, onnx and numpy",
        candidate.display()
    );
    eprintln!("skipped the ONNX Runtime check: no Python with onnxruntime (run tests/onnx/venv.sh)");
    None
}

/// Runs the checker on an export folder: (passed, its output).
fn check(python: &Path, dir: &Path) -> (bool, String) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/onnx/check_onnx.py");
    let out = Command::new(python).arg(script).arg(dir).output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

/// A small deterministic generator for the perturbations.
struct Lcg(u64);
impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32) / (1u64 << 24) as f32
    }
}

/// Rewrites a checkpoint with batch-norm statistics and affine parameters away from
/// their initial values (so that folding them is exercised) and PoseNet's weights scaled
/// up (so that poses are far from zero and follow the images, and a wrong frame order
/// shows).
fn perturb_checkpoint(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    // Rewritten tensors no longer match the digest recorded at save: the file is
    // written as a checkpoint from before digests (it loads, with a note).
    let mut metadata = header.metadata().clone();
    if let Some(m) = metadata.as_mut() {
        m.remove(indoor_geonet::model::DIGEST_KEY);
    }
    let tensors = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut rng = Lcg(7);
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, view) in tensors.tensors() {
        assert_eq!(view.dtype(), safetensors::Dtype::F32, "{name}");
        let mut values: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        for v in values.iter_mut() {
            let u = rng.next();
            if name.ends_with("running_var") {
                *v = 0.5 + 1.5 * u;
            } else if name.ends_with("running_mean") || name.ends_with("beta") {
                *v = 0.2 * (u - 0.5);
            } else if name.ends_with("gamma") {
                *v = 0.7 + 0.6 * u;
            } else if name == "pose.lite.encoder.conv_stem.weight" {
                // The stacked stem starts with the same weights for every frame (blind to
                // their order until trained): made different per frame (and scaled as
                // the blocks' below).
                *v *= 2.45 * (0.5 + u);
            } else if name.contains("encoder.blocks.") || name.ends_with("encoder.conv_stem.weight") {
                // EfficientNet-Lite0's sixteen blocks shrink burn's Kaiming-uniform
                // activations layer by layer until the fixed batch-norm statistics alone
                // set the output: sqrt(6) keeps their scale, so the images drive it.
                *v *= 2.45;
            } else if name == "pose.pred.weight" {
                *v *= 10.0;
            } else if (name.starts_with("pose.convs.") && name.ends_with("conv.weight"))
                || (name.starts_with("pose.lite.") && !name.starts_with("pose.lite.encoder.") && name.ends_with("weight"))
            {
                // The images, not the batch-norm offsets, should drive PoseNet's output.
                *v *= 2.0;
            }
        }
        owned.push((name.to_string(), view.shape().to_vec(), values.iter().flat_map(|v| v.to_le_bytes()).collect()));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(n, shape, data)| (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data).unwrap()))
        .collect();
    let out = safetensors::serialize(views, metadata).unwrap();
    std::fs::write(path, out).unwrap();
}

fn fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name).to_string_lossy().to_string()
}

fn read_model(path: &Path) -> ModelProto {
    ModelProto::parse_from_bytes(&std::fs::read(path).unwrap()).unwrap()
}

fn write_model(path: &Path, model: &ModelProto) {
    std::fs::write(path, model.write_to_bytes().unwrap()).unwrap();
}

/// `[dims]` of a graph input or output, the batch axis as -1.
fn dims(info: &onnx_protobuf::ValueInfoProto) -> Vec<i64> {
    use onnx_protobuf::tensor_shape_proto::dimension::Value;
    let Some(onnx_protobuf::type_proto::Value::TensorType(t)) = &info.type_.value else { panic!("not a tensor") };
    t.shape.dim.iter().map(|d| if let Some(Value::DimValue(v)) = d.value { v } else { -1 }).collect()
}

/// Exports a perturbed fresh model of `encoder` and checks the files; with a Python, runs
/// ONNX Runtime on them and on two wrong graphs.
fn export_and_check(encoder: &str, snippet_len: usize, [h, w]: [usize; 2], imagenet: Option<&str>) {
    export_and_check_with(encoder, snippet_len, [h, w], imagenet, &[]);
}

/// [`export_and_check`] with more `model init` options.
fn export_and_check_with(encoder: &str, snippet_len: usize, [h, w]: [usize; 2], imagenet: Option<&str>, init_options: &[&str]) {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = tmp.path().join("model.safetensors");
    run_ok(
        bin()
            .args(["model", "init", "--encoder", encoder, "--snippet-len", &snippet_len.to_string()])
            .args(["--height", &h.to_string(), "--width", &w.to_string(), "--out"])
            .arg(&ckpt)
            .args(init_options)
            .args(imagenet.map(|f| vec!["--imagenet".to_string(), fixture(f)]).unwrap_or_default()),
    );
    perturb_checkpoint(&ckpt);
    // Distinct random images, so that a wrong frame order changes the poses by far more
    // than the tolerance (consecutive frames of a video are too alike to show it).
    let images = tmp.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    let mut rng = Lcg(11);
    for i in 0..2 * snippet_len {
        image::RgbImage::from_fn(w as u32, h as u32, |_, _| image::Rgb([0, 0, 0].map(|_: u8| (rng.next() * 255.0) as u8)))
            .save(images.join(format!("{i:02}.png")))
            .unwrap();
    }
    let out = tmp.path().join("onnx");
    let stderr = run_ok(
        bin()
            .args(["model", "export", "--format", "onnx", "--checkpoint"])
            .arg(&ckpt)
            .arg("--out")
            .arg(&out)
            .arg("--reference-images")
            .arg(&images),
    );
    assert!(stderr.contains("depth_net.onnx") && stderr.contains("2 snippets"), "{stderr}");

    let depth = read_model(&out.join("depth_net.onnx"));
    let pose = read_model(&out.join("pose_net.onnx"));
    for m in [&depth, &pose] {
        assert_eq!((m.ir_version, m.opset_import[0].version), (8, 17));
        let meta: HashMap<&str, &str> = m.metadata_props.iter().map(|p| (p.key.as_str(), p.value.as_str())).collect();
        assert_eq!(meta["input_height"], h.to_string());
        assert_eq!(meta["encoder"], encoder);
        assert!(meta["pose_convention"].contains("src_from_ref") && meta["input_range"].contains("[-1, 1]"));
        // No batch norm is left: the graphs hold only the folded convolutions.
        assert!(m.graph.node.iter().all(|n| n.op_type != "BatchNormalization"));
    }
    let normalised = depth.graph.node.iter().any(|n| n.op_type == "Div");
    assert_eq!(normalised, imagenet.is_some(), "ImageNet normalisation in the graph exactly when imported");
    let g = &depth.graph;
    assert_eq!((g.input[0].name.as_str(), dims(&g.input[0])), ("image", vec![-1, 3, h as i64, w as i64]));
    let outputs: Vec<(&str, Vec<i64>)> = g.output.iter().map(|o| (o.name.as_str(), dims(o))).collect();
    assert_eq!(outputs, vec![("disparity", vec![-1, 1, h as i64, w as i64]), ("depth", vec![-1, 1, h as i64, w as i64])]);
    let g = &pose.graph;
    assert_eq!(dims(&g.input[0]), vec![-1, snippet_len as i64, 3, h as i64, w as i64]);
    assert_eq!((g.output[0].name.as_str(), dims(&g.output[0])), ("pose", vec![-1, snippet_len as i64 - 1, 6]));
    let (shape, _) = indoor_geonet::io::read_npy_f32(&out.join("reference/frames.npy")).unwrap();
    assert_eq!(shape, vec![2, snippet_len, 3, h, w]);
    let (shape, pose_ref) = indoor_geonet::io::read_npy_f32(&out.join("reference/pose.npy")).unwrap();
    assert_eq!(shape, vec![2, snippet_len - 1, 6]);
    let largest = pose_ref.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(largest > 1e-3, "the perturbed PoseNet should move: largest |pose| {largest}");

    let Some(python) = onnx_python() else { return };
    let (ok, text) = check(&python, &out);
    assert!(ok, "ONNX Runtime disagrees with predict on the {encoder} model:\n{text}");
    eprintln!("{encoder}: {text}");

    // A wrong graph: PoseNet fed in time order, without moving the reference first.
    let mut wrong = pose.clone();
    let gather = wrong.graph.node.iter().find(|n| n.op_type == "Gather").unwrap().input[1].clone();
    let indices = wrong.graph.mut_or_insert_default().initializer.iter_mut().find(|t| t.name == gather).unwrap();
    indices.raw_data = (0..snippet_len as i64).flat_map(|i| i.to_le_bytes()).collect();
    write_model(&out.join("pose_net.onnx"), &wrong);
    let (ok, text) = check(&python, &out);
    assert!(!ok && text.contains("PoseNet pose_abs"), "a PoseNet with the frames out of order passed:\n{text}");
    // Caught with a margin: far beyond the tolerance, not just over it.
    let pose_abs: f64 = text.split("\"pose_abs\": ").nth(1).and_then(|t| t.split([',', '}']).next()).unwrap().parse().unwrap();
    assert!(pose_abs > 1e-4, "the wrong frame order moved the poses by only {pose_abs}:\n{text}");
    eprintln!("{encoder}, frames out of order: largest pose difference {pose_abs:.3e}");
    write_model(&out.join("pose_net.onnx"), &pose);

    // Another: the last decoder concatenation's inputs swapped (same channel count in
    // the tiny model, so the graph still runs).
    let mut wrong = depth.clone();
    let concat = wrong.graph.mut_or_insert_default().node.iter_mut().rev().find(|n| n.op_type == "Concat").unwrap();
    concat.input.swap(0, 1);
    let runs = encoder == "tiny";
    write_model(&out.join("depth_net.onnx"), &wrong);
    let (ok, text) = check(&python, &out);
    assert!(!ok, "a DepthNet with swapped concatenation inputs passed:\n{text}");
    if runs {
        assert!(text.contains("DepthNet depth_rel"), "{text}");
    }
}

#[test]
fn tiny_model_exports_and_onnx_runtime_agrees() {
    // With torchvision weights imported, so that the ImageNet input normalisation is in
    // the graph too.
    export_and_check("tiny", 3, [48, 64], Some("resnet_basic_state.safetensors"));
}

#[test]
fn resnet50_model_exports_and_onnx_runtime_agrees() {
    export_and_check("resnet50", 5, [144, 256], None);
}

#[test]
fn lite0_model_exports_and_onnx_runtime_agrees() {
    // EfficientNet-Lite0 in DepthNet and PoseNet: depthwise convolutions (`group`),
    // ReLU6 (`Clip`) and TensorFlow's "same" padding written as explicit pads.
    export_and_check_with("efficientnet-lite0", 3, [64, 96], None, &["--pose-encoder", "efficientnet-lite0"]);
}

#[test]
fn export_errors_name_the_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let out = bin()
        .args(["model", "export", "--checkpoint"])
        .arg(tmp.path().join("none.safetensors"))
        .arg("--out")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("none.safetensors"));
    let ckpt = common::init_tiny_checkpoint(&tmp.path().join("m.safetensors"), [32, 32]);
    let images = tmp.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    image::RgbImage::new(40, 30).save(images.join("a.png")).unwrap();
    let out = bin()
        .args(["model", "export", "--checkpoint"])
        .arg(&ckpt)
        .arg("--out")
        .arg(tmp.path().join("x"))
        .arg("--reference-images")
        .arg(&images)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("holds 1 PNG/JPEG images") && stderr.contains("needs 6"), "{stderr}");
    let out =
        bin().args(["model", "export", "--format", "tflite", "--checkpoint"]).arg(&ckpt).arg("--out").arg(tmp.path()).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn reference_images_from_a_folder_are_used() {
    let tmp = tempfile::tempdir().unwrap();
    let ckpt = common::init_tiny_checkpoint(&tmp.path().join("m.safetensors"), [32, 32]);
    let images = tmp.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    for i in 0..3u8 {
        // 64x64 images, resized by area to 32x32: every 2x2 block averages to one value.
        image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([(x * 4) as u8, (y * 4) as u8, 60 * i]))
            .save(images.join(format!("{i}.png")))
            .unwrap();
    }
    let out = tmp.path().join("x");
    run_ok(
        bin()
            .args(["model", "export", "--reference-snippets", "1", "--checkpoint"])
            .arg(&ckpt)
            .arg("--out")
            .arg(&out)
            .arg("--reference-images")
            .arg(&images),
    );
    let (shape, frames) = indoor_geonet::io::read_npy_f32(&out.join("reference/frames.npy")).unwrap();
    assert_eq!(shape, vec![1, 3, 3, 32, 32]);
    // Frame 2's blue channel: 120 / 255 * 2 - 1; frame 0's red at (0, 0): mean of 0 and 4.
    let blue = frames[2 * 3 * 32 * 32 + 2 * 32 * 32];
    assert!((blue - (120.0 / 255.0 * 2.0 - 1.0)).abs() < 1e-5, "{blue}");
    assert!((frames[0] - (2.0 / 255.0 * 2.0 - 1.0)).abs() < 1e-5, "{}", frames[0]);
}
