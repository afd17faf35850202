//! `identify` on records as labs make them: any input (PRBS, chirps), the files labs write (CSV
//! dialects, MATLAB MAT-files), validation data, residual tests, MATLAB's ARX, biproper models
//! in the simulators, and bad data through the real binary.
//!
//! The records are generated independently of the identifier: each model is written as a sum of
//! first-order complex modes (its partial fractions), and each mode is stepped over a held input
//! by its closed-form exact solution, with the delay split into whole samples and a fraction.
//! The least-squares fits the identifier is compared with are written here too (variable
//! projection and a Levenberg-Marquardt loop of this file's own).

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use nalgebra::{Complex, DMatrix, DVector};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use ibl_gpu::identify::{
    self, ArxOrders, ArxSearch, LoadOptions, ModelChoice, Options, Prepared, Preprocess, Record,
    Structure, Validation, arx, prepare, process, report, resid,
};
use ibl_gpu::io::table::{self, Format};
use ibl_gpu::plant::discretise::{DelayMode, discretise};
use ibl_gpu::plant::model::Plant;
use ibl_gpu::sim::sim64;

use super::util::run_cli;

type C = Complex<f64>;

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

/// A model's denominator: real lags, or the underdamped pair Tw^2 s^2 + 2 zeta Tw s + 1.
#[derive(Debug, Clone)]
enum Den {
    Lags(Vec<f64>),
    Under(f64, f64),
}

/// Poles p_i and residues R_i of 1 / D(s) (D(0) = 1): 1 / D(s) = sum R_i / (s - p_i).
fn modes(d: &Den) -> Vec<(C, C)> {
    let (poles, lead): (Vec<C>, f64) = match d {
        Den::Lags(t) => (
            t.iter().map(|ti| C::new(-1.0 / ti, 0.0)).collect(),
            t.iter().product(),
        ),
        Den::Under(tw, z) => {
            let w = (1.0 - z * z).sqrt();
            (
                vec![C::new(-z / tw, w / tw), C::new(-z / tw, -w / tw)],
                tw * tw,
            )
        }
    };
    poles
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let prod = poles
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .fold(C::new(lead, 0.0), |acc, (_, &q)| acc * (p - q));
            (p, C::new(1.0, 0.0) / prod)
        })
        .collect()
}

/// The unit-gain response to the held input `u` at rest at `u[0]` before t = 0, delayed by
/// `delay`: u[0] + sum_i R_i x_i with x_i' = p_i x_i + (u(t - L) - u[0]), each mode stepped over
/// a sample by its closed form (input a for the first tau of the interval, then b).
fn response(d: &Den, delay: f64, ts: f64, u: &[f64]) -> Vec<f64> {
    let m = modes(d);
    let ratio = delay / ts;
    let dd = if (ratio - ratio.round()).abs() < 1e-9 {
        ratio.round()
    } else {
        ratio.floor()
    };
    let tau = (delay - dd * ts).max(0.0);
    let dd = dd as isize;
    let v = |j: isize| if j < 0 { 0.0 } else { u[j as usize] - u[0] };
    let coef: Vec<(C, C, C)> = m
        .iter()
        .map(|&(p, _)| {
            let e = (p * ts).exp();
            let er = (p * (ts - tau)).exp();
            (e, (e - er) / p, (er - 1.0) / p)
        })
        .collect();
    let mut x = vec![C::new(0.0, 0.0); m.len()];
    let mut out = Vec::with_capacity(u.len());
    for k in 0..u.len() as isize {
        let s: C = x.iter().zip(&m).map(|(xi, (_, r))| xi * r).sum();
        out.push(u[0] + s.re);
        let (a, b) = (v(k - dd - 1), v(k - dd));
        for (xi, (e, ca, cb)) in x.iter_mut().zip(&coef) {
            *xi = *e * *xi + *ca * a + *cb * b;
        }
    }
    out
}

/// Nonlinear parameters of a structure: ln of each lag (or ln Tw, ln zeta), then the delay.
fn den_of(s: Structure, theta: &[f64]) -> Den {
    match s {
        Structure::P2DU => Den::Under(theta[0].exp(), theta[1].exp()),
        _ => Den::Lags(theta[..theta.len() - 1].iter().map(|v| v.exp()).collect()),
    }
}

/// y ~ K s(theta) + c: the least-squares K, c and the residuals.
fn projected(s: Structure, theta: &[f64], ts: f64, u: &[f64], y: &[f64]) -> (f64, f64, Vec<f64>) {
    let delay = theta[theta.len() - 1];
    let r = response(&den_of(s, theta), delay, ts, u);
    let n = y.len() as f64;
    let (sr, sy) = (r.iter().sum::<f64>(), y.iter().sum::<f64>());
    let srr: f64 = r.iter().map(|v| v * v).sum();
    let sry: f64 = r.iter().zip(y).map(|(a, b)| a * b).sum();
    let k = (n * sry - sr * sy) / (n * srr - sr * sr);
    let c = (sy - k * sr) / n;
    let res = y.iter().zip(&r).map(|(yi, ri)| yi - k * ri - c).collect();
    (k, c, res)
}

