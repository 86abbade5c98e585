//! `prepare` on videos in the RSM Hallway layout (`C1..C6/videos/<n>/*.mp4`), decoded by
//! a stand-in `ffmpeg` so that the test needs no codec.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::process::Command;

#[test]
fn prepare_decodes_rsm_hallway_videos_every_fifth_frame() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("rsm");
    let frames_src = dir.path().join("src");
    std::fs::create_dir_all(&frames_src).unwrap();
    for i in 1..=6 {
        let planar: Vec<f32> = (0..3 * 64 * 32).map(|p| ((p * (i + 2)) % 247) as f32 / 255.0).collect();
        indoor_geonet::io::write_rgb(&frames_src.join(format!("f{i}.png")), &planar, 64, 32).unwrap();
    }
    for cam in ["C1", "C2"] {
        let v = root.join(cam).join("videos/1");
        std::fs::create_dir_all(&v).unwrap();
        std::fs::write(v.join("walk.mp4"), b"stand-in").unwrap();
    }
    std::fs::write(root.join("calibration.txt"), "50 50 31.5 15.5\n").unwrap();
    let bin = dir.path().join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let script = format!(
        "#!/bin/sh\nfor last; do :; done\ncase \"$*\" in *'mod(n\\,5)'*) ;; *) echo \"unexpected: $*\" >&2; exit 1;; esac\nfor i in 1 2 3 4 5 6; do cp '{}'/f$i.png \"$(printf \"$last\" $i)\"; done\n",
        frames_src.display()
    );
    std::fs::write(bin.join("ffmpeg"), script).unwrap();
    std::fs::set_permissions(bin.join("ffmpeg"), std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = dir.path().join("prepared");
    let run = || {
        common::bin()
            .env("PATH", format!("{}:/usr/bin:/bin", bin.display()))
            .args(["prepare", "--snippet-len", "3", "--height", "16", "--width", "32", "--val-fraction", "0", "--input"])
            .arg(&root)
            .arg("--out")
            .arg(&out)
            .output()
            .unwrap()
    };
    let result = run();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let train = std::fs::read_to_string(out.join("train.txt")).unwrap();
    // Two videos of 6 decoded frames: 4 snippets each.
    assert_eq!(train.lines().count(), 8, "{train}");
    assert!(train.contains("C1_videos_1_walk") && train.contains("C2_videos_1_walk"), "{train}");
    let set = indoor_geonet::data::SnippetDataset::open(&out, "train", Some(3)).unwrap();
    let s = set.load(0).unwrap();
    assert!((s.intrinsics.fx - 25.0).abs() < 1e-9, "halved from the calibration: {:?}", s.intrinsics);
    // A second run reuses the decoded frames (the stand-in is gone: decoding would fail).
    std::fs::remove_file(bin.join("ffmpeg")).unwrap();
    let again = run();
    assert!(again.status.success(), "{}", String::from_utf8_lossy(&again.stderr));
}

/// With a real ffmpeg on the PATH (skipped when there is none): encode synthetic frames
/// to an MP4, then `predict` and `prepare` decode it.
#[test]
fn real_ffmpeg_round_trip_when_available() {
    let has_ffmpeg = Command::new("ffmpeg").arg("-version").output().map(|o| o.status.success()).unwrap_or(false);
    if !has_ffmpeg {
        eprintln!("skipped: no ffmpeg on the PATH");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    for i in 0..20 {
        let planar: Vec<f32> = (0..3 * 64 * 48).map(|p| (((p % (64 * 48)) % 64 + i * 2) % 64) as f32 / 64.0).collect();
        indoor_geonet::io::write_rgb(&frames.join(format!("{i:03}.png")), &planar, 64, 48).unwrap();
    }
    let video = dir.path().join("seq/videos/1/clip.mp4");
    std::fs::create_dir_all(video.parent().unwrap()).unwrap();
    let enc = Command::new("ffmpeg")
        .args(["-nostdin", "-loglevel", "error", "-framerate", "10", "-i"])
        .arg(frames.join("%03d.png"))
        .args(["-c:v", "mpeg4", "-q:v", "2"])
        .arg(&video)
        .output()
        .unwrap();
    assert!(enc.status.success(), "{}", String::from_utf8_lossy(&enc.stderr));
    std::fs::write(dir.path().join("seq/calibration.txt"), "50 50 31.5 23.5\n").unwrap();
    let out = dir.path().join("prepared");
    let result = common::bin()
        .args(["prepare", "--snippet-len", "3", "--height", "48", "--width", "64", "--val-fraction", "0", "--frame-step", "2", "--input"])
        .arg(dir.path().join("seq"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    // 20 frames, every 2nd kept: 10 frames, 8 snippets of 3.
    let decoded = std::fs::read_dir(out.join("frames/videos_1_clip"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "png"))
        .count();
    assert_eq!(decoded, 10);
    assert_eq!(std::fs::read_to_string(out.join("train.txt")).unwrap().lines().count(), 8);
}
