//! Labelled charts (loss curves, validation curves, trajectories) as PNG or SVG, drawn
//! by `plotters` with a font embedded in the binary (DejaVu Sans, `assets/fonts/`, its
//! licence beside it), so text renders the same on every machine without a system font
//! library.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

use crate::error::{Error, Result};

/// DejaVu Sans (Bitstream Vera licence, `assets/fonts/DejaVuSans-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
/// The family name every chart's text uses.
const FAMILY: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded file is a valid TrueType font: a failure here is a build defect.
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| ()).expect("the embedded font parses");
    });
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stroke {
    /// A solid line, 2 px.
    Line,
    /// A thin line in the colour mixed 70% with white: the raw values under a smoothed
    /// line of the same colour.
    Faint,
    /// A dashed line, 2 px (baselines).
    Dashed,
}

/// One curve of a [`Chart`].
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend entry; `None` draws the series without one.
    pub label: Option<String>,
    /// RGB colour.
    pub colour: [u8; 3],
    /// Points `(x, y)` in the chart's units; non-finite points (and, on a log axis,
    /// values <= 0) are skipped.
    pub points: Vec<(f64, f64)>,
    /// How it is drawn.
    pub stroke: Stroke,
}

impl Series {
    /// A labelled solid line.
    pub fn line(label: impl Into<String>, colour: [u8; 3], points: Vec<(f64, f64)>) -> Self {
        Self { label: Some(label.into()), colour, points, stroke: Stroke::Line }
    }

    /// A labelled dashed line (a baseline).
    pub fn dashed(label: impl Into<String>, colour: [u8; 3], points: Vec<(f64, f64)>) -> Self {
        Self { stroke: Stroke::Dashed, ..Self::line(label, colour, points) }
    }
}

/// A chart: title, axis labels and series.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Chart {
    /// Caption above the plot.
    pub title: String,
    /// The x axis' label (with its unit).
    pub x_label: String,
    /// The y axis' label (with its unit).
    pub y_label: String,
    /// A logarithmic y axis.
    pub log_y: bool,
    /// One scale for both axes (trajectories seen from above).
    pub equal_aspect: bool,
    /// The curves, drawn in order (later ones on top).
    pub series: Vec<Series>,
}

/// `points` smoothed by a centred moving average over `window` points (shrinking at
/// the ends), for noisy per-step values; `window <= 1` returns them unchanged.
pub fn smoothed(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let half = window / 2;
    if half == 0 {
        return points.to_vec();
    }
    (0..points.len())
        .map(|i| {
            let (a, b) = (i.saturating_sub(half), (i + half + 1).min(points.len()));
            let finite: Vec<f64> = points[a..b].iter().map(|p| p.1).filter(|v| v.is_finite()).collect();
            let mean = if finite.is_empty() { f64::NAN } else { finite.iter().sum::<f64>() / finite.len() as f64 };
            (points[i].0, mean)
        })
        .collect()
}

/// A moving-average window for `n` per-step values: about a twentieth of them, odd.
pub fn smoothing_window(n: usize) -> usize {
    (n / 20) | 1
}

/// Writes `charts` side by side (one row) to `path`: SVG when its extension is `svg`,
/// else an RGB PNG; `width` x `height` pixels in all. Written atomically.
pub fn write_charts(path: &Path, charts: &[Chart], width: u32, height: u32) -> Result<()> {
    let is_svg = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("svg"));
    let fail = |e: String| Error::format(path, format!("could not draw the chart: {e}"));
    if is_svg {
        let svg = render_svg(charts, width, height).map_err(fail)?;
        super::write_atomic(path, |w| w.write_all(svg.as_bytes()))
    } else {
        let rgb = render_rgb(charts, width, height).map_err(fail)?;
        super::write_png_bytes(path, &rgb, width as usize, height as usize, 3)
    }
}

/// Writes one chart ([`write_charts`]).
pub fn write_chart(path: &Path, chart: &Chart, width: u32, height: u32) -> Result<()> {
    write_charts(path, std::slice::from_ref(chart), width, height)
}

/// `charts` side by side as an SVG document (text as `<text>` elements).
pub fn render_svg(charts: &[Chart], width: u32, height: u32) -> std::result::Result<String, String> {
    register_font();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        draw_all(&root, charts).map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// `charts` side by side as RGB bytes, row-major, `width * height * 3`.
pub fn render_rgb(charts: &[Chart], width: u32, height: u32) -> std::result::Result<Vec<u8>, String> {
    register_font();
    let mut rgb = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        draw_all(&root, charts).map_err(|e| e.to_string())?;
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(rgb)
}

/// The text of every `<text>` element of an SVG that [`render_svg`] wrote, trimmed,
/// in document order (for checks that a chart is labelled).
pub fn svg_texts(svg: &str) -> Vec<String> {
    svg.split("<text").skip(1).filter_map(|t| Some(t.split_once('>')?.1.split_once("</text>")?.0.trim().to_string())).collect()
}

/// Draws `text` centred in each `(x0, x1)` column at height `y` (pixels from the top)
/// into the RGB image `rgb` (`width` x `height`), `size` px high: the column titles of
/// the report's figures.
pub fn draw_column_titles(
    rgb: &mut [u8],
    width: u32,
    height: u32,
    titles: &[(String, u32, u32)],
    y: i32,
    size: u32,
) -> std::result::Result<(), String> {
    register_font();
    let root = BitMapBackend::with_buffer(rgb, (width, height)).into_drawing_area();
    for (text, x0, x1) in titles {
        let style = TextStyle::from((FAMILY, size).into_font()).color(&BLACK);
        let (tw, _) = root.estimate_text_size(text, &style).map_err(|e| e.to_string())?;
        let x = (*x0 as i32 + *x1 as i32 - tw as i32) / 2;
        root.draw_text(text, &style, (x.max(*x0 as i32), y)).map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

type DrawResult<DB> = std::result::Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

fn draw_all<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, charts: &[Chart]) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, charts.len().max(1)));
    for (panel, chart) in panels.iter().zip(charts) {
        draw_chart(panel, chart)?;
    }
    Ok(())
}

