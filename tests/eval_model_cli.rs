//! End-to-end test of `indoor-geonet eval model` on a model trained for a few steps.

mod common;

use indoor_geonet::train::{TrainInvocation, train};

#[test]
fn eval_model_reports_depth_pose_and_reconstruction() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 24);
    let model = train(&common::fast_config(&data, &dir.path().join("run"), 3), &TrainInvocation::default()).unwrap().model_path;
    let out = common::bin().args(["eval", "model", "--json", "--checkpoint"]).arg(&model).arg("--data").arg(&data).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(v["depth_count"].as_u64().unwrap() > 0);
    assert_eq!(v["depth_count"], v["pose_count"]);
    for key in ["rmse", "abs_rel", "a1"] {
        assert!(v["depth_metric"][key].as_f64().unwrap().is_finite());
        assert!(v["depth_median_scaled"][key].as_f64().unwrap().is_finite());
    }
    let rmse = v["recon_rmse"].as_f64().unwrap();
    let ssim = v["recon_ssim"].as_f64().unwrap();
    assert!(rmse > 0.0 && rmse < 255.0, "{rmse}");
    assert!(ssim > -1.0 && ssim <= 1.0, "{ssim}");
    assert!(v["ate_mean"].as_f64().unwrap() >= 0.0);
    // eval recon reports the same reconstruction scores alone.
    let out = common::bin().args(["eval", "recon", "--json", "--checkpoint"]).arg(&model).arg("--data").arg(&data).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["recon_rmse"], v["recon_rmse"]);
    assert_eq!(r["recon_ssim"], v["recon_ssim"]);
    // A split that does not exist is reported by name.
    let out =
        common::bin().args(["eval", "model", "--split", "test", "--checkpoint"]).arg(&model).arg("--data").arg(&data).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("test"), "{}", String::from_utf8_lossy(&out.stderr));
}
