//! The figures of `ibl-gpu margins --plot`: Bode (|L| and phase, the margins marked), Nyquist (with
//! the unit circle and the Ms circle, centre -1 and radius 1/Ms, which the curve touches) and |S|,
//! |T|, as SVG or PNG by the file's extension, written atomically.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::control::controller::Gains;
use crate::error::Result;
use crate::freq::margins::{Analysis, Margins};
use crate::freq::response::C64;
use crate::io::output::write_bytes;
use crate::io::plot::{color, format_of, plot_err, render_bytes};

/// Points of the plotted curves.
const POINTS: usize = 800;

/// The curves, computed once.
struct Curves {
    w: Vec<f64>,
    l: Vec<C64>,
    /// Unwrapped phase of L in degrees.
    phase: Vec<f64>,
}

fn db(x: f64) -> f64 {
    20.0 * x.log10()
}

fn curves(a: &Analysis, g: Gains, m: &Margins) -> Curves {
    let [lo_band, hi] = m.band_rad_s;
    // From two decades below the slowest feature marked to the top of the band.
    let marked = m
        .gain_crossovers
        .iter()
        .map(|c| c.omega)
        .chain(m.phase_crossovers.iter().map(|c| c.omega))
        .chain([m.ms_rad_s, hi * 1e-3])
        .filter(|w| *w > 0.0)
        .fold(f64::INFINITY, f64::min);
    let lo = (marked * 1e-2).max(lo_band);
    let w: Vec<f64> = (0..POINTS)
        .map(|i| lo * (hi / lo).powf(i as f64 / (POINTS - 1) as f64))
        .collect();
    let l: Vec<C64> = w.iter().map(|&w| a.loop_at(g, w)).collect();
    let mut phase = Vec::with_capacity(l.len());
    let mut prev: Option<f64> = None;
    for v in &l {
        let mut p = v.arg().to_degrees();
        if let Some(q) = prev {
            p += 360.0 * ((q - p) / 360.0).round();
        }
        phase.push(p);
        prev = Some(p);
    }
    Curves { w, l, phase }
}

/// The four panels for gains `g`, as the bytes of the file `path` names (.svg or .png).
pub fn render_margins(
    path: &Path,
    a: &Analysis,
    g: Gains,
    m: &Margins,
    title: &str,
) -> Result<Vec<u8>> {
    let format = format_of(path)?;
    let c = curves(a, g, m);
    render_bytes(
        format,
        (1400, 1000),
        |area| render(area, &c, m, title),
        |area| render(area, &c, m, title),
    )
}

/// Draws the four panels for gains `g` into `path` (.svg or .png), written atomically.
pub fn draw(path: &Path, a: &Analysis, g: Gains, m: &Margins, title: &str) -> Result<()> {
    write_bytes(path, &render_margins(path, a, g, m, title)?)
}

fn span(v: impl Iterator<Item = f64>, pad: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let p = ((hi - lo) * pad).max(1e-9);
    (lo - p, hi + p)
}

