//! Reports laid out like the paper: Table 1 (depth and pose per dataset), Table 2
//! (novel view synthesis), Figure 1 (input, ground-truth depth, each model's depth) and
//! Figure 2 (each model's synthesised views), as Markdown and HTML with the images
//! beside them.

use std::path::{Path, PathBuf};

use burn::tensor::Device;

use crate::data::Loader;
use crate::error::{Error, Result};
use crate::eval::{SnippetEvaluation, upper_median};
use crate::infer::{SnippetBatch, predict, synthesize_view};
use crate::io::{ColourMap, DepthMap, colourize_depth, read_rgb, write_png_bytes, write_rgb};
use crate::model::GeoNetModel;

/// The images of one figure row (file names relative to the report's `figures/`).
#[derive(Debug, Clone, PartialEq)]
pub struct FigureRow {
    /// The reference frame.
    pub input: String,
    /// Its ground-truth depth (black where there is none).
    pub gt_depth: String,
    /// Each model's depth, median-scaled to the ground truth for display.
    pub depths: Vec<String>,
    /// The first neighbour frame.
    pub neighbour: String,
    /// The reference synthesised from the neighbour by each model.
    pub synths: Vec<String>,
}

/// One dataset's part of a report.
#[derive(Debug, Clone)]
pub struct ReportSection {
    /// The dataset's name.
    pub dataset: String,
    /// Each model's name and scores on it.
    pub evaluations: Vec<(String, SnippetEvaluation)>,
    /// Figure rows (a few samples spread over the dataset).
    pub figures: Vec<FigureRow>,
    /// The montage of Figure 1 (file name in `figures/`).
    pub figure1: String,
    /// The montage of Figure 2.
    pub figure2: String,
}

/// `s` as it appears in figure file names: ASCII letters and digits lower-cased, any
/// other character `-`.
pub fn slug(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect()
}

/// Writes the figure images of three samples spread over `loader`'s data into `dir`,
/// names prefixed with `prefix`.
pub fn write_figures(
    loader: &Loader,
    models: &[(&str, &GeoNetModel)],
    dir: &Path,
    prefix: &str,
    device: &Device,
) -> Result<Vec<FigureRow>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut rows = Vec::new();
    let spread = (loader.batches_per_epoch() / 3).max(1);
    for (k, batch) in loader.epoch(0).enumerate().step_by(spread).take(3) {
        let batch = batch?;
        let (n, h, w) = (batch.snippet_len, batch.height, batch.width);
        let r = n / 2;
        let gt = batch.depth_m.as_ref().map(|d| d[r * h * w..(r + 1) * h * w].to_vec()).unwrap_or_else(|| vec![0.0; h * w]);
        let valid: Vec<f32> = gt.iter().copied().filter(|d| *d > 0.0).collect();
        let lo = valid.iter().copied().fold(f32::MAX, f32::min).clamp(0.05, 10.0);
        let hi = valid.iter().copied().fold(0f32, f32::max).max(lo + 0.1);
        let name = |what: &str| format!("{prefix}sample{k}_{what}.png");
        let reference = batch.frame_image(0, r);
        let neighbour = batch.frame_image(0, 0);
        write_rgb(&dir.join(name("input")), &reference.data, w, h)?;
        write_rgb(&dir.join(name("neighbour")), &neighbour.data, w, h)?;
        write_png_bytes(&dir.join(name("gt_depth")), &colourize_depth(&gt, lo, hi, ColourMap::Magma), w, h, 3)?;
        let tb = SnippetBatch::from_batch(&batch, true, device);
        let mut row =
            FigureRow { input: name("input"), gt_depth: name("gt_depth"), depths: vec![], neighbour: name("neighbour"), synths: vec![] };
        for (label, model) in models {
            let label = slug(label);
            let p = predict(model, &tb.frames);
            let depth: Vec<f32> = p.disps[0][r].clone().recip().into_data().try_into_vec_as::<f32>().expect("float data");
            let depth = depth[..h * w].to_vec();
            let mut pd: Vec<f32> = gt.iter().zip(&depth).filter(|(g, _)| **g > 0.0).map(|(_, d)| *d).collect();
            let mut gd = valid.clone();
            let scale = if pd.is_empty() { 1.0 } else { upper_median(&mut gd) / upper_median(&mut pd) };
            let shown: Vec<f32> = depth.iter().map(|d| d * scale).collect();
            let (lo_p, hi_p) = if valid.is_empty() { (0.05, 10.0) } else { (lo, hi) };
            write_png_bytes(&dir.join(name(&format!("{label}_depth"))), &colourize_depth(&shown, lo_p, hi_p, ColourMap::Magma), w, h, 3)?;
            row.depths.push(name(&format!("{label}_depth")));
            let pose: Vec<f64> = p.pose_vecs.clone().slice([0..1, 0..1, 0..6]).into_data().try_into_vec_as::<f64>().expect("float data");
            let pose: [f64; 6] = pose.try_into().expect("6 values");
            let (img, _) = synthesize_view(&neighbour, &DepthMap { width: w, height: h, data_m: depth }, &pose, &batch.intrinsics[0]);
            write_rgb(&dir.join(name(&format!("{label}_synth"))), &img, w, h)?;
            row.synths.push(name(&format!("{label}_synth")));
        }
        rows.push(row);
    }
    Ok(rows)
}

