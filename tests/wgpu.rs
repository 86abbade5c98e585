//! burn's wgpu backend against the flex CPU backend (`--features wgpu` only; CI runs it
//! on Mesa's lavapipe, a Vulkan implementation on the CPU). `INDOOR_GEONET_TEST_DEVICE`
//! names the wgpu device (default `wgpu:cpu`, the software adapter; `wgpu` for a GPU).
//!
//! Tolerances: f32 on both sides, different summation orders (tiled GEMMs, shader
//! reductions), so results agree to rounding, not bit for bit: depth and loss terms to
//! 1e-4 relative, gradients to 1e-3 of the largest gradient.

mod common;

use std::path::Path;

use indoor_geonet::bench::compare_devices;
use indoor_geonet::device::DeviceSpec;

fn wgpu_spec() -> DeviceSpec {
    std::env::var("INDOOR_GEONET_TEST_DEVICE").ok().map(|s| s.parse().expect("INDOOR_GEONET_TEST_DEVICE")).unwrap_or(DeviceSpec::WgpuCpu)
}

/// `max |a_i - b_i|`, NaN where any difference is NaN (so that NaN fails a tolerance).
fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length differs");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, |m, d| if d.is_nan() || m.is_nan() { f32::NAN } else { m.max(d) })
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

#[test]
fn predictions_losses_gradients_and_checkpoints_agree_with_the_cpu() {
    let dir = tempfile::tempdir().unwrap();
    let (cpu, cpu_name) = DeviceSpec::Cpu.open().unwrap();
    let (gpu, gpu_name) = wgpu_spec().open().expect("a wgpu adapter (CI installs mesa-vulkan-drivers)");
    eprintln!("comparing {gpu_name} with {cpu_name}");
    let c = compare_devices((&cpu, &cpu_name), (&gpu, &gpu_name), [48, 64], 2, dir.path()).unwrap();
    eprintln!("{c:?}");
    assert!(c.depth_rel_diff < 1e-4, "depth differs by {}", c.depth_rel_diff);
    assert!(c.recon_rel_diff < 1e-4, "view synthesis differs by {}", c.recon_rel_diff);
    assert!(c.loss_rel_diff < 1e-4, "loss terms differ: {:?} vs {:?}", c.loss_reference, c.loss_other);
    assert!(c.gradient_rel_diff < 1e-3, "gradients differ by {} of the largest", c.gradient_rel_diff);
    assert!(c.gradients_compared > 10 && c.checkpoint_round_trip, "{c:?}");
}

/// `train --device`, then `predict` with the result on both devices.
#[test]
fn train_and_predict_run_on_wgpu() {
    let spec = wgpu_spec().to_string();
    let dir = tempfile::tempdir().unwrap();
    let (src, data, run) = (dir.path().join("src"), dir.path().join("data"), dir.path().join("run"));
    common::run_args_ok(&["synth", "--out", p(&src), "--frames", "12", "--width", "64", "--height", "48", "--samples", "1"]);
    common::run_args_ok(&["prepare", "--input", p(&src), "--out", p(&data), "--snippet-len", "3", "--height", "48", "--width", "64"]);
    let log = common::run_args_ok(&[
        "train",
        "--quiet",
        "--device",
        &spec,
        "--set",
        &format!("data={:?}", p(&data)),
        "--set",
        &format!("out_dir={:?}", p(&run)),
        "--set",
        "model.encoder=\"tiny\"",
        "--set",
        "model.snippet_len=3",
        "--set",
        "model.height=48",
        "--set",
        "model.width=64",
        "--set",
        "max_steps=2",
        "--set",
        "batch_size=2",
    ]);
    assert!(log.contains(&format!("device: {spec}")), "{log}");
    let model = run.join("model.safetensors");
    assert!(model.is_file(), "{log}");
    let frames = src.join("rgb");
    let (a, b) = (dir.path().join("pred_cpu"), dir.path().join("pred_gpu"));
    common::run_args_ok(&["predict", "--quiet", "--checkpoint", p(&model), "--input", p(&frames), "--out", p(&a), "--outputs", "npy"]);
    common::run_args_ok(&[
        "predict",
        "--quiet",
        "--device",
        &spec,
        "--checkpoint",
        p(&model),
        "--input",
        p(&frames),
        "--out",
        p(&b),
        "--outputs",
        "npy",
    ]);
    let mut compared = 0;
    for entry in std::fs::read_dir(&a).unwrap() {
        let name = entry.unwrap().file_name();
        let read = |d: &Path| indoor_geonet::io::read_depth_npy(&d.join(&name)).unwrap().data_m;
        let (x, y) = (read(&a), read(&b));
        let scale = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        let d = max_abs_diff(&x, &y);
        assert!(d <= 1e-4 * scale && scale.is_finite(), "{name:?}: depth differs by {d} of {scale}");
        compared += 1;
    }
    assert_eq!(compared, 12);
}

