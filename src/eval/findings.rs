//! Findings: statements about a run's scores, each checked in every seed against the
//! baselines (the constant depth, zero motion, no warp), for the reports of `demo` and
//! `experiment` and their `metrics.json` (`findings`).
//!
//! A self-supervised model that learns nothing still prints plausible numbers; these
//! say in words whether a model's depth is clearly better than a constant depth and
//! where its poses or view synthesis are worse than not moving at all.

/// The share of the constant's median-scaled abs_rel a model must remove to count as
/// having learned depth structure: 0.2, i.e. at most 0.8x the constant's (issue 18's
/// target for the demo).
pub const LEARNED_GAIN: f64 = 0.2;

/// A model's poses "learned motion" where their rotation error is at most this multiple
/// of zero motion's and their own-pose view synthesis beats no warp (issue 38).
pub const LEARNED_MOTION_GAIN: f64 = 0.8;

/// Whether a model's poses read the motion ([`LEARNED_MOTION_GAIN`]): rotation error at
/// most that multiple of zero motion's and own-pose view synthesis (reconstruction RMSE)
/// below no warp's; `None` (not checkable) where either rotation error is not finite.
pub fn reads_motion(rotation_deg: f64, recon_rmse: f64, zero_motion_deg: f64, no_warp_rmse: f64) -> Option<bool> {
    (rotation_deg.is_finite() && zero_motion_deg.is_finite())
        .then_some(rotation_deg <= LEARNED_MOTION_GAIN * zero_motion_deg && recon_rmse < no_warp_rmse)
}

/// The statement of the `*_posenet_learned_motion` finding of the model `name`.
pub fn reads_motion_statement(name: &str) -> String {
    format!(
        "{name}'s poses read the motion (PoseNet's, refined by the direct search where the run refines them): rotation error at \
         most {LEARNED_MOTION_GAIN}x zero motion's and its own-pose view synthesis better than no warp"
    )
}

/// Below this share (above 0.9x the constant's median-scaled abs_rel) a model is *near
/// the constant*: it has learned little or no depth structure, and no claim should rest
/// on its depth. On the 7-Scenes excerpt seeds of one recipe differ by about 0.1x
/// (docs/diagnostics.md), so a gain under 10% is within one seed's spread of
/// none.
pub const NEAR_CONSTANT_GAIN: f64 = 0.1;

/// One statement, checked in every seed.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Finding {
    /// A stable key for scripts (`metrics.json`), e.g. `unsup_learned_depth`.
    pub key: String,
    /// The statement, in words.
    pub statement: String,
    /// Seeds in which it holds.
    pub holds: usize,
    /// Seeds checked (those where its scores exist).
    pub seeds: usize,
    /// A failure to learn (where it holds) rather than a result.
    pub warning: bool,
}

impl Finding {
    /// The finding over seeds from each seed's verdict (`None`: not checkable in that
    /// seed, e.g. no poses); `None` where no seed could check it.
    pub fn from_seeds(key: impl Into<String>, statement: impl Into<String>, warning: bool, verdicts: &[Option<bool>]) -> Option<Self> {
        let checked: Vec<bool> = verdicts.iter().flatten().copied().collect();
        (!checked.is_empty()).then(|| Finding {
            key: key.into(),
            statement: statement.into(),
            holds: checked.iter().filter(|&&h| h).count(),
            seeds: checked.len(),
            warning,
        })
    }

    /// The report's line, e.g. `... : holds in 2 of 3 seeds`, warnings marked in bold.
    pub fn line(&self) -> String {
        let tag = if self.warning { "**warning** " } else { "" };
        let verdict = match (self.seeds, self.holds) {
            (1, 1) => "holds".to_string(),
            (1, _) => "does not hold".to_string(),
            (n, h) => format!("holds in {h} of {n} seeds"),
        };
        format!("{tag}{}: {verdict}", self.statement)
    }

    /// Whether the report and the terminal show it: every result, and each warning that
    /// holds in at least one seed.
    pub fn shown(&self) -> bool {
        !self.warning || self.holds > 0
    }
}

