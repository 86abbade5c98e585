//! A mutation fuzz suite over every reader of user files: pose files of each format,
//! intrinsics and calibration files, depth and colour images, a prepared dataset's
//! `snippets.json` and split lists, checkpoint files and training configurations. Each
//! reader gets valid inputs changed at random (bits flipped, bytes replaced by ones that
//! parsers trip on, cuts, deletions, repeats, numbers replaced by extreme ones) and must
//! return an error or a valid value: never panic. The cases are drawn from a fixed seed,
//! so a failure reproduces; `INDOOR_GEONET_FUZZ_CASES` sets the cases per reader (150 by
//! default, what CI runs in seconds; docs/development.md gives a maintainer's long run).
//!
//! Hand-written rather than with `proptest` or `cargo fuzz`: neither is available to
//! this project's offline builds, and a seeded mutator of valid files is what they would
//! do here. Not checked: allocation size (a capping allocator needs `unsafe`, which only
//! `cpu` may hold); the readers bound what they allocate themselves (image sides, counts).

mod common;

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::Path;

use indoor_geonet::data::SplitMix64;

/// Cases per reader.
fn cases() -> usize {
    std::env::var("INDOOR_GEONET_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(150)
}

/// Bytes that parsers of numbers, JSON, TOML and binary headers trip on.
const INTERESTING: &[u8] = b"\x00\xff-+.eEnaiNI9\n\r \t\"{}[]=:,#\\";
/// Numbers that stress parsers and later arithmetic.
const EXTREME: &[&str] = &["nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "0", "-0", "99999999999999999999", "4294967296", "-1"];

/// `seed` changed by one to four random mutations.
fn mutate(seed: &[u8], rng: &mut SplitMix64) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = if b.is_empty() { 0 } else { rng.below(b.len()) };
        match rng.below(7) {
            0 if !b.is_empty() => b[at] ^= 1 << rng.below(8),
            1 if !b.is_empty() => b[at] = INTERESTING[rng.below(INTERESTING.len())],
            2 => b.truncate(at),
            3 if !b.is_empty() => {
                let end = (at + 1 + rng.below(16)).min(b.len());
                b.drain(at..end);
            }
            4 if !b.is_empty() => {
                let end = (at + 1 + rng.below(64)).min(b.len());
                let copy = b[at..end].to_vec();
                let to = rng.below(b.len() + 1);
                b.splice(to..to, copy);
            }
            5 => {
                // A number (a run of digits, signs and points) replaced by an extreme one.
                let is_num = |c: u8| c.is_ascii_digit() || c == b'.' || c == b'-' || c == b'e';
                if let Some(start) = (at..b.len()).find(|&i| b[i].is_ascii_digit()) {
                    let end = (start..b.len()).find(|&i| !is_num(b[i])).unwrap_or(b.len());
                    b.splice(start..end, EXTREME[rng.below(EXTREME.len())].bytes());
                }
            }
            _ => {
                let junk: Vec<u8> = (0..1 + rng.below(8)).map(|_| rng.next_u64() as u8).collect();
                b.splice(at..at, junk);
            }
        }
    }
    b
}

/// Runs `read` on `cases()` mutations of each of `seeds`; `read` returns `Err` for a
/// refused input, `Ok(Err(why))` for an accepted but invalid value, `Ok(Ok(()))` for a
/// valid one. Panics and invalid values are collected and reported together.
fn fuzz(name: &str, seeds: &[Vec<u8>], read: impl Fn(&[u8]) -> Result<Result<(), String>, String>) {
    let mut rng = SplitMix64::new(name.bytes().fold(0u64, |h, c| h.wrapping_mul(31).wrapping_add(c as u64)));
    let mut failures = Vec::new();
    let (mut refused, mut accepted) = (0, 0);
    for seed in seeds {
        // The valid input itself reads.
        assert!(matches!(read(seed), Ok(Ok(()))), "{name}: the unmutated input does not read: {:?}", read(seed));
    }
    for case in 0..cases() {
        let input = mutate(&seeds[case % seeds.len()], &mut rng);
        match catch_unwind(AssertUnwindSafe(|| read(&input))) {
            Ok(Err(_)) => refused += 1,
            Ok(Ok(Ok(()))) => accepted += 1,
            Ok(Ok(Err(why))) => failures.push(format!("case {case}: accepted an invalid value ({why}) from {:?}", preview(&input))),
            Err(panic) => {
                let msg = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
                failures.push(format!("case {case}: panicked ({}) on {:?}", msg.unwrap_or_default(), preview(&input)));
            }
        }
    }
    assert!(failures.is_empty(), "{name}: {} of {} cases failed:\n{}", failures.len(), cases(), failures.join("\n"));
    eprintln!("{name}: {} cases, {refused} refused, {accepted} read as valid", cases());
}

/// The first bytes of an input, for a failure message.
fn preview(b: &[u8]) -> String {
    String::from_utf8_lossy(&b[..b.len().min(120)]).into_owned()
}

