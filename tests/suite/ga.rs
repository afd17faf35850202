//! The GA engine (src/ga) and the tune run (src/experiments/tune.rs): determinism, bounds, stopping rules,
//! the paper GA's operators (docs/model.md section 5), and the headline results on the paper's problem
//!: 4096 x 100 within 0.1 % of the minimum that a grid plus f64 refinement finds, and
//! the paper-preset GA beating the paper's gains (J = 12.5101, docs/model.md section 4) on most seeds.

use std::sync::OnceLock;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem, cost_f64};
use ibl_gpu::experiments::tune;
use ibl_gpu::ga::grid::{Grid, minimum, scan};
use ibl_gpu::ga::local::{RefineOptions, pattern_search};
use ibl_gpu::ga::modern::{CrossoverKind, MutationKind};
use ibl_gpu::ga::paper::{self, CrossoverSource, PmSchedule};
use ibl_gpu::ga::{BoundHandling, Bounds, GaConfig, GaKind, Outcome, StopReason};
use ibl_gpu::plant::discretise::DelayMode;

use super::util::paper_scenario;

/// J of the paper's gains under the default reading (docs/model.md section 4).
const J_PAPER: f64 = 12.5101;

fn paper_problem() -> Problem {
    Problem::single(paper_scenario())
}

fn run(cfg: &GaConfig, bounds: &Bounds) -> Outcome {
    let problem = paper_problem();
    let mut ev = CpuEvaluator::new(&problem);
    cfg.run(bounds, &mut ev, &mut ()).unwrap()
}

fn bits(p: &Population) -> Vec<[u32; 3]> {
    (0..p.len())
        .map(|i| [p.kp[i].to_bits(), p.kd[i].to_bits(), p.ki[i].to_bits()])
        .collect()
}

fn same_run(a: &Outcome, b: &Outcome) -> bool {
    bits(&a.population) == bits(&b.population)
        && a.costs
            .iter()
            .map(|c| c.to_bits())
            .eq(b.costs.iter().map(|c| c.to_bits()))
        && a.history == b.history
        && a.best == b.best
}

fn modern(pop: usize, generations: usize, seed: u64) -> GaConfig {
    GaConfig {
        pop,
        generations,
        seed,
        ..GaConfig::default()
    }
}

fn paper_ga(seed: u64) -> GaConfig {
    GaConfig {
        seed,
        ..GaConfig::paper()
    }
}

#[test]
fn same_seed_gives_a_bit_identical_run() {
    let b = Bounds::PAPER;
    for cfg in [modern(512, 30, 7), paper_ga(7)] {
        let (x, y) = (run(&cfg, &b), run(&cfg, &b));
        assert!(same_run(&x, &y), "{:?} differs between two runs", cfg.kind);
        let z = run(
            &GaConfig {
                seed: 8,
                ..cfg.clone()
            },
            &b,
        );
        assert!(!same_run(&x, &z), "{:?}: seed has no effect", cfg.kind);
    }
}

#[test]
fn the_path_does_not_depend_on_the_thread_count() {
    // 2048 individuals: the CPU evaluator splits them over the pool's threads (chunks of 256).
    let cfg = modern(2048, 15, 3);
    let in_pool = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(&cfg, &Bounds::PAPER))
    };
    let (one, two, four) = (in_pool(1), in_pool(2), in_pool(4));
    assert!(same_run(&one, &two) && same_run(&one, &four));
}

/// Fails the run if any individual handed to the evaluator lies outside the box.
struct BoxCheck {
    inner: CpuEvaluator,
    bounds: Bounds,
    seen: usize,
}

