//! `identify`: process models and ARX from step-response records (the paper's section 3).
//!
//! The test records are closed-form continuous step responses sampled at t_k = k Ts: a step held by
//! a zero-order hold is exactly what the identifier's discretised models see, so the data do not
//! come from the simulator under test.

use std::f64::consts::PI;
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use ibl_gpu::identify::{
    self, Arx, ArxOrders, ArxSearch, LoadOptions, Lowpass, ModelChoice, Offset, Options, Prepared,
    Preprocess, Record, Search, Structure, arx, prepare, process, read_csv, report,
};
use ibl_gpu::plant::model::Plant;

use super::util::rel;

/// Standard normal draws (Box-Muller), seeded.
fn normals(seed: u64, n: usize) -> Vec<f64> {
    let mut rng = Pcg64::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let u1: f64 = 1.0 - rng.random::<f64>();
            let u2: f64 = rng.random::<f64>();
            (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
        })
        .collect()
}

/// Unit step responses h(t) (0 for t <= 0), closed form.
fn h_p1d(t1: f64) -> impl Fn(f64) -> f64 {
    move |t| if t > 0.0 { 1.0 - (-t / t1).exp() } else { 0.0 }
}

fn h_p2d(t1: f64, t2: f64) -> impl Fn(f64) -> f64 {
    move |t| {
        if t > 0.0 {
            1.0 - (t1 * (-t / t1).exp() - t2 * (-t / t2).exp()) / (t1 - t2)
        } else {
            0.0
        }
    }
}

fn h_p2du(tw: f64, zeta: f64) -> impl Fn(f64) -> f64 {
    move |t| {
        if t > 0.0 {
            let wn = 1.0 / tw;
            let s = (1.0 - zeta * zeta).sqrt();
            let wd = wn * s;
            1.0 - (-zeta * wn * t).exp() * ((wd * t).cos() + zeta / s * (wd * t).sin())
        } else {
            0.0
        }
    }
}

/// A record of a step from `u0` to `u0 + amp` at sample `k_step`, the output at rest at `y0`
/// before it: y = y0 + K amp h(t - t_step - L) + noise * |K amp| * N(0, 1).
struct StepCase {
    ts: f64,
    n: usize,
    k_step: usize,
    u0: f64,
    amp: f64,
    y0: f64,
    gain: f64,
    delay: f64,
    noise: f64,
    seed: u64,
}

impl StepCase {
    fn record(&self, h: impl Fn(f64) -> f64) -> Record {
        let e = normals(self.seed, self.n);
        // The record's clock need not start at 0.
        let t: Vec<f64> = (0..self.n).map(|k| 12.5 + k as f64 * self.ts).collect();
        let u: Vec<f64> = (0..self.n)
            .map(|k| {
                if k >= self.k_step {
                    self.u0 + self.amp
                } else {
                    self.u0
                }
            })
            .collect();
        let scale = (self.gain * self.amp).abs();
        let y: Vec<f64> = (0..self.n)
            .map(|k| {
                let tk = (k as f64 - self.k_step as f64) * self.ts - self.delay;
                self.y0 + self.gain * self.amp * h(tk) + self.noise * scale * e[k]
            })
            .collect();
        Record::new(t, u, y).unwrap()
    }
}

fn fit_one(s: Structure, data: &Prepared) -> identify::Identification {
    let opts = Options {
        models: vec![ModelChoice::Process(s)],
        ..Options::default()
    };
    identify::identify(data, &opts).unwrap()
}

fn plant_of(id: &identify::Identification) -> Plant {
    id.chosen_plant().expect("a process model").1.clone()
}

#[test]
fn p1d_with_fractional_delay_noise_and_offset() {
    let c = StepCase {
        ts: 0.1,
        n: 300,
        k_step: 20,
        u0: 1.0,
        amp: 4.0,
        y0: -7.0,
        gain: 2.5,
        delay: 0.37,
        noise: 0.01,
        seed: 11,
    };
    let (t1, ts) = (1.3, c.ts);
    let data = prepare(&c.record(h_p1d(t1)), &Preprocess::default()).unwrap();
    let id = fit_one(Structure::P1D, &data);
    let Plant::P1D { kp, tp1, td } = plant_of(&id) else {
        panic!("not P1D")
    };
    eprintln!(
        "P1D: Kp {kp} Tp1 {tp1} Td {td} fit {}",
        id.winner().stats.fit_percent
    );
    assert!(rel(kp, c.gain) < 0.02, "Kp {kp}");
    assert!(rel(tp1, t1) < 0.02, "Tp1 {tp1}");
    assert!((td - c.delay).abs() < 0.2 * ts, "Td {td}");
    assert!(id.winner().stats.fit_percent > 95.0);
}