/// Tiles images (rows of file names in `dir`) into one picture, each scaled up 3x, under
/// a strip of column `titles` (none when empty).
pub fn write_montage(dir: &Path, rows: &[Vec<String>], titles: &[String], out: &Path) -> Result<()> {
    const SCALE: usize = 3;
    const GAP: usize = 4;
    const TITLE: usize = 24;
    let first = read_rgb(&dir.join(&rows[0][0]))?;
    let (tw, th) = (first.width * SCALE, first.height * SCALE);
    let cols = rows.iter().map(|r| r.len()).max().unwrap_or(1);
    let top = if titles.is_empty() { 0 } else { TITLE };
    let (w, h) = (cols * (tw + GAP) - GAP, top + rows.len() * (th + GAP) - GAP);
    let mut bytes = vec![255u8; w * h * 3];
    for (r, row) in rows.iter().enumerate() {
        for (c, file) in row.iter().enumerate() {
            let img = read_rgb(&dir.join(file))?;
            let n = img.width * img.height;
            for y in 0..th.min(img.height * SCALE) {
                for x in 0..tw.min(img.width * SCALE) {
                    let src = (y / SCALE) * img.width + x / SCALE;
                    let dst = ((top + r * (th + GAP) + y) * w + c * (tw + GAP) + x) * 3;
                    for ch in 0..3 {
                        bytes[dst + ch] = (img.data[ch * n + src] * 255.0).round() as u8;
                    }
                }
            }
        }
    }
    if !titles.is_empty() {
        let columns: Vec<(String, u32, u32)> =
            titles.iter().enumerate().map(|(c, t)| (t.clone(), (c * (tw + GAP)) as u32, (c * (tw + GAP) + tw) as u32)).collect();
        crate::io::draw_column_titles(&mut bytes, w as u32, h as u32, &columns, 5, 15)
            .map_err(|e| Error::format(out, format!("could not draw the column titles: {e}")))?;
    }
    write_png_bytes(out, &bytes, w, h, 3)
}

