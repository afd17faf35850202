//! Figures researchers would otherwise draw by hand, as SVG or PNG (by the file's extension).

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::io::output::write_bytes;

static FONT: Once = Once::new();

/// The figure size the command line asked for (`--plot-size WxH`), in pixels; `None`: each
/// figure's own default. Set once, before any figure is drawn.
static SIZE: std::sync::OnceLock<(u32, u32)> = std::sync::OnceLock::new();

/// Largest side `--plot-size` accepts: a figure is rendered in memory (3 bytes a pixel for PNG).
pub const MAX_SIDE: u32 = 8192;

/// Sets the size every figure of this process is drawn at (the first call wins).
pub fn set_size(width: u32, height: u32) -> Result<()> {
    if !(200..=MAX_SIDE).contains(&width) || !(150..=MAX_SIDE).contains(&height) {
        return Err(Error::invalid(
            "plot size",
            format!("{width}x{height}: width 200..{MAX_SIDE}, height 150..{MAX_SIDE} pixels"),
        ));
    }
    let _ = SIZE.set((width, height));
    Ok(())
}

/// `WxH` (e.g. 1200x800) as pixels.
pub fn parse_size(s: &str) -> Result<(u32, u32)> {
    let bad = || {
        Error::invalid(
            "plot size",
            format!("'{s}' is not WIDTHxHEIGHT (e.g. 1200x800)"),
        )
    };
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(bad)?;
    let w: u32 = w.trim().parse().map_err(|_| bad())?;
    let h: u32 = h.trim().parse().map_err(|_| bad())?;
    Ok((w, h))
}

/// `default`, or the size the command line set.
fn size_or(default: (u32, u32)) -> (u32, u32) {
    SIZE.get().copied().unwrap_or(default)
}

/// Tick labels and axis titles, in points: readable when a figure is printed at column width.
const TICK_FONT: u32 = 15;
const DESC_FONT: u32 = 17;
const TITLE_FONT: u32 = 19;

/// plotters' ab_glyph backend has no system fonts: register the bundled DejaVu Sans.
pub(crate) fn register_font() {
    FONT.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../../assets/DejaVuSans.ttf");
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, bytes);
    });
}

/// One curve.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Index into the palette.
    pub color: usize,
    pub dashed: bool,
}

impl Series {
    pub fn new(name: impl Into<String>, xs: &[f64], ys: &[f64], color: usize) -> Self {
        Series {
            name: name.into(),
            points: xs.iter().copied().zip(ys.iter().copied()).collect(),
            color,
            dashed: false,
        }
    }

    /// A sampled signal held between samples (a zero-order hold, as the plant sees the torque):
    /// each value drawn flat until the next sample time, the last for one more interval.
    pub fn stairs(name: impl Into<String>, xs: &[f64], ys: &[f64], color: usize) -> Self {
        let n = xs.len().min(ys.len());
        let mut points = Vec::with_capacity(2 * n);
        for k in 0..n {
            let next = if k + 1 < n {
                xs[k + 1]
            } else if n > 1 {
                xs[k] + (xs[k] - xs[k - 1])
            } else {
                xs[k]
            };
            points.push((xs[k], ys[k]));
            points.push((next, ys[k]));
        }
        Series {
            name: name.into(),
            points,
            color,
            dashed: false,
        }
    }

    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }
}

/// One panel: axes, labels and curves.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Logarithmic y axis (convergence histories).
    pub log_y: bool,
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

pub(crate) fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

pub(crate) fn plot_err(e: impl std::fmt::Display) -> Error {
    Error::Io(std::io::Error::other(format!("plot: {e}")))
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        let pad = lo.abs().max(1.0) * 0.05;
        return (lo - pad, hi + pad);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// The positive finite values' span for a log axis, padded by a factor (a linear pad could reach
/// zero or below) and at most twelve decades deep.
fn log_range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for v in vals.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.1, 10.0);
    }
    let lo = lo.max(hi * 1e-12);
    (lo / 1.25, hi * 1.25)
}

/// The step response over the reference, and the control torque under it (held, as the plant
/// sees it): the pair of panels `simulate --plot` and `tune --out` draw (the paper's Fig. 12).
pub fn step_panels(title: String, tr: &crate::sim::sim64::Trace) -> Vec<Panel> {
    overlay_step_panels(title, &[("", tr)])
}

