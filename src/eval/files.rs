//! Evaluation of depth maps and trajectories stored in files, so that any method's
//! outputs can be scored (`indoor-geonet eval depth|pose`).

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use super::{
    DepthEvalOptions, DepthMetrics, TrajectoryScores, depth_metrics, mean_metrics, pair_by_timestamp, score_trajectory, snippet_ate,
    snippet_positions_from_gt,
};
use crate::error::{Error, Result};
use crate::io::{DepthMap, read_depth_npy, read_depth_png, read_npy_f32};

/// Evaluation crops, as fractions of the image (rows, then columns).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Crop {
    /// The whole image.
    #[default]
    None,
    /// Garg et al.'s KITTI crop: rows 0.4081-0.9919, columns 0.0359-0.9641.
    Garg,
    /// Eigen et al.'s NYU crop: rows 45-471, columns 41-601 of 480x640, scaled.
    EigenNyu,
}

impl Crop {
    /// The kept window `(row0, row1, col0, col1)` (half-open) of an `h x w` image.
    pub fn window(&self, h: usize, w: usize) -> (usize, usize, usize, usize) {
        let f = |a: f64, n: usize| ((a * n as f64) as usize).min(n);
        match self {
            Crop::None => (0, h, 0, w),
            Crop::Garg => (f(0.408_108_11, h), f(0.991_891_89, h), f(0.035_947_71, w), f(0.964_052_29, w)),
            Crop::EigenNyu => (f(45.0 / 480.0, h), f(471.0 / 480.0, h), f(41.0 / 640.0, w), f(601.0 / 640.0, w)),
        }
    }
}

/// Depth maps in metres, one per image; sizes may differ between images (KITTI's
/// dates do).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthStack {
    /// The maps, in order.
    pub maps: Vec<DepthMap>,
    /// Where each map came from, for messages.
    pub sources: Vec<String>,
}

/// Reads depth maps: a float `.npy` of shape `[N, H, W]` or `[H, W]` in metres, or a
/// folder of 16-bit PNGs (`png_units_per_m` units per metre) or of float32 `[H, W]`
/// `.npy` files (what `predict --outputs npy` writes), in name order. In a folder,
/// `*_color.png` files (`predict`'s colour maps) are skipped, and where `.npy` and
/// `.png` maps lie side by side the `.npy` ones are read.
pub fn read_depth_stack(path: &Path, png_units_per_m: f64) -> Result<DepthStack> {
    if path.is_dir() {
        let is = |f: &Path, ext: &str| f.extension().is_some_and(|e| e.eq_ignore_ascii_case(ext));
        // `predict`'s colour maps are images, not depth.
        let mut files: Vec<PathBuf> = crate::io::list_files(path, &["png", "npy"])?
            .into_iter()
            .filter(|f| !f.file_stem().is_some_and(|s| s.to_string_lossy().ends_with("_color")))
            .collect();
        let has_npy = files.iter().any(|f| is(f, "npy"));
        if has_npy && files.iter().any(|f| is(f, "png")) {
            // `predict --outputs npy,png16`: the float metres, not their millimetre copy.
            eprintln!("note: {} holds .npy and .png depth maps: scoring the .npy ones", path.display());
            files.retain(|f| is(f, "npy"));
        }
        if files.is_empty() {
            return Err(Error::format(path, "no .png or .npy depth maps here"));
        }
        let maps =
            files.iter().map(|f| if has_npy { read_depth_npy(f) } else { read_depth_png(f, png_units_per_m) }).collect::<Result<_>>()?;
        return Ok(DepthStack { maps, sources: files.iter().map(|f| f.display().to_string()).collect() });
    }
    let (shape, data_m) = read_npy_f32(path)?;
    let (count, height, width) = match shape.as_slice() {
        [h, w] => (1, *h, *w),
        [n, h, w] => (*n, *h, *w),
        _ => return Err(Error::format(path, format!("expected an array of shape [N, H, W] or [H, W], found {shape:?}"))),
    };
    if count == 0 || height == 0 || width == 0 {
        return Err(Error::format(path, format!("the array is empty (shape {shape:?})")));
    }
    let maps = data_m.chunks_exact(height * width).map(|c| DepthMap { width, height, data_m: c.to_vec() }).collect();
    let sources = (0..count).map(|i| format!("{}[{i}]", path.display())).collect();
    Ok(DepthStack { maps, sources })
}

