//! Exact zero-order-hold discretisation with a fractional input delay (docs/model.md section 2).
//!
//! With L = d Ts + tau (0 <= tau < Ts) and a piecewise-constant input, exactly:
//! `x[k+1] = Phi x[k] + Gamma_a u[k-d-1] + Gamma_b u[k-d]`.
//!
//! A direct feedthrough D (a biproper plant) is sampled as the output just before the input
//! changes at t_k, `y[k] = C x[k] + D u[k-d-1]`, and carried as one more state `z[k+1] = u[k-d]`, so
//! that every simulator steps a strictly proper sampled system (docs/model.md section 2).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, positive};
use crate::plant::model::StateSpace;

/// Longest integer delay (in samples) any path accepts; the kernels keep a ring of d + 2 inputs.
pub const MAX_DELAY_SAMPLES: usize = 1 << 16;

/// How the plant's delay enters the sampled model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum DelayMode {
    /// L = d Ts + tau, both parts exact.
    #[default]
    Exact,
    /// d = floor(L / Ts) (snapped), the fractional part dropped.
    Truncate,
    /// L = 0.
    Drop,
}

impl DelayMode {
    pub fn name(self) -> &'static str {
        match self {
            DelayMode::Exact => "exact",
            DelayMode::Truncate => "truncate",
            DelayMode::Drop => "drop",
        }
    }
}

/// The sampled plant the simulators step.
#[derive(Debug, Clone, PartialEq)]
pub struct Discrete {
    pub phi: DMatrix<f64>,
    pub gamma_a: DVector<f64>,
    pub gamma_b: DVector<f64>,
    pub c: DVector<f64>,
    /// The continuous A, so that the output rate C A x is known at the samples.
    pub a_continuous: DMatrix<f64>,
    /// Whole samples of delay.
    pub d: usize,
    /// Fractional delay in seconds, 0 <= tau < ts.
    pub tau: f64,
    pub ts: f64,
}

impl Discrete {
    pub fn order(&self) -> usize {
        self.phi.nrows()
    }
}

/// Splits `delay` into whole samples and a remainder. L/Ts is snapped to the nearest integer when it
/// lies within a relative 1e-9 of it, because e.g. 0.15 / 0.05 = 2.9999999999999996.
pub fn split_delay(delay: f64, ts: f64) -> (usize, f64) {
    let ratio = delay / ts;
    let nearest = ratio.round();
    if (ratio - nearest).abs() <= 1e-9 * nearest.max(1.0) {
        return (nearest as usize, 0.0);
    }
    let d = ratio.floor();
    let tau = (delay - d * ts).clamp(0.0, ts);
    (d as usize, tau)
}

/// (e^{A t}, (integral_0^t e^{A s} ds) B) from one exponential of [[A, B], [0, 0]] t.
pub fn zoh_pair(a: &DMatrix<f64>, b: &DVector<f64>, t: f64) -> (DMatrix<f64>, DVector<f64>) {
    let n = a.nrows();
    let mut m = DMatrix::zeros(n + 1, n + 1);
    m.view_mut((0, 0), (n, n)).copy_from(&(a * t));
    m.view_mut((0, n), (n, 1)).copy_from(&(b * t));
    let e = m.exp();
    (
        e.view((0, 0), (n, n)).into_owned(),
        e.view((0, n), (n, 1)).column(0).into_owned(),
    )
}

/// Ordinary ZOH c2d of a delay-free plant: (Phi, Gamma).
pub fn c2d(ss: &StateSpace, ts: f64) -> Result<(DMatrix<f64>, DVector<f64>)> {
    positive("Ts", ts)?;
    Ok(zoh_pair(&ss.a, &ss.b, ts))
}

/// Discretises `ss` (with its delay) at sample time `ts` under `mode`.
pub fn discretise(ss: &StateSpace, ts: f64, mode: DelayMode) -> Result<Discrete> {
    positive("Ts", ts)?;
    let delay = match mode {
        DelayMode::Drop => 0.0,
        _ => ss.delay,
    };
    let (d, tau) = split_delay(delay, ts);
    let tau = if mode == DelayMode::Truncate {
        0.0
    } else {
        tau
    };
    if d > MAX_DELAY_SAMPLES {
        return Err(Error::invalid(
            "delay",
            format!(
                "{delay} s is {d} samples at Ts = {ts}; at most {MAX_DELAY_SAMPLES} are supported"
            ),
        ));
    }
    let (phi, _) = zoh_pair(&ss.a, &ss.b, ts);
    let (phi_rest, gamma_b) = zoh_pair(&ss.a, &ss.b, ts - tau);
    let gamma_a = if tau > 0.0 {
        let (_, int_tau) = zoh_pair(&ss.a, &ss.b, tau);
        &phi_rest * int_tau
    } else {
        DVector::zeros(ss.a.nrows())
    };
    let (phi, gamma_a, gamma_b, c, a_continuous) = if ss.feedthrough != 0.0 {
        with_feedthrough_state(phi, gamma_a, gamma_b, ss)
    } else {
        (phi, gamma_a, gamma_b, ss.c.clone(), ss.a.clone())
    };
    if phi
        .iter()
        .chain(gamma_a.iter())
        .chain(gamma_b.iter())
        .any(|v| !v.is_finite())
    {
        return Err(Error::invalid(
            "plant",
            format!("its discretisation at Ts = {ts} overflows"),
        ));
    }
    Ok(Discrete {
        phi,
        gamma_a,
        gamma_b,
        c,
        a_continuous,
        d,
        tau,
        ts,
    })
}

type Sampled = (
    DMatrix<f64>,
    DVector<f64>,
    DVector<f64>,
    DVector<f64>,
    DMatrix<f64>,
);

/// The sampled plant with the state z[k] = u[k-d-1] appended: z[k+1] = u[k-d] (Gamma_b's new
/// entry 1), and y = C x + D z. The held input's value just before t_k - L is u[k-d-1] whether
/// or not the delay has a fractional part, so the sampled output is continuous in the delay and
/// never depends on the input computed from the same sample (no algebraic loop). The output rate
/// the actuator sees stays C A x (z gets a zero row and column in the continuous A).
fn with_feedthrough_state(
    phi: DMatrix<f64>,
    gamma_a: DVector<f64>,
    gamma_b: DVector<f64>,
    ss: &StateSpace,
) -> Sampled {
    let n = phi.nrows();
    let grow = |m: &DMatrix<f64>| {
        let mut g = DMatrix::zeros(n + 1, n + 1);
        g.view_mut((0, 0), (n, n)).copy_from(m);
        g
    };
    let extend = |v: &DVector<f64>, last: f64| {
        let mut e = DVector::zeros(n + 1);
        e.rows_mut(0, n).copy_from(v);
        e[n] = last;
        e
    };
    (
        grow(&phi),
        extend(&gamma_a, 0.0),
        extend(&gamma_b, 1.0),
        extend(&ss.c, ss.feedthrough),
        grow(&ss.a),
    )
}
