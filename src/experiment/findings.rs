//! What an experiment's scores say (`crate::eval::findings`): each model's depth against
//! the constant, the paper's hybrid claim (WSup at least as good as supervision alone on
//! depth, better on view synthesis and pose), and where a model's poses or view
//! synthesis are worse than not moving at all.

use super::SeedScores;
use crate::eval::{Finding, ate_finding, depth_findings};
use crate::recipe::ModelScores;

/// The baselines every finding compares with, on the test snippets.
#[derive(Debug, Clone, PartialEq)]
pub struct Baselines {
    /// The constant-depth, zero-motion predictor's Table 1 scores.
    pub constant: ModelScores,
    /// Reconstruction RMSE (0-255) of each neighbour compared with its reference as it is.
    pub no_warp_recon_rmse: Option<f64>,
    /// Rotation error of zero motion, degrees.
    pub zero_motion_rotation_error_deg: Option<f64>,
    /// Median-scaled abs_rel of the mean-depth-map predictor (one map for every frame,
    /// the training split's per-pixel mean recorded depth), where the training split has
    /// recorded depth.
    pub mean_map_abs_rel: Option<f64>,
}

/// A model "learned depth from the image" where its median-scaled abs_rel is at most
/// this fraction of the mean-depth-map predictor's (issue 38's bar).
pub const IMAGE_DEPTH_GAIN: f64 = 0.8;

/// Display names of the three models, in [`super::MODEL_KEYS`] order.
const NAMES: [&str; 3] = ["UnSup", "WSup", "supervised-only"];

