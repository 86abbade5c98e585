//! What `prepare` reads: input paths (recordings, folders of recordings, videos) opened
//! as [`SequenceReader`]s, and the frame lists and ranges that thin them.
//!
//! Errors name the `prepare` flag that set the offending option (`--frame-step`,
//! `--frames`, ...), the one place these options come from on the command line.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::{
    FolderOptions, FolderReader, FrameSubset, InputFormat, MobileRgbdReader, PrepareConfig, PrepareSummary, SequenceReader, detect_format,
    is_kitti_input, open_recording, prepare, read_calibration, read_frame_list, recording_subfolders,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// How the inputs are found and opened.
#[derive(Debug, Clone)]
pub struct InputOptions {
    /// Recording folders, folders of recording folders, or videos.
    pub paths: Vec<PathBuf>,
    /// Their dataset format ([`InputFormat::Auto`] detects it per folder).
    pub format: InputFormat,
    /// Intrinsics of the input images, pixels; override calibration files and dataset
    /// defaults.
    pub intrinsics: Option<Intrinsics>,
    /// MobileRGBD: the calibration TOML.
    pub calibration: Option<PathBuf>,
    /// Folder format: depth maps matched to the images by file stem (one input only).
    pub depth_dir: Option<PathBuf>,
    /// Folder format: units per metre of 16-bit depth PNGs.
    pub depth_units_per_m: f64,
    /// Folder format: camera-to-world poses, one line per image (one input only).
    pub poses: Option<PathBuf>,
    /// Folder and video formats: frame rate for the timestamps, Hz (of the video,
    /// before `frame_step`).
    pub fps: f64,
    /// Videos: keep every this many-th frame.
    pub frame_step: usize,
    /// Videos are decoded into `<frames_dir>/<name>/` (once: a `.complete` marker
    /// records a finished decode).
    pub frames_dir: PathBuf,
}

impl InputOptions {
    /// `paths` detected by format, millimetre depth PNGs, 30 Hz, every 5th video frame
    /// (`prepare`'s defaults), videos decoded into `frames_dir`.
    pub fn new(paths: Vec<PathBuf>, frames_dir: impl Into<PathBuf>) -> Self {
        Self {
            paths,
            format: InputFormat::Auto,
            intrinsics: None,
            calibration: None,
            depth_dir: None,
            depth_units_per_m: 1000.0,
            poses: None,
            fps: 30.0,
            frame_step: 5,
            frames_dir: frames_dir.into(),
        }
    }

    /// Whether every input is KITTI raw or odometry (whose defaults differ: 128x416
    /// snippets, an 80 m depth range).
    pub fn all_kitti(&self) -> bool {
        self.paths.iter().all(|dir| is_kitti_input(dir, self.format))
    }
}

/// Opens every input as one or more sequences: a recording folder as itself, a folder
/// of recordings (e.g. a 7-Scenes scene with seq-01, seq-02, ...) as each of them, a
/// video or a folder of videos (up to 4 levels deep) as decoded frame folders.
pub fn open_inputs(options: &InputOptions) -> Result<Vec<Box<dyn SequenceReader>>> {
    if options.paths.len() > 1 && (options.depth_dir.is_some() || options.poses.is_some()) {
        return Err(Error::invalid("--depth-dir/--poses", "apply to a single --input folder"));
    }
    let mut readers = Vec::new();
    for dir in &options.paths {
        if options.format == InputFormat::Video || crate::io::is_video(dir) {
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
                readers.push(open_video(&v, root, options)?);
            }
            continue;
        }
        let direct = match options.format {
            InputFormat::Auto => detect_format(dir),
            f => {
                let found = detect_format(dir);
                if found.is_some() || f == InputFormat::Folder { Some(f) } else { None }
            }
        };
        if let Some(format) = direct {
            readers.push(open_one(dir, format, options)?);
            continue;
        }
        let subs = recording_subfolders(dir)?;
        if subs.is_empty() {
            let mut videos = Vec::new();
            find_videos(dir, 0, &mut videos);
            if !videos.is_empty() {
                for v in videos {
                    readers.push(open_video(&v, dir, options)?);
                }
                continue;
            }
            return Err(Error::format(
                dir,
                "no recording here: expected rgb.txt (TUM), frame-*.color.* (7-Scenes), MobileRGBD or KITTI folders, images, videos, or folders of those",
            ));
        }
        for sub in subs {
            let format = if options.format == InputFormat::Auto { detect_format(&sub).expect("detected above") } else { options.format };
            readers.push(open_one(&sub, format, options)?);
        }
    }
    Ok(readers)
}

