//! End-to-end tests of the data layer: `synth`, the readers, `prepare` and the loader.
//! Every fixture is written to a temporary folder by the test itself.

mod common;

use std::path::{Path, PathBuf};

use burn::tensor::{DType, Device, Tensor, TensorData};
use indoor_geonet::data::snippet::{SnippetPaths, rigid_inverse, src_from_ref};
use indoor_geonet::data::{
    Augmentation, FolderOptions, FolderReader, Loader, LoaderConfig, Rectification, SequenceReader, SevenScenesReader, SnippetDataset,
    TumReader,
};
use indoor_geonet::geometry::{Intrinsics, WarpOptions, inverse_warp};
use indoor_geonet::io::{DepthMap, read_depth_png, read_rgb, write_depth_png, write_rgb};
use nalgebra::{Matrix4, Vector3};

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// `prepare`'s arguments for `input` into `out` as 3-frame snippets at 24x32, every
/// snippet in the training split, then `extra`.
fn small_prepare_args(input: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut args = vec!["prepare", "--input", p(input), "--out", p(out), "--snippet-len", "3"];
    args.extend(["--height", "24", "--width", "32", "--val-fraction", "0"]);
    args.extend(extra);
    args.into_iter().map(String::from).collect()
}

/// Renders a tiny synthetic sequence with the CLI.
fn synth(out: &Path, scene: &str, seed: u64, frames: usize) {
    common::run_args_ok(&[
        "synth",
        "--out",
        p(out),
        "--frames",
        &frames.to_string(),
        "--width",
        "64",
        "--height",
        "48",
        "--seed",
        &seed.to_string(),
        "--scene",
        scene,
    ]);
}

fn rgb_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join("rgb")).unwrap().map(|e| e.unwrap().path()).collect();
    v.sort();
    v
}

fn pose_tensor(m: &Matrix4<f64>, dev: &Device) -> Tensor<3> {
    let rows: Vec<f64> = m.transpose().as_slice().to_vec();
    Tensor::from_data(TensorData::new(rows, [1, 4, 4]), (dev, DType::F32))
}

/// Mean absolute error (RGB in [0, 1]) of warping frame `src` into frame `reference`
/// over the valid, non-occluded pixels, and the number of those pixels.
fn warp_error(
    reference: &indoor_geonet::data::Frame,
    src: &indoor_geonet::data::Frame,
    src_from_ref: &Matrix4<f64>,
    k: &Intrinsics,
) -> (f64, usize) {
    let dev = Device::flex();
    let (w, h) = (reference.rgb.width, reference.rgb.height);
    let depth_ref = reference.depth.as_ref().unwrap();
    let depth_src = src.depth.as_ref().unwrap();
    let src_t = Tensor::<4>::from_data(TensorData::new(src.rgb.data.clone(), [1, 3, h, w]), &dev);
    let depth_t = Tensor::<4>::from_data(TensorData::new(depth_ref.data_m.clone(), [1, 1, h, w]), &dev);
    let out = inverse_warp(src_t, depth_t, pose_tensor(src_from_ref, &dev), k.to_tensor(1, &dev, DType::F32), WarpOptions::default());
    let img: Vec<f32> = out.image.into_data().try_into_vec_as::<f32>().unwrap();
    let valid: Vec<f32> = out.valid.into_data().try_into_vec_as::<f32>().unwrap();
    // Occlusion test on the host: the point must be what the source camera sees, i.e.
    // its depth in the source camera agrees with the source depth map around it.
    let k_inv = k.matrix().try_inverse().unwrap();
    let (mut err, mut count) = (0.0, 0);
    for i in 0..h {
        for j in 0..w {
            let idx = i * w + j;
            let d = depth_ref.data_m[idx] as f64;
            if valid[idx] < 0.5 || d <= 0.0 {
                continue;
            }
            let p_ref = k_inv * Vector3::new(j as f64, i as f64, 1.0) * d;
            let p_src = src_from_ref.fixed_view::<3, 3>(0, 0) * p_ref + src_from_ref.fixed_view::<3, 1>(0, 3);
            let pix = k.matrix() * p_src / p_src.z;
            let (x0, y0) = (pix.x.floor().max(0.0) as usize, pix.y.floor().max(0.0) as usize);
            let (fx, fy) = (pix.x - x0 as f64, pix.y - y0 as f64);
            let at = |x: usize, y: usize| depth_src.data_m[y.min(h - 1) * w + x.min(w - 1)] as f64;
            let ds = at(x0, y0) * (1.0 - fx) * (1.0 - fy)
                + at(x0 + 1, y0) * fx * (1.0 - fy)
                + at(x0, y0 + 1) * (1.0 - fx) * fy
                + at(x0 + 1, y0 + 1) * fx * fy;
            if (ds - p_src.z).abs() > 0.01 * p_src.z {
                continue;
            }
            for c in 0..3 {
                err += (img[c * w * h + idx] - reference.rgb.data[c * w * h + idx]).abs() as f64;
            }
            count += 1;
        }
    }
    (err / (3 * count.max(1)) as f64, count)
}

/// The key test: frames written by `synth` and read back by the TUM reader agree with
/// the project's own warp: renderer, file formats, poses and intrinsics are consistent.
#[test]
fn synthetic_views_warp_into_each_other_with_the_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    for (scene, seed) in [("corridor", 3), ("room", 1)] {
        let out = dir.path().join(scene);
        synth(&out, scene, seed, 10);
        let reader = TumReader::open(&out, None).unwrap();
        let seq = reader.sequence();
        assert_eq!(seq.frames.len(), 10);
        let k = seq.intrinsics;
        assert!(seq.frames.iter().all(|f| f.depth_path.is_some() && f.world_from_cam.is_some()));
        for (r, s) in [(4, 7), (5, 1), (2, 9)] {
            let fr = reader.load_frame(r).unwrap();
            let fs = reader.load_frame(s).unwrap();
            let d = &fr.depth.as_ref().unwrap().data_m;
            assert!(d.iter().all(|&v| v > 0.3 && v < 11.0), "{scene}: depth out of range");
            let rel = rigid_inverse(&fs.world_from_cam.unwrap()) * fr.world_from_cam.unwrap();
            let (gt_err, n) = warp_error(&fr, &fs, &rel, &k);
            let (id_err, _) = warp_error(&fr, &fs, &Matrix4::identity(), &k);
            eprintln!("{scene} {r}<-{s}: ground-truth pose error {gt_err:.4} on {n} px, identity {id_err:.4}");
            assert!(n > 64 * 48 / 3, "{scene} {r}<-{s}: only {n} non-occluded pixels");
            assert!(gt_err < 0.03, "{scene} {r}<-{s}: mean abs error {gt_err} with the true pose");
            assert!(id_err > 2.0 * gt_err, "{scene} {r}<-{s}: identity {id_err} vs true pose {gt_err}");
        }
    }
}

#[test]
fn synth_is_deterministic_and_writes_the_tum_layout() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    synth(&a, "room", 7, 3);
    synth(&b, "room", 7, 3);
    for name in ["rgb.txt", "depth.txt", "groundtruth.txt", "calibration.txt"] {
        assert_eq!(std::fs::read(a.join(name)).unwrap(), std::fs::read(b.join(name)).unwrap(), "{name}");
    }
    for (x, y) in rgb_files(&a).iter().zip(rgb_files(&b)) {
        assert_eq!(std::fs::read(x).unwrap(), std::fs::read(y).unwrap());
    }
    let depth = read_depth_png(&a.join("depth/0.000000.png"), 5000.0).unwrap();
    assert_eq!((depth.width, depth.height), (64, 48));
    let calib = std::fs::read_to_string(a.join("calibration.txt")).unwrap();
    let k: Vec<f64> = calib.split_whitespace().map(|v| v.parse().unwrap()).collect();
    assert_eq!(k.len(), 4);
    assert_eq!((k[2], k[3]), (31.5, 23.5));
    let gt = std::fs::read_to_string(a.join("groundtruth.txt")).unwrap();
    assert_eq!(gt.lines().filter(|l| !l.starts_with('#')).count(), 3);
    let e = common::run_args_err(&["synth", "--out", p(&dir.path().join("c")), "--scene", "garden"]);
    assert!(e.contains("garden"), "{e}");
    // Never over an existing recording: its frames would mix with the new ones.
    let before = std::fs::read(a.join("rgb.txt")).unwrap();
    let e = common::run_args_err(&["synth", "--out", p(&a), "--frames", "2", "--seed", "1"]);
    assert!(e.contains("rgb.txt") && e.contains("already holds a recording"), "{e}");
    assert_eq!(std::fs::read(a.join("rgb.txt")).unwrap(), before);
}

