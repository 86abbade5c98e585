//! A tiny recording in each layout, written byte by byte, read back with known answers.

use std::path::Path;

use super::*;

/// Colour 8x6 with K (8, 8, 3, 2); depth 4x3 with K (4, 4, 1.5, 1); identity extrinsics:
/// depth pixel (row i, column j) lands on colour pixel (2i, 2j).
const CALIB: &str = "[colour]\nfx = 8\nfy = 8\ncx = 3\ncy = 2\nwidth = 8\nheight = 6\n\
[depth]\nfx = 4\nfy = 4\ncx = 1.5\ncy = 1\nwidth = 4\nheight = 3\n\
[colour_from_depth]\nrotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]\ntranslation_m = [0, 0, 0]\n";

fn yuy2_grey(y: u8, frames: usize) -> Vec<u8> {
    [y, 128].repeat(8 * 6 * frames)
}

fn depth_frame(mm: impl Fn(usize) -> u16) -> Vec<u8> {
    (0..12).flat_map(|p| mm(p).to_le_bytes()).collect()
}

fn write_raw_fixture(dir: &Path) {
    std::fs::create_dir_all(dir.join("video")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    std::fs::create_dir_all(dir.join("robulab")).unwrap();
    std::fs::write(dir.join("calibration.toml"), CALIB).unwrap();
    let video: Vec<u8> = [16u8, 66, 116].iter().flat_map(|&y| yuy2_grey(y, 1)).collect();
    std::fs::write(dir.join("video/video.raw"), video).unwrap();
    // Colour at 100.000, 100.050, 100.100 (frames 5, 6, 7); depth at 100.010, 100.090.
    std::fs::write(dir.join("video/video.timestamp"), "100.000 5\n100.050 6\n100.100 7\n").unwrap();
    let depth = [depth_frame(|_| 2000), depth_frame(|p| if p == 5 { 0 } else { 1000 + p as u16 })].concat();
    std::fs::write(dir.join("depth/depth.raw"), depth).unwrap();
    std::fs::write(dir.join("depth/depth.timestamp"), "100.010 40\n100.090 41\n").unwrap();
    std::fs::write(
        dir.join("robulab/Localization.timestamp"),
        "99.900 {\"x\": 0.0, \"y\": 0.0, \"o\": 0.0}\n100.100 {\"x\": 0.2, \"y\": 0.0, \"o\": 0.2, \"q\": 1}\n",
    )
    .unwrap();
}

#[test]
fn raw_recording_pairs_decodes_and_registers() {
    let dir = tempfile::tempdir().unwrap();
    write_raw_fixture(dir.path());
    let r = MobileRgbdReader::open(dir.path(), None).unwrap();
    let seq = r.sequence();
    assert_eq!(seq.frames.len(), 3);
    assert_eq!(seq.intrinsics, Intrinsics::new(8.0, 8.0, 3.0, 2.0));
    // Timestamp pairing: 10 ms -> paired, 40 ms either side -> none, 10 ms -> paired.
    assert_eq!(seq.frames.iter().map(|f| f.depth_path.is_some()).collect::<Vec<_>>(), [true, false, true]);
    assert_eq!(r.image_size(0).unwrap(), (8, 6));

    let f0 = r.load_frame(0).unwrap();
    assert!(f0.rgb.data.iter().all(|&v| v == 0.0), "Y 16 is black");
    let d0 = f0.depth.unwrap();
    for i in 0..6 {
        for j in 0..8 {
            let expect = if i % 2 == 0 && j % 2 == 0 { 2.0 } else { 0.0 };
            assert_eq!(d0.data_m[i * 8 + j], expect, "registered depth at ({i}, {j})");
        }
    }
    let f2 = r.load_frame(2).unwrap();
    let grey = 1.164 * 100.0 / 255.0;
    assert!(f2.rgb.data.iter().all(|v| (v - grey).abs() < 1e-5));
    let d2 = f2.depth.unwrap();
    assert_eq!(d2.data_m[2 * 8 + 4], 1.006, "depth pixel 6 (row 1, column 2)");
    assert_eq!(d2.data_m[2 * 8 + 2], 0.0, "the hole at depth pixel 5 stays a hole");
    assert!(r.load_frame(1).unwrap().depth.is_none());
    // Other colour intrinsics (fx = fy = 16): depth pixel (row 1, column 2) now lands at
    // u = 16 * (2 - 1.5) / 4 + 3 = 5, v = 16 * (1 - 1) / 4 + 2 = 2.
    let moved = MobileRgbdReader::open(dir.path(), None).unwrap().with_colour_intrinsics(Intrinsics::new(16.0, 16.0, 3.0, 2.0));
    assert_eq!(moved.sequence().intrinsics.fx, 16.0);
    assert_eq!(moved.load_frame(2).unwrap().depth.unwrap().data_m[2 * 8 + 5], 1.006);

    // Poses: halfway between the localisation samples at 100.05; the camera looks along
    // the robot's heading (default mounting).
    let p1 = seq.frames[1].world_from_cam.unwrap();
    assert!((p1[(0, 3)] - 0.15).abs() < 1e-9 && p1[(1, 3)].abs() < 1e-9);
    let forward = p1.fixed_view::<3, 1>(0, 2).into_owned();
    assert!((forward - Vector3::new(0.15f64.cos(), 0.15f64.sin(), 0.0)).norm() < 1e-9, "{forward}");
    assert!(seq.frames[0].world_from_cam.is_some() && seq.frames[2].world_from_cam.is_some());
}

#[test]
fn malformed_recordings_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    write_raw_fixture(d);
    // A short colour stream: 2.5 frames for 3 timestamp lines.
    std::fs::write(d.join("video/video.raw"), &yuy2_grey(16, 1).repeat(5)[..96 * 5 / 2]).unwrap();
    let e = MobileRgbdReader::open(d, None).err().unwrap().to_string();
    assert!(e.contains("video.raw") && e.contains("holds 2 whole frames") && e.contains("short"), "{e}");
    write_raw_fixture(d);
    std::fs::write(d.join("depth/depth.timestamp"), "100.010 40\n100.000 41\n").unwrap();
    let e = MobileRgbdReader::open(d, None).err().unwrap().to_string();
    assert!(e.contains("depth.timestamp:2") && e.contains("out of order"), "{e}");
    write_raw_fixture(d);
    std::fs::write(d.join("robulab/Localization.timestamp"), "99.9 {\"x\": 0, \"y\": 0}\n").unwrap();
    let e = MobileRgbdReader::open(d, None).err().unwrap().to_string();
    assert!(e.contains("Localization.timestamp:1") && e.contains("x, y, o"), "{e}");
    write_raw_fixture(d);
    std::fs::write(d.join("calibration.toml"), format!("{CALIB}[timing]\npair_tolerance_s = \"soon\"\npose_tolerance_s = 1\n")).unwrap();
    let e = MobileRgbdReader::open(d, None).err().unwrap().to_string();
    assert!(e.contains("calibration.toml:19"), "{e}");
}

