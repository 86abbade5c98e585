//! `prepare` on a MobileRGBD recording written by the test in the SDK's raw layout.

mod common;

use std::path::Path;

/// 16x8 colour (K 16, 16, 7.5, 3.5) and 8x4 depth (K 8, 8, 3.5, 1.5) cameras with
/// identity extrinsics: depth pixel (i, j) lands on colour pixel (2i, 2j).
fn write_recording(dir: &Path, frames: usize) {
    for sub in ["video", "depth", "robulab"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    std::fs::write(
        dir.join("calibration.toml"),
        "[colour]\nfx = 16\nfy = 16\ncx = 7\ncy = 3\nwidth = 16\nheight = 8\n\
         [depth]\nfx = 8\nfy = 8\ncx = 3.5\ncy = 1.5\nwidth = 8\nheight = 4\n\
         [colour_from_depth]\nrotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]\ntranslation_m = [0, 0, 0]\n",
    )
    .unwrap();
    let (mut video, mut depth) = (Vec::new(), Vec::new());
    let (mut vts, mut dts, mut loc) = (String::new(), String::new(), String::new());
    for k in 0..frames {
        // A horizontal luma ramp that shifts with the frame, neutral chroma.
        for i in 0..8 {
            for j in (0..16).step_by(2) {
                let y = |c: usize| (16 + ((c + k) * 13 + i * 5) % 200) as u8;
                video.extend_from_slice(&[y(j), 128, y(j + 1), 128]);
            }
        }
        depth.extend((0..32).flat_map(|p| (1500u16 + 10 * p as u16).to_le_bytes()));
        let t = 1_400_000_000.0 + k as f64 / 30.0;
        vts.push_str(&format!("{t:.3} {}\n", 100 + k));
        dts.push_str(&format!("{:.3} {}\n", t + 0.004, 7 + k));
        loc.push_str(&format!("{t:.3} {{\"x\": {:.3}, \"y\": 0.0, \"o\": 0.0}}\n", 0.05 * k as f64));
    }
    std::fs::write(dir.join("video/video.raw"), video).unwrap();
    std::fs::write(dir.join("depth/depth.raw"), depth).unwrap();
    std::fs::write(dir.join("video/video.timestamp"), vts).unwrap();
    std::fs::write(dir.join("depth/depth.timestamp"), dts).unwrap();
    std::fs::write(dir.join("robulab/Localization.timestamp"), loc).unwrap();
}

#[test]
fn prepare_reads_a_raw_mobilergbd_recording() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("traj_1");
    write_recording(&rec, 7);
    let out = dir.path().join("prepared");
    let result = common::bin()
        .args(["prepare", "--snippet-len", "3", "--height", "8", "--width", "16", "--val-fraction", "0", "--input"])
        .arg(&rec)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let train = std::fs::read_to_string(out.join("train.txt")).unwrap();
    assert_eq!(train.lines().count(), 5, "{train}");
    let set = indoor_geonet::data::SnippetDataset::open(&out, "train", Some(3)).unwrap();
    let s = set.load(0).unwrap();
    assert!((s.intrinsics.fx - 16.0).abs() < 1e-9, "{:?}", s.intrinsics);
    // Registered depth of the reference frame: depth pixel (1, 2) at colour (2, 4).
    let d = s.depth_m.expect("paired depth");
    assert!((d[2 * 16 + 4] - (1.5 + 0.01 * 10.0)).abs() < 1e-3, "{}", d[2 * 16 + 4]);
    assert_eq!(d[16 + 4], 0.0, "colour pixels no depth pixel lands on stay holes");
    // The robot drives 5 cm per frame along the map's x, the way the camera looks (its
    // z axis, by the default mounting).
    let poses = s.poses.expect("poses from the localisation");
    let dx = poses[2].1[(0, 3)] - poses[0].1[(0, 3)];
    assert!((dx - 0.1).abs() < 1e-6, "{dx}");
    assert_eq!(poses[0].1[(0, 2)], 1.0);

    // A short depth stream is refused with the file named.
    let bytes = std::fs::read(rec.join("depth/depth.raw")).unwrap();
    std::fs::write(rec.join("depth/depth.raw"), &bytes[..bytes.len() - 10]).unwrap();
    let result = common::bin().args(["prepare", "--input"]).arg(&rec).arg("--out").arg(dir.path().join("p2")).output().unwrap();
    assert_eq!(result.status.code(), Some(2));
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(err.contains("depth.raw") && err.contains("short"), "{err}");
}
