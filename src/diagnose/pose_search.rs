//! Does the photometric objective carry the cameras' motion, with no network in the way?
//! Each neighbour's pose searched directly ([`crate::geometry::align_pose`]: the six
//! parameters from zero motion, coarse to fine, with gradients) through the recorded
//! reference depth, scored like a model: rotation error and ATE beside zero motion's,
//! view synthesis beside no warp and the recorded poses.

use std::path::Path;

use burn::tensor::Device;
use nalgebra::Matrix4;

use super::ground_truth::{DepthVariant, disparity_pyramid, first_id};
use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, SnippetEvaluation, evaluate_predictions};
use crate::geometry::PoseSearch;
use crate::infer::{Prediction, SnippetBatch, pose_tensors, refine_batch_poses};

/// What the direct search found on a split.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PoseSearchCheck {
    /// The split scored and the size of its frames (`[height, width]`).
    pub split: String,
    /// Frame size searched at, pixels.
    pub size: [usize; 2],
    /// The search's options.
    pub search: PoseSearch,
    /// Scores of the recorded depth with the searched poses (its depth scores are the
    /// recorded depth's own and mean nothing here): `rotation_error_deg`, `ate_mean`,
    /// `recon_rmse` against `zero_motion_*`, `no_warp_recon_rmse` and
    /// `recon_rmse_recorded_poses`.
    pub scores: SnippetEvaluation,
}

impl PoseSearchCheck {
    /// The share of the view-synthesis gap between no warp and the recorded poses that
    /// the searched poses close (1 = as good as the recorded poses, 0 = no better than
    /// no warp).
    pub fn gap_closed(&self) -> Option<f64> {
        gap_closed(&self.scores)
    }

    /// A plain-text summary.
    pub fn summary(&self) -> String {
        let e = &self.scores;
        let mut s = format!(
            "direct pose search on the {} split ({} snippets, {}x{}), recorded depth, from zero motion:\n",
            self.split, e.pose_count, self.size[1], self.size[0]
        );
        if let (Some(r), Some(z)) = (e.rotation_error_deg, e.zero_motion_rotation_error_deg) {
            s.push_str(&format!("  rotation error {r:.3} deg, zero motion {z:.3} deg (ratio {:.2})\n", r / z));
        }
        if let (Some(a), Some(z)) = (e.ate_mean, e.zero_motion_ate) {
            s.push_str(&format!("  snippet ATE {a:.4}, zero motion {z:.4}\n"));
        }
        s.push_str(&view_synthesis_line(e));
        s
    }
}

/// The share of the gap between no warp and the recorded poses' view synthesis that
/// `e.recon_rmse` closes.
pub fn gap_closed(e: &SnippetEvaluation) -> Option<f64> {
    let (none, recorded) = (e.no_warp_recon_rmse?, e.recon_rmse_recorded_poses?);
    (none > recorded).then(|| (none - e.recon_rmse) / (none - recorded))
}

/// "view synthesis (RMSE 0-255): own poses A, no warp B, recorded poses C; gap closed G".
pub fn view_synthesis_line(e: &SnippetEvaluation) -> String {
    let mut s = format!("  view synthesis RMSE (0-255): own poses {:.2}", e.recon_rmse);
    if let Some(n) = e.no_warp_recon_rmse {
        s.push_str(&format!(", no warp {n:.2}"));
    }
    if let Some(r) = e.recon_rmse_recorded_poses {
        s.push_str(&format!(", recorded poses {r:.2}"));
    }
    if let Some(g) = gap_closed(e) {
        s.push_str(&format!("; gap closed {:.0}%", 100.0 * g));
    }
    s.push('\n');
    s
}

/// Searches every neighbour's pose in split `split` of the prepared dataset `data` (at
/// its stored size, at most `max_snippets`, 0 = all) from zero motion through the
/// recorded reference depth, and scores the poses. Errors when a snippet lacks depth.
pub fn pose_search_check(data: &Path, split: &str, max_snippets: usize, search: &PoseSearch) -> Result<PoseSearchCheck> {
    let set = SnippetDataset::open(data, split, None)?;
    if set.is_empty() {
        return Err(Error::format(data.join(format!("{split}.txt")), "the split is empty"));
    }
    let set = if max_snippets > 0 && max_snippets < set.len() { set.subset(&(0..max_snippets).collect::<Vec<_>>()) } else { set };
    let constant = crate::eval::constant_depth_for(data, &set, set.snippet_len(), &DepthEvalOptions::default())?;
    let loader = Loader::new(set, LoaderConfig::in_order(4, None))?;
    let device = Device::flex();
    let mut size = [0, 0];
    let scores = evaluate_predictions(
        &loader,
        &DepthEvalOptions::default(),
        constant,
        &device,
        &mut |batch, tb| {
            size = [batch.height, batch.width];
            searched_prediction(batch, tb, search, &device)
        },
        &mut |_, _| Ok(()),
    )?;
    Ok(PoseSearchCheck { split: split.into(), size, search: *search, scores })
}

/// The recorded depth with each neighbour's pose searched from zero motion.
fn searched_prediction(batch: &crate::data::Batch, tb: &SnippetBatch, search: &PoseSearch, device: &Device) -> Result<Prediction> {
    let disps = disparity_pyramid(batch, DepthVariant::GroundTruth, 1, device)
        .ok_or_else(|| Error::invalid(first_id(batch), "the pose search needs recorded depth in every frame"))?;
    let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
    let gt = batch.depth_m.as_ref().expect("checked above");
    let r = n / 2;
    // The raw recorded depth (holes left out of the search, not filled).
    let depth: Vec<f32> = (0..b).flat_map(|s| gt[(s * n + r) * h * w..(s * n + r + 1) * h * w].to_vec()).collect();
    let poses = refine_batch_poses(tb, &depth, &vec![Matrix4::identity(); b * (n - 1)], search);
    let (src_from_ref, pose_vecs) = pose_tensors(&poses, b, n - 1, device);
    Ok(Prediction { disps, src_from_ref, pose_vecs, posenet_vecs: None })
}