/// Several runs of the same scenario in one figure: the reference once, each run's knee angle
/// and torque in its own colour, named by its label.
pub fn overlay_step_panels(
    title: String,
    runs: &[(&str, &crate::sim::sim64::Trace)],
) -> Vec<Panel> {
    let mut angle = Vec::new();
    let mut torque = Vec::new();
    if let Some((_, first)) = runs.first() {
        angle.push(Series::new("reference r", &first.t, &first.r, 7).dashed());
    }
    for (i, (label, tr)) in runs.iter().enumerate() {
        let (y_name, u_name) = if label.is_empty() {
            ("output y".to_string(), "u".to_string())
        } else {
            (format!("y, {label}"), format!("u, {label}"))
        };
        let c = if runs.len() == 1 { 0 } else { i };
        angle.push(Series::new(y_name, &tr.t, &tr.y, c));
        torque.push(Series::stairs(
            u_name,
            &tr.t,
            &tr.u,
            if runs.len() == 1 { 1 } else { i },
        ));
    }
    vec![
        Panel {
            title,
            x_label: "time / s".into(),
            y_label: "knee angle / deg".into(),
            series: angle,
            log_y: false,
        },
        Panel {
            title: "Control torque (zero-order hold)".into(),
            x_label: "time / s".into(),
            y_label: "torque u / N m".into(),
            series: torque,
            log_y: false,
        },
    ]
}

/// The corner of the plot area whose quarter holds the fewest points of `series` (the legend
/// goes there, off the curves as far as one corner allows).
fn emptiest_corner(series: &[Series], x: (f64, f64), y: (f64, f64)) -> SeriesLabelPosition {
    let (wx, wy) = ((x.1 - x.0).max(1e-300), (y.1 - y.0).max(1e-300));
    // Upper left, upper right, lower left, lower right: the legend box's share of the area.
    let mut count = [0usize; 4];
    for p in series.iter().flat_map(|s| s.points.iter()) {
        let (fx, fy) = ((p.0 - x.0) / wx, (p.1 - y.0) / wy);
        if !(fx.is_finite() && fy.is_finite()) {
            continue;
        }
        let left = fx < 0.4;
        let right = fx > 0.6;
        let top = fy > 0.6;
        let bottom = fy < 0.4;
        count[0] += (left && top) as usize;
        count[1] += (right && top) as usize;
        count[2] += (left && bottom) as usize;
        count[3] += (right && bottom) as usize;
    }
    let order = [
        SeriesLabelPosition::UpperRight,
        SeriesLabelPosition::LowerRight,
        SeriesLabelPosition::UpperLeft,
        SeriesLabelPosition::LowerLeft,
    ];
    let idx = |p: &SeriesLabelPosition| match p {
        SeriesLabelPosition::UpperLeft => 0,
        SeriesLabelPosition::UpperRight => 1,
        SeriesLabelPosition::LowerLeft => 2,
        _ => 3,
    };
    order
        .into_iter()
        .min_by_key(|p| count[idx(p)])
        .unwrap_or(SeriesLabelPosition::UpperRight)
}

/// The image formats the figures are rendered in, chosen by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Svg,
    Png,
}

/// The format `path`'s extension names, or a one-line refusal.
pub fn format_of(path: &Path) -> Result<Format> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "svg" => Ok(Format::Svg),
        "png" => Ok(Format::Png),
        _ => Err(Error::invalid(
            "plot file",
            format!("{}: the name must end in .svg or .png", path.display()),
        )),
    }
}

