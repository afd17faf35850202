//! The frequency domain (`ibl_gpu::freq`) against outside references: analytic margins of P
//! control of delayed integrator and first-order plants, MATLAB's `allmargin` example,
//! python-control's `stability_margins` on the paper's loop, an independent closed form of the
//! sampled loop C(z) G(z), closed-loop eigenvalues for stability, the f64 peak for the f32 batch
//! Ms (CPU and shader), and the `margins` command through the binary.

use std::f64::consts::PI;
use std::sync::OnceLock;

use bytemuck::Zeroable;
use nalgebra::Complex;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rayon::prelude::*;

use ibl_gpu::control::controller::{Controller, Gains, LoopOrder};
use ibl_gpu::control::objective::Objective;
use ibl_gpu::eval::gpu::{AdapterQuery, GpuContext};
use ibl_gpu::freq::batch::{CUT_MARGIN, MarginBatch, MarginOut, Needs, SPAN};
use ibl_gpu::freq::gpu::GpuMargins;
use ibl_gpu::freq::{Analysis, LoopModel, Margins};
use ibl_gpu::plant::discretise::DelayMode;
use ibl_gpu::plant::model::Plant;
use ibl_gpu::sim::scenario::{Scenario, Setpoint};
use ibl_gpu::sim::stability as robust;

use super::util::{rel, run_cli, shader_margins, soa};

type C = Complex<f64>;

fn scenario(plant: &Plant, ts: f64, mode: DelayMode, controller: Controller) -> Scenario {
    Scenario::new(
        plant,
        ts,
        mode,
        100,
        controller,
        Setpoint::Step { amplitude: 1.0 },
        Objective::default(),
    )
    .unwrap()
}

fn continuous(plant: &Plant, ts: f64, g: Gains) -> Margins {
    let sc = scenario(plant, ts, DelayMode::Exact, Controller::default());
    let model = LoopModel::continuous(&plant.transfer_function().unwrap(), &sc);
    Analysis::new(model, &sc, None).unwrap().margins(g)
}

fn sampled(plant: &Plant, ts: f64, mode: DelayMode, g: Gains) -> Margins {
    let sc = scenario(plant, ts, mode, Controller::default());
    Analysis::sampled(&sc, None).unwrap().margins(g)
}

fn integrator(k: f64, delay: f64) -> Plant {
    Plant::Tf {
        num: vec![k],
        den: vec![1.0, 0.0],
        delay,
    }
}

fn p_only(kp: f64) -> Gains {
    Gains::new(kp, 0.0, 0.0)
}

#[test]
fn p_control_of_a_delayed_integrator_continuous_view() {
    // K e^{-Ls}/s with gain kp: |L| = K kp / w crosses 1 at wc = K kp, where the phase is
    // -90 deg - wc L; the phase reaches -180 deg at w = pi/(2L), where |L| = 2 L K kp / pi.
    let (k, l, kp) = (2.0, 0.3, 0.5);
    let m = continuous(&integrator(k, l), 0.01, p_only(kp));
    let wc = k * kp;
    let pm = 90.0 - (180.0 / PI) * wc * l;
    assert!(rel(m.gain_crossover_rad_s.unwrap(), wc) < 1e-12, "{m:?}");
    assert!(rel(m.phase_margin_deg.unwrap(), pm) < 1e-12);
    assert!(rel(m.delay_margin_s.unwrap(), pm.to_radians() / wc) < 1e-12);
    assert!(rel(m.gain_margin.unwrap(), PI / (2.0 * l * k * kp)) < 1e-12);
    assert!(rel(m.phase_crossover_rad_s.unwrap(), PI / (2.0 * l)) < 1e-12);
    // Every later phase crossover (w = (pi/2 + 2 pi n)/L, |L| falling) is listed, up to pi/Ts.
    let n = m.phase_crossovers.len();
    assert_eq!(
        n,
        ((PI / 0.01 * l - PI / 2.0) / (2.0 * PI)).floor() as usize + 1
    );
    for (i, c) in m.phase_crossovers.iter().enumerate() {
        let w = (PI / 2.0 + 2.0 * PI * i as f64) / l;
        assert!(rel(c.omega, w) < 1e-12, "crossing {i}: {} vs {w}", c.omega);
    }
}

/// The phase of K e^{-Ls}/(Ts + 1) reaches -180 deg where atan(wT) + wL = pi: bisection.
fn first_order_phase_crossover(t: f64, l: f64) -> f64 {
    let f = |w: f64| (w * t).atan() + w * l - PI;
    let (mut a, mut b) = (1e-9, PI / l);
    for _ in 0..200 {
        let m = 0.5 * (a + b);
        if f(m) > 0.0 { b = m } else { a = m }
    }
    0.5 * (a + b)
}

#[test]
fn p_control_of_a_first_order_lag_with_delay_continuous_view() {
    let (k, t, l, kp) = (2.0, 1.5, 0.4, 1.7);
    let plant = Plant::P1D {
        kp: k,
        tp1: t,
        td: l,
    };
    let m = continuous(&plant, 0.01, p_only(kp));
    // |L| = K kp / sqrt(1 + (wT)^2) = 1.
    let wc = ((k * kp).powi(2) - 1.0).sqrt() / t;
    let pm = 180.0 - ((wc * t).atan() + wc * l).to_degrees();
    let wpc = first_order_phase_crossover(t, l);
    let gm = (1.0 + (wpc * t).powi(2)).sqrt() / (k * kp);
    assert!(rel(m.gain_crossover_rad_s.unwrap(), wc) < 1e-12, "{m:?}");
    assert!(rel(m.phase_margin_deg.unwrap(), pm) < 1e-11);
    assert!(rel(m.phase_crossover_rad_s.unwrap(), wpc) < 1e-12);
    assert!(rel(m.gain_margin.unwrap(), gm) < 1e-12);
    // P control without integrator: DC gain of T is L(0)/(1 + L(0)), Ms >= 1/(1 + K kp).
    assert!(m.ms > 1.0 && m.stable);
}

