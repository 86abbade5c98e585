//! `indoor-geonet prepare`: recordings to GeoNet / SfMLearner training snippets.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use crate::data::{
    FolderOptions, FolderReader, FrameSubset, INDOOR_MAX_DEPTH_M, InputFormat, KITTI_MAX_DEPTH_M, MobileRgbdReader, PrepareConfig,
    SequenceReader, detect_format, is_kitti_input, open_recording, prepare, read_frame_list, recording_subfolders, write_kitti_test_set,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// Arguments of `indoor-geonet prepare`.
#[derive(Debug, clap::Args)]
pub struct PrepareArgs {
    /// A recording folder, or a folder of recording folders; repeat for more.
    #[arg(long, required = true)]
    pub input: Vec<PathBuf>,
    /// The dataset format of the inputs.
    #[arg(long, value_enum, default_value_t = InputFormat::Auto)]
    pub format: InputFormat,
    /// Output folder for the snippets, train.txt, val.txt and snippets.json. Re-running
    /// with the same settings resumes: complete snippets are not rewritten.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames per snippet: 3 or 5 (paper: 5).
    #[arg(long, default_value_t = 5)]
    pub snippet_len: usize,
    /// Source frames between consecutive frames of a snippet (7-Scenes at 30 Hz: 5-10).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Source frames between the reference frames of consecutive snippets.
    #[arg(long, default_value_t = 1)]
    pub step: usize,
    /// Output frame height, pixels (default 144; 128 when every input is KITTI, as
    /// GeoNet prepares it).
    #[arg(long)]
    pub height: Option<usize>,
    /// Output frame width, pixels (default 256; 416 when every input is KITTI).
    #[arg(long)]
    pub width: Option<usize>,
    /// Fraction of each sequence's snippets, from its end, listed in val.txt.
    #[arg(long, default_value_t = 0.1)]
    pub val_fraction: f64,
    /// Put these sequences (by output name) entirely in val.txt; repeat or comma-separate.
    #[arg(long, value_delimiter = ',')]
    pub val_sequence: Vec<String>,
    /// Drop static snippets (by pose when all poses are known, else photometrically).
    #[arg(long)]
    pub drop_static: bool,
    /// Photometric static test: mean |reference - neighbour| in [0, 1] units below this.
    #[arg(long, default_value_t = 0.01)]
    pub static_max_diff: f64,
    /// Pose static test: every neighbour closer than this to the reference, metres ...
    #[arg(long, default_value_t = 0.01)]
    pub static_max_translation_m: f64,
    /// ... and rotated by less than this, degrees.
    #[arg(long, default_value_t = 0.5)]
    pub static_max_rotation_deg: f64,
    /// The dataset's depth range, metres (default: 80 for KITTI, 10 otherwise).
    /// Recorded in snippets.json: validation during training scores depth up to it,
    /// and beyond 65 m the depth strips switch from millimetres to KITTI's 1/256 m.
    #[arg(long)]
    pub max_depth: Option<f64>,
    /// Intrinsics "fx fy cx cy" of the input images, pixels; overrides calibration files
    /// and dataset defaults.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// MobileRGBD: the calibration TOML (intrinsics of both cameras, depth-to-colour
    /// extrinsics, mounting on the robot; see docs/data.md).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Folder format: folder of depth maps matched to the images by file stem (16-bit PNG
    /// or float32 .npy in metres).
    #[arg(long)]
    pub depth_dir: Option<PathBuf>,
    /// Folder format: units per metre of 16-bit depth PNGs (1000 = millimetres).
    #[arg(long, default_value_t = 1000.0)]
    pub depth_scale: f64,
    /// Folder format: camera-to-world poses, one line per image (TUM line, 3x4 or 4x4
    /// row-major).
    #[arg(long)]
    pub poses: Option<PathBuf>,
    /// Folder and video formats: frame rate for the timestamps, Hz (of the video, before
    /// --frame-step).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// KITTI raw: instead of training snippets, write the evaluation set of these frames
    /// (e.g. the Eigen test split's `test_files_eigen.txt`): `<out>/images/`, velodyne
    /// ground truth in `<out>/gt/` (16-bit PNG, 256 units per metre) and
    /// `<out>/test_files.txt`. `--input` is the KITTI raw root (the date folders).
    #[arg(long)]
    pub test_files: Option<PathBuf>,
    /// Leave out every recording (drive) that has a frame in this list: the test drives
    /// of the Eigen split are not trained on (SfMLearner's and GeoNet's protocol).
    #[arg(long)]
    pub exclude_drives_of: Option<PathBuf>,
    /// Remove these frames before cutting snippets (SfMLearner's `static_frames.txt`).
    #[arg(long)]
    pub static_frames: Option<PathBuf>,
    /// Keep only the frames at these positions of each recording, `START:END` (0-based,
    /// END excluded, either side may be empty), e.g. `0:200` to train on a recording's
    /// first 200 frames and `200:` to test on the rest.
    #[arg(long, value_name = "START:END")]
    pub frames: Option<String>,
    /// Video format: keep every this many-th frame (the authors keep every 5th of RSM
    /// Hallway).
    #[arg(long, default_value_t = 5)]
    pub frame_step: usize,
}

