//! Tuning under robustness constraints (`--ms-max`, `--pm-min`, `--gm-min`): the per-individual
//! phase and gain margins of the f32 batch and its shader against the f64 analysis, constrained
//! tuning against a dense constrained search of the box in f64, robust runs constraining the
//! worst plant, margins in every report, and bad input through the binary.

use std::sync::OnceLock;

use bytemuck::Zeroable;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rayon::prelude::*;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use ibl_gpu::eval::gpu::GpuEvaluator;
use ibl_gpu::eval::select::Device;
use ibl_gpu::experiments::landscape;
use ibl_gpu::freq::Analysis;
use ibl_gpu::freq::batch::{MarginBatch, MarginOut, Needs};
use ibl_gpu::freq::constrained::{self, ConstrainedEvaluator, Ranking};
use ibl_gpu::freq::constraints::Constraints;
use ibl_gpu::ga::Bounds;
use ibl_gpu::ga::local::{RefineOptions, pattern_search};
use ibl_gpu::sim::sim64;
use ibl_gpu::sim::stability as robust;
use serde_json::Value;

use super::util::{gpu, paper_scenario, rel, run_cli, shader_margins, soa};

/// Random gains of the paper's box (kp [0, 20], kd [0, 1], ki [0, 1]), rounded to f32.
fn box_gains(n: usize, seed: u64) -> Vec<Gains> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let g = Gains::new(
                rng.random_range(0.0..20.0),
                rng.random_range(0.0..1.0),
                rng.random_range(0.0..1.0),
            );
            Gains::new(g.kp as f32 as f64, g.kd as f32 as f64, g.ki as f32 as f64)
        })
        .collect()
}

/// 4 000 random stable gains of the paper's box with their f64 margins.
struct Stable {
    gains: Vec<Gains>,
    pm: Vec<Option<f64>>,
    gm: Vec<Option<f64>>,
    band_lo: f64,
}

fn stable() -> &'static Stable {
    static SET: OnceLock<Stable> = OnceLock::new();
    SET.get_or_init(|| {
        let sc = paper_scenario();
        let a = Analysis::sampled(&sc, None).unwrap();
        let gains: Vec<Gains> = box_gains(40_000, 31)
            .into_par_iter()
            .filter(|&g| robust::is_stable(&sc, g))
            .collect::<Vec<_>>()
            .into_iter()
            .take(4_000)
            .collect();
        let m: Vec<_> = gains.par_iter().map(|&g| a.margins(g)).collect();
        let batch = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
        Stable {
            pm: m.iter().map(|m| m.phase_margin_deg).collect(),
            gm: m.iter().map(|m| m.gain_margin).collect(),
            band_lo: batch.omega[0][0],
            gains,
        }
    })
}

/// Stated accuracy of the batch's classical margins against the f64 analysis on these 4 000
/// stable gains, apart from phase-crossing pairs inside one scan chord (the test prints what it
/// sees; measured: PM within 5.3e-3 deg, GM within 1.3e-4 relative, 2 pairs missed): PM within
/// 0.01 deg, GM within 3e-4. A constrained run's winner is checked in f64 in any case.
const PM_TOL_DEG: f64 = 0.01;
const GM_TOL: f64 = 3e-4;

fn check_classical(what: &str, out: &[MarginOut]) {
    let set = stable();
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let (mut worst_pm, mut worst_gm) = (0.0f64, 0.0f64);
    let mut grazing = 0;
    for (i, o) in out.iter().enumerate() {
        let g = set.gains[i];
        let m = a.margins(g);
        // Crossings below the batch's band (slow integral action, PM near 90 deg) are the f64
        // analysis's alone.
        let below = m
            .gain_crossovers
            .iter()
            .any(|c| c.omega < set.band_lo * 1.01);
        match set.pm[i] {
            Some(pm) if !below => {
                let e = (o.pm_deg as f64 - pm).abs();
                worst_pm = worst_pm.max(e);
                assert!(
                    e < PM_TOL_DEG,
                    "{what} {i} {g:?}: PM {} vs f64 {pm}",
                    o.pm_deg
                );
            }
            None => assert!(o.pm_deg.is_infinite(), "{what} {i} {g:?}: {o:?}"),
            _ => {}
        }
        let below = m
            .phase_crossovers
            .iter()
            .any(|c| c.omega < set.band_lo * 1.01);
        // Two phase crossings within a scan chord (L grazing the negative real axis) leave Im L
        // with the same sign at both ends of the scan chord: the batch misses that pair.
        let pair = m
            .phase_crossovers
            .windows(2)
            .any(|w| (w[1].omega / w[0].omega).ln() < 4.0 * ibl_gpu::freq::batch::BATCH_DU);
        match set.gm[i] {
            Some(gm) if !below => {
                let e = rel(o.gm as f64, gm);
                if e >= GM_TOL && pair {
                    grazing += 1;
                    continue;
                }
                worst_gm = worst_gm.max(e);
                assert!(e < GM_TOL, "{what} {i} {g:?}: GM {} vs f64 {gm}", o.gm);
            }
            None => assert!(o.gm.is_infinite(), "{what} {i} {g:?}: {o:?}"),
            _ => {}
        }
    }
    eprintln!(
        "{what}: worst PM error {worst_pm:.2e} deg, worst GM error {worst_gm:.2e}, {grazing} grazing pairs missed"
    );
    // Measured: 2 of the 4 000.
    assert!(grazing <= 4, "{what}: {grazing}");
}

