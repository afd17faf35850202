//! "Does my GPU compute the same numbers, and how fast": the evaluation shader against the f32
//! CPU kernel on one adapter, on random gains of the paper's box and strongly unstable ones
//! beyond it, for a plant of every order the kernels support (1 to 4, with whole-sample and
//! fractional delays), then the device GA of either kind (modern, paper) against its CPU twin over
//! the same costs, and the
//! throughput of both evaluators. `ibl-gpu check-device` prints it.
//!
//! Agreement follows docs/model.md section 4: equal bits, or a relative 1e-4, or both costs
//! large (a strongly unstable loop, whose clamped, chaotic cost two correct implementations
//! may give differently), or both +inf; anything else counts as a disagreement. The GA
//! comparison is bit for bit on an IEEE adapter; on a hardware GPU a few ulps of division or
//! contraction may let the two runs part, and then the check reports where, and both runs'
//! best costs (the contract there is quality).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

use super::{AdapterSummary, GpuContext, GpuEvaluator};
use crate::control::controller::Controller;
use crate::control::objective::Objective;
use crate::error::Result;
use crate::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use crate::ga::device::{gpu, twin};
use crate::ga::{Bounds, GaConfig};
use crate::plant::discretise::DelayMode;
use crate::plant::model::Plant;
use crate::sim::scenario::{Scenario, Setpoint};

/// Costs above this are "large": only strongly unstable loops reach it on the step problems
/// (the paper's gains give 12.5).
const LARGE: f64 = 1e3;

/// One plant's comparison.
#[derive(Debug, Clone, Serialize)]
pub struct CaseCheck {
    pub plant: String,
    pub order: usize,
    pub individuals: usize,
    /// Equal bits.
    pub identical: usize,
    /// Within a relative 1e-4 (not identical).
    pub close: usize,
    /// Both large or both +inf (unstable loops).
    pub both_unstable: usize,
    pub disagree: usize,
    pub max_rel_diff_stable: f64,
}

/// The device GA against its twin.
#[derive(Debug, Clone, Serialize)]
pub struct GaCheck {
    pub pop: usize,
    pub generations: usize,
    /// Populations, costs and history equal bit for bit.
    pub identical: bool,
    /// The first generation whose best-so-far differs, if any.
    pub first_difference: Option<usize>,
    pub device_best: f64,
    pub twin_best: f64,
    pub read_backs: u64,
}

