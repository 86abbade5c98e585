//! End-to-end tests of `indoor-geonet eval depth|pose` against values computed by hand.

mod common;

use std::path::Path;

fn write_npy(path: &Path, shape: &[u64], values: &[f32]) {
    use npyz::WriterBuilder;
    let mut bytes = Vec::new();
    let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(&mut bytes).begin_nd().unwrap();
    w.extend(values.iter().copied()).unwrap();
    w.finish().unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn eval_json(args: &[&str]) -> serde_json::Value {
    let out = common::bin().args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn depth_metrics_with_holes_nans_and_out_of_range() {
    let dir = tempfile::tempdir().unwrap();
    let (p, g) = (dir.path().join("pred.npy"), dir.path().join("gt.npy"));
    // Image 0: valid pairs (2, 1) and (2, 4); a hole, a NaN, one beyond 10 m.
    // Image 1: valid pairs (3, 3) and (1, 2); the rest invalid.
    write_npy(&p, &[2, 1, 5], &[2.0, 2.0, 1.0, 3.0, 1.0, 3.0, 1.0, 5.0, 5.0, 5.0]);
    write_npy(&g, &[2, 1, 5], &[1.0, 4.0, 0.0, f32::NAN, 20.0, 3.0, 2.0, 0.05, f32::INFINITY, 0.0]);
    let v = eval_json(&["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap(), "--json"]);
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    assert_eq!(keys.len(), 9, "{keys:?}");
    assert_eq!(v["skipped"], serde_json::json!([]));
    // By hand: image 0 abs_rel (1 + 0.5)/2 = 0.75, image 1 (0 + 0.5)/2 = 0.25 -> 0.5.
    let close = |k: &str, x: f64| assert!((v[k].as_f64().unwrap() - x).abs() < 1e-6, "{k}: {} vs {x}", v[k]);
    close("abs_rel", 0.5);
    // sq_rel: image 0 (1/1 + 4/4)/2 = 1, image 1 (0 + 1/2)/2 = 0.25 -> 0.625.
    close("sq_rel", 0.625);
    // rmse: image 0 sqrt(2.5), image 1 sqrt(0.5).
    close("rmse", (2.5f64.sqrt() + 0.5f64.sqrt()) / 2.0);
    close("rmse_log", ((2f64.ln().powi(2) * 2.0 / 2.0).sqrt() + (2f64.ln().powi(2) / 2.0).sqrt()) / 2.0);
    // a1: image 0 none (ratios 2, 2), image 1 one of two (ratios 1, 2).
    close("a1", 0.25);
    close("a3", 0.25);
    assert_eq!(v["count"], 2);
    let expect = mean_of(&[metrics_by_hand(&[(2.0, 1.0), (2.0, 4.0)]), metrics_by_hand(&[(3.0, 3.0), (1.0, 2.0)])]);
    for (k, x) in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"].iter().zip(expect) {
        assert!((v[*k].as_f64().unwrap() - x).abs() < 1e-6, "{k}: {} vs {x}", v[*k]);
    }

    // Median scaling: both images have median gt 2.5 and median pred 2 -> x1.25, so the
    // valid pairs become (2.5, 1), (2.5, 4) and (3.75, 3), (1.25, 2).
    let v = eval_json(&["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap(), "--scaling", "median", "--json"]);
    let expect = mean_of(&[metrics_by_hand(&[(2.5, 1.0), (2.5, 4.0)]), metrics_by_hand(&[(3.75, 3.0), (1.25, 2.0)])]);
    for (k, x) in ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"].iter().zip(expect) {
        assert!((v[*k].as_f64().unwrap() - x).abs() < 1e-6, "{k}: {} vs {x}", v[*k]);
    }
}

#[test]
fn ground_truth_without_a_valid_pixel_is_named_not_passed_silently() {
    let dir = tempfile::tempdir().unwrap();
    let (p, g) = (dir.path().join("pred.npy"), dir.path().join("gt.npy"));
    // Image 1's ground truth: a hole, NaN, beyond the range: nothing to score.
    write_npy(&p, &[2, 1, 3], &[2.0, 2.0, 2.0, 2.0, 2.0, 2.0]);
    write_npy(&g, &[2, 1, 3], &[1.0, 2.0, 4.0, 0.0, f32::NAN, 30.0]);
    let out = common::bin().args(["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap(), "--json"]).output().unwrap();
    assert!(out.status.success());
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let gt1 = format!("{}[1]", g.display());
    assert_eq!((v["count"].as_u64(), v["skipped"].clone()), (Some(1), serde_json::json!([gt1.clone()])));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("warning: 1 ground-truth map(s) have no valid pixel") && err.contains(&gt1), "{err}");
}

/// The seven metrics of one image's (pred, gt) pairs, written out independently of the
/// library: abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3.
fn metrics_by_hand(pairs: &[(f64, f64)]) -> [f64; 7] {
    let n = pairs.len() as f64;
    let mut m = [0.0; 7];
    for &(p, g) in pairs {
        m[0] += (p - g).abs() / g / n;
        m[1] += (p - g) * (p - g) / g / n;
        m[2] += (p - g) * (p - g) / n;
        m[3] += (p.ln() - g.ln()).powi(2) / n;
        let ratio = if p / g > g / p { p / g } else { g / p };
        m[4] += if ratio < 1.25 { 1.0 / n } else { 0.0 };
        m[5] += if ratio < 1.5625 { 1.0 / n } else { 0.0 };
        m[6] += if ratio < 1.953125 { 1.0 / n } else { 0.0 };
    }
    m[2] = m[2].sqrt();
    m[3] = m[3].sqrt();
    m
}

fn mean_of(images: &[[f64; 7]]) -> [f64; 7] {
    let mut out = [0.0; 7];
    for im in images {
        for k in 0..7 {
            out[k] += im[k] / images.len() as f64;
        }
    }
    out
}

#[test]
fn depth_predictions_of_another_size_and_png_folders() {
    let dir = tempfile::tempdir().unwrap();
    let gt_dir = dir.path().join("gt");
    std::fs::create_dir(&gt_dir).unwrap();
    let gt = indoor_geonet::io::DepthMap { width: 8, height: 4, data_m: vec![2.0; 32] };
    indoor_geonet::io::write_depth_png(&gt_dir.join("0000.png"), &gt, 1000.0).unwrap();
    // A constant 4 m prediction at half resolution: abs_rel = 1 after resizing.
    let p = dir.path().join("pred.npy");
    write_npy(&p, &[2, 4], &[4.0; 8]);
    let v = eval_json(&["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", gt_dir.to_str().unwrap(), "--json"]);
    assert!((v["abs_rel"].as_f64().unwrap() - 1.0).abs() < 1e-6, "{v}");
    assert_eq!(v["count"], 1);
}

#[test]
fn depth_bad_input_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let (p, g) = (dir.path().join("pred.npy"), dir.path().join("gt.npy"));
    write_npy(&p, &[3, 2, 2], &[1.0; 12]);
    write_npy(&g, &[2, 2, 2], &[1.0; 8]);
    let out = common::bin().args(["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("3 predictions for 2"), "{}", String::from_utf8_lossy(&out.stderr));
    write_npy(&p, &[2, 2, 2], &[f32::NAN; 8]);
    let out = common::bin().args(["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap()]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no finite value"));
    write_npy(&p, &[0, 2, 2], &[]);
    let out = common::bin().args(["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap()]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("empty"));
    let out = common::bin()
        .args(["eval", "depth", "--pred", p.to_str().unwrap(), "--gt", g.to_str().unwrap(), "--png-scale", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--png-scale"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Folders pair by file name (`predict`'s `_depth` suffix dropped), whatever their
/// order; a map without its partner is refused.
#[test]
fn depth_folders_pair_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let (pred, gt) = (dir.path().join("pred"), dir.path().join("gt"));
    std::fs::create_dir(&pred).unwrap();
    std::fs::create_dir(&gt).unwrap();
    let map = |d: f32| indoor_geonet::io::DepthMap { width: 4, height: 2, data_m: vec![d; 8] };
    // GT "a" 2 m and "b" 4 m; predictions "a" 2 m (exact) and "b" 2 m (abs_rel 0.5).
    indoor_geonet::io::write_depth_png(&gt.join("a.png"), &map(2.0), 1000.0).unwrap();
    indoor_geonet::io::write_depth_png(&gt.join("b.png"), &map(4.0), 1000.0).unwrap();
    indoor_geonet::io::write_depth_png(&pred.join("a_depth.png"), &map(2.0), 1000.0).unwrap();
    indoor_geonet::io::write_depth_png(&pred.join("b_depth.png"), &map(2.0), 1000.0).unwrap();
    let args = ["eval", "depth", "--pred", pred.to_str().unwrap(), "--gt", gt.to_str().unwrap(), "--json"];
    let v = eval_json(&args);
    assert!((v["abs_rel"].as_f64().unwrap() - 0.25).abs() < 1e-6, "{v}");
    std::fs::rename(gt.join("b.png"), gt.join("c.png")).unwrap();
    let out = common::bin().args(args).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("b_depth.png") && stderr.contains("paired by file name"), "{stderr}");
    // A `predict` folder as written: the .npy maps are scored, the 16-bit copies and the
    // colour maps beside them skipped.
    let (pred2, gt2) = (dir.path().join("pred2"), dir.path().join("gt2"));
    std::fs::create_dir(&pred2).unwrap();
    std::fs::create_dir(&gt2).unwrap();
    indoor_geonet::io::write_depth_npy(&pred2.join("a.npy"), &map(2.0)).unwrap();
    indoor_geonet::io::write_depth_png(&pred2.join("a_depth.png"), &map(9.0), 1000.0).unwrap();
    indoor_geonet::io::write_rgb(&pred2.join("a_color.png"), &[0.5; 24], 4, 2).unwrap();
    indoor_geonet::io::write_depth_png(&gt2.join("a.png"), &map(2.0), 1000.0).unwrap();
    let v = eval_json(&["eval", "depth", "--pred", pred2.to_str().unwrap(), "--gt", gt2.to_str().unwrap(), "--json"]);
    assert!(v["abs_rel"].as_f64().unwrap() < 1e-6 && v["count"] == 1, "{v}");
}

fn write_tum(path: &Path, positions: &[[f64; 3]]) {
    let text: String =
        positions.iter().enumerate().map(|(i, p)| format!("{} {} {} {} 0 0 0 1\n", i as f64 * 0.1, p[0], p[1], p[2])).collect();
    std::fs::write(path, text).unwrap();
}

#[test]
fn pose_ate_of_scaled_copies_is_zero_and_known_cases_match() {
    let dir = tempfile::tempdir().unwrap();
    let (pd, gd) = (dir.path().join("pred"), dir.path().join("gt"));
    std::fs::create_dir_all(&pd).unwrap();
    std::fs::create_dir_all(&gd).unwrap();
    let gt = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.2], [0.2, 0.0, 0.4], [0.3, 0.1, 0.6], [0.4, 0.1, 0.8]];
    write_tum(&gd.join("a.txt"), &gt);
    write_tum(&pd.join("a.txt"), &gt.map(|p| [p[0] * 3.0 + 1.0, p[1] * 3.0 + 1.0, p[2] * 3.0 + 1.0]));
    let v = eval_json(&["eval", "pose", "--pred", pd.to_str().unwrap(), "--gt", gd.to_str().unwrap(), "--json"]);
    assert!(v["ate_mean"].as_f64().unwrap() < 1e-9, "{v}");
    // A second snippet with a prediction that does not move: s = 0, ATE = |gt| / n.
    write_tum(&gd.join("b.txt"), &gt);
    write_tum(&pd.join("b.txt"), &[[0.0; 3]; 5]);
    let v = eval_json(&["eval", "pose", "--pred", pd.to_str().unwrap(), "--gt", gd.to_str().unwrap(), "--json"]);
    let b: f64 = gt.iter().map(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sum::<f64>().sqrt() / 5.0;
    assert_eq!(v["count"], 2);
    assert!((v["ate_mean"].as_f64().unwrap() - b / 2.0).abs() < 1e-9, "{v}");
    assert!((v["ate_std"].as_f64().unwrap() - b / 2.0).abs() < 1e-9, "{v}");
    // Unpaired files are refused by name.
    write_tum(&pd.join("c.txt"), &gt);
    let out = common::bin().args(["eval", "pose", "--pred", pd.to_str().unwrap(), "--gt", gd.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("c.txt"));
}

#[test]
fn trajectory_ate_and_rpe_after_alignment() {
    use indoor_geonet::geometry::pose_vec_to_matrix;
    let dir = tempfile::tempdir().unwrap();
    let line = |t: f64, m: &nalgebra::Matrix4<f64>| indoor_geonet::data::format_pose_line(t, m) + "\n";
    let gt: Vec<_> =
        (0..10).map(|i| pose_vec_to_matrix(&[0.3 * (i as f64).sin(), 0.05 * i as f64, 0.2 * i as f64, 0.0, 0.1 * i as f64, 0.0])).collect();
    let other = pose_vec_to_matrix(&[1.0, -1.0, 2.0, 0.3, -0.2, 0.5]);
    let (mut gt_text, mut pred_text) = (String::new(), String::new());
    for (i, m) in gt.iter().enumerate() {
        let mut p = other * m;
        for r in 0..3 {
            p[(r, 3)] *= 0.5;
        }
        gt_text.push_str(&line(i as f64 * 0.1, m));
        // Timestamps 5 ms apart still pair.
        pred_text.push_str(&line(i as f64 * 0.1 + 0.005, &p));
    }
    let (pf, gf) = (dir.path().join("pred.txt"), dir.path().join("gt.txt"));
    std::fs::write(&pf, pred_text).unwrap();
    std::fs::write(&gf, gt_text).unwrap();
    let v = eval_json(&["eval", "trajectory", "--pred", pf.to_str().unwrap(), "--gt", gf.to_str().unwrap(), "--json"]);
    assert_eq!(v["count"], 10);
    assert!(v["ate_rmse"].as_f64().unwrap() < 1e-5, "{v}");
    assert!((v["scale"].as_f64().unwrap() - 2.0).abs() < 1e-5, "{v}");
    assert!(v["rpe_trans_rmse"].as_f64().unwrap() < 1e-5 && v["rpe_rot_deg"].as_f64().unwrap() < 1e-3, "{v}");
    let v = eval_json(&["eval", "trajectory", "--se3", "--pred", pf.to_str().unwrap(), "--gt", gf.to_str().unwrap(), "--json"]);
    assert!(v["ate_rmse"].as_f64().unwrap() > 0.05, "SE(3) cannot undo the scale: {v}");
    // A pose gap of 0, or of at least the trajectory's length, is refused.
    for (delta, expect) in [("0", "at least 1"), ("10", "found 10")] {
        let out = common::bin()
            .args(["eval", "trajectory", "--delta", delta, "--pred", pf.to_str().unwrap(), "--gt", gf.to_str().unwrap()])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains("--delta") && stderr.contains(expect), "{stderr}");
    }
    // Nothing pairs within 20 ms: a clear error.
    std::fs::write(&pf, line(100.0, &gt[0])).unwrap();
    let out = common::bin().args(["eval", "trajectory", "--pred", pf.to_str().unwrap(), "--gt", gf.to_str().unwrap()]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("within 20 ms"));
}
