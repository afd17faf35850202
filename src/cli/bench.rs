//! `ibl-gpu bench`: whole GA runs of the paper's problem at several population sizes, on the
//! CPU kernel and (when one opens) the GPU: wall time, evaluations per second, the GA's own
//! share of the GA loop (the loop less the evaluator), the GPU-to-host read-backs a run waited
//! on, and the best J reached (f64). With `--plants M` the problem is robust
//! tuning's: every individual on M plants drawn around the paper's model, reduced by
//! a robust statistic, pop x M closed loops per generation. With a robustness limit
//! (`--ms-max`, `--pm-min`, `--gm-min`) every size also runs under it, alternated with the plain
//! run on the same evaluator, and the constrained row gives its median wall time over the plain
//! one's: what the limit costs, measured in one process.

use std::time::Instant;

use anyhow::Result;
use clap::Args;
use serde::Serialize;
use serde_json::json;

use ibl_gpu::eval::batch::BatchEvaluator;
use ibl_gpu::eval::select::{DeviceChoice, DeviceInfo};
use ibl_gpu::experiments::statistics::{Robust, Statistic};
use ibl_gpu::experiments::{EvaluatorFactory, tune};
use ibl_gpu::ga::{Bounds, GaConfig, GaKind};
use ibl_gpu::io::config::Settings;
use ibl_gpu::plant::ensemble::{Sampling, draw};
use ibl_gpu::plant::uncertainty::Uncertainty;
use ibl_gpu::setup;

use super::args::DeviceArgs;
use super::constraints::{ConstraintArgs, describe};
use ibl_gpu::freq::constraints::Constraints;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Population sizes (without --ga: 30 runs the paper's preset, the others the modern GA)
    #[arg(long, value_delimiter = ',', default_values_t = [30usize, 256, 4096, 65536])]
    pub sizes: Vec<usize>,
    /// The GA of every size, with the settings `ibl-gpu tune --ga GA --pop SIZE` has
    #[arg(long, value_enum)]
    pub ga: Option<GaKind>,
    /// Generations per run
    #[arg(long, default_value_t = 100)]
    pub generations: usize,
    /// Samples per closed-loop run (the paper's P = 100)
    #[arg(long, default_value_t = 100)]
    pub horizon: usize,
    /// Runs per size and device; the fastest is reported (and the median)
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub repeat: u64,
    /// Seed of every run
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Plants per individual: 1 is the paper's problem; more, a robust-tuning ensemble drawn
    /// around it (Latin hypercube, seed 1)
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub plants: u64,
    /// Ranges of the ensemble (as `ibl-gpu robust --uncertainty`)
    #[arg(long, default_value = "K=10%,T1=20%,T2=20%,L=0.05")]
    pub uncertainty: String,
    /// Robust statistic of the ensemble
    #[arg(long, value_enum, default_value_t = Statistic::Cvar)]
    pub stat: Statistic,
    /// CVaR level
    #[arg(long, default_value_t = 0.9)]
    pub cvar_alpha: f64,
    /// cpu: CPU rows only; auto: also a hardware GPU if there is one; gpu: also any adapter
    /// (lavapipe included)
    #[command(flatten)]
    pub device: DeviceArgs,
    /// With a limit, each size runs plain and under it, alternated
    #[command(flatten)]
    pub constraints: ConstraintArgs,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Serialize)]