/// A tiny TUM folder: 3 colour frames, depth 10 ms off (one 30 ms off: no depth), poses
/// at other times (interpolated), calibration.
fn write_tum_fixture(dir: &Path) {
    std::fs::create_dir_all(dir.join("rgb")).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let (w, h) = (8, 6);
    for (k, t) in ["1.000000", "1.100000", "1.200000"].iter().enumerate() {
        write_rgb(&dir.join(format!("rgb/{t}.png")), &vec![0.1 * k as f32; 3 * w * h], w, h).unwrap();
    }
    for t in ["1.010000", "1.090000", "1.230000"] {
        let d = DepthMap { width: w, height: h, data_m: vec![2.0; w * h] };
        write_depth_png(&dir.join(format!("depth/{t}.png")), &d, 5000.0).unwrap();
    }
    std::fs::write(
        dir.join("rgb.txt"),
        "# color images\n1.000000 rgb/1.000000.png\n1.100000 rgb/1.100000.png\n1.200000 rgb/1.200000.png\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("depth.txt"),
        "# depth\n1.010000 depth/1.010000.png\n1.090000 depth/1.090000.png\n1.230000 depth/1.230000.png\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("groundtruth.txt"),
        "# timestamp tx ty tz qx qy qz qw\n0.995 0 0 0 0 0 0 1\n1.005 1 0 0 0 0 0 1\n1.095 2 0 0 0 0 0 1\n",
    )
    .unwrap();
    std::fs::write(dir.join("calibration.txt"), "10 11 3.5 2.5\n").unwrap();
}

#[test]
fn tum_reader_associates_depth_and_poses_by_time() {
    let dir = tempfile::tempdir().unwrap();
    write_tum_fixture(dir.path());
    let reader = TumReader::open(dir.path(), None).unwrap();
    let seq = reader.sequence();
    assert_eq!(seq.intrinsics, Intrinsics::new(10.0, 11.0, 3.5, 2.5));
    assert_eq!(seq.frames.len(), 3);
    assert!(seq.frames[0].depth_path.as_ref().unwrap().ends_with("depth/1.010000.png"));
    assert!(seq.frames[1].depth_path.as_ref().unwrap().ends_with("depth/1.090000.png"));
    assert!(seq.frames[2].depth_path.is_none(), "30 ms away is beyond the 20 ms tolerance");
    // Pose at t = 1.0: halfway between 0.995 (x=0) and 1.005 (x=1).
    assert!((seq.frames[0].world_from_cam.unwrap()[(0, 3)] - 0.5).abs() < 1e-9);
    assert!((seq.frames[1].world_from_cam.unwrap()[(0, 3)] - 2.0).abs() < 1e-9);
    assert!(seq.frames[2].world_from_cam.is_none());
    let f = reader.load_frame(1).unwrap();
    assert!(f.depth.unwrap().data_m.iter().all(|&d| (d - 2.0).abs() < 1e-6));
    assert!((f.rgb.data[0] - 0.1).abs() < 1.0 / 255.0);
    // Intrinsics from the command line win.
    let k = Intrinsics::new(1.0, 2.0, 3.0, 4.0);
    assert_eq!(TumReader::open(dir.path(), Some(k)).unwrap().sequence().intrinsics, k);
}

#[test]
fn tum_reader_reports_malformed_files_with_their_line() {
    let dir = tempfile::tempdir().unwrap();
    write_tum_fixture(dir.path());
    std::fs::write(dir.path().join("calibration.txt"), "10 11 3.5\n").unwrap();
    let e = TumReader::open(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("calibration.txt:1") && e.contains("found 3"), "{e}");
    std::fs::write(dir.path().join("calibration.txt"), "10 11 3.5 2.5\n").unwrap();
    std::fs::write(dir.path().join("groundtruth.txt"), "# header\n0.995 0 0 0 0 0 0 1\n1.005 1 0 0 0 0 1\n").unwrap();
    let e = TumReader::open(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("groundtruth.txt:3") && e.contains("found 7"), "{e}");
    std::fs::write(dir.path().join("groundtruth.txt"), "").unwrap();
    std::fs::write(dir.path().join("rgb.txt"), "1.0 rgb/1.000000.png\nabc rgb/x.png\n").unwrap();
    let e = TumReader::open(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("rgb.txt:2") && e.contains("abc"), "{e}");
    std::fs::write(dir.path().join("rgb.txt"), "# nothing\n").unwrap();
    let e = TumReader::open(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("rgb.txt") && e.contains("no frames"), "{e}");
    // Through the CLI: exit status 2 and the file and line in the message.
    std::fs::write(dir.path().join("rgb.txt"), "1.0 rgb/1.000000.png\n1.1 rgb/1.100000.png 7\n").unwrap();
    let e = common::run_args_err(&["prepare", "--input", p(dir.path()), "--out", p(&dir.path().join("out")), "--snippet-len", "3"]);
    assert!(e.contains("rgb.txt:2"), "{e}");
}

fn write_seven_scenes_fixture(dir: &Path, frames: usize) {
    std::fs::create_dir_all(dir).unwrap();
    let (w, h) = (8, 6);
    for k in 0..frames {
        write_rgb(&dir.join(format!("frame-{k:06}.color.png")), &vec![0.5; 3 * w * h], w, h).unwrap();
        let mut d = vec![1.5f32; w * h];
        d[0] = 0.0;
        d[1] = 65.535; // raw 65535: invalid in 7-Scenes
        write_depth_png(&dir.join(format!("frame-{k:06}.depth.png")), &DepthMap { width: w, height: h, data_m: d }, 1000.0).unwrap();
        std::fs::write(dir.join(format!("frame-{k:06}.pose.txt")), format!("1 0 0 {}\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 0.1 * k as f64))
            .unwrap();
    }
}

#[test]
fn seven_scenes_reader_reads_depth_poses_and_default_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let seq_dir = dir.path().join("chess/seq-01");
    write_seven_scenes_fixture(&seq_dir, 4);
    let reader = SevenScenesReader::open(&seq_dir, None).unwrap();
    let seq = reader.sequence();
    assert_eq!(seq.name, "chess_seq-01");
    // The colour camera's 525-pixel focal length and the depth camera's 585, scaled
    // from 640x480 to the fixture's 8x6.
    let to_fixture = |f: f64| Intrinsics::new(f, f, 320.0, 240.0).resized(8.0 / 640.0, 6.0 / 480.0);
    assert_eq!(seq.intrinsics, to_fixture(525.0));
    assert_eq!(reader.depth_intrinsics(), to_fixture(585.0));
    assert_eq!(seq.frames.len(), 4);
    assert!((seq.frames[3].timestamp_s - 0.1).abs() < 1e-12);
    assert!((seq.frames[2].world_from_cam.unwrap()[(0, 3)] - 0.2).abs() < 1e-12);
    let f = reader.load_frame(1).unwrap();
    let d = f.depth.unwrap().data_m;
    assert_eq!((d[0], d[1]), (0.0, 0.0), "0 and 65535 are no depth");
    assert!((d[2] - 1.5).abs() < 1e-6);
    // A malformed pose file makes its frame a bad frame, named with its line; a folder
    // without frames is refused.
    std::fs::write(seq_dir.join("frame-000002.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n").unwrap();
    let reader = SevenScenesReader::open(&seq_dir, None).unwrap();
    let e = reader.load_frame(2).unwrap_err().to_string();
    assert!(e.contains("frame-000002.pose.txt:4") && e.contains("found 15") && e.contains("bad frame"), "{e}");
    assert!(reader.load_frame(1).is_ok(), "the other frames load");
    let e = SevenScenesReader::open(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("no 7-Scenes frames"), "{e}");
}

fn redkitchen() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/7scenes-redkitchen");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("note: {} is absent; skipping the real 7-Scenes checks", dir.display());
        None
    }
}

