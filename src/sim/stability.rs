//! Linear stability of the sampled closed loop: the loop without limits, with the ideal actuator
//! and r = 0, as one matrix over the plant state, the PID's memory and the delay line; stable when
//! every eigenvalue lies strictly inside the unit circle.

use nalgebra::DMatrix;
use rayon::prelude::*;

use crate::control::controller::{Gains, LoopOrder};
use crate::sim::scenario::Scenario;

/// The closed loop linearised (no limits, ideal actuator, r = 0) as `z[k+1] = A z[k]` with
/// `z = [x, integral, derivative, s[k-1], u[k-1] .. u[k-d-1], (Liu: the computed u[k-1])]`.
pub fn closed_loop_matrix(sc: &Scenario, g: Gains) -> DMatrix<f64> {
    let p = &sc.plant;
    let c = &sc.controller;
    let n = p.order();
    let d = p.d;
    let liu = c.loop_order == LoopOrder::Liu;
    let (ii, id, isp, iq) = (n, n + 1, n + 2, n + 3);
    let iuc = iq + d + 1;
    let dim = iuc + usize::from(liu);
    let unit = |i: usize| {
        let mut r = vec![0.0; dim];
        r[i] = 1.0;
        r
    };
    let mut y = vec![0.0; dim];
    for (i, yi) in y.iter_mut().take(n).enumerate() {
        *yi = p.c[i];
    }
    // e = s = -y at r = 0.
    let e: Vec<f64> = y.iter().map(|v| -v).collect();
    let ts = p.ts;
    let tf = c.filter_tf;
    let mut deriv = vec![0.0; dim];
    for k in 0..dim {
        deriv[k] = g.kd * e[k] / (tf + ts);
    }
    deriv[id] += tf / (tf + ts);
    deriv[isp] -= g.kd / (tf + ts);
    // With ki = 0 the integrator holds 0 for ever; leaving it in would add a pole at exactly 1.
    let mut integ = vec![0.0; dim];
    if g.ki != 0.0 {
        integ[ii] = 1.0;
        for k in 0..dim {
            integ[k] += g.ki * ts * e[k];
        }
    }
    let uc: Vec<f64> = (0..dim)
        .map(|k| g.kp * e[k] + deriv[k] + integ[k])
        .collect();
    let u_now = if liu { unit(iuc) } else { uc.clone() };
    let u_kd = if d == 0 {
        u_now.clone()
    } else {
        unit(iq + d - 1)
    };
    let u_kd1 = unit(iq + d);
    let mut a = DMatrix::<f64>::zeros(dim, dim);
    for i in 0..n {
        for k in 0..dim {
            let phi = if k < n { p.phi[(i, k)] } else { 0.0 };
            a[(i, k)] = phi + p.gamma_a[i] * u_kd1[k] + p.gamma_b[i] * u_kd[k];
        }
    }
    for k in 0..dim {
        a[(ii, k)] = integ[k];
        a[(id, k)] = deriv[k];
        a[(isp, k)] = e[k];
        a[(iq, k)] = u_now[k];
        if liu {
            a[(iuc, k)] = uc[k];
        }
    }
    for j in 1..=d {
        a[(iq + j, iq + j - 1)] = 1.0;
    }
    a
}

/// Largest pole magnitude of [`closed_loop_matrix`].
pub fn spectral_radius(sc: &Scenario, g: Gains) -> f64 {
    closed_loop_matrix(sc, g)
        .complex_eigenvalues()
        .iter()
        .map(|l| l.norm())
        .fold(0.0, f64::max)
}

/// Linearly stable: every closed-loop pole strictly inside the unit circle.
pub fn is_stable(sc: &Scenario, g: Gains) -> bool {
    stable_at(g, spectral_radius(sc, g))
}

/// [`is_stable`] from the loop's [`spectral_radius`] `rho`, where the caller has it already.
pub fn stable_at(g: Gains, rho: f64) -> bool {
    g.is_finite() && rho < 1.0
}

/// Share of `scenarios` (an ensemble's plants) on which `g` is linearly stable.
pub fn stable_fraction(scenarios: &[Scenario], g: Gains) -> f64 {
    let n = scenarios.par_iter().filter(|sc| is_stable(sc, g)).count();
    n as f64 / scenarios.len() as f64
}