struct Row {
    device: String,
    evaluator: String,
    ga: GaKind,
    pop: usize,
    generations: usize,
    /// Fastest whole run (GA + evaluation + f64 re-scoring), seconds.
    wall_s: f64,
    wall_median_s: f64,
    evaluations: u64,
    evaluations_per_s: f64,
    /// evaluations x plants per second of the fastest run.
    closed_loops_per_s: f64,
    /// Of the fastest run: the GA loop (what a tune report's `elapsed_s` is: evaluation,
    /// breeding and bookkeeping; the f64 re-scoring after it is the rest of `wall_s`).
    loop_s: f64,
    /// Of the fastest run: time in the loop outside the evaluator (the GA's operators and
    /// bookkeeping).
    ga_s: f64,
    /// `ga_s` / `loop_s`: the GA's own share of the loop.
    ga_share: f64,
    evaluate_s: f64,
    /// GPU-to-host transfers one run waited on (0 on the CPU). A GPU run of the modern GA keeps
    /// its population on the device, and its `evaluate_s` is then the whole device loop
    /// (evaluation and GA passes together), `ga_s` the setup and the host's bookkeeping.
    read_backs: u64,
    /// The run bred on the device (`read_backs` then counts the device loop's polls).
    ga_on_device: bool,
    horizon: usize,
    best_j: f64,
    /// The robustness limits of a constrained row (none: the plain run).
    #[serde(skip_serializing_if = "Option::is_none")]
    constraints: Option<String>,
    /// Of a constrained row: its median wall time over the plain row's (same size and device,
    /// runs alternated), the time in the margins of its fastest run, and whether its winner
    /// meets the limits in f64.
    #[serde(skip_serializing_if = "Option::is_none")]
    wall_ratio: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    margin_s: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    feasible: Option<bool>,
}

fn config(ga: Option<GaKind>, pop: usize, generations: usize, seed: u64) -> GaConfig {
    let base = match ga {
        None if pop == 30 => GaConfig::paper(),
        None => GaConfig::default(),
        Some(kind) => GaConfig {
            kind,
            ..GaConfig::default()
        },
    };
    GaConfig {
        pop,
        generations,
        seed,
        ..base
    }
}

fn bench_device(
    a: &BenchArgs,
    kind: &str,
    ev: &mut dyn BatchEvaluator,
    problem: &ibl_gpu::eval::batch::Problem,
    limits: &Constraints,
    rows: &mut Vec<Row>,
) -> Result<()> {
    let bounds = Bounds::PAPER;
    // The plain run, then (with limits) the constrained one: alternated, so that both see the
    // same state of the machine.
    let mut variants = vec![Constraints::default()];
    if !limits.is_empty() {
        variants.push(*limits);
    }
    for &pop in &a.sizes {
        let cfg = config(a.ga, pop, a.generations, a.seed);
        cfg.validate()?;
        let on_device = cfg.on_device(ev);
        // One untimed run each: first-touch allocations, GPU buffer growth, thread pool start.
        for c in &variants {
            tune::tune_constrained(problem, ev, &cfg, &bounds, c, &mut ())?;
        }
        let mut walls = vec![Vec::new(); variants.len()];
        let mut fastest: Vec<Option<(f64, tune::TuneReport, u64)>> = vec![None; variants.len()];
        for _ in 0..a.repeat.max(1) {
            for (v, c) in variants.iter().enumerate() {
                let before = ev.read_backs();
                let t = Instant::now();
                let (r, _) = tune::tune_constrained(problem, ev, &cfg, &bounds, c, &mut ())?;
                let w = t.elapsed().as_secs_f64();
                walls[v].push(w);
                if fastest[v].as_ref().is_none_or(|f| w < f.0) {
                    fastest[v] = Some((w, r, ev.read_backs() - before));
                }
            }
        }
        for w in &mut walls {
            w.sort_by(f64::total_cmp);
        }
        let median = |v: usize| walls[v][walls[v].len() / 2];
        for (v, (c, best)) in variants.iter().zip(fastest).enumerate() {
            let (wall, r, read_backs) = best.expect("at least one run");
            let constrained = r.constrained.as_ref();
            rows.push(Row {
                device: kind.into(),
                evaluator: r.evaluator.clone(),
                ga: cfg.kind,
                pop,
                generations: r.generations,
                wall_s: wall,
                wall_median_s: median(v),
                evaluations: r.evaluations,
                evaluations_per_s: r.evaluations as f64 / wall,
                closed_loops_per_s: (r.evaluations * problem.scenarios.len() as u64) as f64 / wall,
                loop_s: r.elapsed_s,
                ga_s: r.elapsed_s - r.evaluate_s,
                ga_share: (r.elapsed_s - r.evaluate_s) / r.elapsed_s,
                evaluate_s: r.evaluate_s,
                read_backs,
                // A constrained run ranks through the margins on the host.
                ga_on_device: on_device && c.is_empty(),
                horizon: a.horizon,
                best_j: r.best.j,
                constraints: (!c.is_empty()).then(|| describe(c)),
                wall_ratio: (v > 0).then(|| median(v) / median(0)),
                margin_s: constrained.map(|k| k.margin_s),
                feasible: constrained.map(|k| k.feasible),
            });
        }
    }
    Ok(())
}

