//! End-to-end test of `indoor-geonet experiment` with a very short schedule: one
//! synthetic recording cut by frame position into a training and a test part, every
//! stage run, the recipe, report and metrics written (the 7-Scenes table in the README
//! is this command's output at its default settings).

use std::process::Command;

#[test]
fn experiment_trains_three_models_and_scores_them_beside_the_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("corridor");
    let bin = env!("CARGO_BIN_EXE_indoor-geonet");
    let synth = Command::new(bin)
        .args(["synth", "--frames", "48", "--width", "128", "--height", "96", "--samples", "1", "--seed", "4", "--out"])
        .arg(&seq)
        .output()
        .unwrap();
    assert!(synth.status.success(), "{}", String::from_utf8_lossy(&synth.stderr));
    let out = dir.path().join("exp");
    let experiment = |train_frames: &str| {
        Command::new(bin)
            .args(["experiment", "--quiet", "--train-frames", train_frames, "--test-frames", "30:", "--stride", "auto"])
            .args(["--target-parallax", "0.4", "--seeds", "2", "--unsup-steps", "3", "--wsup-steps", "3", "--train"])
            .arg(&seq)
            .arg("--test")
            .arg(&seq)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let run = experiment("0:30");
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    for model in ["constant", "unsup", "wsup", "supervised"] {
        for key in ["depth_rmse", "depth_rmse_median_scaled", "abs_rel_median_scaled", "pose_ate"] {
            let v = metrics["models"][model][key].as_f64().unwrap_or_else(|| panic!("{model}.{key} missing: {metrics}"));
            assert!(v.is_finite() && v >= 0.0, "{model}.{key} = {v}");
        }
    }
    // The stride chosen from the training frames' poses and depth reaches the target
    // parallax; test frames 30-47 at that stride give 18 - 2 * stride snippets, none of
    // them from training frames.
    let recipe: toml::Table = std::fs::read_to_string(out.join("recipe.toml")).unwrap().parse().unwrap();
    let stride = recipe["stride"].as_integer().unwrap();
    assert!((1..=3).contains(&stride), "{recipe}");
    assert_eq!(recipe["target_parallax_px"].as_float(), Some(0.4), "{recipe}");
    assert!(recipe["stride_parallax"]["translation_px"].as_float().unwrap() >= 0.4, "{recipe}");
    assert_eq!(metrics["test_snippets"].as_u64(), Some(18 - 2 * stride as u64), "{metrics}");
    assert!(recipe["unsup_steps"].as_integer() == Some(3) && recipe["seeds"].as_integer() == Some(2), "{recipe}");
    assert!(recipe["num_scales"].as_integer() == Some(1) && recipe["augment"].as_bool() == Some(true), "{recipe}");
    // UnSup alone trains on the cosine decay; WSup and supervised-only at a constant rate.
    assert_eq!(recipe["unsup_schedule"].as_str(), Some("cosine"), "{recipe}");
    for (run, schedule) in [("unsup", "cosine"), ("wsup", "constant"), ("supervised", "constant")] {
        let config: toml::Table = std::fs::read_to_string(out.join("runs").join(run).join("config.toml")).unwrap().parse().unwrap();
        assert_eq!(config["optim"]["schedule"].as_str(), Some(schedule), "{run}: {config}");
    }
    // Two seeds: each seed's scores and their spread, and the seed table in the report.
    assert_eq!(metrics["seeds"].as_array().map(Vec::len), Some(2), "{metrics}");
    assert_eq!(metrics["seeds"][1]["seed"].as_u64(), Some(1), "{metrics}");
    for model in ["unsup", "wsup", "supervised"] {
        let spread = &metrics["over_seeds"][model]["abs_rel_median_scaled"];
        let (lo, mean, hi) = (spread["min"].as_f64().unwrap(), spread["mean"].as_f64().unwrap(), spread["max"].as_f64().unwrap());
        assert!(lo <= mean && mean <= hi, "{metrics}");
        assert_eq!(metrics["seeds"][0][model]["abs_rel_median_scaled"], metrics["models"][model]["abs_rel_median_scaled"], "{metrics}");
        // The first seed's Table 2 scores are the ones the report shows.
        for key in ["recon_rmse", "recon_ssim", "recon_rmse_recorded_poses"] {
            assert_eq!(metrics["seeds"][0][model][key], metrics["view_synthesis"][model][key], "{model}.{key}: {metrics}");
        }
        assert_eq!(metrics["seeds"][0][model]["rotation_error_deg"], metrics["rotation_error_deg"][model], "{metrics}");
        assert!(metrics["over_seeds"][model]["recon_ssim"]["mean"].as_f64().is_some(), "{metrics}");
    }
    // Table 2's no-warp baseline: the test frames compared as they are.
    let no_warp = metrics["view_synthesis"]["no_warp"]["recon_rmse"].as_f64().unwrap();
    assert!(no_warp.is_finite() && no_warp > 0.0, "{metrics}");
    // The depth's view synthesis with the recorded poses, and the rotation errors.
    for k in ["unsup", "wsup", "supervised"] {
        assert!(metrics["view_synthesis"][k]["recon_rmse_recorded_poses"].as_f64().is_some_and(|v| v.is_finite() && v > 0.0), "{metrics}");
        assert!(metrics["rotation_error_deg"][k].as_f64().is_some_and(|v| v.is_finite() && v >= 0.0), "{metrics}");
    }
    let zero = metrics["rotation_error_deg"]["zero_motion"].as_f64().unwrap();
    assert!(zero > 0.0 && zero < 30.0, "the recorded cameras turn: {metrics}");
    assert!(metrics["view_synthesis"]["constant"]["recon_rmse_recorded_poses"].as_f64().is_some(), "{metrics}");
    // The findings, recounted from the per-seed scores: a model near the constant
    // (abs_rel above 0.9x its) in how many seeds, WSup ahead of supervised-only on pose.
    let findings = metrics["findings"].as_array().unwrap_or_else(|| panic!("no findings: {metrics}"));
    let finding = |key: &str| findings.iter().find(|f| f["key"] == key).unwrap_or_else(|| panic!("no {key}: {metrics}"));
    let constant = metrics["models"]["constant"]["abs_rel_median_scaled"].as_f64().unwrap();
    let seeds = metrics["seeds"].as_array().unwrap();
    let count = |hold: &dyn Fn(&serde_json::Value) -> bool| seeds.iter().filter(|s| hold(s)).count() as u64;
    let near = count(&|s| s["unsup"]["abs_rel_median_scaled"].as_f64().unwrap() / constant > 0.9);
    assert_eq!((finding("unsup_near_constant")["holds"].as_u64(), finding("unsup_near_constant")["seeds"].as_u64()), (Some(near), Some(2)));
    let ahead = count(&|s| s["wsup"]["pose_ate"].as_f64().unwrap() < s["supervised"]["pose_ate"].as_f64().unwrap());
    assert_eq!(finding("hybrid_pose")["holds"].as_u64(), Some(ahead), "{metrics}");
    // The mean depth map beside the constant, the motion findings, PoseNet alone beside
    // its refined poses.
    let mean_map = metrics["models"]["mean_map"]["abs_rel_median_scaled"].as_f64().unwrap_or_else(|| panic!("no mean map: {metrics}"));
    assert!(mean_map > 0.0 && metrics["depth_metrics"]["mean_map"]["median_scaled"]["a1"].is_number(), "{metrics}");
    for key in ["unsup_learned_depth_from_the_image", "unsup_posenet_learned_motion", "wsup_posenet_learned_motion"] {
        assert_eq!(finding(key)["seeds"].as_u64(), Some(2), "{key}: {metrics}");
    }
    let depth_ok = count(&|s| s["unsup"]["abs_rel_median_scaled"].as_f64().unwrap() <= 0.8 * mean_map);
    assert_eq!(finding("unsup_learned_depth_from_the_image")["holds"].as_u64(), Some(depth_ok), "{metrics}");
    assert!(metrics["posenet_alone"]["unsup"]["rotation_error_deg"].is_number() && metrics["test_pose_refine"] == 20, "{metrics}");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    for row in [
        "### Findings",
        "WSup at least as good as supervised-only on depth",
        "constant depth, zero motion (baseline)",
        "IndoorGeoNet-UnSup",
        "IndoorGeoNet-WSup",
        "supervised-only",
        "no warp; constant depth (baseline)",
        "mean depth map (training frames' per-pixel mean)",
        "rotation error (deg)",
        "Test scores of each of 2 training seeds",
    ] {
        assert!(report.contains(row), "{row} missing from the report");
    }
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("supervised") && stdout.contains("constant") && stdout.contains("mean over 2 seeds"), "{stdout}");
    assert!(recipe["train_frames"].as_str() == Some("0:30") && recipe["test_frames"].as_str() == Some("30:"), "{recipe}");
    let canonical = seq.canonicalize().unwrap().display().to_string();
    assert!(recipe["train"][0].as_str() == Some(canonical.as_str()) && recipe["test"][0].as_str() == Some(canonical.as_str()), "{recipe}");
    // The same command again resumes (nothing left to train) instead of refusing.
    let model = std::fs::read(out.join("runs/unsup/model.safetensors")).unwrap();
    let same = experiment("0:30");
    assert!(same.status.success(), "{}", String::from_utf8_lossy(&same.stderr));
    assert_eq!(std::fs::read(out.join("runs/unsup/model.safetensors")).unwrap(), model);
    // The same folder with other frames: a warning that training and test frames now
    // overlap, then a refusal, since its models would be resumed as this recipe's.
    let again = experiment("0:35");
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert_eq!(again.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("frames in common") && stderr.contains("another recipe") && stderr.contains("train_frames"), "{stderr}");
    assert_eq!(std::fs::read(out.join("runs/unsup/model.safetensors")).unwrap(), model);
}
