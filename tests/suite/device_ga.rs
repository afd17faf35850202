//! The device GA (src/ga/device, shaders/ga.wgsl): its random numbers against Random123's
//! known answers, the shader against its CPU twin bit for bit on the software adapter, the
//! read-backs of a run, the stopping rules on the device, failures mid-run, and the quality it
//! reaches on the paper's problem (the host GA's 8.3993 at 4096 and 65 536, PERFORMANCE.md).

use std::path::Path;

use ibl_gpu::eval::batch::{CpuEvaluator, Population, Problem};
use ibl_gpu::eval::gpu::GpuEvaluator;
use ibl_gpu::experiments::tune;
use ibl_gpu::ga::device::philox::{mul_wide, philox};
use ibl_gpu::ga::device::{gpu, twin};
use ibl_gpu::ga::modern::{CrossoverKind, MutationKind};
use ibl_gpu::ga::{BoundHandling, Bounds, GaConfig, Outcome, StopReason};

use super::util::{gpu as context, paper_scenario, rel, run_cli};

/// The best J the host GA reaches at 4096 and 65 536 x 100 on the paper's problem.
const J_HOST: f64 = 8.3993;

pub(super) fn problem() -> Problem {
    Problem::single(paper_scenario())
}

fn config(pop: usize, generations: usize) -> GaConfig {
    GaConfig {
        pop,
        generations,
        seed: 7,
        ..GaConfig::default()
    }
}

fn bits(p: &Population) -> Vec<[u32; 3]> {
    (0..p.len())
        .map(|i| [p.kp[i].to_bits(), p.kd[i].to_bits(), p.ki[i].to_bits()])
        .collect()
}

/// Two runs identical bit for bit: populations, costs, best and history.
pub(super) fn assert_same(a: &Outcome, b: &Outcome, what: &str) {
    assert_eq!(a.generations, b.generations, "{what}: generations");
    assert_eq!(a.stop, b.stop, "{what}: stop");
    assert!(
        bits(&a.population) == bits(&b.population),
        "{what}: populations differ"
    );
    let cb = |c: &[f32]| c.iter().map(|v| v.to_bits()).collect::<Vec<u32>>();
    assert_eq!(cb(&a.costs), cb(&b.costs), "{what}: costs");
    assert_eq!(a.best, b.best, "{what}: best");
    assert_eq!(
        a.best_cost.to_bits(),
        b.best_cost.to_bits(),
        "{what}: best cost"
    );
    assert_eq!(a.history.best, b.history.best, "{what}: history");
    assert_eq!(
        a.history.best_so_far, b.history.best_so_far,
        "{what}: history"
    );
    assert_eq!(
        a.history.non_finite, b.history.non_finite,
        "{what}: history"
    );
    let mb = |m: &[f64]| m.iter().map(|v| v.to_bits()).collect::<Vec<u64>>();
    assert_eq!(mb(&a.history.mean), mb(&b.history.mean), "{what}: means");
}

