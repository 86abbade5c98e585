//! The snippet stride chosen from a recording: the fewest frames between snippet frames
//! at which the camera's travel moves the image by a target parallax.
//!
//! View synthesis learns depth only from translation parallax (the image motion that a
//! turn does not explain, [`crate::geometry::split_image_motion`]). Too little and the
//! photometric loss cannot tell depths apart; too much and the bilinear warp's gradient
//! (one pixel wide) no longer reaches the right match. How many frames give a useful
//! parallax depends on the camera's speed, the frame rate, the scene's depth and the
//! training resolution, so a fixed stride suits one kind of recording only
//! (measured in docs/diagnostics.md).

use crate::error::{Error, Result};
use crate::geometry::split_image_motion;

use super::SequenceReader;

/// The median image motion between frames `stride` apart, pixels of the training
/// resolution.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StrideParallax {
    /// Frames between the two frames of each pair.
    pub stride: usize,
    /// Median translation parallax over the sampled pixels of every pair, pixels at the
    /// training width.
    pub translation_px: f64,
    /// Median flow of the turn alone, pixels at the training width.
    pub rotation_px: f64,
    /// Frame pairs measured.
    pub pairs: usize,
}

/// Measures [`StrideParallax`] for each stride `1..=max_stride` on `refs` reference
/// frames spread evenly over each recording (each paired with the frames `stride`
/// before and after it), scaled to images `width` pixels wide. Only frames with a
/// pose and a depth map count; strides without any such pair are left out, so an empty
/// result means the recordings cannot choose a stride (no poses or no depth).
pub fn measure_stride_parallax(
    readers: &[Box<dyn SequenceReader>],
    max_stride: usize,
    width: usize,
    refs: usize,
) -> Result<Vec<StrideParallax>> {
    let mut samples: Vec<(Vec<f64>, Vec<f64>, usize)> = vec![(Vec::new(), Vec::new(), 0); max_stride];
    for reader in readers {
        let seq = reader.sequence();
        let n = seq.frames.len();
        if n < 2 || refs == 0 {
            continue;
        }
        let m = refs.min(n);
        let mut picks: Vec<usize> = (0..m).map(|i| if m == 1 { n / 2 } else { i * (n - 1) / (m - 1) }).collect();
        picks.dedup();
        for r in picks {
            let Some(world_from_a) = seq.frames[r].world_from_cam else { continue };
            if seq.frames[r].depth_path.is_none() {
                continue;
            }
            let frame = reader.load_frame(r)?;
            let Some(depth) = frame.depth else { continue };
            // About 64 sampled columns whatever the image size.
            let step = (depth.width / 64).max(1);
            let to_training = width as f64 / depth.width as f64;
            for (s, (trans, rot, pairs)) in samples.iter_mut().enumerate() {
                let stride = s + 1;
                for j in [r.checked_sub(stride), Some(r + stride).filter(|j| *j < n)].into_iter().flatten() {
                    let Some(world_from_b) = seq.frames[j].world_from_cam else { continue };
                    // The exact inverse, not `rigid_inverse`: recorded rotations are stored
                    // to a few digits and are not quite orthonormal.
                    let Some(b_from_world) = world_from_b.try_inverse() else { continue };
                    let b_from_a = b_from_world * world_from_a;
                    let split = split_image_motion(&depth.data_m, depth.width, depth.height, &seq.intrinsics, &b_from_a, step);
                    trans.extend(split.translation_px.iter().map(|p| p * to_training));
                    rot.extend(split.rotation_px.iter().map(|p| p * to_training));
                    *pairs += 1;
                }
            }
        }
    }
    Ok(samples
        .into_iter()
        .enumerate()
        .filter(|(_, (t, _, _))| !t.is_empty())
        .map(|(s, (mut t, mut r, pairs))| StrideParallax {
            stride: s + 1,
            translation_px: middle(&mut t),
            rotation_px: middle(&mut r),
            pairs,
        })
        .collect())
}

/// The default target of [`stride_for_parallax`]: a median translation parallax of
/// 1.3 pixels at the training width, the least of the strides that taught depth on
/// both recordings measured: 1.31 px on the 7-Scenes excerpt (stride 10 at 64x48) and
/// 1.43 px on the demo's corridors (stride 6). At 0.5-0.6 px (strides 5 and 2) UnSup
/// stayed at the constant; at 2.6-2.8 px (strides 20 and 10) it learned less
/// (docs/diagnostics.md).
pub const DEFAULT_TARGET_PARALLAX_PX: f64 = 1.3;

/// How `prepare` and `experiment` set the stride: `auto` (chosen for a target parallax) or a number
/// of frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StrideSetting {
    /// Chosen for a target parallax ([`stride_for_parallax`]).
    Auto,
    /// Source frames between snippet frames.
    Frames(usize),
}