fn render<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    c: &Curves,
    m: &Margins,
    title: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(plot_err)?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(plot_err)?;
    let panels = root.split_evenly((2, 2));
    let (w0, w1) = (c.w[0], c.w[c.w.len() - 1]);
    let mag: Vec<f64> = c.l.iter().map(|l| db(l.norm())).collect();

    // Bode magnitude, the gain margin marked at the phase crossover.
    {
        let (y0, y1) = span(mag.iter().copied().chain([0.0]), 0.05);
        let gm = match (m.gain_margin_db, m.phase_crossover_rad_s) {
            (Some(d), Some(w)) => format!("GM {d:.2} dB at {w:.3} rad/s"),
            _ => "GM inf (no phase crossover)".to_string(),
        };
        let mut ch = ChartBuilder::on(&panels[0])
            .caption(format!("|L|   {gm}"), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((w0..w1).log_scale(), y0..y1)
            .map_err(plot_err)?;
        ch.configure_mesh()
            .x_desc("w / (rad/s)")
            .y_desc("|L| / dB")
            .draw()
            .map_err(plot_err)?;
        ch.draw_series(LineSeries::new(
            c.w.iter().copied().zip(mag.iter().copied()),
            color(0).stroke_width(2),
        ))
        .map_err(plot_err)?;
        ch.draw_series(LineSeries::new([(w0, 0.0), (w1, 0.0)], color(7)))
            .map_err(plot_err)?;
        for pc in &m.phase_crossovers {
            if pc.omega >= w0 && pc.omega <= w1 {
                let at = -pc.gain_margin_db;
                ch.draw_series(LineSeries::new(
                    [(pc.omega, at), (pc.omega, 0.0)],
                    color(1).stroke_width(3),
                ))
                .map_err(plot_err)?;
            }
        }
    }

    // Bode phase, the phase margin marked at the gain crossover.
    {
        let (y0, y1) = span(c.phase.iter().copied().chain([-180.0]), 0.05);
        let pm = match (m.phase_margin_deg, m.gain_crossover_rad_s) {
            (Some(p), Some(w)) => format!("PM {p:.2} deg at {w:.3} rad/s"),
            _ => "PM inf (no gain crossover)".to_string(),
        };
        let mut ch = ChartBuilder::on(&panels[2])
            .caption(format!("arg L   {pm}"), ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((w0..w1).log_scale(), y0..y1)
            .map_err(plot_err)?;
        ch.configure_mesh()
            .x_desc("w / (rad/s)")
            .y_desc("phase / deg")
            .draw()
            .map_err(plot_err)?;
        ch.draw_series(LineSeries::new(
            c.w.iter().copied().zip(c.phase.iter().copied()),
            color(0).stroke_width(2),
        ))
        .map_err(plot_err)?;
        // -180 deg and its multiples in view.
        let mut k = ((y0 + 180.0) / 360.0).ceil();
        while -180.0 + 360.0 * k <= y1 {
            let y = -180.0 + 360.0 * k;
            ch.draw_series(LineSeries::new([(w0, y), (w1, y)], color(7)))
                .map_err(plot_err)?;
            k += 1.0;
        }
        for gc in &m.gain_crossovers {
            if gc.omega < w0 || gc.omega > w1 {
                continue;
            }
            // The plotted (unwrapped) phase at the crossover, and the -180 line it is measured from.
            let i = c.w.partition_point(|&w| w < gc.omega).min(c.w.len() - 1);
            let p = c.phase[i];
            let base = p - gc.phase_margin_deg;
            ch.draw_series(LineSeries::new(
                [(gc.omega, base), (gc.omega, p)],
                color(1).stroke_width(3),
            ))
            .map_err(plot_err)?;
        }
    }

    // Nyquist around -1, with the unit circle and the Ms circle.
    {
        let lim = 2.5;
        let mut ch = ChartBuilder::on(&panels[1])
            .caption(
                format!("Nyquist   Ms {:.4} at {:.3} rad/s", m.ms, m.ms_rad_s),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(-lim..lim, -lim..lim)
            .map_err(plot_err)?;
        ch.configure_mesh()
            .x_desc("Re L")
            .y_desc("Im L")
            .draw()
            .map_err(plot_err)?;
        let circle = |cx: f64, r: f64| {
            (0..=360).map(move |k| {
                let t = (k as f64).to_radians();
                (cx + r * t.cos(), r * t.sin())
            })
        };
        ch.draw_series(LineSeries::new(circle(0.0, 1.0), color(7)))
            .map_err(plot_err)?
            .label("unit circle")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color(7)));
        if m.ms.is_finite() {
            ch.draw_series(LineSeries::new(
                circle(-1.0, 1.0 / m.ms),
                color(2).stroke_width(2),
            ))
            .map_err(plot_err)?
            .label("Ms circle")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color(2)));
        }
        // The curve, in pieces inside the view (plotters does not clip lines), and its mirror.
        for (mirror, col) in [(false, 0), (true, 4)] {
            let mut piece: Vec<(f64, f64)> = Vec::new();
            let mut pieces = Vec::new();
            for l in &c.l {
                let (x, y) = (l.re, if mirror { -l.im } else { l.im });
                if x.abs() <= lim && y.abs() <= lim {
                    piece.push((x, y));
                } else if !piece.is_empty() {
                    pieces.push(std::mem::take(&mut piece));
                }
            }
            pieces.push(piece);
            for p in pieces.into_iter().filter(|p| p.len() > 1) {
                if mirror {
                    ch.draw_series(DashedLineSeries::new(p, 5, 4, color(col).stroke_width(1)))
                        .map_err(plot_err)?;
                } else {
                    ch.draw_series(LineSeries::new(p, color(col).stroke_width(2)))
                        .map_err(plot_err)?;
                }
            }
        }
        ch.draw_series(std::iter::once(Cross::new(
            (-1.0, 0.0),
            6,
            RED.stroke_width(2),
        )))
        .map_err(plot_err)?;
        ch.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }

    // |S| and |T|.
    {
        let s: Vec<f64> = c.l.iter().map(|l| db(1.0 / (l + 1.0).norm())).collect();
        let t: Vec<f64> = c.l.iter().map(|l| db((l / (l + 1.0)).norm())).collect();
        let (y0, y1) = span(
            s.iter().chain(t.iter()).copied().map(|v| v.max(-60.0)),
            0.05,
        );
        let mut ch = ChartBuilder::on(&panels[3])
            .caption(
                format!("|S|, |T|   Ms {:.4}, Mt {:.4}", m.ms, m.mt),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((w0..w1).log_scale(), y0..y1)
            .map_err(plot_err)?;
        ch.configure_mesh()
            .x_desc("w / (rad/s)")
            .y_desc("dB")
            .draw()
            .map_err(plot_err)?;
        let clip = |v: &[f64]| -> Vec<(f64, f64)> {
            c.w.iter()
                .copied()
                .zip(v.iter().copied())
                .filter(|p| p.1 >= y0 && p.1 <= y1)
                .collect()
        };
        ch.draw_series(LineSeries::new(clip(&s), color(0).stroke_width(2)))
            .map_err(plot_err)?
            .label("|S|")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color(0)));
        ch.draw_series(LineSeries::new(clip(&t), color(1).stroke_width(2)))
            .map_err(plot_err)?
            .label("|T|")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color(1)));
        if m.ms.is_finite() && m.ms_rad_s >= w0 && m.ms_rad_s <= w1 {
            ch.draw_series(std::iter::once(Circle::new(
                (m.ms_rad_s, db(m.ms)),
                5,
                color(2).filled(),
            )))
            .map_err(plot_err)?;
        }
        ch.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}