/// The output of a train of steps (sample, change of the input) through K h(t - L): LTI
/// superposition of the closed-form step response.
fn train_record(
    steps: &[(usize, f64)],
    n: usize,
    ts: f64,
    gain: f64,
    delay: f64,
    h: &dyn Fn(f64) -> f64,
    noise: f64,
) -> Record {
    let e = normals(31, n);
    let t: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
    let u: Vec<f64> = (0..n)
        .map(|k| 2.0 + steps.iter().filter(|s| s.0 <= k).map(|s| s.1).sum::<f64>())
        .collect();
    let y: Vec<f64> = (0..n)
        .map(|k| {
            let tk = k as f64 * ts - delay;
            -1.0 + gain
                * steps
                    .iter()
                    .map(|&(ks, a)| a * h(tk - ks as f64 * ts))
                    .sum::<f64>()
                + noise * e[k]
        })
        .collect();
    Record::new(t, u, y).unwrap()
}

/// Standard deviations of the parameters of `model(p, t)` sampled at `t` with white noise
/// `sigma`: the Cramer-Rao bound sqrt(diag((J^T J)^-1)) sigma, J by central differences.
fn cramer_rao(model: &dyn Fn(&[f64], f64) -> f64, p: &[f64], t: &[f64], sigma: f64) -> Vec<f64> {
    let jac = nalgebra::DMatrix::from_fn(t.len(), p.len(), |k, c| {
        let h = 1e-6 * p[c].abs().max(1e-3);
        let mut hi = p.to_vec();
        let mut lo = p.to_vec();
        hi[c] += h;
        lo[c] -= h;
        (model(&hi, t[k]) - model(&lo, t[k])) / (2.0 * h)
    });
    let cov = (jac.transpose() * &jac).try_inverse().unwrap();
    (0..p.len()).map(|i| cov[(i, i)].sqrt() * sigma).collect()
}

const P2D_TRUE: (f64, f64, f64, f64) = (-0.8, 2.0, 0.45, 0.234);

fn p2d_step_case(noise: f64) -> StepCase {
    // A negative gain and a downward step: the signs must come back too.
    StepCase {
        ts: 0.1,
        n: 400,
        k_step: 100,
        u0: -2.0,
        amp: -0.5,
        y0: 3.3,
        gain: P2D_TRUE.0,
        delay: P2D_TRUE.3,
        noise,
        seed: 12,
    }
}

fn p2d_close(p: &Plant, ts: f64) {
    let Plant::P2D { kp, tp1, tp2, td } = *p else {
        panic!("not P2D: {p:?}")
    };
    let (k, t1, t2, l) = P2D_TRUE;
    assert!(rel(kp, k) < 0.02, "Kp {kp}");
    assert!(rel(tp1, t1) < 0.02, "Tp1 {tp1}");
    assert!(rel(tp2, t2) < 0.02, "Tp2 {tp2}");
    assert!((td - l).abs() < 0.2 * ts, "Td {td} vs {l}");
}

#[test]
fn p2d_single_step_reaches_the_least_squares_optimum() {
    let (k, t1, t2, _) = P2D_TRUE;
    let c = p2d_step_case(0.01);
    let rec = c.record(h_p2d(t1, t2));
    let data = prepare(&rec, &Preprocess::default()).unwrap();
    let id = fit_one(Structure::P2D, &data);
    let Plant::P2D { kp, .. } = plant_of(&id) else {
        panic!("not P2D")
    };
    assert!(rel(kp, k) < 0.02, "Kp {kp}");
    assert!(id.winner().stats.fit_percent > 95.0);
    // The search does not get stuck: the estimate explains the data at least as well as the true
    // model, whose residuals are exactly the added noise.
    let sse_est: f64 = data
        .y
        .iter()
        .zip(&id.winner().yhat)
        .map(|(y, h)| (y - h).powi(2))
        .sum();
    let scale = (c.gain * c.amp).abs() * c.noise;
    let sse_true: f64 = normals(c.seed, c.n)
        .iter()
        .map(|e| (scale * e).powi(2))
        .sum();
    assert!(sse_est <= sse_true, "{sse_est} > {sse_true}");
    // With 0.1 % noise the parameters come back within the 2 % and 0.2 Ts.
    let quiet = prepare(
        &p2d_step_case(0.001).record(h_p2d(t1, t2)),
        &Preprocess::default(),
    )
    .unwrap();
    p2d_close(&plant_of(&fit_one(Structure::P2D, &quiet)), c.ts);
}

