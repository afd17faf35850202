//! `ibl-gpu reproduce`: the paper's tuning experiment as a report (the study is
//! [`ibl_gpu::experiments::reproduce`]). For every reading of it (delay mode x loop order): J of
//! the paper's gains, the best gains found, how far the paper's gains are from them, and how the
//! paper's own 30 x 100 GA fares over many seeds; then which readings the paper's numbers are
//! consistent with.

use anyhow::{Result, bail};
use clap::Args;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::experiments::reproduce::{self, ReproduceOptions, rel_distance};
use ibl_gpu::setup;

use super::args::{DeviceArgs, Progress, SimArgs, json_with_settings};

#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// Individuals of the large GA
    #[arg(long, default_value_t = 4096)]
    pub pop: usize,
    /// Generations of both GAs
    #[arg(long, default_value_t = 100)]
    pub generations: usize,
    /// Seeds of the large GA per reading
    #[arg(long, default_value_t = 3)]
    pub large_seeds: u64,
    /// Seeds of the paper-preset 30 x 100 GA per reading
    #[arg(long, default_value_t = 50)]
    pub paper_seeds: u64,
    /// First seed; run i uses seed + i
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Plant, objective and controller settings (the delay mode and loop order are iterated)
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Print one JSON object instead of the report
    #[arg(long)]
    pub json: bool,
    /// No progress bar and no device line on stderr (warnings still print)
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: ReproduceArgs) -> Result<()> {
    if a.sim.delay_mode.is_some() || a.sim.loop_order.is_some() {
        bail!("reproduce runs every delay mode and loop order; drop --delay-mode and --loop");
    }
    if a.large_seeds == 0 || a.paper_seeds == 0 {
        bail!("invalid seeds: --large-seeds and --paper-seeds must be at least 1");
    }
    let base = a.sim.settings()?;
    let readings = setup::readings(&base)?;
    let opts = ReproduceOptions {
        pop: a.pop,
        generations: a.generations,
        large_seeds: a.large_seeds,
        paper_seeds: a.paper_seeds,
        seed: a.seed,
    };
    let mut progress = Progress::new(a.quiet, "readings");
    let result = reproduce::run(
        &readings,
        &opts,
        &mut a.device.evaluators().quiet(a.quiet),
        &mut progress,
    );
    progress.finish();
    let report = result?;
    if a.json {
        let v = json_with_settings(&report, &["settings"], &base)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let p = Gains::PAPER;
    let (large, paper) = (&report.large_ga, &report.paper_ga);
    println!(
        "ibl-gpu {} reproduce: the paper's gains kp = {}, kd = {}, ki = {} under every reading",
        ibl_gpu::VERSION,
        p.kp,
        p.kd,
        p.ki
    );
    println!(
        "best: {} x {} modern GA over {} seeds, then f64 pattern search; paper GA: {} x {}, Pc {}, Pm {} over {} seeds",
        large.pop,
        large.generations,
        large.seeds,
        paper.pop,
        paper.generations,
        paper.pc,
        paper.pm,
        paper.seeds
    );
    println!();
    println!(
        "{:<9} {:<9} {:>9} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8} | {:>9} {:>9} {:>9} {:>6}",
        "delay",
        "loop",
        "J(paper)",
        "J(best)",
        "gap %",
        "kp*",
        "kd*",
        "ki*",
        "dist %",
        "30x100 min",
        "median",
        "max",
        "beat"
    );
    for c in &report.cases {
        println!(
            "{:<9} {:<9} {:>9.4} {:>9.4} {:>8.3} {:>8.4} {:>8.4} {:>8.4} {:>8.2} | {:>10.4} {:>9.4} {:>9.4} {:>3}/{:<2}",
            c.delay_mode.name(),
            c.loop_order.name(),
            c.j_paper,
            c.best.j,
            100.0 * c.gap,
            c.best.kp,
            c.best.kd,
            c.best.ki,
            100.0 * c.distance,
            c.paper_ga.min,
            c.paper_ga.median,
            c.paper_ga.max,
            c.paper_ga.beat_paper,
            c.paper_ga.runs
        );
    }
    for c in &report.cases {
        let faces = super::tune::on_faces(c.best.gains().as_array(), &report.bounds);
        if !faces.is_empty() {
            println!(
                "warning: the best gains of {} / {} sit on the search box ({}): the optimum may lie outside it",
                c.delay_mode.name(),
                c.loop_order.name(),
                faces.join(", ")
            );
        }
    }
    println!();
    println!("nearest local optimum to the paper's gains (f64 pattern search from them):");
    for c in &report.cases {
        let l = &c.paper_local;
        println!(
            "  {:<9} {:<9} kp {:.4} kd {:.4} ki {:.4}  J {:.4}  (moved {:.2} %)",
            c.delay_mode.name(),
            c.loop_order.name(),
            l.kp,
            l.kd,
            l.ki,
            l.j,
            100.0 * rel_distance(Gains::PAPER, l.gains())
        );
    }
    println!(
        "large GA (f64 J before refinement, min/median/max): {}",
        report
            .cases
            .iter()
            .map(|c| format!(
                "{}/{} {:.4}/{:.4}/{:.4}",
                c.delay_mode.name(),
                c.loop_order.name(),
                c.large_ga.min,
                c.large_ga.median,
                c.large_ga.max
            ))
            .collect::<Vec<_>>()
            .join("; ")
    );
    println!();
    for line in &report.verdict {
        println!("{line}");
    }
    println!("({:.1} s)", report.elapsed_s);
    Ok(())
}
