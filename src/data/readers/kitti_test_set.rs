//! The KITTI raw depth evaluation set: the frames of a test list (the Eigen split) with
//! their velodyne ground truth, written as plain files the evaluation commands read.

use std::collections::HashMap;
use std::path::Path;

use super::kitti_raw::KittiRawReader;
use crate::data::frame_list::{FrameRef, frame_number};
use crate::data::reader::SequenceReader;
use crate::error::{Error, Result};
use crate::io::{write_atomic, write_depth_png};

/// Units per metre of the ground-truth PNGs (the KITTI depth benchmark's 256).
pub const KITTI_GT_UNITS_PER_M: f64 = 256.0;

/// Writes `<out>/images/NNNN.png` (the listed camera-2 images, copied byte for byte),
/// `<out>/gt/NNNN.png` (velodyne depth projected into them, 16-bit, 256 units per
/// metre, 0 = none) and `<out>/test_files.txt` (one `NNNN <date>/<drive> <frame>` line
/// each), NNNN in list order. `root` holds the date folders. Files already written are
/// kept (a rerun resumes). Errors name the missing drive or frame.
pub fn write_kitti_test_set(root: &Path, list: &[FrameRef], out: &Path, progress: bool) -> Result<usize> {
    for sub in ["images", "gt"] {
        std::fs::create_dir_all(out.join(sub)).map_err(|e| Error::io(out.join(sub), e))?;
    }
    let bar = if progress { indicatif::ProgressBar::new(list.len() as u64) } else { indicatif::ProgressBar::hidden() };
    let mut drives: HashMap<String, (KittiRawReader, HashMap<u64, usize>)> = HashMap::new();
    let mut index = String::new();
    for (k, f) in list.iter().enumerate() {
        let name = format!("{k:04}");
        index.push_str(&format!("{name} {}/{} {:010}\n", f.date, f.drive, f.frame));
        let (img, gt) = (out.join("images").join(format!("{name}.png")), out.join("gt").join(format!("{name}.png")));
        if img.is_file() && gt.is_file() {
            bar.inc(1);
            continue;
        }
        if !drives.contains_key(&f.drive) {
            let dir = root.join(&f.date).join(&f.drive);
            let reader = KittiRawReader::open(&dir)?;
            let by_number =
                reader.sequence().frames.iter().enumerate().filter_map(|(i, e)| frame_number(&e.rgb_path).map(|n| (n, i))).collect();
            drives.insert(f.drive.clone(), (reader, by_number));
        }
        let (reader, by_number) = &drives[&f.drive];
        let Some(&i) = by_number.get(&f.frame) else {
            return Err(Error::format(
                root.join(&f.date).join(&f.drive).join("image_02/data"),
                format!("frame {:010} of the test list is not here", f.frame),
            ));
        };
        let frame = reader.load_frame(i)?;
        let Some(depth) = frame.depth else {
            return Err(Error::format(
                root.join(&f.date).join(&f.drive).join("velodyne_points/data"),
                format!("no velodyne scan {:010}.bin for the test frame", f.frame),
            ));
        };
        let src = &reader.sequence().frames[i].rgb_path;
        let bytes = std::fs::read(src).map_err(|e| Error::io(src, e))?;
        write_atomic(&img, |w| w.write_all(&bytes))?;
        write_depth_png(&gt, &depth, KITTI_GT_UNITS_PER_M)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    write_atomic(&out.join("test_files.txt"), |w| w.write_all(index.as_bytes()))?;
    Ok(list.len())
}