#[test]
fn p2d_one_step_at_one_percent_noise_cannot_give_two_percent() {
    // Why the 1 % noise P2D test uses a train of steps: from a single step the Cramer-Rao bound
    // (no unbiased estimator does better) on Tp2 is about 9 % and on Td about 0.28 Ts, because a
    // small lag and a delay look alike; 96 steps of various sizes bring both under a third of the
    // tolerance.
    let (_, t1, t2, l) = P2D_TRUE;
    let ts = 0.1;
    let resp = |p: &[f64], t: f64| p[0] * h_p2d(p[1], p[2])(t - p[3]);
    let t: Vec<f64> = (0..400).map(|k| (k as f64 - 100.0) * ts).collect();
    let single = cramer_rao(&resp, &[1.0, t1, t2, l], &t, 0.01);
    assert!(single[2] / t2 > 0.05 && single[3] / ts > 0.2, "{single:?}");
    let steps = step_train();
    let train = |p: &[f64], t: f64| {
        steps
            .iter()
            .map(|&(ks, a)| a * resp(p, t - ks as f64 * ts))
            .sum::<f64>()
    };
    let t: Vec<f64> = (0..TRAIN_SAMPLES).map(|k| k as f64 * ts).collect();
    let many = cramer_rao(&train, &[1.0, t1, t2, l], &t, 0.01);
    assert!(
        many[1] / t1 < 0.02 / 3.0 && many[2] / t2 < 0.02 / 2.0 && many[3] / ts < 0.2 / 3.0,
        "{many:?}"
    );
}

const TRAIN_SAMPLES: usize = 10 + 96 * 60;

/// 96 steps of various sizes (up, down, small, large), one every 60 samples.
fn step_train() -> Vec<(usize, f64)> {
    let levels = [1.0, 0.2, 1.4, -0.6, 0.8, 0.0, -1.0, 0.5];
    let mut prev = 0.0;
    (0..96)
        .map(|i| {
            let l = levels[i % levels.len()];
            let d = l - prev;
            prev = l;
            (10 + i * 60, d)
        })
        .collect()
}

#[test]
fn p2d_from_steps_of_various_sizes_with_one_percent_noise() {
    let (k, t1, t2, l) = P2D_TRUE;
    let ts = 0.1;
    // 1 % of the output change of a unit input step (the steps are 0.5 to 2 units).
    let noise = 0.01 * k.abs();
    let rec = train_record(
        &step_train(),
        TRAIN_SAMPLES,
        ts,
        k,
        l,
        &h_p2d(t1, t2),
        noise,
    );
    let data = prepare(&rec, &Preprocess::default()).unwrap();
    let id = fit_one(Structure::P2D, &data);
    eprintln!(
        "P2D train: {:?} fit {}",
        plant_of(&id),
        id.winner().stats.fit_percent
    );
    p2d_close(&plant_of(&id), ts);
    assert!(id.winner().stats.fit_percent > 95.0);
}

#[test]
fn p2du_with_fractional_delay_noise_and_offset() {
    let c = StepCase {
        ts: 0.1,
        n: 300,
        k_step: 15,
        u0: 0.0,
        amp: 10.0,
        y0: 100.0,
        gain: 1.7,
        delay: 0.55,
        noise: 0.01,
        seed: 13,
    };
    let (tw, zeta, ts) = (0.8, 0.35, c.ts);
    let data = prepare(&c.record(h_p2du(tw, zeta)), &Preprocess::default()).unwrap();
    // Among every structure only the underdamped pair can ring, so it must win.
    let id = identify::identify(&data, &Options::default()).unwrap();
    eprint!("{}", report::table(&id, &data));
    assert_eq!(id.winner().name, "P2DU");
    let Plant::P2DU {
        kp,
        tw: w,
        zeta: z,
        td,
    } = plant_of(&id)
    else {
        panic!("not P2DU")
    };
    assert!(rel(kp, c.gain) < 0.02, "Kp {kp}");
    assert!(rel(w, tw) < 0.02, "Tw {w}");
    assert!(rel(z, zeta) < 0.02, "Zeta {z}");
    assert!((td - c.delay).abs() < 0.2 * ts, "Td {td}");
    assert!(id.winner().stats.fit_percent > 95.0);
}