/// Videos below `dir` (up to 4 folders deep), sorted.
fn find_videos(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut paths: Vec<PathBuf> = entries.flatten().map(|e| e.path()).collect();
    paths.sort();
    for p in paths {
        if p.is_dir() && depth < 4 {
            find_videos(&p, depth + 1, out);
        } else if p.is_file() && crate::io::is_video(&p) {
            out.push(p);
        }
    }
}

/// Decodes a video into `<out>/frames/<name>/` (once: a `.complete` marker records a
/// finished decode) and reads the frames as a plain folder.
fn open_video(video: &Path, root: &Path, args: &PrepareArgs, k: Option<Intrinsics>) -> Result<Box<dyn SequenceReader>> {
    if args.frame_step == 0 {
        return Err(Error::invalid("--frame-step", "must be at least 1"));
    }
    let rel = video.strip_prefix(root).unwrap_or(video);
    let name: String =
        rel.with_extension("").to_string_lossy().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    let frames = args.out.join("frames").join(&name);
    let marker = frames.join(".complete");
    if !marker.exists() {
        let _ = std::fs::remove_dir_all(&frames);
        std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
        crate::io::extract_video_frames(video, args.frame_step, &frames)?;
        std::fs::write(&marker, b"").map_err(|e| Error::io(&marker, e))?;
    }
    let k = match k {
        Some(k) => k,
        None => {
            let found = video.ancestors().skip(1).take(5).map(|d| d.join("calibration.txt")).find(|p| p.is_file());
            match found {
                Some(p) => crate::data::read_calibration(&p)?,
                None => {
                    return Err(Error::format(
                        video,
                        "no intrinsics: put a calibration.txt (\"fx fy cx cy\") next to the video or above it, or pass --intrinsics",
                    ));
                }
            }
        }
    };
    let folder = FolderOptions {
        images: frames,
        depth_dir: None,
        depth_units_per_m: 1000.0,
        poses: None,
        intrinsics: Some(k),
        fps: args.fps / args.frame_step as f64,
    };
    Ok(Box::new(FolderReader::open(&folder)?))
}

fn open_one(dir: &Path, format: InputFormat, args: &PrepareArgs, k: Option<Intrinsics>) -> Result<Box<dyn SequenceReader>> {
    let folder = FolderOptions {
        images: dir.to_path_buf(),
        depth_dir: args.depth_dir.clone(),
        depth_units_per_m: args.depth_scale,
        poses: args.poses.clone(),
        intrinsics: k,
        fps: args.fps,
    };
    if format == InputFormat::Mobilergbd || (format == InputFormat::Auto && detect_format(dir) == Some(InputFormat::Mobilergbd)) {
        let reader = MobileRgbdReader::open(dir, args.calibration.as_deref())?;
        return Ok(Box::new(match k {
            Some(k) => reader.with_colour_intrinsics(k),
            None => reader,
        }));
    }
    open_recording(dir, format, k, folder)
}