/// Evaluated models on one dataset with its figures written into `<out>/figures/`.
pub fn build_section(
    dataset: &str,
    loader: &Loader,
    models: &[(&str, &GeoNetModel)],
    evaluations: &[SnippetEvaluation],
    out: &Path,
    prefix: &str,
    device: &Device,
) -> Result<ReportSection> {
    let dir = out.join("figures");
    let figures = write_figures(loader, models, &dir, prefix, device)?;
    let fig1: Vec<Vec<String>> = figures.iter().map(|f| [vec![f.input.clone(), f.gt_depth.clone()], f.depths.clone()].concat()).collect();
    let fig2: Vec<Vec<String>> = figures.iter().map(|f| [vec![f.input.clone(), f.neighbour.clone()], f.synths.clone()].concat()).collect();
    let (figure1, figure2) = (format!("{prefix}figure1.png"), format!("{prefix}figure2.png"));
    let names: Vec<String> = models.iter().map(|(n, _)| n.to_string()).collect();
    let titles = |a: &str, b: &str| [vec![a.to_string(), b.to_string()], names.clone()].concat();
    write_montage(&dir, &fig1, &titles("input", "ground truth"), &dir.join(&figure1))?;
    write_montage(&dir, &fig2, &titles("reference", "neighbour"), &dir.join(&figure2))?;
    Ok(ReportSection {
        dataset: dataset.to_string(),
        evaluations: models.iter().map(|(n, _)| n.to_string()).zip(evaluations.iter().cloned()).collect(),
        figures,
        figure1,
        figure2,
    })
}

fn fmt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "-".to_string(),
    }
}

/// `+12%` style: the fraction of the constant predictor's median-scaled abs_rel that a
/// model removes.
fn gain(model: Option<f64>, baseline: Option<f64>) -> String {
    match (model, baseline) {
        (Some(m), Some(b)) if b > 0.0 => format!("{:+.0}%", 100.0 * crate::eval::improvement(m, b)),
        _ => "-".to_string(),
    }
}