#[test]
fn paper_model_comes_back() {
    // docs/model.md section 1: K = 21.635, a2 = 7.733, a1 = 7.23, L = 0.15, a 10 N m step. Simulated through
    // the transfer-function (companion form) path, identified through the cascade of lags.
    let ts = 0.1;
    let n = 600;
    let u: Vec<f64> = (0..n).map(|k| if k >= 5 { 10.0 } else { 0.0 }).collect();
    let y = process::simulate(&Plant::paper(), ts, &u, 0.0).unwrap();
    let t: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
    let y: Vec<f64> = y.iter().map(|v| v + 3.290277).collect();
    let data = prepare(&Record::new(t, u, y).unwrap(), &Preprocess::default()).unwrap();
    let id = fit_one(Structure::P2D, &data);
    let Plant::P2D { kp, tp1, tp2, td } = plant_of(&id) else {
        panic!("not P2D")
    };
    assert!(rel(kp, 21.635) < 1e-6, "Kp {kp}");
    assert!(rel(tp1 + tp2, 7.23) < 1e-6, "Tp1 + Tp2 = {}", tp1 + tp2);
    assert!(rel(tp1 * tp2, 7.733) < 1e-6, "Tp1 Tp2 = {}", tp1 * tp2);
    assert!((td - 0.15).abs() < 1e-6, "Td {td}");
    // docs/model.md section 1: T1 ~ 5.925, T2 ~ 1.305.
    assert!(
        (tp1 - 5.925).abs() < 1e-3 && (tp2 - 1.305).abs() < 1e-3,
        "{tp1} {tp2}"
    );
    assert!(id.winner().stats.fit_percent > 99.99);
}

#[test]
fn mean_removal_estimates_the_level() {
    let c = StepCase {
        ts: 0.1,
        n: 300,
        k_step: 20,
        u0: 1.0,
        amp: 4.0,
        y0: -7.0,
        gain: 2.5,
        delay: 0.37,
        noise: 0.0,
        seed: 0,
    };
    let rec = c.record(h_p1d(1.3));
    let pp = Preprocess {
        offset: Offset::Mean,
        ..Preprocess::default()
    };
    let data = prepare(&rec, &pp).unwrap();
    let id = fit_one(Structure::P1D, &data);
    let Plant::P1D { kp, tp1, td } = plant_of(&id) else {
        panic!("not P1D")
    };
    assert!(
        rel(kp, 2.5) < 1e-6 && rel(tp1, 1.3) < 1e-6 && (td - 0.37).abs() < 1e-6,
        "{kp} {tp1} {td}"
    );
    // The level is the mean-removed rest: y0 - mean(y) - Kp (u0 - mean(u)).
    let identify::Model::Process {
        level: Some(level), ..
    } = &id.winner().model
    else {
        panic!("no level")
    };
    let want = (-7.0 - data.y_offset) - 2.5 * (1.0 - data.u_offset);
    assert!((level - want).abs() < 1e-6, "level {level} vs {want}");
}

#[test]
fn detrend_removes_a_drift_seen_before_the_step() {
    let c = StepCase {
        ts: 0.1,
        n: 300,
        k_step: 30,
        u0: 0.0,
        amp: 1.0,
        y0: 2.0,
        gain: 3.0,
        delay: 0.25,
        noise: 0.0,
        seed: 0,
    };
    let mut rec = c.record(h_p2d(1.5, 0.4));
    for (y, t) in rec.y.iter_mut().zip(&rec.t) {
        *y += 0.05 * t;
    }
    let plain = fit_one(
        Structure::P2D,
        &prepare(&rec, &Preprocess::default()).unwrap(),
    );
    let pp = Preprocess {
        detrend: true,
        ..Preprocess::default()
    };
    let id = fit_one(Structure::P2D, &prepare(&rec, &pp).unwrap());
    let Plant::P2D { kp, tp1, tp2, td } = plant_of(&id) else {
        panic!("not P2D")
    };
    assert!(
        rel(kp, 3.0) < 1e-4 && rel(tp1, 1.5) < 1e-4 && rel(tp2, 0.4) < 1e-4,
        "{kp} {tp1} {tp2}"
    );
    assert!((td - 0.25).abs() < 1e-4, "{td}");
    // Without it the drift (1.5 over the record, half the step) spoils the gain.
    let Plant::P2D { kp: k_plain, .. } = plant_of(&plain) else {
        panic!()
    };
    assert!(rel(k_plain, 3.0) > 0.1, "{k_plain}");
}