/// Bilinear sampling (the warp's one sampling step) on wgpu, with and without autodiff,
/// against the CPU.
#[test]
fn bilinear_sampling_agrees_with_the_cpu() {
    use burn::tensor::{Tensor, TensorData};
    let (cpu, _) = DeviceSpec::Cpu.open().unwrap();
    let (gpu, _) = wgpu_spec().open().unwrap();
    let (b, c, h, w) = (2, 3, 6, 9);
    let image: Vec<f32> = (0..b * c * h * w).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
    // Coordinates inside, across the border and outside.
    let pix: Vec<f32> = (0..b * 2 * h * w).map(|i| ((i * 53) % 113) as f32 / 10.0 - 1.3).collect();
    let run = |device: &burn::tensor::Device| {
        let img = Tensor::<4>::from_data(TensorData::new(image.clone(), [b, c, h, w]), device);
        let p = Tensor::<4>::from_data(TensorData::new(pix.clone(), [b, 2, h, w]), device);
        indoor_geonet::geometry::bilinear_sample_generic(img, p).into_data().try_into_vec_as::<f32>().unwrap()
    };
    let reference = run(&cpu);
    for (name, device) in [("plain", gpu.clone()), ("autodiff", gpu.clone().autodiff())] {
        let got = run(&device);
        let d = max_abs_diff(&reference, &got);
        assert!(d < 1e-5, "{name}: differs by {d}: {:?} vs {:?}", &reference[..8], &got[..8]);
    }
}

/// `train --devices cpu,WGPU`: each batch split over the CPU and the wgpu device, the
/// run checkpointed, resumed on the CPU alone, and the reverse (a CPU run resumed on both).
#[test]
fn training_over_two_devices_resumes_on_one_and_the_reverse() {
    let spec = wgpu_spec().to_string();
    let both = format!("cpu,{spec}");
    let dir = tempfile::tempdir().unwrap();
    let (src, data) = (dir.path().join("src"), dir.path().join("data"));
    common::run_args_ok(&["synth", "--out", p(&src), "--frames", "12", "--width", "64", "--height", "48", "--samples", "1"]);
    common::run_args_ok(&["prepare", "--input", p(&src), "--out", p(&data), "--snippet-len", "3", "--height", "48", "--width", "64"]);
    let train = |run: &Path, devices: &[&str], steps: u64, resume: bool| {
        let mut args: Vec<String> = vec!["train".into(), "--quiet".into()];
        args.extend(devices.iter().map(|s| s.to_string()));
        for set in [
            format!("data={:?}", p(&data)),
            format!("out_dir={:?}", p(run)),
            "model.encoder=\"tiny\"".into(),
            "model.snippet_len=3".into(),
            "model.height=48".into(),
            "model.width=64".into(),
            format!("max_steps={steps}"),
            "batch_size=3".into(),
            "checkpoint_every=1".into(),
            "log_every=1".into(),
        ] {
            args.extend(["--set".into(), set]);
        }
        if resume {
            args.push("--resume".into());
        }
        common::run_args_ok(&args)
    };
    let steps_logged = |run: &Path| -> Vec<u64> {
        std::fs::read_to_string(run.join("log.jsonl"))
            .unwrap()
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|v| v["kind"] == "train")
            .map(|v| v["step"].as_u64().unwrap())
            .collect()
    };
    let run = dir.path().join("two_then_one");
    let log = train(&run, &["--devices", &both], 2, false);
    assert!(log.matches("device: ").count() >= 2, "both devices named: {log}");
    let log = train(&run, &["--device", "cpu"], 4, true);
    assert!(log.contains("trained 4 steps"), "{log}");
    assert_eq!(steps_logged(&run), vec![1, 2, 3, 4]);
    // The two-device steps record their split (a batch of 3: 2 and 1), the one-device ones none.
    let parts: Vec<serde_json::Value> = std::fs::read_to_string(run.join("log.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["kind"] == "train")
        .map(|v| v["device_parts"].clone())
        .collect();
    assert_eq!(parts, vec![serde_json::json!([2, 1]), serde_json::json!([2, 1]), serde_json::Value::Null, serde_json::Value::Null]);
    let run = dir.path().join("one_then_two");
    train(&run, &["--device", "cpu"], 2, false);
    let log = train(&run, &["--devices", &both], 4, true);
    assert!(log.contains("trained 4 steps"), "{log}");
    assert_eq!(steps_logged(&run), vec![1, 2, 3, 4]);
    assert!(run.join("model.safetensors").is_file());
}
