//! Frame lists of KITTI raw: the Eigen test split and the static-frame list, in the
//! forms GeoNet, SfMLearner and Monodepth2 distribute them, and a reader adaptor that
//! keeps a subset of a recording's frames.

use std::collections::HashSet;
use std::path::Path;

use super::reader::{Frame, Sequence, SequenceReader, read_text_lines};
use crate::error::{Error, Result};

/// One listed frame: the drive folder (`2011_09_26_drive_0002_sync`) and the frame
/// number (the image's file stem, `0000000069` = 69).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FrameRef {
    /// The date folder, `2011_09_26`.
    pub date: String,
    /// The drive folder, `2011_09_26_drive_0002_sync`.
    pub drive: String,
    /// The frame number.
    pub frame: u64,
}

/// Reads a KITTI raw frame list, one frame a line, in any of the three published forms:
/// - `2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png` (GeoNet's and
///   SfMLearner's `test_files_eigen.txt`);
/// - `2011_09_26/2011_09_26_drive_0002_sync 69 l` (Monodepth2's `splits/eigen/*.txt`;
///   only the left camera, `l`, is camera 2);
/// - `2011_09_26 2011_09_26_drive_0009_sync 0000000386` (SfMLearner's `static_frames.txt`).
///
/// Errors name the file and line.
pub fn read_frame_list(path: &Path) -> Result<Vec<FrameRef>> {
    let mut out = Vec::new();
    for (n, text) in read_text_lines(path)? {
        let fields: Vec<&str> = text.split_whitespace().collect();
        let bad = |why: &str| {
            Error::format_at(
                path,
                n,
                format!(
                    "{why}: expected \"<date>/<drive>/image_02/data/<frame>.png\", \"<date>/<drive> <frame> l\" or \"<date> <drive> <frame>\""
                ),
            )
        };
        let (date, drive, frame) = match fields.as_slice() {
            [one] => {
                let parts: Vec<&str> = one.split('/').collect();
                let [date, drive, cam, "data", file] = parts.as_slice() else {
                    return Err(bad("not a <date>/<drive>/image_0X/data/<frame> path"));
                };
                if *cam != "image_02" {
                    return Err(bad(&format!("camera {cam}: only image_02 is read")));
                }
                let stem = file.rsplit_once('.').map(|(s, _)| s).unwrap_or(file);
                (date.to_string(), drive.to_string(), stem)
            }
            [folder, frame, side] if folder.contains('/') => {
                let (date, drive) = folder.split_once('/').expect("checked");
                if *side != "l" {
                    return Err(bad(&format!("side {side:?}: only the left camera (l, image_02) is read")));
                }
                (date.to_string(), drive.to_string(), *frame)
            }
            [date, drive, frame] => (date.to_string(), drive.to_string(), *frame),
            _ => return Err(bad(&format!("{} fields", fields.len()))),
        };
        let frame: u64 = frame.parse().map_err(|_| bad(&format!("{frame:?} is not a frame number")))?;
        if !drive.starts_with(&date) {
            return Err(bad(&format!("drive {drive:?} is not of date {date:?}")));
        }
        out.push(FrameRef { date, drive, frame });
    }
    Ok(out)
}

/// The frame number of a file named by its number (`0000000069.png` -> 69).
pub fn frame_number(path: &Path) -> Option<u64> {
    path.file_stem()?.to_str()?.parse().ok()
}

/// A recording with some of its frames left out: the kept frames in their order, so
/// snippets may span a removed frame (SfMLearner removes static frames this way).
pub struct FrameSubset {
    inner: Box<dyn SequenceReader>,
    keep: Vec<usize>,
    sequence: Sequence,
}

impl FrameSubset {
    /// Keeps the frames of `inner` whose frame number (file stem of the colour image) is
    /// not in `drop`.
    pub fn without(inner: Box<dyn SequenceReader>, drop: &HashSet<u64>) -> Self {
        let seq = inner.sequence();
        let keep: Vec<usize> =
            (0..seq.frames.len()).filter(|&i| frame_number(&seq.frames[i].rgb_path).is_none_or(|n| !drop.contains(&n))).collect();
        Self::keeping(inner, keep)
    }

    /// Keeps the frames of `inner` at positions `range` (0-based, in recording order,
    /// clipped to the recording): a train/test cut of one recording by time.
    pub fn positions(inner: Box<dyn SequenceReader>, range: std::ops::Range<usize>) -> Self {
        let n = inner.sequence().frames.len();
        let keep = (range.start.min(n)..range.end.min(n)).collect();
        Self::keeping(inner, keep)
    }

    fn keeping(inner: Box<dyn SequenceReader>, keep: Vec<usize>) -> Self {
        let seq = inner.sequence();
        let mut sequence = seq.clone();
        sequence.frames = keep.iter().map(|&i| seq.frames[i].clone()).collect();
        Self { inner, keep, sequence }
    }

    /// Frames left out.
    pub fn removed(&self) -> usize {
        self.inner.sequence().frames.len() - self.keep.len()
    }
}

impl SequenceReader for FrameSubset {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    fn image_size(&self, index: usize) -> Result<(usize, usize)> {
        self.inner.image_size(self.keep[index])
    }

    fn load_frame(&self, index: usize) -> Result<Frame> {
        self.inner.load_frame(self.keep[index])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_three_published_forms_parse_to_the_same_frames() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("list.txt");
        std::fs::write(
            &p,
            "2011_09_26/2011_09_26_drive_0002_sync/image_02/data/0000000069.png\n\
             2011_09_26/2011_09_26_drive_0002_sync 69 l\n\
             2011_09_26 2011_09_26_drive_0002_sync 0000000069\n",
        )
        .unwrap();
        let list = read_frame_list(&p).unwrap();
        let want = FrameRef { date: "2011_09_26".into(), drive: "2011_09_26_drive_0002_sync".into(), frame: 69 };
        assert_eq!(list, vec![want.clone(), want.clone(), want]);
        for (bad, what) in [
            ("2011_09_26/2011_09_26_drive_0002_sync 69 r\n", "side"),
            ("2011_09_26/2011_09_26_drive_0002_sync/image_03/data/0000000069.png\n", "image_03"),
            ("2011_09_26 2011_09_26_drive_0002_sync x9\n", "frame number"),
            ("2011_09_26 2011_09_30_drive_0002_sync 9\n", "not of date"),
            ("a b c d\n", "4 fields"),
        ] {
            std::fs::write(&p, format!("# header\n{bad}")).unwrap();
            let e = read_frame_list(&p).unwrap_err().to_string();
            assert!(e.contains("list.txt:2") && e.contains(what), "{e}");
        }
    }
}