#[test]
fn seven_scenes_sample_reads_and_prepares() {
    let Some(dir) = redkitchen() else { return };
    let reader = SevenScenesReader::open(&dir, None).unwrap();
    let seq = reader.sequence();
    assert_eq!(seq.frames.len(), 600);
    assert_eq!(seq.intrinsics, Intrinsics::new(525.0, 525.0, 320.0, 240.0));
    assert_eq!(reader.depth_intrinsics(), Intrinsics::new(585.0, 585.0, 320.0, 240.0));
    assert!(seq.frames.iter().all(|f| f.depth_path.is_some() && f.world_from_cam.is_some()));
    let f = reader.load_frame(0).unwrap();
    assert_eq!((f.rgb.width, f.rgb.height), (640, 480));
    let mut valid: Vec<f32> = f.depth.unwrap().data_m.into_iter().filter(|&d| d > 0.0).collect();
    let fraction = valid.len() as f64 / (640.0 * 480.0);
    valid.sort_by(f32::total_cmp);
    let median = valid[valid.len() / 2];
    assert!(fraction > 0.6 && median > 1.0 && median < 3.5, "valid {fraction}, median {median} m");
    let m = seq.frames[0].world_from_cam.unwrap();
    assert!((m[(0, 0)] - 0.9093129).abs() < 1e-6 && (m[(2, 3)] - 0.29656917).abs() < 1e-6);
    // prepare: stride 5, a few snippets only.
    let out = tempfile::tempdir().unwrap();
    let log = common::run_args_ok(&[
        "prepare",
        "--input",
        p(&dir),
        "--format",
        "7scenes",
        "--out",
        p(out.path()),
        "--snippet-len",
        "3",
        "--stride",
        "5",
        "--step",
        "40",
        "--val-fraction",
        "0",
    ]);
    // References 5, 45, ..., 565 (frames 0-599).
    assert!(log.contains("15 snippets written"), "{log}");
    let ds = SnippetDataset::open(out.path(), "train", None).unwrap();
    let s = ds.load(0).unwrap();
    assert_eq!((s.width, s.height, s.len()), (256, 144, 3));
    assert!((s.intrinsics.fx - 525.0 * 0.4).abs() < 1e-9 && (s.intrinsics.fy - 525.0 * 0.3).abs() < 1e-9);
    assert!(s.depth_m.as_ref().unwrap().iter().filter(|&&d| d > 0.0).count() > 3 * 256 * 144 / 2);
    assert_eq!(s.poses.as_ref().unwrap().len(), 3);
}

