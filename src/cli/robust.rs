//! `ibl-gpu robust`: GA-tune over an ensemble of plants drawn around the model (or read from a
//! file) with a robust statistic, then compare the robust and the nominal winner on a held-out
//! ensemble drawn with another seed.
//!
//! The tuning is `ibl-gpu tune`'s: the project's GA on the batch evaluator `--device` picks (the
//! GPU evaluates pop x M closed loops per generation), then the best few re-scored in f64 on the
//! whole tuning ensemble. The nominal winner is tuned the same way on the nominal plant alone.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ibl_gpu::experiments::robust::{self, EnsembleReport};
use ibl_gpu::experiments::statistics::Statistic;
use ibl_gpu::ga::{GaConfig, GaKind};
use ibl_gpu::io::config::Settings;
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::{Panel, Series};
use ibl_gpu::plant::ensemble::Sampling;
use ibl_gpu::setup::{self, GaDefaults, RobustSection};

use super::args::{BoxArgs, DeviceArgs, GaChoice, Progress, SimArgs, json_with_settings, set};
use super::constraints::{ConstraintArgs, print_constrained};

#[derive(Debug, Args)]
pub struct RobustArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub search_box: BoxArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    #[command(flatten)]
    pub constraints: ConstraintArgs,
    /// Parameter ranges around the model: `K=10%,T1=20%,L=0.05` (relative %, absolute +-, or
    /// `lo..hi`) on K, T1, T2, T3, Tz, Tw, Zeta, L [default: K=10%,T1=20%,T2=20%,L=0.05, or the
    /// `[robust]` table's]
    #[arg(long)]
    pub uncertainty: Option<String>,
    /// A JSON list of plant models to tune over instead of drawing (also the held-out set)
    #[arg(long, value_name = "FILE.json")]
    pub models: Option<PathBuf>,
    /// Plants M in the tuning ensemble [default: 64, or the `[robust]` table's]
    #[arg(long)]
    pub plants: Option<usize>,
    /// Plants in the held-out ensemble [default: M]
    #[arg(long)]
    pub eval_plants: Option<usize>,
    /// How the ensembles are drawn [default: lhs, or the `[robust]` table's]
    #[arg(long, value_enum)]
    pub sampling: Option<Sampling>,
    /// Seed of the tuning ensemble [default: 1, or the `[robust]` table's]
    #[arg(long)]
    pub seed: Option<u64>,
    /// Seed of the held-out ensemble [default: 2, or the `[robust]` table's]
    #[arg(long)]
    pub eval_seed: Option<u64>,
    /// Robust statistic of the per-plant cost [default: cvar, or the `[robust]` table's]
    #[arg(long, value_enum)]
    pub stat: Option<Statistic>,
    /// CVaR level alpha in (0, 1): the mean of the worst (1 - alpha) share [default: 0.9, or
    /// the `[robust]` table's]
    #[arg(long, allow_hyphen_values = true)]
    pub cvar_alpha: Option<f64>,
    /// Which GA; the rest of its settings come from the `[ga]` table of --config [default: modern]
    #[arg(long, value_enum)]
    pub ga: Option<GaKind>,
    /// GA population [default: 64, or the `[ga]` table's]
    #[arg(long)]
    pub pop: Option<usize>,
    /// GA generations [default: 40, or the `[ga]` table's]
    #[arg(long)]
    pub generations: Option<usize>,
    /// GA seed [default: 1, or the `[ga]` table's]
    #[arg(long)]
    pub ga_seed: Option<u64>,
    /// Individuals of each final population re-scored in f64 on the whole ensemble [default: 32]
    #[arg(long)]
    pub rescore: Option<usize>,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
    /// Write the JSON report to this file
    #[arg(long, value_name = "FILE.json")]
    pub out: Option<PathBuf>,
    /// Draw the per-plant distributions (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// No progress bar and no device line on stderr (warnings still print)
    #[arg(long, short)]
    pub quiet: bool,
}

