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
use ibl_gpu::freq::Analysis;
use ibl_gpu::freq::batch::{MarginBatch, MarginOut};
use ibl_gpu::freq::gpu::GpuMargins;
use ibl_gpu::sim::stability as robust;

use super::util::{gpu, paper_scenario, rel};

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

fn soa(gains: &[Gains]) -> [Vec<f32>; 3] {
    [
        gains.iter().map(|g| g.kp as f32).collect(),
        gains.iter().map(|g| g.kd as f32).collect(),
        gains.iter().map(|g| g.ki as f32).collect(),
    ]
}

/// Stated accuracy of the batch's classical margins against the f64 analysis (measured on these
/// 4 000 gains: see the assertion messages): PM within 0.01 deg, GM within 1e-4 relative.
const PM_TOL_DEG: f64 = 0.01;
const GM_TOL: f64 = 1e-4;

fn check_classical(what: &str, out: &[MarginOut]) {
    let set = stable();
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let (mut worst_pm, mut worst_gm) = (0.0f64, 0.0f64);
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
                assert!(e < PM_TOL_DEG, "{what} {i} {g:?}: PM {} vs f64 {pm}", o.pm_deg);
            }
            None => assert!(o.pm_deg.is_infinite(), "{what} {i} {g:?}: {o:?}"),
            _ => {}
        }
        match set.gm[i] {
            Some(gm) => {
                let e = rel(o.gm as f64, gm);
                worst_gm = worst_gm.max(e);
                assert!(e < GM_TOL, "{what} {i} {g:?}: GM {} vs f64 {gm}", o.gm);
            }
            None => assert!(o.gm.is_infinite(), "{what} {i} {g:?}: {o:?}"),
        }
    }
    eprintln!("{what}: worst PM error {worst_pm:.2e} deg, worst GM error {worst_gm:.2e}");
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
    batch.evaluate_subset(&kp, &kd, &ki, &idx, &mut sub).unwrap();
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
    let mut g_out = vec![MarginOut::zeroed(); kp.len()];
    GpuMargins::new(ctx, &batch)
        .unwrap()
        .evaluate(&kp, &kd, &ki, &mut g_out)
        .unwrap();
    check_classical("shader", &g_out);
    let mut c_out = vec![MarginOut::zeroed(); kp.len()];
    batch.evaluate(&kp, &kd, &ki, &mut c_out).unwrap();
    for (g, c) in g_out.iter().zip(&c_out) {
        assert_eq!(g.stable, c.stable);
        assert!((g.pm_deg - c.pm_deg).abs() < 1e-3 || g.pm_deg == c.pm_deg, "{g:?} {c:?}");
        assert!(rel(g.gm as f64, c.gm as f64) < 1e-5 || g.gm == c.gm, "{g:?} {c:?}");
    }
}

#[test]
fn debug_pm_case() {
    let sc = paper_scenario();
    let a = Analysis::sampled(&sc, None).unwrap();
    let g = Gains::new(0.1232241541147232, 0.9633300304412842, 0.44506552815437317);
    let m = a.margins(g);
    eprintln!("{:?}\n{:?}", m.gain_crossovers, m.phase_crossovers);
    for du in [0.1, 0.05, 0.025] {
        let b = MarginBatch::with_grid(std::slice::from_ref(&sc), du, 4, 4.0).unwrap().with_classical(true);
        eprintln!("du {du}: {:?}", b.individual(g.kp as f32, g.kd as f32, g.ki as f32));
    }
}