/// The tables of a section as (header, rows) pairs: Table 1 (with the constant-depth,
/// zero-motion baseline as its first row and the mean depth map's next, where scored)
/// then Table 2.
fn tables(section: &ReportSection) -> [(Vec<&'static str>, Vec<Vec<String>>); 2] {
    let base = section.evaluations.first().map(|(_, e)| e);
    let base_abs_rel = base.and_then(|e| e.constant_median_scaled.map(|m| m.abs_rel));
    let mut t1: Vec<Vec<String>> = base
        .filter(|e| e.constant_median_scaled.is_some() || e.zero_motion_ate.is_some())
        .map(|e| {
            vec![
                "constant depth, zero motion (baseline)".to_string(),
                fmt(e.constant_metric.map(|m| m.rmse), 3),
                fmt(e.constant_median_scaled.map(|m| m.rmse), 3),
                fmt(e.constant_median_scaled.map(|m| m.abs_rel), 3),
                "0%".to_string(),
                fmt(e.constant_median_scaled.map(|m| m.a1), 3),
                fmt(e.zero_motion_ate, 4),
                "-".to_string(),
                fmt(e.zero_motion_rotation_error_deg, 2),
            ]
        })
        .into_iter()
        .collect();
    // The mean depth map (one map for every frame), where it was scored.
    if let Some((e, scaled)) = base.and_then(|e| Some((e, e.mean_map_median_scaled?))) {
        t1.push(vec![
            "mean depth map (training frames' per-pixel mean)".to_string(),
            fmt(e.mean_map_metric.map(|m| m.rmse), 3),
            fmt(Some(scaled.rmse), 3),
            fmt(Some(scaled.abs_rel), 3),
            gain(Some(scaled.abs_rel), base_abs_rel),
            fmt(Some(scaled.a1), 3),
            "-".to_string(),
            "-".to_string(),
            "-".to_string(),
        ]);
    }
    t1.extend(section.evaluations.iter().map(|(name, e)| {
        let abs_rel = e.depth_median_scaled.map(|m| m.abs_rel);
        vec![
            name.clone(),
            fmt(e.depth_metric.map(|m| m.rmse), 3),
            fmt(e.depth_median_scaled.map(|m| m.rmse), 3),
            fmt(abs_rel, 3),
            gain(abs_rel, base_abs_rel),
            fmt(e.depth_median_scaled.map(|m| m.a1), 3),
            fmt(e.ate_mean, 4),
            fmt(e.ate_std, 4),
            fmt(e.rotation_error_deg, 2),
        ]
    }));
    let mut t2: Vec<Vec<String>> = base
        .filter(|e| e.no_warp_recon_rmse.is_some())
        .map(|e| {
            vec![
                "no warp; constant depth (baseline)".to_string(),
                fmt(e.no_warp_recon_rmse, 2),
                fmt(e.no_warp_recon_ssim, 4),
                fmt(e.constant_recon_rmse_recorded_poses, 2),
            ]
        })
        .into_iter()
        .collect();
    t2.extend(
        section.evaluations.iter().map(|(name, e)| {
            vec![name.clone(), fmt(Some(e.recon_rmse), 2), fmt(Some(e.recon_ssim), 4), fmt(e.recon_rmse_recorded_poses, 2)]
        }),
    );
    [
        (
            vec![
                "model",
                "depth RMSE (m)",
                "depth RMSE, median-scaled (m)",
                "abs_rel (median-scaled)",
                "abs_rel gain over constant",
                "delta<1.25 (median-scaled)",
                "pose ATE (m)",
                "ATE std",
                "rotation error (deg)",
            ],
            t1,
        ),
        (vec!["model", "reconstruction RMSE (0-255)", "SSIM", "RMSE, depth with the recorded poses"], t2),
    ]
}

/// Renders the report as Markdown.
pub fn render_markdown(title: &str, intro: &str, sections: &[ReportSection]) -> String {
    let mut s = format!("# {title}\n\n{intro}\n\n");
    for sec in sections {
        let [t1, t2] = tables(sec);
        let table = |s: &mut String, (header, rows): (Vec<&str>, Vec<Vec<String>>)| {
            s.push_str(&format!("| {} |\n|{}\n", header.join(" | "), "---|".repeat(header.len())));
            for r in rows {
                s.push_str(&format!("| {} |\n", r.join(" | ")));
            }
            s.push('\n');
        };
        s.push_str(&format!("## {}\n\n### Table 1: depth and pose\n\n", sec.dataset));
        table(&mut s, t1);
        let e = &sec.evaluations[0].1;
        s.push_str(&format!(
            "{} reference frames with depth, {} snippets with poses; depth capped to 0.1-10 m.",
            e.depth_count, e.pose_count
        ));
        s.push_str(&match e.constant_depth_m {
            Some(c) => format!(" The baseline predicts one depth everywhere ({c:.3} m, the training split's mean, for the metric RMSE; median-scaled, each frame's median) and no camera motion; the gain column is the share of its median-scaled abs_rel a model removes.\n\n"),
            None => " The baseline predicts one depth everywhere (median-scaled: each frame's median) and no camera motion.\n\n".to_string(),
        });
        s.push_str("### Table 2: novel view synthesis\n\nEach neighbour warped into its reference frame with the model's depth and pose; over the valid pixels. The baseline compares each neighbour with its reference as it is, over all pixels: a model that does worse has learned geometry that does not hold on these frames.\n\n");
        table(&mut s, t2);
        let names: Vec<&str> = sec.evaluations.iter().map(|(n, _)| n.as_str()).collect();
        s.push_str(&format!(
            "### Figure 1: input, ground truth, {} (depth median-scaled to the ground truth for display)\n\n![Figure 1](figures/{})\n\n",
            names.join(", "),
            sec.figure1
        ));
        s.push_str(&format!(
            "### Figure 2: reference, neighbour, the reference synthesised by {}\n\n![Figure 2](figures/{})\n\n",
            names.join(", "),
            sec.figure2
        ));
    }
    s
}

/// Renders the report as a self-contained HTML page (images referenced from `figures/`):
/// the Markdown of [`render_markdown`] converted by `pulldown-cmark` (tables, code
/// spans and emphasis as the Markdown shows them), in a page with a small stylesheet.
pub fn render_html(title: &str, intro: &str, sections: &[ReportSection]) -> String {
    let md = render_markdown(title, intro, sections);
    let mut body = String::new();
    // Names and the intro come from users: raw HTML in them is shown as text.
    let events = pulldown_cmark::Parser::new_ext(&md, pulldown_cmark::Options::ENABLE_TABLES).map(|e| match e {
        pulldown_cmark::Event::Html(t) | pulldown_cmark::Event::InlineHtml(t) => pulldown_cmark::Event::Text(t),
        e => e,
    });
    pulldown_cmark::html::push_html(&mut body, events);
    let escaped = title.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
    format!(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{escaped}</title>\n<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}}\
         table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:4px 8px}}td{{text-align:right}}td:first-child{{text-align:left}}\
         code{{background:#f3f3f3;padding:0 3px}}img{{max-width:100%;image-rendering:pixelated}}</style></head><body>\n{body}</body></html>\n"
    )
}