/// Robust tuning is pop x M closed loops per individual-generation, so its defaults are far
/// smaller than `tune`'s (4096 x 100).
const DEFAULT_POP: usize = 64;
const DEFAULT_GENERATIONS: usize = 40;
const DEFAULT_GA_SEED: u64 = 1;

/// The `[ga]` table of --config with the robust defaults for what it leaves out, then the flags.
fn ga_config(a: &RobustArgs, settings: &Settings) -> Result<GaConfig> {
    super::args::ga_config(
        settings,
        GaChoice {
            defaults: GaDefaults {
                pop: DEFAULT_POP,
                generations: DEFAULT_GENERATIONS,
                seed: Some(DEFAULT_GA_SEED),
            },
            flag_kind: a.ga,
            flag_pop: a.pop,
            flag_generations: a.generations,
            flag_seed: a.ga_seed,
            flag_rescore: a.rescore,
        },
    )
}

/// The `[robust]` table of --config, then the flags.
fn robust_section(a: &RobustArgs, settings: &Settings) -> Result<RobustSection> {
    let mut s = RobustSection::from_settings(settings)?;
    set(&mut s.uncertainty, a.uncertainty.clone());
    s.models = a.models.clone().or(s.models);
    set(&mut s.plants, a.plants);
    s.eval_plants = a.eval_plants.or(s.eval_plants);
    set(&mut s.sampling, a.sampling);
    set(&mut s.seed, a.seed);
    set(&mut s.eval_seed, a.eval_seed);
    set(&mut s.stat, a.stat);
    set(&mut s.cvar_alpha, a.cvar_alpha);
    Ok(s)
}

pub fn run(a: RobustArgs) -> Result<()> {
    let mut settings = a.sim.settings()?;
    settings.controller.validate()?;
    let section = robust_section(&a, &settings)?;
    let robust = section.statistic()?;
    let spec = section.ensembles()?;
    // The report's settings carry the resolved section, so the report reruns as a --config.
    settings.robust = Some(section.to_table()?);
    let ga = ga_config(&a, &settings)?;
    let bounds = a.search_box.bounds(&settings)?;
    let constraints = a.constraints.resolve(&settings)?;
    let horizon = settings.simulation.horizon;
    ibl_gpu::limits::ensemble("plants", spec.plants, horizon)?;
    ibl_gpu::limits::ensemble(
        "eval-plants",
        spec.eval_plants.unwrap_or(spec.plants),
        horizon,
    )?;
    let mut outputs = Outputs::new();
    if let Some(path) = &a.out {
        outputs.file(path).context("--out")?;
    }
    if let Some(path) = &a.plot {
        outputs.plot(path).context("--plot")?;
    }
    let mut study = setup::robust_study(&settings, spec, robust)?;
    study.constraints = constraints;
    let report = robust::run(
        &study,
        &ga,
        &bounds,
        &mut a.device.evaluators().quiet(a.quiet),
        &mut Progress::new(a.quiet, "generations"),
    )?;
    let names = ["robust", "nominal"];
    let (rep_rob, rep_nom_held) = (&report.robust.held_out, &report.nominal.held_out);

    if let Some(path) = &a.plot {
        outputs.put_plot(path, &comparison_panels(names, [rep_rob, rep_nom_held]))?;
    }
    let json = json_with_settings(&report, &["configuration", "settings"], &settings)?;
    if let Some(path) = &a.out {
        outputs.put(path, serde_json::to_string_pretty(&json)?.into_bytes())?;
    }
    outputs.publish()?;
    if a.json {
        println!("{}", serde_json::to_string(&json)?);
        return Ok(());
    }
    let (cfg, t) = (&report.configuration, &report.tuning);
    println!(
        "ibl-gpu {} robust: {:?} (alpha {}) over {} plants (seed {}), actuator {}, {} GA pop {} x {} generations (seed {}) in {:.3} s",
        ibl_gpu::VERSION,
        report.statistic,
        report.cvar_alpha,
        t.plants,
        t.seed,
        report.actuator.name(),
        cfg.ga.kind.name(),
        cfg.ga.pop,
        t.generations,
        report.seed,
        t.elapsed_s
    );
    println!("evaluator: {}", report.evaluator);
    println!(
        "tuning statistic {:.6} (f64 over the {} plants; the GA's f32 value {:.6})",
        report.robust.tuning_statistic, t.plants, report.robust.tuning_statistic_f32
    );
    println!(
        "held-out ensemble: {} plants (seed {}), f64 costs",
        report.held_out.plants, report.held_out.seed
    );
    print!("{}", comparison_table(names, [rep_rob, rep_nom_held]));
    println!(
        "robust statistic on held-out: robust {:.6}  nominal {:.6}",
        rep_rob.robust, rep_nom_held.robust
    );
    println!("robust winner {}", report.robust.margins.line());
    println!(
        "nominal winner {}",
        report.nominal.margins_tuning_ensemble.line()
    );
    for n in &report.robust.margins.notes {
        println!("  note: {n}");
    }
    if let Some(c) = &report.robust.constrained {
        print!("robust winner: ");
        print_constrained(c);
    }
    if let Some(c) = &report.nominal.constrained {
        print!("nominal winner: ");
        print_constrained(c);
    }
    Ok(())
}