#[test]
fn zero_phase_lowpass_keeps_the_model() {
    // Filtering input and output with the same zero-phase filter keeps y = G u; with 3 % noise
    // the filtered fit is still accurate and the delay is not shifted by the filter.
    let c = StepCase {
        ts: 0.05,
        n: 600,
        k_step: 20,
        u0: 0.0,
        amp: 2.0,
        y0: 1.0,
        gain: 1.5,
        delay: 0.42,
        noise: 0.03,
        seed: 21,
    };
    let rec = c.record(h_p1d(1.0));
    let pp = Preprocess {
        lowpass: Some(Lowpass {
            cutoff_hz: 2.0,
            order: 2,
        }),
        ..Preprocess::default()
    };
    let data = prepare(&rec, &pp).unwrap();
    let id = fit_one(Structure::P1D, &data);
    let Plant::P1D { kp, tp1, td } = plant_of(&id) else {
        panic!("not P1D")
    };
    eprintln!("lowpass P1D: {kp} {tp1} {td}");
    assert!(rel(kp, 1.5) < 0.02 && rel(tp1, 1.0) < 0.02, "{kp} {tp1}");
    assert!((td - 0.42).abs() < 0.2 * c.ts, "{td}");
}

#[test]
fn window_cuts_the_record() {
    let c = StepCase {
        ts: 0.1,
        n: 400,
        k_step: 100,
        u0: 0.0,
        amp: 1.0,
        y0: 0.0,
        gain: 2.0,
        delay: 0.3,
        noise: 0.0,
        seed: 0,
    };
    let rec = c.record(h_p1d(0.8));
    // The record starts at 12.5 s and steps at 22.5 s; keep 20 .. 40 s.
    let pp = Preprocess {
        from: Some(19.95),
        to: Some(40.05),
        ..Preprocess::default()
    };
    let data = prepare(&rec, &pp).unwrap();
    assert_eq!(data.len(), 201);
    assert_eq!(data.first_change, 25);
    let Plant::P1D { kp, tp1, td } = plant_of(&fit_one(Structure::P1D, &data)) else {
        panic!()
    };
    assert!(rel(kp, 2.0) < 1e-6 && rel(tp1, 0.8) < 1e-6 && (td - 0.3).abs() < 1e-6);
}

/// y[k] = 1.5 y[k-1] - 0.7 y[k-2] + u[k-1] + 0.5 u[k-2] + e[k] driven by a random +-1 input.
fn arx_data(n: usize, noise: f64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Pcg64::seed_from_u64(5);
    let u: Vec<f64> = (0..n)
        .map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 })
        .collect();
    let e = normals(6, n);
    let mut y = vec![0.0; n];
    for k in 0..n {
        let at = |v: &[f64], j: isize| if j < 0 { 0.0 } else { v[j as usize] };
        let k = k as isize;
        y[k as usize] = 1.5 * at(&y, k - 1) - 0.7 * at(&y, k - 2)
            + at(&u, k - 1)
            + 0.5 * at(&u, k - 2)
            + noise * e[k as usize];
    }
    (u, y)
}

const ARX_TRUE: ([f64; 2], [f64; 2]) = ([-1.5, 0.7], [1.0, 0.5]);

#[test]
fn arx_recovers_exact_coefficients_without_noise() {
    let (u, y) = arx_data(200, 0.0);
    let m = arx::fit(
        &u,
        &y,
        ArxOrders {
            na: 2,
            nb: 2,
            nk: 1,
        },
        1.0,
    )
    .unwrap();
    for (got, want) in
        m.a.iter()
            .chain(&m.b)
            .zip(ARX_TRUE.0.iter().chain(&ARX_TRUE.1))
    {
        assert!((got - want).abs() < 1e-10, "{got} vs {want}");
    }
    // The simulation reproduces the data: fit 100 %.
    let f = report::fit_percent(&y, &m.simulate(&u, 0.0));
    assert!(f > 100.0 - 1e-8, "{f}");
}