/// Opens every input as one or more sequences.
pub fn open_inputs(args: &PrepareArgs) -> Result<Vec<Box<dyn SequenceReader>>> {
    let k = args.intrinsics.as_deref().map(|t| Intrinsics::parse(t, "--intrinsics")).transpose()?;
    if args.input.len() > 1 && (args.depth_dir.is_some() || args.poses.is_some()) {
        return Err(Error::invalid("--depth-dir/--poses", "apply to a single --input folder"));
    }
    let mut readers = Vec::new();
    for dir in &args.input {
        if args.format == InputFormat::Video || crate::io::is_video(dir) {
            let mut videos = Vec::new();
            if dir.is_file() {
                videos.push(dir.clone());
            } else {
                find_videos(dir, 0, &mut videos);
            }
            if videos.is_empty() {
                return Err(Error::format(dir, format!("no videos ({}) here", crate::io::VIDEO_EXTENSIONS.join(", "))));
            }
            let root = if dir.is_file() { dir.parent().unwrap_or(dir) } else { dir.as_path() };
            for v in videos {
                readers.push(open_video(&v, root, args, k)?);
            }
            continue;
        }
        let direct = match args.format {
            InputFormat::Auto => detect_format(dir),
            f => {
                let found = detect_format(dir);
                if found.is_some() || f == InputFormat::Folder { Some(f) } else { None }
            }
        };
        if let Some(format) = direct {
            readers.push(open_one(dir, format, args, k)?);
            continue;
        }
        // A folder of recordings (e.g. a 7-Scenes scene with seq-01, seq-02, ...).
        let subs = recording_subfolders(dir)?;
        if subs.is_empty() {
            let mut videos = Vec::new();
            find_videos(dir, 0, &mut videos);
            if !videos.is_empty() {
                for v in videos {
                    readers.push(open_video(&v, dir, args, k)?);
                }
                continue;
            }
            return Err(Error::format(
                dir,
                "no recording here: expected rgb.txt (TUM), frame-*.color.* (7-Scenes), MobileRGBD or KITTI folders, images, videos, or folders of those",
            ));
        }
        for sub in subs {
            let format = if args.format == InputFormat::Auto { detect_format(&sub).expect("detected above") } else { args.format };
            readers.push(open_one(&sub, format, args, k)?);
        }
    }
    Ok(readers)
}

/// Applies `--exclude-drives-of` and `--static-frames` to the opened recordings (matched
/// by recording name, which for KITTI raw is the drive folder).
fn apply_frame_lists(readers: Vec<Box<dyn SequenceReader>>, args: &PrepareArgs) -> Result<Vec<Box<dyn SequenceReader>>> {
    let excluded: HashSet<String> = match &args.exclude_drives_of {
        Some(p) => read_frame_list(p)?.into_iter().map(|f| f.drive).collect(),
        None => HashSet::new(),
    };
    let mut static_frames: HashMap<String, HashSet<u64>> = HashMap::new();
    if let Some(p) = &args.static_frames {
        for f in read_frame_list(p)? {
            static_frames.entry(f.drive).or_default().insert(f.frame);
        }
    }
    let readers = match &args.frames {
        Some(spec) => {
            let range = parse_frame_range(spec)?;
            readers
                .into_iter()
                .map(|r| {
                    let name = r.sequence().name.clone();
                    let subset = FrameSubset::positions(r, range.clone());
                    if subset.sequence().frames.is_empty() {
                        eprintln!("warning: --frames {spec}: recording {name} has no frame in that range");
                    }
                    Box::new(subset) as Box<dyn SequenceReader>
                })
                .collect()
        }
        None => readers,
    };
    let before = readers.len();
    let mut out: Vec<Box<dyn SequenceReader>> = Vec::new();
    let mut removed = 0;
    for r in readers {
        let name = r.sequence().name.clone();
        if excluded.contains(&name) {
            continue;
        }
        match static_frames.get(&name) {
            Some(drop) => {
                let subset = FrameSubset::without(r, drop);
                removed += subset.removed();
                out.push(Box::new(subset));
            }
            None => out.push(r),
        }
    }
    if args.exclude_drives_of.is_some() {
        eprintln!("left out {} of {before} recordings named in the test list", before - out.len());
    }
    if args.static_frames.is_some() {
        eprintln!("removed {removed} static frames");
    }
    if out.iter().all(|r| r.sequence().frames.is_empty()) && args.frames.is_some() {
        return Err(Error::invalid("--frames", "no recording has a frame in that range"));
    }
    if out.is_empty() {
        return Err(Error::invalid("--exclude-drives-of", "every input recording is a test drive: nothing left to prepare"));
    }
    Ok(out)
}