impl std::str::FromStr for StrideSetting {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        match s.parse::<usize>() {
            Ok(n) if n >= 1 => Ok(Self::Frames(n)),
            _ => Err(format!("{s:?} is neither `auto` nor a number of frames (1 or more)")),
        }
    }
}

/// The longest stride [`stride_for_parallax`] considers.
pub const MAX_AUTO_STRIDE: usize = 30;

/// A stride chosen for a target parallax, with what every stride measured.
#[derive(Debug, Clone, PartialEq)]
pub struct StrideChoice {
    /// The chosen stride's measurement.
    pub chosen: StrideParallax,
    /// Every stride measured, shortest first.
    pub measured: Vec<StrideParallax>,
    /// The target translation parallax, pixels at the training width.
    pub target_px: f64,
}

impl StrideChoice {
    /// Whether the chosen stride reaches the target (else the camera hardly travels and
    /// the stride with the most parallax was taken).
    pub fn reaches_target(&self) -> bool {
        self.chosen.translation_px >= self.target_px
    }

    /// One line per stride within 3 of the chosen one, the chosen one marked, and a
    /// warning line where the target is out of reach, for logs.
    pub fn table(&self) -> Vec<String> {
        let mut lines: Vec<String> = self
            .measured
            .iter()
            .filter(|m| m.stride.abs_diff(self.chosen.stride) <= 3)
            .map(|m| {
                format!(
                    "stride {:>2}: translation parallax {:.2} px, turn {:.2} px ({} frame pairs){}",
                    m.stride,
                    m.translation_px,
                    m.rotation_px,
                    m.pairs,
                    if m.stride == self.chosen.stride { "  <- chosen" } else { "" }
                )
            })
            .collect();
        if !self.reaches_target() {
            lines.push(format!(
                "warning: no stride up to {} reaches {} px (the camera hardly travels); using the one with the most parallax",
                self.measured.last().map_or(self.chosen.stride, |m| m.stride),
                self.target_px
            ));
        }
        lines
    }
}

/// Chooses the stride of `snippet_len`-frame snippets at `width` pixels from the
/// recordings `readers`: the fewest frames between snippet frames whose median
/// translation parallax ([`measure_stride_parallax`], 24 reference frames a recording)
/// reaches `target_px`, else the stride with the most. Strides up to
/// [`MAX_AUTO_STRIDE`] and up to a quarter of the shortest recording over the
/// snippet's steps are measured. `None` when nothing can be measured: no frame has both
/// a pose and a depth map. A target that is not a positive number of pixels is an error
/// naming `--target-parallax`.
pub fn stride_for_parallax(
    readers: &[Box<dyn SequenceReader>],
    snippet_len: usize,
    width: usize,
    target_px: f64,
) -> Result<Option<StrideChoice>> {
    if !(target_px.is_finite() && target_px > 0.0) {
        return Err(Error::invalid("--target-parallax", format!("must be a positive number of pixels, got {target_px}")));
    }
    let shortest = readers.iter().map(|r| r.sequence().frames.len()).min().unwrap_or(0);
    let max_stride = (shortest / (4 * (snippet_len.max(2) - 1))).clamp(1, MAX_AUTO_STRIDE);
    let measured = measure_stride_parallax(readers, max_stride, width, 24)?;
    let chosen = measured
        .iter()
        .find(|m| m.translation_px >= target_px)
        .or_else(|| measured.iter().max_by(|a, b| a.translation_px.total_cmp(&b.translation_px)))
        .copied();
    Ok(chosen.map(|chosen| StrideChoice { chosen, measured, target_px }))
}

/// What [`resolve_stride`] does where `auto` finds no frame with both a pose and a depth
/// map to measure parallax on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnmeasuredStride {
    /// An error naming `--stride` (`prepare`: the user asked for a measured stride).
    Refuse,
    /// This stride, with a warning (`experiment`: a recipe that runs on any recording).
    Fallback(usize),
}

/// A [`StrideSetting`] resolved on `readers`: the frames given, or for `auto` the stride
/// of [`stride_for_parallax`] (its table printed on stderr, and its measurement
/// returned), or `unmeasured`'s answer where nothing can be measured. `prepare` and
/// `experiment` both set their stride here.
pub fn resolve_stride(
    setting: StrideSetting,
    readers: &[Box<dyn SequenceReader>],
    snippet_len: usize,
    width: usize,
    target_px: f64,
    unmeasured: UnmeasuredStride,
) -> Result<(usize, Option<StrideParallax>)> {
    if let StrideSetting::Frames(n) = setting {
        return Ok((n, None));
    }
    eprintln!("--stride auto: median translation parallax at {width} px wide, target {target_px} px");
    let Some(choice) = stride_for_parallax(readers, snippet_len, width, target_px)? else {
        return match unmeasured {
            UnmeasuredStride::Refuse => Err(Error::invalid(
                "--stride",
                "`auto` measures parallax from the recordings' poses and depth maps, and no frame has both; give a number of frames",
            )),
            UnmeasuredStride::Fallback(stride) => {
                eprintln!("warning: no training frame has both a pose and a depth map to measure parallax on; using --stride {stride}");
                Ok((stride, None))
            }
        };
    };
    for line in choice.table() {
        eprintln!("{line}");
    }
    Ok((choice.chosen.stride, Some(choice.chosen)))
}