#[test]
fn arx_within_two_percent_with_noise_and_order_search() {
    // Equation-error noise (the ARX model's own e[k], 5 % of the output's spread): least squares
    // is consistent for it.
    let (u, y) = arx_data(3000, 0.25);
    let m = arx::fit(
        &u,
        &y,
        ArxOrders {
            na: 2,
            nb: 2,
            nk: 1,
        },
        1.0,
    )
    .unwrap();
    for (got, want) in
        m.a.iter()
            .chain(&m.b)
            .zip(ARX_TRUE.0.iter().chain(&ARX_TRUE.1))
    {
        assert!(rel(*got, *want) < 0.02, "{got} vs {want}");
    }
    // delayest's ARX[2 2 nk] finds nk = 1 (nk = 0 puts a zero coefficient first and misses
    // u[k-2]; nk = 2 misses u[k-1]); every lower order leaves structure in the residuals: AIC
    // picks [2 2 1].
    let range = ArxSearch {
        na: 1..=2,
        nb: 1..=2,
        nk: 0..=2,
    };
    let r = arx::search(&u, &y, &range, 1.0).unwrap();
    assert_eq!(r.delays.len(), 3);
    assert_eq!(r.tried.len(), 4);
    assert_eq!(
        r.model.orders,
        ArxOrders {
            na: 2,
            nb: 2,
            nk: 1
        }
    );
}

#[test]
fn arx_fit_percent_by_hand() {
    // y[k] = 0.5 y[k-1] + u[k-1] from rest, u = 1: yhat = 0, 1, 1.5, 1.75.
    let m = Arx {
        orders: ArxOrders {
            na: 1,
            nb: 1,
            nk: 1,
        },
        a: vec![-0.5],
        b: vec![1.0],
        ts: 1.0,
    };
    let u = [1.0; 4];
    let yhat = m.simulate(&u, 0.0);
    assert_eq!(yhat, vec![0.0, 1.0, 1.5, 1.75]);
    // y - yhat = 0, 0, -0.1, 0.05; mean(y) = 1.05, sum (y - mean)^2 = 1.79.
    let y = [0.0, 1.0, 1.4, 1.8];
    let want = 100.0 * (1.0 - 0.0125f64.sqrt() / 1.79f64.sqrt());
    let got = report::fit_percent(&y, &yhat);
    assert!(
        (got - want).abs() < 1e-12 && (got - 91.643_45).abs() < 1e-4,
        "{got}"
    );
}

#[test]
fn arx_in_the_model_table_of_a_step() {
    // The step response of a sampled P1D is exactly ARX[1 1 nk]: y[k] = e^{-Ts/T} y[k-1] +
    // K (1 - e^{-Ts/T}) u[k-nk] with nk = L / Ts + 1 when the delay is whole samples.
    let c = StepCase {
        ts: 0.1,
        n: 200,
        k_step: 10,
        u0: 0.0,
        amp: 1.0,
        y0: 0.5,
        gain: 2.0,
        delay: 0.3,
        noise: 0.0,
        seed: 0,
    };
    let data = prepare(&c.record(h_p1d(0.5)), &Preprocess::default()).unwrap();
    let opts = Options {
        models: vec![ModelChoice::Arx],
        arx: ArxSearch {
            na: 1..=1,
            nb: 1..=1,
            nk: 0..=5,
        },
        ..Options::default()
    };
    let id = identify::identify(&data, &opts).unwrap();
    let identify::Model::Arx(m) = &id.winner().model else {
        panic!()
    };
    let p = (-0.1f64 / 0.5).exp();
    assert_eq!(m.orders.nk, 4);
    assert!(
        (m.a[0] + p).abs() < 1e-9 && (m.b[0] - 2.0 * (1.0 - p)).abs() < 1e-9,
        "{:?}",
        m
    );
    assert!(id.winner().stats.fit_percent > 99.999);
}

fn load(text: &str, opts: &LoadOptions) -> String {
    read_csv(text.as_bytes(), "test.csv", opts)
        .unwrap_err()
        .to_string()
}

