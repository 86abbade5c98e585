//! End-to-end test of `indoor-geonet demo` with a very short schedule: every stage runs
//! and the report, metrics and figures are written (the full demo's results are in the
//! README).

mod common;

#[test]
fn demo_writes_report_metrics_and_figures() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let run = || {
        common::bin()
            .args(["demo", "--quiet", "--unsup-steps", "6", "--wsup-steps", "6", "--frames", "40", "--out"])
            .arg(&out)
            .output()
            .unwrap()
    };
    let result = run();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for model in ["unsup", "wsup", "constant"] {
        for key in ["depth_rmse", "depth_rmse_median_scaled", "pose_ate", "abs_rel_median_scaled"] {
            let v = metrics["models"][model][key].as_f64().unwrap_or_else(|| panic!("{model}.{key} missing"));
            assert!(v.is_finite() && v >= 0.0, "{model}.{key} = {v}");
        }
    }
    // The findings, recounted from the scores (one seed): UnSup learned depth iff its
    // abs_rel is at most 0.8x the constant's.
    let findings = metrics["findings"].as_array().unwrap_or_else(|| panic!("no findings: {metrics}"));
    let learned = findings.iter().find(|f| f["key"] == "unsup_learned_depth").expect("unsup_learned_depth");
    let ratio = metrics["models"]["unsup"]["abs_rel_median_scaled"].as_f64().unwrap()
        / metrics["models"]["constant"]["abs_rel_median_scaled"].as_f64().unwrap();
    assert_eq!((learned["holds"].as_u64(), learned["seeds"].as_u64()), (Some(u64::from(ratio <= 0.8)), Some(1)), "{metrics}");
    assert!(findings.iter().any(|f| f["key"] == "wsup_beats_unsup"), "{metrics}");
    // The poses refined at test time, PoseNet alone beside them, and the motion finding
    // recounted from them.
    let motion = &metrics["motion"][0];
    let (rot, still) =
        (motion["unsup"]["rotation_error_deg"].as_f64().unwrap(), metrics["zero_motion"]["rotation_error_deg"].as_f64().unwrap());
    let (recon, none) = (motion["unsup"]["recon_rmse"].as_f64().unwrap(), metrics["zero_motion"]["recon_rmse"].as_f64().unwrap());
    let moved = findings.iter().find(|f| f["key"] == "unsup_posenet_learned_motion").expect("unsup_posenet_learned_motion");
    assert_eq!(moved["holds"].as_u64(), Some(u64::from(rot <= 0.8 * still && recon < none)), "{metrics}");
    assert!(motion["unsup_posenet_alone"]["rotation_error_deg"].is_number(), "{metrics}");
    assert!(metrics["models"]["mean_map"]["abs_rel_median_scaled"].as_f64().unwrap() > 0.0, "{metrics}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("### Findings") && report.contains("WSup better than UnSup on metric RMSE"), "{report}");
    assert!(report.contains("IndoorGeoNet-UnSup") && report.contains("IndoorGeoNet-WSup"));
    assert!(report.contains("constant depth, zero motion (baseline)"), "{report}");
    for line in report.lines().filter(|l| l.contains("](figures/")) {
        for name in line.split("](figures/").skip(1).map(|s| s.split(')').next().unwrap()) {
            let img = image::open(out.join("figures").join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            if name.starts_with("figure") {
                // Montages: a 24-pixel strip of column titles over 4 panels of 3x-scaled
                // 64x48 images per row, 3 rows.
                assert_eq!((img.width(), img.height()), (4 * 192 + 12, 24 + 3 * 144 + 8), "{name}");
            } else {
                assert_eq!((img.width(), img.height()), (64, 48), "{name}");
            }
        }
    }
    // Re-running resumes every stage instead of starting over.
    let again = run();
    assert!(again.status.success());
    let stdout = String::from_utf8_lossy(&again.stdout);
    assert!(stdout.contains("IndoorGeoNet-WSup"), "{stdout}");
}