#[test]
fn matlab_allmargin_example() {
    // MATLAB's allmargin documentation: L = 25/(s^3 + 10 s^2 + 10 s + 10) gives GainMargin 3.6000
    // at 3.1623, PhaseMargin 29.1104 at 1.7844, DelayMargin 0.2847 (4 decimals as printed).
    let plant = Plant::Tf {
        num: vec![25.0],
        den: vec![1.0, 10.0, 10.0, 10.0],
        delay: 0.0,
    };
    let m = continuous(&plant, 0.01, p_only(1.0));
    let close = |a: f64, b: f64| (a - b).abs() <= 5e-5;
    assert!(close(m.gain_margin.unwrap(), 3.6), "{m:?}");
    assert!(close(m.phase_crossover_rad_s.unwrap(), 3.1623));
    assert!(close(m.phase_margin_deg.unwrap(), 29.1104));
    assert!(close(m.gain_crossover_rad_s.unwrap(), 1.7844));
    assert!(close(m.delay_margin_s.unwrap(), 0.2847));
    // The closed forms behind them: w_pc^2 = 10, GM = 90/25.
    assert!(rel(m.phase_crossover_rad_s.unwrap(), 10f64.sqrt()) < 1e-12);
    assert!(rel(m.gain_margin.unwrap(), 3.6) < 1e-12);
}

#[test]
fn sampled_view_tends_to_the_continuous_one_at_first_order() {
    // P control of 2 e^{-0.33 s}/s: the sampled loop lags the continuous one by the hold's half
    // sample (w Ts / 2), less, in the truncate mode, the fraction tau of the delay it drops. The
    // phase margin's gap is therefore (180/pi) wc (Ts/2 - dropped) to first order; what is left
    // after removing it is second order (measured: below 1.6 Ts^2 degrees, Ts in s).
    let (k, l, kp) = (2.0, 0.33, 0.5);
    let plant = integrator(k, l);
    let c = continuous(&plant, 0.01, p_only(kp));
    let (pm_c, wc) = (c.phase_margin_deg.unwrap(), c.gain_crossover_rad_s.unwrap());
    for mode in [DelayMode::Exact, DelayMode::Truncate] {
        let mut residuals = Vec::new();
        let mut gaps = Vec::new();
        for ts in [0.016, 0.008, 0.004, 0.002] {
            let s = sampled(&plant, ts, mode, p_only(kp));
            let sc = scenario(&plant, ts, mode, Controller::default());
            let dropped = l - (sc.plant.d as f64 * ts + sc.plant.tau);
            let first_order = (180.0 / PI) * wc * (ts / 2.0 - dropped);
            let gap = pm_c - s.phase_margin_deg.unwrap();
            gaps.push(gap);
            residuals.push((gap - first_order).abs());
            // The gain margin tends to the continuous one at first order too.
            let gm_gap = rel(s.gain_margin.unwrap(), c.gain_margin.unwrap());
            assert!(
                gm_gap < 2.0 * (ts / 2.0 + dropped) / l,
                "{mode:?} Ts {ts}: {gm_gap}"
            );
        }
        for (r, ts) in residuals.iter().zip([0.016, 0.008, 0.004, 0.002]) {
            assert!(
                *r < 3.0 * ts * ts,
                "{mode:?}: residuals {residuals:?} (gaps {gaps:?})"
            );
        }
        if mode == DelayMode::Exact {
            // Exact mode: the gap itself halves with Ts (first order, rate 1).
            for w in gaps.windows(2) {
                assert!((w[0] / w[1] - 2.0).abs() < 0.01, "gaps {gaps:?}");
            }
        }
    }
}

/// The paper's sampled loop in closed form, written from the continuous plant's poles (scalar
/// exponentials; not the library's matrix-exponential realisation): K/(a2 (s - p1)(s - p2)) with
/// residues r_i; each mode x' = p x + r u(t - L) holds u[k-d-1] over the first tau of a sample and
/// u[k-d] over the rest, so G(z) = sum_i (ga_i z^-1 + gb_i) z^-d / (z - e^{p_i Ts}).
struct ClosedForm {
    ts: f64,
    d: usize,
    modes: Vec<(f64, f64, f64)>, // (phi, ga, gb)
    tf: f64,
    liu: bool,
}

impl ClosedForm {
    fn paper(ts: f64, mode: DelayMode, tf: f64, liu: bool) -> Self {
        let (k, a2, a1): (f64, f64, f64) = (21.635, 7.733, 7.23);
        let disc = (a1 * a1 - 4.0 * a2).sqrt();
        let p = [(-a1 + disc) / (2.0 * a2), (-a1 - disc) / (2.0 * a2)];
        let r = [k / (a2 * (p[0] - p[1])), k / (a2 * (p[1] - p[0]))];
        let delay = match mode {
            DelayMode::Drop => 0.0,
            _ => 0.15,
        };
        let ratio = delay / ts;
        let d = if (ratio - ratio.round()).abs() < 1e-9 {
            ratio.round()
        } else {
            ratio.floor()
        };
        let tau = if mode == DelayMode::Exact {
            (delay - d * ts).max(0.0)
        } else {
            0.0
        };
        let tau = if tau < 1e-12 { 0.0 } else { tau };
        let modes = (0..2)
            .map(|i| {
                let (pi, ri) = (p[i], r[i]);
                let e = |t: f64| (pi * t).exp();
                (
                    e(ts),
                    ri * (e(ts) - e(ts - tau)) / pi,
                    ri * (e(ts - tau) - 1.0) / pi,
                )
            })
            .collect();
        ClosedForm {
            ts,
            d: d as usize,
            modes,
            tf,
            liu,
        }
    }

    fn l(&self, g: Gains, w: f64) -> C {
        let z = C::from_polar(1.0, w * self.ts);
        let g_z: C = self
            .modes
            .iter()
            .map(|&(phi, ga, gb)| (z.inv() * ga + gb) / (z - phi))
            .sum::<C>()
            * z.powi(-(self.d as i32));
        let ts = self.ts;
        let c =
            g.kp + z * (g.ki * ts) / (z - 1.0) + (z - 1.0) * g.kd / (z * (self.tf + ts) - self.tf);
        let c = if self.liu { c / z } else { c };
        c * g_z
    }
}