/// Checks every statement in every seed. `per_seed`: each seed's scores of UnSup, WSup
/// and supervised-only, in that order.
pub fn findings(per_seed: &[Vec<SeedScores>], base: &Baselines) -> Vec<Finding> {
    let mut out = Vec::new();
    let constant = base.constant.abs_rel_median_scaled;
    for (i, name) in NAMES.iter().enumerate() {
        let abs_rel: Vec<f64> = per_seed.iter().map(|s| s[i].depth_pose.abs_rel_median_scaled).collect();
        out.extend(depth_findings(super::MODEL_KEYS[i], name, &abs_rel, constant));
    }
    let check = |key: String, statement: String, warning: bool, test: &dyn Fn(&[SeedScores]) -> Option<bool>| {
        let verdicts: Vec<Option<bool>> = per_seed.iter().map(|s| test(s)).collect();
        Finding::from_seeds(key, statement, warning, &verdicts)
    };
    let (w, sup) = (1, 2);
    out.extend(check(
        "hybrid_depth".into(),
        "WSup at least as good as supervised-only on depth (median-scaled abs_rel, median-scaled RMSE and metric RMSE)".into(),
        false,
        &|s| {
            let (a, b) = (&s[w].depth_pose, &s[sup].depth_pose);
            Some(
                a.abs_rel_median_scaled <= b.abs_rel_median_scaled
                    && a.depth_rmse_median_scaled <= b.depth_rmse_median_scaled
                    && a.depth_rmse <= b.depth_rmse,
            )
        },
    ));
    out.extend(check(
        "hybrid_view_synthesis".into(),
        "WSup better than supervised-only on view synthesis (reconstruction RMSE with its own depth and poses)".into(),
        false,
        &|s| Some(s[w].recon_rmse < s[sup].recon_rmse),
    ));
    out.extend(check("hybrid_pose".into(), "WSup better than supervised-only on pose (snippet ATE)".into(), false, &|s| {
        Some(s[w].depth_pose.pose_ate < s[sup].depth_pose.pose_ate)
    }));
    for (i, name) in NAMES.iter().enumerate() {
        let key = super::MODEL_KEYS[i];
        out.extend(check(
            format!("{key}_learned_depth_from_the_image"),
            format!(
                "{name} learned depth from the image: median-scaled abs_rel at most {IMAGE_DEPTH_GAIN}x the mean depth map's \
                 (the training frames' per-pixel mean depth, one map for every frame)"
            ),
            false,
            &|s| base.mean_map_abs_rel.map(|m| s[i].depth_pose.abs_rel_median_scaled <= IMAGE_DEPTH_GAIN * m),
        ));
    }
    // PoseNet trains in UnSup and WSup only; supervised-only's stays near its start.
    for (i, name) in NAMES.iter().enumerate().take(2) {
        let key = super::MODEL_KEYS[i];
        out.extend(check(format!("{key}_posenet_learned_motion"), crate::eval::reads_motion_statement(name), false, &|s| {
            crate::eval::reads_motion(
                s[i].rotation_error_deg,
                s[i].recon_rmse,
                base.zero_motion_rotation_error_deg?,
                base.no_warp_recon_rmse?,
            )
        }));
        let ate: Vec<f64> = per_seed.iter().map(|s| s[i].depth_pose.pose_ate).collect();
        out.extend(ate_finding(key, name, &ate, base.constant.pose_ate));
        out.extend(check(
            format!("{key}_rotation_worse_than_zero_motion"),
            format!("{name}'s rotations are worse than predicting none (rotation error above zero motion's)"),
            true,
            &|s| {
                base.zero_motion_rotation_error_deg
                    .filter(|z| z.is_finite() && s[i].rotation_error_deg.is_finite())
                    .map(|z| s[i].rotation_error_deg > z)
            },
        ));
        out.extend(check(
            format!("{key}_view_synthesis_worse_than_no_warp"),
            format!("{name}'s view synthesis is worse than no warp at all (reconstruction RMSE)"),
            true,
            &|s| base.no_warp_recon_rmse.map(|n| s[i].recon_rmse > n),
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::findings_markdown;

    fn scores(abs_rel: f64, rmse_ms: f64, rmse: f64, ate: f64, recon: f64, rot: f64) -> SeedScores {
        SeedScores {
            depth_pose: ModelScores { depth_rmse: rmse, depth_rmse_median_scaled: rmse_ms, pose_ate: ate, abs_rel_median_scaled: abs_rel },
            recon_rmse: recon,
            recon_ssim: 0.5,
            recon_rmse_recorded_poses: 15.0,
            rotation_error_deg: rot,
        }
    }

    fn base() -> Baselines {
        Baselines {
            constant: ModelScores { depth_rmse: 0.7, depth_rmse_median_scaled: 0.7, pose_ate: 0.05, abs_rel_median_scaled: 0.4 },
            no_warp_recon_rmse: Some(40.0),
            zero_motion_rotation_error_deg: Some(2.0),
            mean_map_abs_rel: Some(0.35),
        }
    }

    fn find<'a>(f: &'a [Finding], key: &str) -> &'a Finding {
        f.iter().find(|f| f.key == key).unwrap_or_else(|| panic!("no finding {key}"))
    }

    #[test]
    fn a_model_near_the_constant_is_flagged_and_the_hybrid_claim_is_counted_per_seed() {
        // Seed 0: UnSup 0.95x the constant (near), WSup 0.7x and ahead of supervised-only
        // on every depth score, view synthesis and ATE. Seed 1: UnSup 0.75x, WSup behind
        // supervised-only on metric RMSE only, and its rotations worse than none.
        let seeds = vec![
            vec![
                scores(0.38, 0.68, 1.4, 0.03, 50.0, 2.5),
                scores(0.28, 0.55, 0.50, 0.025, 35.0, 1.9),
                scores(0.30, 0.60, 0.55, 0.05, 39.0, 2.0),
            ],
            vec![
                scores(0.30, 0.62, 1.2, 0.02, 38.0, 1.5),
                scores(0.29, 0.56, 0.60, 0.030, 45.0, 2.2),
                scores(0.31, 0.60, 0.55, 0.05, 39.0, 2.0),
            ],
        ];
        let f = findings(&seeds, &base());
        let holds = |k: &str| (find(&f, k).holds, find(&f, k).seeds);
        assert_eq!(holds("unsup_near_constant"), (1, 2));
        assert_eq!(holds("unsup_learned_depth"), (1, 2), "0.75x counts, 0.95x does not");
        assert_eq!(holds("wsup_learned_depth"), (2, 2));
        assert_eq!(holds("wsup_near_constant"), (0, 2));
        assert_eq!(holds("hybrid_depth"), (1, 2), "metric RMSE behind in seed 1");
        assert_eq!(holds("hybrid_view_synthesis"), (1, 2));
        assert_eq!(holds("hybrid_pose"), (2, 2));
        assert_eq!(holds("unsup_rotation_worse_than_zero_motion"), (1, 2));
        assert_eq!(holds("wsup_rotation_worse_than_zero_motion"), (1, 2));
        assert_eq!(holds("unsup_view_synthesis_worse_than_no_warp"), (1, 2));
        assert_eq!(holds("wsup_ate_not_better_than_zero_motion"), (0, 2));
        assert!(f.iter().all(|f| !f.key.starts_with("supervised_ate")), "supervised-only's PoseNet does not train");
        let md = findings_markdown(&f);
        assert!(md.contains("**warning** UnSup is near the constant"), "{md}");
        assert!(md.contains("holds in 1 of 2 seeds"), "{md}");
        assert!(!md.contains("WSup is near the constant"), "warnings that never hold are left out: {md}");
    }

    #[test]
    fn missing_baselines_skip_their_checks() {
        let seeds = vec![vec![
            scores(0.2, 0.5, 0.5, 0.02, 30.0, f64::NAN),
            scores(0.2, 0.5, 0.5, 0.02, 30.0, f64::NAN),
            scores(0.34, 0.6, 0.6, 0.05, 40.0, f64::NAN),
        ]];
        let b = Baselines { no_warp_recon_rmse: None, zero_motion_rotation_error_deg: None, ..base() };
        let f = findings(&seeds, &b);
        assert!(f.iter().all(|f| !f.key.contains("rotation") && !f.key.contains("no_warp")));
        assert_eq!(
            find(&f, "hybrid_depth").line(),
            "WSup at least as good as supervised-only on depth (median-scaled abs_rel, median-scaled RMSE and metric RMSE): holds"
        );
        assert!(find(&f, "supervised_learned_depth").line().ends_with("does not hold"), "0.85x the constant is short of 0.8x");
    }
}