impl BatchEvaluator for BoxCheck {
    fn name(&self) -> String {
        "box check".into()
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> ibl_gpu::Result<()> {
        for i in 0..pop.len() {
            let g = pop.gains(i);
            assert!(self.bounds.contains(g), "{g:?} outside {:?}", self.bounds);
        }
        self.seen += pop.len();
        self.inner.evaluate(pop, out)
    }
}

#[test]
fn every_evaluated_individual_lies_in_the_box() {
    // A small box that cuts through the paper's basin, with bounds that are not f32 numbers,
    // so operators keep pushing genes onto its faces.
    let bounds = Bounds::new([0.3, 0.7], [0.1, 0.6], [0.05, 0.1]).unwrap();
    let problem = paper_problem();
    let mut cases = Vec::new();
    for handling in [BoundHandling::Clamp, BoundHandling::Reflect] {
        for crossover in [CrossoverKind::Blend, CrossoverKind::Sbx] {
            for mutation in [MutationKind::Gaussian, MutationKind::Polynomial] {
                cases.push(GaConfig {
                    bound_handling: handling,
                    crossover,
                    mutation,
                    alpha: 2.0,
                    sigma: 0.8,
                    pm: Some(0.5),
                    ..modern(200, 20, 5)
                });
            }
        }
        for (schedule, source) in [
            (PmSchedule::Constant, CrossoverSource::Reproduced),
            (PmSchedule::Graded, CrossoverSource::PreReproduction),
        ] {
            cases.push(GaConfig {
                bound_handling: handling,
                pm_schedule: schedule,
                crossover_source: source,
                ..paper_ga(5)
            });
        }
    }
    for cfg in cases {
        let mut ev = BoxCheck {
            inner: CpuEvaluator::new(&problem),
            bounds,
            seen: 0,
        };
        let out = cfg.run(&bounds, &mut ev, &mut ()).unwrap();
        assert_eq!(ev.seen as u64, out.evaluations);
        assert!(bounds.contains(out.best));
    }
}

#[test]
fn elitism_never_loses_the_best() {
    // With a deterministic evaluator an elite is re-evaluated to the same cost, so the best of
    // each generation can only fall.
    for cfg in [modern(256, 40, 2), paper_ga(2)] {
        let out = run(&cfg, &Bounds::PAPER);
        let h = &out.history;
        assert_eq!(h.best.len(), cfg.generations);
        for g in 1..h.best.len() {
            assert!(
                h.best[g] <= h.best[g - 1],
                "{:?} gen {g}: {:?}",
                cfg.kind,
                h.best
            );
            assert_eq!(h.best_so_far[g], h.best[g]);
        }
        assert_eq!(out.best_cost, *h.best.last().unwrap());
    }
}

/// The modern GA's elites are the e lowest costs, best first, ties by the lower index, in the
/// first e slots of the next generation: for the one-scan buffer (e <= 128) and for the
/// partition of integer keys (larger e), with repeated costs, an infinity and a NaN.
#[test]
fn modern_elites_are_the_lowest_costs_best_first() {
    use ibl_gpu::ga::{Context, Draws};
    let n = 5000;
    let gains: Vec<Gains> = (0..n)
        .map(|i| Gains::new(i as f64 * 1e-3, 0.5, 0.25))
        .collect();
    let pop = Population::from_gains(&gains);
    // Costs with many ties (i mod 97), one infinity and one NaN (last in total order).
    let mut costs: Vec<f32> = (0..n).map(|i| ((i * 7919) % 97) as f32 * 0.5).collect();
    costs[3] = f32::INFINITY;
    costs[10] = f32::NAN;
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]).then(a.cmp(&b)));
    let b32 = Bounds::PAPER.f32_box();
    let ctx = Context {
        bounds: &b32,
        bound_handling: BoundHandling::Clamp,
        generation: 0,
        max_generations: 10,
    };
    for elite in [1, 37, 128, 129, 700, n - 1] {
        let cfg = GaConfig {
            elite: Some(elite),
            ..modern(n, 10, 1)
        };
        let mut ga = cfg.strategy().unwrap();
        let mut next = Population::default();
        ibl_gpu::ga::resize(&mut next, n);
        ga.breed(&ctx, &pop, &costs, &mut next, &mut Draws::new(1));
        assert_eq!(next.len(), n);
        for (slot, &i) in order[..elite].iter().enumerate() {
            assert_eq!(next.kp[slot], pop.kp[i], "elite {elite}, slot {slot}");
        }
    }
}

