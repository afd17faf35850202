//! `ibl-gpu tune`: the GA on the batch evaluator (GPU if present, else the CPU kernel), the best
//! few re-scored in f64, with the J terms, step metrics, convergence history, CSV and plots.
//!
//! Settings are layered: the paper's defaults, then `--config` (its `[ga]` and `[bounds]`
//! tables included), then `--preset`, then the flags.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use serde_json::Value;

use ibl_gpu::control::objective::ObjectiveKind;
use ibl_gpu::experiments::tune::{self, TuneRun};
use ibl_gpu::ga::modern::{CrossoverKind, MutationKind};
use ibl_gpu::ga::paper::{CrossoverSource, PmSchedule};
use ibl_gpu::ga::{BoundHandling, Bounds, GaConfig, GaKind, parse_duration};
use ibl_gpu::io::config::Settings;
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::{Panel, Series, step_panels};
use ibl_gpu::setup::{self, GaitExperiment, Pinned, Preset};

use super::args::{BoxArgs, DeviceArgs, ImageFormat, Progress, SimArgs, json_with_settings, set};
use super::constraints::{ConstraintArgs, print_constrained};
use super::simulate::print_step_info;

/// The GA flags. Each overrides the `[ga]` table of `--config` and the preset.
#[derive(Debug, Clone, Default, Args)]
pub struct GaArgs {
    /// Which GA [default: modern; paper preset: paper]
    #[arg(long, value_enum, help_heading = "GA")]
    pub ga: Option<GaKind>,
    /// Sets the population, generations, Pc, Pm, GA, weights, box, Ts and horizon of a
    /// published experiment (flags given as well still win)
    #[arg(long, value_enum, help_heading = "GA")]
    pub preset: Option<Preset>,
    /// Individuals per generation [default: 4096]
    #[arg(long, help_heading = "GA")]
    pub pop: Option<usize>,
    /// Populations evaluated at most (the first is the random initial one) [default: 100]
    #[arg(long, help_heading = "GA")]
    pub generations: Option<usize>,
    /// Crossover probability [default: 0.9]
    #[arg(long, help_heading = "GA", allow_hyphen_values = true)]
    pub pc: Option<f64>,
    /// Mutation probability per gene [default: paper 0.033, modern 0.1]
    #[arg(long, help_heading = "GA", allow_hyphen_values = true)]
    pub pm: Option<f64>,
    /// Random seed (the run is reproducible from it) [default: 1]
    #[arg(long, help_heading = "GA")]
    pub seed: Option<u64>,
    /// What brings a gene moved out of the box back [default: clamp]
    #[arg(long, value_enum, help_heading = "GA")]
    pub bound_handling: Option<BoundHandling>,
    /// Individuals of the final population re-scored in f64 [default: 32]
    #[arg(long, help_heading = "GA")]
    pub rescore: Option<usize>,
    /// Paper GA: constant Pm, or the MATLAB program's graded Pm_i = 0.10 - i 0.01/N [default: constant]
    #[arg(long, value_enum, help_heading = "Paper GA")]
    pub pm_schedule: Option<PmSchedule>,
    /// Paper GA: cross the reproduced population, or literally the one from before
    /// reproduction (the MATLAB program) [default: reproduced]
    #[arg(long, value_enum, help_heading = "Paper GA")]
    pub crossover_source: Option<CrossoverSource>,
    /// Modern GA: tournament size [default: 2]
    #[arg(long, help_heading = "Modern GA")]
    pub tournament: Option<usize>,
    /// Modern GA: crossover operator [default: blend]
    #[arg(long, value_enum, help_heading = "Modern GA")]
    pub crossover: Option<CrossoverKind>,
    /// BLX-alpha's alpha [default: 0.5]
    #[arg(long, help_heading = "Modern GA", allow_hyphen_values = true)]
    pub alpha: Option<f64>,
    /// SBX distribution index [default: 15]
    #[arg(long, help_heading = "Modern GA", allow_hyphen_values = true)]
    pub eta_c: Option<f64>,
    /// Modern GA: mutation operator [default: gaussian]
    #[arg(long, value_enum, help_heading = "Modern GA")]
    pub mutation: Option<MutationKind>,
    /// Gaussian mutation: first standard deviation, fraction of the box width [default: 0.1]
    #[arg(long, help_heading = "Modern GA", allow_hyphen_values = true)]
    pub sigma: Option<f64>,
    /// Gaussian mutation: last standard deviation (geometric decay) [default: 0.001]
    #[arg(long, help_heading = "Modern GA", allow_hyphen_values = true)]
    pub sigma_end: Option<f64>,
    /// Polynomial mutation distribution index [default: 20]
    #[arg(long, help_heading = "Modern GA", allow_hyphen_values = true)]
    pub eta_m: Option<f64>,
    /// Individuals kept unchanged each generation [default: 1 % of the population]
    #[arg(long, help_heading = "Modern GA")]
    pub elite: Option<usize>,
    /// Breed on the host even on a GPU (by default the modern GA then runs wholly on the
    /// device and reads back once)
    #[arg(long, help_heading = "Modern GA")]
    pub ga_on_host: bool,
    /// Stop once the best cost is at or below J
    #[arg(
        long,
        value_name = "J",
        allow_hyphen_values = true,
        help_heading = "Stopping"
    )]
    pub target: Option<f64>,
    /// Stop after N generations without a new best
    #[arg(long, value_name = "N", help_heading = "Stopping")]
    pub stall: Option<usize>,
    /// Wall-clock budget, e.g. 2s, 500ms, 1m
    #[arg(long, value_name = "DURATION", help_heading = "Stopping")]
    pub time: Option<String>,
}