/// The two depth findings of one model: learned depth structure (at most
/// `1 - LEARNED_GAIN` times the constant's median-scaled abs_rel) and, as a warning,
/// near the constant (above `1 - NEAR_CONSTANT_GAIN` times it). `abs_rel`: the model's
/// median-scaled abs_rel in each seed; `constant`: the constant's on the same frames.
pub fn depth_findings(key: &str, name: &str, abs_rel: &[f64], constant: f64) -> Vec<Finding> {
    let gain = |a: f64| 1.0 - a / constant;
    let learned: Vec<Option<bool>> = abs_rel.iter().map(|&a| Some(gain(a) >= LEARNED_GAIN)).collect();
    let near: Vec<Option<bool>> = abs_rel.iter().map(|&a| Some(gain(a) < NEAR_CONSTANT_GAIN)).collect();
    [
        Finding::from_seeds(
            format!("{key}_learned_depth"),
            format!("{name} learned depth structure (median-scaled abs_rel at most {:.1}x the constant's {constant:.3})", 1.0 - LEARNED_GAIN),
            false,
            &learned,
        ),
        Finding::from_seeds(
            format!("{key}_near_constant"),
            format!(
                "{name} is near the constant (abs_rel above {:.1}x the constant's): it learned little or no depth, so no claim rests on its depth",
                1.0 - NEAR_CONSTANT_GAIN
            ),
            true,
            &near,
        ),
    ]
    .into_iter()
    .flatten()
    .collect()
}

/// The pose finding of one model, a warning: its snippet ATE at or above zero motion's.
/// `ate`: the model's ATE in each seed, metres; `zero_motion`: zero motion's on the same
/// snippets.
pub fn ate_finding(key: &str, name: &str, ate: &[f64], zero_motion: f64) -> Option<Finding> {
    let stuck: Vec<Option<bool>> = ate.iter().map(|&a| Some(a >= zero_motion)).collect();
    Finding::from_seeds(
        format!("{key}_ate_not_better_than_zero_motion"),
        format!("{name}'s poses are no better than zero motion (ATE)"),
        true,
        &stuck,
    )
}

/// The report's "Findings" paragraph (the [`Finding::shown`] ones).
pub fn findings_markdown(findings: &[Finding]) -> String {
    let mut t = String::from("\n\n### Findings\n\nChecked in every seed against the baselines (docs/evaluation.md, \"Findings\"):\n\n");
    for f in findings.iter().filter(|f| f.shown()) {
        t.push_str(&format!("- {}\n", f.line()));
    }
    t
}

/// Prints the [`Finding::shown`] findings to stderr, warnings as `warning: ...`.
pub fn print_findings(findings: &[Finding]) {
    for f in findings.iter().filter(|f| f.shown()) {
        eprintln!("{}", f.line().replace("**warning** ", "warning: "));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_findings_classify_each_seed_against_the_constant() {
        // 0.95x, 0.85x and 0.75x the constant's 0.4.
        let f = depth_findings("unsup", "UnSup", &[0.38, 0.34, 0.30], 0.4);
        assert_eq!((f[0].key.as_str(), f[0].holds, f[0].seeds, f[0].warning), ("unsup_learned_depth", 1, 3, false));
        assert_eq!((f[1].key.as_str(), f[1].holds, f[1].seeds, f[1].warning), ("unsup_near_constant", 1, 3, true));
        assert_eq!(f[1].line().split(": holds").nth(1), Some(" in 1 of 3 seeds"));
        assert!(f[1].line().starts_with("**warning** UnSup is near the constant"));
    }

    #[test]
    fn ate_finding_warns_where_the_poses_do_not_beat_zero_motion() {
        let f = ate_finding("wsup", "WSup", &[0.01, 0.05, 0.06], 0.05).unwrap();
        assert_eq!((f.key.as_str(), f.holds, f.seeds, f.warning), ("wsup_ate_not_better_than_zero_motion", 2, 3, true));
    }

    #[test]
    fn one_seed_reads_holds_or_not_and_unchecked_seeds_do_not_count() {
        let f = Finding::from_seeds("k", "s", false, &[Some(false)]).unwrap();
        assert_eq!(f.line(), "s: does not hold");
        let f = Finding::from_seeds("k", "s", true, &[None, Some(true)]).unwrap();
        assert_eq!((f.holds, f.seeds, f.line().as_str()), (1, 1, "**warning** s: holds"));
        assert!(Finding::from_seeds("k", "s", true, &[None, None]).is_none());
        let quiet = Finding::from_seeds("k", "never", true, &[Some(false)]).unwrap();
        assert!(!quiet.shown() && !findings_markdown(&[quiet]).contains("never"), "warnings that never hold are left out");
    }
}
