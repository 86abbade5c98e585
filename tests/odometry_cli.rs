//! End-to-end test of `indoor-geonet odometry` on a model trained for a few steps.

mod common;

use indoor_geonet::eval::read_tum_trajectory;
use indoor_geonet::train::{TrainInvocation, train};

#[test]
fn odometry_writes_tum_kitti_plot_and_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 24);
    let model = train(&common::fast_config(&data, &dir.path().join("run"), 3), &TrainInvocation::default()).unwrap().model_path;
    let seq = dir.path().join("seq0"); // 24 frames, written by tiny_dataset
    let out = dir.path().join("odo");
    let result = common::bin()
        .args(["odometry", "--stride", "2", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    // Every 2nd of 24 frames = 12; 3-frame snippets centred on 10 of them give 11 poses.
    let tum = read_tum_trajectory(&out.join("trajectory.tum")).unwrap();
    assert_eq!(tum.len(), 11);
    assert!((tum[0].1 - nalgebra::Matrix4::identity()).norm() < 1e-6, "the first pose is the identity");
    let kitti = std::fs::read_to_string(out.join("trajectory.kitti")).unwrap();
    assert_eq!(kitti.lines().count(), 11);
    for line in kitti.lines() {
        let v: Vec<f64> = line.split_whitespace().map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 12);
    }
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for key in ["ate_rmse_sim3", "rpe_trans_rmse", "rpe_rot_deg", "scale"] {
        assert!(metrics[key].as_f64().unwrap().is_finite(), "{key}");
    }
    let png = image::open(out.join("trajectory.png")).unwrap();
    assert_eq!((png.width(), png.height()), (560, 560));
    // The SVG twin is labelled: axes in metres, a legend, the ATE in the title.
    let texts = indoor_geonet::io::svg_texts(&std::fs::read_to_string(out.join("trajectory.svg")).unwrap());
    for label in ["x (m), right", "z (m), forward", "ground truth"] {
        assert!(texts.iter().any(|t| t == label), "{label} missing from {texts:?}");
    }
    assert!(texts.iter().any(|t| t.starts_with("camera trajectory, 11 poses: ATE")), "{texts:?}");

    // bf16 convolutions: the same trajectory to bf16's rounding.
    let half = dir.path().join("odo_bf16");
    let result = common::bin()
        .args(["odometry", "--stride", "2", "--precision", "bf16", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&seq)
        .arg("--out")
        .arg(&half)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let tum_half = read_tum_trajectory(&half.join("trajectory.tum")).unwrap();
    assert_eq!(tum_half.len(), tum.len());
    let extent = tum.iter().map(|(_, p)| p.fixed_view::<3, 1>(0, 3).norm()).fold(0f64, f64::max);
    for ((_, a), (_, b)) in tum.iter().zip(&tum_half) {
        assert!((a - b).norm() <= 1e-2 * extent.max(1e-3), "bf16 pose differs: {a} vs {b}");
    }

    // Too few frames for one snippet: a clear error.
    let short = common::bin()
        .args(["odometry", "--stride", "20", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(short.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&short.stderr).contains("at least 41"), "{}", String::from_utf8_lossy(&short.stderr));
}