#[test]
fn proportional_reproduction_follows_spec_section_5() {
    let costs = [4.0f32, 1.0, 2.0, f32::INFINITY, 8.0, 1.0, 3.0];
    let n = costs.len();
    let mut s = paper::Scratch::default();
    let best = paper::reproduce(&costs, &mut s);
    // Fitness ties (indices 1 and 5) sort stably ascending, so the later index ranks last.
    assert_eq!(best, 5);
    assert_eq!(s.slots.len(), n);
    let f: Vec<f64> = costs.iter().map(|&j| 1.0 / (j as f64 + 1e-10)).collect();
    let sum: f64 = f.iter().sum();
    for (i, fi) in f.iter().enumerate() {
        let share = fi / sum * n as f64;
        let copies = s.slots.iter().filter(|&&p| p == i).count();
        assert!(
            copies == share.floor() as usize || copies == share.floor() as usize + 1,
            "individual {i}: {copies} copies for a share of {share}"
        );
    }
    assert!(!s.slots.contains(&3), "an infinite cost has no share");
    // Best first: parents appear in order of falling fitness.
    for w in s.slots.windows(2) {
        assert!(f[w[0]] >= f[w[1]], "{:?}", s.slots);
    }
    // The MATLAB program's graded Pm_i = 0.10 - i 0.01 / N, i = 1..N.
    assert!((paper::pm_at(PmSchedule::Graded, 0.5, 0, 30) - (0.10 - 0.01 / 30.0)).abs() < 1e-15);
    assert!((paper::pm_at(PmSchedule::Graded, 0.5, 29, 30) - 0.09).abs() < 1e-15);
    assert_eq!(paper::pm_at(PmSchedule::Constant, 0.033, 29, 30), 0.033);
}

#[test]
fn stopping_rules_end_the_run() {
    let b = Bounds::PAPER;
    let out = run(
        &GaConfig {
            target: Some(1e6),
            ..modern(64, 50, 1)
        },
        &b,
    );
    assert_eq!((out.stop, out.generations), (StopReason::Target, 1));
    let out = run(
        &GaConfig {
            stall: Some(3),
            ..modern(16, 100_000, 1)
        },
        &b,
    );
    assert_eq!(out.stop, StopReason::Stall);
    let h = &out.history.best_so_far;
    let n = h.len();
    assert!(n < 100_000 && h[n - 1] == h[n - 4] && (n == 4 || h[n - 5] > h[n - 4]));
    let out = run(
        &GaConfig {
            time_s: Some(0.05),
            ..modern(16, 100_000_000, 1)
        },
        &b,
    );
    assert_eq!(out.stop, StopReason::Time);
    assert!(out.elapsed.as_secs_f64() < 2.0);
    assert_eq!(run(&modern(16, 7, 1), &b).stop, StopReason::Generations);
}

#[test]
fn bad_settings_are_refused() {
    let b = Bounds::PAPER;
    let bad = [
        modern(0, 10, 1),
        modern(1, 10, 1),
        modern(10, 0, 1),
        GaConfig {
            pc: 1.5,
            ..modern(10, 10, 1)
        },
        GaConfig {
            pm: Some(-0.1),
            ..modern(10, 10, 1)
        },
        GaConfig {
            pm: Some(f64::NAN),
            ..paper_ga(1)
        },
        GaConfig {
            tournament: 0,
            ..modern(10, 10, 1)
        },
        GaConfig {
            elite: Some(10),
            ..modern(10, 10, 1)
        },
        GaConfig {
            stall: Some(0),
            ..modern(10, 10, 1)
        },
        GaConfig {
            time_s: Some(0.0),
            ..modern(10, 10, 1)
        },
    ];
    let problem = paper_problem();
    for cfg in bad {
        let mut ev = CpuEvaluator::new(&problem);
        assert!(cfg.run(&b, &mut ev, &mut ()).is_err(), "{cfg:?} accepted");
    }
    assert!(Bounds::new([5.0, 1.0], [0.0, 1.0], [0.0, 1.0]).is_err());
    assert!(Bounds::new([0.0, 1.0], [0.5, 0.5], [0.0, 1.0]).is_err());
    assert!(Bounds::new([0.0, f64::INFINITY], [0.0, 1.0], [0.0, 1.0]).is_err());
    assert_eq!(ibl_gpu::ga::parse_duration("2s").unwrap(), 2.0);
    assert_eq!(ibl_gpu::ga::parse_duration("250ms").unwrap(), 0.25);
    assert_eq!(ibl_gpu::ga::parse_duration("1m").unwrap(), 60.0);
    assert_eq!(ibl_gpu::ga::parse_duration("1m 30s").unwrap(), 90.0);
    assert_eq!(ibl_gpu::ga::parse_duration("1.5").unwrap(), 1.5);
    assert_eq!(ibl_gpu::ga::parse_duration("1.5s").unwrap(), 1.5);
    for t in ["", "0s", "0", "-1s", "2 parsecs", "abc", "inf", "NaN"] {
        let e = ibl_gpu::ga::parse_duration(t).unwrap_err().to_string();
        assert!(
            e.starts_with("invalid time") && e.lines().count() == 1,
            "{t:?}: {e}"
        );
    }
}

