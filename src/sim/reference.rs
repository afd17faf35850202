//! Setpoints known in advance (the gait curve, a step, an eased lead-in) and the feedforward that
//! inverts the delay-free plant model along them; both the drive and gait tracking use them.
//!
//! Feedforward: with y = G0(s) e^{-Ls} u, the input that makes y = r is u(t) = (G0^{-1} r)(t + L),
//! i.e. num(d/dt) u = den(d/dt) r(t + L). For a numerator of degree 0 (the paper's model) that is
//! u(t) = (den(d/dt) r)(t + L) / K, computed analytically from the spline's derivatives. A numerator
//! with zeros is split into a polynomial part (derivatives again) plus a strictly proper filter of
//! r, integrated from rest. The zero-order hold applies u\[k\] over [t_k, t_k + Ts), so sample k
//! holds the inverse's average over that interval, previewed by L (one more Ts in the Liu loop
//! order, where u\[k\] is computed a sample early). Averages rather than point samples: the
//! spline's r'' has a kink at every knot, and point samples of it alias (sample and knot spacings
//! beat) into a slow drift of the slow plant; averages are exact for the derivative terms and
//! leave an O(Ts^2 r'') output error.

use nalgebra::DVector;

use crate::error::{Error, Result};
use crate::plant::discretise::{DelayMode, split_delay};
use crate::plant::model::TransferFunction;
use crate::sim::gait::GaitReference;

/// A setpoint known in advance with its first three time derivatives.
pub trait Reference {
    /// r(t), r'(t), r''(t), r'''(t) for t >= 0 (s).
    fn derivatives(&self, t: f64) -> [f64; 4];
}

impl Reference for GaitReference {
    fn derivatives(&self, t: f64) -> [f64; 4] {
        self.at(t)
    }
}

/// r(t) = amplitude for t >= 0: the core's step, as a tracking reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub amplitude: f64,
}

impl Reference for Step {
    fn derivatives(&self, _t: f64) -> [f64; 4] {
        [self.amplitude, 0.0, 0.0, 0.0]
    }
}

/// `inner` times a C3 smoothstep s(t) that is 0 up to `start` and 1 from `end` on: a reference
/// that starts at rest (value and three derivatives zero), so that a plant at rest can follow
/// it exactly once its delay has passed.
pub struct LeadIn<'a> {
    pub inner: &'a dyn Reference,
    pub start: f64,
    pub end: f64,
}

/// s, s', s'', s''' of the degree-7 smoothstep 35 x^4 - 84 x^5 + 70 x^6 - 20 x^7 on [0, 1].
fn smoothstep7(x: f64) -> [f64; 4] {
    if x <= 0.0 {
        return [0.0; 4];
    }
    if x >= 1.0 {
        return [1.0, 0.0, 0.0, 0.0];
    }
    let y = 1.0 - x;
    [
        x.powi(4) * (35.0 - 84.0 * x + 70.0 * x * x - 20.0 * x.powi(3)),
        140.0 * (x * y).powi(3),
        420.0 * (x * y).powi(2) * (1.0 - 2.0 * x),
        840.0 * x * y * (5.0 * x * x - 5.0 * x + 1.0),
    ]
}

impl Reference for LeadIn<'_> {
    fn derivatives(&self, t: f64) -> [f64; 4] {
        if t >= self.end {
            return self.inner.derivatives(t);
        }
        if t <= self.start {
            return [0.0; 4];
        }
        let d = self.end - self.start;
        let s = smoothstep7((t - self.start) / d);
        let s = [s[0], s[1] / d, s[2] / (d * d), s[3] / (d * d * d)];
        let r = self.inner.derivatives(t);
        // Leibniz rule up to the third derivative.
        [
            s[0] * r[0],
            s[1] * r[0] + s[0] * r[1],
            s[2] * r[0] + 2.0 * s[1] * r[1] + s[0] * r[2],
            s[3] * r[0] + 3.0 * s[2] * r[1] + 3.0 * s[1] * r[2] + s[0] * r[3],
        ]
    }
}

/// The delay as the sampled plant sees it under `mode`.
pub fn effective_delay(delay: f64, ts: f64, mode: DelayMode) -> f64 {
    match mode {
        DelayMode::Drop => 0.0,
        DelayMode::Exact => delay,
        DelayMode::Truncate => split_delay(delay, ts).0 as f64 * ts,
    }
}

/// Descending-power polynomial division: (quotient, remainder), remainder of lower degree.
fn poly_div(num: &[f64], den: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let mut r = num.to_vec();
    let dn = den.len();
    if r.len() < dn {
        return (vec![0.0], r);
    }
    let mut q = vec![0.0; r.len() - dn + 1];
    for i in 0..q.len() {
        let c = r[i] / den[0];
        q[i] = c;
        for j in 0..dn {
            r[i + j] -= c * den[j];
        }
    }
    let rem = r[q.len()..].to_vec();
    (q, rem)
}

