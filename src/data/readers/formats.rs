//! Recording formats: what `prepare`, `odometry` and `experiment` read, detected from a
//! folder's contents, and the reader that opens each.

use std::path::{Path, PathBuf};

use crate::data::{
    FolderOptions, FolderReader, KittiOdometryReader, KittiRawReader, MobileRgbdReader, SequenceReader, SevenScenesReader, TumReader,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// The dataset formats `prepare` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InputFormat {
    /// Detect per input: `rgb.txt` means TUM, `frame-*.color.*` means 7-Scenes,
    /// `calib.txt` + `times.txt` + `image_2/` means KITTI odometry, `image_02/data/`
    /// means KITTI raw, else a plain image
    /// folder; a folder of such folders is read as several sequences.
    Auto,
    /// TUM RGB-D layout (also what `indoor-geonet synth` writes).
    Tum,
    /// Microsoft 7-Scenes layout.
    #[value(name = "7scenes")]
    SevenScenes,
    /// A plain folder of ordered images (see --depth-dir, --poses).
    Folder,
    /// KITTI odometry: a `sequences/XX` folder (calib.txt, times.txt, image_2/), poses
    /// from `../../poses/XX.txt` when present.
    #[value(name = "kitti-odometry")]
    KittiOdometry,
    /// MobileRGBD: a recording in the SDK layout (video/video.raw, depth/depth.raw with
    /// their .timestamp files, robulab/Localization.timestamp) or a trajectory in the
    /// extracted-PNG layout (video/*.png, depth/*.png, calib_cam.txt); calibration from
    /// --calibration, a calibration.toml next to it, or the Kinect v2 defaults.
    Mobilergbd,
    /// KITTI raw: a `<date>/<date>_drive_NNNN_sync` folder (image_02/, velodyne_points/;
    /// calibration in the date folder); depth from the velodyne scans.
    #[value(name = "kitti-raw")]
    KittiRaw,
    /// Video files (a file, or every video below a folder, e.g. RSM Hallway's
    /// `C1..C6/videos/<n>/*.mp4`), decoded by ffmpeg every `--frame-step` frames into
    /// `<out>/frames/`; intrinsics from `--intrinsics` or a `calibration.txt` next to the
    /// video or in a folder above it.
    Video,
}

/// The format of one recording folder, or `None` if it holds none directly.
pub fn detect_format(dir: &Path) -> Option<InputFormat> {
    if dir.join("rgb.txt").is_file() {
        return Some(InputFormat::Tum);
    }
    if dir.join("calib.txt").is_file() && dir.join("times.txt").is_file() && dir.join("image_2").is_dir() {
        return Some(InputFormat::KittiOdometry);
    }
    if dir.join("image_02/data").is_dir() {
        return Some(InputFormat::KittiRaw);
    }
    if crate::data::mobilergbd::is_mobilergbd_raw(dir) || crate::data::mobilergbd::is_mobilergbd_png(dir) {
        return Some(InputFormat::Mobilergbd);
    }
    let entries = std::fs::read_dir(dir).ok()?;
    let mut images = false;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().to_ascii_lowercase();
        if name.starts_with("frame-") && name.contains(".color.") {
            return Some(InputFormat::SevenScenes);
        }
        images |= [".png", ".jpg", ".jpeg"].iter().any(|x| name.ends_with(x));
    }
    images.then_some(InputFormat::Folder)
}

/// Opens one recording folder as `format` (`Auto` detects it); `folder` holds the
/// options of the plain-folder format.
pub fn open_recording(dir: &Path, format: InputFormat, k: Option<Intrinsics>, folder: FolderOptions) -> Result<Box<dyn SequenceReader>> {
    let format = match format {
        InputFormat::Auto => detect_format(dir).ok_or_else(|| Error::format(dir, "no recording here: expected rgb.txt (TUM), frame-*.color.* (7-Scenes), video/video.raw or calib_cam.txt (MobileRGBD), KITTI folders or images"))?,
        f => f,
    };
    Ok(match format {
        InputFormat::Tum => Box::new(TumReader::open(dir, k)?),
        InputFormat::SevenScenes => Box::new(SevenScenesReader::open(dir, k)?),
        InputFormat::KittiOdometry => {
            let seq = dir.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
            let root = dir.parent().and_then(Path::parent).ok_or_else(|| Error::format(dir, "expected <root>/sequences/XX"))?;
            Box::new(KittiOdometryReader::open(root, &seq)?)
        }
        InputFormat::KittiRaw => Box::new(KittiRawReader::open(dir)?),
        InputFormat::Mobilergbd => Box::new(MobileRgbdReader::open(dir, None)?),
        InputFormat::Video => {
            return Err(Error::invalid(
                "--format",
                "video is read by `prepare` only: decode the frames first (`prepare --format video` writes them to OUT/frames/) and pass that folder",
            ));
        }
        InputFormat::Folder | InputFormat::Auto => Box::new(FolderReader::open(&folder)?),
    })
}

/// The subfolders of `dir` that hold a recording directly, sorted.
pub fn recording_subfolders(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut subs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir() && detect_format(p).is_some())
        .collect();
    subs.sort();
    Ok(subs)
}

/// Whether an input is KITTI raw or odometry (a drive or sequence, or a folder of them).
pub fn is_kitti_input(dir: &Path, format: InputFormat) -> bool {
    let of = |d: &Path| match format {
        InputFormat::Auto => detect_format(d),
        f => Some(f),
    };
    let k = |f: Option<InputFormat>| matches!(f, Some(InputFormat::KittiRaw | InputFormat::KittiOdometry));
    if detect_format(dir).is_some() || format != InputFormat::Auto {
        return k(of(dir));
    }
    let subs = recording_subfolders(dir).unwrap_or_default();
    !subs.is_empty() && subs.iter().all(|p| k(detect_format(p)))
}
