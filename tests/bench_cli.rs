//! `indoor-geonet bench` runs a case in a child process and writes JSON (no timing is
//! asserted: speed targets live in the benchmark itself).

mod common;

#[test]
fn bench_writes_json_per_case() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let result = common::bin()
        .args(["bench", "--cases", "depth_infer_tiny_b1,data_loading", "--iterations", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(v[0]["case"], "depth_infer_tiny_b1");
    assert!(v[0]["seconds"].as_f64().unwrap() > 0.0);
    assert_eq!(v[0]["samples"], 1);
    assert_eq!(v[1]["case"], "data_loading");
    assert!(v[1]["seconds"].as_f64().unwrap() > 0.0);
    let bad = common::bin().args(["bench", "--cases", "nope"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    // Named once, with the list (bench/reference/run.sh reads it), before anything runs.
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("invalid --cases: unknown case \"nope\"; expected one of depth_infer_resnet50_b1, "), "{err}");
    assert!(!err.contains("failed") && bad.stdout.is_empty(), "{err}");
}

/// The recipe-size step and the SGEMM ceiling run, and the ceiling's rate is printed
/// from its own FLOP count (2 n^3 for n = 2048).
#[test]
fn bench_runs_the_recipe_size_step_and_reports_the_sgemm_ceiling() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let log = common::run_args_ok(&[
        "bench",
        "--cases",
        "train_step_tiny_n3_b4_48x64,sgemm_2048",
        "--iterations",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    assert_eq!(v[0]["case"], "train_step_tiny_n3_b4_48x64");
    assert_eq!(v[0]["samples"], 4);
    assert!(v[0]["gflop"].is_null());
    let gflop = v[1]["gflop"].as_f64().unwrap();
    assert!((gflop - 2.0 * 2048f64.powi(3) / 1e9).abs() < 1e-9, "{gflop}");
    let rate = gflop / v[1]["seconds"].as_f64().unwrap();
    assert!(log.contains(&format!("SGEMM ceiling (sgemm_2048): {rate:.1} GFLOP/s")), "{log}");
}