/// Average of r over [a, b] by two-point Gauss-Legendre on two halves: exact for a cubic, and
/// for a C2 spline straddling a knot off by O(jump in r''' times (b - a)^4) only.
fn mean_value(r: &dyn Reference, a: f64, b: f64) -> f64 {
    let g = 0.5 / 3f64.sqrt();
    let h = 0.5 * (b - a);
    let mut acc = 0.0;
    for half in [a, a + h] {
        let m = half + 0.5 * h;
        acc += r.derivatives(m - g * h)[0] + r.derivatives(m + g * h)[0];
    }
    0.25 * acc
}

/// Averages of r, r', r'', r''' over [a, b]; the derivatives' exactly (differences of the
/// lower derivative).
fn means(r: &dyn Reference, a: f64, b: f64) -> [f64; 4] {
    let (da, db) = (r.derivatives(a), r.derivatives(b));
    let h = b - a;
    [
        mean_value(r, a, b),
        (db[0] - da[0]) / h,
        (db[1] - da[1]) / h,
        (db[2] - da[2]) / h,
    ]
}

/// u_k = the average of (G0^{-1} r)(t + preview) over the hold interval t_k <= t < t_k + ts,
/// k = 0..horizon-1, where G0 is `tf` without its delay (see the module comment). Fails for a
/// relative degree above 3 (the spline has no bounded fourth derivative) and for zeros in the
/// closed right half-plane (unstable inverse).
pub fn inverse_feedforward(
    tf: &TransferFunction,
    r: &dyn Reference,
    preview: f64,
    ts: f64,
    horizon: usize,
) -> Result<Vec<f64>> {
    let n = tf.order();
    let full = tf.numerator();
    let lead = full.iter().position(|&c| c != 0.0).unwrap_or(n);
    let num: Vec<f64> = full[lead..].to_vec();
    let m = num.len() - 1;
    if n - m > 3 {
        return Err(Error::invalid(
            "feedforward",
            format!(
                "the plant's relative degree is {}: its inverse needs derivative {} of the reference, \
                 but a cubic spline has bounded derivatives up to the 3rd only",
                n - m,
                n - m
            ),
        ));
    }
    let mut den = vec![1.0];
    den.extend_from_slice(&tf.den);
    let (q, rem) = poly_div(&den, &num);
    // q(D) r: q has degree n - m <= 3; the coefficient of D^j is q[len-1-j].
    let poly = |d: &[f64; 4]| -> f64 {
        q.iter()
            .rev()
            .enumerate()
            .map(|(j, &c)| c * d[j])
            .sum::<f64>()
    };
    let cells = (0..horizon).map(|k| {
        let a = k as f64 * ts + preview;
        (a, a + ts)
    });
    let scale = rem.iter().fold(0.0f64, |a, c| a.max(c.abs()));
    let den_scale = den.iter().fold(0.0f64, |a, c| a.max(c.abs()));
    if m == 0 || scale <= 1e-14 * den_scale {
        return Ok(cells.map(|(a, b)| poly(&means(r, a, b))).collect());
    }
    // The strictly proper part rem(s)/num(s), stepped from rest at reference time 0, with one more
    // state integrating its output for the cell averages.
    let filt = TransferFunction::new(&rem, &num, 0.0)?.state_space();
    let eig = filt.a.clone().complex_eigenvalues();
    if let Some(z) = eig.iter().find(|z| z.re >= 0.0) {
        return Err(Error::invalid(
            "feedforward",
            format!(
                "the model has a zero at s = {:.6}{:+.6}i, not in the open left half-plane: \
                 its inverse is unstable (use a minimum-phase model or no feedforward)",
                z.re, z.im
            ),
        ));
    }
    let nf = filt.a.nrows();
    let fastest = eig.iter().fold(0.0f64, |a, z| a.max(z.norm()));
    let f = |z: &DVector<f64>, t: f64| {
        let x = z.rows(0, nf);
        let mut dz = DVector::zeros(nf + 1);
        dz.rows_mut(0, nf)
            .copy_from(&(&filt.a * x + &filt.b * r.derivatives(t)[0]));
        dz[nf] = filt.c.dot(&x);
        dz
    };
    let rk4 = |z: &mut DVector<f64>, t0: f64, t1: f64| {
        let steps = ((t1 - t0) * fastest / 0.1).ceil().max(8.0) as usize;
        let h = (t1 - t0) / steps as f64;
        for i in 0..steps {
            let t = t0 + i as f64 * h;
            let k1 = f(z, t);
            let k2 = f(&(&*z + &k1 * (h / 2.0)), t + h / 2.0);
            let k3 = f(&(&*z + &k2 * (h / 2.0)), t + h / 2.0);
            let k4 = f(&(&*z + &k3 * h), t + h);
            *z += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
        }
    };
    let mut z = DVector::zeros(nf + 1);
    if preview > 0.0 {
        rk4(&mut z, 0.0, preview);
    }
    let mut out = Vec::with_capacity(horizon);
    for (a, b) in cells {
        let before = z[nf];
        rk4(&mut z, a, b);
        out.push(poly(&means(r, a, b)) + (z[nf] - before) / (b - a));
    }
    Ok(out)
}