/// Crossings of `f` (sign changes on a log grid, then bisection): the test's own finder.
fn roots(f: impl Fn(f64) -> f64, lo: f64, hi: f64) -> Vec<f64> {
    let n = 20_000;
    let w = |i: usize| lo * (hi / lo).powf(i as f64 / n as f64);
    let mut out = Vec::new();
    for i in 0..n {
        let (a, b) = (w(i), w(i + 1));
        if (f(a) >= 0.0) != (f(b) >= 0.0) {
            let (mut a, mut b) = (a, b);
            let fa = f(a) >= 0.0;
            for _ in 0..100 {
                let m = 0.5 * (a + b);
                if (f(m) >= 0.0) == fa { a = m } else { b = m }
            }
            out.push(0.5 * (a + b));
        }
    }
    out
}

#[test]
fn sampled_view_matches_an_independent_closed_form() {
    let cases = [
        (0.1, DelayMode::Exact, 0.0, false, Gains::PAPER),
        (0.1, DelayMode::Exact, 0.0, false, Gains::new(2.0, 1.0, 0.2)),
        (
            0.1,
            DelayMode::Exact,
            0.05,
            true,
            Gains::new(0.5, 0.4, 0.05),
        ),
        (0.1, DelayMode::Truncate, 0.0, false, Gains::PAPER),
        (0.1, DelayMode::Drop, 0.02, false, Gains::new(1.5, 0.8, 0.3)),
        (
            0.05,
            DelayMode::Exact,
            0.0,
            true,
            Gains::new(0.4, 0.3, 0.05),
        ),
    ];
    for (ts, mode, tf, liu, g) in cases {
        let cf = ClosedForm::paper(ts, mode, tf, liu);
        let controller = Controller {
            filter_tf: tf,
            loop_order: if liu {
                LoopOrder::Liu
            } else {
                LoopOrder::Textbook
            },
            ..Controller::default()
        };
        let sc = scenario(&Plant::paper(), ts, mode, controller);
        let a = Analysis::sampled(&sc, None).unwrap();
        let m = a.margins(g);
        let case = format!("Ts {ts} {mode:?} Tf {tf} liu {liu} {g:?}");
        // The response itself.
        for w in [0.01, 0.3, 1.0, 3.0, 10.0, 0.999 * PI / ts] {
            let (x, y) = (a.loop_at(g, w), cf.l(g, w));
            assert!(
                (x - y).norm() <= 1e-9 * y.norm(),
                "{case}: L({w}) {x} vs {y}"
            );
        }
        let hi = PI / ts * (1.0 - 1e-9);
        let wg = roots(|w| cf.l(g, w).norm().ln(), 1e-4, hi);
        assert_eq!(wg.len(), m.gain_crossovers.len(), "{case}: {wg:?} vs {m:?}");
        for (w, c) in wg.iter().zip(&m.gain_crossovers) {
            assert!(rel(c.omega, *w) < 1e-6, "{case}");
            let pm = cf.l(g, *w).arg().to_degrees().rem_euclid(360.0) - 180.0;
            assert!(rel(c.phase_margin_deg, pm) < 1e-6, "{case}");
        }
        let wp: Vec<f64> = roots(|w| cf.l(g, w).im, 1e-4, hi)
            .into_iter()
            .filter(|&w| cf.l(g, w).re < 0.0)
            .collect();
        let listed: Vec<_> = m.phase_crossovers.iter().filter(|c| c.omega < hi).collect();
        assert_eq!(wp.len(), listed.len(), "{case}: {wp:?} vs {m:?}");
        for (w, c) in wp.iter().zip(listed) {
            assert!(rel(c.omega, *w) < 1e-6, "{case}");
            assert!(
                rel(c.gain_margin, 1.0 / cf.l(g, *w).norm()) < 1e-6,
                "{case}"
            );
        }
        // Ms: a golden-section search around the finest grid maximum of the closed form.
        let n = 20_000;
        let ws: Vec<f64> = (0..=n)
            .map(|i| 1e-3 * (PI / ts / 1e-3).powf(i as f64 / n as f64))
            .collect();
        let s = |w: f64| 1.0 / (cf.l(g, w) + 1.0).norm();
        let i = (0..=n)
            .max_by(|&x, &y| s(ws[x]).total_cmp(&s(ws[y])))
            .unwrap();
        let (mut a0, mut b0) = (ws[i.saturating_sub(1)], ws[(i + 1).min(n)]);
        for _ in 0..200 {
            let c1 = b0 - 0.618_033_988_75 * (b0 - a0);
            let c2 = a0 + 0.618_033_988_75 * (b0 - a0);
            if s(c1) > s(c2) { b0 = c2 } else { a0 = c1 }
        }
        let ms = s(0.5 * (a0 + b0)).max(s(ws[n]));
        assert!(rel(m.ms, ms) < 1e-9, "{case}: Ms {} vs {ms}", m.ms);
    }
}

#[test]
fn paper_loop_matches_python_control() {
    // python-control 0.10.2, stability_margins(L) of the paper's sampled loop written as a
    // discrete transfer function (ss2tf of (Phi, Gamma_b) plus z^-1 (Phi, Gamma_a), times z^-1,
    // times C(z), minreal; dt = 0.1), which falls back to its frequency-data method:
    //   gm 3.1197834506189612 at 6.315909471735282, pm 60.86578006375265 at 2.0774769316720736,
    //   sm 0.6221650565250182 (Ms = 1/sm = 1.6072905244555284) at 4.601929069948072.
    // Its interpolated crossings are good to about 1e-9; ours are refined on the exact response.
    let sc = super::util::paper_scenario();
    let m = Analysis::sampled(&sc, None).unwrap().margins(Gains::PAPER);
    assert!(
        rel(m.gain_margin.unwrap(), 3.1197834506189612) < 1e-8,
        "{m:?}"
    );
    assert!(rel(m.phase_crossover_rad_s.unwrap(), 6.315909471735282) < 1e-8);
    assert!(rel(m.phase_margin_deg.unwrap(), 60.86578006375265) < 1e-8);
    assert!(rel(m.gain_crossover_rad_s.unwrap(), 2.0774769316720736) < 1e-8);
    assert!(rel(m.ms, 1.6072905244555284) < 1e-8);
    assert!(rel(m.ms_rad_s, 4.601929069948072) < 1e-5);
    // The paper's J-optimal gains have Ms near 1.6 (the robustness a tuner would question).
    assert!(m.stable && m.nyquist.unwrap().stable);
}

