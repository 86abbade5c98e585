//! How well the images alone give the cameras' turns: the rotation-only alignment that
//! weak rectification uses ([`crate::geometry::estimate_rotation`]) against the recorded
//! rotations, beside zero motion's error (how much the cameras turn).

use std::path::Path;

use nalgebra::Matrix4;

use crate::data::{Loader, LoaderConfig, Rectification, SnippetDataset, rectify_snippet, snippet_rotations};
use crate::error::{Error, Result};
use crate::eval::snippet_rotation_error_deg;
use crate::geometry::grey;

/// Mean relative rotation errors over the snippets of a split, degrees.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RotationCheck {
    /// Snippets with recorded poses that were scored.
    pub snippets: usize,
    /// The estimated rotations' error against the recorded ones.
    pub estimated_deg: f64,
    /// Zero motion's error: the mean recorded turn between a neighbour and its reference.
    pub zero_motion_deg: f64,
    /// Mean absolute grey-level difference (0-1) between each neighbour and its
    /// reference as recorded: what the neighbours' motion changes in the image.
    pub no_warp_l1: f64,
    /// The same after rectifying the neighbours with the recorded rotations (what is
    /// left is translation parallax, occlusion and the border).
    pub rectified_recorded_l1: f64,
    /// The same after rectifying them with the estimated rotations.
    pub rectified_estimated_l1: f64,
}

impl RotationCheck {
    /// A plain-text summary.
    pub fn summary(&self) -> String {
        format!(
            "rotation error over {} snippets (degrees, mean over neighbours):\n  estimated (rotation-only alignment)  {:.3}\n  zero motion                          {:.3}\n\
             grey-level difference, neighbour vs reference (0-1, mean):\n  as recorded                          {:.4}\n  \
             rectified, recorded rotations        {:.4}\n  rectified, estimated rotations       {:.4}\n",
            self.snippets,
            self.estimated_deg,
            self.zero_motion_deg,
            self.no_warp_l1,
            self.rectified_recorded_l1,
            self.rectified_estimated_l1
        )
    }
}

/// Estimates every neighbour's rotation in split `split` of the prepared dataset `data`
/// (at the stored size, at most `max_snippets`, 0 = all) and scores it against the
/// recorded poses. Errors when no snippet has poses.
pub fn rotation_check(data: &Path, split: &str, max_snippets: usize) -> Result<RotationCheck> {
    let set = SnippetDataset::open(data, split, None)?;
    let n = set.snippet_len();
    let loader = Loader::new(set, LoaderConfig::in_order(8, None))?;
    let (mut estimated, mut still, mut count) = (0.0, 0.0, 0usize);
    let mut l1 = [0.0f64; 3];
    'batches: for batch in loader.epoch(0) {
        let batch = batch?;
        let (h, w) = (batch.height, batch.width);
        let plane = n * 3 * h * w;
        for s in 0..batch.batch_size {
            if max_snippets > 0 && count >= max_snippets {
                break 'batches;
            }
            let Some(gt) = batch.src_from_ref(s) else { continue };
            // The loader's frames are in [-1, 1]; the alignment normalises its inputs.
            let frames = &batch.frames[s * plane..(s + 1) * plane];
            let what = format!("{} {}", batch.ids[s].0, batch.ids[s].1);
            let k = &batch.intrinsics[s];
            let rotations = snippet_rotations(Rectification::Estimated, frames, n, (h, w), k, None, &what)?;
            let world_from_cam = batch.world_from_cam[s].as_deref();
            let recorded = snippet_rotations(Rectification::Recorded, frames, n, (h, w), k, world_from_cam, &what)?;
            for (slot, turns) in [None, Some(&recorded), Some(&rotations)].into_iter().enumerate() {
                let mut f = frames.to_vec();
                if let Some(t) = turns {
                    rectify_snippet(&mut f, None, None, (h, w), k, t);
                }
                l1[slot] += neighbour_difference(&f, n, (h, w));
            }
            let pred: Vec<Matrix4<f64>> =
                rotations.iter().enumerate().filter(|(i, _)| *i != n / 2).map(|(_, r)| r.to_homogeneous()).collect();
            estimated += snippet_rotation_error_deg(&pred, &gt);
            still += snippet_rotation_error_deg(&vec![Matrix4::identity(); n - 1], &gt);
            count += 1;
        }
    }
    if count == 0 {
        return Err(Error::format(data.join(format!("{split}.txt")), "no snippet of the split has recorded poses"));
    }
    let c = count as f64;
    Ok(RotationCheck {
        snippets: count,
        estimated_deg: estimated / c,
        zero_motion_deg: still / c,
        no_warp_l1: l1[0] / c,
        rectified_recorded_l1: l1[1] / c,
        rectified_estimated_l1: l1[2] / c,
    })
}

/// Mean absolute grey difference (0-1) of each neighbour and the reference, over the
/// neighbours of one snippet (planar RGB in [-1, 1], `n x 3 x h x w`).
fn neighbour_difference(frames: &[f32], n: usize, (h, w): (usize, usize)) -> f64 {
    let greys: Vec<Vec<f32>> = frames.chunks(3 * h * w).map(|f| grey(f, w, h)).collect();
    let r = n / 2;
    let per: Vec<f64> = (0..n)
        .filter(|&i| i != r)
        .map(|i| greys[i].iter().zip(&greys[r]).map(|(a, b)| (a - b).abs() as f64 * 0.5).sum::<f64>() / (h * w) as f64)
        .collect();
    per.iter().sum::<f64>() / per.len().max(1) as f64
}
