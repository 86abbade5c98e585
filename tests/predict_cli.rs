//! End-to-end test of `indoor-geonet predict` on a model trained for a few steps.

mod common;

use indoor_geonet::io::{read_depth_npy, read_depth_png, read_rgb, write_rgb};
use indoor_geonet::train::{TrainInvocation, train};

#[test]
fn predict_writes_every_output_at_the_input_size() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 20);
    let model = train(&common::fast_config(&data, &dir.path().join("run"), 3), &TrainInvocation::default()).unwrap().model_path;
    let images = dir.path().join("images");
    std::fs::create_dir_all(&images).unwrap();
    let (w, h) = (80, 60);
    for k in 0..2 {
        let planar: Vec<f32> = (0..3 * w * h).map(|i| ((i * (7 + k)) % 255) as f32 / 255.0).collect();
        write_rgb(&images.join(format!("frame{k}.png")), &planar, w, h).unwrap();
    }
    let out = dir.path().join("out");
    let result = common::bin()
        .args(["predict", "--quiet", "--outputs", "npy,png16,color,ply", "--intrinsics", "60 60 39.5 29.5", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&images)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    for k in 0..2 {
        let npy = read_depth_npy(&out.join(format!("frame{k}.npy"))).unwrap();
        assert_eq!((npy.width, npy.height), (w, h));
        assert!(npy.data_m.iter().all(|d| d.is_finite() && *d > 0.0 && *d <= 100.0 + 1e-3));
        let png = read_depth_png(&out.join(format!("frame{k}_depth.png")), 1000.0).unwrap();
        for (a, b) in png.data_m.iter().zip(&npy.data_m) {
            let expect = if *b * 1000.0 > 65535.5 { 0.0 } else { *b };
            assert!((a - expect).abs() < 1e-3, "{a} vs {b}: beyond 16 bits of millimetres is written as no depth");
        }
        let colour = read_rgb(&out.join(format!("frame{k}_color.png"))).unwrap();
        assert_eq!((colour.width, colour.height), (w, h));
        let ply = std::fs::read(out.join(format!("frame{k}.ply"))).unwrap();
        let text = String::from_utf8_lossy(&ply);
        let n: usize = text.lines().find_map(|l| l.strip_prefix("element vertex ")).unwrap().trim().parse().unwrap();
        let expect = npy.data_m.iter().filter(|d| **d <= 10.0).count();
        assert_eq!(n, expect);
        let end = text.find("end_header\n").unwrap() + 11;
        assert_eq!(ply.len() - end, 15 * n);
    }
    // bf16 convolutions: the same depth maps to bf16's rounding.
    let half = dir.path().join("out_bf16");
    let result = common::bin()
        .args(["predict", "--quiet", "--precision", "bf16", "--outputs", "npy", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&images)
        .arg("--out")
        .arg(&half)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    for k in 0..2 {
        let (a, b) =
            (read_depth_npy(&out.join(format!("frame{k}.npy"))).unwrap(), read_depth_npy(&half.join(format!("frame{k}.npy"))).unwrap());
        let worst = a.data_m.iter().zip(&b.data_m).map(|(x, y)| ((x - y) / x).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-2, "bf16 depth differs from f32 by {worst} (relative)");
    }
    // A black frame is predicted, with a warning naming it.
    let black = dir.path().join("black");
    std::fs::create_dir_all(&black).unwrap();
    write_rgb(&black.join("dark.png"), &vec![0.0; 3 * w * h], w, h).unwrap();
    let result = common::bin()
        .args(["predict", "--quiet", "--outputs", "npy", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(&black)
        .arg("--out")
        .arg(dir.path().join("out_black"))
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let stderr = String::from_utf8_lossy(&result.stderr);
    assert!(stderr.contains("warning:") && stderr.contains("dark.png") && stderr.contains("same value"), "{stderr}");
    let missing = common::bin()
        .args(["predict", "--checkpoint"])
        .arg(&model)
        .arg("--input")
        .arg(dir.path().join("nothing"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("nothing"));
    // Outputs into the input folder (they would overwrite, and be read as, images there),
    // and a depth range with nothing in it, are refused before any work.
    let frame0 = std::fs::read(images.join("frame0.png")).unwrap();
    for (extra, out_dir, expect) in [
        (vec![], images.clone(), "--input"),
        (vec!["--max-depth", "0"], dir.path().join("out_zero"), "--max-depth"),
        (vec!["--max-depth", "NaN"], dir.path().join("out_nan"), "--max-depth"),
    ] {
        let refused = common::bin()
            .args(["predict", "--quiet", "--outputs", "npy,png16", "--checkpoint"])
            .arg(&model)
            .arg("--input")
            .arg(&images)
            .arg("--out")
            .arg(&out_dir)
            .args(extra)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert_eq!(refused.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains(expect), "{stderr}");
    }
    assert_eq!(std::fs::read(images.join("frame0.png")).unwrap(), frame0);
    assert!(!images.join("frame0.npy").exists());
}

#[test]
fn predict_decodes_videos_with_ffmpeg_and_says_when_it_is_missing() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 20);
    let model = train(&common::fast_config(&data, &dir.path().join("run"), 2), &TrainInvocation::default()).unwrap().model_path;
    let video = dir.path().join("walk.mp4");
    std::fs::write(&video, b"not decoded by the stand-in").unwrap();
    let frame = dir.path().join("frame.png");
    write_rgb(&frame, &vec![0.5; 3 * 40 * 30], 40, 30).unwrap();
    // A stand-in ffmpeg: checks the frame-step filter, writes three frames to the pattern.
    let bin_dir = dir.path().join("bin");
    std::fs::create_dir_all(&bin_dir).unwrap();
    let script = format!(
        "#!/bin/sh\nfor last; do :; done\ncase \"$*\" in *'mod(n\\,5)'*) ;; *) echo \"unexpected: $*\" >&2; exit 1;; esac\nfor i in 1 2 3; do cp '{}' \"$(printf \"$last\" $i)\"; done\n",
        frame.display()
    );
    let fake = bin_dir.join("ffmpeg");
    std::fs::write(&fake, script).unwrap();
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let run = |path: &str| {
        common::bin()
            .env("PATH", path)
            .args(["predict", "--quiet", "--frame-step", "5", "--checkpoint"])
            .arg(&model)
            .arg("--input")
            .arg(&video)
            .arg("--out")
            .arg(dir.path().join("out"))
            .output()
            .unwrap()
    };
    let ok = run(&format!("{}:/usr/bin:/bin", bin_dir.display()));
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    for i in 1..=3 {
        let d = read_depth_npy(&dir.path().join(format!("out/frame{i:06}.npy"))).unwrap();
        assert_eq!((d.width, d.height), (40, 30));
    }
    let missing = run(dir.path().join("empty").to_str().unwrap());
    assert_eq!(missing.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert!(stderr.contains("ffmpeg") && stderr.contains("walk.mp4"), "{stderr}");
}

/// Without the `rerun` feature, `--rerun` says how to get a build that has it, before any
/// work is done.
#[cfg(not(feature = "rerun"))]
#[test]
fn rerun_without_the_feature_says_how_to_get_it() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = common::init_tiny_checkpoint(&dir.path().join("m.safetensors"), [32, 32]);
    let image = dir.path().join("a.png");
    write_rgb(&image, &[0.5; 3 * 32 * 32], 32, 32).unwrap();
    let out = common::bin()
        .args(["predict", "--quiet", "--checkpoint"])
        .arg(&ckpt)
        .arg("--input")
        .arg(&image)
        .arg("--out")
        .arg(dir.path().join("out"))
        .arg("--rerun")
        .arg(dir.path().join("x.rrd"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--features rerun"), "{stderr}");
    assert!(!dir.path().join("out/a.npy").exists(), "no depth map was written");
}