/// Evaluation throughput on the paper's problem.
#[derive(Debug, Clone, Serialize)]
pub struct Throughput {
    pub pop: usize,
    pub horizon: usize,
    pub gpu_s: f64,
    pub cpu_s: f64,
    pub gpu_steps_per_s: f64,
    pub cpu_steps_per_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct DeviceCheck {
    pub adapter: AdapterSummary,
    pub cases: Vec<CaseCheck>,
    /// The modern GA's passes.
    pub ga: GaCheck,
    /// The paper GA's passes.
    pub paper_ga: GaCheck,
    pub throughput: Throughput,
    /// Every case within its tolerance (at most one disagreement in 10 000).
    pub ok: bool,
}

fn step_scenario(plant: &Plant, ts: f64, horizon: usize) -> Result<Scenario> {
    Scenario::new(
        plant,
        ts,
        DelayMode::Exact,
        horizon,
        Controller::default(),
        Setpoint::Step { amplitude: 1.0 },
        Objective::default(),
    )
}

/// The plants checked: one of each order, with fractional and whole-sample delays.
fn plants() -> Vec<(&'static str, Plant, f64)> {
    vec![
        (
            "P1D 2 e^-0.25s / (1.5 s + 1), Ts 0.1",
            Plant::P1D {
                kp: 2.0,
                tp1: 1.5,
                td: 0.25,
            },
            0.1,
        ),
        ("the paper's knee (eq. 4), Ts 0.1", Plant::paper(), 0.1),
        (
            "P3D 2 e^-0.3s / ((s+1)(0.5s+1)(0.2s+1)), Ts 0.1",
            Plant::P3D {
                kp: 2.0,
                tp1: 1.0,
                tp2: 0.5,
                tp3: 0.2,
                td: 0.3,
            },
            0.1,
        ),
        (
            "tf 1 e^-0.2s / (s+1)^4, Ts 0.05",
            Plant::Tf {
                num: vec![1.0],
                den: vec![1.0, 4.0, 6.0, 4.0, 1.0],
                delay: 0.2,
            },
            0.05,
        ),
    ]
}

/// `n` gains of the paper's box and n / 16 strongly unstable ones beyond it.
fn gains(n: usize, seed: u64) -> Population {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut p = Population::default();
    for k in 0..n + n / 16 {
        let wide = k >= n;
        let (kp, kd, ki) = if wide {
            (
                rng.random_range(20.0..500.0),
                rng.random_range(0.0..50.0),
                rng.random_range(0.0..50.0),
            )
        } else {
            (
                rng.random_range(0.0..20.0),
                rng.random_range(0.0..1.0),
                rng.random_range(0.0..1.0),
            )
        };
        p.kp.push(kp);
        p.kd.push(kd);
        p.ki.push(ki);
    }
    p
}

fn compare(name: &str, order: usize, cpu: &[f32], gpu: &[f32]) -> CaseCheck {
    let mut c = CaseCheck {
        plant: name.to_string(),
        order,
        individuals: cpu.len(),
        identical: 0,
        close: 0,
        both_unstable: 0,
        disagree: 0,
        max_rel_diff_stable: 0.0,
    };
    for (&a, &b) in cpu.iter().zip(gpu) {
        let (x, y) = (a as f64, b as f64);
        if a.to_bits() == b.to_bits() {
            c.identical += 1;
        } else if x.abs().min(y.abs()) >= LARGE || (x.is_infinite() && y.is_infinite()) {
            c.both_unstable += 1;
        } else {
            let rel = (x - y).abs() / x.abs().max(y.abs());
            if rel <= 1e-4 {
                c.close += 1;
                c.max_rel_diff_stable = c.max_rel_diff_stable.max(rel);
            } else {
                c.disagree += 1;
            }
        }
    }
    c
}

/// Runs every check on `ctx` with `n` random gains per plant.
pub fn check(ctx: &GpuContext, n: usize, seed: u64) -> Result<DeviceCheck> {
    let pop = gains(n, seed);
    let mut cases = Vec::new();
    for (name, plant, ts) in plants() {
        let sc = step_scenario(&plant, ts, 100)?;
        let order = plant.state_space()?.a.nrows();
        let problem = Problem::single(sc);
        let mut gpu_ev = GpuEvaluator::new(ctx, &problem)?;
        let mut cpu_ev = CpuEvaluator::new(&problem);
        let mut g = vec![0.0f32; pop.len()];
        let mut c = vec![0.0f32; pop.len()];
        gpu_ev.evaluate(&pop, &mut g)?;
        cpu_ev.evaluate(&pop, &mut c)?;
        cases.push(compare(name, order, &c, &g));
    }

    // The GA passes: device runs of both kinds against their twin on the same costs.
    let problem = Problem::single(step_scenario(&Plant::paper(), 0.1, 100)?);
    let mut ev = GpuEvaluator::new(ctx, &problem)?;
    let modern = GaConfig {
        pop: 1024,
        generations: 20,
        seed,
        ..GaConfig::default()
    };
    let ga = ga_check(&modern, &mut ev)?;
    let paper = GaConfig {
        pop: 1024,
        generations: 20,
        seed,
        ..GaConfig::paper()
    };
    let paper_ga = ga_check(&paper, &mut ev)?;

    // Throughput: the paper's problem at 65 536 x 100, after a warm-up call.
    let big = gains(65_536, seed ^ 1);
    let m = big.len();
    let mut out = vec![0.0f32; m];
    ev.evaluate(&big, &mut out)?;
    let reps = 5;
    let t = Instant::now();
    for _ in 0..reps {
        ev.evaluate(&big, &mut out)?;
    }
    let gpu_s = t.elapsed().as_secs_f64() / reps as f64;
    let mut cpu_ev = CpuEvaluator::new(&problem);
    cpu_ev.evaluate(&big, &mut out)?;
    let t = Instant::now();
    for _ in 0..reps {
        cpu_ev.evaluate(&big, &mut out)?;
    }
    let cpu_s = t.elapsed().as_secs_f64() / reps as f64;
    let steps = (m * 100) as f64;
    let throughput = Throughput {
        pop: m,
        horizon: 100,
        gpu_s,
        cpu_s,
        gpu_steps_per_s: steps / gpu_s.max(1e-12),
        cpu_steps_per_s: steps / cpu_s.max(1e-12),
    };
    let ok = cases.iter().all(|c| c.disagree * 10_000 <= c.individuals);
    Ok(DeviceCheck {
        adapter: ctx.summary(),
        cases,
        ga,
        paper_ga,
        throughput,
        ok,
    })
}

/// A device run of `cfg` against its twin over the same costs.
fn ga_check(cfg: &GaConfig, ev: &mut GpuEvaluator) -> Result<GaCheck> {
    let (dev, run) = gpu::run(cfg, &Bounds::PAPER, ev, &mut (), gpu::Options::default())?;
    let host = twin::run(cfg, &Bounds::PAPER, ev, &mut ())?;
    let bits = |p: &Population| {
        (0..p.len())
            .map(|i| [p.kp[i].to_bits(), p.kd[i].to_bits(), p.ki[i].to_bits()])
            .collect::<Vec<_>>()
    };
    let identical = bits(&dev.population) == bits(&host.population)
        && dev.history.best_so_far == host.history.best_so_far
        && dev.best == host.best;
    let first_difference = dev
        .history
        .best_so_far
        .iter()
        .zip(&host.history.best_so_far)
        .position(|(a, b)| a.to_bits() != b.to_bits())
        .map(|g| g + 1);
    Ok(GaCheck {
        pop: cfg.pop,
        generations: cfg.generations,
        identical,
        first_difference,
        device_best: dev.best_cost,
        twin_best: host.best_cost,
        read_backs: run.read_backs,
    })
}