fn box_gains(n: usize, seed: u64) -> Vec<Gains> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            Gains::new(
                rng.random_range(0.0..20.0),
                rng.random_range(0.0..1.0),
                rng.random_range(0.0..1.0),
            )
        })
        .collect()
}

/// Nyquist (f64, and the f32 batch) against the closed-loop eigenvalues; gains whose spectral
/// radius is within 1e-9 of 1 are on the boundary for both and skipped. Returns (stable, checked).
fn stability_agrees(sc: &Scenario, gains: &[Gains]) -> (usize, usize) {
    let a = Analysis::sampled(sc, None).unwrap();
    let batch = MarginBatch::new(std::slice::from_ref(sc)).unwrap();
    let [kp, kd, ki] = soa(gains);
    let mut out = vec![MarginOut::zeroed(); gains.len()];
    batch.evaluate(&kp, &kd, &ki, &mut out).unwrap();
    let results: Vec<(bool, bool, bool, f64)> = gains
        .par_iter()
        .zip(&out)
        .map(|(&g, o)| {
            let rho = robust::spectral_radius(sc, g);
            let ny = a.nyquist(g).unwrap().stable;
            (rho < 1.0, ny, o.stable == 1, rho)
        })
        .collect();
    let mut stable = 0;
    let mut checked = 0;
    for (g, (eig, ny, f, rho)) in gains.iter().zip(&results) {
        if (rho - 1.0).abs() < 1e-9 {
            continue;
        }
        checked += 1;
        stable += usize::from(*eig);
        assert_eq!(
            eig, ny,
            "{g:?}: eigenvalues say {eig} (radius {rho}), Nyquist {ny}"
        );
        assert_eq!(
            eig, f,
            "{g:?}: eigenvalues say {eig} (radius {rho}), f32 batch {f}"
        );
    }
    (stable, checked)
}

#[test]
fn nyquist_agrees_with_closed_loop_eigenvalues_on_the_paper_box() {
    let sc = super::util::paper_scenario();
    let (stable, checked) = stability_agrees(&sc, &box_gains(10_000, 13));
    assert!(checked >= 9_990, "{checked}");
    // Both kinds occur in plenty (the box is mostly unstable at high kp).
    assert!(
        stable > 1_000 && checked - stable > 1_000,
        "{stable} of {checked}"
    );
}

#[test]
fn nyquist_counts_open_loop_poles() {
    // Unstable plant (one pole outside the unit circle), integrating plant (a second pole at
    // z = 1 beside the integrator), and the Liu order with a derivative filter.
    let unstable = Plant::Tf {
        num: vec![1.0],
        den: vec![2.0, -1.0],
        delay: 0.05,
    };
    let integrating = Plant::Tf {
        num: vec![2.0],
        den: vec![0.5, 1.0, 0.0],
        delay: 0.12,
    };
    let liu = Controller {
        loop_order: LoopOrder::Liu,
        filter_tf: 0.05,
        ..Controller::default()
    };
    let cases = [
        scenario(&unstable, 0.05, DelayMode::Exact, Controller::default()),
        scenario(&integrating, 0.05, DelayMode::Exact, Controller::default()),
        scenario(&integrating, 0.05, DelayMode::Truncate, liu),
        scenario(&Plant::paper(), 0.1, DelayMode::Exact, liu),
    ];
    for (i, sc) in cases.iter().enumerate() {
        let gains: Vec<Gains> = box_gains(1_500, 100 + i as u64)
            .into_iter()
            .map(|g| Gains::new(g.kp * 0.25, g.kd * 0.5, g.ki * 0.5))
            .collect();
        let (stable, checked) = stability_agrees(sc, &gains);
        assert!(
            stable > 50 && checked - stable > 50,
            "case {i}: {stable} of {checked}"
        );
    }
}

#[test]
fn a_small_grid_ms_does_not_make_a_loop_stable() {
    // kp = 20 on the paper's loop: |1 + L| stays near 1 on the whole grid (Ms about 1.08), yet the
    // loop encircles -1 and the closed loop is unstable.
    let sc = super::util::paper_scenario();
    let g = Gains::new(20.0, 0.1, 0.1);
    let m = Analysis::sampled(&sc, None).unwrap().margins(g);
    assert!((m.ms - 1.083).abs() < 1e-3 && !m.stable, "{m:?}");
    let r = MarginBatch::new(std::slice::from_ref(&sc))
        .unwrap()
        .individual(20.0, 0.1, 0.1);
    assert!(rel(r.ms as f64, m.ms) < 1e-4 && r.stable == 0, "{r:?}");
}

/// The stated accuracy of the f32 batch Ms against the f64 peak: 1e-4, plus a part that grows
/// with Ms (sharper peaks, and |1 + L| = 1/Ms a difference of O(1) terms in f32). Measured on
/// 10 000 stable gains: below 4e-5 for Ms <= 2, 3.3e-4 at Ms = 15.6, 2.7e-3 at Ms = 4000.
fn ms_tolerance(ms: f64) -> f64 {
    1e-4 + 3e-5 * ms
}

struct StableSet {
    gains: Vec<Gains>,
    ms: Vec<f64>,
    kp: Vec<f32>,
    kd: Vec<f32>,
    ki: Vec<f32>,
}

/// 10 000 random stable gains of the paper's box with their f64 Ms (at the f32-rounded gains).
fn stable_set() -> &'static StableSet {
    static SET: OnceLock<StableSet> = OnceLock::new();
    SET.get_or_init(|| {
        let sc = super::util::paper_scenario();
        let a = Analysis::sampled(&sc, None).unwrap();
        let mut gains = Vec::new();
        let mut seed = 0;
        while gains.len() < 10_000 {
            let batch: Vec<Gains> = box_gains(20_000, 1_000 + seed)
                .into_iter()
                .map(|g| Gains::new(g.kp as f32 as f64, g.kd as f32 as f64, g.ki as f32 as f64))
                .collect();
            let keep: Vec<Gains> = batch
                .par_iter()
                .copied()
                .filter(|&g| robust::is_stable(&sc, g))
                .collect();
            gains.extend(keep);
            seed += 1;
        }
        gains.truncate(10_000);
        let ms = gains.par_iter().map(|&g| a.peak_sensitivity(g).0).collect();
        StableSet {
            kp: gains.iter().map(|g| g.kp as f32).collect(),
            kd: gains.iter().map(|g| g.kd as f32).collect(),
            ki: gains.iter().map(|g| g.ki as f32).collect(),
            gains,
            ms,
        }
    })
}