#[test]
fn pattern_search_finds_a_bowl_minimum_and_stays_in_the_box() {
    let b = Bounds::PAPER;
    // Minimum inside the box at (3, 0.25, 0.5); a second bowl centred outside (ki = 1.5) ends on
    // the face ki = 1.
    for (centre, expect) in [
        ([3.0, 0.25, 0.5], [3.0, 0.25, 0.5]),
        ([3.0, 0.25, 1.5], [3.0, 0.25, 1.0]),
    ] {
        let mut f = |pts: &[[f64; 3]]| {
            pts.iter()
                .map(|p| {
                    assert!(b.contains(Gains::new(p[0], p[1], p[2])));
                    (0..3).map(|j| (p[j] - centre[j]).powi(2)).sum::<f64>()
                })
                .collect()
        };
        let r = pattern_search(&mut f, [10.0, 0.9, 0.1], &b, &RefineOptions::default());
        let x = r.gains.as_array();
        for j in 0..3 {
            assert!((x[j] - expect[j]).abs() < 1e-6, "{x:?} vs {expect:?}");
        }
        assert!(r.cost <= r.start_cost);
    }
}

#[test]
fn tune_reports_the_f64_best_of_the_rescored() {
    let problem = paper_problem();
    let mut ev = CpuEvaluator::new(&problem);
    let cfg = modern(512, 20, 4);
    let (r, out) = tune::tune(&problem, &mut ev, &cfg, &Bounds::PAPER, &mut ()).unwrap();
    assert!(r.rescored.len() > 1 && r.rescored.len() <= cfg.rescore + 1);
    assert_eq!(r.best.j, cost_f64(&problem, r.best.gains()));
    assert!(r.rescored.iter().all(|s| s.j >= r.best.j));
    // The best-ever individual is always among the candidates.
    assert!(r.rescored.iter().any(|s| s.gains() == out.best));
    assert_eq!(r.evaluations, 512 * 20);
    assert_eq!(r.ga.pm, Some(0.1));
}

/// min J of the paper's problem (exact delay): a 64^3 grid of the box (f32 kernel), its 64
/// lowest points re-scored in f64, the best 8 refined by f64 pattern search.
fn reference_minimum() -> (Gains, f64) {
    static M: OnceLock<(Gains, f64)> = OnceLock::new();
    *M.get_or_init(|| {
        let problem = paper_problem();
        let mut ev = CpuEvaluator::new(&problem);
        let grid = Grid::new([64; 3], Bounds::PAPER).unwrap();
        let sc = scan(&grid, &mut ev, 1 << 16, &mut |_, _| {}).unwrap();
        let (_, r) = minimum(&problem, &sc, 64, 8, &RefineOptions::default()).unwrap();
        (r.gains, r.cost)
    })
}

