//! `ibl-gpu simulate`: closed-loop runs with given gains, scored in f64; several gain sets
//! (`--gains A --gains B`) share the settings and are overlaid in one table, CSV and figure.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use ibl_gpu::control::stepinfo::StepInfo;
use ibl_gpu::experiments::simulate::{Details, MarginSummary, details, margin_summary};
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::overlay_step_panels;

use super::args::SimArgs;
use super::gains::{GainArgs, GainSet};
use super::report::{csv_label, num, stamp};

#[derive(Debug, Args)]
pub struct SimulateArgs {
    #[command(flatten)]
    pub gains: GainArgs,
    #[command(flatten)]
    pub sim: SimArgs,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    pub json: bool,
    /// Write t, r, y, u, e per sample to this CSV file (y, u, e per gain set with several)
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Draw the step response and the torque (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

/// One gain set's run.
struct Run {
    set: GainSet,
    d: Details,
    margins: Option<MarginSummary>,
}

pub fn run(a: SimulateArgs) -> Result<()> {
    let sets = a.gains.sets()?;
    let settings = a.sim.settings()?;
    let sc = settings.scenario()?;
    // --out and --plot are checked before the run and written together, or neither.
    let mut outputs = Outputs::new();
    if let Some(path) = &a.out {
        outputs.file(path).context("--out")?;
    }
    if let Some(path) = &a.plot {
        outputs.plot(path).context("--plot")?;
    }
    let mut runs = Vec::with_capacity(sets.len());
    for set in sets {
        let d = details(&sc, &settings.plant, set.gains)?;
        // The margins are of the linear loop: only where the ideal actuator makes it one.
        let margins = margin_summary(&sc, set.gains).ok();
        runs.push(Run { set, d, margins });
    }
    let many = runs.len() > 1;

    if let Some(path) = &a.out {
        let tr0 = &runs[0].d.ev.trace;
        if many {
            let mut header = vec!["t".to_string(), "r".to_string()];
            let mut cols: Vec<&[f64]> = vec![&tr0.t, &tr0.r];
            for r in &runs {
                let l = csv_label(&r.set.label);
                header.extend([format!("y_{l}"), format!("u_{l}"), format!("e_{l}")]);
                let tr = &r.d.ev.trace;
                cols.extend([tr.y.as_slice(), tr.u.as_slice(), tr.e.as_slice()]);
            }
            let header: Vec<&str> = header.iter().map(String::as_str).collect();
            outputs.put_csv(path, &header, &cols)?;
        } else {
            outputs.put_csv(
                path,
                &["t", "r", "y", "u", "e"],
                &[&tr0.t, &tr0.r, &tr0.y, &tr0.u, &tr0.e],
            )?;
        }
    }
    if let Some(path) = &a.plot {
        let title = if many {
            format!("Step response, {} gain sets", runs.len())
        } else {
            let (g, j) = (runs[0].set.gains, runs[0].d.ev.cost);
            format!(
                "Step response, kp={} kd={} ki={}, J={}",
                num(g.kp),
                num(g.kd),
                num(g.ki),
                num(j)
            )
        };
        let traces: Vec<(&str, &ibl_gpu::sim::sim64::Trace)> = runs
            .iter()
            .map(|r| {
                let l = if many { r.set.label.as_str() } else { "" };
                (l, &r.d.ev.trace)
            })
            .collect();
        outputs.put_plot(path, &overlay_step_panels(title, &traces))?;
    }
    outputs.publish()?;

    let p = &sc.plant;
    if a.json {
        let one = |r: &Run| {
            json!({
                "label": r.set.label,
                "gains_source": r.set.source,
                "gains": r.set.gains,
                "cost": r.d.ev.cost,
                "terms": r.d.ev.terms,
                "sums": r.d.ev.sums,
                "step_info": r.d.info,
                "margins": r.d.margins,
            })
        };
        let mut report = json!({
            "version": ibl_gpu::VERSION,
            "command": "simulate",
            "objective": settings.objective.kind,
            "discretisation": { "ts": p.ts, "d": p.d, "tau": p.tau, "order": p.order() },
            "settings": settings,
        });
        let obj = report.as_object_mut().expect("an object");
        if many {
            obj.insert("runs".into(), runs.iter().map(one).collect());
        } else if let serde_json::Value::Object(m) = one(&runs[0]) {
            obj.extend(m);
        }
        stamp(&mut report);
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("ibl-gpu {} simulate", ibl_gpu::VERSION);
    println!(
        "plant {} ({}): delay {} s = {} samples + {} s at Ts = {} s ({} mode); actuator {}; horizon {} samples ({} s)",
        settings.plant.kind(),
        plant_source(&a.sim),
        num(settings.plant.delay()),
        p.d,
        num(p.tau),
        num(p.ts),
        settings.simulation.delay_mode.name(),
        settings.controller.actuator.name(),
        sc.horizon,
        num(sc.horizon as f64 * p.ts)
    );
    if many {
        print_table(&runs, &settings);
        return Ok(());
    }
    let r = &runs[0];
    let (g, ev, info) = (r.set.gains, &r.d.ev, &r.d.info);
    println!(
        "gains kp = {}, kd = {}, ki = {} (from {})   loop {}",
        num(g.kp),
        num(g.kd),
        num(g.ki),
        r.set.source,
        settings.controller.loop_order.name()
    );
    match ev.terms {
        Some(t) => {
            println!("J = {:.6}", ev.cost);
            println!("  w1 sum|e|      = {:.6}", t.error);
            println!("  w2 sum u^2     = {:.6}", t.effort);
            println!("  w4 penalty     = {:.6}", t.penalty);
            println!(
                "  w3 t_u         = {:.6}   (t_u = {} s)",
                t.rise,
                num(t.t_u)
            );
        }
        None => println!("cost ({:?}) = {:.6}", settings.objective.kind, ev.cost),
    }
    print_step_info(info);
    println!("{}", r.d.margins.line());
    for n in &r.d.margins.notes {
        println!("  note: {n}");
    }
    Ok(())
}

/// Where the plant came from, for the header.
pub fn plant_source(sim: &SimArgs) -> String {
    match (&sim.plant, &sim.config) {
        (Some(p), _) => format!("from {}", p.display()),
        (None, Some(c)) => format!("from the configuration {}", c.display()),
        (None, None) => "the paper's eq. 4".into(),
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("inf".to_string(), |x| format!("{x:.digits$}"))
}

/// One row per gain set: gains, J, step metrics and margins.
fn print_table(runs: &[Run], settings: &ibl_gpu::io::config::Settings) {
    let w = runs
        .iter()
        .map(|r| r.set.label.len())
        .max()
        .unwrap_or(5)
        .max(5);
    println!(
        "{:w$}  {:>8} {:>8} {:>8}  {:>10}  {:>7} {:>8} {:>7}  {:>7} {:>7} {:>6}",
        "label",
        "kp",
        "kd",
        "ki",
        if settings.objective.kind == ibl_gpu::control::objective::ObjectiveKind::Paper {
            "J"
        } else {
            "cost"
        },
        "rise/s",
        "settle/s",
        "OS/%",
        "GM/dB",
        "PM/deg",
        "Ms"
    );
    for r in runs {
        let (g, i) = (r.set.gains, &r.d.info);
        let (gm, pm, ms) = match &r.margins {
            Some(m) => (
                opt(m.gain_margin_db, 2),
                opt(m.phase_margin_deg, 1),
                format!("{:.3}", m.ms),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        println!(
            "{:w$}  {:>8.4} {:>8.4} {:>8.4}  {:>10.4}  {:>7.3} {:>8.3} {:>7.2}  {:>7} {:>7} {:>6}",
            r.set.label,
            g.kp,
            g.kd,
            g.ki,
            r.d.ev.cost,
            i.rise_time,
            i.settling_time,
            i.overshoot,
            gm,
            pm,
            ms
        );
    }
    for r in runs {
        println!("  {}: {}", r.set.label, r.set.source);
    }
}

pub fn print_step_info(i: &StepInfo) {
    println!(
        "step metrics (python-control step_info; final value {:.6}):",
        i.steady_state_value
    );
    println!(
        "  rise time {:.4} s, settling time {:.4} s",
        i.rise_time, i.settling_time
    );
    println!(
        "  overshoot {:.4} %, undershoot {:.4} %",
        i.overshoot, i.undershoot
    );
    println!("  peak {:.6} at {:.4} s", i.peak, i.peak_time);
}