#[test]
fn batch_phase_and_gain_margins_match_f64() {
    let set = stable();
    let sc = paper_scenario();
    let batch = MarginBatch::new(std::slice::from_ref(&sc))
        .unwrap()
        .with_classical(true);
    let [kp, kd, ki] = soa(&set.gains);
    let mut out = vec![MarginOut::zeroed(); kp.len()];
    batch.evaluate(&kp, &kd, &ki, &mut out).unwrap();
    check_classical("cpu", &out);
    // The classical margins leave Ms and the stability verdict as they are.
    let plain = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    let mut base = vec![MarginOut::zeroed(); kp.len()];
    plain.evaluate(&kp, &kd, &ki, &mut base).unwrap();
    for (o, b) in out.iter().zip(&base) {
        assert_eq!((o.ms, o.stable), (b.ms, b.stable));
        assert!(b.pm_deg.is_infinite() && b.gm.is_infinite());
    }
    // A subset evaluates exactly those individuals.
    let idx: Vec<u32> = (0..kp.len() as u32).step_by(7).collect();
    let mut sub = vec![MarginOut::zeroed(); kp.len()];
    batch
        .evaluate_subset(&kp, &kd, &ki, &idx, &mut sub)
        .unwrap();
    for &i in &idx {
        assert_eq!(sub[i as usize], out[i as usize]);
    }
}

#[test]
fn shader_phase_and_gain_margins_match_f64_and_the_cpu_twin() {
    let Some(ctx) = gpu() else { return };
    let set = stable();
    let sc = paper_scenario();
    let batch = MarginBatch::new(std::slice::from_ref(&sc))
        .unwrap()
        .with_classical(true);
    let [kp, kd, ki] = soa(&set.gains);
    let g_out = shader_margins(ctx, &batch, [&kp, &kd, &ki]);
    check_classical("shader", &g_out);
    let mut c_out = vec![MarginOut::zeroed(); kp.len()];
    batch.evaluate(&kp, &kd, &ki, &mut c_out).unwrap();
    for (g, c) in g_out.iter().zip(&c_out) {
        assert_eq!(g.stable, c.stable);
        assert!(
            (g.pm_deg - c.pm_deg).abs() < 1e-3 || g.pm_deg == c.pm_deg,
            "{g:?} {c:?}"
        );
        assert!(
            rel(g.gm as f64, c.gm as f64) < 1e-5 || g.gm == c.gm,
            "{g:?} {c:?}"
        );
    }
}

/// The batch a constrained ranking uses computes only the figures its limits read, refined only
/// for stable individuals: the same verdicts, the same figures of every stable individual as the
/// full batch (so the same feasible set), the scan's lower bound of Ms for unstable ones; and
/// its shader twin agrees with it.
#[test]
fn ranking_batch_refines_only_what_the_limits_read() {
    let sc = paper_scenario();
    // The whole box (mostly unstable) and stable gains.
    let mut gains = box_gains(3_000, 77);
    gains.extend(stable().gains.iter().take(1_000));
    let [kp, kd, ki] = soa(&gains);
    let full = MarginBatch::new(std::slice::from_ref(&sc))
        .unwrap()
        .with_classical(true);
    let mut f_out = vec![MarginOut::zeroed(); kp.len()];
    full.evaluate(&kp, &kd, &ki, &mut f_out).unwrap();
    let limits = Constraints {
        ms_max: Some(1.4),
        pm_min: Some(60.0),
        gm_min: Some(2.0),
    };
    let mut feasible = 0;
    for (ms, pm, gm) in [
        (true, false, false),
        (false, true, false),
        (false, false, true),
        (true, true, true),
    ] {
        let needs = Needs { ms, pm, gm };
        let rank = full.clone().for_ranking(needs);
        let mut r_out = vec![MarginOut::zeroed(); kp.len()];
        rank.evaluate(&kp, &kd, &ki, &mut r_out).unwrap();
        let c = Constraints {
            ms_max: limits.ms_max.filter(|_| ms),
            pm_min: limits.pm_min.filter(|_| pm),
            gm_min: limits.gm_min.filter(|_| gm),
        };
        for (i, (r, f)) in r_out.iter().zip(&f_out).enumerate() {
            let what = format!("{needs:?} {i} {:?}: {r:?} vs {f:?}", gains[i]);
            assert_eq!((r.stable, r.half_turns), (f.stable, f.half_turns), "{what}");
            assert!(ms || r.ms.is_nan(), "{what}");
            assert!(pm || r.pm_deg.is_infinite(), "{what}");
            assert!(gm || r.gm.is_infinite(), "{what}");
            if f.stable == 1 {
                assert!(!ms || r.ms == f.ms, "{what}");
                assert!(!pm || r.pm_deg == f.pm_deg, "{what}");
                assert!(!gm || r.gm == f.gm, "{what}");
            } else if ms {
                assert!(r.ms <= f.ms, "{what}");
            }
            let v = (constrained::violation(&c, r), constrained::violation(&c, f));
            assert_eq!(v.0 == 0.0, v.1 == 0.0, "{what}");
            feasible += usize::from(v.0 == 0.0);
        }
        // The shader built from the ranking batch computes the same.
        if let Some(ctx) = gpu() {
            let g_out = shader_margins(ctx, &rank, [&kp, &kd, &ki]);
            for (g, r) in g_out.iter().zip(&r_out) {
                assert_eq!((g.stable, g.half_turns), (r.stable, r.half_turns));
                assert!(
                    (g.ms.is_nan() && r.ms.is_nan())
                        || r.ms >= 1e3
                        || rel(g.ms as f64, r.ms as f64) < 1e-4,
                    "{needs:?} {g:?} vs {r:?}"
                );
                assert!(
                    g.pm_deg == r.pm_deg || (g.pm_deg - r.pm_deg).abs() < 1e-3,
                    "{needs:?} {g:?} vs {r:?}"
                );
                assert!(
                    g.gm == r.gm || rel(g.gm as f64, r.gm as f64) < 1e-5,
                    "{needs:?} {g:?} vs {r:?}"
                );
            }
        }
    }
    // Both kinds occur under every limit.
    assert!(
        feasible > 100 && feasible < 4 * kp.len() - 100,
        "{feasible}"
    );
}