/// `START:END` as a range of frame positions (an empty START is 0, an empty END the
/// recording's end).
fn parse_frame_range(spec: &str) -> Result<std::ops::Range<usize>> {
    let bad = |why: &str| {
        Error::invalid("--frames", format!("expected START:END (0-based frame positions, END excluded), found {spec:?}: {why}"))
    };
    let (a, b) = spec.split_once(':').ok_or_else(|| bad("no ':'"))?;
    let num = |t: &str, default: usize| {
        if t.trim().is_empty() {
            Ok(default)
        } else {
            t.trim().parse::<usize>().map_err(|_| bad(&format!("{t:?} is not a frame position")))
        }
    };
    let (start, end) = (num(a, 0)?, num(b, usize::MAX)?);
    if start >= end {
        return Err(bad("START must be below END"));
    }
    Ok(start..end)
}

/// Runs `indoor-geonet prepare`.
pub fn run(args: &PrepareArgs) -> Result<()> {
    let start = std::time::Instant::now();
    if let Some(list) = &args.test_files {
        let [root] = args.input.as_slice() else {
            return Err(Error::invalid("--input", "with --test-files, give one --input: the KITTI raw root holding the date folders"));
        };
        let frames = read_frame_list(list)?;
        let n = write_kitti_test_set(root, &frames, &args.out, true)?;
        eprintln!(
            "wrote {n} test frames with velodyne ground truth into {} in {:.1} s; next:\n  \
             indoor-geonet predict --checkpoint CKPT --input {0}/images --out PRED --outputs npy\n  \
             indoor-geonet eval depth --pred PRED --gt {0}/gt --png-scale 256 --crop garg --scaling median --max-depth 80",
            args.out.display(),
            start.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let readers = apply_frame_lists(open_inputs(args)?, args)?;
    let kitti = args.input.iter().all(|dir| is_kitti_input(dir, args.format));
    let (height, width) = (args.height.unwrap_or(if kitti { 128 } else { 144 }), args.width.unwrap_or(if kitti { 416 } else { 256 }));
    let config = PrepareConfig {
        out: args.out.clone(),
        snippet_len: args.snippet_len,
        stride: args.stride,
        step: args.step,
        height,
        width,
        val_fraction: args.val_fraction,
        val_sequences: args.val_sequence.clone(),
        drop_static: args.drop_static,
        static_max_diff: args.static_max_diff,
        static_max_translation_m: args.static_max_translation_m,
        static_max_rotation_deg: args.static_max_rotation_deg,
        max_depth_m: args.max_depth.unwrap_or(if kitti { KITTI_MAX_DEPTH_M } else { INDOOR_MAX_DEPTH_M }),
        progress: true,
    };
    let s = prepare(&readers, &config)?;
    eprintln!(
        "prepared {} sequence(s) into {} in {:.1} s: {} snippets written, {} already complete, {} dropped as static, \
         {} dropped for bad frames ({} bad frames skipped), {} dropped at the train/val boundary; \
         train {}, val {}; {} with depth, {} with poses; depth range {} m",
        s.sequences,
        args.out.display(),
        start.elapsed().as_secs_f64(),
        s.written,
        s.existing,
        s.dropped_static,
        s.dropped_bad_frames,
        s.bad_frames,
        s.dropped_split_gap,
        s.train,
        s.val,
        s.with_depth,
        s.with_poses,
        config.max_depth_m
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_frame_range;

    #[test]
    fn frame_ranges_parse_with_open_ends_and_bad_ones_are_named() {
        assert_eq!(parse_frame_range("0:200").unwrap(), 0..200);
        assert_eq!(parse_frame_range("200:").unwrap(), 200..usize::MAX);
        assert_eq!(parse_frame_range(":50").unwrap(), 0..50);
        for (bad, why) in [("12", "no ':'"), ("a:5", "\"a\" is not a frame position"), ("9:3", "START must be below END"), ("4:4", "below")]
        {
            let e = parse_frame_range(bad).unwrap_err().to_string();
            assert!(e.contains("--frames") && e.contains(why), "{bad}: {e}");
        }
    }
}