/// The middle value of a non-empty slice (reordered in place).
fn middle(values: &mut [f64]) -> f64 {
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use nalgebra::Matrix4;

    use super::*;
    use crate::data::{DepthFormat, Frame, FrameEntry, Sequence};
    use crate::geometry::Intrinsics;
    use crate::io::{DepthMap, RgbImage};

    /// A camera sliding sideways `step_m` a frame in front of a wall `depth_m` away.
    struct Slide {
        seq: Sequence,
        depth_m: f32,
    }

    impl Slide {
        fn new(frames: usize, step_m: f64, depth_m: f32, with_poses: bool) -> Self {
            let frames = (0..frames)
                .map(|i| FrameEntry {
                    timestamp_s: i as f64 / 30.0,
                    rgb_path: PathBuf::from(format!("{i}.png")),
                    depth_path: Some(PathBuf::from(format!("{i}.depth.png"))),
                    world_from_cam: with_poses.then(|| Matrix4::new_translation(&nalgebra::Vector3::new(i as f64 * step_m, 0.0, 0.0))),
                    pose_defect: None,
                })
                .collect();
            let intrinsics = Intrinsics::new(50.0, 50.0, 49.5, 37.0);
            Self { seq: Sequence { name: "slide".into(), intrinsics, depth_format: DepthFormat::millimetres(), frames }, depth_m }
        }
    }

    impl SequenceReader for Slide {
        fn sequence(&self) -> &Sequence {
            &self.seq
        }

        fn load_frame(&self, index: usize) -> Result<Frame> {
            let (width, height) = (100, 75);
            Ok(Frame {
                timestamp_s: self.seq.frames[index].timestamp_s,
                rgb: RgbImage { width, height, data: vec![0.5; 3 * width * height] },
                depth: Some(DepthMap { width, height, data_m: vec![self.depth_m; width * height] }),
                world_from_cam: self.seq.frames[index].world_from_cam,
            })
        }
    }

    #[test]
    fn the_stride_is_the_fewest_frames_that_reach_the_target_parallax() {
        // 50 px focal at 100 px wide, 1 cm a frame, wall at 2 m: 0.25 px a frame, 0.125 px
        // at a training width of 50: 1 px takes 8 frames.
        let readers: Vec<Box<dyn SequenceReader>> = vec![Box::new(Slide::new(60, 0.01, 2.0, true))];
        let measured = measure_stride_parallax(&readers, 12, 50, 5).unwrap();
        assert_eq!(measured.len(), 12);
        for m in &measured {
            assert!((m.translation_px - 0.125 * m.stride as f64).abs() < 1e-9, "{m:?}");
            assert!(m.rotation_px.abs() < 1e-12);
            assert!(m.pairs >= 5, "{m:?}");
        }
        // 60 frames of 3-frame snippets: strides up to 60 / 8 = 7 are measured.
        let choice = stride_for_parallax(&readers, 3, 50, 0.6).unwrap().unwrap();
        assert_eq!(choice.chosen.stride, 5);
        assert!(choice.reaches_target());
        assert_eq!(choice.measured.len(), 7);
        assert_eq!(choice.table().len(), 6, "{:?}", choice.table());
        assert!(choice.table()[3].ends_with("<- chosen"), "{:?}", choice.table());
        // Out of reach: the largest parallax measured.
        let far = stride_for_parallax(&readers, 3, 50, 5.0).unwrap().unwrap();
        assert_eq!(far.chosen.stride, 7);
        assert!(!far.reaches_target());
        assert!(far.table().last().unwrap().starts_with("warning: no stride up to 7 reaches 5 px"), "{:?}", far.table());
    }

    #[test]
    fn a_stride_setting_is_auto_or_a_positive_frame_count() {
        assert_eq!("auto".parse::<StrideSetting>(), Ok(StrideSetting::Auto));
        assert_eq!("7".parse::<StrideSetting>(), Ok(StrideSetting::Frames(7)));
        for bad in ["0", "-2", "fast", ""] {
            let e = bad.parse::<StrideSetting>().unwrap_err();
            assert!(e.contains("neither `auto` nor a number of frames"), "{bad}: {e}");
        }
    }

    #[test]
    fn recordings_without_poses_measure_nothing() {
        let readers: Vec<Box<dyn SequenceReader>> = vec![Box::new(Slide::new(30, 0.01, 2.0, false))];
        let measured = measure_stride_parallax(&readers, 5, 50, 4).unwrap();
        assert!(measured.is_empty());
        assert_eq!(stride_for_parallax(&readers, 3, 50, 1.0).unwrap(), None);
    }
}
