//! `ibl-gpu simulate`: one closed-loop run with given gains, scored in f64.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::json;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::control::stepinfo::StepInfo;
use ibl_gpu::error::non_negative;
use ibl_gpu::experiments::simulate::details;
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::step_panels;

use super::args::SimArgs;

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Proportional gain [default: the paper's 0.6733]
    #[arg(long, allow_hyphen_values = true)]
    pub kp: Option<f64>,
    /// Derivative gain (parallel form) [default: the paper's 0.7145]
    #[arg(long, conflicts_with = "td", allow_hyphen_values = true)]
    pub kd: Option<f64>,
    /// Integral gain (parallel form) [default: the paper's 0.0952]
    #[arg(long, conflicts_with = "ti", allow_hyphen_values = true)]
    pub ki: Option<f64>,
    /// Integral time of the ideal form kp (1 + 1/(Ti s) + Td s); `inf` for none
    #[arg(long, requires = "kp", allow_hyphen_values = true)]
    pub ti: Option<f64>,
    /// Derivative time of the ideal form
    #[arg(long, requires = "kp", allow_hyphen_values = true)]
    pub td: Option<f64>,
    #[command(flatten)]
    pub sim: SimArgs,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    pub json: bool,
    /// Write t, r, y, u, e per sample to this CSV file
    #[arg(long, value_name = "FILE.csv")]
    pub out: Option<PathBuf>,
    /// Draw the step response and the torque (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

impl SimulateArgs {
    fn gains(&self) -> Result<Gains> {
        let p = Gains::PAPER;
        let kp = self.kp.unwrap_or(p.kp);
        let g = if self.ti.is_some() || self.td.is_some() {
            Gains::from_ideal(kp, self.ti.unwrap_or(f64::INFINITY), self.td.unwrap_or(0.0))?
        } else {
            Gains::new(kp, self.kd.unwrap_or(p.kd), self.ki.unwrap_or(p.ki))
        };
        non_negative("kp", g.kp)?;
        non_negative("kd", g.kd)?;
        non_negative("ki", g.ki)?;
        Ok(g)
    }
}

pub fn run(a: SimulateArgs) -> Result<()> {
    let g = a.gains()?;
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
    let d = details(&sc, &settings.plant, g)?;
    let (ev, info) = (&d.ev, &d.info);
    let tr = &ev.trace;

    if let Some(path) = &a.out {
        outputs.put_csv(
            path,
            &["t", "r", "y", "u", "e"],
            &[&tr.t, &tr.r, &tr.y, &tr.u, &tr.e],
        )?;
    }
    if let Some(path) = &a.plot {
        outputs.put_plot(
            path,
            &step_panels(
                format!(
                    "Step response, kp={} kd={} ki={}, J={:.4}",
                    g.kp, g.kd, g.ki, ev.cost
                ),
                tr,
            ),
        )?;
    }
    outputs.publish()?;

    let p = &sc.plant;
    if a.json {
        let report = json!({
            "version": ibl_gpu::VERSION,
            "command": "simulate",
            "gains": g,
            "cost": ev.cost,
            "objective": settings.objective.kind,
            "terms": ev.terms,
            "sums": ev.sums,
            "step_info": info,
            "discretisation": { "ts": p.ts, "d": p.d, "tau": p.tau, "order": p.order() },
            "settings": settings,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!("ibl-gpu {} simulate", ibl_gpu::VERSION);
    println!(
        "plant {}: delay {} s = {} samples + {:.6} s at Ts = {} s ({} mode), horizon {} samples",
        settings.plant.kind(),
        settings.plant.delay(),
        p.d,
        p.tau,
        p.ts,
        settings.simulation.delay_mode.name(),
        sc.horizon
    );
    println!(
        "gains kp = {}, kd = {}, ki = {}   loop {}",
        g.kp,
        g.kd,
        g.ki,
        settings.controller.loop_order.name()
    );
    match ev.terms {
        Some(t) => {
            println!("J = {:.6}", ev.cost);
            println!("  w1 sum|e|      = {:.6}", t.error);
            println!("  w2 sum u^2     = {:.6}", t.effort);
            println!("  w4 penalty     = {:.6}", t.penalty);
            println!("  w3 t_u         = {:.6}   (t_u = {} s)", t.rise, t.t_u);
        }
        None => println!("cost ({:?}) = {:.6}", settings.objective.kind, ev.cost),
    }
    print_step_info(info);
    Ok(())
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