#[test]
fn feasibility_first_keys_order_feasible_by_cost_then_infeasible_by_violation() {
    let mut rng = Pcg64::seed_from_u64(3);
    let mut rows: Vec<(f32, f32)> = (0..2_000)
        .map(|i| {
            let j = rng.random_range(0.0f32..1e4);
            let v = if i % 3 == 0 {
                rng.random_range(1e-6f32..50.0)
            } else {
                0.0
            };
            (j, v)
        })
        .collect();
    rows.push((f32::INFINITY, 0.0));
    rows.push((f32::NAN, 0.0));
    rows.push((3.0, constrained::MAX_VIOLATION));
    let k = |r: &(f32, f32)| constrained::key(Ranking::FeasibleFirst, r.0, r.1);
    for a in &rows {
        assert!(k(a).is_finite(), "{a:?}");
        for b in &rows {
            let (ka, kb) = (k(a), k(b));
            match (a.1 == 0.0, b.1 == 0.0) {
                (true, false) => assert!(ka < kb, "{a:?} {b:?}"),
                (true, true) if a.0 < b.0 && b.0 < constrained::FEASIBLE_CAP => {
                    assert!(ka < kb)
                }
                (false, false) if a.1 < b.1 => assert!(ka <= kb, "{a:?} {b:?}"),
                _ => {}
            }
        }
    }
    // An unstable loop's divergence term orders by cost, within [0, 1].
    let d = constrained::divergence;
    assert!(d(0.0) == 0.0 && d(10.0) < d(1e6) && d(1e6) < d(1e30) && d(1e30) <= 1.0);
    assert!(d(f32::INFINITY) == 1.0 && d(f32::NAN) == 1.0 && d(-1.0) == 1.0);
    // The paper GA's penalty is finite and grows with the violation.
    let p = |j: f32, v: f32| constrained::key(Ranking::Penalty, j, v);
    assert_eq!(p(12.5, 0.0), 12.5);
    assert_eq!(p(12.5, 0.01), 12.5 + 10.0);
    assert!(p(12.5, 1.0) > p(12.5, 0.5) && p(12.5, 1.0).is_finite());
    // An unstable loop's violation is 1 whatever its figures (a grid Ms under the limit, far
    // above it, or none); a stable one's is the relative excess.
    let c = Constraints {
        ms_max: Some(1.4),
        pm_min: Some(60.0),
        gm_min: None,
    };
    let out = |ms: f32, stable: u32, pm_deg: f32| MarginOut {
        ms,
        stable,
        pm_deg,
        ..MarginOut::NON_FINITE
    };
    for (ms, pm) in [(1.08, 70.0), (40.0, -30.0), (f32::NAN, f32::INFINITY)] {
        assert_eq!(
            constrained::violation(&c, &out(ms, 0, pm)),
            1.0,
            "{ms} {pm}"
        );
    }
    let v = constrained::violation(&c, &out(1.54, 1, 45.0));
    assert!((v - (0.1 + 0.25)).abs() < 1e-6, "{v}");
    assert_eq!(constrained::violation(&c, &out(1.3, 1, 65.0)), 0.0);
}

