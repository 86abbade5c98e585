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