/// Writes `bytes` to `dir/name` and returns the path.
fn file(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn finite_rigid(m: &nalgebra::Matrix4<f64>) -> Result<(), String> {
    if m.iter().all(|v| v.is_finite()) { Ok(()) } else { Err(format!("a non-finite pose {m:?}")) }
}

#[test]
fn pose_lines_and_files_of_every_format() {
    let dir = tempfile::tempdir().unwrap();
    let tum = vec![b"1305031102.175304 1.3405 0.6266 1.6575 0.6574 0.6126 -0.2949 -0.3248".to_vec()];
    fuzz("TUM pose line", &tum, |b| {
        let text = String::from_utf8_lossy(b);
        let (t, m) = indoor_geonet::data::parse_pose_line(&text, Path::new("groundtruth.txt"), 1).map_err(|e| e.to_string())?;
        Ok(if t.is_finite() { finite_rigid(&m) } else { Err(format!("timestamp {t}")) })
    });
    let kitti = vec![
        b"1 0 0 0.5 0 1 0 0.1 0 0 1 2.0".to_vec(),
        b"9.999e-01 1.0e-03 -2e-02 -4.7e-02 -1e-03 9.99e-01 1.4e-03 -2.8e-02 2e-02 -1.4e-03 9.99e-01 8.58e-01".to_vec(),
    ];
    fuzz("KITTI pose line", &kitti, |b| {
        let m = indoor_geonet::data::parse_kitti_pose(&String::from_utf8_lossy(b), Path::new("00.txt"), 1).map_err(|e| e.to_string())?;
        Ok(finite_rigid(&m))
    });
    // 7-Scenes: one frame's pose file, read when the recording opens and the frame loads.
    let seq = dir.path().join("seq-01");
    std::fs::create_dir_all(&seq).unwrap();
    indoor_geonet::io::write_rgb(&seq.join("frame-000000.color.png"), &vec![0.5; 3 * 8 * 8], 8, 8).unwrap();
    let pose =
        vec![b"0.8660254 -0.5 0 0.3\n0.5 0.8660254 0 0.2\n0 0 1 1.5\n0 0 0 1\n".to_vec(), b"1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1".to_vec()];
    fuzz("7-Scenes pose file", &pose, |b| {
        std::fs::write(seq.join("frame-000000.pose.txt"), b).unwrap();
        use indoor_geonet::data::SequenceReader;
        let r = indoor_geonet::data::SevenScenesReader::open(&seq, None).map_err(|e| e.to_string())?;
        r.load_frame(0).map_err(|e| e.to_string())?;
        Ok(r.sequence().frames[0].world_from_cam.as_ref().map_or(Err("no pose".to_string()), finite_rigid))
    });
}

#[test]
fn intrinsics_and_calibration_files() {
    let dir = tempfile::tempdir().unwrap();
    let valid = |k: indoor_geonet::geometry::Intrinsics| {
        let ok = [k.fx, k.fy].iter().all(|v| v.is_finite() && *v > 0.0) && k.cx.is_finite() && k.cy.is_finite();
        if ok { Ok(()) } else { Err(format!("intrinsics {k:?}")) }
    };
    fuzz("--intrinsics", &[b"525 525 319.5 239.5".to_vec()], |b| {
        Ok(valid(indoor_geonet::geometry::Intrinsics::parse(&String::from_utf8_lossy(b), "--intrinsics").map_err(|e| e.to_string())?))
    });
    let calib = vec![b"# fx fy cx cy\n525 525 319.5 239.5\n".to_vec(), b"525 0 319.5\n0 525 239.5\n0 0 1\n".to_vec()];
    fuzz("calibration.txt", &calib, |b| {
        Ok(valid(indoor_geonet::data::read_calibration(&file(dir.path(), "calibration.txt", b)).map_err(|e| e.to_string())?))
    });
    let kitti = vec![
        b"P0: 7.18e+02 0 6.07e+02 0 0 7.18e+02 1.85e+02 0 0 0 1 0\nP1: 7.18e+02 0 6.07e+02 -3.86e+02 0 7.18e+02 1.85e+02 0 0 0 1 0\nP2: 7.18e+02 0 6.07e+02 4.54e+01 0 7.18e+02 1.85e+02 -1.13e-01 0 0 1 3.78e-03\n"
            .to_vec(),
    ];
    fuzz("KITTI calib.txt", &kitti, |b| {
        let (k, t) = indoor_geonet::data::read_kitti_odometry_calib(&file(dir.path(), "calib.txt", b)).map_err(|e| e.to_string())?;
        valid(k).map_err(|e| e.to_string()).map(|()| if t.iter().all(|v| v.is_finite()) { Ok(()) } else { Err(format!("offset {t:?}")) })
    });
}

#[test]
fn depth_and_colour_images() {
    let dir = tempfile::tempdir().unwrap();
    let depth = indoor_geonet::io::DepthMap { width: 12, height: 9, data_m: (0..108).map(|i| 0.5 + i as f32 * 0.02).collect() };
    let png = file(dir.path(), "seed_depth.png", b"");
    indoor_geonet::io::write_depth_png(&png, &depth, 1000.0).unwrap();
    fuzz("16-bit depth PNG", &[std::fs::read(&png).unwrap()], |b| {
        let d = indoor_geonet::io::read_depth_png(&file(dir.path(), "depth.png", b), 1000.0).map_err(|e| e.to_string())?;
        let ok = d.width * d.height == d.data_m.len() && d.width > 0 && d.data_m.iter().all(|v| v.is_finite() && *v >= 0.0);
        Ok(if ok { Ok(()) } else { Err(format!("a {}x{} map of {} values", d.width, d.height, d.data_m.len())) })
    });
    let rgb = file(dir.path(), "seed.png", b"");
    let planar: Vec<f32> = (0..3 * 16 * 12).map(|i| (i % 17) as f32 / 16.0).collect();
    indoor_geonet::io::write_rgb(&rgb, &planar, 16, 12).unwrap();
    let img = image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([(x * 15) as u8, (y * 20) as u8, 128]));
    let mut jpeg = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb8(img).write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
    fuzz("colour PNG and JPEG", &[std::fs::read(&rgb).unwrap(), jpeg.into_inner()], |b| {
        let im = indoor_geonet::io::read_rgb(&file(dir.path(), "image", b)).map_err(|e| e.to_string())?;
        let ok = im.data.len() == 3 * im.width * im.height && im.width > 0 && im.data.iter().all(|v| (0.0..=1.0).contains(v));
        Ok(if ok { Ok(()) } else { Err(format!("a {}x{} image of {} values", im.width, im.height, im.data.len())) })
    });
}