/// This file's own Levenberg-Marquardt on the projected residuals, from `theta0`.
fn independent_fit(s: Structure, theta0: &[f64], ts: f64, u: &[f64], y: &[f64]) -> (Vec<f64>, f64) {
    let sse = |th: &[f64]| -> f64 { projected(s, th, ts, u, y).2.iter().map(|v| v * v).sum() };
    let mut theta = theta0.to_vec();
    let mut cost = sse(&theta);
    let mut lambda = 1e-3;
    let p = theta.len();
    for _ in 0..300 {
        let r0 = DVector::from_vec(projected(s, &theta, ts, u, y).2);
        let mut jac = DMatrix::zeros(y.len(), p);
        for j in 0..p {
            let h = 1e-6 * theta[j].abs().max(0.1);
            let mut hi = theta.clone();
            let mut lo = theta.clone();
            hi[j] += h;
            lo[j] -= h;
            let rp = DVector::from_vec(projected(s, &hi, ts, u, y).2);
            let rm = DVector::from_vec(projected(s, &lo, ts, u, y).2);
            jac.set_column(j, &((rp - rm) / (2.0 * h)));
        }
        let jtj = jac.transpose() * &jac;
        let g = jac.transpose() * &r0;
        let mut improved = false;
        for _ in 0..20 {
            let mut a = jtj.clone();
            for i in 0..p {
                a[(i, i)] *= 1.0 + lambda;
            }
            let Some(step) = a.lu().solve(&(-&g)) else {
                lambda *= 10.0;
                continue;
            };
            let cand: Vec<f64> = theta.iter().zip(step.iter()).map(|(t, d)| t + d).collect();
            let c = sse(&cand);
            if c < cost {
                let done = (cost - c) <= 1e-15 * cost;
                theta = cand;
                cost = c;
                lambda = (lambda / 10.0).max(1e-12);
                improved = !done;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    let (k, _, _) = projected(s, &theta, ts, u, y);
    (theta, k)
}

/// Held PRBS: `rest` samples at the rest level `u0`, then bits of +-amp around it, each held
/// `hold` samples.
fn prbs(n: usize, rest: usize, hold: usize, u0: f64, amp: f64, seed: u64) -> Vec<f64> {
    let mut rng = Pcg64::seed_from_u64(seed);
    let mut level = u0;
    (0..n)
        .map(|k| {
            if k >= rest && (k - rest).is_multiple_of(hold) {
                level = if rng.random::<bool>() {
                    u0 + amp
                } else {
                    u0 - amp
                };
            }
            level
        })
        .collect()
}

/// Held linear chirp from 0.01 Hz to `f1`, starting (as a cosine, so with a jump) after `rest`
/// samples at the rest level `u0`.
fn chirp(n: usize, rest: usize, ts: f64, u0: f64, amp: f64, f1: f64) -> Vec<f64> {
    let f0 = 0.01;
    let span = (n - rest) as f64 * ts;
    (0..n)
        .map(|k| {
            if k < rest {
                u0
            } else {
                let t = (k - rest) as f64 * ts;
                u0 + amp * (2.0 * PI * (f0 * t + (f1 - f0) * t * t / (2.0 * span))).cos()
            }
        })
        .collect()
}

/// A record of `den` with gain `k` and `delay` driven by `u`, offset by y0, with white noise of
/// 1 % of the output's standard deviation.
fn lab_record(den: &Den, k: f64, delay: f64, ts: f64, u: &[f64], seed: u64) -> Record {
    let clean: Vec<f64> = response(den, delay, ts, u)
        .iter()
        .map(|v| -4.0 + k * v)
        .collect();
    let mean = clean.iter().sum::<f64>() / clean.len() as f64;
    let sd = (clean.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / clean.len() as f64).sqrt();
    let e = normals(seed, u.len());
    let y: Vec<f64> = clean
        .iter()
        .zip(&e)
        .map(|(c, n)| c + 0.01 * sd * n)
        .collect();
    let t: Vec<f64> = (0..u.len()).map(|i| i as f64 * ts).collect();
    Record::new(t, u.to_vec(), y).unwrap()
}

fn fit(s: Structure, data: &Prepared) -> identify::Identification {
    let opts = Options {
        models: vec![ModelChoice::Process(s)],
        ..Options::default()
    };
    identify::identify(data, &opts).unwrap()
}

/// (gain, nonlinear parameters in the independent fit's coordinates) of a fitted plant.
fn coordinates(p: &Plant) -> (f64, Vec<f64>) {
    match *p {
        Plant::P1D { kp, tp1, td } => (kp, vec![tp1.ln(), td]),
        Plant::P2D { kp, tp1, tp2, td } => (kp, vec![tp1.ln(), tp2.ln(), td]),
        Plant::P3D {
            kp,
            tp1,
            tp2,
            tp3,
            td,
        } => (kp, vec![tp1.ln(), tp2.ln(), tp3.ln(), td]),
        Plant::P2DU { kp, tw, zeta, td } => (kp, vec![tw.ln(), zeta.ln(), td]),
        _ => panic!("{p:?}"),
    }
}

#[test]
fn any_input_reaches_the_independent_least_squares_fit() {
    let ts = 0.1;
    let n = 1200;
    let cases: [(Structure, Den, f64, f64); 4] = [
        (Structure::P1D, Den::Lags(vec![1.3]), 2.5, 0.37),
        (Structure::P2D, Den::Lags(vec![2.0, 0.45]), -0.8, 0.234),
        (Structure::P2DU, Den::Under(0.8, 0.35), 1.7, 0.55),
        (Structure::P3D, Den::Lags(vec![1.5, 0.6, 0.25]), 1.2, 0.33),
    ];
    for (ci, (s, den, k, delay)) in cases.iter().enumerate() {
        let inputs = [
            ("PRBS", prbs(n, 10, 4, 1.5, 1.0, 40 + ci as u64)),
            ("chirp", chirp(n, 10, ts, 1.5, 1.0, 1.5)),
        ];
        for (name, u) in inputs {
            let rec = lab_record(den, *k, *delay, ts, &u, 50 + ci as u64);
            let data = prepare(&rec, &Preprocess::default()).unwrap();
            let id = fit(*s, &data);
            let plant = id.chosen_plant().unwrap().1.clone();
            let (k_lib, th_lib) = coordinates(&plant);
            // The independent fit, started at the truth.
            let truth: Vec<f64> = match den {
                Den::Lags(t) => t.iter().map(|v| v.ln()).chain([*delay]).collect(),
                Den::Under(tw, z) => vec![tw.ln(), z.ln(), *delay],
            };
            let (th, k_ind) = independent_fit(*s, &truth, ts, &rec.u, &rec.y);
            let mut th_sorted = th.clone();
            if *s != Structure::P2DU {
                let nl = th.len() - 1;
                th_sorted[..nl].sort_by(|a, b| b.total_cmp(a));
            }
            eprintln!("{s} {name}: library {plant:?}; independent K {k_ind} {th_sorted:?}");
            assert!(
                ((k_lib - k_ind) / k_ind).abs() < 1e-7,
                "{s} {name}: K {k_lib} vs {k_ind}"
            );
            let nl = th.len() - 1;
            for j in 0..nl {
                assert!(
                    (th_lib[j] - th_sorted[j]).abs() < 1e-7,
                    "{s} {name}: parameter {j}: {} vs {}",
                    th_lib[j].exp(),
                    th_sorted[j].exp()
                );
            }
            let dd = (th_lib[nl] - th_sorted[nl]).abs() / ts;
            assert!(
                dd < 0.2,
                "{s} {name}: delay {} vs {}",
                th_lib[nl],
                th_sorted[nl]
            );
            assert!(
                dd < 1e-5,
                "{s} {name}: delay {} vs {}",
                th_lib[nl],
                th_sorted[nl]
            );
            // And the fit explains the data down to the noise.
            assert!(id.winner().stats.fit_percent > 95.0, "{s} {name}");
        }
    }
}

#[test]
fn the_fit_simulates_through_the_simulators_sampling() {
    // The fit's fast search kernel and the shared simulator (the plant's realisation, its exact
    // sampling, sim64's open loop) give the same output: the reported SSE is that of the model
    // output the shared simulator produces, to rounding.
    let ts = 0.1;
    let u = prbs(600, 10, 3, 0.0, 1.0, 7);
    for (s, den) in [
        (Structure::P2D, Den::Lags(vec![1.2, 0.3])),
        (Structure::P1DZ, Den::Lags(vec![0.9])),
        (Structure::P2DZ, Den::Lags(vec![1.1, 0.4])),
    ] {
        let rec = lab_record(&den, 2.0, 0.26, ts, &u, 9);
        let data = prepare(&rec, &Preprocess::default()).unwrap();
        let f = process::fit(s, &data, &identify::Search::default()).unwrap();
        let shared: Vec<f64> = {
            let ss = f.plant.state_space().unwrap();
            let p = discretise(&ss, ts, DelayMode::Exact).unwrap();
            sim64::open_loop(&p, &data.u, data.u_init)
                .iter()
                .map(|v| v + f.level.unwrap())
                .collect()
        };
        let sse: f64 = data
            .y
            .iter()
            .zip(&shared)
            .map(|(a, b)| (a - b).powi(2))
            .sum();
        assert!(
            ((sse - f.sse) / f.sse).abs() < 1e-9,
            "{s}: {sse} vs {}",
            f.sse
        );
        assert_eq!(shared, f.yhat, "{s}");
    }
}

/// y[k] = 1.5 y[k-1] - 0.7 y[k-2] + u[k-3] + 0.5 u[k-4] + e[k] (MATLAB's own `arx` example with
/// nk = 3) for a random +-1 input and white equation noise.
fn arx223(n: usize, sigma: f64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Pcg64::seed_from_u64(77);
    let u: Vec<f64> = (0..n)
        .map(|_| if rng.random::<bool>() { 1.0 } else { -1.0 })
        .collect();
    let e = normals(78, n);
    let mut y = vec![0.0; n];
    let at = |v: &[f64], j: isize| if j < 0 { 0.0 } else { v[j as usize] };
    for k in 0..n {
        let ki = k as isize;
        y[k] = 1.5 * at(&y, ki - 1) - 0.7 * at(&y, ki - 2)
            + at(&u, ki - 3)
            + 0.5 * at(&u, ki - 4)
            + sigma * e[k];
    }
    (u, y)
}

#[test]
fn arx_is_the_normal_equations_solution_without_intercept() {
    let (u, y) = arx223(2000, 0.2);
    let orders = ArxOrders {
        na: 2,
        nb: 2,
        nk: 3,
    };
    let m = arx::fit(&u, &y, orders, 1.0).unwrap();
    // The normal equations over the rows whose regressors are all measured, k >= 4, with the
    // regressors [-y[k-1], -y[k-2], u[k-3], u[k-4]] and no constant column.
    let rows: Vec<usize> = (4..y.len()).collect();
    let phi = DMatrix::from_fn(rows.len(), 4, |r, c| {
        let k = rows[r];
        match c {
            0 => -y[k - 1],
            1 => -y[k - 2],
            2 => u[k - 3],
            _ => u[k - 4],
        }
    });
    let rhs = DVector::from_iterator(rows.len(), rows.iter().map(|&k| y[k]));
    let theta = (phi.transpose() * &phi)
        .lu()
        .solve(&(phi.transpose() * rhs))
        .unwrap();
    let got: Vec<f64> = m.a.iter().chain(&m.b).copied().collect();
    assert_eq!(got.len(), 4, "no intercept: na + nb parameters only");
    for (g, w) in got.iter().zip(theta.iter()) {
        assert!((g - w).abs() < 1e-9, "{got:?} vs {theta:?}");
    }
    // No intercept: a constant added to y is not absorbed by a constant term.
    let shifted: Vec<f64> = y.iter().map(|v| v + 5.0).collect();
    let ms = arx::fit(&u, &shifted, orders, 1.0).unwrap();
    assert!((ms.a[0] - m.a[0]).abs() > 1e-6, "{:?} vs {:?}", ms.a, m.a);
    let json = report::arx_json(&m);
    assert_eq!(json["A"].as_array().unwrap().len(), 3);
    assert_eq!(json["B"].as_array().unwrap().len(), 5, "nk zeros then b");
    assert!(json.get("c").is_none());
    // delayest (ARX[2 2 nk] for nk = 0..6) finds the delay 3, AIC the orders [2 2].
    let r = arx::search(
        &u,
        &y,
        &ArxSearch {
            na: 1..=3,
            nb: 1..=3,
            nk: 0..=6,
        },
        1.0,
    )
    .unwrap();
    assert_eq!(r.model.orders.nk, 3, "{:?}", r.delays);
    assert_eq!(r.delays.len(), 7);
    // AIC keeps the true structure: the chosen orders contain it, and every order that lacks a
    // pole or a zero of it scores worse.
    assert!(
        r.model.orders.na >= 2 && r.model.orders.nb >= 2,
        "{:?}",
        r.model.orders
    );
    let chosen = r
        .tried
        .iter()
        .find(|c| c.orders == r.model.orders)
        .unwrap()
        .aic;
    for c in r
        .tried
        .iter()
        .filter(|c| c.orders.na < 2 || c.orders.nb < 2)
    {
        assert!(c.aic > chosen + 10.0, "{c:?} against {chosen}");
    }
    // The same search with na capped at 2 says the order sits on the edge of the range.
    let capped = arx::search(
        &u,
        &y,
        &ArxSearch {
            na: 1..=2,
            nb: 1..=3,
            nk: 0..=6,
        },
        1.0,
    )
    .unwrap();
    assert!(
        capped.notes.iter().any(|n| n.contains("na = 2 is the top")),
        "{:?}",
        capped.notes
    );
}

// ---- files -------------------------------------------------------------------------------------

/// A MATLAB Level 5 MAT-file (uncompressed) of double column vectors, written from the format
/// specification (MathWorks, "MAT-File Format", R2014a: 128-byte header, miMATRIX elements with
/// array flags, dimensions, name and real part, each sub-element padded to 8 bytes).
fn mat_file(vars: &[(&str, &[f64])]) -> Vec<u8> {
    fn sub(out: &mut Vec<u8>, ty: u32, bytes: &[u8]) {
        out.extend(ty.to_le_bytes());
        out.extend((bytes.len() as u32).to_le_bytes());
        out.extend(bytes);
        while !out.len().is_multiple_of(8) {
            out.push(0);
        }
    }
    let mut out = b"MATLAB 5.0 MAT-file, written by the ibl-gpu test suite".to_vec();
    out.resize(116, b' ');
    out.extend([0u8; 8]);
    out.extend(0x0100u16.to_le_bytes());
    out.extend(*b"IM");
    for (name, data) in vars {
        let mut body = Vec::new();
        sub(
            &mut body,
            6,
            &[6u32.to_le_bytes(), 0u32.to_le_bytes()].concat(),
        ); // double
        sub(
            &mut body,
            5,
            &[(data.len() as i32).to_le_bytes(), 1i32.to_le_bytes()].concat(),
        );
        sub(&mut body, 1, name.as_bytes());
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        sub(&mut body, 9, &bytes);
        out.extend(14u32.to_le_bytes());
        out.extend((body.len() as u32).to_le_bytes());
        out.extend(body);
    }
    out
}

fn write(dir: &Path, name: &str, bytes: impl AsRef<[u8]>) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// The rows of (t, u, y) joined by `sep`, numbers in shortest round-trip form.
fn rows(rec: &Record, sep: &str, decimal_comma: bool) -> String {
    let num = |v: f64| {
        let s = format!("{v}");
        if decimal_comma {
            s.replace('.', ",")
        } else {
            s
        }
    };
    (0..rec.len())
        .map(|i| {
            format!(
                "{}{sep}{}{sep}{}\n",
                num(rec.t[i]),
                num(rec.u[i]),
                num(rec.y[i])
            )
        })
        .collect()
}

fn demo_record() -> Record {
    let ts = 0.1;
    let u = prbs(400, 8, 3, 0.5, 2.0, 3);
    lab_record(&Den::Lags(vec![1.4, 0.35]), 1.9, 0.27, ts, &u, 4)
}

#[test]
fn every_file_layout_gives_the_same_model_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let rec = demo_record();
    let files = [
        write(
            dir.path(),
            "comma.csv",
            format!("t,u,y\n{}", rows(&rec, ",", false)),
        ),
        write(
            dir.path(),
            "semicolon.csv",
            format!(
                "# exported with decimal commas\nt;u;y\n{}",
                rows(&rec, ";", true)
            ),
        ),
        write(
            dir.path(),
            "tab.txt",
            format!("t\tu\ty\n{}", rows(&rec, "\t", true)),
        ),
        write(
            dir.path(),
            "spaces.dat",
            format!("t u y\n{}", rows(&rec, "  ", false)),
        ),
        write(dir.path(), "headerless.csv", rows(&rec, ",", false)),
        write(
            dir.path(),
            "record.mat",
            mat_file(&[("t", &rec.t), ("u", &rec.u), ("y", &rec.y)]),
        ),
    ];
    let opts = Options {
        models: identify::parse_models("P2D,ARX").unwrap(),
        arx: "2,2,0:5".parse().unwrap(),
        ..Options::default()
    };
    let mut first: Option<(Vec<f64>, Vec<f64>, String)> = None;
    for f in &files {
        let loaded = identify::load(f, &LoadOptions::default()).unwrap();
        assert_eq!(
            (&loaded.t, &loaded.u, &loaded.y),
            (&rec.t, &rec.u, &rec.y),
            "{}",
            f.display()
        );
        let data = prepare(&loaded, &Preprocess::default()).unwrap();
        let id = identify::identify(&data, &opts).unwrap();
        let models: Vec<String> = id
            .models
            .iter()
            .map(|m| report::parameters(m, &data).replace(&data.input_name, "u"))
            .collect();
        let got = (
            id.models[0].yhat.clone(),
            id.models[1].yhat.clone(),
            format!("{:?} {:?}", id.models[0].model, id.models[1].model),
        );
        match &first {
            None => first = Some(got),
            Some(want) => assert_eq!(&got, want, "{}: {models:?}", f.display()),
        }
    }
}

#[test]
fn headerless_files_keep_their_first_row_and_refuse_names() {
    let rec = demo_record();
    let text = rows(&rec, ";", true);
    let got = identify::read_csv(text.as_bytes(), "x", &LoadOptions::default()).unwrap();
    assert_eq!(got.len(), rec.len(), "no row taken for a header");
    assert_eq!(got.input_name, "column 2");
    // By position they can be named, by name not.
    let by_pos = LoadOptions {
        time: Some("1".into()),
        input: Some("3".into()),
        output: Some("2".into()),
        ..LoadOptions::default()
    };
    let swapped = identify::read_csv(text.as_bytes(), "x", &by_pos).unwrap();
    assert_eq!(swapped.u, rec.y);
    let named = LoadOptions {
        input: Some("torque".into()),
        ..LoadOptions::default()
    };
    let e = identify::read_csv(text.as_bytes(), "x", &named)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("has no header") && e.contains("--input-col"),
        "{e}"
    );
    // --no-header on a file whose first line is names: that line is refused as data.
    let forced = LoadOptions {
        format: Format {
            no_header: true,
            ..Format::default()
        },
        ..LoadOptions::default()
    };
    let e = identify::read_csv(format!("t;u;y\n{text}").as_bytes(), "x", &forced)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("line 1") && e.contains("'t' is not a number"),
        "{e}"
    );
}

