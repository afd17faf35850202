//! `ibl-gpu margins`: gain, phase and delay margins, Ms, Mt and bandwidth of the loop with given
//! gains, every crossing listed, in the sampled view (the loop the simulators step) or the
//! continuous one; Bode, Nyquist and |S|, |T| figures.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use serde_json::{Value, json};

use ibl_gpu::control::controller::Gains;
use ibl_gpu::freq::constraints::Constraints;
use ibl_gpu::freq::margins::Margins;
use ibl_gpu::freq::notes::nonlinear_notes;
use ibl_gpu::freq::{Analysis, Domain, LoopModel, plot};
use ibl_gpu::io::output::Outputs;

use super::args::SimArgs;
use super::gains::GainArgs;

#[derive(Debug, Args)]
pub struct MarginsArgs {
    #[command(flatten)]
    pub gains: GainArgs,
    #[command(flatten)]
    pub sim: SimArgs,
    /// `sampled`: the loop the simulators step (exact ZOH with the delay, the discrete PID);
    /// `continuous`: C(s) G(s) e^{-sL} with the PID written down [default: sampled]
    #[arg(long, value_name = "sampled|continuous")]
    pub domain: Option<String>,
    /// Top of the band in rad/s [default: pi/Ts; the sampled view allows no more]
    #[arg(long, value_name = "RAD_S", allow_hyphen_values = true)]
    pub omega_max: Option<f64>,
    /// Check the loop against a maximum sensitivity limit (> 1)
    #[arg(long, allow_hyphen_values = true)]
    pub ms_max: Option<f64>,
    /// Check the loop against a phase margin limit in degrees
    #[arg(long, value_name = "DEG", allow_hyphen_values = true)]
    pub pm_min: Option<f64>,
    /// Check the loop against a gain margin limit (a ratio > 1)
    #[arg(long, value_name = "RATIO", allow_hyphen_values = true)]
    pub gm_min: Option<f64>,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
    /// Draw Bode, Nyquist and |S|, |T| (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("inf".to_string(), |x| format!("{x:.digits$}"))
}

pub fn run(a: MarginsArgs) -> Result<()> {
    let g = a.gains.one("margins")?.gains;
    let domain = match &a.domain {
        Some(d) => Domain::parse(d)?,
        None => Domain::Sampled,
    };
    let constraints = Constraints {
        ms_max: a.ms_max,
        pm_min: a.pm_min,
        gm_min: a.gm_min,
    };
    constraints.validate()?;
    let settings = a.sim.settings()?;
    let sc = settings.scenario()?;
    let mut outputs = Outputs::new();
    if let Some(path) = &a.plot {
        outputs.plot(path).context("--plot")?;
    }
    let model = match domain {
        Domain::Sampled => LoopModel::sampled(&sc),
        Domain::Continuous => LoopModel::continuous(&settings.plant.transfer_function()?, &sc),
    };
    let analysis = Analysis::new(model, &sc, a.omega_max)?;
    let m = analysis.margins(g);
    let notes = nonlinear_notes(&sc, g);
    let verdict = (!constraints.is_empty()).then(|| constraints.check(&m));

    if let Some(path) = &a.plot {
        let title = format!(
            "{} loop, kp={} kd={} ki={}: GM {} dB, PM {} deg, Ms {:.3}",
            domain.name(),
            g.kp,
            g.kd,
            g.ki,
            opt(m.gain_margin_db, 2),
            opt(m.phase_margin_deg, 2),
            m.ms
        );
        outputs.put(path, plot::render_margins(path, &analysis, g, &m, &title)?)?;
    }
    outputs.publish()?;

    let p = &sc.plant;
    if a.json {
        let mut report = serde_json::to_value(&m)?;
        let obj = report
            .as_object_mut()
            .expect("margins serialise to an object");
        let extra = json!({
            "version": ibl_gpu::VERSION,
            "command": "margins",
            "gains": g,
            "notes": notes,
            "open_loop": analysis.open_loop(),
            "constraints": if constraints.is_empty() { Value::Null } else { json!(constraints) },
            "verdict": verdict,
            "discretisation": { "ts": p.ts, "d": p.d, "tau": p.tau, "order": p.order() },
            "settings": settings,
        });
        for (k, v) in extra.as_object().expect("an object") {
            obj.insert(k.clone(), v.clone());
        }
        super::report::stamp(&mut report);
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    print_table(&m, g, &settings, &sc, domain);
    if let Some(v) = &verdict {
        if v.feasible {
            println!("constraints met");
        } else {
            println!("constraints missed: {}", v.violations.join("; "));
        }
    }
    for n in &notes {
        println!("note: {n}");
    }
    Ok(())
}

fn print_table(
    m: &Margins,
    g: Gains,
    settings: &ibl_gpu::io::config::Settings,
    sc: &ibl_gpu::sim::scenario::Scenario,
    domain: Domain,
) {
    let p = &sc.plant;
    println!(
        "ibl-gpu {} margins ({} loop)",
        ibl_gpu::VERSION,
        domain.name()
    );
    println!(
        "plant {}: delay {} s = {} samples + {:.6} s at Ts = {} s ({} mode), loop {}",
        settings.plant.kind(),
        settings.plant.delay(),
        p.d,
        p.tau,
        p.ts,
        settings.simulation.delay_mode.name(),
        settings.controller.loop_order.name()
    );
    println!("gains kp = {}, kd = {}, ki = {}", g.kp, g.kd, g.ki);
    println!(
        "band {:.4e} .. {:.4} rad/s",
        m.band_rad_s[0], m.band_rad_s[1]
    );
    match (m.gain_margin, m.gain_margin_db, m.phase_crossover_rad_s) {
        (Some(gm), Some(db), Some(w)) => {
            println!("gain margin    {gm:.6} ({db:.4} dB) at {w:.6} rad/s")
        }
        _ => println!("gain margin    inf (no phase crossover in the band)"),
    }
    match (m.phase_margin_deg, m.gain_crossover_rad_s) {
        (Some(pm), Some(w)) => println!("phase margin   {pm:.4} deg at {w:.6} rad/s"),
        _ => println!("phase margin   inf (no gain crossover in the band)"),
    }
    println!("delay margin   {} s", opt(m.delay_margin_s, 6));
    println!("Ms             {:.6} at {:.6} rad/s", m.ms, m.ms_rad_s);
    println!("Mt             {:.6} at {:.6} rad/s", m.mt, m.mt_rad_s);
    println!(
        "bandwidth      {} rad/s (-3 dB of r -> y)",
        opt(m.bandwidth_rad_s, 6)
    );
    let nyq = match m.nyquist {
        Some(n) => format!(
            "; Nyquist: {} ({} half turns, {} needed)",
            if n.stable { "stable" } else { "unstable" },
            n.half_turns,
            n.expected_half_turns
        ),
        None => String::new(),
    };
    println!(
        "closed loop    {} (sampled-loop spectral radius {:.6}){nyq}",
        if m.stable { "stable" } else { "unstable" },
        m.spectral_radius
    );
    for c in &m.phase_crossovers {
        println!(
            "  phase crossover {:.6} rad/s: GM {:.6} ({:.4} dB)",
            c.omega, c.gain_margin, c.gain_margin_db
        );
    }
    for c in &m.gain_crossovers {
        println!(
            "  gain crossover  {:.6} rad/s: PM {:.4} deg, DM {:.6} s",
            c.omega, c.phase_margin_deg, c.delay_margin_s
        );
    }
}