fn check_ms(what: &str, set: &StableSet, out: &[MarginOut]) {
    let mut worst_winner = 0.0f64;
    for (i, o) in out.iter().enumerate() {
        let (g, ms) = (set.gains[i], set.ms[i]);
        assert_eq!(
            o.stable, 1,
            "{what}: {g:?} is stable (f64), half turns {o:?}"
        );
        let e = rel(o.ms as f64, ms);
        assert!(
            e <= ms_tolerance(ms),
            "{what}: {g:?} Ms {} vs f64 {ms}: {e:e}",
            o.ms
        );
        if ms <= 2.0 {
            worst_winner = worst_winner.max(e);
        }
    }
    // Loops a robustness constraint can accept (Ms <= 2) are far inside the 0.1 % needed.
    assert!(worst_winner < 1e-4, "{what}: {worst_winner:e}");
}

#[test]
fn f32_batch_ms_matches_f64_on_random_stable_gains() {
    let set = stable_set();
    let sc = super::util::paper_scenario();
    let batch = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    let mut out = vec![MarginOut::zeroed(); set.gains.len()];
    batch.evaluate(&set.kp, &set.kd, &set.ki, &mut out).unwrap();
    check_ms("cpu", set, &out);
    // One individual alone gives what it gives in a block.
    for i in [0, 17, 4_321] {
        assert_eq!(batch.individual(set.kp[i], set.kd[i], set.ki[i]), out[i]);
    }
}

/// The span skip's batch against the same tables scanned at every point, on `sc`: the same
/// stability verdicts and half turns, and the same refined Ms but where a different second
/// minimum is refined (then within the refinement's accuracy). Returns the batch's results.
fn same_with_and_without_skip(sc: &Scenario, g: [&[f32]; 3]) -> Vec<MarginOut> {
    let on = MarginBatch::new(std::slice::from_ref(sc)).unwrap();
    let off = on.clone().with_span_skip(false);
    assert!(on.flags() != off.flags());
    same_but_second_minima(&on, &off, g)
}

/// `on`'s results and `off`'s on the same gains: the same verdicts and half turns, and the same
/// Ms but in at most 1 in 1000, within 1e-5 (another second minimum refined). Returns `on`'s.
fn same_but_second_minima(
    on: &MarginBatch,
    off: &MarginBatch,
    [kp, kd, ki]: [&[f32]; 3],
) -> Vec<MarginOut> {
    let mut a = vec![MarginOut::zeroed(); kp.len()];
    let mut b = a.clone();
    on.evaluate(kp, kd, ki, &mut a).unwrap();
    off.evaluate(kp, kd, ki, &mut b).unwrap();
    let mut differ = 0;
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!((x.stable, x.half_turns), (y.stable, y.half_turns), "{i}");
        if x.ms != y.ms {
            differ += 1;
            assert!(rel(x.ms as f64, y.ms as f64) < 1e-5, "{i}: {x:?} vs {y:?}");
        }
    }
    assert!(differ * 1000 <= kp.len(), "{differ} of {}", kp.len());
    a
}

/// The stable set, then 4 000 gains drawn over the paper's box (mostly unstable).
fn stable_and_box_gains(seed: u64) -> Vec<Gains> {
    let set = stable_set().gains.iter().copied();
    set.chain(box_gains(4_000, seed)).collect()
}

/// The span skip steps over parts of the band that cannot hold the Ms peak: on stable gains and
/// on the whole box of the paper's loop (mostly unstable, some far from stable), and on a loop
/// whose delay is 20 samples (the delay's spiral then fills most of the band), where the verdicts
/// are also the closed-loop eigenvalues' and the shader agrees with the CPU twin.
#[test]
fn span_skip_leaves_ms_and_stability_as_they_are() {
    let mixed = stable_and_box_gains(23);
    let [kp, kd, ki] = soa(&mixed);
    same_with_and_without_skip(&super::util::paper_scenario(), [&kp, &kd, &ki]);

    let long = scenario(
        &Plant::paper().with_delay(2.0),
        0.1,
        DelayMode::Exact,
        Controller::default(),
    );
    let small: Vec<Gains> = box_gains(4_000, 29)
        .into_iter()
        .map(|g| Gains::new(g.kp * 0.03, g.kd * 0.5, g.ki * 0.05))
        .collect();
    let [kp, kd, ki] = soa(&small);
    let cpu = same_with_and_without_skip(&long, [&kp, &kd, &ki]);
    let stable = cpu.iter().filter(|o| o.stable == 1).count();
    assert!(stable > 400 && stable < 3_600, "{stable} stable of 4000");
    // The verdicts are the closed-loop eigenvalues' (gains at f32, as the batch reads them).
    let eig: Vec<f64> = small
        .par_iter()
        .map(|g| {
            let g = Gains::new(g.kp as f32 as f64, g.kd as f32 as f64, g.ki as f32 as f64);
            robust::spectral_radius(&long, g)
        })
        .collect();
    for ((o, rho), g) in cpu.iter().zip(&eig).zip(&small) {
        if (rho - 1.0).abs() > 1e-9 {
            assert_eq!(
                o.stable == 1,
                *rho < 1.0,
                "{g:?}: radius {rho}, batch {o:?}"
            );
        }
    }
    if let Some(ctx) = gpu() {
        let batch = MarginBatch::new(std::slice::from_ref(&long)).unwrap();
        let out = shader_margins(ctx, &batch, [&kp, &kd, &ki]);
        for (g, c) in out.iter().zip(&cpu) {
            assert_eq!(
                (g.stable, g.half_turns),
                (c.stable, c.half_turns),
                "{g:?} vs {c:?}"
            );
            if c.ms < 1e3 {
                assert!(rel(g.ms as f64, c.ms as f64) < 1e-4, "{g:?} vs {c:?}");
            }
        }
    }
}