/// `prepare`'s whole job: opens `inputs`, thins them by `lists`, sets `config.stride`
/// from `stride` on them ([`super::resolve_stride`] for `target_px` pixels of parallax;
/// an `auto` with nothing to measure is refused) and cuts and writes the snippets of
/// [`prepare`]. Returns the summary and the stride used.
pub fn prepare_inputs(
    inputs: &InputOptions,
    lists: &FrameLists,
    config: &PrepareConfig,
    stride: super::StrideSetting,
    target_px: f64,
) -> Result<(PrepareSummary, usize)> {
    let readers = apply_frame_lists(open_inputs(inputs)?, lists)?;
    let (stride, _) =
        super::resolve_stride(stride, &readers, config.snippet_len, config.width, target_px, super::UnmeasuredStride::Refuse)?;
    let config = PrepareConfig { stride, ..config.clone() };
    Ok((prepare(&readers, &config)?, stride))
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

/// Decodes a video into `<frames_dir>/<name>/` (once) and reads the frames as a plain
/// folder; `name` is the video's path below `root` with other characters than ASCII
/// letters, digits and `-` as `_`. Intrinsics: the options', else a `calibration.txt`
/// beside the video or up to 4 folders above it.
fn open_video(video: &Path, root: &Path, options: &InputOptions) -> Result<Box<dyn SequenceReader>> {
    if options.frame_step == 0 {
        return Err(Error::invalid("--frame-step", "must be at least 1"));
    }
    let rel = video.strip_prefix(root).unwrap_or(video);
    let name: String =
        rel.with_extension("").to_string_lossy().chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
    let frames = options.frames_dir.join(&name);
    let marker = frames.join(".complete");
    if !marker.exists() {
        let _ = std::fs::remove_dir_all(&frames);
        std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
        crate::io::extract_video_frames(video, options.frame_step, &frames)?;
        std::fs::write(&marker, b"").map_err(|e| Error::io(&marker, e))?;
    }
    let k = match options.intrinsics {
        Some(k) => k,
        None => {
            let found = video.ancestors().skip(1).take(5).map(|d| d.join("calibration.txt")).find(|p| p.is_file());
            match found {
                Some(p) => read_calibration(&p)?,
                None => {
                    return Err(Error::format(
                        video,
                        "no intrinsics: put a calibration.txt (\"fx fy cx cy\") next to the video or above it, or pass --intrinsics",
                    ));
                }
            }
        }
    };
    let mut folder = FolderOptions::new(frames);
    folder.intrinsics = Some(k);
    folder.fps = options.fps / options.frame_step as f64;
    Ok(Box::new(FolderReader::open(&folder)?))
}

/// Opens one recording folder of `format`.
fn open_one(dir: &Path, format: InputFormat, options: &InputOptions) -> Result<Box<dyn SequenceReader>> {
    let k = options.intrinsics;
    if format == InputFormat::Mobilergbd || (format == InputFormat::Auto && detect_format(dir) == Some(InputFormat::Mobilergbd)) {
        let reader = MobileRgbdReader::open(dir, options.calibration.as_deref())?;
        return Ok(Box::new(match k {
            Some(k) => reader.with_colour_intrinsics(k),
            None => reader,
        }));
    }
    let folder = FolderOptions {
        images: dir.to_path_buf(),
        depth_dir: options.depth_dir.clone(),
        depth_units_per_m: options.depth_units_per_m,
        poses: options.poses.clone(),
        intrinsics: k,
        fps: options.fps,
    };
    open_recording(dir, format, k, folder)
}

/// Frame positions `start..end` of a recording (0-based, `end` excluded), written
/// `START:END` with either side optional (`200:` is frame 200 to the end).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameRange(pub std::ops::Range<usize>);

impl std::str::FromStr for FrameRange {
    type Err = String;

    fn from_str(spec: &str) -> std::result::Result<Self, String> {
        let bad = |why: &str| format!("expected START:END (0-based frame positions, END excluded), found {spec:?}: {why}");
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
        Ok(Self(start..end))
    }
}

impl std::fmt::Display for FrameRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0.end {
            usize::MAX => write!(f, "{}:", self.0.start),
            end => write!(f, "{}:{end}", self.0.start),
        }
    }
}