/// Pairs two folders' depth maps by file name (stems equal once a `_depth` suffix,
/// which `predict` adds to its PNGs, is dropped): `gt` reordered to `pred`'s order, for
/// [`evaluate_depth_files`]. Errors: a prediction without its ground truth, a
/// ground-truth map without its prediction. Both stacks must come from folders.
pub fn pair_by_name(pred: &DepthStack, gt: DepthStack, pred_dir: &Path, gt_dir: &Path) -> Result<DepthStack> {
    let stem = |s: &String| -> String {
        let stem = Path::new(s).file_stem().map(|x| x.to_string_lossy().into_owned()).unwrap_or_default();
        stem.strip_suffix("_depth").map(str::to_string).unwrap_or(stem)
    };
    for (sources, dir) in [(&pred.sources, pred_dir), (&gt.sources, gt_dir)] {
        let mut seen = std::collections::HashMap::new();
        for s in sources {
            if let Some(other) = seen.insert(stem(s), s) {
                return Err(Error::format(dir, format!("{other} and {s} pair with the same name {:?}: keep one", stem(s))));
            }
        }
    }
    let mut by_stem: std::collections::HashMap<String, (DepthMap, String)> =
        gt.maps.into_iter().zip(gt.sources).map(|(m, s)| (stem(&s), (m, s))).collect();
    let mut paired = DepthStack { maps: Vec::new(), sources: Vec::new() };
    for s in &pred.sources {
        let Some((m, source)) = by_stem.remove(&stem(s)) else {
            let n = stem(s);
            return Err(Error::format(
                pred_dir,
                format!(
                    "{s} has no ground truth named {n}.png, {n}_depth.png or .npy in {}: folders are paired by file name",
                    gt_dir.display()
                ),
            ));
        };
        paired.maps.push(m);
        paired.sources.push(source);
    }
    if let Some((_, source)) = by_stem.values().next() {
        return Err(Error::format(
            gt_dir,
            format!("{source} has no prediction in {}: folders are paired by file name", pred_dir.display()),
        ));
    }
    Ok(paired)
}

/// The result of [`evaluate_depth_files`]; serialised as one object, the metrics'
/// fields beside `count` and `skipped` (`eval depth --json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DepthFileReport {
    /// Mean of the per-image metrics.
    #[serde(flatten)]
    pub metrics: DepthMetrics,
    /// Images with at least one valid pixel.
    pub count: usize,
    /// The ground-truth maps skipped because no pixel of theirs is valid within the
    /// depth range and crop (their sources, in order).
    pub skipped: Vec<String>,
}

/// `eval depth`: the depth maps at `pred` scored against those at `gt` (each a `.npy`
/// stack or map, or a folder of maps as [`read_depth_stack`] reads them; two folders
/// are paired by file name, [`pair_by_name`]), PNGs at `png_units_per_m`, with a
/// warning naming the ground-truth maps that have no valid pixel.
pub fn evaluate_depth_paths(
    pred: &Path,
    gt: &Path,
    png_units_per_m: f64,
    options: &DepthEvalOptions,
    crop: Crop,
) -> Result<DepthFileReport> {
    options.validate()?;
    crate::io::check_units_per_m("--png-scale", png_units_per_m)?;
    let p = read_depth_stack(pred, png_units_per_m)?;
    let mut g = read_depth_stack(gt, png_units_per_m)?;
    if pred.is_dir() && gt.is_dir() {
        g = pair_by_name(&p, g, pred, gt)?;
    }
    let report = evaluate_depth_files(&p, &g, options, crop, pred)?;
    if !report.skipped.is_empty() {
        let shown: Vec<&str> = report.skipped.iter().take(5).map(String::as_str).collect();
        let more = if report.skipped.len() > 5 { format!(" and {} more", report.skipped.len() - 5) } else { String::new() };
        eprintln!(
            "warning: {} ground-truth map(s) have no valid pixel within {}-{} m and the crop, and were skipped: {}{more}",
            report.skipped.len(),
            options.min_depth_m,
            options.max_depth_m,
            shown.join(", ")
        );
    }
    Ok(report)
}