#[test]
fn folder_reader_orders_images_and_matches_depth_and_poses() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("images");
    let depth = dir.path().join("depth");
    std::fs::create_dir_all(&images).unwrap();
    std::fs::create_dir_all(&depth).unwrap();
    for (k, name) in ["img10", "img2", "img1"].iter().enumerate() {
        write_rgb(&images.join(format!("{name}.png")), &[0.2 * k as f32; 3 * 4 * 3], 4, 3).unwrap();
    }
    write_depth_png(&depth.join("img2.png"), &DepthMap { width: 4, height: 3, data_m: vec![3.0; 12] }, 1000.0).unwrap();
    let poses = dir.path().join("poses.txt");
    std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0 0 0 0 1 0\n1 0 0 2 0 1 0 0 0 0 1 0\n").unwrap();
    let mut opts = FolderOptions::new(&images);
    opts.depth_dir = Some(depth.clone());
    opts.poses = Some(poses.clone());
    opts.intrinsics = Some(Intrinsics::new(4.0, 4.0, 1.5, 1.0));
    let reader = FolderReader::open(&opts).unwrap();
    let seq = reader.sequence();
    let names: Vec<String> = seq.frames.iter().map(|f| f.rgb_path.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names, ["img1.png", "img2.png", "img10.png"]);
    assert!(seq.frames[0].depth_path.is_none() && seq.frames[1].depth_path.is_some());
    assert!((seq.frames[2].world_from_cam.unwrap()[(0, 3)] - 2.0).abs() < 1e-12);
    assert!((seq.frames[1].timestamp_s - 1.0 / 30.0).abs() < 1e-12);
    let d = reader.load_frame(1).unwrap().depth.unwrap();
    assert!((d.data_m[5] - 3.0).abs() < 1e-6);
    // Bad input: a pose count that differs, a malformed pose line, no intrinsics, an empty folder.
    std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
    let e = FolderReader::open(&opts).unwrap_err().to_string();
    assert!(e.contains("poses.txt") && e.contains("1 poses") && e.contains("3 images"), "{e}");
    std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 1 0 1 0\n1 0 0 2 0 1 0 0 0 0 1 0\n").unwrap();
    let e = FolderReader::open(&opts).unwrap_err().to_string();
    assert!(e.contains("poses.txt:2"), "{e}");
    opts.poses = None;
    opts.intrinsics = None;
    let e = FolderReader::open(&opts).unwrap_err().to_string();
    assert!(e.contains("no intrinsics"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = common::run_args_err(&[
        "prepare",
        "--format",
        "folder",
        "--input",
        p(&empty),
        "--out",
        p(&dir.path().join("out")),
        "--intrinsics",
        "4 4 1.5 1",
    ]);
    assert!(e.contains("empty") && e.contains("no images"), "{e}");
}

fn lines(path: &Path) -> Vec<String> {
    std::fs::read_to_string(path).unwrap().lines().map(str::to_string).collect()
}

#[test]
fn prepare_round_trip_resume_and_loader() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("syn");
    synth(&src, "corridor", 3, 10);
    let out = dir.path().join("snippets");
    let args = [
        "prepare",
        "--input",
        p(&src),
        "--out",
        p(&out),
        "--snippet-len",
        "3",
        "--height",
        "24",
        "--width",
        "32",
        "--val-fraction",
        "0.25",
    ];
    let log = common::run_args_ok(&args);
    // 8 candidates (refs 1..=8): the last 2 go to val; refs 5 and 6 share frames with
    // the first val snippet (ref 7, frames 6-8) and are dropped.
    assert!(
        log.contains("6 snippets written") && log.contains("2 dropped at the train/val boundary") && log.contains("train 4, val 2"),
        "{log}"
    );
    let name = "syn";
    assert_eq!(lines(&out.join("train.txt")), ["syn 000001", "syn 000002", "syn 000003", "syn 000004"]);
    assert_eq!(lines(&out.join("val.txt")), ["syn 000007", "syn 000008"]);
    let paths = SnippetPaths::new(&out, name, "000004");
    let strip = read_rgb(&paths.image).unwrap();
    assert_eq!((strip.width, strip.height), (96, 24));
    let cam = std::fs::read_to_string(&paths.cam).unwrap();
    assert_eq!(cam.trim().split(',').count(), 9);
    // Intrinsics scaled with the exact footprint mapping (64x48 -> 32x24).
    let reader = TumReader::open(&src, None).unwrap();
    let k = reader.sequence().intrinsics.resized(0.5, 0.5);
    let ds = SnippetDataset::open(&out, "train", None).unwrap();
    assert_eq!(ds.len(), 4);
    let s = ds.load(3).unwrap();
    assert_eq!((s.seq.as_str(), s.id.as_str()), ("syn", "000004"));
    assert_eq!(s.intrinsics, k);
    // Frames are the 2x2 means of the source frames 3, 4, 5; depth likewise; poses as in the file.
    for (n, f) in [3usize, 4, 5].iter().enumerate() {
        let frame = reader.load_frame(*f).unwrap();
        let (rgb, depth) = (frame.rgb, frame.depth.unwrap());
        for (c, i, j) in [(0, 0, 0), (1, 10, 17), (2, 23, 31)] {
            let mean = (0..4).map(|q| rgb.data[c * 64 * 48 + (2 * i + q / 2) * 64 + 2 * j + q % 2]).sum::<f32>() / 4.0;
            let got = s.frames[((n * 3 + c) * 24 + i) * 32 + j];
            assert!((got - mean).abs() <= 0.6 / 255.0, "frame {f} c{c} ({i},{j}): {got} vs {mean}");
            let dmean = (0..4).map(|q| depth.data_m[(2 * i + q / 2) * 64 + 2 * j + q % 2]).sum::<f32>() / 4.0;
            let dgot = s.depth_m.as_ref().unwrap()[(n * 24 + i) * 32 + j];
            assert!((dgot - dmean).abs() < 1.5e-3, "depth {dgot} vs {dmean}");
        }
        let pose = s.poses.as_ref().unwrap()[n].1;
        assert!((pose - frame.world_from_cam.unwrap()).norm() < 1e-6);
    }
    assert_eq!(src_from_ref(&s.poses.as_ref().unwrap().iter().map(|p| p.1).collect::<Vec<_>>()).len(), 2);

    // Resume: nothing rewritten; a removed snippet is written again.
    let log = common::run_args_ok(&args);
    assert!(log.contains("0 snippets written, 6 already complete") && log.contains("6 with depth, 6 with poses"), "{log}");
    std::fs::remove_file(&paths.image).unwrap();
    // As a run killed mid-write leaves it: the resume clears its temporary file too.
    let stale = paths.image.with_file_name(".000004.png.x7Yq2a.tmp");
    std::fs::write(&stale, b"partial").unwrap();
    let log = common::run_args_ok(&args);
    assert!(log.contains("1 snippets written, 5 already complete"), "{log}");
    assert!(!stale.exists());
    // Other settings into the same folder are refused.
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&out), "--snippet-len", "5"]);
    assert!(e.contains("snippets.json") && e.contains("other settings") && e.contains("snippet_len 3 there, 5 now"), "{e}");
    // A held-out sequence name that no input has, a frame size beyond any use and an
    // output that is the input are refused before anything is written.
    let fresh = dir.path().join("fresh");
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&fresh), "--val-sequence", "nosuch"]);
    assert!(e.contains("--val-sequence") && e.contains("\"nosuch\"") && e.contains("syn"), "{e}");
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&fresh), "--height", "100000", "--width", "100000"]);
    assert!(e.contains("--height/--width") && e.contains("8192"), "{e}");
    assert!(!fresh.join("snippets.json").exists());
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&src)]);
    assert!(e.contains("--out") && e.contains("--input"), "{e}");
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&fresh), "--stride", "100"]);
    assert!(e.contains("--stride") && e.contains("no sequence is long enough") && e.contains("syn 10"), "{e}");
    assert!(!fresh.join("snippets.json").exists());
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(src.parent().unwrap())]);
    assert!(e.contains("--out") && e.contains("recording's own folder"), "{e}");
    // A report written over one of the dataset's own files is refused.
    let list = std::fs::read(out.join("train.txt")).unwrap();
    let e = common::run_args_err(&["diagnose", "rotation", "--data", p(&out), "--json", p(&out.join("train.txt"))]);
    assert!(e.contains("--json") && e.contains("--data"), "{e}");
    assert_eq!(std::fs::read(out.join("train.txt")).unwrap(), list);

    // Loader: shapes, determinism, augmentation, tensors.
    let ds = SnippetDataset::open(&out, "train", None).unwrap();
    let mut cfg = LoaderConfig::new(2);
    cfg.seed = 5;
    let loader = Loader::new(ds.clone(), cfg.clone()).unwrap();
    assert_eq!(loader.batches_per_epoch(), 2);
    let batches: Vec<_> = loader.epoch(0).map(|b| b.unwrap()).collect();
    assert_eq!(batches.len(), 2);
    let b = &batches[0];
    assert_eq!((b.batch_size, b.snippet_len, b.height, b.width), (2, 3, 24, 32));
    assert_eq!(b.frames.len(), 2 * 3 * 3 * 24 * 32);
    assert!(b.frames.iter().all(|v| (-1.0..=1.0).contains(v)));
    assert_eq!(b.depth_m.as_ref().unwrap().len(), 2 * 3 * 24 * 32);
    assert!(b.src_from_ref(0).is_some());
    let again: Vec<_> = Loader::new(ds.clone(), cfg.clone()).unwrap().epoch(0).map(|b| b.unwrap()).collect();
    assert_eq!(batches, again, "same seed and epoch, same batches");
    let other: Vec<_> = loader.epoch(1).map(|b| b.unwrap().ids).collect::<Vec<_>>();
    let all_ids = |bs: &[Vec<(String, String)>]| {
        let mut v: Vec<_> = bs.iter().flatten().cloned().collect();
        v.sort();
        v
    };
    assert_eq!(all_ids(&other).len(), 4);
    let t = b.to_tensors(&Device::flex());
    assert_eq!(t.frames.dims(), [2, 3, 3, 24, 32]);
    assert_eq!(t.intrinsics.dims(), [2, 3, 3]);
    assert_eq!(t.depth_valid.unwrap().dims(), [2, 3, 24, 32]);
    let mut aug = cfg.clone();
    aug.augment = Some(Augmentation { colour_prob: 1.0, ..Augmentation::default() });
    let augmented = Loader::new(ds.clone(), aug).unwrap().load_batch(0, 0).unwrap();
    assert_eq!(augmented.ids, b.ids);
    assert_eq!(augmented.frames.len(), b.frames.len());
    assert_ne!(augmented.frames, b.frames);
    for (ka, kb) in augmented.intrinsics.iter().zip(&b.intrinsics) {
        assert!(ka.fx >= kb.fx && ka.fx <= kb.fx * 1.16 && ka.fy >= kb.fy && ka.fy <= kb.fy * 1.16, "{ka:?} vs {kb:?}");
    }
    // GeoNet draws the random scale and crop once per batch.
    let ratio = |i: usize| {
        (
            augmented.intrinsics[i].fx / b.intrinsics[i].fx,
            augmented.intrinsics[i].cx - b.intrinsics[i].cx * augmented.intrinsics[i].fx / b.intrinsics[i].fx,
        )
    };
    let (r0, r1) = (ratio(0), ratio(1));
    assert!((r0.0 - r1.0).abs() < 1e-12 && (r0.1 - r1.1).abs() < 1e-9, "{r0:?} vs {r1:?}");
    // A missing snippet file is an error naming it.
    std::fs::remove_file(SnippetPaths::new(&out, name, "000002").cam).unwrap();
    let mut plain = LoaderConfig::new(4);
    plain.shuffle = false;
    let err = Loader::new(ds, plain).unwrap().epoch(0).next().unwrap().unwrap_err().to_string();
    assert!(err.contains("000002_cam.txt"), "{err}");
}

