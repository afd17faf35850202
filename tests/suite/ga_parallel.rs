//! The GA's operators spread over the cores: a seed's run is the same on any number of threads,
//! and the paper GA's reproduction is exactly the stable-sort procedure of docs/model.md section
//! 5 (MATLAB's `sort`, which is stable).

use ibl_gpu::eval::batch::{CpuEvaluator, Population, Problem};
use ibl_gpu::ga::modern::{CrossoverKind, MutationKind};
use ibl_gpu::ga::paper::{self, FITNESS_EPS};
use ibl_gpu::ga::{BoundHandling, Bounds, GaConfig, GaKind, Outcome};
use rand::{Rng, SeedableRng};
use serde_json::Value;

use super::util::{paper_scenario, run_cli};

fn run_on(threads: usize, cfg: &GaConfig) -> Outcome {
    let problem = Problem::single(paper_scenario());
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(|| {
            let mut ev = CpuEvaluator::new(&problem);
            cfg.run(&Bounds::PAPER, &mut ev, &mut ()).unwrap()
        })
}

fn bits(p: &Population) -> Vec<[u32; 3]> {
    (0..p.len())
        .map(|i| [p.kp[i].to_bits(), p.kd[i].to_bits(), p.ki[i].to_bits()])
        .collect()
}

fn assert_same(a: &Outcome, b: &Outcome, what: &str) {
    assert_eq!(
        bits(&a.population),
        bits(&b.population),
        "{what}: population"
    );
    assert!(
        a.costs
            .iter()
            .map(|c| c.to_bits())
            .eq(b.costs.iter().map(|c| c.to_bits())),
        "{what}: costs"
    );
    assert_eq!(a.history, b.history, "{what}: history");
    assert_eq!(a.best, b.best, "{what}: best");
}

#[test]
fn every_operator_breeds_the_same_generations_on_1_2_3_and_7_threads() {
    // Odd sizes leave a last pair with one child; 1100 individuals are 5 blocks of pairs, so
    // 2, 3 and 7 threads split them unevenly (7: more threads than blocks).
    let base = GaConfig {
        pop: 1101,
        generations: 8,
        seed: 11,
        ..GaConfig::default()
    };
    let configs = [
        base.clone(),
        GaConfig {
            crossover: CrossoverKind::Sbx,
            mutation: MutationKind::Polynomial,
            bound_handling: BoundHandling::Reflect,
            elite: Some(0),
            pop: 1100,
            ..base.clone()
        },
        // A larger tournament draws from the run's own stream, in order.
        GaConfig {
            tournament: 3,
            ..base.clone()
        },
        GaConfig {
            kind: GaKind::Paper,
            ..base.clone()
        },
    ];
    for cfg in &configs {
        let one = run_on(1, cfg);
        for t in [2, 3, 7] {
            let what = format!("{:?} {:?}, {t} threads", cfg.kind, cfg.crossover);
            assert_same(&one, &run_on(t, cfg), &what);
        }
    }
}

/// Proportional reproduction as docs/model.md section 5 states it, with stable comparison
/// sorts (MATLAB's): fitness ascending, equal fitness in index order; floor(share) copies, the
/// leftover slots to the last entries of the remainders' stable ascending sort.
fn reference_reproduce(costs: &[f32]) -> (Vec<usize>, usize) {
    let n = costs.len();
    let fitness: Vec<f64> = costs
        .iter()
        .map(|&j| {
            let f = 1.0 / (j as f64 + FITNESS_EPS);
            if f.is_finite() && f > 0.0 { f } else { 0.0 }
        })
        .collect();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| fitness[a].partial_cmp(&fitness[b]).unwrap());
    let best = order[n - 1];
    let sum: f64 = fitness.iter().sum();
    if !(sum > 0.0 && sum.is_finite()) {
        return (order.iter().rev().copied().collect(), best);
    }
    let shares: Vec<f64> = order.iter().map(|&i| fitness[i] / sum * n as f64).collect();
    let mut copies: Vec<usize> = shares.iter().map(|s| s.floor() as usize).collect();
    let left = n.saturating_sub(copies.iter().sum());
    let mut ranks: Vec<usize> = (0..n).collect();
    let rem = |k: usize| shares[k] - shares[k].floor();
    ranks.sort_by(|&a, &b| rem(a).partial_cmp(&rem(b)).unwrap());
    for &k in ranks.iter().rev().take(left) {
        copies[k] += 1;
    }
    let mut slots = Vec::new();
    for k in (0..n).rev() {
        for _ in 0..copies[k] {
            if slots.len() < n {
                slots.push(order[k]);
            }
        }
    }
    slots.resize(n, best);
    (slots, best)
}

#[test]
fn reproduction_is_the_stable_sort_procedure_bit_for_bit() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let mut s = paper::Scratch::default();
    let specials = [
        0.0f32,
        -0.0,
        f32::INFINITY,
        f32::NAN,
        -1.0,
        1e-30,
        f32::from_bits(1),
    ];
    for n in [1usize, 2, 3, 7, 30, 257, 4096] {
        for case in 0..6 {
            let costs: Vec<f32> = (0..n)
                .map(|_| match case {
                    // Distinct costs around the paper's J.
                    0 => rng.random_range(8.0f32..40.0),
                    // Few values, many ties in fitness and in remainders.
                    1 => [8.5f32, 9.0, 12.0, 8.5][rng.random_range(0..4)],
                    // A converged population: one cost.
                    2 => 8.4,
                    // Costs with no share (inf, NaN, below -eps) and near zero.
                    3 => {
                        if rng.random_bool(0.3) {
                            specials[rng.random_range(0..specials.len())]
                        } else {
                            rng.random_range(0.0f32..100.0)
                        }
                    }
                    // Nothing has a share.
                    4 => f32::INFINITY,
                    // Widely spread: a few individuals take many copies each.
                    _ => 10f32.powf(rng.random_range(-3.0f32..3.0)),
                })
                .collect();
            let (slots, best) = reference_reproduce(&costs);
            let got = paper::reproduce(&costs, &mut s);
            assert_eq!(got, best, "n {n}, case {case}: best");
            assert_eq!(s.slots, slots, "n {n}, case {case}: slots");
        }
    }
}

#[test]
fn bench_reports_the_gas_share_and_read_backs_of_each_run() {
    let (code, out, err) = run_cli(&[
        "bench",
        "--sizes",
        "300",
        "--ga",
        "paper",
        "--generations",
        "4",
        "--repeat",
        "2",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1);
    let r = &rows[0];
    assert_eq!(r["ga"], "paper");
    let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
    let (wall, lp, ga, ev) = (f("wall_s"), f("loop_s"), f("ga_s"), f("evaluate_s"));
    // The loop is evaluation plus the GA's own time, and a part of the whole run.
    assert!(lp > 0.0 && lp <= wall, "{r}");
    assert!(
        ev > 0.0 && ga > 0.0 && (ga + ev - lp).abs() <= 1e-9 * lp,
        "{r}"
    );
    assert!((f("ga_share") - ga / lp).abs() < 1e-12, "{r}");
    // The CPU waits on no GPU transfers.
    assert_eq!(r["read_backs"], 0);
    assert_eq!(r["ga_on_device"], false);
}