/// Scores predictions against ground truth image by image (predictions of another
/// size are resized to the ground truth's: area when shrinking, linear when
/// enlarging), within `crop`.
pub fn evaluate_depth_files(
    pred: &DepthStack,
    gt: &DepthStack,
    options: &DepthEvalOptions,
    crop: Crop,
    pred_path: &Path,
) -> Result<DepthFileReport> {
    if pred.maps.len() != gt.maps.len() {
        return Err(Error::format(pred_path, format!("{} predictions for {} ground-truth maps", pred.maps.len(), gt.maps.len())));
    }
    let mut per_image = Vec::new();
    let mut skipped = Vec::new();
    for (i, (pm, gm)) in pred.maps.iter().zip(&gt.maps).enumerate() {
        let (h, w) = (gm.height, gm.width);
        let (r0, r1, c0, c1) = crop.window(h, w);
        if pm.data_m.iter().all(|v| !v.is_finite()) {
            return Err(Error::format(pred_path, format!("prediction {} has no finite value", pred.sources[i])));
        }
        let p = if (pm.height, pm.width) == (h, w) {
            pm.data_m.clone()
        } else {
            crate::data::resize_rgb_area(&pm.data_m, 1, pm.width, pm.height, w, h)
        };
        let g = &gm.data_m;
        let (mut pc, mut gc) = (Vec::new(), Vec::new());
        for r in r0..r1 {
            pc.extend_from_slice(&p[r * w + c0..r * w + c1]);
            gc.extend_from_slice(&g[r * w + c0..r * w + c1]);
        }
        match depth_metrics(&pc, &gc, options) {
            Some(m) => per_image.push(m),
            None => skipped.push(gt.sources[i].clone()),
        }
    }
    let metrics = mean_metrics(&per_image)
        .ok_or_else(|| Error::format(pred_path, "no image has a valid ground-truth pixel within the depth range and crop"))?;
    Ok(DepthFileReport { metrics, count: per_image.len(), skipped })
}

/// Reads a TUM trajectory file (`timestamp tx ty tz qx qy qz qw` per line, `#` comments).
pub fn read_tum_trajectory(path: &Path) -> Result<Vec<(f64, Matrix4<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        out.push(crate::data::parse_pose_line(t, path, i + 1)?);
    }
    if out.is_empty() {
        return Err(Error::format(path, "the trajectory file has no poses"));
    }
    Ok(out)
}

/// Scores the TUM trajectory file `pred` against the TUM file `gt` (both
/// camera-to-world), poses paired by nearest timestamp within 20 ms: ATE after sim(3)
/// alignment (SE(3) where `!with_scale`: metric predictions) and RPE over `delta`
/// frames. Errors where fewer than 3 poses pair.
pub fn evaluate_trajectory_files(pred: &Path, gt: &Path, with_scale: bool, delta: usize) -> Result<TrajectoryScores> {
    if delta == 0 {
        return Err(Error::invalid("--delta", "must be at least 1 (poses between the two ends of each relative motion)"));
    }
    let (p, g) = pair_by_timestamp(&read_tum_trajectory(pred)?, &read_tum_trajectory(gt)?, 0.02);
    if p.len() < 3 {
        return Err(Error::format(pred, format!("only {} poses pair with the ground truth within 20 ms; at least 3 are needed", p.len())));
    }
    score_paired_trajectory(&p, &g, with_scale, delta)
}