#[test]
fn mat_files_pick_variables_by_name_or_take_ts() {
    let rec = demo_record();
    let dir = tempfile::tempdir().unwrap();
    let f = write(
        dir.path(),
        "named.mat",
        mat_file(&[("torque", &rec.u), ("angle", &rec.y), ("other", &[1.0])]),
    );
    let e = identify::load(&f, &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("no time vector") && e.contains("--ts"), "{e}");
    let o = LoadOptions {
        input: Some("torque".into()),
        output: Some("angle".into()),
        ts: Some(0.1),
        ..LoadOptions::default()
    };
    let got = identify::load(&f, &o).unwrap();
    assert_eq!((got.u, got.y), (rec.u.clone(), rec.y.clone()));
    assert_eq!(got.input_name, "torque");
    assert!((got.ts - 0.1).abs() < 1e-15);
    let o = LoadOptions {
        input: Some("torque".into()),
        output: Some("other".into()),
        ts: Some(0.1),
        ..LoadOptions::default()
    };
    let e = identify::load(&f, &o).unwrap_err().to_string();
    assert!(e.contains("'torque' has 400 elements and 'other' 1"), "{e}");
    let o = LoadOptions {
        input: Some("force".into()),
        ts: Some(0.1),
        ..LoadOptions::default()
    };
    let e = identify::load(&f, &o).unwrap_err().to_string();
    assert!(
        e.contains("no numeric variable 'force'") && e.contains("torque (400x1)"),
        "{e}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Any table of finite numbers, written with any delimiter, decimal mark and header, reads
    /// back exactly.
    #[test]
    fn tables_read_back_exactly(
        cells in prop::collection::vec(prop::collection::vec(-1e6f64..1e6, 3), 1..30),
        delim in 0usize..4,
        decimal_comma in any::<bool>(),
        header in any::<bool>(),
    ) {
        let sep = ["\t", ";", ",", " "][delim];
        let dc = decimal_comma && sep != ",";
        let mut text = String::new();
        if header {
            text.push_str(&["a", "b", "c"].join(sep));
            text.push('\n');
        }
        for row in &cells {
            let f: Vec<String> = row
                .iter()
                .map(|v| {
                    let s = format!("{v}");
                    if dc { s.replace('.', ",") } else { s }
                })
                .collect();
            text.push_str(&f.join(sep));
            text.push('\n');
        }
        let t = table::read_str(&text, "p", &Format::default(), &mut |l| Ok((0..l.width).collect()))
            .unwrap();
        prop_assert_eq!(t.names.is_some(), header);
        for (c, col) in t.columns.iter().enumerate() {
            let want: Vec<f64> = cells.iter().map(|r| r[c]).collect();
            prop_assert_eq!(col, &want);
        }
    }
}

// ---- validation and residuals ------------------------------------------------------------------

fn p2d_prbs(n: usize, seed: u64) -> Prepared {
    let u = prbs(n, 10, 4, 1.0, 1.0, seed);
    let rec = lab_record(&Den::Lags(vec![1.5, 0.4]), 2.0, 0.25, 0.1, &u, seed + 1);
    prepare(&rec, &Preprocess::default()).unwrap()
}

#[test]
fn split_validation_estimates_on_the_head_and_runs_on_across_the_split() {
    let data = p2d_prbs(1000, 21);
    let opts = Options {
        models: identify::parse_models("P1D,P2D").unwrap(),
        ..Options::default()
    };
    let id = identify::identify_with(&data, Validation::Split(0.7), &opts).unwrap();
    assert_eq!(id.estimation_samples, 700);
    assert!(id.chosen_on_validation);
    // The estimation saw the first 700 samples only.
    let head = identify::identify(&data.head(700).unwrap(), &opts).unwrap();
    for (a, b) in id.models.iter().zip(&head.models) {
        assert_eq!(format!("{:?}", a.model), format!("{:?}", b.model));
    }
    // On the validation part the model continues the simulation of the whole record.
    for m in &id.models {
        let identify::Model::Process { plant, level } = &m.model else {
            panic!()
        };
        let whole = process::simulate(plant, data.ts, &data.u, data.u_init).unwrap();
        let tail: Vec<f64> = whole[700..].iter().map(|v| v + level.unwrap()).collect();
        let v = m.validation.as_ref().unwrap();
        assert_eq!(v.yhat, tail);
        let fit = report::fit_percent(&data.y[700..], &tail);
        assert_eq!(v.stats.fit_percent, fit);
    }
    assert_eq!(id.winner().name, "P2D");
    assert!(id.winner().validation.as_ref().unwrap().stats.fit_percent > 95.0);
}

#[test]
fn a_second_experiment_validates_with_its_own_level() {
    let data = p2d_prbs(800, 31);
    // Another input realisation, another rest level and output offset.
    let u = prbs(600, 10, 5, -2.0, 0.7, 33);
    let mut rec = lab_record(&Den::Lags(vec![1.5, 0.4]), 2.0, 0.25, 0.1, &u, 34);
    for y in &mut rec.y {
        *y += 11.0;
    }
    let val = prepare(&rec, &Preprocess::default()).unwrap();
    let opts = Options {
        models: identify::parse_models("P1D,P2D").unwrap(),
        ..Options::default()
    };
    let id = identify::identify_with(&data, Validation::Data(&val), &opts).unwrap();
    assert_eq!(id.winner().name, "P2D");
    let v = id.winner().validation.as_ref().unwrap();
    assert!(v.stats.fit_percent > 95.0, "{}", v.stats.fit_percent);
    assert_eq!(v.stats.samples, 600);
    assert!(v.level.is_some());
    // A validation record at another sample time is refused.
    let mut other = val.clone();
    other.ts = 0.05;
    let e = identify::identify_with(&data, Validation::Data(&other), &opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("must agree"), "{e}");
}

#[test]
fn white_residuals_pass_and_a_wrong_order_fails() {
    let data = p2d_prbs(1500, 41);
    let opts = Options {
        models: identify::parse_models("P1D,P2D").unwrap(),
        ..Options::default()
    };
    let id = identify::identify(&data, &opts).unwrap();
    let r = |name: &str| {
        id.models
            .iter()
            .find(|m| m.name == name)
            .unwrap()
            .residuals
            .clone()
            .unwrap()
    };
    let good = r("P2D");
    assert!(good.pass(), "{good:?}");
    assert_eq!(good.lags, 25);
    assert_eq!(good.autocorrelation.len(), 26);
    assert!((good.auto_band - 2.5758293035489 / (1500f64).sqrt()).abs() < 1e-12);
    let bad = r("P1D");
    assert!(!bad.whiteness.pass, "{bad:?}");
    // ARX: the true orders pass, one pole too few fails.
    let (u, y) = arx223(1500, 0.2);
    for (orders, white) in [
        (
            ArxOrders {
                na: 2,
                nb: 2,
                nk: 3,
            },
            true,
        ),
        (
            ArxOrders {
                na: 1,
                nb: 2,
                nk: 3,
            },
            false,
        ),
    ] {
        let m = arx::fit(&u, &y, orders, 1.0).unwrap();
        let e = m.residuals(&u, &y);
        let a = resid::analyse(&e, &u[orders.first_row()..], 25).unwrap();
        assert_eq!(a.pass(), white, "{orders:?}: {a:?}");
    }
}

#[test]
fn ljung_box_by_hand() {
    // e = (1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1): mean 0, r(1) = -11/12, r(2) = 10/12, r(3) =
    // -9/12 (sum over N - tau products of +-1, divided by N), so with M = 3 (N / 4):
    // Q = N (N + 2) (r1^2 / 11 + r2^2 / 10 + r3^2 / 9) = 168 (0.0763889 + 0.0694444 + 0.0625)
    //   = 35.0; chi-square(3) upper tail of 35.0 is 1.2e-7.
    let e: Vec<f64> = (0..12)
        .map(|k| if k % 2 == 0 { 1.0 } else { -1.0 })
        .collect();
    let u: Vec<f64> = (0..12).map(|k| k as f64).collect();
    let a = resid::analyse(&e, &u, 25).unwrap();
    assert_eq!(a.lags, 3);
    let want = 168.0
        * ((11.0f64 / 12.0).powi(2) / 11.0
            + (10.0f64 / 12.0).powi(2) / 10.0
            + (9.0f64 / 12.0).powi(2) / 9.0);
    assert!(
        (a.whiteness.statistic - want).abs() < 1e-9,
        "{}",
        a.whiteness.statistic
    );
    assert!((want - 35.0).abs() < 1e-9);
    assert!(a.whiteness.p_value < 1e-6 && !a.whiteness.pass);
}

// ---- biproper models in the simulators ---------------------------------------------------------

#[test]
fn biproper_p1dz_is_sampled_just_before_the_input_changes() {
    // Kp (1 + Tz s) / (T s + 1) e^{-L s} to a unit step at t = 0: Kp (1 - (1 - Tz / T) e^{-(t - L)
    // / T}) for t > L, and 0 up to L (the sample at t = L sees the input from the left).
    let (kp, tz, t1) = (2.0, 0.3, 0.8);
    for (ts, td) in [(0.1, 0.25), (0.1, 0.3), (0.05, 0.0)] {
        let p = Plant::P1DZ {
            kp,
            tp1: t1,
            tz,
            td,
        };
        let d = discretise(&p.state_space().unwrap(), ts, DelayMode::Exact).unwrap();
        assert_eq!(d.order(), 2, "the feedthrough is one more state");
        let y = sim64::open_loop(&d, &[1.0; 40], 0.0);
        for (k, yk) in y.iter().enumerate() {
            let t = k as f64 * ts - td;
            let want = if t > 1e-12 {
                kp * (1.0 - (1.0 - tz / t1) * (-t / t1).exp())
            } else {
                0.0
            };
            assert!(
                (yk - want).abs() < 1e-12,
                "Ts {ts} Td {td} k {k}: {yk} vs {want}"
            );
        }
        // The rest at a nonzero input is the DC gain times it.
        let rest = sim64::open_loop(&d, &[3.0; 5], 3.0);
        assert!(rest.iter().all(|v| (v - 6.0).abs() < 1e-12), "{rest:?}");
    }
    // A transfer-function plant must still be strictly proper.
    assert!(
        Plant::Tf {
            num: vec![1.0, 1.0],
            den: vec![1.0, 2.0],
            delay: 0.1
        }
        .state_space()
        .is_err()
    );
}

#[test]
fn identified_models_load_into_the_simulators_and_arx_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let rec = demo_record();
    let csv = write(
        dir.path(),
        "r.csv",
        format!("t,u,y\n{}", rows(&rec, ",", false)),
    );
    let out = dir.path().join("models");
    let (code, _, err) = run_cli(&[
        "identify",
        csv.to_str().unwrap(),
        "--models",
        "P1DZ,P2D,ARX",
        "--arx",
        "2,2,0:4",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    for name in ["P1DZ", "P2D", "ARX"] {
        assert!(out.join(format!("{name}.json")).is_file(), "{name}");
    }
    let p1dz = out.join("P1DZ.json");
    assert!(matches!(
        ibl_gpu::io::config::load_plant(&p1dz).unwrap(),
        Plant::P1DZ { .. }
    ));
    let (code, stdout, err) = run_cli(&[
        "simulate",
        "--plant",
        p1dz.to_str().unwrap(),
        "--kp",
        "0.2",
        "--ki",
        "0.1",
        "--kd",
        "0",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(v["cost"].as_f64().is_some_and(f64::is_finite), "{stdout}");
    // The f32 kernel (tune) runs on it too.
    let (code, _, err) = run_cli(&[
        "tune",
        "--plant",
        p1dz.to_str().unwrap(),
        "--pop",
        "64",
        "--generations",
        "3",
        "--device",
        "cpu",
    ]);
    assert_eq!(code, 0, "{err}");
    let arx_file = out.join("ARX.json");
    let (code, _, err) = run_cli(&["simulate", "--plant", arx_file.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains("discrete-time model"), "{err}");
}

// ---- bad data through the binary ---------------------------------------------------------------

#[test]
fn bad_data_is_one_line_exit_2_and_nothing_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let rec = demo_record();
    let good = rows(&rec, ",", false);
    let sparse = d.join("huge.csv");
    std::fs::File::create(&sparse)
        .unwrap()
        .set_len(3 << 29)
        .unwrap();
    let mut cases: Vec<(PathBuf, Vec<&str>, &str)> = vec![
        (
            write(
                d,
                "flat_u.csv",
                "t,u,y\n0,1,0\n0.1,1,0.5\n0.2,1,1\n0.3,1,1\n",
            ),
            vec![],
            "no excitation",
        ),
        (
            write(d, "flat_y.csv", "t,u,y\n0,0,2\n0.1,1,2\n0.2,1,2\n0.3,1,2\n"),
            vec![],
            "no response",
        ),
        (
            write(
                d,
                "few.csv",
                "t,u,y\n0,0,0\n0.1,1,0\n0.2,1,0.5\n0.3,1,0.8\n0.4,1,0.9\n",
            ),
            vec!["--models", "P3D"],
            "too few",
        ),
        (
            write(d, "back.csv", "t,u,y\n0,0,0\n0.2,1,0\n0.1,1,1\n0.3,1,1\n"),
            vec![],
            "does not increase",
        ),
        (
            write(d, "nan.csv", "t;u;y\n0;0;0\n0,1;1;NaN\n0,2;1;1\n"),
            vec![],
            "not a finite number",
        ),
        (
            write(d, "hole.csv", "t,u,y\n0,0,0\n0.1,,1\n0.2,1,1\n"),
            vec![],
            "empty cell",
        ),
        (
            write(d, "mixed.csv", "time,1,2\n0,0,0\n0.1,1,1\n"),
            vec![],
            "some fields are numbers",
        ),
        (
            write(d, "marks.csv", "t;u;y\n0;0;0,5\n0.1;1;1\n0.2;1;1\n"),
            vec![],
            "decimal",
        ),
        (
            write(d, "named.csv", good.clone()),
            vec!["--output-col", "angle"],
            "has no header",
        ),
        (
            write(d, "utf16.csv", [0xffu8, 0xfe, b't', 0, b',', 0]),
            vec![],
            "UTF-16",
        ),
        (
            write(d, "line.csv", "1,".repeat(600_000)),
            vec![],
            "longer than",
        ),
        (sparse, vec![], "limit for a data file"),
        (
            write(d, "novar.mat", mat_file(&[("t", &rec.t), ("y", &rec.y)])),
            vec![],
            "no numeric variable u or input",
        ),
        (
            write(d, "v73.mat", {
                let mut b = b"MATLAB 7.3 MAT-file, Platform: x".to_vec();
                b.resize(512, 0);
                b
            }),
            vec![],
            "-v7",
        ),
        (
            write(d, "split.csv", good.clone()),
            vec!["--split", "1.5"],
            "--split",
        ),
        (
            write(d, "val.csv", good.clone()),
            vec!["--validate", "/nonexistent/v.csv"],
            "/nonexistent/v.csv",
        ),
        (
            write(d, "ext.csv", good.clone()),
            vec!["--plot", "PLOTDIR/f.pdf"],
            ".svg or .png",
        ),
    ];
    let file_out = write(d, "taken", "x");
    cases.push((
        write(d, "outfile.csv", good.clone()),
        vec!["--out", file_out.to_str().unwrap()],
        "is a file",
    ));
    for (file, extra, needle) in &cases {
        let out = d.join("out_models");
        let plot = d.join("fit.svg");
        let mut args = vec!["identify", file.to_str().unwrap()];
        args.extend(extra.iter().copied());
        let default_outputs = !extra.iter().any(|a| *a == "--out" || *a == "--plot");
        if default_outputs {
            args.extend([
                "--out",
                out.to_str().unwrap(),
                "--plot",
                plot.to_str().unwrap(),
            ]);
        }
        let (code, stdout, err) = run_cli(&args);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(err.len() < 400, "{args:?}: a long message: {err}");
        assert!(stdout.is_empty(), "{args:?}: {stdout}");
        assert!(
            !out.exists() && !plot.exists(),
            "{args:?}: an output was written"
        );
    }
    assert_eq!(std::fs::read_to_string(&file_out).unwrap(), "x");
}

// ---- the README ---------------------------------------------------------------------------------

#[test]
fn readme_identify_commands_run_as_written() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let mut in_code = false;
    let mut commands: Vec<Vec<String>> = Vec::new();
    for line in readme.lines() {
        if line.trim_start().starts_with("```") {
            in_code = !in_code;
            continue;
        }
        let cmd = line.split(" # ").next().unwrap_or("").trim();
        let uses_identify = cmd.starts_with("ibl-gpu identify")
            || cmd.contains("--plant model.json")
            || cmd.contains("models/");
        if in_code && uses_identify {
            commands.push(cmd.split_whitespace().skip(1).map(String::from).collect());
        }
    }
    assert!(commands.len() >= 4, "{commands:?}");
    let dir = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(root.join("data"), dir.path().join("data")).unwrap();
    for args in &commands {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
            .args(args)
            .current_dir(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The step record gives back the paper's model within its noise, and P2D wins.
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("model.json")).unwrap())
            .unwrap();
    assert_eq!(v["structure"], "P2D");
    let kp = v["plant"]["Kp"].as_f64().unwrap();
    assert!((kp - 21.635).abs() < 0.2, "{kp}");
}

#[test]
fn the_f32_kernel_steps_a_biproper_plant_like_the_f64_reference() {
    use ibl_gpu::control::controller::{Controller, Gains};
    use ibl_gpu::control::objective::Objective;
    use ibl_gpu::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem, costs_f64};
    use ibl_gpu::sim::scenario::{Scenario, Setpoint};
    for td in [0.25, 0.3, 0.0] {
        let plant = Plant::P1DZ {
            kp: 2.0,
            tp1: 0.8,
            tz: 0.3,
            td,
        };
        let sc = Scenario::new(
            &plant,
            0.1,
            DelayMode::Exact,
            100,
            Controller::default(),
            Setpoint::Step { amplitude: 1.0 },
            Objective::default(),
        )
        .unwrap();
        let mut rng = Pcg64::seed_from_u64(5);
        let gains: Vec<Gains> = (0..64)
            .map(|_| {
                Gains::new(
                    rng.random_range(0.0..1.0),
                    rng.random_range(0.0..0.05),
                    rng.random_range(0.0..0.5),
                )
            })
            .collect();
        let problem = Problem::single(sc);
        let mut f32s = vec![0.0f32; gains.len()];
        CpuEvaluator::new(&problem)
            .evaluate(&Population::from_gains(&gains), &mut f32s)
            .unwrap();
        let f64s = costs_f64(&problem, &gains);
        for (i, (a, b)) in f32s.iter().zip(&f64s).enumerate() {
            let rel = (*a as f64 - b).abs() / b.abs().max(1.0);
            // docs/model.md section 4: J may jump by w3 Ts where the first in-band sample moves.
            let edge = ((*a as f64 - b).abs() - 2.0 * 0.1).abs() < 1e-3;
            assert!(rel < 1e-4 || edge, "Td {td}, gains {i}: f32 {a} vs f64 {b}");
        }
    }
}