impl GaArgs {
    fn apply(&self, c: &mut GaConfig) -> ibl_gpu::Result<()> {
        set(&mut c.kind, self.ga);
        set(&mut c.pop, self.pop);
        set(&mut c.generations, self.generations);
        set(&mut c.pc, self.pc);
        if self.pm.is_some() {
            c.pm = self.pm;
        }
        set(&mut c.seed, self.seed);
        set(&mut c.bound_handling, self.bound_handling);
        set(&mut c.rescore, self.rescore);
        set(&mut c.pm_schedule, self.pm_schedule);
        set(&mut c.crossover_source, self.crossover_source);
        set(&mut c.tournament, self.tournament);
        set(&mut c.crossover, self.crossover);
        set(&mut c.alpha, self.alpha);
        set(&mut c.eta_c, self.eta_c);
        set(&mut c.mutation, self.mutation);
        set(&mut c.sigma, self.sigma);
        set(&mut c.sigma_end, self.sigma_end);
        set(&mut c.eta_m, self.eta_m);
        if self.elite.is_some() {
            c.elite = self.elite;
        }
        if self.ga_on_host {
            c.on_host = true;
        }
        if self.target.is_some() {
            c.target = self.target;
        }
        if self.stall.is_some() {
            c.stall = self.stall;
        }
        if let Some(t) = &self.time {
            c.time_s = Some(parse_duration(t)?);
        }
        Ok(())
    }
}

/// Settings, GA and box after defaults, config file, preset and flags.
#[derive(Debug, Clone)]
pub struct Resolved {
    pub settings: Settings,
    pub ga: GaConfig,
    pub bounds: Bounds,
}

/// Layers the sources (see the module doc) and checks the result.
pub fn resolve(sim: &SimArgs, ga: &GaArgs, boxa: &BoxArgs) -> Result<Resolved> {
    let mut settings = sim.settings()?;
    // Gait tracking samples at [track] ts or 0.01 s unless --ts is given.
    if settings.objective.kind == ObjectiveKind::Tracking {
        settings.simulation.ts = setup::gait_ts(&settings, sim.ts)?;
    }
    let mut cfg = setup::ga_from_settings(&settings)?;
    let mut bounds = setup::bounds_from_settings(&settings, Bounds::PAPER)?;
    if let Some(preset) = ga.preset {
        let pinned = Pinned {
            ts: sim.ts.is_some(),
            horizon: sim.horizon.is_some(),
            objective: sim.objective.is_some(),
            weights: [sim.w1, sim.w2, sim.w3, sim.w4].map(|w| w.is_some()),
        };
        setup::apply_preset(preset, &mut settings, &mut cfg, &mut bounds, pinned);
    }
    ga.apply(&mut cfg)?;
    cfg.validate()?;
    let bounds = boxa.apply(bounds)?;
    Ok(Resolved {
        settings,
        ga: cfg,
        bounds,
    })
}