#[test]
fn prepare_records_the_depth_range_and_validation_uses_it() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("syn");
    synth(&src, "corridor", 3, 8);
    let read_meta =
        |out: &Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(out.join("snippets.json")).unwrap()).unwrap() };
    let base_args = |out: &Path| {
        vec![
            "prepare".to_string(),
            "--input".into(),
            p(&src).into(),
            "--out".into(),
            p(out).into(),
            "--snippet-len".into(),
            "3".into(),
            "--height".into(),
            "24".into(),
            "--width".into(),
            "32".into(),
        ]
    };
    // Indoor default: 10 m, millimetres.
    let indoor = dir.path().join("indoor");
    let args = base_args(&indoor);
    common::run_args_ok(&args);
    let m = read_meta(&indoor);
    assert_eq!((m["max_depth_m"].as_f64(), m["depth_units_per_m"].as_f64()), (Some(10.0), Some(1000.0)), "{m}");
    // An outdoor range: KITTI's 1/256 m units, the same depths within their resolution.
    let far = dir.path().join("far");
    let mut args = base_args(&far);
    args.extend(["--max-depth".into(), "80".into()]);
    let log = common::run_args_ok(&args);
    assert!(log.contains("depth range 80 m"), "{log}");
    let m = read_meta(&far);
    assert_eq!((m["max_depth_m"].as_f64(), m["depth_units_per_m"].as_f64()), (Some(80.0), Some(256.0)), "{m}");
    let (a, b) = (SnippetDataset::open(&indoor, "train", None).unwrap(), SnippetDataset::open(&far, "train", None).unwrap());
    let (da, db) = (a.load(0).unwrap().depth_m.unwrap(), b.load(0).unwrap().depth_m.unwrap());
    assert!(da.iter().zip(&db).all(|(x, y)| (x - y).abs() <= 1.0 / 256.0), "depth strips agree within 1/256 m");
    // Validation scores depth up to the recorded range unless the config says otherwise.
    let mut config = indoor_geonet::train::TrainConfig { data: far.clone(), ..Default::default() };
    assert_eq!(indoor_geonet::train::validation_caps(&config, &b).max_depth_m, 80.0);
    assert_eq!(indoor_geonet::train::validation_caps(&config, &a).max_depth_m, 10.0);
    config.val_max_depth_m = Some(20.0);
    assert_eq!(indoor_geonet::train::validation_caps(&config, &b).max_depth_m, 20.0);
    let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&dir.path().join("bad")), "--max-depth=-1"]);
    assert!(e.contains("--max-depth") && e.contains("positive"), "{e}");
    // A depth map of zeros is named, and its frame used without depth.
    let mut depth_files: Vec<PathBuf> = std::fs::read_dir(src.join("depth")).unwrap().map(|e| e.unwrap().path()).collect();
    depth_files.sort();
    let (w, h) = {
        let d = read_depth_png(&depth_files[0], 5000.0).unwrap();
        (d.width, d.height)
    };
    write_depth_png(&depth_files[0], &DepthMap { width: w, height: h, data_m: vec![0.0; w * h] }, 5000.0).unwrap();
    let holes = dir.path().join("holes");
    let log = common::run_args_ok(&base_args(&holes));
    let name = depth_files[0].file_name().unwrap().to_string_lossy().to_string();
    assert!(log.contains("warning:") && log.contains(&name) && log.contains("no valid depth pixel"), "{log}");
}

#[test]
fn prepare_skips_bad_frames_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("syn");
    synth(&src, "room", 4, 10);
    let files = rgb_files(&src);
    std::fs::remove_file(&files[2]).unwrap(); // missing
    let bytes = std::fs::read(&files[5]).unwrap();
    std::fs::write(&files[5], &bytes[..bytes.len() / 2]).unwrap(); // truncated
    write_rgb(&files[8], &vec![0.5; 3 * 32 * 20], 32, 20).unwrap(); // another size
    let out = dir.path().join("out");
    // Nothing is left to train on: an error (status 2) after the warnings, not a success.
    let log = common::run_args_err(&small_prepare_args(&src, &out, &[]));
    assert!(log.contains("prepared no snippet") && log.contains("of 8 candidate snippets none was kept"), "{log}");
    assert!(!out.join("snippets.json").exists(), "a folder this run made keeps no metadata that would refuse a retry");
    assert!(
        log.contains("warning: skipped frame 2") && log.contains(&files[2].file_name().unwrap().to_string_lossy().to_string()),
        "{log}"
    );
    assert!(log.contains("warning: skipped frame 5"), "{log}");
    assert!(log.contains("warning: skipped frame 8") && log.contains("is 32x20"), "{log}");
    // Snippet r uses frames r-1, r, r+1 (r = 1..=8): every one touches frame 2, 5 or 8.
    assert!(log.contains("3 bad frames skipped"), "{log}");
    assert!(log.contains("0 snippets written") && log.contains("8 dropped for bad frames"), "{log}");
}

#[test]
fn prepare_drops_static_snippets() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("still");
    std::fs::create_dir_all(&src).unwrap();
    // Five identical images and two that differ: only the snippet spanning the change moves.
    for k in 0..7 {
        let v = if k < 5 { 0.4 } else { 0.8 };
        write_rgb(&src.join(format!("{k:03}.png")), &vec![v; 3 * 8 * 6], 8, 6).unwrap();
    }
    let out = dir.path().join("out");
    let log = common::run_args_ok(&[
        "prepare",
        "--format",
        "folder",
        "--input",
        p(&src),
        "--out",
        p(&out),
        "--intrinsics",
        "8 8 3.5 2.5",
        "--snippet-len",
        "3",
        "--height",
        "6",
        "--width",
        "8",
        "--val-fraction",
        "0",
        "--drop-static",
    ]);
    assert!(log.contains("3 dropped as static") && log.contains("2 snippets written"), "{log}");
    assert_eq!(lines(&out.join("train.txt")), ["still 000004", "still 000005"]);
}

#[test]
fn relative_pose_convention_matches_the_warp() {
    // src_from_ref = inverse(world_from_src) * world_from_ref maps reference-camera
    // points into the source camera.
    let mut world_from_ref = Matrix4::identity();
    world_from_ref[(2, 3)] = 1.0;
    let mut world_from_src = Matrix4::identity();
    world_from_src[(2, 3)] = 1.5;
    let rel = src_from_ref(&[world_from_src, world_from_ref, world_from_src]);
    // A point 2 m in front of the reference camera is 1.5 m in front of the source.
    let p = rel[0] * nalgebra::Vector4::new(0.0, 0.0, 2.0, 1.0);
    assert!((p.z - 1.5).abs() < 1e-12);
}

/// `prepare --frames START:END` keeps those frame positions of each recording; a
/// malformed range is refused naming the flag.
#[test]
fn prepare_keeps_the_frame_range_and_names_a_bad_one() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    synth(&src, "corridor", 3, 12);
    let out = dir.path().join("out");
    let log = common::run_args_ok(&[
        "prepare",
        "--input",
        p(&src),
        "--out",
        p(&out),
        "--snippet-len",
        "3",
        "--frames",
        "2:9",
        "--val-fraction",
        "0",
    ]);
    // Frames 2..9 are 7 frames: 5 three-frame snippets, all in train.txt.
    assert!(log.contains("5 snippets written") && log.contains("train 5, val 0"), "{log}");
    let listed = std::fs::read_to_string(out.join("train.txt")).unwrap();
    assert_eq!(listed.lines().count(), 5, "{listed}");
    for (bad, why) in [("9:3", "START must be below END"), ("a:5", "is not a frame position"), ("12", "no ':'")] {
        let e = common::run_args_err(&["prepare", "--input", p(&src), "--out", p(&out), "--frames", bad]);
        assert!(e.contains("--frames") && e.contains(why), "{bad}: {e}");
    }
    let e = common::run_args_err(&[
        "prepare",
        "--input",
        p(&src),
        "--out",
        p(&dir.path().join("none")),
        "--snippet-len",
        "3",
        "--frames",
        "40:",
    ]);
    assert!(e.contains("--frames") && e.contains("no recording has a frame in that range"), "{e}");
}

/// The first batch (2 snippets of 3 frames, `stride` source frames apart, in order) of a
/// small synthetic `scene` of `frames` frames, once per loader variant (each a change
/// to the plain in-order configuration).
fn first_batches(
    scene: &str,
    seed: u64,
    frames: usize,
    stride: &str,
    variants: &[&dyn Fn(&mut LoaderConfig)],
) -> Vec<indoor_geonet::data::Batch> {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("syn");
    synth(&src, scene, seed, frames);
    let out = dir.path().join("prep");
    common::run_args_ok(&[
        "prepare",
        "--input",
        p(&src),
        "--out",
        p(&out),
        "--snippet-len",
        "3",
        "--stride",
        stride,
        "--val-fraction",
        "0",
    ]);
    let ds = SnippetDataset::open(&out, "train", None).unwrap();
    variants
        .iter()
        .map(|change| {
            let mut cfg = LoaderConfig::new(2);
            cfg.shuffle = false;
            change(&mut cfg);
            Loader::new(ds.clone(), cfg).unwrap().load_batch(0, 0).unwrap()
        })
        .collect()
}