pub fn run(a: BenchArgs) -> Result<()> {
    if a.sizes.is_empty() {
        anyhow::bail!("invalid sizes: give at least one population size");
    }
    let mut settings = Settings::default();
    settings.simulation.horizon = a.horizon;
    let problem = if a.plants > 1 {
        let unc = Uncertainty::parse(&a.uncertainty)?;
        let ens = draw(&settings.plant, &unc, a.plants as usize, Sampling::Lhs, 1)?;
        setup::robust_problem(&settings, &ens.plants, Robust::new(a.stat, a.cvar_alpha)?)?
    } else {
        setup::build_problem(&settings)?
    };
    let what = if a.plants > 1 {
        format!(
            "robust: {} plants ({}), {:?} (alpha {}), Ts 0.1 s, P {}",
            a.plants, a.uncertainty, a.stat, a.cvar_alpha, a.horizon
        )
    } else {
        format!(
            "paper (exact delay, textbook loop, Ts 0.1 s, P {})",
            a.horizon
        )
    };
    let limits = a.constraints.resolve(&settings)?;
    let mut rows = Vec::new();
    let mut devices: Vec<DeviceInfo> = Vec::new();
    {
        let (mut ev, info) = DeviceArgs {
            device: DeviceChoice::Cpu,
            adapter: None,
        }
        .evaluators()
        .open(&problem)?;
        bench_device(&a, "cpu", ev.as_mut(), &problem, &limits, &mut rows)?;
        devices.push(info);
    }
    if a.device.device != DeviceChoice::Cpu {
        let (mut ev, info) = a.device.evaluators().open(&problem)?;
        if info.kind == "gpu" {
            bench_device(&a, "gpu", ev.as_mut(), &problem, &limits, &mut rows)?;
            devices.push(info);
        }
    }
    if a.json {
        let report = json!({
            "version": ibl_gpu::VERSION,
            "command": "bench",
            "problem": what,
            "plants": problem.scenarios.len(),
            "threads": rayon::current_num_threads(),
            "devices": devices,
            "rows": rows,
        });
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "ibl-gpu {} bench: GA runs on {what}, {} generations, fastest of {} (rayon threads: {}; GA %: of the loop)",
        ibl_gpu::VERSION,
        a.generations,
        a.repeat.max(1),
        rayon::current_num_threads()
    );
    println!(
        "{:<5} {:<10} {:>7} {:>11} {:>11} {:>12} {:>12} {:>10} {:>10} {:>7} {:>6} {:>10}  limits",
        "dev",
        "ga",
        "pop",
        "wall ms",
        "median ms",
        "evals/s",
        "loops/s",
        "loop ms",
        "GA ms",
        "GA %",
        "reads",
        "best J"
    );
    for r in &rows {
        println!(
            "{:<5} {:<10} {:>7} {:>11.3} {:>11.3} {:>12.3e} {:>12.3e} {:>10.3} {:>10.3} {:>7.1} {:>6} {:>10.4}  {}",
            r.device,
            if r.ga_on_device {
                format!("{}@dev", r.ga.name())
            } else {
                r.ga.name().to_string()
            },
            r.pop,
            1e3 * r.wall_s,
            1e3 * r.wall_median_s,
            r.evaluations_per_s,
            r.closed_loops_per_s,
            1e3 * r.loop_s,
            1e3 * r.ga_s,
            100.0 * r.ga_share,
            r.read_backs,
            r.best_j,
            match (&r.constraints, r.wall_ratio) {
                (Some(c), Some(x)) => format!(
                    "{c}: {x:.2}x the plain median{}",
                    if r.feasible == Some(false) {
                        ", winner infeasible in f64"
                    } else {
                        ""
                    }
                ),
                _ => "-".to_string(),
            }
        );
    }
    for d in &devices {
        println!("{}", d.line());
    }
    Ok(())
}
