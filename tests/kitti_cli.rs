//! `prepare` on a KITTI odometry sequence written by the test in the exact layout.

use std::process::Command;

#[test]
fn prepare_reads_a_kitti_odometry_sequence() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("kitti");
    let seq = root.join("sequences/09");
    std::fs::create_dir_all(seq.join("image_2")).unwrap();
    std::fs::create_dir_all(root.join("poses")).unwrap();
    std::fs::write(seq.join("calib.txt"), "P0: 40 0 31.5 0 0 40 7.5 0 0 0 1 0\nP2: 40 0 31.5 2.4 0 40 7.5 0 0 0 1 0\n").unwrap();
    let (mut times, mut poses) = (String::new(), String::new());
    for i in 0..8 {
        let planar: Vec<f32> = (0..3 * 64 * 16).map(|p| ((p * (i + 3)) % 251) as f32 / 255.0).collect();
        indoor_geonet::io::write_rgb(&seq.join(format!("image_2/{i:06}.png")), &planar, 64, 16).unwrap();
        times.push_str(&format!("{:e}\n", i as f64 * 0.1));
        poses.push_str(&format!("1 0 0 0 0 1 0 0 0 0 1 {}\n", i as f64 * 0.8));
    }
    std::fs::write(seq.join("times.txt"), times).unwrap();
    std::fs::write(root.join("poses/09.txt"), poses).unwrap();
    let out = dir.path().join("prepared");
    let result = Command::new(env!("CARGO_BIN_EXE_indoor-geonet"))
        .args(["prepare", "--snippet-len", "3", "--height", "16", "--width", "32", "--val-fraction", "0", "--input"])
        .arg(&seq)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let train = std::fs::read_to_string(out.join("train.txt")).unwrap();
    assert_eq!(train.lines().count(), 6, "{train}");
    assert!(train.lines().all(|l| l.starts_with("kitti_odometry_09 ")));
    let set = indoor_geonet::data::SnippetDataset::open(&out, "train", Some(3)).unwrap();
    let s = set.load(0).unwrap();
    // Halved width: fx 40 -> 20; the poses of camera 2 move 0.8 m along z per frame.
    assert!((s.intrinsics.fx - 20.0).abs() < 1e-9, "{:?}", s.intrinsics);
    let poses = s.poses.unwrap();
    assert!(((poses[2].1[(2, 3)] - poses[0].1[(2, 3)]) - 1.6).abs() < 1e-9);
}

#[test]
fn prepare_reads_a_kitti_raw_drive_with_velodyne_depth() {
    let dir = tempfile::tempdir().unwrap();
    let date = dir.path().join("2011_09_26");
    let drive = date.join("2011_09_26_drive_0002_sync");
    std::fs::create_dir_all(drive.join("image_02/data")).unwrap();
    std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
    std::fs::write(date.join("calib_cam_to_cam.txt"), "R_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: 20 0 15.5 0 0 20 7.5 0 0 0 1 0\n").unwrap();
    std::fs::write(date.join("calib_velo_to_cam.txt"), "R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n").unwrap();
    for i in 0..4 {
        let planar: Vec<f32> = (0..3 * 32 * 16).map(|p| ((p * (i + 5)) % 253) as f32 / 255.0).collect();
        indoor_geonet::io::write_rgb(&drive.join(format!("image_02/data/{i:010}.png")), &planar, 32, 16).unwrap();
        // One point straight ahead at 4 m: pixel (row 8, column 16) after rounding 15.5, 7.5 up.
        let bytes: Vec<u8> = [4.0f32, 0.0, 0.0, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(drive.join(format!("velodyne_points/data/{i:010}.bin")), bytes).unwrap();
    }
    let out = dir.path().join("prepared");
    let result = Command::new(env!("CARGO_BIN_EXE_indoor-geonet"))
        .args(["prepare", "--snippet-len", "3", "--height", "16", "--width", "32", "--val-fraction", "0", "--input"])
        .arg(&date)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(result.status.success(), "{}", String::from_utf8_lossy(&result.stderr));
    let set = indoor_geonet::data::SnippetDataset::open(&out, "train", Some(3)).unwrap();
    assert_eq!(set.len(), 2);
    let s = set.load(0).unwrap();
    let depth = s.depth_m.unwrap();
    let frame0 = &depth[..16 * 32];
    assert_eq!(frame0.iter().filter(|d| **d > 0.0).count(), 1);
    assert!((frame0[8 * 32 + 16] - 4.0).abs() < 1e-3, "{}", frame0[8 * 32 + 16]);
}