#[derive(Debug, Args)]
pub struct TuneArgs {
    #[command(flatten)]
    pub ga: GaArgs,
    #[command(flatten)]
    pub search_box: BoxArgs,
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    #[command(flatten)]
    pub constraints: ConstraintArgs,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    pub json: bool,
    /// Write history.csv, population.csv, rescored.csv, step.csv, report.json, gains.toml and the plots
    /// convergence and step (the paper's Figs. 11 and 12) into this folder
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Image format of the plots in --out
    #[arg(long, value_enum, default_value_t = ImageFormat::Svg)]
    pub image: ImageFormat,
    /// No progress bar and no device line on stderr (warnings still print)
    #[arg(long, short)]
    pub quiet: bool,
}

/// Renders every file of `--out` into `out` (planned with `dir` as its folder).
fn put_outputs(
    out: &mut Outputs,
    dir: &Path,
    image: ImageFormat,
    run: &TuneRun,
    json_report: &Value,
) -> Result<()> {
    let (report, outcome, ev) = (&run.report, &run.outcome, &run.details.ev);
    let h = &report.history;
    let gens: Vec<f64> = (1..=h.best.len()).map(|g| g as f64).collect();
    let nf: Vec<f64> = h.non_finite.iter().map(|&v| v as f64).collect();
    // Under constraints the history is of the feasible individuals' J, with their count.
    let feasible = report.constrained.as_ref().map(|c| {
        let n = &c.feasible_per_generation;
        n.iter().map(|&v| v as f64).collect::<Vec<f64>>()
    });
    let mut names = vec!["generation", "best", "mean", "best_so_far", "non_finite"];
    let mut cols: Vec<&[f64]> = vec![&gens, &h.best, &h.mean, &h.best_so_far, &nf];
    if let Some(f) = &feasible {
        names.push("feasible");
        cols.push(f);
    }
    out.put_csv(&dir.join("history.csv"), &names, &cols)?;
    let p = &outcome.population;
    let col = |v: &[f32]| v.iter().map(|&x| x as f64).collect::<Vec<f64>>();
    let genes = [col(&p.kp), col(&p.kd), col(&p.ki)];
    match &report.constrained {
        // The GA ranked keys: the costs beside them, and the verdicts.
        Some(c) => {
            let f = &c.final_population;
            let ok: Vec<f64> = f.feasible.iter().map(|&b| f64::from(u8::from(b))).collect();
            out.put_csv(
                &dir.join("population.csv"),
                &["kp", "kd", "ki", "j_f32", "key", "feasible"],
                &[
                    &genes[0],
                    &genes[1],
                    &genes[2],
                    &col(&f.j_f32),
                    &col(&outcome.costs),
                    &ok,
                ],
            )?
        }
        None => out.put_csv(
            &dir.join("population.csv"),
            &["kp", "kd", "ki", "j_f32"],
            &[&genes[0], &genes[1], &genes[2], &col(&outcome.costs)],
        )?,
    }
    let r = &report.rescored;
    let pick = |f: fn(&tune::Scored) -> f64| r.iter().map(f).collect::<Vec<f64>>();
    let (kp, kd, ki, j32, j) = (
        pick(|s| s.kp),
        pick(|s| s.kd),
        pick(|s| s.ki),
        pick(|s| s.j_f32),
        pick(|s| s.j),
    );
    let mut names = vec!["kp", "kd", "ki", "j_f32", "j"];
    let mut cols: Vec<&[f64]> = vec![&kp, &kd, &ki, &j32, &j];
    // Under constraints: the key the GA ranked each by, and the f64 verdict.
    let (key, ok) = (
        pick(|s| s.key.unwrap_or(f64::NAN)),
        pick(|s| s.feasible.map_or(f64::NAN, |f| f64::from(u8::from(f)))),
    );
    if report.constrained.is_some() {
        names.extend(["key", "feasible"]);
        cols.extend([&key[..], &ok[..]]);
    }
    out.put_csv(&dir.join("rescored.csv"), &names, &cols)?;
    let tr = &ev.trace;
    out.put_csv(
        &dir.join("step.csv"),
        &["t", "r", "y", "u", "e"],
        &[&tr.t, &tr.r, &tr.y, &tr.u, &tr.e],
    )?;
    out.put(
        &dir.join("report.json"),
        serde_json::to_string_pretty(json_report)?.into_bytes(),
    )?;
    out.put(&dir.join("gains.toml"), gains_file(report).into_bytes())?;
    // Fig. 11: the best J per generation. The mean spans decades, so it goes below as log10.
    let log_mean: Vec<f64> = h.mean.iter().map(|m| m.log10()).collect();
    let labels = if feasible.is_some() {
        (
            "best feasible of generation (f32)",
            "mean of the feasible costs",
        )
    } else {
        ("best of generation (f32)", "mean of the finite costs")
    };
    out.put_plot(
        &dir.join(format!("convergence.{}", image.ext())),
        &[
            Panel {
                title: format!(
                    "GA convergence ({} x {}), best J = {:.4}",
                    report.ga.pop, report.generations, report.best.j
                ),
                x_label: "generation".into(),
                y_label: "J".into(),
                series: vec![Series::new(labels.0, &gens, &h.best, 0)],
                log_y: false,
            },
            Panel {
                title: "Population mean".into(),
                x_label: "generation".into(),
                y_label: "log10 mean J".into(),
                series: vec![Series::new(labels.1, &gens, &log_mean, 1)],
                log_y: false,
            },
        ],
    )?;
    let b = &report.best;
    out.put_plot(
        &dir.join(format!("step.{}", image.ext())),
        &step_panels(
            format!(
                "Step response after tuning, kp={:.4} kd={:.4} ki={:.4}, J={:.4}",
                b.kp, b.kd, b.ki, b.j
            ),
            tr,
        ),
    )?;
    Ok(())
}