/// The first batch of a small synthetic corridor (3 source frames between snippet
/// frames), plain and with `augmentation`.
fn plain_and_augmented(augmentation: Augmentation) -> (indoor_geonet::data::Batch, indoor_geonet::data::Batch) {
    let mut b = first_batches("corridor", 3, 10, "3", &[&|_| {}, &|c| c.augment = Some(augmentation.clone())]);
    let augmented = b.pop().unwrap();
    (b.pop().unwrap(), augmented)
}

/// Sample `s`'s first neighbour of `b` warped into its reference with the batch's own
/// reference depth and recorded pose: the image (planar RGB) and the valid mask.
fn warp_first_neighbour(b: &indoor_geonet::data::Batch, s: usize) -> (Vec<f32>, Vec<f32>) {
    let dev = Device::flex();
    let (n, h, w) = (b.snippet_len, b.height, b.width);
    let plane = 3 * h * w;
    let frame = b.frames[s * n * plane..(s * n + 1) * plane].to_vec();
    let r = n / 2;
    let depth = b.depth_m.as_ref().unwrap()[(s * n + r) * h * w..(s * n + r + 1) * h * w].to_vec();
    let pose = b.src_from_ref(s).unwrap()[0];
    let out = inverse_warp(
        Tensor::<4>::from_data(TensorData::new(frame, [1, 3, h, w]), &dev),
        Tensor::<4>::from_data(TensorData::new(depth, [1, 1, h, w]), &dev),
        pose_tensor(&pose, &dev),
        b.intrinsics[s].to_tensor(1, &dev, DType::F32),
        WarpOptions::default(),
    );
    (out.image.into_data().try_into_vec_as::<f32>().unwrap(), out.valid.into_data().try_into_vec_as::<f32>().unwrap())
}

/// Mean absolute difference ([-1, 1] units) between `image` and sample `s`'s reference
/// over the pixels where `valid` is set (all pixels without a mask), and their count.
fn reference_difference(b: &indoor_geonet::data::Batch, s: usize, image: &[f32], valid: Option<&[f32]>) -> (f64, usize) {
    let (n, h, w) = (b.snippet_len, b.height, b.width);
    let plane = 3 * h * w;
    let reference = &b.frames[(s * n + n / 2) * plane..(s * n + n / 2 + 1) * plane];
    let (mut sum, mut count) = (0.0, 0);
    for i in 0..h * w {
        if valid.is_none_or(|v| v[i] > 0.5) {
            count += 1;
            for c in 0..3 {
                sum += (image[c * h * w + i] - reference[c * h * w + i]).abs() as f64;
            }
        }
    }
    (sum / (3 * count.max(1)) as f64, count)
}