/// The finite points of `chart` (positive y only on a log axis).
fn usable(chart: &Chart, s: &Series) -> Vec<(f64, f64)> {
    s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite() && (!chart.log_y || *y > 0.0)).collect()
}

fn draw_chart<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, chart: &Chart) -> DrawResult<DB> {
    let all: Vec<(f64, f64)> = chart.series.iter().flat_map(|s| usable(chart, s)).collect();
    let (mut x0, mut x1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (mut y0, mut y1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    if all.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, if chart.log_y { 0.1 } else { 0.0 }, 1.0);
    }
    // Room around the data: 5% on linear axes, a factor on a log axis.
    let pad = |a: f64, b: f64| {
        let d = if b > a { 0.05 * (b - a) } else { 0.5 * a.abs().max(1e-3) };
        (a - d, b + d)
    };
    (x0, x1) = pad(x0, x1);
    // A log axis spans whole decades, so that it has labelled ticks however narrow the data.
    (y0, y1) = if chart.log_y { (10f64.powf(y0.log10().floor()), 10f64.powf((y1.log10() + 1e-9).ceil())) } else { pad(y0, y1) };
    let (label_x, label_y, caption) = (40u32, 64u32, 30u32);
    if chart.equal_aspect {
        let (w, h) = area.dim_in_pixel();
        let (pw, ph) = (w.saturating_sub(label_y + 20).max(1) as f64, h.saturating_sub(label_x + caption + 20).max(1) as f64);
        let per_px = ((x1 - x0) / pw).max((y1 - y0) / ph);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        (x0, x1, y0, y1) = (cx - per_px * pw / 2.0, cx + per_px * pw / 2.0, cy - per_px * ph / 2.0, cy + per_px * ph / 2.0);
    }
    let mut builder = ChartBuilder::on(area);
    builder.caption(&chart.title, (FAMILY, 16)).margin(10).x_label_area_size(label_x).y_label_area_size(label_y);
    if chart.log_y {
        let ctx = builder.build_cartesian_2d(x0..x1, (y0..y1).log_scale())?;
        draw_series(ctx, chart)
    } else {
        let ctx = builder.build_cartesian_2d(x0..x1, y0..y1)?;
        draw_series(ctx, chart)
    }
}