/// The winner as a gains file (`--gains DIR/gains.toml`), what produced it in comments.
fn gains_file(report: &tune::TuneReport) -> String {
    let b = &report.best;
    ibl_gpu::io::gains::gains_toml(
        b.gains(),
        &[
            format!(
                "ibl-gpu {} tune: the best gains, J = {:?} (f64)",
                ibl_gpu::VERSION,
                b.j
            ),
            format!(
                "{} GA, {} x {} generations, seed {}; report.json beside this file holds the settings",
                report.ga.kind.name(),
                report.ga.pop,
                report.generations,
                report.seed
            ),
        ],
    )
}

/// The gains of `best` that sit on a face of `b` (within 1e-9 of its width): the optimum may lie
/// outside the box.
pub fn on_faces(best: [f64; 3], b: &Bounds) -> Vec<String> {
    let mut out = Vec::new();
    for ((name, x), [lo, hi]) in ["kp", "kd", "ki"]
        .into_iter()
        .zip(best)
        .zip([b.kp, b.kd, b.ki])
    {
        let tol = 1e-9 * (hi - lo).abs().max(1e-300);
        if (x - lo).abs() <= tol && lo != 0.0 {
            out.push(format!("{name} = {x} on the lower face"));
        } else if (x - hi).abs() <= tol {
            out.push(format!("{name} = {x} on the upper face"));
        }
    }
    out
}

pub fn run(a: TuneArgs) -> Result<()> {
    // The adapter probe runs while the settings and the problem are built.
    let mut evaluators = a.device.evaluators().quiet(a.quiet);
    let r = resolve(&a.sim, &a.ga, &a.search_box)?;
    // Gait tracking: the `[track]` experiment is the problem, and the winner is shown on it
    // against the paper's gains.
    let gait = (r.settings.objective.kind == ObjectiveKind::Tracking)
        .then(|| GaitExperiment::from_settings(&r.settings, Some(r.settings.simulation.ts)))
        .transpose()?;
    let problem = match &gait {
        Some(g) => g.tracking.problem(),
        None => setup::build_problem(&r.settings)?,
    };
    // Every output path is checked (and the folder locked) before the run.
    let mut outputs = Outputs::new();
    if let Some(dir) = &a.out {
        outputs.folder(dir).context("--out")?;
    }
    let constraints = a.constraints.resolve(&r.settings)?;
    let run = tune::run_constrained(
        &problem,
        &r.settings.plant,
        gait.as_ref().map(|g| &g.tracking),
        &r.ga,
        &r.bounds,
        &constraints,
        &mut evaluators,
        &mut Progress::new(a.quiet, "generations"),
    )?;
    let faces = on_faces(run.report.best.gains().as_array(), &r.bounds);
    if !faces.is_empty() {
        eprintln!(
            "warning: the winner sits on the search box ({}): the optimum may lie outside it; widen it with --kp-range/--kd-range/--ki-range",
            faces.join(", ")
        );
    }
    let json_report = json_with_settings(&run, &["configuration", "settings"], &r.settings)?;
    if let Some(dir) = &a.out {
        put_outputs(&mut outputs, dir, a.image, &run, &json_report)?;
        outputs.publish()?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json_report)?);
        return Ok(());
    }
    print_summary(&run, &r, &a.sim)?;
    println!("{}", run.details.margins.line());
    for n in &run.details.margins.notes {
        println!("  note: {n}");
    }
    if let Some(c) = &run.report.constrained {
        print_constrained(c);
    }
    match &run.gait {
        Some(g) => super::track::print_gait_comparison(g),
        None => print_step_info(&run.details.info),
    }
    if let Some(dir) = &a.out {
        println!("wrote {}", dir.display());
    }
    Ok(())
}

