//! `ibl-gpu robust`: GA-tune over an ensemble of plants drawn around the model (or read from a
//! file) with a robust statistic, then compare the robust and the nominal winner on a held-out
//! ensemble drawn with another seed.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use serde_json::json;

use ibl_gpu::batch::{BatchEvaluator, Problem};
use ibl_gpu::controller::Actuator;
use ibl_gpu::output::write_string;
use ibl_gpu::plot::draw;
use ibl_gpu::robust::{self, EnsembleEvaluator, Robust, Sampling, SearchSettings, Statistic};

use super::args::SimArgs;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ActuatorKind {
    Ideal,
    MrDamper,
}

#[derive(Debug, Args)]
pub struct RobustArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    /// Parameter ranges around the model: `K=10%,T1=20%,L=0.05` (relative %, absolute +-, or
    /// `lo..hi`) on K, T1, T2, T3, Tz, Tw, Zeta, L
    #[arg(long, default_value = "K=10%,T1=20%,T2=20%,L=0.05")]
    pub uncertainty: String,
    /// A JSON list of plant models to tune over instead of drawing (also the held-out set)
    #[arg(long, value_name = "FILE.json")]
    pub models: Option<PathBuf>,
    /// Plants M in the tuning ensemble
    #[arg(long, default_value_t = 64)]
    pub plants: usize,
    /// Plants in the held-out ensemble [default: M]
    #[arg(long)]
    pub eval_plants: Option<usize>,
    #[arg(long, value_enum, default_value_t = Sampling::Lhs)]
    pub sampling: Sampling,
    /// Seed of the tuning ensemble
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seed of the held-out ensemble
    #[arg(long, default_value_t = 2)]
    pub eval_seed: u64,
    /// Robust statistic of the per-plant cost
    #[arg(long, value_enum, default_value_t = Statistic::Cvar)]
    pub stat: Statistic,
    /// CVaR level alpha in (0, 1): the mean of the worst (1 - alpha) share
    #[arg(long, default_value_t = 0.9, allow_hyphen_values = true)]
    pub cvar_alpha: f64,
    /// GA population
    #[arg(long, default_value_t = 64)]
    pub pop: usize,
    /// GA generations
    #[arg(long, default_value_t = 40)]
    pub generations: usize,
    /// GA seed
    #[arg(long, default_value_t = 1)]
    pub ga_seed: u64,
    /// Actuator between the PID and the knee
    #[arg(long, value_enum, default_value_t = ActuatorKind::Ideal)]
    pub actuator: ActuatorKind,
    /// MR damper: largest braking torque (N m)
    #[arg(long, default_value_t = 10.0)]
    pub damper_max: f64,
    /// MR damper: off-state viscous coefficient (N m per unit output rate)
    #[arg(long, default_value_t = 0.05)]
    pub damper_off: f64,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
    /// Write the JSON report to this file
    #[arg(long, value_name = "FILE.json")]
    pub out: Option<PathBuf>,
    /// Draw the per-plant distributions (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

pub fn run(a: RobustArgs) -> Result<()> {
    let robust = Robust::new(a.stat, a.cvar_alpha)?;
    let mut settings = a.sim.settings()?;
    if a.actuator == ActuatorKind::MrDamper {
        settings.controller.actuator = Actuator::MrDamper {
            damper_max: a.damper_max,
            damper_off: a.damper_off,
        };
    }
    settings.controller.validate()?;
    let unc = robust::Uncertainty::parse(&a.uncertainty)?;
    let (tune_plants, eval_plants, nominal) = match &a.models {
        Some(path) => {
            let plants = robust::load_models(path)?;
            (plants.clone(), plants, settings.plant.clone())
        }
        None => {
            let m_eval = a.eval_plants.unwrap_or(a.plants);
            let t = robust::draw(&settings.plant, &unc, a.plants, a.sampling, a.seed)?;
            let e = robust::draw(&settings.plant, &unc, m_eval, a.sampling, a.eval_seed)?;
            let nominal = t.nominal.clone();
            (t.plants, e.plants, nominal)
        }
    };
    let tune_problem = robust::problem(&settings, &tune_plants)?;
    let eval_problem = robust::problem(&settings, &eval_plants)?;
    let mut nominal_settings = settings.clone();
    nominal_settings.plant = nominal.clone();
    let nominal_problem = Problem::single(nominal_settings.scenario()?);

    let ga = SearchSettings {
        population: a.pop,
        generations: a.generations,
        seed: a.ga_seed,
        bounds: SearchSettings::PAPER_BOX,
    };
    let t0 = std::time::Instant::now();
    let mut ev = EnsembleEvaluator::new(&tune_problem, robust);
    let (g_rob, j_rob) = robust::search(&mut ev, &ga)?;
    let tune_s = t0.elapsed().as_secs_f64();
    let mut ev_nom = EnsembleEvaluator::new(&nominal_problem, robust);
    let (g_nom, j_nom) = robust::search(&mut ev_nom, &ga)?;

    let rep_rob = robust::ensemble_report(&eval_problem, g_rob, robust)?;
    let rep_nom = robust::ensemble_report(&eval_problem, g_nom, robust)?;
    let names = ["robust", "nominal"];

    if let Some(path) = &a.plot {
        if path.extension().is_none() {
            bail!(
                "--plot {}: the name must end in .svg or .png",
                path.display()
            );
        }
        draw(
            path,
            &robust::comparison_panels(names, [&rep_rob, &rep_nom]),
        )?;
    }
    let report = json!({
        "version": ibl_gpu::VERSION,
        "command": "robust",
        "statistic": robust.stat,
        "cvar_alpha": robust.alpha,
        "actuator": settings.controller.actuator,
        "uncertainty": unc,
        "sampling": a.sampling,
        "tuning": { "plants": tune_plants.len(), "seed": a.seed, "ga": ga, "seconds": tune_s,
                    "evaluator": ev.name() },
        "held_out": { "plants": eval_plants.len(), "seed": a.eval_seed },
        "robust": { "gains": g_rob, "tuning_statistic_f32": j_rob, "held_out": rep_rob },
        "nominal": { "gains": g_nom, "nominal_cost_f32": j_nom, "held_out": rep_nom },
        "nominal_plant": nominal,
        "settings": settings,
    });
    if let Some(path) = &a.out {
        write_string(path, &serde_json::to_string_pretty(&report)?)?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "ibl-gpu {} robust: {:?} (alpha {}) over {} plants (seed {}), actuator {}, GA pop {} x {} generations in {:.2} s",
        ibl_gpu::VERSION,
        robust.stat,
        robust.alpha,
        tune_plants.len(),
        a.seed,
        settings.controller.actuator.name(),
        a.pop,
        a.generations,
        tune_s
    );
    println!(
        "held-out ensemble: {} plants (seed {}), f64 costs",
        eval_plants.len(),
        a.eval_seed
    );
    print!("{}", robust::comparison_table(names, [&rep_rob, &rep_nom]));
    println!(
        "robust statistic on held-out: robust {:.6}  nominal {:.6}",
        rep_rob.robust, rep_nom.robust
    );
    Ok(())
}
