//! `ibl-gpu track`: the knee following the normal gait over several strides (the paper's
//! section 5), with the PID alone or with feedforward, measured over the last stride.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::control::objective::ObjectiveKind;
use ibl_gpu::experiments::track::{self, GaitComparison};
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::{Panel, Series};
use ibl_gpu::setup::{GaitExperiment, TrackSection};
use ibl_gpu::sim::gait::{self, Axis, Seam};
use ibl_gpu::sim::sim64::Trace;
use ibl_gpu::sim::track::{TrackMetrics, Tracking};

use super::args::{SimArgs, json_with_settings};
use super::gains::{GainArgs, GainSet};
use super::report::{csv_label, num};

#[derive(Debug, Args)]
pub struct TrackArgs {
    #[command(flatten)]
    pub gains: GainArgs,
    /// Reference CSV: (percent of the gait cycle or time in s, knee angle in deg), header optional
    /// [default: the embedded mean curve of Fukuchi et al. 2018, CC BY 4.0]
    #[arg(long, value_name = "FILE.csv", help_heading = "Gait")]
    pub reference: Option<PathBuf>,
    /// What the reference's first column holds [default: auto]
    #[arg(long, value_enum, help_heading = "Gait")]
    pub reference_axis: Option<Axis>,
    /// How the closing row (100 %: the next cycle's 0 %) joins the first [default: drop]
    #[arg(long, value_enum, help_heading = "Gait")]
    pub seam: Option<Seam>,
    /// Stride (gait cycle) time in s [default: 1.03, or a time axis's own span]
    #[arg(long, help_heading = "Gait")]
    pub stride_time: Option<f64>,
    /// Strides simulated from rest; the last one is measured [default: 5]
    #[arg(long, help_heading = "Gait")]
    pub strides: Option<usize>,
    /// Strides over which the setpoint eases in from rest (C3 ramp after the delay); 0: none [default: 1]
    #[arg(long, value_name = "STRIDES", help_heading = "Gait")]
    pub lead_in: Option<f64>,
    /// Feed the reference forward through the inverse of the delay-free model, previewed by the
    /// delay (on/off); also prints the PID alone for comparison
    #[arg(long, value_name = "on|off", num_args = 0..=1, default_missing_value = "on",
          value_parser = clap::builder::BoolishValueParser::new(), help_heading = "Gait")]
    pub feedforward: Option<bool>,
    /// Plant file of the model fed forward [default: the simulated plant, a perfect model]
    #[arg(long, value_name = "FILE", help_heading = "Gait")]
    pub ff_plant: Option<PathBuf>,
    /// Tracking cost RMS(e) + W RMS(u): deg per N m [default: 0.01]
    #[arg(long, value_name = "W", help_heading = "Gait")]
    pub torque_weight: Option<f64>,
    #[command(flatten)]
    pub sim: SimArgs,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    pub json: bool,
    /// Write t, reference, angle, error, torque, feedforward per sample to this CSV file
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Draw reference vs knee angle (Fig. 14), tracking error (Fig. 15) and torque (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

impl TrackArgs {
    /// `[track]` from the settings file, then the flags.
    fn section(&self, base: TrackSection) -> TrackSection {
        let mut s = base;
        if self.reference.is_some() {
            s.reference = self.reference.clone();
        }
        if let Some(a) = self.reference_axis {
            s.axis = a;
        }
        if let Some(v) = self.seam {
            s.seam = v;
        }
        if self.stride_time.is_some() {
            s.stride_time = self.stride_time;
        }
        if let Some(n) = self.strides {
            s.strides = n;
        }
        if let Some(l) = self.lead_in {
            s.lead_in = l;
        }
        if let Some(f) = self.feedforward {
            s.feedforward = f;
        }
        if self.ff_plant.is_some() {
            s.feedforward_plant = self.ff_plant.clone();
            s.feedforward |= self.feedforward.is_none();
        }
        if let Some(w) = self.torque_weight {
            s.torque_weight = w;
        }
        s
    }
}

pub fn run(a: TrackArgs) -> Result<()> {
    if a.sim.horizon.is_some() {
        bail!("--horizon does not apply to track: the run is --strides x --stride-time long");
    }
    if a.sim.step.is_some() {
        bail!("--step does not apply to track: the setpoint is the gait reference");
    }
    if let Some(k) = a.sim.objective
        && k != ObjectiveKind::Tracking
    {
        bail!("--objective {k:?} does not apply to track: its cost is the tracking cost");
    }
    let sets = a.gains.sets()?;
    let settings = a.sim.settings()?;
    let section = a.section(TrackSection::from_settings(&settings)?);
    let exp = GaitExperiment::new(&settings, section, a.sim.ts)?;
    // --out and --plot are checked before the run and written together, or neither.
    let mut outputs = Outputs::new();
    if let Some(path) = &a.out {
        outputs.file(path).context("--out")?;
    }
    if let Some(path) = &a.plot {
        outputs.plot(path).context("--plot")?;
    }
    let tr = &exp.tracking;
    let reports: Vec<(GainSet, track::TrackReport)> = sets
        .into_iter()
        .map(|set| {
            let r = track::run(
                &exp.reference,
                tr,
                exp.feedforward_plant.as_ref(),
                set.gains,
            );
            (set, r)
        })
        .collect();
    if reports.len() > 1 {
        return overlay(&a, &exp, &reports, settings, outputs);
    }
    let (set, report) = &reports[0];
    let g = set.gains;
    let (m, c) = (&report.metrics, &tr.scenario.controller);

    let ff_col: Vec<f64> = (0..tr.horizon())
        .map(|k| tr.scenario.feedforward_at(k))
        .collect();
    let t = &report.trace;
    if let Some(path) = &a.out {
        outputs.put_csv(
            path,
            &["t", "reference", "angle", "error", "torque", "feedforward"],
            &[&t.t, &t.r, &t.y, &t.e, &t.u, &ff_col],
        )?;
    }
    if let Some(path) = &a.plot {
        outputs.put_plot(path, &panels(tr, g, t, m, report.trace_pid_only.as_ref()))?;
    }
    outputs.publish()?;

    let r = &exp.reference;
    let embedded = r.source == "embedded";
    // The report's settings say what ran: tracking's Ts and horizon, not the step problem's.
    let mut settings = settings;
    settings.simulation.ts = tr.ts();
    settings.simulation.horizon = tr.horizon();
    let p = &tr.scenario.plant;
    if a.json {
        let mut v = json_with_settings(report, &["settings"], &settings)?;
        v["gains_source"] = serde_json::Value::from(set.source.clone());
        v["track"] = serde_json::to_value(&exp.section)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }

    println!("ibl-gpu {} track", ibl_gpu::VERSION);
    if embedded {
        println!("reference: {}", gait::CITATION);
    } else {
        println!(
            "reference: {} ({} axis, {})",
            r.source,
            match r.axis {
                Axis::Time => "time",
                _ => "percent",
            },
            r.axis_reason
        );
    }
    let seam = match r.seam_mismatch {
        Some(d) => format!(
            "closing row dropped{} ({d:+.3} deg from the first row)",
            if r.seam == Seam::Average {
                ", first knot set to the mean of both"
            } else {
                ""
            }
        ),
        None => "no closing row; the spline closes the gap".into(),
    };
    println!(
        "  periodic cubic spline through {} knots, {seam}",
        r.spline().knots().0.len()
    );
    if let Some(d) = r.data_stride_time
        && (d - tr.period).abs() > 1e-12 * d
    {
        println!(
            "  the file's time axis ({d} s per cycle) is rescaled to {} s",
            tr.period
        );
    }
    println!(
        "  stride {} s x {} strides from rest, {}; Ts = {} s ({:.1} samples per stride), {} samples",
        tr.period,
        tr.strides,
        match tr.lead_in_window {
            Some((s, e)) => format!("easing in over {s:.3}..{e:.3} s"),
            None => "no lead-in".into(),
        },
        tr.ts(),
        tr.samples_per_stride(),
        tr.horizon()
    );
    println!(
        "plant {}: delay {} s = {} samples + {:.6} s ({} mode); limits [{}, {}] N m",
        settings.plant.kind(),
        settings.plant.delay(),
        p.d,
        p.tau,
        settings.simulation.delay_mode.name(),
        c.u_min,
        c.u_max
    );
    println!(
        "gains kp = {}, kd = {}, ki = {} (from {})   loop {}, actuator {}",
        num(g.kp),
        num(g.kd),
        num(g.ki),
        set.source,
        c.loop_order.name(),
        c.actuator.name()
    );
    if let (Some(fp), Some(pv)) = (&exp.feedforward_plant, tr.preview) {
        println!(
            "feedforward: inverse of the delay-free {} model, previewed {pv:.4} s, averaged over each hold interval",
            fp.kind()
        );
    }
    let t0 = tr.window_start() as f64 * tr.ts();
    println!(
        "last stride, {:.3}..{:.3} s (tracking cost = RMS e + {} RMS u):",
        t0,
        tr.horizon() as f64 * tr.ts(),
        tr.scenario.objective.torque_weight
    );
    let cols: Vec<(&str, &TrackMetrics)> = match &report.metrics_pid_only {
        Some(m0) => vec![("PID alone", m0), ("PID + feedforward", m)],
        None => vec![("PID", m)],
    };
    print_table(&cols);
    if let Some(m) = &report.margins {
        println!("{}", m.line());
        for n in &m.notes {
            println!("  note: {n}");
        }
    }
    for w in &report.warnings {
        println!("warning: {w}");
    }
    if let Some(note) = cannot_track(report, exp.feedforward_plant.is_some()) {
        println!("note: {note}");
    }
    Ok(())
}

/// The last stride's RMS error above a tenth of the reference's range: the gains do not track
/// this gait at this cadence. Says so, and where better tracking comes from.
fn cannot_track(r: &track::TrackReport, feedforward: bool) -> Option<String> {
    let m = &r.metrics;
    let w = r.window_start.min(r.trace.r.len());
    let last = &r.trace.r[w..];
    let (lo, hi) = last
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let range = hi - lo;
    if !range.is_finite() || range <= 0.0 || m.last_stride.rms <= 0.1 * range {
        return None;
    }
    let mut s = format!(
        "these gains cannot track this gait at this cadence: RMS error {:.1} deg over a {:.1} deg range",
        m.last_stride.rms, range
    );
    if !feedforward {
        s.push_str("; add --feedforward (the inverse model's torque), or tune for the gait with `ibl-gpu tune --objective gait` and pass its --gains");
    } else {
        s.push_str("; tune for the gait with `ibl-gpu tune --objective gait` and pass its --gains");
    }
    Some(s)
}

/// Several gain sets on the same gait: one table, one CSV, one figure.
fn overlay(
    a: &TrackArgs,
    exp: &GaitExperiment,
    reports: &[(GainSet, track::TrackReport)],
    mut settings: ibl_gpu::io::config::Settings,
    mut outputs: Outputs,
) -> Result<()> {
    let tr = &exp.tracking;
    let t0 = &reports[0].1.trace;
    if let Some(path) = &a.out {
        let ff_col: Vec<f64> = (0..tr.horizon())
            .map(|k| tr.scenario.feedforward_at(k))
            .collect();
        let mut header = vec!["t".to_string(), "reference".to_string()];
        let mut cols: Vec<&[f64]> = vec![&t0.t, &t0.r];
        for (set, r) in reports {
            let l = csv_label(&set.label);
            header.extend([
                format!("angle_{l}"),
                format!("error_{l}"),
                format!("torque_{l}"),
            ]);
            cols.extend([
                r.trace.y.as_slice(),
                r.trace.e.as_slice(),
                r.trace.u.as_slice(),
            ]);
        }
        header.push("feedforward".into());
        cols.push(&ff_col);
        let header: Vec<&str> = header.iter().map(String::as_str).collect();
        outputs.put_csv(path, &header, &cols)?;
    }
    if let Some(path) = &a.plot {
        let mut angle = vec![Series::new("reference (gait)", &t0.t, &t0.r, 7).dashed()];
        let mut err = Vec::new();
        let mut torque = Vec::new();
        for (i, (set, r)) in reports.iter().enumerate() {
            let t = &r.trace;
            angle.push(Series::new(set.label.clone(), &t.t, &t.y, i));
            err.push(Series::new(set.label.clone(), &t.t, &t.e, i));
            torque.push(Series::stairs(set.label.clone(), &t.t, &t.u, i));
        }
        let panel = |title: &str, y: &str, series| Panel {
            title: title.into(),
            x_label: "time / s".into(),
            y_label: y.into(),
            series,
            log_y: false,
        };
        outputs.put_plot(
            path,
            &[
                panel(
                    "Gait tracking of the knee (Fig. 14)",
                    "knee flexion / deg",
                    angle,
                ),
                panel("Tracking error (Fig. 15)", "reference - angle / deg", err),
                panel("Knee torque (zero-order hold)", "torque u / N m", torque),
            ],
        )?;
    }
    outputs.publish()?;
    settings.simulation.ts = tr.ts();
    settings.simulation.horizon = tr.horizon();
    if a.json {
        let runs: Vec<serde_json::Value> = reports
            .iter()
            .map(|(set, r)| {
                let mut v = serde_json::to_value(r).unwrap_or_default();
                v["label"] = set.label.clone().into();
                v["gains_source"] = set.source.clone().into();
                v
            })
            .collect();
        let mut v = serde_json::json!({
            "version": ibl_gpu::VERSION,
            "command": "track",
            "runs": runs,
        });
        v["track"] = serde_json::to_value(&exp.section)?;
        v["settings"] = serde_json::to_value(&settings)?;
        super::report::stamp(&mut v);
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!(
        "ibl-gpu {} track: {} gain sets",
        ibl_gpu::VERSION,
        reports.len()
    );
    println!(
        "stride {} s x {} strides, Ts = {} s, {} samples; plant {}, actuator {}",
        num(tr.period),
        tr.strides,
        num(tr.ts()),
        tr.horizon(),
        settings.plant.kind(),
        tr.scenario.controller.actuator.name()
    );
    for (set, _) in reports {
        let g = set.gains;
        println!(
            "  {}: kp = {}, kd = {}, ki = {} (from {})",
            set.label,
            num(g.kp),
            num(g.kd),
            num(g.ki),
            set.source
        );
    }
    let cols: Vec<(&str, &TrackMetrics)> = reports
        .iter()
        .map(|(s, r)| (s.label.as_str(), &r.metrics))
        .collect();
    print_table(&cols);
    // The margins of each set's linear loop (ideal actuator; docs/model.md section 8).
    let margin_row = |label: &str, f: &dyn Fn(&ibl_gpu::freq::summary::LoopMargins) -> String| {
        let mut line = format!("  {label:<30}");
        for (_, r) in reports {
            let cell = r.margins.as_ref().map_or("-".to_string(), f);
            line.push_str(&format!("{cell:>20}"));
        }
        println!("{line}");
    };
    let opt = |v: Option<f64>, d: usize| v.map_or("inf".to_string(), |x| format!("{x:.d$}"));
    margin_row("gain margin / dB", &|m| opt(m.gain_margin_db, 2));
    margin_row("phase margin / deg", &|m| opt(m.phase_margin_deg, 1));
    margin_row("Ms", &|m| format!("{:.3}", m.ms));
    margin_row("closed loop", &|m| {
        if m.stable { "stable" } else { "unstable" }.to_string()
    });
    Ok(())
}

fn print_table(cols: &[(&str, &TrackMetrics)]) {
    let row = |label: &str, f: &dyn Fn(&TrackMetrics) -> String| {
        let mut line = format!("  {label:<30}");
        for (_, m) in cols {
            line.push_str(&format!("{:>20}", f(m)));
        }
        println!("{line}");
    };
    let mut head = format!("  {:<30}", "");
    for (name, _) in cols {
        head.push_str(&format!("{name:>20}"));
    }
    println!("{head}");
    row("tracking cost", &|m| format!("{:.4}", m.cost));
    row("RMS error / deg", &|m| format!("{:.4}", m.last_stride.rms));
    row("max |error| / deg", &|m| {
        format!("{:.4}", m.last_stride.max_abs)
    });
    row("stance 0-60 % RMS / max, deg", &|m| {
        format!("{:.3} / {:.3}", m.stance.rms, m.stance.max_abs)
    });
    row("swing 60-100 % RMS / max, deg", &|m| {
        format!("{:.3} / {:.3}", m.swing.rms, m.swing.max_abs)
    });
    row("peak flexion ref / knee, deg", &|m| {
        format!("{:.2} / {:.2}", m.peak.reference, m.peak.angle)
    });
    row("peak flexion error / deg", &|m| {
        format!("{:+.3}", m.peak.error)
    });
    row("peak timing error / s (%)", &|m| {
        format!(
            "{:+.4} ({:+.1})",
            m.peak.timing_error, m.peak.timing_error_percent
        )
    });
    row("torque peak / RMS, N m", &|m| {
        format!("{:.2} / {:.2}", m.torque_peak, m.torque_rms)
    });
    row("samples at a torque limit", &|m| {
        format!("{} / {}", m.saturated_last_stride, m.samples_last_stride)
    });
}

fn panels(
    tr: &Tracking,
    g: Gains,
    t: &Trace,
    m: &TrackMetrics,
    pid_only: Option<&Trace>,
) -> Vec<Panel> {
    let with_ff = pid_only.is_some();
    let label = if with_ff {
        "knee angle (PID + feedforward)"
    } else {
        "knee angle"
    };
    let mut angle = vec![
        Series::new("reference (gait)", &t.t, &t.r, 7).dashed(),
        Series::new(label, &t.t, &t.y, 0),
    ];
    let mut err = vec![Series::new(
        if with_ff {
            "error (PID + feedforward)"
        } else {
            "error"
        },
        &t.t,
        &t.e,
        1,
    )];
    let mut torque = vec![Series::stairs("torque u", &t.t, &t.u, 2)];
    if let Some(p) = pid_only {
        angle.push(Series::new("knee angle (PID alone)", &p.t, &p.y, 3));
        err.push(Series::new("error (PID alone)", &p.t, &p.e, 3));
        torque.push(Series::stairs("torque (PID alone)", &p.t, &p.u, 3));
    }
    let mut out = vec![
        Panel {
            title: format!(
                "Gait tracking of the knee (Fig. 14), kp={} kd={} ki={}",
                g.kp, g.kd, g.ki
            ),
            x_label: "time / s".into(),
            y_label: "knee flexion / deg".into(),
            series: angle,
            log_y: false,
        },
        Panel {
            title: format!(
                "Tracking error (Fig. 15), last stride RMS {:.3} deg, max {:.3} deg",
                m.last_stride.rms, m.last_stride.max_abs
            ),
            x_label: "time / s".into(),
            y_label: "reference - angle / deg".into(),
            series: err,
            log_y: false,
        },
        Panel {
            title: "Knee torque".into(),
            x_label: "time / s".into(),
            y_label: "torque u / N m".into(),
            series: torque,
            log_y: false,
        },
    ];
    // Its own panel: the inverse may ask for far more than the limits let through.
    if !tr.scenario.feedforward.is_empty() {
        let ff: Vec<f64> = (0..t.t.len())
            .map(|k| tr.scenario.feedforward_at(k))
            .collect();
        out.push(Panel {
            title: "Feedforward torque (before the limits)".into(),
            x_label: "time / s".into(),
            y_label: "feedforward u_ff / N m".into(),
            series: vec![Series::new("u_ff", &t.t, &ff, 4)],
            log_y: false,
        });
    }
    out
}

/// `tune --objective gait`'s winner against the paper's gains on the gait.
pub fn print_gait_comparison(g: &GaitComparison) {
    println!(
        "gait tracking, last of {} strides of {} s at Ts = {} s{}:",
        g.strides,
        g.stride_time,
        g.ts,
        if g.feedforward {
            ", PID + feedforward"
        } else {
            ""
        }
    );
    print_table(&[("paper gains", &g.paper_gains), ("tuned", &g.tuned_gains)]);
}