#[test]
fn large_ga_reaches_the_grid_minimum_for_10_of_10_seeds() {
    let (g_ref, j_ref) = reference_minimum();
    let problem = paper_problem();
    assert_eq!(problem.scenarios[0].plant.d, 1);
    assert_eq!(
        DelayMode::Exact,
        ibl_gpu::io::config::Settings::default()
            .simulation
            .delay_mode
    );
    let mut ev = CpuEvaluator::new(&problem);
    let mut js = Vec::new();
    for seed in 1..=10 {
        let (r, _) = tune::tune(
            &problem,
            &mut ev,
            &modern(4096, 100, seed),
            &Bounds::PAPER,
            &mut (),
        )
        .unwrap();
        js.push(r.best.j);
    }
    eprintln!("reference minimum J = {j_ref:.6} at {g_ref:?}; 4096 x 100 over 10 seeds: {js:.6?}");
    for (s, j) in js.iter().enumerate() {
        assert!(
            *j <= j_ref * 1.001,
            "seed {}: J = {j} is more than 0.1 % above the minimum {j_ref}",
            s + 1
        );
    }
}

#[test]
fn paper_preset_beats_the_papers_gains_on_most_of_20_seeds() {
    let problem = paper_problem();
    let j_paper = cost_f64(&problem, Gains::PAPER);
    assert!((j_paper - J_PAPER).abs() < 5e-5, "{j_paper}");
    let mut ev = CpuEvaluator::new(&problem);
    let mut js = Vec::new();
    for seed in 1..=20 {
        let (r, _) =
            tune::tune(&problem, &mut ev, &paper_ga(seed), &Bounds::PAPER, &mut ()).unwrap();
        assert_eq!(
            (r.ga.kind, r.ga.pop, r.generations),
            (GaKind::Paper, 30, 100)
        );
        js.push(r.best.j);
    }
    let wins = js.iter().filter(|&&j| j < j_paper).count();
    eprintln!(
        "paper-preset 30 x 100 beats J(paper gains) = {j_paper:.4} on {wins} of 20 seeds: {js:.4?}"
    );
    assert!(wins > 10, "only {wins} of 20 seeds beat the paper's gains");
}

#[test]
fn gaussian_mutation_table_is_the_normal_quantile() {
    use ibl_gpu::ga::modern::normal_quantile;
    // Standard normal quantiles (Abramowitz and Stegun, table 26.5).
    for (p, z) in [
        (0.5, 0.0),
        (0.975, 1.959_963_985),
        (0.995, 2.575_829_304),
        (0.001, -3.090_232_306),
    ] {
        assert!(
            (normal_quantile(p) - z).abs() < 1e-8,
            "{p}: {}",
            normal_quantile(p)
        );
    }
}

#[test]
fn gpu_path_finds_the_same_best_gains() {
    use ibl_gpu::eval::gpu::GpuEvaluator;
    let problem = paper_problem();
    let Some(ctx) = super::util::gpu() else {
        return;
    };
    // No CPU fallback here: a GPU failure fails the test.
    let mut gpu = GpuEvaluator::new(ctx, &problem).unwrap();
    let mut cpu = CpuEvaluator::new(&problem);
    // The host GA over the GPU evaluator (the device GA is tests/suite/device_ga.rs's).
    let cfg = GaConfig {
        on_host: true,
        ..modern(1024, 60, 11)
    };
    let (g, _) = tune::tune(&problem, &mut gpu, &cfg, &Bounds::PAPER, &mut ()).unwrap();
    let (c, _) = tune::tune(&problem, &mut cpu, &cfg, &Bounds::PAPER, &mut ()).unwrap();
    eprintln!(
        "GPU ({}) best {:?} J {}; CPU best {:?} J {}",
        g.evaluator,
        g.best.gains(),
        g.best.j,
        c.best.gains(),
        c.best.j
    );
    let (a, b) = (g.best.gains().as_array(), c.best.gains().as_array());
    for j in 0..3 {
        assert!(
            (a[j] - b[j]).abs() <= 1e-4,
            "gene {j}: GPU {a:?} vs CPU {b:?}"
        );
    }
    assert!((g.best.j - c.best.j).abs() <= 1e-4 * c.best.j);
}

/// A cost in closed form, pure f32 arithmetic: a tilted bowl over the box, quantised to 1/64
/// so that many individuals tie, +inf on a slab of large kp and NaN on a thin one (the
/// operators' non-finite paths). It keeps the fingerprints below a property of the GA alone.
struct Bowl;

