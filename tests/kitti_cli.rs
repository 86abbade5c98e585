//! `prepare` on a KITTI odometry sequence written by the test in the exact layout.

mod common;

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
    let result = common::bin()
        .args(["prepare", "--snippet-len", "3", "--val-fraction", "0", "--input"])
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
    // KITTI's default size, 128x416 (GeoNet's): fx 40 * 416 / 64 = 260; the poses of
    // camera 2 move 0.8 m along z per frame.
    assert_eq!((s.height, s.width), (128, 416));
    assert!((s.intrinsics.fx - 260.0).abs() < 1e-9, "{:?}", s.intrinsics);
    let poses = s.poses.unwrap();
    assert!(((poses[2].1[(2, 3)] - poses[0].1[(2, 3)]) - 1.6).abs() < 1e-9);
}

/// Writes a KITTI raw drive of `frames` 32x16 images under `date` (calibration
/// included), each with one velodyne point straight ahead at `depth_m(i)` metres: pixel
/// (u, v) = (15.5, 7.5), the 0-based pixel (row 7, column 15) by the Eigen-split
/// protocol (round half to even: 16, 8; minus 1).
fn write_drive(date: &std::path::Path, name: &str, frames: usize, depth_m: impl Fn(usize) -> f32) -> std::path::PathBuf {
    let drive = date.join(name);
    std::fs::create_dir_all(drive.join("image_02/data")).unwrap();
    std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
    std::fs::write(date.join("calib_cam_to_cam.txt"), "R_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: 20 0 15.5 0 0 20 7.5 0 0 0 1 0\n").unwrap();
    std::fs::write(date.join("calib_velo_to_cam.txt"), "R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n").unwrap();
    for i in 0..frames {
        let planar: Vec<f32> = (0..3 * 32 * 16).map(|p| ((p * (i + 5)) % 253) as f32 / 255.0).collect();
        indoor_geonet::io::write_rgb(&drive.join(format!("image_02/data/{i:010}.png")), &planar, 32, 16).unwrap();
        let bytes: Vec<u8> = [depth_m(i), 0.0, 0.0, 0.5].iter().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(drive.join(format!("velodyne_points/data/{i:010}.bin")), bytes).unwrap();
    }
    drive
}

#[test]
fn prepare_reads_a_kitti_raw_drive_with_velodyne_depth() {
    let dir = tempfile::tempdir().unwrap();
    let date = dir.path().join("2011_09_26");
    write_drive(&date, "2011_09_26_drive_0002_sync", 4, |_| 4.0);
    let out = dir.path().join("prepared");
    let result = common::bin()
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
    assert!((frame0[7 * 32 + 15] - 4.0).abs() < 1e-3, "{}", frame0[7 * 32 + 15]);
}

