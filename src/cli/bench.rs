//! `ibl-gpu bench`: whole GA runs of the paper's problem at several population sizes, on the
//! CPU kernel and (when one opens) the GPU: wall time, evaluations per second, the GA's own
//! share of the GA loop (the loop less the evaluator), the GPU-to-host read-backs a run waited
//! on, and the best J reached (f64). With `--plants M` the problem is robust
//! tuning's: every individual on M plants drawn around the paper's model, reduced by
//! a robust statistic, pop x M closed loops per generation.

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
    rows: &mut Vec<Row>,
) -> Result<()> {
    let bounds = Bounds::PAPER;
    for &pop in &a.sizes {
        let cfg = config(a.ga, pop, a.generations, a.seed);
        cfg.validate()?;
        let on_device = cfg.on_device(ev);
        // One untimed run: first-touch allocations, GPU buffer growth, thread pool start.
        tune::tune(problem, ev, &cfg, &bounds, &mut ())?;
        let mut walls = Vec::new();
        let mut fastest: Option<(f64, tune::TuneReport)> = None;
        let mut read_backs = 0;
        for _ in 0..a.repeat.max(1) {
            let before = ev.read_backs();
            let t = Instant::now();
            let (r, _) = tune::tune(problem, ev, &cfg, &bounds, &mut ())?;
            let w = t.elapsed().as_secs_f64();
            walls.push(w);
            if fastest.as_ref().is_none_or(|f| w < f.0) {
                fastest = Some((w, r));
                read_backs = ev.read_backs() - before;
            }
        }
        walls.sort_by(f64::total_cmp);
        let (wall, r) = fastest.expect("at least one run");
        rows.push(Row {
            device: kind.into(),
            evaluator: r.evaluator.clone(),
            ga: cfg.kind,
            pop,
            generations: r.generations,
            wall_s: wall,
            wall_median_s: walls[walls.len() / 2],
            evaluations: r.evaluations,
            evaluations_per_s: r.evaluations as f64 / wall,
            closed_loops_per_s: (r.evaluations * problem.scenarios.len() as u64) as f64 / wall,
            loop_s: r.elapsed_s,
            ga_s: r.elapsed_s - r.evaluate_s,
            ga_share: (r.elapsed_s - r.evaluate_s) / r.elapsed_s,
            evaluate_s: r.evaluate_s,
            read_backs,
            ga_on_device: on_device,
            horizon: a.horizon,
            best_j: r.best.j,
        });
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
    let mut rows = Vec::new();
    let mut devices: Vec<DeviceInfo> = Vec::new();
    {
        let (mut ev, info) = DeviceArgs {
            device: DeviceChoice::Cpu,
            adapter: None,
        }
        .evaluators()
        .open(&problem)?;
        bench_device(&a, "cpu", ev.as_mut(), &problem, &mut rows)?;
        devices.push(info);
    }
    if a.device.device != DeviceChoice::Cpu {
        let (mut ev, info) = a.device.evaluators().open(&problem)?;
        if info.kind == "gpu" {
            bench_device(&a, "gpu", ev.as_mut(), &problem, &mut rows)?;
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
        "{:<5} {:<10} {:>7} {:>11} {:>11} {:>12} {:>12} {:>10} {:>10} {:>7} {:>6} {:>10}",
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
            "{:<5} {:<10} {:>7} {:>11.3} {:>11.3} {:>12.3e} {:>12.3e} {:>10.3} {:>10.3} {:>7.1} {:>6} {:>10.4}",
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
            r.best_j
        );
    }
    for d in &devices {
        println!("{}", d.line());
    }
    Ok(())
}