#[test]
fn extracted_png_layout_registers_raw_depth_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir_all(d.join("video")).unwrap();
    std::fs::create_dir_all(d.join("depth")).unwrap();
    std::fs::write(d.join("calibration.toml"), CALIB).unwrap();
    std::fs::write(d.join("calib_cam.txt"), "P_rect: 8 0 3 0 0 8 2 0 0 0 1 0\n").unwrap();
    for k in [0u32, 5] {
        crate::io::write_rgb(&d.join(format!("video/{k:010}.png")), &[0.25; 3 * 8 * 6], 8, 6).unwrap();
    }
    // Frame 0: raw 4x3 depth (registered on reading); frame 5: none.
    let depth = DepthMap { width: 4, height: 3, data_m: vec![1.5; 12] };
    crate::io::write_depth_png(&d.join("depth/0000000000.png"), &depth, 1000.0).unwrap();
    let r = MobileRgbdReader::open(d, None).unwrap();
    assert_eq!(r.sequence().intrinsics, Intrinsics::new(8.0, 8.0, 3.0, 2.0));
    assert_eq!(r.sequence().frames[1].timestamp_s, 5.0 / 30.0);
    let f = r.load_frame(0).unwrap();
    let dm = f.depth.unwrap();
    assert_eq!((dm.width, dm.height), (8, 6));
    assert_eq!(dm.data_m.iter().filter(|v| **v == 1.5).count(), 12);
    assert_eq!(dm.data_m[2 * 8 + 2], 1.5);
    assert!(r.load_frame(1).unwrap().depth.is_none());
    // A depth PNG of neither size is refused.
    crate::io::write_depth_png(&d.join("depth/0000000005.png"), &DepthMap { width: 5, height: 5, data_m: vec![1.0; 25] }, 1000.0).unwrap();
    let r = MobileRgbdReader::open(d, None).unwrap();
    let e = r.load_frame(1).unwrap_err().to_string();
    assert!(e.contains("0000000005.png") && e.contains("5x5"), "{e}");
}

#[test]
fn planar_interpolation_takes_the_short_way_round() {
    let s = [PlanarPose { timestamp_s: 0.0, x: 0.0, y: 0.0, o: 3.0 }, PlanarPose { timestamp_s: 1.0, x: 1.0, y: 0.0, o: -3.0 }];
    let m = interpolate_planar(&s, 0.5, 2.0).unwrap();
    // Halfway between 3 rad and -3 rad across pi: heading pi (+-), not 0.
    assert!((m[(0, 0)] + 1.0).abs() < 1e-3, "{m}");
    assert!(interpolate_planar(&s, 0.5, 0.5).is_none(), "gap larger than the tolerance");
    assert!(interpolate_planar(&s, 1.5, 2.0).is_none());
    assert_eq!(interpolate_planar(&s, 1.0, 0.0).unwrap()[(0, 3)], 1.0);
}