#[test]
fn eigen_split_lists_exclude_test_drives_remove_static_frames_and_build_the_test_set() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("kitti_raw");
    let date = root.join("2011_09_26");
    write_drive(&date, "2011_09_26_drive_0002_sync", 4, |i| 3.0 + i as f32);
    write_drive(&date, "2011_09_26_drive_0009_sync", 6, |_| 5.0);
    // Test frames in GeoNet's form and Monodepth2's; a static frame in SfMLearner's.
    let test_list = dir.path().join("test_files_eigen.txt");
    std::fs::write(
        &test_list,
        "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000001.png\n2011_09_26/2011_09_26_drive_0002_sync 3 l\n",
    )
    .unwrap();
    let static_list = dir.path().join("static_frames.txt");
    std::fs::write(&static_list, "2011_09_26 2011_09_26_drive_0009_sync 0000000002\n").unwrap();

    // Training snippets: drive 0002 left out; drive 0009 keeps 5 of its 6 frames: 3
    // snippets of 3.
    let out = dir.path().join("train");
    let log = common::run_args_ok::<&std::ffi::OsStr>(&[
        "prepare".as_ref(),
        "--snippet-len".as_ref(),
        "3".as_ref(),
        "--height".as_ref(),
        "16".as_ref(),
        "--width".as_ref(),
        "32".as_ref(),
        "--val-fraction".as_ref(),
        "0".as_ref(),
        "--input".as_ref(),
        date.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--exclude-drives-of".as_ref(),
        test_list.as_os_str(),
        "--static-frames".as_ref(),
        static_list.as_os_str(),
    ]);
    assert!(log.contains("left out 1 of 2") && log.contains("removed 1 static frames"), "{log}");
    let train = std::fs::read_to_string(out.join("train.txt")).unwrap();
    assert_eq!(train.lines().count(), 3, "{train}");
    assert!(train.lines().all(|l| l.starts_with("2011_09_26_drive_0009_sync ")), "{train}");

    // The evaluation set of the test list, then scoring predictions twice the truth.
    let test = dir.path().join("eigen_test");
    common::run_args_ok::<&std::ffi::OsStr>(&[
        "prepare".as_ref(),
        "--input".as_ref(),
        root.as_os_str(),
        "--test-files".as_ref(),
        test_list.as_os_str(),
        "--out".as_ref(),
        test.as_os_str(),
    ]);
    let index = std::fs::read_to_string(test.join("test_files.txt")).unwrap();
    assert_eq!(index, "0000 2011_09_26/2011_09_26_drive_0002_sync 0000000001\n0001 2011_09_26/2011_09_26_drive_0002_sync 0000000003\n");
    let gt = indoor_geonet::io::read_depth_png(&test.join("gt/0001.png"), 256.0).unwrap();
    assert_eq!(gt.data_m[7 * 32 + 15], 6.0, "frame 3's point at 3 + 3 m");
    assert_eq!(gt.data_m.iter().filter(|d| **d > 0.0).count(), 1);
    assert_eq!(
        std::fs::read(test.join("images/0000.png")).unwrap(),
        std::fs::read(date.join("2011_09_26_drive_0002_sync/image_02/data/0000000001.png")).unwrap(),
        "images are copied byte for byte"
    );
    let pred = dir.path().join("pred");
    std::fs::create_dir_all(&pred).unwrap();
    for (k, d) in [(0, 4.0f32), (1, 6.0)] {
        let map = indoor_geonet::io::DepthMap { width: 16, height: 8, data_m: vec![2.0 * d; 128] };
        indoor_geonet::io::write_depth_npy(&pred.join(format!("{k:04}.npy")), &map).unwrap();
    }
    let eval = |scaling: &str| {
        let out = common::run_args_ok::<&std::ffi::OsStr>(&[
            "eval".as_ref(),
            "depth".as_ref(),
            "--pred".as_ref(),
            pred.as_os_str(),
            "--gt".as_ref(),
            test.join("gt").as_os_str(),
            "--png-scale".as_ref(),
            "256".as_ref(),
            "--max-depth".as_ref(),
            "80".as_ref(),
            "--scaling".as_ref(),
            scaling.as_ref(),
            "--json".as_ref(),
        ]);
        let v: serde_json::Value = serde_json::from_str(out.lines().next().unwrap()).unwrap();
        (v["abs_rel"].as_f64().unwrap(), v["count"].as_u64().unwrap())
    };
    assert_eq!(eval("none"), (1.0, 2), "predictions of half the resolution, twice the depth");
    let (abs_rel, _) = eval("median");
    assert!(abs_rel.abs() < 1e-6, "{abs_rel}");

    // A frame that is not there is named.
    std::fs::write(&test_list, "2011_09_26/2011_09_26_drive_0002_sync 7 l\n").unwrap();
    let result = common::bin()
        .args(["prepare", "--input"])
        .arg(&root)
        .arg("--test-files")
        .arg(&test_list)
        .arg("--out")
        .arg(dir.path().join("t2"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&result.stderr);
    assert!(!result.status.success() && err.contains("frame 0000000007"), "{err}");
}