/// Renders through `draw` into memory: SVG text, or a PNG of the RGB bitmap.
pub(crate) fn render_bytes(
    format: Format,
    size: (u32, u32),
    svg: impl FnOnce(DrawingArea<SVGBackend<'_>, plotters::coord::Shift>) -> Result<()>,
    png: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<Vec<u8>> {
    register_font();
    match format {
        Format::Svg => {
            let mut text = String::new();
            svg(SVGBackend::with_string(&mut text, size).into_drawing_area())?;
            Ok(text.into_bytes())
        }
        Format::Png => {
            let (w, h) = size;
            let mut rgb = vec![0u8; w as usize * h as usize * 3];
            png(BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area())?;
            let mut out = Vec::new();
            image::ImageEncoder::write_image(
                image::codecs::png::PngEncoder::new(&mut out),
                &rgb,
                w,
                h,
                image::ColorType::Rgb8,
            )
            .map_err(plot_err)?;
            Ok(out)
        }
    }
}

/// Panels stacked vertically, as the bytes of the file `path` names (.svg or .png).
pub fn render_panels(path: &Path, panels: &[Panel]) -> Result<Vec<u8>> {
    let size = size_or((960, 380 * panels.len().max(1) as u32));
    render_bytes(
        format_of(path)?,
        size,
        |a| render(a, panels),
        |a| render(a, panels),
    )
}

/// Draws panels stacked vertically into `path` (.svg or .png), written atomically.
pub fn draw(path: &Path, panels: &[Panel]) -> Result<()> {
    write_bytes(path, &render_panels(path, panels)?)
}

fn render<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    panels: &[Panel],
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(plot_err)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (area, p) in areas.iter().zip(panels) {
        let (x0, x1) = range(p.series.iter().flat_map(|s| s.points.iter().map(|q| q.0)));
        let ys = p.series.iter().flat_map(|s| s.points.iter().map(|q| q.1));
        let mut b = ChartBuilder::on(area);
        b.caption(&p.title, ("sans-serif", TITLE_FONT))
            .margin(14)
            .x_label_area_size(48)
            .y_label_area_size(76);
        if p.log_y {
            let (lo, hi) = log_range(ys);
            let mut chart = b
                .build_cartesian_2d(x0..x1, (lo..hi).log_scale())
                .map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc(&p.x_label)
                .y_desc(&p.y_label)
                .label_style(("sans-serif", TICK_FONT))
                .axis_desc_style(("sans-serif", DESC_FONT))
                .draw()
                .map_err(plot_err)?;
            let log_pts: Vec<Series> = p
                .series
                .iter()
                .map(|s| Series {
                    points: s
                        .points
                        .iter()
                        .filter(|q| q.1 > 0.0)
                        .map(|q| (q.0, q.1.log10()))
                        .collect(),
                    ..s.clone()
                })
                .collect();
            let corner = emptiest_corner(&log_pts, (x0, x1), (lo.log10(), hi.log10()));
            for s in &p.series {
                let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|q| q.1 > 0.0).collect();
                let c = color(s.color);
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                    .map_err(plot_err)?
                    .label(&s.name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
            }
            chart
                .configure_series_labels()
                .position(corner)
                .label_font(("sans-serif", TICK_FONT))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
        } else {
            let (y0, y1) = range(ys);
            let mut chart = b.build_cartesian_2d(x0..x1, y0..y1).map_err(plot_err)?;
            chart
                .configure_mesh()
                .x_desc(&p.x_label)
                .y_desc(&p.y_label)
                .label_style(("sans-serif", TICK_FONT))
                .axis_desc_style(("sans-serif", DESC_FONT))
                .draw()
                .map_err(plot_err)?;
            let corner = emptiest_corner(&p.series, (x0, x1), (y0, y1));
            for s in &p.series {
                let c = color(s.color);
                let pts: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .copied()
                    .filter(|q| q.1.is_finite())
                    .collect();
                let anno = if s.dashed {
                    chart
                        .draw_series(DashedLineSeries::new(pts, 6, 4, c.stroke_width(2)))
                        .map_err(plot_err)?
                } else {
                    chart
                        .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                        .map_err(plot_err)?
                };
                anno.label(&s.name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
            }
            chart
                .configure_series_labels()
                .position(corner)
                .label_font(("sans-serif", TICK_FONT))
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .draw()
                .map_err(plot_err)?;
        }
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

/// A scalar field on a regular grid for [`heatmap`].
#[derive(Debug, Clone, Default)]
pub struct Heatmap {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// Cell centres along x and y, ascending.
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    /// `values[iy * xs.len() + ix]`; non-finite cells are drawn grey.
    pub values: Vec<f64>,
    /// A point to mark (e.g. the minimum), drawn as a red cross named "optimum".
    pub marker: Option<(f64, f64)>,
    /// Another point to mark and its name (e.g. the paper's gains), drawn as a white circle.
    pub reference: Option<(f64, f64, String)>,
    /// What the colours are, with its unit (e.g. "J"): the colour bar's label.
    pub value_label: String,
    /// Colour by log10 of the value (costs spanning decades).
    pub log: bool,
    /// Values at or above this quantile of the finite ones share the top colour, so a few huge
    /// costs (unstable loops) do not flatten the rest; 1 = the maximum.
    pub clip_quantile: f64,
}

/// Viridis, sampled at 9 points (matplotlib's table).
const VIRIDIS: [(u8, u8, u8); 9] = [
    (68, 1, 84),
    (71, 44, 122),
    (59, 81, 139),
    (44, 113, 142),
    (33, 144, 141),
    (39, 173, 129),
    (92, 200, 99),
    (170, 220, 50),
    (253, 231, 37),
];

fn viridis(t: f64) -> RGBColor {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let x = t * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |p: u8, q: u8| (p as f64 + (q as f64 - p as f64) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Cell edges around ascending centres.
fn edges(c: &[f64]) -> Vec<f64> {
    let n = c.len();
    if n == 1 {
        return vec![c[0] - 0.5, c[0] + 0.5];
    }
    let mut e = Vec::with_capacity(n + 1);
    e.push(c[0] - 0.5 * (c[1] - c[0]));
    for i in 0..n - 1 {
        e.push(0.5 * (c[i] + c[i + 1]));
    }
    e.push(c[n - 1] + 0.5 * (c[n - 1] - c[n - 2]));
    e
}

/// `h` as a colour map with a colour bar, as the bytes of the file `path` names.
pub fn render_heatmap_bytes(path: &Path, h: &Heatmap) -> Result<Vec<u8>> {
    let (nx, ny) = (h.xs.len(), h.ys.len());
    if nx == 0 || ny == 0 || h.values.len() != nx * ny {
        return Err(Error::invalid(
            "heatmap",
            "needs values for every (x, y) cell",
        ));
    }
    render_bytes(
        format_of(path)?,
        size_or((960, 760)),
        |a| render_heatmap(a, h),
        |a| render_heatmap(a, h),
    )
}

/// Draws `h` as a colour map with a colour bar into `path` (.svg or .png), atomically.
pub fn heatmap(path: &Path, h: &Heatmap) -> Result<()> {
    write_bytes(path, &render_heatmap_bytes(path, h)?)
}

fn render_heatmap<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    h: &Heatmap,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let tr = |v: f64| {
        if h.log {
            v.max(f64::MIN_POSITIVE).log10()
        } else {
            v
        }
    };
    let mut finite: Vec<f64> = h
        .values
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .map(tr)
        .collect();
    finite.sort_by(f64::total_cmp);
    let (lo, hi) = match (finite.first(), finite.last()) {
        (Some(&lo), Some(_)) => {
            let q = h.clip_quantile.clamp(0.0, 1.0);
            let k = ((finite.len() - 1) as f64 * q).round() as usize;
            let hi = finite[k];
            (lo, if hi > lo { hi } else { lo + 1.0 })
        }
        _ => (0.0, 1.0),
    };
    let level = |v: f64| (tr(v) - lo) / (hi - lo);

    root.fill(&WHITE).map_err(plot_err)?;
    let width = root.dim_in_pixel().0;
    let (main, bar) = root.split_horizontally(width.saturating_sub(190).max(width / 2));
    let (ex, ey) = (edges(&h.xs), edges(&h.ys));
    let mut chart = ChartBuilder::on(&main)
        .caption(&h.title, ("sans-serif", TITLE_FONT))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(ex[0]..ex[h.xs.len()], ey[0]..ey[h.ys.len()])
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(&h.x_label)
        .y_desc(&h.y_label)
        .label_style(("sans-serif", TICK_FONT))
        .axis_desc_style(("sans-serif", DESC_FONT))
        .draw()
        .map_err(plot_err)?;
    let nx = h.xs.len();
    chart
        .draw_series((0..h.ys.len()).flat_map(|iy| {
            let (ex, ey) = (&ex, &ey);
            (0..nx).map(move |ix| {
                let v = h.values[iy * nx + ix];
                let c = if v.is_finite() {
                    viridis(level(v))
                } else {
                    RGBColor(160, 160, 160)
                };
                Rectangle::new([(ex[ix], ey[iy]), (ex[ix + 1], ey[iy + 1])], c.filled())
            })
        }))
        .map_err(plot_err)?;
    let mut marked = false;
    if let Some((mx, my)) = h.marker {
        chart
            .draw_series(std::iter::once(Cross::new(
                (mx, my),
                8,
                RED.stroke_width(3),
            )))
            .map_err(plot_err)?
            .label("optimum")
            .legend(|(x, y)| Cross::new((x + 10, y), 6, RED.stroke_width(3)));
        marked = true;
    }
    if let Some((rx, ry, name)) = &h.reference {
        chart
            .draw_series(std::iter::once(Circle::new(
                (*rx, *ry),
                7,
                WHITE.stroke_width(3),
            )))
            .map_err(plot_err)?
            .label(name.as_str())
            .legend(|(x, y)| Circle::new((x + 10, y), 6, BLACK.stroke_width(2)));
        marked = true;
    }
    if marked {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font(("sans-serif", TICK_FONT))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }

    let name = if h.value_label.is_empty() {
        "value"
    } else {
        h.value_label.as_str()
    };
    let label = if h.log {
        format!("log10 {name}")
    } else {
        name.to_string()
    };
    let mut cb = ChartBuilder::on(&bar)
        .margin_top(44)
        .margin_bottom(60)
        .margin_right(12)
        .y_label_area_size(96)
        .build_cartesian_2d(0.0..1.0, lo..hi)
        .map_err(plot_err)?;
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(label)
        .label_style(("sans-serif", TICK_FONT))
        .axis_desc_style(("sans-serif", DESC_FONT))
        .draw()
        .map_err(plot_err)?;
    let steps = 128;
    cb.draw_series((0..steps).map(|i| {
        let a = lo + (hi - lo) * i as f64 / steps as f64;
        let b = lo + (hi - lo) * (i + 1) as f64 / steps as f64;
        Rectangle::new(
            [(0.0, a), (1.0, b)],
            viridis((i as f64 + 0.5) / steps as f64).filled(),
        )
    }))
    .map_err(plot_err)?;
    root.present().map_err(plot_err)?;
    Ok(())
}