/// The span skip's prefix (one chord over the band's first spans) changes no verdict and no Ms
/// but where another second minimum is refined, on the paper's loop, whose first 4 spans or
/// more it covers, over stable gains and the whole box, whose gains far from stable do not all
/// clear it (those lanes take the prefix's spans one by one, beside lanes that clear it).
#[test]
fn span_prefix_leaves_ms_and_stability_as_they_are() {
    let sc = super::util::paper_scenario();
    let on = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    assert!(on.headers[0].prefix >= 4, "{:?}", on.headers[0]);
    let off = on.clone().without_prefix();
    let mixed = stable_and_box_gains(31);
    let [kp, kd, ki] = soa(&mixed);
    same_but_second_minima(&on, &off, [&kp, &kd, &ki]);
    // Both kinds of lanes occur. Whether a lane clears the prefix, in f64 from the tables: its
    // chord's distance from 0 against its tube sum |k_j| T_j (T_j: the tubes per unit gain,
    // rounding allowance left out) plus sqrt(CUT_MARGIN Q), Q the least |W|^2 on the span ends
    // past the prefix.
    let h = on.headers[0];
    let t = &on.table[..h.floats()];
    let (nf, nc, s) = (h.points as usize, h.coarse as usize, h.stride as usize);
    let dev = &t[6 * nf + 3 * nc + 3 * h.spans()..];
    let pre = h.prefix as usize * SPAN;
    let w = |g: &Gains, c: usize| {
        let r = &t[6 * s * c..];
        let re = 1.0 + g.kp * r[0] as f64 + g.ki * r[2] as f64 + g.kd * r[4] as f64;
        let im = g.kp * r[1] as f64 + g.ki * r[3] as f64 + g.kd * r[5] as f64;
        (re, im)
    };
    let clears = |g: &Gains| {
        let ends = (pre..nc - 1).step_by(SPAN).chain([nc - 1]);
        let q = ends.chain([0]).map(|c| w(g, c)).map(|(x, y)| x * x + y * y);
        let reach = (CUT_MARGIN as f64 * q.fold(f64::INFINITY, f64::min)).sqrt();
        let tube =
            g.kp.abs() * dev[0] as f64 + g.ki.abs() * dev[1] as f64 + g.kd.abs() * dev[2] as f64;
        let (a, b) = (w(g, 0), w(g, pre));
        let d = (b.0 - a.0, b.1 - a.1);
        let along = -(a.0 * d.0 + a.1 * d.1) / (d.0 * d.0 + d.1 * d.1);
        let dist = if (0.0..=1.0).contains(&along) {
            (a.0 * b.1 - a.1 * b.0).abs() / d.0.hypot(d.1)
        } else {
            a.0.hypot(a.1).min(b.0.hypot(b.1))
        };
        dist > tube + reach
    };
    let clear = mixed.iter().filter(|g| clears(g)).count();
    assert!(
        clear > mixed.len() / 2 && clear < mixed.len(),
        "{clear} of {}",
        mixed.len()
    );
}

/// The ranking batch of Ms alone judges stability by the Routh test of the closed-loop
/// polynomial where the host builds one (`freq::routh`): its verdicts are the closed-loop
/// eigenvalues' (the f64 truth, at the f32 gains the batch reads) on the paper's loop in both
/// loop orders and both delay modes and on a delayed integrator, over the whole box, small
/// gains and ki = 0 (where the integrator leaves the loop), skipping radii within 1e-6 of 1.
/// Where the Nyquist count (the same batch without the polynomial) is right too, both give the
/// same half turns, and every stable individual the same Ms. Over a delay of 20 samples the
/// degree is above `POLY_MAX` and the count stays. The shader agrees with the CPU twin.
#[test]
fn ranking_verdicts_from_the_polynomial_are_the_eigenvalues() {
    let liu = Controller {
        loop_order: LoopOrder::Liu,
        ..Controller::default()
    };
    let cases = [
        (
            "paper",
            scenario(
                &Plant::paper(),
                0.1,
                DelayMode::Exact,
                Controller::default(),
            ),
        ),
        ("liu", scenario(&Plant::paper(), 0.1, DelayMode::Exact, liu)),
        (
            "truncate",
            scenario(
                &Plant::paper(),
                0.1,
                DelayMode::Truncate,
                Controller::default(),
            ),
        ),
        (
            "integrator",
            scenario(
                &integrator(2.0, 0.25),
                0.1,
                DelayMode::Exact,
                Controller::default(),
            ),
        ),
    ];
    let f32_gains = |g: Vec<Gains>| -> Vec<Gains> {
        g.into_iter()
            .map(|g| Gains::new(g.kp as f32 as f64, g.kd as f32 as f64, g.ki as f32 as f64))
            .collect()
    };
    let mut gains = box_gains(3_000, 57);
    gains.extend(
        box_gains(3_000, 58)
            .into_iter()
            .map(|g| Gains::new(g.kp / 20.0, g.kd, g.ki / 5.0)),
    );
    gains.extend(
        box_gains(1_000, 59)
            .into_iter()
            .map(|g| Gains::new(g.kp / 10.0, g.kd, 0.0)),
    );
    let gains = f32_gains(gains);
    let [kp, kd, ki] = soa(&gains);
    let ms = Needs {
        ms: true,
        pm: false,
        gm: false,
    };
    for (name, sc) in &cases {
        let rank = MarginBatch::new(std::slice::from_ref(sc))
            .unwrap()
            .for_ranking(ms);
        assert!(rank.headers[0].degree > 0, "{name}: {:?}", rank.headers[0]);
        let count = rank.clone().without_polynomial();
        let (mut a, mut b) = (
            vec![MarginOut::zeroed(); kp.len()],
            vec![MarginOut::zeroed(); kp.len()],
        );
        rank.evaluate(&kp, &kd, &ki, &mut a).unwrap();
        count.evaluate(&kp, &kd, &ki, &mut b).unwrap();
        let rho: Vec<f64> = gains
            .par_iter()
            .map(|&g| robust::spectral_radius(sc, g))
            .collect();
        let (mut stable, mut unstable, mut same_count) = (0, 0, 0);
        for (i, g) in gains.iter().enumerate() {
            if (rho[i] - 1.0).abs() <= 1e-6 {
                continue;
            }
            let truth = rho[i] < 1.0;
            assert_eq!(
                a[i].stable == 1,
                truth,
                "{name} {g:?}: radius {}, {:?}",
                rho[i],
                a[i]
            );
            stable += usize::from(truth);
            unstable += usize::from(!truth);
            if (b[i].stable == 1) == truth {
                same_count += 1;
                assert_eq!(
                    (a[i].half_turns, a[i].expected),
                    (b[i].half_turns, b[i].expected),
                    "{name} {g:?}: radius {}",
                    rho[i]
                );
                if truth {
                    assert_eq!(a[i].ms, b[i].ms, "{name} {g:?}");
                }
            }
        }
        assert!(
            stable > 1_000 && unstable > 1_000,
            "{name}: {stable} stable, {unstable} unstable"
        );
        assert!(
            same_count + 10 >= stable + unstable,
            "{name}: the count is right on {same_count}"
        );
        if let Some(ctx) = gpu() {
            let out = shader_margins(ctx, &rank, [&kp, &kd, &ki]);
            for (i, (g, c)) in out.iter().zip(&a).enumerate() {
                assert_eq!(
                    (g.stable, g.half_turns),
                    (c.stable, c.half_turns),
                    "{name} {i}: {g:?} vs {c:?}"
                );
                if c.stable == 1 && c.ms < 1e3 {
                    assert!(
                        rel(g.ms as f64, c.ms as f64) < 1e-4,
                        "{name} {i}: {g:?} vs {c:?}"
                    );
                }
            }
        }
    }
    // A delay of 20 samples: above POLY_MAX, so the ranking batch keeps the count.
    let long = scenario(
        &Plant::paper().with_delay(2.0),
        0.1,
        DelayMode::Exact,
        Controller::default(),
    );
    let rank = MarginBatch::new(std::slice::from_ref(&long))
        .unwrap()
        .for_ranking(ms);
    assert_eq!(rank.headers[0].degree, 0);
    let small = f32_gains(
        box_gains(2_000, 61)
            .into_iter()
            .map(|g| Gains::new(g.kp * 0.03, g.kd * 0.5, g.ki * 0.05))
            .collect(),
    );
    let [kp, kd, ki] = soa(&small);
    let mut out = vec![MarginOut::zeroed(); kp.len()];
    rank.evaluate(&kp, &kd, &ki, &mut out).unwrap();
    for (g, o) in small.iter().zip(&out) {
        let rho = robust::spectral_radius(&long, *g);
        if (rho - 1.0).abs() > 1e-6 {
            assert_eq!(o.stable == 1, rho < 1.0, "{g:?}: radius {rho}");
        }
    }
}

