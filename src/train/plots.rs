//! A run's curves, drawn from its `log.jsonl` (so a resumed run's plots cover every
//! step): `loss.png` / `loss.svg` and `validation.png` / `validation.svg`.

use std::path::Path;

use crate::error::{Error, Result};
#[cfg(test)]
use crate::io::svg_texts;
use crate::io::{Chart, Series, Stroke, smoothed, smoothing_window, write_charts};

/// The logged loss terms with their colours.
const TERMS: [(&str, [u8; 3]); 5] = [
    ("total", [40, 90, 200]),
    ("photometric", [230, 120, 30]),
    ("smoothness", [140, 80, 180]),
    ("consistency", [20, 150, 150]),
    ("supervision", [200, 50, 40]),
];
const GREY: [u8; 3] = [110, 110, 110];

/// Draws the run's plots from `<run>/log.jsonl`:
/// - `loss.{png,svg}`: every logged loss term per step, the logged values in a light
///   colour under their moving average (over a twentieth of the points); on a log axis when
///   `log_y` (the terms differ by orders of magnitude); terms that are zero throughout
///   are left out;
/// - `validation.{png,svg}`, when the run has validated: the validation photometric
///   error, the median-scaled abs_rel beside the constant-depth baseline's, and the
///   snippet ATE beside zero motion's.
pub fn write_run_plots(run: &Path, log_y: bool) -> Result<()> {
    let log_path = run.join("log.jsonl");
    let text = std::fs::read_to_string(&log_path).map_err(|e| Error::io(&log_path, e))?;
    let (terms, val) = curves(&text, &log_path);
    let mut loss = Chart {
        title: "training loss".into(),
        x_label: "step".into(),
        y_label: if log_y { "loss (log scale)".into() } else { "loss".into() },
        log_y,
        ..Default::default()
    };
    for (points, (name, colour)) in terms.iter().zip(TERMS) {
        if points.iter().all(|p| p.1 == 0.0) {
            continue;
        }
        loss.series.push(Series { label: None, colour, points: points.clone(), stroke: Stroke::Faint });
        loss.series.push(Series::line(name, colour, smoothed(points, smoothing_window(points.len()))));
    }
    for ext in ["png", "svg"] {
        write_charts(&run.join(format!("loss.{ext}")), std::slice::from_ref(&loss), 720, 400)?;
    }
    if val[0].is_empty() {
        return Ok(());
    }
    let chart =
        |title: &str, y_label: &str| Chart { title: title.into(), x_label: "step".into(), y_label: y_label.into(), ..Default::default() };
    let mut photometric = chart("validation photometric error", "photometric error");
    photometric.series.push(Series::line("model", TERMS[1].1, val[0].clone()));
    let mut depth = chart("validation depth", "abs_rel (median-scaled)");
    depth.series.push(Series::line("model", TERMS[0].1, val[1].clone()));
    depth.series.push(Series::dashed("constant depth", GREY, val[2].clone()));
    let mut pose = chart("validation pose", "snippet ATE (m)");
    pose.series.push(Series::line("model", TERMS[4].1, val[3].clone()));
    pose.series.push(Series::dashed("zero motion", GREY, val[4].clone()));
    let charts: Vec<Chart> = [photometric, depth, pose].into_iter().filter(|c| c.series.iter().any(|s| !s.points.is_empty())).collect();
    for ext in ["png", "svg"] {
        write_charts(&run.join(format!("validation.{ext}")), &charts, 400 * charts.len() as u32, 340)?;
    }
    Ok(())
}