/// [`score_trajectory`] of poses already paired (camera-to-world, `pred[i]` with
/// `gt[i]`), after the checks `eval trajectory` makes: as many predictions as ground
/// truth, at least 3 of them, every entry finite, and `1 <= delta < len`.
pub fn score_paired_trajectory(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], with_scale: bool, delta: usize) -> Result<TrajectoryScores> {
    if delta == 0 {
        return Err(Error::invalid("--delta", "must be at least 1 (poses between the two ends of each relative motion)"));
    }
    if pred.len() != gt.len() {
        return Err(Error::invalid("trajectory", format!("{} predicted poses for {} ground-truth poses", pred.len(), gt.len())));
    }
    if pred.len() < 3 {
        return Err(Error::invalid("trajectory", format!("{} poses: at least 3 are needed (a sim(3) alignment fits any two)", pred.len())));
    }
    for (side, poses) in [("predicted", pred), ("ground-truth", gt)] {
        if let Some(i) = poses.iter().position(|m| m.iter().any(|v| !v.is_finite())) {
            return Err(Error::invalid("trajectory", format!("{side} pose {i} has a non-finite entry")));
        }
    }
    if delta >= pred.len() {
        return Err(Error::invalid("--delta", format!("{delta} needs more than {delta} paired poses, found {}", pred.len())));
    }
    Ok(score_trajectory(pred, gt, with_scale, delta))
}

/// The snippet pose scores of [`evaluate_pose_files`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PoseFileReport {
    /// Mean snippet ATE.
    pub ate_mean: f64,
    /// Population standard deviation of the snippet ATE.
    pub ate_std: f64,
    /// Snippets scored.
    pub count: usize,
    /// Mean rotation error of each frame relative to the first, degrees.
    pub rot_err_deg: f64,
}

/// Pairs the TUM files of two folders by file name and scores each snippet with
/// SfMLearner's ATE (positions relative to the first frame, prediction scaled).
pub fn evaluate_pose_files(pred_dir: &Path, gt_dir: &Path) -> Result<PoseFileReport> {
    let list = |d: &Path| -> Result<Vec<String>> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .map_err(|e| Error::io(d, e))?
            .flatten()
            .filter(|e| e.path().is_file())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .filter(|n| !n.starts_with('.'))
            .collect();
        v.sort();
        Ok(v)
    };
    let (pred_files, gt_files) = (list(pred_dir)?, list(gt_dir)?);
    if pred_files.is_empty() {
        return Err(Error::format(pred_dir, "no trajectory files"));
    }
    if let Some(unpaired) = pred_files.iter().find(|n| !gt_files.contains(n)) {
        return Err(Error::format(pred_dir.join(unpaired), format!("no ground truth of the same name in {}", gt_dir.display())));
    }
    let (mut ates, mut rot) = (Vec::new(), Vec::new());
    for name in &pred_files {
        let (pp, gp) = (pred_dir.join(name), gt_dir.join(name));
        let pred = read_tum_trajectory(&pp)?;
        let gt = read_tum_trajectory(&gp)?;
        if pred.len() != gt.len() {
            return Err(Error::format(&pp, format!("{} poses, the ground truth has {}", pred.len(), gt.len())));
        }
        if pred.len() < 2 {
            // Positions relative to the first frame: one pose has no motion to score.
            return Err(Error::format(&pp, format!("{} pose: a snippet needs at least 2 to score", pred.len())));
        }
        let pm: Vec<Matrix4<f64>> = pred.iter().map(|p| p.1).collect();
        let gm: Vec<Matrix4<f64>> = gt.iter().map(|p| p.1).collect();
        ates.push(snippet_ate(&snippet_positions_from_gt(&pm), &snippet_positions_from_gt(&gm)));
        let (p0, g0) = (pm[0].try_inverse().expect("rigid"), gm[0].try_inverse().expect("rigid"));
        for (p, g) in pm.iter().zip(&gm).skip(1) {
            let rel = (g0 * g).fixed_view::<3, 3>(0, 0).transpose() * (p0 * p).fixed_view::<3, 3>(0, 0);
            let cos = ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
            rot.push(cos.acos().to_degrees());
        }
    }
    let n = ates.len() as f64;
    let mean = ates.iter().sum::<f64>() / n;
    let std = (ates.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n).sqrt();
    let rot_err_deg = if rot.is_empty() { 0.0 } else { rot.iter().sum::<f64>() / rot.len() as f64 };
    Ok(PoseFileReport { ate_mean: mean, ate_std: std, count: ates.len(), rot_err_deg })
}