impl BatchEvaluator for Bowl {
    fn name(&self) -> String {
        "bowl".into()
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> ibl_gpu::Result<()> {
        for (i, c) in out.iter_mut().enumerate() {
            let (p, d, k) = (pop.kp[i], pop.kd[i], pop.ki[i]);
            let j = (p - 3.0) * (p - 3.0)
                + 40.0 * (d - 0.4) * (d - 0.4)
                + 900.0 * (k - 0.05) * (k - 0.05)
                + 0.5 * p * d;
            *c = if p > 19.0 {
                f32::INFINITY
            } else if (17.0..17.25).contains(&p) {
                f32::NAN
            } else {
                (j * 64.0).floor() / 64.0
            };
        }
        Ok(())
    }
}

/// FNV-1a (64 bit) of a run's final population, its costs, its history and its best: a
/// fingerprint that changes with any bit of the path.
fn fingerprint(o: &Outcome) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut eat = |w: u64| {
        for b in w.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    for [a, b, c] in bits(&o.population) {
        eat(a as u64);
        eat(b as u64);
        eat(c as u64);
    }
    o.costs.iter().for_each(|c| eat(c.to_bits() as u64));
    let hist = &o.history;
    for s in [&hist.best, &hist.mean, &hist.best_so_far] {
        s.iter().for_each(|v| eat(v.to_bits()));
    }
    hist.non_finite.iter().for_each(|&k| eat(k as u64));
    o.best.as_array().iter().for_each(|v| eat(v.to_bits()));
    eat(o.best_cost.to_bits());
    eat(o.generations as u64);
    h
}

/// Each GA path keeps the exact run it had: the fingerprints were printed by this test's loop
/// from the engine as it stood before its operators were rewritten for speed, and recorded
/// here. A change to any operator, to the order of the random draws or to the run loop's
/// statistics shows here.
#[test]
fn ga_paths_match_their_recorded_fingerprints() {
    let cases: Vec<(&str, GaConfig, u64)> = vec![
        (
            "modern 4096 x 100 (tune's default)",
            modern(4096, 100, 1),
            0x742d42306a2996ab,
        ),
        ("modern 512 x 30", modern(512, 30, 7), 0x6bc51703fe1ad3f3),
        (
            "sbx polynomial reflect, tournament 3, odd offspring",
            GaConfig {
                crossover: CrossoverKind::Sbx,
                mutation: MutationKind::Polynomial,
                bound_handling: BoundHandling::Reflect,
                tournament: 3,
                elite: Some(3),
                ..modern(300, 25, 2)
            },
            0x16d53f1761676616,
        ),
        (
            "blend polynomial, elite 150",
            GaConfig {
                mutation: MutationKind::Polynomial,
                elite: Some(150),
                alpha: 1.5,
                ..modern(1000, 20, 3)
            },
            0xc2c9ca685dc916e0,
        ),
        (
            "sbx gaussian reflect, tournament 4, pm 0.6",
            GaConfig {
                crossover: CrossoverKind::Sbx,
                tournament: 4,
                pm: Some(0.6),
                bound_handling: BoundHandling::Reflect,
                ..modern(257, 20, 4)
            },
            0xce3714e84a24720e,
        ),
        ("paper", paper_ga(3), 0x579d264f65878b7f),
        (
            "paper graded, pre-reproduction, reflect",
            GaConfig {
                pm_schedule: PmSchedule::Graded,
                crossover_source: CrossoverSource::PreReproduction,
                bound_handling: BoundHandling::Reflect,
                ..paper_ga(5)
            },
            0x1567f90331dde901,
        ),
    ];
    for (name, cfg, want) in &cases {
        let out = cfg.run(&Bounds::PAPER, &mut Bowl, &mut ()).unwrap();
        let got = fingerprint(&out);
        // Thirty individuals may miss the non-finite slabs; the large populations do not.
        assert!(
            cfg.pop < 100 || out.history.non_finite[0] > 0,
            "{name}: no non-finite cost drawn"
        );
        assert_eq!(
            got, *want,
            "{name}: fingerprint {got:#018x}, recorded {want:#018x}"
        );
    }
}