/// Blocks of 8 (AVX2) and of 16 (AVX-512) individuals side by side give the same verdicts and
/// the same figures bit for bit (nothing is shared across a block but when it stops, and the
/// span scan of Ms alone takes for each lane only what its own tests ask for), and so do the
/// population in reverse order, which puts each individual beside others, and the blocks one by
/// one, where Ms alone otherwise groups the refinements across blocks.
#[test]
fn blocks_of_8_and_16_lanes_agree() {
    let mixed = stable_and_box_gains(41);
    let [kp, kd, ki] = soa(&mixed);
    let sc = super::util::paper_scenario();
    let plain = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    let batches = [
        plain.clone(),
        plain.clone().with_classical(true),
        plain.clone().for_ranking(Needs {
            ms: true,
            ..Needs::default()
        }),
    ];
    for (k, batch) in batches.iter().enumerate() {
        let mut a = vec![MarginOut::zeroed(); kp.len()];
        let mut b = a.clone();
        batch
            .evaluate_in_blocks::<8>(&kp, &kd, &ki, &mut a)
            .unwrap();
        batch
            .evaluate_in_blocks::<16>(&kp, &kd, &ki, &mut b)
            .unwrap();
        let rev = |v: &[f32]| v.iter().rev().copied().collect::<Vec<f32>>();
        let mut c = a.clone();
        batch
            .evaluate_in_blocks::<8>(&rev(&kp), &rev(&kd), &rev(&ki), &mut c)
            .unwrap();
        c.reverse();
        // Block by block (the subset's path), where Ms alone groups the refinements of many
        // blocks.
        let mut d = a.clone();
        let all: Vec<u32> = (0..kp.len() as u32).collect();
        batch.evaluate_subset(&kp, &kd, &ki, &all, &mut d).unwrap();
        for (i, (((x, y), z), w)) in a.iter().zip(&b).zip(&c).zip(&d).enumerate() {
            let what = format!(
                "batch {k}, {i} {:?}: {x:?} vs {y:?}, {z:?}, {w:?}",
                mixed[i]
            );
            for o in [y, z, w] {
                assert_eq!((x.stable, x.half_turns), (o.stable, o.half_turns), "{what}");
                assert_eq!(x.ms.to_bits(), o.ms.to_bits(), "{what}");
                assert_eq!(x.pm_deg.to_bits(), o.pm_deg.to_bits(), "{what}");
                assert_eq!(x.gm.to_bits(), o.gm.to_bits(), "{what}");
            }
        }
    }
}

#[test]
fn batch_over_an_ensemble_takes_the_worst_plant() {
    let plants = [Plant::paper(), Plant::paper().with_delay(0.25)];
    let scs: Vec<Scenario> = plants
        .iter()
        .map(|p| scenario(p, 0.1, DelayMode::Exact, Controller::default()))
        .collect();
    let both = MarginBatch::new(&scs).unwrap();
    let each: Vec<MarginBatch> = scs
        .iter()
        .map(|s| MarginBatch::new(std::slice::from_ref(s)).unwrap())
        .collect();
    for g in box_gains(300, 7) {
        let (kp, kd, ki) = (g.kp as f32 * 0.2, g.kd as f32, g.ki as f32 * 0.3);
        let r = both.individual(kp, kd, ki);
        let a = each[0].individual(kp, kd, ki);
        let b = each[1].individual(kp, kd, ki);
        assert_eq!(r.ms, a.ms.max(b.ms));
        assert_eq!(r.stable, a.stable & b.stable);
    }
    // Non-finite gains: infinite Ms, unstable.
    let r = both.individual(f32::NAN, 0.1, 0.1);
    assert!(r.ms == f32::INFINITY && r.stable == 0);
}

