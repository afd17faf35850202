//! Closed-loop stability of the sampled loop from its frequency response: the Nyquist criterion
//! with the open-loop poles counted.
//!
//! With L strictly proper, 1 + L = P_cl / P_ol with P_cl (the closed-loop characteristic
//! polynomial) and P_ol of the same degree. Take m open-loop poles at z = 1 (the integrator when
//! ki != 0, and the plant's own integrators) out: H(z) = (z - 1)^m (1 + L(z)) is finite and
//! real at z = 1 and at z = -1. By the argument principle over the unit circle, and conjugate
//! symmetry, the loop is stable (every zero of P_cl inside) exactly when
//!
//! ```text
//! arg H(e^{j pi}) - arg H(1)  =  pi (m + P),
//! ```
//!
//! the change taken continuously over 0 <= theta <= pi, P the open-loop poles outside the unit
//! circle (the plant's unstable ones; the PID's are at 0, 1 and Tf/(Tf+Ts)). H(1) is known in
//! closed form (below), so no indentation around z = 1 is needed. A plant pole on the unit circle
//! away from 1 leaves the criterion undefined.
//!
//! H(1): without integral action and plant integrator, 1 + kp G(1); with integral action
//! ki Ts G~(1); with plant integrators only, kp G~(1); G~ = (z - 1)^{m_p} G. Only its sign
//! matters for the count.

use std::f64::consts::PI;

use serde::Serialize;

use crate::control::controller::Gains;
use crate::freq::response::{C64, LoopModel, z_minus_one};
use crate::sim::scenario::Scenario;

/// A plant eigenvalue mu of Phi with |mu - 1| below this is an integrator (exactly 1 in theory).
const INTEGRATOR_TOL: f64 = 1e-9;

/// The open-loop facts the count needs, from the sampled plant.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OpenLoop {
    /// Plant poles at z = 1 (continuous poles at s = 0).
    pub integrators: usize,
    /// Plant poles outside the unit circle.
    pub unstable: usize,
    /// Plant poles on the unit circle away from z = 1 (undamped oscillators): no count then.
    pub on_circle: usize,
    /// G(1), or G~(1) = lim (z-1)^{m_p} G(z) with integrators (its sign exact, its value to
    /// about 1e-7 relative).
    pub g1: f64,
    /// |ln mu| / Ts of the slowest plant pole not at 1 (rad/s), if any.
    pub slowest_pole_rad_s: Option<f64>,
}

/// Counts the plant's poles and finds G(1) (or G~(1)).
pub fn open_loop(sc: &Scenario) -> OpenLoop {
    let p = &sc.plant;
    let n = p.order();
    let mut integrators = 0;
    let mut unstable = 0;
    let mut on_circle = 0;
    let mut slowest: Option<f64> = None;
    for mu in p.phi.complex_eigenvalues().iter() {
        let r = mu.norm();
        if (mu - 1.0).norm() < INTEGRATOR_TOL {
            integrators += 1;
            continue;
        }
        if (r - 1.0).abs() < 1e-12 {
            on_circle += 1;
        } else if r > 1.0 {
            unstable += 1;
        }
        let rate = mu.ln().norm() / p.ts;
        slowest = Some(slowest.map_or(rate, |s: f64| s.min(rate)));
    }
    // (z - 1)^{m_p} G(z) at z = 1 + eps, real: exact for m_p = 0 (eps = 0), else within
    // eps / (distance to the other poles) of the limit.
    let eps = if integrators == 0 { 0.0 } else { 1e-7 };
    let z = 1.0 + eps;
    let m = nalgebra::DMatrix::identity(n, n) * z - &p.phi;
    let rhs = &p.gamma_a / z + &p.gamma_b;
    let g = m
        .lu()
        .solve(&rhs)
        .map(|x| p.c.dot(&x) * z.powi(-(p.d as i32)))
        .unwrap_or(f64::NAN);
    OpenLoop {
        integrators,
        unstable,
        on_circle,
        g1: g * eps.powi(integrators as i32),
        slowest_pole_rad_s: slowest,
    }
}