/// The best f64 cost over the paper's box of the gains that are stable and meet `feasible` (an
/// f64 test of the margins), by a dense search: a 41^3 grid of the whole box (J on the CPU
/// kernel, margins on the f32 batch, only to find where the feasible region lies), a 31^3 grid
/// of the box around the 64 lowest-J grid points the batch deems feasible within a 2 % slack,
/// the 16 best f64-feasible points of both grids (J and margins in f64) refined by pattern
/// search in f64 with infeasible points rejected.
fn constrained_search(c: &Constraints, feasible: &(dyn Fn(Gains) -> bool + Sync)) -> (Gains, f64) {
    let sc = paper_scenario();
    let problem = Problem::single(sc.clone());
    let mut ev = CpuEvaluator::new(&problem);
    let batch = MarginBatch::new(std::slice::from_ref(&sc))
        .unwrap()
        .with_classical(true);
    let slack = Constraints {
        ms_max: c.ms_max.map(|v| v * 1.02),
        pm_min: c.pm_min.map(|v| v * 0.98),
        gm_min: c.gm_min.map(|v| v / 1.02),
    };
    let grid = |lo: [f64; 3], hi: [f64; 3], n: usize| -> Vec<Gains> {
        let at = |j: usize, i: usize| lo[j] + (hi[j] - lo[j]) * i as f64 / (n - 1) as f64;
        let mut v = Vec::with_capacity(n * n * n);
        for a in 0..n {
            for b in 0..n {
                for d in 0..n {
                    v.push(Gains::new(at(0, a), at(1, b), at(2, d)));
                }
            }
        }
        v
    };
    let screen = |ev: &mut CpuEvaluator, pts: &[Gains]| -> Vec<(Gains, f32)> {
        let pop = Population::from_gains(pts);
        let mut j = vec![0.0f32; pts.len()];
        ev.evaluate(&pop, &mut j).unwrap();
        let mut m = vec![MarginOut::zeroed(); pts.len()];
        batch.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut m).unwrap();
        let mut v: Vec<(Gains, f32)> = pts
            .iter()
            .zip(j.iter().zip(&m))
            .filter(|(_, (j, m))| j.is_finite() && constrained::violation(&slack, m) == 0.0)
            .map(|(g, (j, _))| (*g, *j))
            .collect();
        v.sort_by(|a, b| a.1.total_cmp(&b.1));
        v
    };
    let b = Bounds::PAPER;
    let coarse = screen(
        &mut ev,
        &grid([b.kp[0], b.kd[0], b.ki[0]], [b.kp[1], b.kd[1], b.ki[1]], 41),
    );
    assert!(!coarse.is_empty());
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for (g, _) in coarse.iter().take(64) {
        for (j, x) in g.as_array().into_iter().enumerate() {
            lo[j] = lo[j].min(x);
            hi[j] = hi[j].max(x);
        }
    }
    let step = [0.5, 0.025, 0.025];
    for j in 0..3 {
        let r = b.range(j);
        lo[j] = (lo[j] - step[j]).max(r[0]);
        hi[j] = (hi[j] + step[j]).min(r[1]);
    }
    let fine = screen(&mut ev, &grid(lo, hi, 31));
    let mut starts: Vec<(Gains, f64)> = coarse
        .iter()
        .take(64)
        .chain(fine.iter().take(256))
        .map(|(g, _)| *g)
        .collect::<Vec<_>>()
        .par_iter()
        .filter(|&&g| feasible(g))
        .map(|&g| (g, sim64::cost(&sc, g)))
        .collect();
    starts.sort_by(|a, b| a.1.total_cmp(&b.1));
    assert!(!starts.is_empty(), "no feasible grid point");
    starts
        .par_iter()
        .take(16)
        .map(|&(g0, _)| {
            let mut cost = |xs: &[[f64; 3]]| -> Vec<f64> {
                xs.par_iter()
                    .map(|x| {
                        let g = Gains::new(x[0], x[1], x[2]);
                        if feasible(g) {
                            sim64::cost(&sc, g)
                        } else {
                            f64::INFINITY
                        }
                    })
                    .collect()
            };
            let opt = RefineOptions {
                initial_step: 2e-3,
                min_step: 1e-7,
                max_evaluations: 1_500,
            };
            let r = pattern_search(&mut cost, g0.as_array(), &b, &opt);
            (r.gains, r.cost)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap()
}

/// `tune` through the binary with `args`, on the CPU kernel: the JSON report.
fn tune_json(args: &[&str]) -> Value {
    let mut all = vec!["tune", "--device", "cpu", "--json", "-q"];
    all.extend_from_slice(args);
    let (code, out, err) = run_cli(&all);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

fn best_gains(v: &Value) -> Gains {
    let b = &v["best"];
    Gains::new(
        b["kp"].as_f64().unwrap(),
        b["kd"].as_f64().unwrap(),
        b["ki"].as_f64().unwrap(),
    )
}

/// How much worse than the dense search the GA's winner may be: the GA at 4096 x 200 (seed 1)
/// stops within this share of the constrained optimum (measured: 0.001 % above it under
/// Ms <= 1.4, 0.04 % below it under PM >= 60; 0.3 % above under Ms <= 1.4 while unstable
/// individuals all had the same violation, which `constrained::divergence` now breaks).
const SEARCH_TOL: f64 = 0.001;

#[test]
fn tune_under_an_ms_limit_is_feasible_in_f64_and_as_good_as_a_dense_search() {
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let v = tune_json(&["--ms-max", "1.4", "--generations", "200"]);
    let g = best_gains(&v);
    let ms = a.peak_sensitivity(g).0;
    assert!(ms <= 1.4 && robust::is_stable(&sc, g), "{g:?}: Ms {ms}");
    let c = &v["constrained"];
    assert_eq!(c["feasible"], true);
    assert!(rel(c["margins"]["ms"].as_f64().unwrap(), ms) < 1e-9);
    assert!(rel(v["margins"]["ms"].as_f64().unwrap(), ms) < 1e-9);
    let j = sim64::cost(&sc, g);
    let lim = Constraints {
        ms_max: Some(1.4),
        ..Constraints::default()
    };
    let (gs, js) = constrained_search(&lim, &|g| {
        robust::is_stable(&sc, g) && a.peak_sensitivity(g).0 <= 1.4
    });
    eprintln!("Ms <= 1.4: GA J {j} at {g:?}; dense search J {js} at {gs:?}");
    assert!(j <= js * (1.0 + SEARCH_TOL), "GA {j} vs search {js}");
    // The limit binds: the unconstrained optimum has Ms above it.
    let free = tune_json(&["--generations", "200"]);
    let jf = free["best"]["j"].as_f64().unwrap();
    assert!(free["margins"]["ms"].as_f64().unwrap() > 1.4 && jf < j);
    assert!(free.get("constrained").is_none());
}

/// A constrained run's history is of costs, not of the ranking's keys (about 1e30 for an
/// infeasible individual, or J plus a penalty): per generation the feasible individuals' count,
/// best and mean J, on both GAs. Under feasibility first, the best so far is also the engine's
/// best key, found independently from the keys (the least feasible J ever seen), and it is
/// among the re-scored candidates.
#[test]
fn constrained_history_holds_the_feasible_costs_and_their_count() {
    let tmp = tempfile::tempdir().unwrap();
    for (ga, pop) in [("modern", 512usize), ("paper", 64)] {
        let dir = tmp.path().join(ga);
        let d = dir.display().to_string();
        let p = pop.to_string();
        let run = [
            "--ms-max",
            "1.4",
            "--ga",
            ga,
            "--pop",
            &p,
            "--generations",
            "40",
        ];
        let v = tune_json(&[&run[..], &["--out", &d]].concat());
        let nums = |x: &Value| -> Vec<f64> {
            let a = x.as_array().unwrap();
            a.iter()
                .map(|e| e.as_f64().unwrap_or(f64::INFINITY))
                .collect()
        };
        let h = &v["history"];
        let (best, so_far) = (nums(&h["best"]), nums(&h["best_so_far"]));
        let mean = nums(&h["mean"]);
        let counts = nums(&v["constrained"]["feasible_per_generation"]);
        assert_eq!(best.len(), 40);
        assert_eq!(counts.len(), 40);
        let mut low = f64::INFINITY;
        for (g, ((&b, &s), &n)) in best.iter().zip(&so_far).zip(&counts).enumerate() {
            assert!(n <= pop as f64, "{ga} {g}: {n}");
            // A cost where some individual is feasible, none where none is.
            assert_eq!(b.is_finite(), n > 0.0, "{ga} {g}: best {b}, {n} feasible");
            assert!(!b.is_finite() || (0.0..1e3).contains(&b), "{ga} {g}: {b}");
            assert!(!b.is_finite() || (b..1e3).contains(&mean[g]), "{ga} {g}");
            low = low.min(b);
            assert_eq!(s, low, "{ga} {g}");
        }
        assert!(counts[39] > pop as f64 / 4.0, "{ga}: {counts:?}");
        // The summary states the last generation's count, the same run without --json.
        let (code, text, err) = run_cli(&[&["tune", "--device", "cpu", "-q"], &run[..]].concat());
        assert_eq!(code, 0, "{err}");
        let line = format!("feasible: {} of {pop} in the last generation", counts[39]);
        assert!(text.contains(&line), "{line} in {text}");
        // The re-scored candidates hold their f32 cost beside the key they were ranked by: a
        // feasible one's key is its cost (both GAs), an infeasible one's above it.
        let cands = v["rescored"].as_array().unwrap();
        let j32: Vec<f64> = cands.iter().map(|r| r["j_f32"].as_f64().unwrap()).collect();
        for (r, &j) in cands.iter().zip(&j32) {
            let key = r["key"].as_f64().unwrap();
            assert!(j < 1e3 && key >= j, "{ga}: {r}");
            if ga == "modern" {
                assert!(key == j || key >= 1e30, "{ga}: {r}");
            }
        }
        if ga == "modern" {
            let ever = so_far[39];
            assert!(j32.contains(&ever), "{ever} among {j32:?}");
        }
        let rescored_csv = std::fs::read_to_string(dir.join("rescored.csv")).unwrap();
        assert!(
            rescored_csv.starts_with("kp,kd,ki,j_f32,j,key,feasible\n"),
            "{rescored_csv}"
        );
        assert_eq!(rescored_csv.lines().count(), cands.len() + 1);
        let csv = std::fs::read_to_string(dir.join("history.csv")).unwrap();
        assert!(
            csv.starts_with("generation,best,mean,best_so_far,non_finite,feasible\n"),
            "{csv}"
        );
        assert_eq!(csv.lines().count(), 41);
        // The final population in costs, with the keys it was ranked by and the verdicts: as
        // many feasible as the last generation counted, each keyed by its J under feasibility
        // first and under the penalty alike, the others above it (above every feasible key under
        // feasibility first).
        let pop_csv = std::fs::read_to_string(dir.join("population.csv")).unwrap();
        let mut lines = pop_csv.lines();
        assert_eq!(lines.next(), Some("kp,kd,ki,j_f32,key,feasible"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), pop);
        let ok = rows.iter().filter(|r| r[5] == 1.0).count();
        assert_eq!(ok as f64, counts[39], "{ga}");
        for r in &rows {
            if r[5] == 1.0 {
                assert_eq!(r[4], r[3], "{ga} {r:?}");
            } else if ga == "modern" {
                assert!(r[4] >= 1e30, "{ga} {r:?}");
            } else {
                assert!(r[4] >= r[3], "{ga} {r:?}");
            }
        }
    }
}

#[test]
fn tune_under_a_phase_margin_limit_is_feasible_in_f64_and_as_good_as_a_dense_search() {
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let pm_ok = |g: Gains| {
        let m = a.margins(g);
        m.stable && m.gain_crossovers.iter().all(|c| c.phase_margin_deg >= 60.0)
    };
    let v = tune_json(&["--pm-min", "60", "--generations", "200"]);
    let g = best_gains(&v);
    assert!(pm_ok(g), "{g:?}: {:?}", a.margins(g).gain_crossovers);
    assert_eq!(v["constrained"]["feasible"], true);
    let j = sim64::cost(&sc, g);
    let lim = Constraints {
        pm_min: Some(60.0),
        ..Constraints::default()
    };
    let (gs, js) = constrained_search(&lim, &pm_ok);
    eprintln!("PM >= 60: GA J {j} at {g:?}; dense search J {js} at {gs:?}");
    assert!(j <= js * (1.0 + SEARCH_TOL), "GA {j} vs search {js}");
}

/// The tuning plants of `robust --plants N --eval-plants E` with its default uncertainty and
/// seeds.
fn tuning_ensemble(plants: usize, eval_plants: usize) -> Vec<ibl_gpu::sim::scenario::Scenario> {
    let study = ibl_gpu::setup::robust_study(
        &ibl_gpu::io::config::Settings::default(),
        ibl_gpu::experiments::robust::EnsembleSpec {
            uncertainty: ibl_gpu::plant::uncertainty::Uncertainty::parse(
                "K=10%,T1=20%,T2=20%,L=0.05",
            )
            .unwrap(),
            sampling: ibl_gpu::plant::ensemble::Sampling::Lhs,
            plants,
            eval_plants: Some(eval_plants),
            seed: 1,
            eval_seed: 2,
            models: None,
        },
        ibl_gpu::experiments::statistics::Robust::new(
            ibl_gpu::experiments::statistics::Statistic::Cvar,
            0.9,
        )
        .unwrap(),
    )
    .unwrap();
    study.tuning.scenarios
}

#[test]
fn a_robust_run_constrains_the_worst_plant_in_f64() {
    let (code, out, err) = run_cli(&[
        "robust",
        "--device",
        "cpu",
        "--json",
        "-q",
        "--plants",
        "8",
        "--eval-plants",
        "4",
        "--pop",
        "512",
        "--generations",
        "30",
        "--ms-max",
        "1.4",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    let r = &v["robust"];
    let g: Gains = serde_json::from_value(r["gains"].clone()).unwrap();
    assert_eq!(r["constrained"]["feasible"], true, "{}", r["constrained"]);
    assert_eq!(r["margins"]["plants"], 8);
    // The worst plant's Ms, recomputed here over the same tuning ensemble.
    let worst = tuning_ensemble(8, 4)
        .par_iter()
        .map(|sc| {
            assert!(robust::is_stable(sc, g));
            Analysis::sampled(sc, None).unwrap().peak_sensitivity(g).0
        })
        .reduce(|| 0.0, f64::max);
    assert!(worst <= 1.4, "worst-plant Ms {worst}");
    assert!(rel(r["margins"]["ms"].as_f64().unwrap(), worst) < 1e-9);
    // The nominal winner is constrained on the nominal plant.
    assert_eq!(v["nominal"]["constrained"]["feasible"], true);
    assert!(v["nominal"]["margins"]["ms"].as_f64().unwrap() <= 1.4);
}

#[test]
fn constrained_evaluator_on_the_gpu_runs_the_shader_and_agrees_with_the_cpu() {
    let Some(ctx) = gpu() else { return };
    let sc = paper_scenario();
    let problem = Problem::single(sc);
    let c = Constraints {
        ms_max: Some(1.4),
        pm_min: Some(50.0),
        gm_min: None,
    };
    let gains = box_gains(3_000, 77)
        .into_iter()
        .map(|g| Gains::new(g.kp * 0.1, g.kd, g.ki * 0.2))
        .collect::<Vec<_>>();
    let pop = Population::from_gains(&gains);
    let mut gpu_ev = GpuEvaluator::new(ctx, &problem).unwrap();
    let mut cpu_ev = CpuEvaluator::new(&problem);
    let mut g =
        ConstrainedEvaluator::new(&mut gpu_ev, &problem, c, Ranking::FeasibleFirst).unwrap();
    assert_eq!(g.margin_device(), "gpu");
    let mut kg = vec![0.0f32; gains.len()];
    g.evaluate(&pop, &mut kg).unwrap();
    let mg = g.margins().to_vec();
    let mut cc =
        ConstrainedEvaluator::new(&mut cpu_ev, &problem, c, Ranking::FeasibleFirst).unwrap();
    assert_eq!(cc.margin_device(), "cpu f32 batch");
    let mut kc = vec![0.0f32; gains.len()];
    cc.evaluate(&pop, &mut kc).unwrap();
    let mc = cc.margins().to_vec();
    let (mut feasible, mut differ) = (0, 0);
    for i in 0..gains.len() {
        let (fg, fc) = (
            kg[i] < constrained::FEASIBLE_CAP,
            kc[i] < constrained::FEASIBLE_CAP,
        );
        feasible += usize::from(fc);
        if fg != fc {
            // Only on the boundary, within the shader's rounding.
            differ += 1;
            assert!(
                (mc[i].ms - 1.4).abs() < 1e-4 || (mc[i].pm_deg - 50.0).abs() < 1e-3,
                "{:?} vs {:?}",
                mg[i],
                mc[i]
            );
        }
    }
    assert!(feasible > 100 && feasible < gains.len(), "{feasible}");
    assert!(differ <= 2, "{differ}");
}

#[test]
fn landscape_draws_the_ms_layer_from_the_batch() {
    let problem = Problem::single(paper_scenario());
    let land = landscape::run_with_level(
        &problem,
        12,
        &Bounds::PAPER,
        1.6,
        &mut Device::cpu(),
        &mut (),
    )
    .unwrap();
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    for (s, layer) in land.slices.iter().zip(&land.ms_layer.slices) {
        assert_eq!(layer.genes, [s.a, s.b]);
        let feasible = s.feasible(1.6);
        let n = s.values.len() as f64;
        let share = feasible.iter().filter(|&&f| f).count() as f64 / n;
        assert_eq!(share, layer.feasible_fraction);
        assert!(layer.feasible_fraction <= layer.stable_fraction);
        let mut i = 0;
        for (iy, &y) in s.ys.iter().enumerate() {
            for (ix, &x) in s.xs.iter().enumerate() {
                let mut g = land.minimum_gains().as_array();
                g[s.a] = x;
                g[s.b] = y;
                let g = Gains::new(g[0] as f32 as f64, g[1] as f32 as f64, g[2] as f32 as f64);
                let k = iy * s.xs.len() + ix;
                assert_eq!(s.stable[k], robust::is_stable(&sc, g), "{g:?}");
                if s.stable[k] && s.ms[k] < 20.0 {
                    // The batch's stated accuracy (tests/suite/margins.rs).
                    let ms = a.peak_sensitivity(g).0;
                    assert!(
                        rel(s.ms[k], ms) < 1e-4 + 3e-5 * ms,
                        "{g:?}: {} vs {ms}",
                        s.ms[k]
                    );
                    i += 1;
                }
            }
        }
        assert!(i > 0);
    }
    let v = serde_json::to_value(&land).unwrap();
    assert_eq!(v["ms_layer"]["ms_level"], 1.6);
}

#[test]
fn every_report_carries_the_winners_margins() {
    let sc = paper_scenario();
    let paper = Analysis::sampled(&sc, None).unwrap().margins(Gains::PAPER);
    let keys = [
        "gain_margin",
        "gain_margin_db",
        "phase_margin_deg",
        "delay_margin_s",
        "ms",
        "mt",
        "stable",
        "notes",
    ];
    let has = |m: &Value, what: &str| {
        for k in keys {
            assert!(m.get(k).is_some(), "{what}: no {k} in {m}");
        }
    };
    let json = |args: &[&str]| -> Value {
        let (code, out, err) = run_cli(args);
        assert_eq!(code, 0, "{args:?}: {err}");
        serde_json::from_str(&out).unwrap()
    };
    let v = json(&["simulate", "--json"]);
    has(&v["margins"], "simulate");
    assert!(rel(v["margins"]["ms"].as_f64().unwrap(), paper.ms) < 1e-12);
    assert!(
        rel(
            v["margins"]["phase_margin_deg"].as_f64().unwrap(),
            paper.phase_margin_deg.unwrap()
        ) < 1e-12
    );
    let v = tune_json(&["--pop", "256", "--generations", "10"]);
    has(&v["margins"], "tune");
    let v = json(&["track", "--json"]);
    has(&v["margins"], "track");
    let v = json(&[
        "robust",
        "--device",
        "cpu",
        "--json",
        "-q",
        "--plants",
        "4",
        "--pop",
        "32",
        "--generations",
        "4",
    ]);
    for k in ["robust", "nominal"] {
        has(&v[k]["margins"], k);
    }
    assert_eq!(v["robust"]["margins"]["plants"], 4);
    let v = json(&[
        "damper",
        "--device",
        "cpu",
        "--json",
        "-q",
        "--experiment",
        "step",
        "--pop",
        "64",
        "--generations",
        "5",
    ]);
    let step = &v["experiments"]["step"];
    for arm in ["ideal", "mr_damper"] {
        let m = &step[arm]["margins_ideal_actuator_loop"];
        has(m, arm);
        let g: Gains = serde_json::from_value(step[arm]["gains"].clone()).unwrap();
        let want = Analysis::sampled(&sc, None).unwrap().margins(g);
        assert!(rel(m["ms"].as_f64().unwrap(), want.ms) < 1e-9, "{arm}");
    }
    // The damper arm's notes say the damper is in the loop.
    let notes = step["mr_damper"]["margins_ideal_actuator_loop"]["notes"].to_string();
    assert!(notes.contains("MR damper"), "{notes}");
}

#[test]
fn bad_limits_are_one_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(&cfg, "[constraints]\nms_max = 0.9\n").unwrap();
    let unknown = dir.path().join("u.toml");
    std::fs::write(&unknown, "[constraints]\nms = 1.4\n").unwrap();
    let cases: Vec<Vec<&str>> = vec![
        vec!["tune", "--ms-max", "1"],
        vec!["tune", "--ms-max", "0.5"],
        vec!["tune", "--ms-max", "0"],
        vec!["tune", "--ms-max", "-1.4"],
        vec!["tune", "--ms-max", "nan"],
        vec!["tune", "--ms-max", "inf"],
        vec!["tune", "--pm-min", "0"],
        vec!["tune", "--pm-min", "-30"],
        vec!["tune", "--pm-min", "180"],
        vec!["tune", "--gm-min", "1"],
        vec!["tune", "--gm-min", "0"],
        vec!["tune", "--gm-min", "-2"],
        vec!["robust", "--ms-max", "1"],
        vec!["robust", "--pm-min", "nan"],
        vec!["landscape", "--ms-max", "0.8"],
        vec!["tune", "--config", cfg.to_str().unwrap()],
        vec!["tune", "--config", unknown.to_str().unwrap()],
    ];
    for args in cases {
        let (code, out, err) = run_cli(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(out.is_empty(), "{args:?}: {out}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.starts_with("ibl-gpu: "), "{args:?}: {err}");
    }
    // A config file's limits apply, and a flag wins over them.
    let ok = dir.path().join("ok.toml");
    std::fs::write(&ok, "[constraints]\nms_max = 1.3\n").unwrap();
    let v = tune_json(&[
        "--config",
        ok.to_str().unwrap(),
        "--pop",
        "512",
        "--generations",
        "20",
    ]);
    assert_eq!(v["constrained"]["constraints"]["ms_max"], 1.3);
    let v = tune_json(&[
        "--config",
        ok.to_str().unwrap(),
        "--ms-max",
        "1.5",
        "--pop",
        "512",
        "--generations",
        "20",
    ]);
    assert_eq!(v["constrained"]["constraints"]["ms_max"], 1.5);
}

/// What a constrained run's observer (the progress bar) sees is the history's costs, not the
/// ranking's keys: the same best, mean and best so far per generation, none of them a key of an
/// infeasible individual (about 1e30 for the modern GA, J plus a penalty for the paper GA).
#[test]
fn a_constrained_runs_observer_sees_the_feasible_costs_of_its_history() {
    use ibl_gpu::experiments::tune;
    use ibl_gpu::ga::{GaConfig, GaKind, GenerationStats};
    let problem = Problem::single(paper_scenario());
    let lim = Constraints {
        ms_max: Some(1.4),
        ..Constraints::default()
    };
    for (kind, pop) in [(GaKind::Modern, 256), (GaKind::Paper, 32)] {
        let ga = GaConfig {
            kind,
            pop,
            generations: 25,
            ..GaConfig::default()
        };
        let mut seen: Vec<GenerationStats> = Vec::new();
        let mut cpu = CpuEvaluator::new(&problem);
        let (rep, _) = tune::tune_constrained(
            &problem,
            &mut cpu,
            &ga,
            &Bounds::PAPER,
            &lim,
            &mut |s: &GenerationStats| seen.push(*s),
        )
        .unwrap();
        let h = &rep.history;
        assert_eq!(seen.len(), h.best.len(), "{kind:?}");
        let same = |a: f64, b: f64| a == b || (a.is_nan() && b.is_nan());
        for (g, s) in seen.iter().enumerate() {
            assert!(same(s.best, h.best[g]), "{kind:?} {g}: {s:?}");
            assert!(same(s.mean, h.mean[g]), "{kind:?} {g}: {s:?}");
            assert_eq!(s.best_so_far, h.best_so_far[g], "{kind:?} {g}");
            assert!(
                s.best_so_far == f64::INFINITY || s.best_so_far < 1e3,
                "{s:?}"
            );
        }
        let counts = &rep.constrained.as_ref().unwrap().feasible_per_generation;
        assert!(
            counts[24] > 0 && seen[24].best_so_far < 1e3,
            "{kind:?}: {counts:?}"
        );
    }
}

/// The verdict a search checks every candidate by, from only the figures the limits read, is
/// the full check's, messages included: on one plant for each kind of limit and all three,
/// and over an ensemble, whose violations are named by plant.
#[test]
fn the_lean_verdict_is_the_full_checks() {
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let limits = [
        Constraints {
            ms_max: Some(1.4),
            ..Default::default()
        },
        Constraints {
            pm_min: Some(60.0),
            ..Default::default()
        },
        Constraints {
            gm_min: Some(2.5),
            ..Default::default()
        },
        Constraints {
            ms_max: Some(1.6),
            pm_min: Some(45.0),
            gm_min: Some(2.0),
        },
    ];
    // Mostly small gains, where the paper's loop is stable and the limits decide (the J
    // optimum under Ms <= 1.4 is near kp 0.5, kd 0.52, ki 0.07).
    let mut gains = box_gains(150, 77);
    for (seed, kp, ki) in [(78, 20.0, 5.0), (79, 8.0, 2.0)] {
        let scaled = box_gains(300, seed).into_iter();
        gains.extend(scaled.map(|g| Gains::new(g.kp / kp, g.kd, g.ki / ki)));
    }
    for c in &limits {
        let (mut met, mut missed) = (0, 0);
        for &g in &gains {
            let full = c.check(&a.margins(g));
            assert_eq!(a.verdict(c, g), full, "{c:?} at {g:?}");
            if full.feasible {
                met += 1;
            } else {
                missed += 1;
            }
        }
        assert!(met > 20 && missed > 20, "{c:?}: {met} met, {missed} missed");
    }
    let ensemble = ibl_gpu::freq::summary::Analyses::new(&tuning_ensemble(3, 1)).unwrap();
    let mut named = 0;
    for &g in &gains[..200] {
        for c in &limits {
            let (full, _) = ensemble.check(c, g);
            let lean = ensemble.verdict(c, g);
            assert_eq!(lean, full, "{c:?} at {g:?}");
            named += usize::from(lean.violations.iter().any(|v| v.starts_with("plant 2: ")));
        }
    }
    assert!(named > 0, "no violation was named by its plant");
}