#[test]
fn philox_matches_random123_and_the_wide_product_the_native_one() {
    // Random123 1.14, kat_vectors: philox4x32 with 10 rounds (counter, key -> output).
    assert_eq!(
        philox([0; 4], [0; 2]),
        [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
    );
    assert_eq!(
        philox([u32::MAX; 4], [u32::MAX; 2]),
        [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
    );
    assert_eq!(
        philox(
            [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
            [0xa4093822, 0x299f31d0]
        ),
        [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
    );
    let mut x = 0x1234_5678_9abc_def0u64;
    for _ in 0..100_000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let (a, b) = (x as u32, (x >> 32) as u32);
        let p = a as u64 * b as u64;
        assert_eq!(mul_wide(a, b), ((p >> 32) as u32, p as u32), "{a} x {b}");
    }
    assert_eq!(mul_wide(u32::MAX, u32::MAX), (0xffff_fffe, 1));
}

/// Variants covering every operator and bound rule, a population that is not a multiple of a
/// workgroup, and a two-byte index.
fn variants() -> Vec<(&'static str, GaConfig)> {
    let base = config(300, 20);
    vec![
        ("blend gaussian clamp", base.clone()),
        (
            "sbx polynomial reflect, tournament 3, elite 7",
            GaConfig {
                crossover: CrossoverKind::Sbx,
                mutation: MutationKind::Polynomial,
                bound_handling: BoundHandling::Reflect,
                tournament: 3,
                elite: Some(7),
                seed: u64::MAX - 5,
                ..base.clone()
            },
        ),
        (
            "blend polynomial, pop 40, tournament 5",
            GaConfig {
                pop: 40,
                tournament: 5,
                mutation: MutationKind::Polynomial,
                ..base
            },
        ),
    ]
}

/// The shader and its twin over the same costs (the twin evaluating through the same GPU
/// evaluator) give the same run bit for bit over 20 generations: populations, costs, best,
/// history.
#[test]
fn device_ga_equals_its_cpu_twin_bit_for_bit() {
    let Some(ctx) = context() else { return };
    let p = problem();
    let b = Bounds::PAPER;
    for (what, cfg) in variants() {
        let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
        let (dev, run) = gpu::run(&cfg, &b, &mut ev, &mut (), gpu::Options::default()).unwrap();
        assert_eq!(run.read_backs, 1, "{what}");
        let host = twin::run(&cfg, &b, &mut ev, &mut ()).unwrap();
        assert_same(&dev, &host, what);
        assert_eq!(dev.generations, 20);
        // It searches: the best after 20 generations is far below the first generation's.
        assert!(dev.history.best_so_far[19] < dev.history.best[0], "{what}");
        // The elite stay: the best so far never rises and is in the final population.
        assert!(dev.history.best_so_far.windows(2).all(|w| w[1] <= w[0]));
        let bc = dev.best_cost as f32;
        assert!(dev.costs.contains(&bc), "{what}: the best was lost");
        assert!(b.contains(dev.best));
        for i in 0..dev.population.len() {
            assert!(
                b.contains(dev.population.gains(i)),
                "{what}: {i} outside the box"
            );
        }
    }
}

/// 100 generations with no stopping rule and no live observer: one transfer, at the end
/// (the host-bred GPU path waits once a generation). Through the binary, the report says so.
#[test]
fn a_device_run_reads_back_once() {
    let Some(ctx) = context() else { return };
    let p = problem();
    let cfg = config(64, 100);
    let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
    let (out, run) = gpu::run(
        &cfg,
        &Bounds::PAPER,
        &mut ev,
        &mut (),
        gpu::Options::default(),
    )
    .unwrap();
    assert_eq!(out.generations, 100);
    assert_eq!(run.read_backs, 1);
    let mut host_ev = GpuEvaluator::new(ctx, &p).unwrap();
    let host = GaConfig {
        on_host: true,
        ..cfg.clone()
    };
    host.run(&Bounds::PAPER, &mut host_ev, &mut ()).unwrap();
    assert_eq!(host_ev.read_backs(), 100);

    let (code, stdout, stderr) = run_cli(&[
        "tune",
        "--device",
        "gpu",
        "--pop",
        "64",
        "--generations",
        "100",
        "--json",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let rb = v["device"]["read_backs"].as_u64().unwrap();
    assert!((1..=2).contains(&rb), "read_backs {rb}");
    assert_eq!(v["device"]["ga_on_device"], true);
    assert_eq!(v["generations"], 100);
    let (code, stdout, stderr) = run_cli(&[
        "tune",
        "--device",
        "gpu",
        "--pop",
        "64",
        "--generations",
        "10",
        "--json",
        "--ga-on-host",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["device"]["ga_on_device"], false);
    assert_eq!(v["device"]["read_backs"], 10);
}

/// Target and stall are decided on the device, at the same generation as the twin decides
/// them; the wall-clock budget at the first poll.
#[test]
fn stopping_rules_work_on_the_device() {
    // A target the free run reaches at generation 13 or so.
    check_stopping_rules(&config(128, 100), 12, 2);
}

/// The stopping rules of a 100-generation run `cfg` on the device against its twin: the
/// target the free run reaches at generation `target_at` + 1 (the device stops there too),
/// a stall limit of `stall` generations, and a wall-clock budget that ends it at the first
/// poll; read-backs are the polls plus the final transfer.
pub(super) fn check_stopping_rules(cfg: &GaConfig, target_at: usize, stall: usize) {
    let Some(ctx) = context() else { return };
    let p = problem();
    let b = Bounds::PAPER;
    let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
    let free = twin::run(cfg, &b, &mut ev, &mut ()).unwrap();
    let target = free.history.best_so_far[target_at];
    let g_target = free
        .history
        .best_so_far
        .iter()
        .position(|&v| v <= target)
        .unwrap()
        + 1;
    let rules = [
        (
            GaConfig {
                target: Some(target),
                ..cfg.clone()
            },
            StopReason::Target,
            Some(g_target),
        ),
        (
            GaConfig {
                stall: Some(stall),
                ..cfg.clone()
            },
            StopReason::Stall,
            None,
        ),
    ];
    for (rule, reason, at) in rules {
        let (dev, run) = gpu::run(&rule, &b, &mut ev, &mut (), gpu::Options::default()).unwrap();
        let host = twin::run(&rule, &b, &mut ev, &mut ()).unwrap();
        assert_same(&dev, &host, &format!("{reason:?}"));
        assert_eq!(dev.stop, reason);
        assert!(dev.generations < 100);
        if let Some(g) = at {
            assert_eq!(dev.generations, g);
        }
        // Polled every POLL_EVERY generations, then the final transfer.
        assert_eq!(
            run.read_backs as usize,
            dev.generations
                .div_ceil(gpu::POLL_EVERY)
                .min(99 / gpu::POLL_EVERY)
                + 1
        );
        assert_eq!(dev.history.best.len(), dev.generations);
    }
    let timed = GaConfig {
        time_s: Some(1e-6),
        ..cfg.clone()
    };
    let (dev, _) = gpu::run(&timed, &b, &mut ev, &mut (), gpu::Options::default()).unwrap();
    assert_eq!(dev.stop, StopReason::Time);
    assert_eq!(dev.generations, gpu::POLL_EVERY);
    assert_eq!(dev.history.best.len(), gpu::POLL_EVERY);
}

/// A live observer sees every generation once, in order, while the run goes.
#[test]
fn a_live_observer_sees_every_generation() {
    let Some(ctx) = context() else { return };
    let p = problem();
    let cfg = config(64, 25);
    let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
    let mut seen = Vec::new();
    let mut obs = |s: &ibl_gpu::ga::GenerationStats| seen.push((s.generation, s.best_so_far));
    let opts = gpu::Options {
        live: true,
        fault: None,
    };
    let (out, run) = gpu::run(&cfg, &Bounds::PAPER, &mut ev, &mut obs, opts).unwrap();
    assert_eq!(
        seen.iter().map(|s| s.0).collect::<Vec<_>>(),
        (1..=25).collect::<Vec<_>>()
    );
    assert_eq!(
        seen.iter().map(|s| s.1).collect::<Vec<_>>(),
        out.history.best_so_far
    );
    assert_eq!(run.read_backs, 3);
}

/// A device that refuses a buffer or is lost mid-run: one line, exit 2, no output folder.
#[test]
fn device_failure_mid_run_is_an_error_and_writes_nothing() {
    check_failure_mid_run(&["--pop", "64"]);
}

/// `tune --device gpu --generations 30 -q --out DIR` with `args` and an injected device fault
/// (a refused buffer at generation 5, a lost device at 12): one line, exit 2, no output folder.
pub(super) fn check_failure_mid_run(args: &[&str]) {
    if context().is_none() {
        return;
    }
    for (fault, says) in [("oom@5", "generation 5"), ("lost@12", "lost")] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("results");
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
            .args(["tune", "--device", "gpu", "--generations", "30", "-q"])
            .args(args)
            .arg("--out")
            .arg(&out)
            .env("IBL_GPU_FAULT", fault)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{fault}: {stderr}");
        let last = stderr.lines().last().unwrap_or_default();
        assert!(
            last.starts_with("ibl-gpu: ") && last.contains(says),
            "{fault}: {stderr}"
        );
        assert!(
            !Path::new(&out).exists(),
            "{fault}: wrote {}",
            out.display()
        );
    }
}

/// Quality on the paper's problem: the device GA's twin at 65 536 x 100 on the CPU kernel
/// reaches the host GA's J within 0.1 % (after the same f64 re-scoring); on the software
/// adapter, too slow for that size in a test, 2048 x 40 reaches it within 0.5 %.
#[test]
fn device_ga_reaches_the_host_gas_optimum() {
    let p = problem();
    let b = Bounds::PAPER;
    let cfg = config(65_536, 100);
    let mut cpu = CpuEvaluator::new(&p);
    let out = twin::run(&cfg, &b, &mut cpu, &mut ()).unwrap();
    let best = tune::rescore(&p, &tune::candidates(&out, 32))[0];
    assert!(rel(best.j, J_HOST) < 1e-3, "twin at 65 536: J {}", best.j);

    let Some(ctx) = context() else { return };
    let cfg = config(2048, 40);
    let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
    let (out, _) = gpu::run(&cfg, &b, &mut ev, &mut (), gpu::Options::default()).unwrap();
    let best = tune::rescore(&p, &tune::candidates(&out, 32))[0];
    assert!(
        rel(best.j, J_HOST) < 5e-3,
        "device at 2048 x 40: J {}",
        best.j
    );
}

/// `ibl-gpu check-device` on the software adapter: every plant order agrees with the CPU
/// kernel, the GA passes equal their twin, and both throughputs are measured.
#[test]
fn check_device_reports_agreement_and_throughput() {
    if context().is_none() {
        return;
    }
    let (code, stdout, stderr) = run_cli(&["check-device", "--individuals", "512", "--json"]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let c = &v["check"];
    assert_eq!(c["ok"], true);
    let orders: Vec<u64> = c["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| k["order"].as_u64().unwrap())
        .collect();
    assert_eq!(orders, [1, 2, 3, 4]);
    for k in c["cases"].as_array().unwrap() {
        assert_eq!(k["individuals"], 512 + 32);
        assert_eq!(k["disagree"], 0, "{k}");
    }
    for kind in ["ga", "paper_ga"] {
        assert_eq!(c[kind]["identical"], true, "{kind}");
        assert_eq!(c[kind]["read_backs"], 1, "{kind}");
    }
    assert!(c["throughput"]["gpu_steps_per_s"].as_f64().unwrap() > 0.0);
    assert!(c["throughput"]["cpu_steps_per_s"].as_f64().unwrap() > 0.0);
}

/// Several scenarios reduced on the device (their mean, their maximum): the GA reads the
/// reduced costs and still equals its twin bit for bit.
#[test]
fn device_ga_over_reduced_scenarios_equals_its_twin() {
    use ibl_gpu::control::controller::Controller;
    use ibl_gpu::eval::batch::Reduction;
    use ibl_gpu::plant::discretise::DelayMode;
    let Some(ctx) = context() else { return };
    let scenarios = vec![
        paper_scenario(),
        super::util::scenario_with(DelayMode::Exact, Controller::default(), 0.05, 200),
    ];
    for reduction in [Reduction::Mean, Reduction::Max] {
        let p = Problem::new(scenarios.clone(), vec![1.0, 1.0], reduction).unwrap();
        let cfg = config(200, 12);
        let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
        let (dev, run) = gpu::run(
            &cfg,
            &Bounds::PAPER,
            &mut ev,
            &mut (),
            gpu::Options::default(),
        )
        .unwrap();
        assert_eq!(run.read_backs, 1);
        let host = twin::run(&cfg, &Bounds::PAPER, &mut ev, &mut ()).unwrap();
        assert_same(&dev, &host, &format!("{reduction:?}"));
    }
}