fn require_adapter() -> bool {
    std::env::var("IBL_GPU_REQUIRE_ADAPTER").is_ok_and(|v| v == "1")
}

fn gpu() -> Option<&'static GpuContext> {
    static CTX: OnceLock<Result<GpuContext, String>> = OnceLock::new();
    let ctx = CTX
        .get_or_init(|| GpuContext::request(&AdapterQuery::default()).map_err(|e| e.to_string()));
    match ctx {
        Ok(c) => Some(c),
        Err(e) if require_adapter() => panic!("IBL_GPU_REQUIRE_ADAPTER=1 but no GPU device: {e}"),
        Err(e) => {
            eprintln!("skipping GPU test: {e} (set IBL_GPU_REQUIRE_ADAPTER=1 to fail instead)");
            None
        }
    }
}

#[test]
fn shader_ms_matches_f64_and_the_cpu_twin() {
    let Some(ctx) = gpu() else { return };
    let set = stable_set();
    let sc = super::util::paper_scenario();
    let batch = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    let mut gpu = GpuMargins::new(ctx, &batch).unwrap().with_max_chunk(3_000);
    let mut out = vec![MarginOut::zeroed(); set.gains.len()];
    gpu.evaluate(&set.kp, &set.kd, &set.ki, &mut out).unwrap();
    check_ms("shader", set, &out);
    let mut cpu = vec![MarginOut::zeroed(); set.gains.len()];
    batch.evaluate(&set.kp, &set.kd, &set.ki, &mut cpu).unwrap();
    for (i, (g, c)) in out.iter().zip(&cpu).enumerate() {
        // Same operations; only WGSL's division, sqrt and atan2 round differently, which
        // matters more as |1 + L| = 1/Ms gets small.
        let tol = 1e-6 * (10.0 + c.ms as f64);
        assert!(rel(g.ms as f64, c.ms as f64) < tol, "{i}: {g:?} vs {c:?}");
        assert_eq!((g.stable, g.half_turns), (c.stable, c.half_turns), "{i}");
    }
    // Unstable and non-finite individuals too, over the whole box.
    let all = box_gains(4_000, 5);
    let kp: Vec<f32> = all
        .iter()
        .map(|g| g.kp as f32)
        .chain([f32::NAN, 1.0])
        .collect();
    let kd: Vec<f32> = all
        .iter()
        .map(|g| g.kd as f32)
        .chain([0.1, f32::INFINITY])
        .collect();
    let ki: Vec<f32> = all.iter().map(|g| g.ki as f32).chain([0.1, 0.1]).collect();
    let mut g_out = vec![MarginOut::zeroed(); kp.len()];
    let mut c_out = g_out.clone();
    gpu.evaluate(&kp, &kd, &ki, &mut g_out).unwrap();
    batch.evaluate(&kp, &kd, &ki, &mut c_out).unwrap();
    let mut differ = 0;
    for (g, c) in g_out.iter().zip(&c_out) {
        differ += usize::from(g.stable != c.stable);
        if c.ms < 1e3 {
            assert!(rel(g.ms as f64, c.ms as f64) < 1e-4, "{g:?} vs {c:?}");
        }
    }
    assert_eq!(differ, 0);
    assert!(g_out[kp.len() - 2].ms == f32::INFINITY && g_out[kp.len() - 1].stable == 0);
}

#[test]
fn cli_json_keys_and_values() {
    let (code, out, err) = run_cli(&["margins", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in [
        "gain_margin",
        "gain_margin_db",
        "phase_margin_deg",
        "delay_margin_s",
        "gain_crossover_rad_s",
        "phase_crossover_rad_s",
        "ms",
        "ms_rad_s",
        "mt",
        "bandwidth_rad_s",
        "stable",
        "gain_crossovers",
        "phase_crossovers",
        "notes",
        "version",
        "settings",
    ] {
        assert!(v.get(key).is_some(), "missing {key}: {out}");
    }
    assert!(rel(v["gain_margin"].as_f64().unwrap(), 3.1197834506189612) < 1e-8);
    assert!(rel(v["ms"].as_f64().unwrap(), 1.6072905244555284) < 1e-8);
    assert_eq!(v["stable"], true);
    // The damper is nonlinear: the report says the margins are of the ideal-actuator loop.
    let (code, out, _) = run_cli(&["margins", "--json", "--actuator", "mr-damper"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(
        v["notes"][0].as_str().unwrap().contains("MR damper"),
        "{out}"
    );
    // A constraint check and the continuous view.
    let (code, out, _) = run_cli(&[
        "margins",
        "--json",
        "--ms-max",
        "1.4",
        "--domain",
        "continuous",
    ]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["domain"], "continuous");
    assert_eq!(v["verdict"]["feasible"], true, "{out}");
    let (_, out, _) = run_cli(&["margins", "--json", "--ms-max", "1.4"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["verdict"]["feasible"], false, "{out}");
}

#[test]
fn cli_plot_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("m.svg");
    let (code, _, err) = run_cli(&["margins", "--plot", svg.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.contains("<svg") && text.contains("Nyquist"));
    let cases: Vec<Vec<&str>> = vec![
        vec!["margins", "--domain", "laplace"],
        vec!["margins", "--ms-max", "1"],
        vec!["margins", "--ms-max", "-2"],
        vec!["margins", "--pm-min", "0"],
        vec!["margins", "--pm-min", "-30"],
        vec!["margins", "--gm-min", "0"],
        vec!["margins", "--omega-max", "0"],
        vec!["margins", "--omega-max", "-1"],
        vec!["margins", "--omega-max", "100"],
        vec!["margins", "--kp", "nan"],
        vec!["margins", "--ts", "0"],
        vec!["margins", "--plot", "/tmp/x.jpeg"],
    ];
    for args in cases {
        let (code, out, err) = run_cli(&args);
        assert_eq!(code, 2, "{args:?}: stdout {out} stderr {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
    assert!(!std::path::Path::new("/tmp/x.jpeg").exists());
}