/// `report`'s job: each named checkpoint (inference networks; all of one snippet length
/// and input size) on split `split` of each named prepared dataset, scored beside the
/// constant predictor at default depth ranges (0.1-10 m), one section per dataset with
/// its figures under `<out>/figures/`, written as `<out>/report.md` and `report.html`.
/// Returns the Markdown path.
pub fn report_checkpoints(
    models: &[(String, PathBuf)],
    datasets: &[(String, PathBuf)],
    split: &str,
    out: &Path,
    title: &str,
    device: &Device,
) -> Result<PathBuf> {
    use burn::module::Module;
    let mut loaded = Vec::new();
    for (name, path) in models {
        let (model, meta) = crate::model::load_checkpoint(path, device, None)?;
        loaded.push((name.as_str(), path, model.valid(), meta));
    }
    let Some(first) = loaded.first().map(|m| m.3.model.clone()) else {
        return Err(Error::invalid("--model", "no model to report"));
    };
    for (name, path, _, meta) in &loaded[1..] {
        let m = &meta.model;
        if (m.snippet_len, m.height, m.width) != (first.snippet_len, first.height, first.width) {
            return Err(Error::format(
                path,
                format!(
                    "model {name} takes {}-frame snippets at {}x{}, the first model {}-frame at {}x{}: report models on one input size",
                    m.snippet_len, m.height, m.width, first.snippet_len, first.height, first.width
                ),
            ));
        }
    }
    let named: Vec<(&str, &GeoNetModel)> = loaded.iter().map(|(n, _, m, _)| (*n, m)).collect();
    let options = crate::eval::DepthEvalOptions::default();
    let mut sections = Vec::new();
    for (i, (name, dir)) in datasets.iter().enumerate() {
        let (loader, constant) = crate::eval::evaluation_loader(dir, split, first.snippet_len, [first.height, first.width], &options)?;
        let mean_map = if split == "train" {
            (None, None)
        } else {
            crate::eval::score_mean_map_of(dir, first.snippet_len, &options, [first.height, first.width], &loader)?
        };
        let evals = named
            .iter()
            .map(|(_, m)| {
                let mut e = crate::eval::evaluate_snippets(m, &loader, &options, constant, device)?;
                (e.mean_map_metric, e.mean_map_median_scaled) = mean_map;
                Ok(e)
            })
            .collect::<Result<Vec<_>>>()?;
        eprintln!("evaluated {} model(s) on {name}", named.len());
        sections.push(build_section(name, &loader, &named, &evals, out, &format!("d{i}_"), device)?);
    }
    let described: Vec<String> =
        loaded.iter().map(|(n, p, _, meta)| format!("{n} (`{}`, {} steps, {})", p.display(), meta.step, meta.training_mode)).collect();
    let intro = format!("Models: {}. Split: {split}.", described.join("; "));
    write_report(out, title, &intro, &sections)
}

/// Writes `<out>/report.md` and `<out>/report.html` atomically; returns the Markdown path.
pub fn write_report(out: &Path, title: &str, intro: &str, sections: &[ReportSection]) -> Result<PathBuf> {
    let md = out.join("report.md");
    crate::io::write_atomic(&md, |w| w.write_all(render_markdown(title, intro, sections).as_bytes()))?;
    crate::io::write_atomic(&out.join("report.html"), |w| w.write_all(render_html(title, intro, sections).as_bytes()))?;
    Ok(md)
}
