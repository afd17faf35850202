//! Frequency grids uniform in u(w) = ln w + w / w_c: logarithmic well below the corner w_c,
//! linear above it.
//!
//! Why this warp: the rational part of a loop changes its phase and gain by bounded amounts per
//! unit of ln w (at most (order) x pi/2 over a few decades), so a log grid resolves it at any
//! frequency; a pure delay T rotates the phase by w T, unboundedly in ln w, so above w_c = 1/T
//! the spacing must become linear. With w_c = 1/T the phase of the delay moves by less than
//! du per grid step everywhere (d(wT)/du = wT / (1 + wT) < 1), and |L|, |1 + L| are smooth
//! functions of u, which the parabolic refinement of the batch evaluation relies on.

/// `u(w)` for corner `wc` (infinite: no linear part).
pub fn warp(w: f64, wc: f64) -> f64 {
    w.ln() + w / wc
}

/// The w with `warp(w, wc) = u`, by Newton's method on x = ln w (f(x) = x + e^x / wc - u is
/// increasing and convex, so Newton from above converges monotonically).
pub fn unwarp(u: f64, wc: f64) -> f64 {
    if !wc.is_finite() {
        return u.exp();
    }
    // Start at or above the root: f(u) = e^u / wc > 0, and f(ln(u wc)) = ln(u wc) >= 0 when
    // u wc >= 1 (the better start for large u, where the linear term dominates).
    let mut x = if u * wc >= 1.0 {
        u.min((u * wc).ln())
    } else {
        u
    };
    for _ in 0..100 {
        let ex = x.exp();
        let f = x + ex / wc - u;
        let step = f / (1.0 + ex / wc);
        x -= step;
        if step.abs() <= 1e-15 * x.abs().max(1.0) {
            break;
        }
    }
    x.exp()
}

/// Points from `lo` to `hi` (both included, `hi` exactly) uniform in u with a step of at most
/// `du`.
pub fn warped(lo: f64, hi: f64, wc: f64, du: f64) -> Vec<f64> {
    warped_n(lo, hi, wc, steps(lo, hi, wc, du) + 1)
}

/// Steps of at most `du` in u from `lo` to `hi`.
pub fn steps(lo: f64, hi: f64, wc: f64, du: f64) -> usize {
    ((warp(hi, wc) - warp(lo, wc)) / du).ceil().max(1.0) as usize
}

/// `points` (at least 2) from `lo` to `hi`, both included, uniform in u.
pub fn warped_n(lo: f64, hi: f64, wc: f64, points: usize) -> Vec<f64> {
    let (u0, u1) = (warp(lo, wc), warp(hi, wc));
    let n = points.max(2) - 1;
    let mut w: Vec<f64> = (0..=n)
        .map(|i| unwarp(u0 + (u1 - u0) * i as f64 / n as f64, wc))
        .collect();
    w[0] = lo;
    w[n] = hi;
    w
}