/// A text table of two reports side by side (robust vs nominal winner).
fn comparison_table(names: [&str; 2], reps: [&EnsembleReport; 2]) -> String {
    let mut s = String::new();
    s.push_str(&format!("{:<22} {:>14} {:>14}\n", "", names[0], names[1]));
    let row = |s: &mut String, label: &str, f: &dyn Fn(&EnsembleReport) -> f64| {
        s.push_str(&format!(
            "{:<22} {:>14.4} {:>14.4}\n",
            label,
            f(reps[0]),
            f(reps[1])
        ));
    };
    row(&mut s, "kp", &|r| r.gains.kp);
    row(&mut s, "kd", &|r| r.gains.kd);
    row(&mut s, "ki", &|r| r.gains.ki);
    row(&mut s, "cost mean", &|r| r.cost.mean);
    row(&mut s, "cost median", &|r| r.cost.median);
    row(&mut s, "cost p90", &|r| r.cost.p90);
    row(&mut s, "cost CVaR", &|r| r.cost.cvar);
    row(&mut s, "cost worst", &|r| r.cost.max);
    row(&mut s, "overshoot % median", &|r| r.overshoot_dist.median);
    row(&mut s, "overshoot % worst", &|r| r.overshoot_dist.max);
    row(&mut s, "settling s median", &|r| r.settling_dist.median);
    row(&mut s, "settling s worst", &|r| r.settling_dist.max);
    row(&mut s, "unsettled plants", &|r| r.unsettled as f64);
    row(&mut s, "stable fraction", &|r| r.stable_fraction);
    s
}

/// Sorted per-plant cost, overshoot and settling time of the two reports (empirical quantile
/// curves), one panel each.
fn comparison_panels(names: [&str; 2], reps: [&EnsembleReport; 2]) -> Vec<Panel> {
    let curve = |v: &[f64]| {
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        let n = s.len().max(1) as f64;
        let xs: Vec<f64> = (0..s.len()).map(|i| (i as f64 + 0.5) / n).collect();
        (xs, s)
    };
    let panel = |title: &str, y: &str, f: &dyn Fn(&EnsembleReport) -> &[f64]| {
        let series = (0..2)
            .map(|i| {
                let (x, yv) = curve(f(reps[i]));
                let s = Series::new(names[i], &x, &yv, i);
                if i == 1 { s.dashed() } else { s }
            })
            .collect();
        Panel {
            title: title.into(),
            x_label: "share of plants (empirical quantile)".into(),
            y_label: y.into(),
            series,
            log_y: false,
        }
    };
    vec![
        panel(
            "Per-plant cost, sorted (held-out ensemble)",
            "cost J (dimensionless)",
            &|r| &r.costs,
        ),
        panel("Overshoot, sorted", "overshoot / %", &|r| &r.overshoot),
        panel("Settling time (2 %), sorted", "settling time / s", &|r| {
            &r.settling_time
        }),
    ]
}
