//! End-to-end tests of `indoor-geonet warp` on rendered cases with known answers.

mod common;

use std::path::Path;

use indoor_geonet::io::{DepthMap, read_rgb, write_depth_npy, write_depth_png, write_rgb};

const W: usize = 20;
const H: usize = 10;

/// A source image whose every pixel differs, 8-bit exact.
fn source_image(dir: &Path) -> Vec<f32> {
    let n = W * H;
    let planar: Vec<f32> = (0..3 * n).map(|i| ((i * 37 + 11) % 256) as f32 / 255.0).collect();
    write_rgb(&dir.join("src.png"), &planar, W, H).unwrap();
    planar
}

fn run_warp(dir: &Path, depth: &str, extra: &[&str]) -> std::process::Output {
    common::bin()
        .args(["warp", "--source"])
        .arg(dir.join("src.png"))
        .arg("--depth")
        .arg(dir.join(depth))
        .args(["--pose", "0.5 0 0 0 0 0", "--intrinsics", "8 8 9.5 4.5", "--out"])
        .arg(dir.join("out.png"))
        .arg("--mask")
        .arg(dir.join("mask.png"))
        .args(extra)
        .output()
        .unwrap()
}

/// A fronto-parallel plane at 2 m and a 0.5 m x-translation with fx = 8: every pixel
/// moves fx * tx / Z = 2 px, so the synthesised view is the source shifted left by 2.
fn check_shifted(dir: &Path, src: &[f32]) {
    let out = read_rgb(&dir.join("out.png")).unwrap();
    assert_eq!((out.width, out.height), (W, H));
    let mask = image::open(dir.join("mask.png")).unwrap().into_luma8();
    let n = W * H;
    for i in 0..H {
        for j in 0..W {
            let valid = j + 2 < W;
            assert_eq!(mask.get_pixel(j as u32, i as u32)[0], if valid { 255 } else { 0 }, "mask at ({i},{j})");
            for c in 0..3 {
                let got = out.data[c * n + i * W + j];
                let expect = if valid { src[c * n + i * W + j + 2] } else { 0.0 };
                assert!((got - expect).abs() < 0.6 / 255.0, "channel {c} at ({i},{j}): {got} vs {expect}");
            }
        }
    }
}

#[test]
fn warp_shifts_a_fronto_parallel_plane_npy_depth() {
    let dir = tempfile::tempdir().unwrap();
    let src = source_image(dir.path());
    write_depth_npy(&dir.path().join("d.npy"), &DepthMap { width: W, height: H, data_m: vec![2.0; W * H] }).unwrap();
    let out = run_warp(dir.path(), "d.npy", &[]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    check_shifted(dir.path(), &src);
}

#[test]
fn warp_reads_16_bit_png_depth_with_a_scale() {
    let dir = tempfile::tempdir().unwrap();
    let src = source_image(dir.path());
    // 2 m at 5000 units per metre (TUM RGB-D).
    write_depth_png(&dir.path().join("d.png"), &DepthMap { width: W, height: H, data_m: vec![2.0; W * H] }, 5000.0).unwrap();
    let out = run_warp(dir.path(), "d.png", &["--depth-scale", "5000"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    check_shifted(dir.path(), &src);
}

#[test]
fn warp_reports_bad_input_clearly() {
    let dir = tempfile::tempdir().unwrap();
    source_image(dir.path());
    write_depth_npy(&dir.path().join("d.npy"), &DepthMap { width: W, height: H, data_m: vec![2.0; W * H] }).unwrap();
    let bad_pose = common::bin()
        .args(["warp", "--source"])
        .arg(dir.path().join("src.png"))
        .arg("--depth")
        .arg(dir.path().join("d.npy"))
        .args(["--pose", "0.5 0 0", "--intrinsics", "8 8 9.5 4.5", "--out"])
        .arg(dir.path().join("out.png"))
        .output()
        .unwrap();
    assert_eq!(bad_pose.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&bad_pose.stderr);
    assert!(stderr.contains("--pose") && stderr.contains("6 numbers"), "{stderr}");
    let missing = run_warp(dir.path(), "nope.npy", &[]);
    assert_eq!(missing.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&missing.stderr);
    assert!(stderr.contains("nope.npy"), "{stderr}");
    assert!(!dir.path().join("out.png").exists(), "no output is written on error");
    // A depth map without a valid pixel: the (empty) view is written, with a warning.
    write_depth_npy(&dir.path().join("zeros.npy"), &DepthMap { width: W, height: H, data_m: vec![0.0; W * H] }).unwrap();
    let empty = run_warp(dir.path(), "zeros.npy", &[]);
    assert!(empty.status.success());
    let stderr = String::from_utf8_lossy(&empty.stderr);
    assert!(stderr.contains("warning:") && stderr.contains("zeros.npy") && stderr.contains("no valid depth pixel"), "{stderr}");
    // An output that names an input (or the other output) is refused, the input kept.
    let src_bytes = std::fs::read(dir.path().join("src.png")).unwrap();
    for (out, mask, expect) in
        [("src.png", "m.png", "--source"), ("d.npy", "m.png", "--depth"), ("o.png", "src.png", "--source"), ("o.png", "o.png", "--out")]
    {
        let refused = common::bin()
            .args(["warp", "--source"])
            .arg(dir.path().join("src.png"))
            .arg("--depth")
            .arg(dir.path().join("d.npy"))
            .args(["--pose", "0.5 0 0 0 0 0", "--intrinsics", "8 8 9.5 4.5", "--out"])
            .arg(dir.path().join(out))
            .arg("--mask")
            .arg(dir.path().join(mask))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&refused.stderr);
        assert_eq!(refused.status.code(), Some(2), "{stderr}");
        assert!(stderr.contains(expect) && stderr.contains("overwrite"), "{out} {mask}: {stderr}");
    }
    assert_eq!(std::fs::read(dir.path().join("src.png")).unwrap(), src_bytes);
}