/// Weak rectification (`LoaderConfig::rectify`) turns each neighbour to its reference's
/// orientation: with the recorded rotations the rectified neighbour, its depth and its
/// new pose (the reference's rotation, its own centre) still warp into the reference
/// as well as the plain ones do, the pose has no rotation left, and the neighbour as
/// it is lies closer to the reference than before. Rotations the wrong way round, or
/// poses not rectified with the frames, fail this.
#[test]
fn rectified_snippets_keep_their_geometry_and_lose_their_turns() {
    let batches =
        first_batches("room", 1, 16, "6", &[&|_| {}, &|c| c.rectify = Rectification::Recorded, &|c| c.rectify = Rectification::Estimated]);
    let (plain, rectified, estimated) = (&batches[0], &batches[1], &batches[2]);
    let (n, h, w) = (plain.snippet_len, plain.height, plain.width);
    let plane = 3 * h * w;
    for s in 0..plain.batch_size {
        let turn = plain.src_from_ref(s).unwrap()[0].fixed_view::<3, 3>(0, 0).into_owned();
        let angle = ((turn.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        assert!(angle > 1.0, "sample {s}: the fixture's camera turns only {angle:.2} degrees");
        let rect_pose = rectified.src_from_ref(s).unwrap()[0];
        assert!((rect_pose.fixed_view::<3, 3>(0, 0).into_owned() - nalgebra::Matrix3::identity()).norm() < 1e-9, "{rect_pose}");
        let plain_pose = plain.src_from_ref(s).unwrap()[0];
        // The neighbour's centre in the reference frame is unchanged.
        let centre = |m: &Matrix4<f64>| -(m.fixed_view::<3, 3>(0, 0).transpose() * m.fixed_view::<3, 1>(0, 3));
        assert!((centre(&rect_pose) - centre(&plain_pose)).norm() < 1e-9);
        let (img_p, valid_p) = warp_first_neighbour(plain, s);
        let (img_r, valid_r) = warp_first_neighbour(rectified, s);
        let (err_p, count_p) = reference_difference(plain, s, &img_p, Some(&valid_p));
        let (err_r, count_r) = reference_difference(rectified, s, &img_r, Some(&valid_r));
        assert!(count_r > count_p / 2, "sample {s}: {count_r} valid pixels rectified, {count_p} plain");
        assert!(err_r < 1.3 * err_p + 0.01, "sample {s}: warp error {err_r:.4} rectified, {err_p:.4} plain");
        let as_is = |b: &indoor_geonet::data::Batch| reference_difference(b, s, &b.frames[s * n * plane..(s * n + 1) * plane], None).0;
        let (still_p, still_r) = (as_is(plain), as_is(rectified));
        assert!(still_r < 0.9 * still_p, "sample {s}: neighbour vs reference {still_r:.4} rectified, {still_p:.4} plain");
        // The reference itself is untouched.
        let reference = |b: &indoor_geonet::data::Batch| b.frames[(s * n + 1) * plane..(s * n + 2) * plane].to_vec();
        assert_eq!(reference(plain), reference(rectified));
    }
    // The images alone: the estimated rotations rectify too (less exactly).
    for s in 0..plain.batch_size {
        let as_is = |b: &indoor_geonet::data::Batch| reference_difference(b, s, &b.frames[s * n * plane..(s * n + 1) * plane], None).0;
        assert!(as_is(estimated) < 0.9 * as_is(plain), "sample {s}");
    }
}

/// The left-right mirror of the loader (`Augmentation::flip_prob`) mirrors a snippet's
/// frames, depth, principal point and poses together: warping the mirrored neighbour with
/// the mirrored depth and pose gives the mirror of the plain warp, pixel for pixel. A
/// principal point off by one pixel (`W - cx`) or unmirrored poses fail this.
#[test]
fn mirrored_snippets_warp_as_the_mirror_of_the_plain_ones() {
    let (plain, flipped) = plain_and_augmented(Augmentation::flip_only(1.0));
    let (h, w) = (plain.height, plain.width);
    let mirror = |v: &[f32]| -> Vec<f32> { v.chunks(w).flat_map(|row| row.iter().rev().copied()).collect() };
    assert_eq!(flipped.frames, mirror(&plain.frames));
    assert_eq!(flipped.depth_m.as_ref().unwrap(), &mirror(plain.depth_m.as_ref().unwrap()));
    let (kp, kf) = (plain.intrinsics[0], flipped.intrinsics[0]);
    assert_eq!((kf.fx, kf.fy, kf.cy), (kp.fx, kp.fy, kp.cy));
    assert!((kf.cx - (w as f64 - 1.0 - kp.cx)).abs() < 1e-12, "{kf:?} vs {kp:?}");

    for s in 0..plain.batch_size {
        let (img_p, valid_p) = warp_first_neighbour(&plain, s);
        let (img_f, valid_f) = warp_first_neighbour(&flipped, s);
        let (img_m, valid_m) = (mirror(&img_p), mirror(&valid_p));
        let (mut worst, mut count) = (0.0f32, 0);
        for i in 0..h * w {
            if valid_m[i] > 0.5 && valid_f[i] > 0.5 {
                count += 1;
                for c in 0..3 {
                    worst = worst.max((img_f[c * h * w + i] - img_m[c * h * w + i]).abs());
                }
            }
        }
        let agree = valid_m.iter().zip(&valid_f).filter(|(a, b)| (**a > 0.5) == (**b > 0.5)).count();
        assert!(count > h * w / 2 && agree >= h * w - 2 * h, "sample {s}: {count} valid, {agree} agree");
        assert!(worst < 1e-3, "sample {s}: mirrored warp differs by {worst}");
    }
}

/// Time reversal (`Augmentation::reverse_prob`) plays a snippet backwards: frames, depth
/// and poses in reverse order, the reference in the middle, so the first neighbour's
/// recorded motion is the plain snippet's last neighbour's.
#[test]
fn reversed_snippets_swap_their_neighbours() {
    let (plain, reversed) = plain_and_augmented(Augmentation::reverse_only(1.0));
    let (n, h, w) = (plain.snippet_len, plain.height, plain.width);
    for s in 0..plain.batch_size {
        for f in 0..n {
            let frame = |b: &indoor_geonet::data::Batch, f: usize| b.frames[(s * n + f) * 3 * h * w..(s * n + f + 1) * 3 * h * w].to_vec();
            let depth = |b: &indoor_geonet::data::Batch, f: usize| {
                b.depth_m.as_ref().unwrap()[(s * n + f) * h * w..(s * n + f + 1) * h * w].to_vec()
            };
            assert_eq!(frame(&reversed, f), frame(&plain, n - 1 - f));
            assert_eq!(depth(&reversed, f), depth(&plain, n - 1 - f));
        }
        let (pr, pp) = (reversed.src_from_ref(s).unwrap(), plain.src_from_ref(s).unwrap());
        assert!((pr[0] - pp[1]).norm() < 1e-12 && (pr[1] - pp[0]).norm() < 1e-12);
        assert!((pp[0] - pp[1]).norm() > 1e-3, "the neighbours' motions differ");
    }
}

/// Random turns of the neighbours (`Augmentation::rotate_deg`) keep each snippet a
/// consistent scene: the turned neighbour, with the reference's depth and its turned
/// pose, warps into the reference about as well as the plain one, while its pose now
/// turns by a different angle and the neighbour as it is no longer equals the plain
/// one. Frames turned without their poses (or the other way round) fail this.
#[test]
fn randomly_turned_neighbours_keep_their_geometry() {
    let (plain, turned) = plain_and_augmented(Augmentation::rotate_only(4.0));
    let (n, h, w) = (plain.snippet_len, plain.height, plain.width);
    let plane = 3 * h * w;
    let angle = |m: &Matrix4<f64>| ((m.fixed_view::<3, 3>(0, 0).trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    for s in 0..plain.batch_size {
        let (pp, pt) = (plain.src_from_ref(s).unwrap(), turned.src_from_ref(s).unwrap());
        for (a, b) in pp.iter().zip(&pt) {
            assert!((angle(a) - angle(b)).abs() > 0.05 && angle(b) < angle(a) + 4.0 * 3f64.sqrt() + 1e-6, "{a} vs {b}");
        }
        let (img_p, valid_p) = warp_first_neighbour(&plain, s);
        let (img_t, valid_t) = warp_first_neighbour(&turned, s);
        let (err_p, count_p) = reference_difference(&plain, s, &img_p, Some(&valid_p));
        let (err_t, count_t) = reference_difference(&turned, s, &img_t, Some(&valid_t));
        assert!(count_t > count_p / 2, "sample {s}: {count_t} valid pixels turned, {count_p} plain");
        assert!(err_t < 1.3 * err_p + 0.01, "sample {s}: warp error {err_t:.4} turned, {err_p:.4} plain");
        // The turned neighbour with the plain pose is misplaced.
        let mut stale = turned.clone();
        stale.world_from_cam = plain.world_from_cam.clone();
        let (img_s, valid_s) = warp_first_neighbour(&stale, s);
        let (err_s, _) = reference_difference(&stale, s, &img_s, Some(&valid_s));
        assert!(err_s > 1.3 * err_t, "sample {s}: warp error {err_s:.4} with the plain pose, {err_t:.4} with the turned one");
        let frame = |b: &indoor_geonet::data::Batch, f: usize| b.frames[(s * n + f) * plane..(s * n + f + 1) * plane].to_vec();
        assert_eq!(frame(&turned, n / 2), frame(&plain, n / 2), "the reference is untouched");
    }
}

#[test]
fn prepare_chooses_the_stride_from_the_recorded_parallax() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("corridor");
    synth(&seq, "corridor", 2, 40);
    let prepare = |out: &Path, stride: &str| {
        common::run_args_ok(&[
            "prepare",
            "--input",
            p(&seq),
            "--out",
            p(out),
            "--snippet-len",
            "3",
            "--height",
            "48",
            "--width",
            "64",
            "--val-fraction",
            "0",
            "--stride",
            stride,
            "--target-parallax",
            "0.5",
        ])
    };
    let auto = dir.path().join("auto");
    let log = prepare(&auto, "auto");
    let chosen = log.lines().find(|l| l.ends_with("<- chosen")).unwrap_or_else(|| panic!("no chosen stride in {log}"));
    let stride: usize = chosen.trim_start_matches("stride").trim().split(':').next().unwrap().parse().unwrap();
    let parallax: f64 = chosen.split("parallax ").nth(1).unwrap().split(" px").next().unwrap().parse().unwrap();
    assert!(parallax >= 0.5 && (1..=5).contains(&stride), "{log}");
    // The stride before it falls short of the target: the fewest frames that reach it.
    if stride > 1 {
        let before = log.lines().find(|l| l.starts_with(&format!("stride {:>2}:", stride - 1))).unwrap();
        let p_before: f64 = before.split("parallax ").nth(1).unwrap().split(" px").next().unwrap().parse().unwrap();
        assert!(p_before < 0.5 && p_before < parallax, "{log}");
    }
    // The same snippets as the explicit stride.
    let fixed = dir.path().join("fixed");
    prepare(&fixed, &stride.to_string());
    assert_eq!(lines(&auto.join("train.txt")), lines(&fixed.join("train.txt")));
    assert_eq!(lines(&auto.join("train.txt")).len(), 40 - 2 * stride);
    // A folder of images without poses or depth cannot choose.
    let plain = dir.path().join("plain");
    std::fs::create_dir_all(&plain).unwrap();
    for k in 0..4 {
        write_rgb(&plain.join(format!("{k:03}.png")), &[0.1 * k as f32; 3 * 8 * 6], 8, 6).unwrap();
    }
    let e = common::run_args_err(&[
        "prepare",
        "--format",
        "folder",
        "--input",
        p(&plain),
        "--out",
        p(&dir.path().join("o")),
        "--intrinsics",
        "8 8 3.5 2.5",
        "--stride",
        "auto",
    ]);
    assert!(e.contains("--stride") && e.contains("poses") && e.contains("give a number of frames"), "{e}");
    let e = common::run_args_err(&[
        "prepare",
        "--input",
        p(&seq),
        "--out",
        p(&dir.path().join("o")),
        "--stride",
        "auto",
        "--target-parallax",
        "0",
    ]);
    assert!(e.contains("--target-parallax") && e.contains("positive number of pixels"), "{e}");
    let e = common::run_args_err(&["prepare", "--input", p(&seq), "--out", p(&dir.path().join("o")), "--stride", "fast"]);
    assert!(e.contains("neither `auto` nor a number"), "{e}");
}

/// A depth list or trajectory whose timestamps pair with no colour frame (a clock
/// offset) is warned about, naming the file, instead of being dropped in silence.
#[test]
fn tum_lists_that_pair_with_no_frame_are_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("shifted");
    synth(&src, "corridor", 1, 6);
    for list in ["depth.txt", "groundtruth.txt"] {
        let path = src.join(list);
        let shifted: String = std::fs::read_to_string(&path)
            .unwrap()
            .lines()
            .map(|l| match l.split_once(' ') {
                Some((t, rest)) if !l.starts_with('#') => format!("{} {rest}\n", t.parse::<f64>().unwrap() + 100.0),
                _ => format!("{l}\n"),
            })
            .collect();
        std::fs::write(&path, shifted).unwrap();
    }
    let out = dir.path().join("out");
    let log =
        common::run_args_ok(&["prepare", "--input", p(&src), "--out", p(&out), "--snippet-len", "3", "--height", "24", "--width", "32"]);
    assert!(log.contains("depth.txt: none of its 6 depth maps lies within 20 ms"), "{log}");
    assert!(log.contains("groundtruth.txt: none of its 6 poses lies within 20 ms"), "{log}");
    assert!(log.contains("0 with depth, 0 with poses"), "{log}");
}

/// Damaged files of a 7-Scenes folder are bad frames, each named and counted, and the
/// snippets that need them are dropped: a JPEG cut short (its decoder would fill the
/// rest with grey) and a pose with NaN in its first row (it had dropped snippets without
/// a word).
#[test]
fn a_cut_jpeg_and_a_nan_pose_are_named_and_counted_as_bad_frames() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq-01");
    std::fs::create_dir_all(&seq).unwrap();
    let (w, h) = (160u32, 120u32);
    for i in 0..12u32 {
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([((x * 7 + i * 3) % 256) as u8, ((y * 5 + x) % 256) as u8, ((x ^ y) % 256) as u8])
        });
        img.save(seq.join(format!("frame-{i:06}.color.jpg"))).unwrap();
        let depth = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(w, h, image::Luma([2000]));
        depth.save(seq.join(format!("frame-{i:06}.depth.png"))).unwrap();
        let z = 0.01 * i as f64;
        std::fs::write(seq.join(format!("frame-{i:06}.pose.txt")), format!("1 0 0 0\n0 1 0 0\n0 0 1 {z}\n0 0 0 1\n")).unwrap();
    }
    let cut = seq.join("frame-000006.color.jpg");
    let bytes = std::fs::read(&cut).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(seq.join("frame-000003.pose.txt"), "nan 0 0 0\n0 1 0 0\n0 0 1 0.03\n0 0 0 1\n").unwrap();
    let out = dir.path().join("out");
    let log = common::run_args_ok(&small_prepare_args(&seq, &out, &["--format", "7scenes", "--stride", "1"]));
    assert!(log.contains("frame-000006.color.jpg") && log.contains("incomplete or corrupt JPEG"), "{log}");
    assert!(log.contains("frame-000003.pose.txt:1") && log.contains("non-finite"), "{log}");
    // 10 snippets of 12 frames; frames 3 and 6 are each in 3 of them (references 2-4, 5-7).
    assert!(log.contains("4 snippets written") && log.contains("6 dropped for bad frames (2 bad frames skipped)"), "{log}");
}