fn draw_series<'a, DB, Y>(
    mut ctx: ChartContext<'a, DB, Cartesian2d<plotters::coord::types::RangedCoordf64, Y>>,
    chart: &Chart,
) -> DrawResult<DB>
where
    DB: DrawingBackend + 'a,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: AsRangedCoord<CoordDescType = Y, Value = f64>,
{
    ctx.configure_mesh()
        .x_label_formatter(&tick_label)
        .y_label_formatter(&tick_label)
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .label_style((FAMILY, 12))
        .axis_desc_style((FAMILY, 13))
        .light_line_style(RGBColor(246, 246, 246))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    let mut labelled = false;
    for s in &chart.series {
        let [r, g, b] = s.colour;
        let colour = RGBColor(r, g, b);
        let points = usable(chart, s);
        let style = match s.stroke {
            Stroke::Line | Stroke::Dashed => colour.stroke_width(2),
            Stroke::Faint => RGBColor(mix(r), mix(g), mix(b)).stroke_width(1),
        };
        let drawn = match s.stroke {
            Stroke::Dashed => ctx.draw_series(DashedLineSeries::new(points, 8, 5, style))?,
            _ => ctx.draw_series(LineSeries::new(points, style))?,
        };
        if let Some(label) = &s.label {
            labelled = true;
            drawn.label(label.as_str()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
        }
    }
    if labelled {
        ctx.configure_series_labels()
            .label_font((FAMILY, 12))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 200, 200))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

/// A tick value without float noise: 4 significant digits, trailing zeros dropped, no
/// "-0".
fn tick_label(v: &f64) -> String {
    if *v == 0.0 || !v.is_finite() {
        return if v.is_finite() { "0".into() } else { v.to_string() };
    }
    let decimals = (3 - v.abs().log10().floor() as i32).clamp(0, 12) as usize;
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
    if s == "-0" { "0".into() } else { s }
}

/// A channel mixed 70% with white.
fn mix(c: u8) -> u8 {
    (c as f64 * 0.3 + 255.0 * 0.7).round() as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart(log_y: bool) -> Chart {
        let raw: Vec<(f64, f64)> =
            (0..200).map(|i| (i as f64, 1.0 / (1.0 + i as f64 * 0.05) + 0.1 * ((i * 7919) % 13) as f64 / 13.0)).collect();
        Chart {
            title: "training loss".into(),
            x_label: "step".into(),
            y_label: "loss".into(),
            log_y,
            equal_aspect: false,
            series: vec![
                Series { label: None, colour: [40, 90, 200], points: raw.clone(), stroke: Stroke::Faint },
                Series::line("total (smoothed)", [40, 90, 200], smoothed(&raw, smoothing_window(raw.len()))),
                Series::dashed("constant depth", [120, 120, 120], vec![(0.0, 0.5), (199.0, 0.5)]),
            ],
        }
    }

    #[test]
    fn an_svg_chart_has_its_title_axis_labels_ticks_and_legend() {
        for log_y in [false, true] {
            let svg = render_svg(&[chart(log_y)], 640, 360).unwrap();
            let texts = svg_texts(&svg);
            for text in ["training loss", "step", "loss", "total (smoothed)", "constant depth"] {
                assert!(texts.iter().any(|t| t == text), "log_y {log_y}: {text} missing from {texts:?}");
            }
            // Tick labels along both axes: numbers.
            let numbers = texts.iter().filter(|t| t.parse::<f64>().is_ok()).count();
            assert!(numbers >= 6, "log_y {log_y}: {numbers} tick labels in {texts:?}");
            assert!(texts.iter().any(|t| t.parse::<f64>().is_ok_and(|v| (100.0..=150.0).contains(&v))), "no x tick in 100-150: {texts:?}");
            // No label printed twice, none with float noise.
            let mut numeric: Vec<&String> = texts.iter().filter(|t| t.parse::<f64>().is_ok()).collect();
            assert!(numeric.iter().all(|t| t.len() <= 6), "{numeric:?}");
            let n = numeric.len();
            numeric.sort();
            numeric.dedup();
            assert_eq!(numeric.len(), n, "a tick label repeats: {texts:?}");
        }
    }

    #[test]
    fn a_png_chart_has_text_pixels_where_the_title_goes() {
        let (w, h) = (640u32, 360u32);
        let with = render_rgb(&[chart(false)], w, h).unwrap();
        let mut untitled = chart(false);
        untitled.title.clear();
        let without = render_rgb(&[untitled], w, h).unwrap();
        // The caption band (top 30 px) differs only by the title's glyphs.
        let band = (w * 30 * 3) as usize;
        let differing = with[..band].iter().zip(&without[..band]).filter(|(a, b)| a != b).count();
        assert!(differing > 100, "{differing} caption bytes differ");
    }

    #[test]
    fn tick_labels_carry_no_float_noise() {
        let cases = [
            (0.30000000000000004, "0.3"),
            (0.6000000000000001, "0.6"),
            (50.0, "50"),
            (-0.0, "0"),
            (1234.6, "1235"),
            (0.00012346, "0.0001235"),
            (-2.5, "-2.5"),
        ];
        for (v, want) in cases {
            assert_eq!(tick_label(&v), want, "{v}");
        }
    }

    #[test]
    fn smoothing_averages_a_centred_window() {
        let p: Vec<(f64, f64)> = (0..5).map(|i| (i as f64, i as f64 * 2.0)).collect();
        let s = smoothed(&p, 3);
        assert_eq!(s[0], (0.0, 1.0));
        assert_eq!(s[2], (2.0, 4.0));
        assert_eq!(s[4], (4.0, 7.0));
        assert_eq!(smoothed(&p, 1), p);
        assert_eq!(smoothing_window(3000), 151);
    }

    #[test]
    fn charts_are_written_by_extension() {
        let dir = tempfile::tempdir().unwrap();
        write_chart(&dir.path().join("a.svg"), &chart(false), 320, 200).unwrap();
        write_chart(&dir.path().join("a.png"), &chart(true), 320, 200).unwrap();
        assert!(std::fs::read_to_string(dir.path().join("a.svg")).unwrap().starts_with("<svg"));
        let png = image::open(dir.path().join("a.png")).unwrap();
        assert_eq!((png.width(), png.height()), (320, 200));
    }

    #[test]
    fn column_titles_are_drawn_into_their_columns() {
        let (w, h) = (300u32, 30u32);
        let mut rgb = vec![255u8; (w * h * 3) as usize];
        draw_column_titles(&mut rgb, w, h, &[("input".into(), 0, 150), ("depth".into(), 150, 300)], 8, 14).unwrap();
        let dark_in = |x0: u32, x1: u32| {
            (0..h).flat_map(|y| (x0..x1).map(move |x| (y, x))).filter(|&(y, x)| rgb[((y * w + x) * 3) as usize] < 128).count()
        };
        assert!(dark_in(0, 150) > 20 && dark_in(150, 300) > 20);
    }
}