impl OpenLoop {
    /// m: the loop's poles at z = 1 for these gains.
    pub fn poles_at_one(&self, g: Gains) -> usize {
        self.integrators + usize::from(g.ki != 0.0)
    }

    /// H(1) (see the module text); 0 means a closed-loop pole at z = 1.
    pub fn h1(&self, g: Gains, ts: f64) -> f64 {
        if g.ki != 0.0 {
            g.ki * ts * self.g1
        } else if self.integrators == 0 {
            1.0 + g.kp * self.g1
        } else {
            g.kp * self.g1
        }
    }
}

/// The result of the count.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Nyquist {
    pub stable: bool,
    /// The continuous change of arg H over 0 <= theta <= pi, in half turns (pi).
    pub half_turns: i64,
    /// What stability needs: m + P.
    pub expected_half_turns: i64,
}

/// +1 when the chord from `a` to `b` crosses the negative real axis downwards (arg, taken
/// continuously, passes pi), -1 upwards, else 0. The crossing point a.re - a.im (b.re - a.re) /
/// (b.im - a.im) is negative exactly when the cross product has the sign tested.
pub fn crossing(a: C64, b: C64) -> i64 {
    let cross = a.re * b.im - a.im * b.re;
    if a.im >= 0.0 && b.im < 0.0 && cross > 0.0 {
        1
    } else if a.im < 0.0 && b.im >= 0.0 && cross < 0.0 {
        -1
    } else {
        0
    }
}

/// The chord from `a` to `b` turns by less than pi/4 about 0.
fn small_turn(a: C64, b: C64) -> bool {
    let dot = a.re * b.re + a.im * b.im;
    let cross = a.re * b.im - a.im * b.re;
    dot > cross.abs()
}

/// Crossings of the negative real axis by `h` from (w0, h0) to (w1, h1), halving the interval
/// wherever a chord turns by more than pi/4 (so that a chord cannot pass on the wrong side of 0
/// unless 1 + L comes within rounding of it).
fn crossings(h: &impl Fn(f64) -> C64, w0: f64, h0: C64, w1: f64, h1: C64, depth: u32) -> i64 {
    if small_turn(h0, h1) || depth == 0 || w1 - w0 <= 1e-15 * w1 {
        return crossing(h0, h1);
    }
    let wm = 0.5 * (w0 + w1);
    let hm = h(wm);
    crossings(h, w0, h0, wm, hm, depth - 1) + crossings(h, wm, hm, w1, h1, depth - 1)
}

/// The criterion for gains `g`, `l` being L on `omega` (the grid up to pi/Ts).
pub fn count(
    model: &LoopModel,
    ol: &OpenLoop,
    g: Gains,
    omega: &[f64],
    l: &[C64],
) -> Option<Nyquist> {
    if ol.on_circle > 0 || !g.is_finite() {
        return None;
    }
    let ts = model.ts();
    let m = ol.poles_at_one(g);
    let expected = (m + ol.unstable) as i64;
    let h1 = ol.h1(g, ts);
    if h1 == 0.0 || !h1.is_finite() {
        // A closed-loop pole at z = 1 (or no finite G(1)): not asymptotically stable.
        return Some(Nyquist {
            stable: false,
            half_turns: 0,
            expected_half_turns: expected,
        });
    }
    let h = |w: f64| z_minus_one(w * ts).powi(m as i32) * (model.loop_gain(g, w) + 1.0);
    let on_grid = |i: usize| z_minus_one(omega[i] * ts).powi(m as i32) * (l[i] + 1.0);
    let start = C64::new(h1, 0.0);
    let mut prev = on_grid(0);
    let mut turns = crossings(&h, 0.0, start, omega[0], prev, 60);
    for i in 1..omega.len() {
        let next = on_grid(i);
        turns += crossings(&h, omega[i - 1], prev, omega[i], next, 60);
        prev = next;
    }
    let total = prev.arg() - start.arg() + 2.0 * PI * turns as f64;
    let half_turns = (total / PI).round() as i64;
    Some(Nyquist {
        stable: half_turns == expected,
        half_turns,
        expected_half_turns: expected,
    })
}