#[test]
fn prepared_dataset_lists_checkpoints_and_configurations() {
    let dir = tempfile::tempdir().unwrap();
    let data = common::tiny_dataset(dir.path(), 16);
    let meta = std::fs::read(data.join("snippets.json")).unwrap();
    let train = std::fs::read(data.join("train.txt")).unwrap();
    let original_meta = meta.clone();
    fuzz("snippets.json", &[meta], |b| {
        std::fs::write(data.join("snippets.json"), b).unwrap();
        let ds = indoor_geonet::data::SnippetDataset::open(&data, "train", None).map_err(|e| e.to_string())?;
        if ds.is_empty() {
            return Ok(Ok(()));
        }
        let s = ds.load(0).map_err(|e| e.to_string())?;
        Ok(if s.frames.len() == s.len() * 3 * s.height * s.width { Ok(()) } else { Err("a snippet of the wrong size".into()) })
    });
    std::fs::write(data.join("snippets.json"), original_meta).unwrap();
    fuzz("train.txt", &[train], |b| {
        std::fs::write(data.join("train.txt"), b).unwrap();
        let ds = indoor_geonet::data::SnippetDataset::open(&data, "train", None).map_err(|e| e.to_string())?;
        for i in 0..ds.len().min(3) {
            ds.load(i).map_err(|e| e.to_string())?;
        }
        Ok(Ok(()))
    });

    let ckpt = common::init_tiny_checkpoint(&dir.path().join("seed.safetensors"), [32, 32]);
    let bytes = std::fs::read(&ckpt).unwrap();
    // Mutations land in the header (the first kilobytes) as often as in the weights.
    let header_len = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header_only = bytes[..header_len].to_vec();
    // A change to the tensor data fails the digest; one to the header fails its parse or
    // the architecture check, or is harmless (a renamed digest key reads as an older
    // checkpoint's, unchecked but with its data intact).
    fuzz("checkpoint", std::slice::from_ref(&bytes), |b| {
        let c = indoor_geonet::model::verify_checkpoint(&file(dir.path(), "m.safetensors", b)).map_err(|e| e.to_string())?;
        let data_intact = b.len() == bytes.len() && b[header_len..] == bytes[header_len..];
        Ok(if c.digest.is_some() || data_intact { Ok(()) } else { Err("changed tensor data read without its digest".into()) })
    });
    fuzz("checkpoint header", &[header_only], |b| {
        let mut whole = b.to_vec();
        whole.extend_from_slice(&bytes[header_len.min(bytes.len())..]);
        indoor_geonet::model::read_checkpoint_meta(&file(dir.path(), "h.safetensors", &whole)).map_err(|e| e.to_string())?;
        Ok(Ok(()))
    });

    let config = indoor_geonet::train::TrainConfig::small(&data, &dir.path().join("run"), 10).to_toml().into_bytes();
    fuzz("training configuration", &[config], |b| {
        let c = indoor_geonet::train::TrainConfig::load(Some(&file(dir.path(), "config.toml", b)), &[]).map_err(|e| e.to_string())?;
        Ok(c.validate().map_err(|e| e.to_string()))
    });
}