#[test]
fn bad_files_give_a_clear_error() {
    let o = LoadOptions::default();
    assert!(load("", &o).contains("empty file"), "{}", load("", &o));
    assert!(load("t,u,y\n", &o).contains("no data rows"));
    assert!(load("t,u,y\n0,1,2\n", &o).contains("1 data row"));
    let e = load("t,u,y\n0,0,0\n0.1,1,0\n0.2,1,x\n", &o);
    assert!(
        e.contains("line 4") && e.contains("column 'y'") && e.contains("'x'"),
        "{e}"
    );
    let e = load("t,u,y\n0,0,0\n0.1,NaN,0\n0.2,1,1\n", &o);
    assert!(e.contains("line 3") && e.contains("column 'u'"), "{e}");
    let e = load("t,u,y\n0,0,0\n0.1,1,0\n0.1,1,1\n", &o);
    assert!(
        e.contains("line 4") && e.contains("does not increase"),
        "{e}"
    );
    let e = load("t,u,y\n0,0,0\n0.1,1,0\n0.3,1,1\n0.4,1,1\n", &o);
    assert!(e.contains("line 4") && e.contains("nonuniform"), "{e}");
    let e = load("t,u,y\n0,0,0\n0.1,1\n", &o);
    assert!(e.contains("line 3"), "{e}");
    let named = LoadOptions {
        output: Some("angle".into()),
        ..LoadOptions::default()
    };
    let e = load("t,u,y\n0,0,0\n0.1,1,0\n0.2,1,1\n", &named);
    assert!(
        e.contains("no column 'angle'") && e.contains("t, u, y"),
        "{e}"
    );
    let e = load("t,u\n0,0\n0.1,1\n0.2,1\n", &o);
    assert!(e.contains("no output column"), "{e}");
    // The paper's Table 1 layout: a sample index needs --ts.
    let e = load(
        "sample,torque_nm,knee_angle_deg\n0,10,3.29\n1,10,3.30\n2,10,3.31\n",
        &o,
    );
    assert!(e.contains("'sample'") && e.contains("--ts"), "{e}");
}

#[test]
fn table1_layout_loads_and_its_constant_input_is_refused() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/table1_step_fragment.csv"
    ))
    .unwrap();
    let o = LoadOptions {
        ts: Some(0.01),
        ..LoadOptions::default()
    };
    let rec = read_csv(text.as_bytes(), "table1", &o).unwrap();
    assert_eq!(rec.len(), 22);
    assert_eq!(rec.input_name, "torque_nm");
    assert!((rec.ts - 0.01).abs() < 1e-15 && (rec.y[21] - 3.375631).abs() < 1e-12);
    // Every row of the fragment is at 10 N m: no step to identify from.
    let e = prepare(&rec, &Preprocess::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("torque_nm") && e.contains("constant"), "{e}");
}

#[test]
fn empty_window_is_refused() {
    let rec = Record::new(
        vec![0.0, 0.1, 0.2, 0.3],
        vec![0.0, 1.0, 1.0, 1.0],
        vec![0.0, 0.0, 0.5, 0.7],
    )
    .unwrap();
    let pp = Preprocess {
        from: Some(5.0),
        to: Some(6.0),
        ..Preprocess::default()
    };
    let e = prepare(&rec, &pp).unwrap_err().to_string();
    assert!(e.contains("--from/--to") && e.contains("0 sample"), "{e}");
}

// ---- the binary -------------------------------------------------------------------------------

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
}

fn write_tmp(dir: &tempfile::TempDir, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.path().join(name);
    std::fs::write(&p, text).unwrap();
    p
}

fn step_csv() -> String {
    let c = StepCase {
        ts: 0.1,
        n: 250,
        k_step: 10,
        u0: 0.0,
        amp: 10.0,
        y0: 3.29,
        gain: 21.635 / 10.0,
        delay: 0.15,
        noise: 0.002,
        seed: 3,
    };
    let rec = c.record(h_p2d(2.0, 0.5));
    let mut s = String::from("time_s,torque_nm,knee_angle_deg\n");
    for i in 0..rec.len() {
        s.push_str(&format!("{},{},{}\n", rec.t[i], rec.u[i], rec.y[i]));
    }
    s
}

#[test]
fn cli_identify_writes_a_plant_that_loads() {
    let dir = tempfile::tempdir().unwrap();
    let csv = write_tmp(&dir, "step.csv", &step_csv());
    let out = dir.path().join("model.json");
    let plot = dir.path().join("fit.svg");
    let run = bin()
        .args(["identify"])
        .arg(&csv)
        .args([
            "--models",
            "P1D,P2D,ARX",
            "--arx",
            "1:2,1:2,0:3",
            "--json",
            "--out",
        ])
        .arg(&out)
        .arg("--plot")
        .arg(&plot)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&run.stdout).unwrap();
    assert_eq!(report["models"].as_array().unwrap().len(), 3);
    assert_eq!(report["winner"], "P2D");
    let plant = ibl_gpu::io::config::load_plant(&out).unwrap();
    // The file holds exactly the reported winner.
    let winner = report["models"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["winner"] == true)
        .unwrap();
    assert_eq!(serde_json::to_value(&plant).unwrap(), winner["plant"]);
    let Plant::P2D { kp, tp1, tp2, td } = plant else {
        panic!("{plant:?}")
    };
    assert!(
        rel(kp, 2.1635) < 0.01
            && rel(tp1, 2.0) < 0.05
            && rel(tp2, 0.5) < 0.1
            && (td - 0.15).abs() < 0.05
    );
    let svg = std::fs::read_to_string(&plot).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("Residuals"));
}