fn print_summary(run: &TuneRun, r: &Resolved, sim: &SimArgs) -> Result<()> {
    let (report, ev) = (&run.report, &run.details.ev);
    let g = &report.ga;
    let b = &report.bounds;
    println!(
        "ibl-gpu {} tune: {} GA, {} individuals x {} generations, seed {}",
        ibl_gpu::VERSION,
        g.kind.name(),
        g.pop,
        g.generations,
        report.seed
    );
    println!(
        "box kp [{}, {}], kd [{}, {}], ki [{}, {}]; Ts {} s, horizon {}, delay {}, loop {}",
        b.kp[0],
        b.kp[1],
        b.kd[0],
        b.kd[1],
        b.ki[0],
        b.ki[1],
        r.settings.simulation.ts,
        r.settings.simulation.horizon,
        r.settings.simulation.delay_mode.name(),
        r.settings.controller.loop_order.name()
    );
    println!(
        "plant {} ({}), actuator {}, {}",
        r.settings.plant.kind(),
        super::simulate::plant_source(sim),
        r.settings.controller.actuator.name(),
        run.device.line()
    );
    let best = &report.best;
    println!(
        "best gains kp = {:.6}, kd = {:.6}, ki = {:.6}",
        best.kp, best.kd, best.ki
    );
    match ev.terms {
        Some(t) => {
            println!(
                "J = {:.6} (f64; the GA's f32 value {:.6})",
                best.j, best.j_f32
            );
            println!("  w1 sum|e|      = {:.6}", t.error);
            println!("  w2 sum u^2     = {:.6}", t.effort);
            println!("  w4 penalty     = {:.6}", t.penalty);
            println!(
                "  w3 t_u         = {:.6}   (t_u = {} s)",
                t.rise,
                super::report::num(t.t_u)
            );
        }
        None => println!(
            "cost ({:?}) = {:.6} (f64; f32 {:.6})",
            r.settings.objective.kind, best.j, best.j_f32
        ),
    }
    let eval_share = 100.0 * report.evaluate_s / report.elapsed_s.max(1e-12);
    println!(
        "{} generations ({}), {} evaluations in {:.4} s: {:.3e} evaluations/s ({:.0} % inside the evaluator)",
        report.generations,
        report.stop.describe(),
        report.evaluations,
        report.elapsed_s,
        report.evaluations_per_s,
        eval_share
    );
    let breeding = if run.device.ga_on_device {
        "GA on the device"
    } else {
        "GA on the host"
    };
    println!(
        "evaluator: {} ({breeding}; {} read-back(s) from the device)",
        report.evaluator, run.device.read_backs
    );
    let h = &report.history.best_so_far;
    let marks: Vec<String> = checkpoints(h.len())
        .into_iter()
        .map(|i| format!("{}: {:.4}", i + 1, h[i]))
        .collect();
    println!("best J by generation  {}", marks.join(", "));
    Ok(())
}

/// A few generations to print: the first, the last and some between.
fn checkpoints(n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = [0, n / 10, n / 4, n / 2, 3 * n / 4]
        .into_iter()
        .filter(|&i| i < n)
        .collect();
    if n > 0 {
        v.push(n - 1);
    }
    v.dedup();
    v
}