/// Runs `prepare` on 12 frames cut into 3-frame snippets at stride 1 (10 candidates),
/// with `extra` arguments; returns the log.
fn prepare_twelve(input: &Path, out: &Path, extra: &[&str]) -> String {
    common::run_args_ok(&small_prepare_args(input, out, &[&["--stride", "1"], extra].concat()))
}

/// Damaged poses in a TUM `groundtruth.txt` and in a folder's poses file are bad frames
/// named with FILE:LINE and counted, like 7-Scenes' (they had refused the whole
/// recording): a NaN entry, a zero quaternion, a rotation that is not orthonormal, an
/// infinite translation.
#[test]
fn damaged_tum_and_folder_poses_are_named_and_counted_as_bad_frames() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    synth(&src, "corridor", 3, 12);
    // Frames 3 and 8: groundtruth.txt lines 7 and 12 (three comment lines first).
    let gt = src.join("groundtruth.txt");
    let mut lines: Vec<String> = std::fs::read_to_string(&gt).unwrap().lines().map(String::from).collect();
    let t3 = lines[6].split_whitespace().next().unwrap().to_string();
    lines[6] = format!("{t3} nan 0 0 0 0 0 1");
    let t8 = lines[11].split_whitespace().next().unwrap().to_string();
    lines[11] = format!("{t8} 0 0 0 0 0 0 0");
    std::fs::write(&gt, lines.join("\n") + "\n").unwrap();
    let log = prepare_twelve(&src, &dir.path().join("tum"), &[]);
    assert!(log.contains("groundtruth.txt:7") && log.contains("non-finite"), "{log}");
    assert!(log.contains("groundtruth.txt:12") && log.contains("norm 0.0000"), "{log}");
    // Frames 3 and 8 are each in 3 of the 10 snippets (references 2-4 and 7-9).
    assert!(log.contains("4 snippets written") && log.contains("6 dropped for bad frames (2 bad frames skipped)"), "{log}");

    let poses = dir.path().join("poses.txt");
    let line = |i: usize| match i {
        3 => "1 0 0 0 0 1 0 0 0 0 1.5 0.15".to_string(),
        8 => "1 0 0 inf 0 1 0 0 0 0 1 0.4".to_string(),
        _ => format!("1 0 0 0 0 1 0 0 0 0 1 {}", 0.05 * i as f64),
    };
    std::fs::write(&poses, (0..12).map(|i| line(i) + "\n").collect::<String>()).unwrap();
    let log = prepare_twelve(&src.join("rgb"), &dir.path().join("folder"), &["--format", "folder", "--poses", p(&poses)]);
    assert!(log.contains("poses.txt:4") && log.contains("orthonormal"), "{log}");
    assert!(log.contains("poses.txt:9") && log.contains("\"inf\""), "{log}");
    assert!(log.contains("4 snippets written") && log.contains("6 dropped for bad frames (2 bad frames skipped)"), "{log}");
    // A line no pose format has still refuses the file, naming the line.
    std::fs::write(&poses, (0..12).map(|i| if i == 5 { "1 2 3\n".to_string() } else { line(i) + "\n" }).collect::<String>()).unwrap();
    let e = common::run_args_err(&[
        "prepare",
        "--input",
        p(&src.join("rgb")),
        "--format",
        "folder",
        "--poses",
        p(&poses),
        "--out",
        p(&dir.path().join("refused")),
    ]);
    assert!(e.contains("poses.txt:6") && e.contains("found 3 numbers"), "{e}");
}

/// `prepare` writes `manifest.sha256` (sha256sum's format) over every snippet file;
/// `prepare --verify` checks it, and the loader refuses a snippet file changed since,
/// naming it, rather than training on it.
#[test]
fn the_manifest_catches_a_changed_snippet_file() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    synth(&src, "corridor", 3, 12);
    let out = dir.path().join("out");
    common::run_args_ok(&small_prepare_args(&src, &out, &[]));
    let manifest = std::fs::read_to_string(out.join("manifest.sha256")).unwrap();
    let ds = SnippetDataset::open(&out, "train", None).unwrap();
    assert_eq!(manifest.lines().count(), 4 * ds.len(), "strip, depth, cam and pose of each snippet: {manifest}");
    let ok = common::run_args_ok(&["prepare", "--verify", "--out", p(&out)]);
    assert!(ok.contains("ok:"), "{ok}");
    // One byte of one pose file changed: a valid number still, so only the digest sees it.
    let (seq, id) = ds.entries()[1].clone();
    let pose = SnippetPaths::new(&out, &seq, &id).pose;
    let text = std::fs::read_to_string(&pose).unwrap();
    let changed = text.replacen('0', "1", 1);
    assert_ne!(text, changed);
    std::fs::write(&pose, changed).unwrap();
    let name = pose.file_name().unwrap().to_string_lossy().to_string();
    let e = common::run_args_err(&["prepare", "--verify", "--out", p(&out)]);
    assert!(e.contains(&name) && e.contains("damaged snippet file"), "{e}");
    let e = SnippetDataset::open(&out, "train", None).unwrap().load(1).unwrap_err().to_string();
    assert!(e.contains(&name) && e.contains("SHA-256"), "{e}");
    assert!(SnippetDataset::open(&out, "train", None).unwrap().load(0).is_ok(), "the other snippets load");
}