#[test]
fn cli_bad_input_exits_2_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases: Vec<(&str, String, Vec<&str>, &str)> = vec![
        ("empty.csv", String::new(), vec![], "empty file"),
        ("one.csv", "t,u,y\n0,1,2\n".into(), vec![], "1 data row"),
        (
            "text.csv",
            "t,u,y\n0,0,0\n0.1,1,oops\n0.2,1,1\n".into(),
            vec![],
            "line 3",
        ),
        (
            "nan.csv",
            "t,u,y\n0,0,0\n0.1,1,nan\n0.2,1,1\n".into(),
            vec![],
            "line 3",
        ),
        (
            "back.csv",
            "t,u,y\n0,0,0\n0.2,1,0\n0.1,1,1\n".into(),
            vec![],
            "does not increase",
        ),
        (
            "missing.csv",
            "t,u,y\n0,0,0\n0.1,1,0\n0.2,1,1\n".into(),
            vec!["--output-col", "angle"],
            "no column 'angle'",
        ),
        (
            "flat.csv",
            "t,u,y\n0,1,0\n0.1,1,0\n0.2,1,1\n".into(),
            vec![],
            "constant",
        ),
        (
            "window.csv",
            step_csv(),
            vec!["--from", "100", "--to", "200"],
            "--from/--to",
        ),
    ];
    for (name, text, extra, needle) in cases {
        let p = write_tmp(&dir, name, &text);
        let run = bin().arg("identify").arg(&p).args(&extra).output().unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{name}: {stderr}");
        assert!(!stderr.contains("panicked"), "{name}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{name}: {stderr}");
        assert!(stderr.contains(needle), "{name}: {stderr}");
    }
    let run = bin()
        .args(["identify", "/nonexistent/x.csv"])
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2));
}

#[test]
fn search_settings_are_validated() {
    let rec = Record::new(
        vec![0.0, 0.1, 0.2, 0.3],
        vec![0.0, 1.0, 1.0, 1.0],
        vec![0.0, 0.0, 0.5, 0.7],
    )
    .unwrap();
    let data = prepare(&rec, &Preprocess::default()).unwrap();
    let opts = Options {
        search: Search {
            candidates: 0,
            ..Search::default()
        },
        ..Options::default()
    };
    assert!(identify::identify(&data, &opts).is_err());
    // Four samples are too few for every model (P1D has 4 parameters with the level, and a
    // model needs twice as many samples): each is skipped with a note, and then nothing is left.
    let e = identify::identify(&data, &Options::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("too few for any"), "{e}");
    // Eight samples carry P1D (and P1DZ with its 5 parameters needs 10): the rest is noted.
    let n = 8;
    let rec = Record::new(
        (0..n).map(|k| k as f64 * 0.1).collect(),
        (0..n).map(|k| if k > 0 { 1.0 } else { 0.0 }).collect(),
        (0..n).map(|k| 1.0 - (-0.5 * k as f64).exp()).collect(),
    )
    .unwrap();
    let data8 = prepare(&rec, &Preprocess::default()).unwrap();
    let id = identify::identify(&data8, &Options::default()).unwrap();
    assert_eq!(id.models.len(), 1, "{:?}", id.notes);
    assert_eq!(id.models[0].name, "P1D");
    assert!(
        id.notes.iter().any(|n| n.contains("ARX skipped"))
            && id.notes.iter().any(|n| n.contains("P1DZ has 5 parameters")),
        "{:?}",
        id.notes
    );
    let only_p3d = Options {
        models: vec![ModelChoice::Process(Structure::P3D)],
        ..Options::default()
    };
    let e = identify::identify(&data8, &only_p3d)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("P3D has 6 parameters") && e.contains("too few"),
        "{e}"
    );
    let arx_only = Options {
        models: vec![ModelChoice::Arx],
        ..Options::default()
    };
    let e = identify::identify(&data, &arx_only)
        .unwrap_err()
        .to_string();
    assert!(e.contains("too few"), "{e}");
    assert!("1:4,0,1".parse::<ArxSearch>().is_err());
    assert!("3:1,1,1".parse::<ArxSearch>().is_err());
    assert_eq!("2,2,1".parse::<ArxSearch>().unwrap().na, 2..=2);
    assert!(identify::parse_models("P2D,foo").is_err());
}