/// Frames to leave out of the opened recordings before snippets are cut.
#[derive(Debug, Clone, Default)]
pub struct FrameLists {
    /// Leave out every recording (drive) with a frame in this list (the Eigen split's
    /// test drives).
    pub exclude_drives_of: Option<PathBuf>,
    /// Remove these frames (SfMLearner's `static_frames.txt`).
    pub static_frames: Option<PathBuf>,
    /// Keep only the frames at these positions of each recording.
    pub frames: Option<FrameRange>,
}

/// Applies `lists` to `readers` (frame lists matched by recording name, which for KITTI
/// raw is the drive folder), noting on stderr what was left out. Errors where nothing
/// is left.
pub fn apply_frame_lists(readers: Vec<Box<dyn SequenceReader>>, lists: &FrameLists) -> Result<Vec<Box<dyn SequenceReader>>> {
    let excluded: HashSet<String> = match &lists.exclude_drives_of {
        Some(p) => read_frame_list(p)?.into_iter().map(|f| f.drive).collect(),
        None => HashSet::new(),
    };
    let mut static_frames: HashMap<String, HashSet<u64>> = HashMap::new();
    if let Some(p) = &lists.static_frames {
        for f in read_frame_list(p)? {
            static_frames.entry(f.drive).or_default().insert(f.frame);
        }
    }
    let readers = match &lists.frames {
        Some(range) => readers
            .into_iter()
            .map(|r| {
                let name = r.sequence().name.clone();
                let subset = FrameSubset::positions(r, range.0.clone());
                if subset.sequence().frames.is_empty() {
                    eprintln!("warning: --frames {range}: recording {name} has no frame in that range");
                }
                Box::new(subset) as Box<dyn SequenceReader>
            })
            .collect(),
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
    if lists.exclude_drives_of.is_some() {
        eprintln!("left out {} of {before} recordings named in the test list", before - out.len());
    }
    if lists.static_frames.is_some() {
        eprintln!("removed {removed} static frames");
    }
    if out.iter().all(|r| r.sequence().frames.is_empty()) && lists.frames.is_some() {
        return Err(Error::invalid("--frames", "no recording has a frame in that range"));
    }
    if out.is_empty() {
        return Err(Error::invalid("--exclude-drives-of", "every input recording is a test drive: nothing left to prepare"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_ranges_parse_with_open_ends_and_bad_ones_are_named() {
        assert_eq!("0:200".parse::<FrameRange>().unwrap().0, 0..200);
        assert_eq!("200:".parse::<FrameRange>().unwrap().0, 200..usize::MAX);
        assert_eq!(":50".parse::<FrameRange>().unwrap().0, 0..50);
        for spec in ["0:200", "200:", "3:4"] {
            assert_eq!(spec.parse::<FrameRange>().unwrap().to_string(), spec);
        }
        for (bad, why) in [("12", "no ':'"), ("a:5", "\"a\" is not a frame position"), ("9:3", "START must be below END"), ("4:4", "below")]
        {
            let e = bad.parse::<FrameRange>().unwrap_err();
            assert!(e.contains("START:END") && e.contains(why), "{bad}: {e}");
        }
    }
}