/// The loss terms (in [`TERMS`] order) and the validation curves (photometric, abs_rel,
/// the constant's abs_rel, ATE, zero motion's ATE) of a run's log, each `(step, value)`
/// in step order.
fn curves(text: &str, log_path: &Path) -> (Vec<Vec<(f64, f64)>>, [Vec<(f64, f64)>; 5]) {
    let mut terms: Vec<Vec<(f64, f64)>> = vec![Vec::new(); TERMS.len()];
    let mut val: [Vec<(f64, f64)>; 5] = Default::default();
    for (i, line) in text.lines().enumerate() {
        let Ok(record) = serde_json::from_str::<serde_json::Value>(line) else {
            // A line cut short by an interrupted run: the rest of the log still plots.
            eprintln!("warning: {}:{}: not a JSON record; left out of the plots", log_path.display(), i + 1);
            continue;
        };
        let Some(step) = record["step"].as_f64() else { continue };
        // A resumed run appends from its last checkpoint: the steps after it that the
        // interrupted run had logged are replaced by the new ones.
        if record["kind"] == "train" && terms[0].last().is_some_and(|p| p.0 >= step) {
            terms.iter_mut().for_each(|c| c.retain(|p| p.0 < step));
            val.iter_mut().for_each(|c| c.retain(|p| p.0 < step));
        }
        match record["kind"].as_str() {
            Some("train") => {
                for (curve, (name, _)) in terms.iter_mut().zip(TERMS) {
                    if let Some(v) = record[name].as_f64() {
                        curve.push((step, v));
                    }
                }
            }
            Some("validation") => {
                let v = &record["validation"];
                let keys = ["photometric", "depth_abs_rel_median_scaled", "constant_abs_rel_median_scaled", "pose_ate", "zero_motion_ate"];
                for (curve, key) in val.iter_mut().zip(keys) {
                    if let Some(x) = v[key].as_f64() {
                        curve.push((step, x));
                    }
                }
            }
            _ => {}
        }
    }
    (terms, val)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_from_a_log_with_a_torn_last_line() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = String::new();
        for step in (10..=300).step_by(10) {
            let p = 0.5 - step as f64 * 1e-3;
            log.push_str(&format!(
                "{{\"kind\":\"train\",\"step\":{step},\"total\":{},\"photometric\":{p},\"smoothness\":0.01,\"consistency\":0.02,\"supervision\":0.0}}\n",
                p + 0.03
            ));
            if step % 100 == 0 {
                log.push_str(&format!(
                    "{{\"kind\":\"validation\",\"step\":{step},\"validation\":{{\"photometric\":{p},\"depth_abs_rel_median_scaled\":0.2,\"constant_abs_rel_median_scaled\":0.3,\"pose_ate\":0.01,\"zero_motion_ate\":0.1}}}}\n"
                ));
            }
        }
        // An interrupted run resumed from step 200: steps 210-300 logged twice.
        let resumed: String = log
            .lines()
            .filter(|l| l.contains("\"step\":2") || l.contains("\"step\":3"))
            .filter(|l| !l.contains("\"step\":20,") && !l.contains("\"step\":30,") && !l.contains("\"step\":200,"))
            .map(|l| format!("{l}\n"))
            .collect();
        log.push_str(&resumed);
        log.push_str("{\"kind\":\"tra");
        std::fs::write(dir.path().join("log.jsonl"), log).unwrap();
        write_run_plots(dir.path(), true).unwrap();
        let loss = svg_texts(&std::fs::read_to_string(dir.path().join("loss.svg")).unwrap());
        for label in ["photometric", "smoothness", "consistency", "step", "training loss", "loss (log scale)"] {
            assert!(loss.iter().any(|t| t == label), "{label} missing from loss.svg: {loss:?}");
        }
        // Supervision is zero throughout (unsupervised): not drawn.
        assert!(!loss.iter().any(|t| t == "supervision"));
        let val = svg_texts(&std::fs::read_to_string(dir.path().join("validation.svg")).unwrap());
        for label in ["constant depth", "zero motion", "snippet ATE (m)", "abs_rel (median-scaled)", "validation photometric error"] {
            assert!(val.iter().any(|t| t == label), "{label} missing from validation.svg: {val:?}");
        }
        assert!(dir.path().join("loss.png").exists() && dir.path().join("validation.png").exists());
        // Each step once, in order, after the resume.
        let (terms, val) = curves(&std::fs::read_to_string(dir.path().join("log.jsonl")).unwrap(), Path::new("log.jsonl"));
        for c in terms.iter().chain(&val) {
            assert!(c.windows(2).all(|w| w[0].0 < w[1].0), "{c:?}");
        }
        assert_eq!(terms[0].len(), 30);
        assert_eq!(val[0].len(), 3);
    }
}
