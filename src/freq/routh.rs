//! Closed-loop stability from the characteristic polynomial, for the ranking batch: the Routh
//! test of the polynomial mapped to the left half plane, in f32 across lanes, the twin of
//! `routh` in `shaders/margins.wgsl`.
//!
//! The gains enter the closed loop through the plant's one input, so the closed-loop matrix is
//! A0 + b (kp c_p + ki c_i + kd c_d)^T (`sim::stability::closed_loop_matrix`), and by the matrix
//! determinant lemma its characteristic polynomial P(z) = det(zI - A) is affine in the gains.
//! So is Q(w) = (1 - w)^n P((1 + w) / (1 - w)), which has a root in the right half plane for
//! each root of P outside the unit circle. The host computes Q's parts once per scenario in f64
//! (the constant one and those per unit kp, ki, kd; again for ki = 0, where the integrator
//! leaves the loop and a root at z = 0 takes the place of one at z = 1); an individual's Q
//! costs three multiply-adds a coefficient and its Routh array about n^2/4 more, for degree n.
//! By Routh's theorem the sign changes down the array's first column count Q's roots in the
//! right half plane, Z, which gives the Nyquist count's half turns m + P - Z (`freq::nyquist`);
//! the loop is stable when there are none and no entry is 0.
//!
//! Why Routh on Q and not the Schur-Cohn (Jury) recursion on P: a PID loop's slow integral
//! mode puts a root of P just inside z = 1, often beside a second slow one, and the recursion's
//! reflection coefficients then come within 1e-6 of 1, below what f32 resolves. Measured on the
//! 409 600 individuals of a run of `tune --ms-max 1.4`: the recursion in f32 (with fused
//! multiply-adds) called 82 stable loops unstable, and 3.4 % of the individuals had a
//! coefficient within 3e-4 of 1; the Routh array of Q in f32 judged every one as in f64, its
//! first column within 8.5e-6 of f64 for 99.9 % of them (an f32 model without fused
//! operations). Those roots map near w = 0, where Q's low coefficients carry them with their
//! own rounding only. Against the Nyquist count of the same batch it differed on 2, both loops
//! with closed-loop poles at radius 1 + 6e-7 and 1 + 2.5e-6 that the count had called stable.

use nalgebra::{Complex, DMatrix};

use crate::control::controller::Gains;
use crate::freq::batch::block_gains;
use crate::sim::scenario::Scenario;
use crate::sim::stability::closed_loop_matrix;

/// The largest closed-loop degree judged by its polynomial; above it the batch keeps the Nyquist
/// count. The paper's loop has degree 6 once its root at z = 0 is divided out (one more with the
/// loop order `liu`); a delay of many samples adds one a sample and crowds the roots towards the
/// circle, where the f32 array loses its accuracy first.
pub const POLY_MAX: usize = 16;

/// Floats per coefficient in the table: with integral action the constant part and the parts
/// per unit kp, ki, kd; without it (ki = 0) the constant part and the parts per unit kp, kd.
pub const POLY_ROW: usize = 7;

/// Entries of a row of the Routh array: the coefficients of every other power.
const HALF: usize = POLY_MAX / 2 + 1;

/// The coefficients (ascending powers) of det(zI - A), interpolated from its values at the
/// n + 1 roots of unity (each an LU determinant; the inverse DFT is orthogonal, so the
/// coefficients keep the determinants' accuracy). Not from A's eigenvalues: the QR iteration
/// need not converge on a long delay line's nilpotent block.
fn characteristic(sc: &Scenario, g: Gains) -> Vec<f64> {
    let a = closed_loop_matrix(sc, g).map(|v| Complex::new(v, 0.0));
    let n = a.nrows();
    let m = n + 1;
    let values: Vec<Complex<f64>> = (0..m)
        .map(|k| {
            let z = Complex::from_polar(1.0, 2.0 * std::f64::consts::PI * k as f64 / m as f64);
            (DMatrix::from_diagonal_element(n, n, z) - &a).determinant()
        })
        .collect();
    (0..m)
        .map(|j| {
            let c: Complex<f64> = values
                .iter()
                .enumerate()
                .map(|(k, &v)| {
                    let phase = -2.0 * std::f64::consts::PI * (j * k % m) as f64 / m as f64;
                    v * Complex::from_polar(1.0, phase)
                })
                .sum();
            c.re / m as f64
        })
        .collect()
}

/// Q's coefficients, highest power first, from P's (ascending): sum_i p_i (1 + w)^i (1 - w)^(n-i).
fn bilinear(p: &[f64]) -> Vec<f64> {
    let n = p.len() - 1;
    let mut q = vec![0.0; n + 1];
    for (i, &pi) in p.iter().enumerate() {
        // (1 + w)^i (1 - w)^(n - i), ascending.
        let mut t = vec![1.0];
        for k in 0..n {
            let s = if k < i { 1.0 } else { -1.0 };
            let mut next = vec![0.0; t.len() + 1];
            for (j, &tj) in t.iter().enumerate() {
                next[j] += tj;
                next[j + 1] += s * tj;
            }
            t = next;
        }
        for (j, &tj) in t.iter().enumerate() {
            q[n - j] += pi * tj;
        }
    }
    q
}

/// The scenario's closed-loop polynomial Q as the table's rows ([`POLY_ROW`] floats per
/// coefficient, highest power first) and its degree, or `None` where the degree is above
/// [`POLY_MAX`] or P is not affine in the gains as the lemma says (checked at two other gains,
/// to 1e-9 of the coefficients' size).
pub fn polynomial_rows(sc: &Scenario) -> Option<(usize, Vec<f32>)> {
    // Far above the limit (a long delay line) even the roots at z = 0 divided out below cannot
    // bring the degree down to it; its determinants are not worth computing.
    if closed_loop_matrix(sc, Gains::new(0.0, 0.0, 1.0)).nrows() > POLY_MAX + 4 {
        return None;
    }
    let p = |kp: f64, kd: f64, ki: f64| characteristic(sc, Gains::new(kp, kd, ki));
    // With integral action: at ki = 1 and 2 (ki = 0 is the other structure).
    let base1 = p(0.0, 0.0, 1.0);
    let n = base1.len() - 1;
    if n == 0 {
        return None;
    }
    let (at_kp, at_kd, at_ki2) = (p(1.0, 0.0, 1.0), p(0.0, 1.0, 1.0), p(0.0, 0.0, 2.0));
    let zero = p(0.0, 0.0, 0.0);
    let (z_kp, z_kd) = (p(1.0, 0.0, 0.0), p(0.0, 1.0, 0.0));
    let sub = |a: &[f64], b: &[f64]| -> Vec<f64> { a.iter().zip(b).map(|(x, y)| x - y).collect() };
    let pki = sub(&at_ki2, &base1);
    let p0 = sub(&base1, &pki);
    let (pkp, pkd) = (sub(&at_kp, &base1), sub(&at_kd, &base1));
    let (rkp, rkd) = (sub(&z_kp, &zero), sub(&z_kd, &zero));
    let parts = [&p0, &pkp, &pki, &pkd, &zero, &rkp, &rkd];
    if parts.iter().any(|v| v.len() != n + 1) {
        return None;
    }
    // The lemma's affinity, at gains away from the ones above.
    let (gp, gd, gi) = (0.7, 0.45, 1.3);
    let (with, without) = (p(gp, gd, gi), p(gp, gd, 0.0));
    let size = parts
        .iter()
        .flat_map(|r| r.iter())
        .fold(1.0f64, |m, &v| m.max(v.abs()));
    for i in 0..=n {
        let e1 = with[i] - (p0[i] + gp * pkp[i] + gi * pki[i] + gd * pkd[i]);
        let e2 = without[i] - (zero[i] + gp * rkp[i] + gd * rkd[i]);
        if !(e1.abs() <= 1e-9 * size && e2.abs() <= 1e-9 * size) {
            return None;
        }
    }
    // Roots at z = 0 for all gains (a state that only delays, such as the measurement's last
    // sample for the derivative) are inside: P / z has the same verdict and one degree less.
    // Their coefficients are 0 but for the eigenvalues' rounding.
    let zeros = (0..n)
        .take_while(|&i| parts.iter().all(|v| v[i].abs() <= 1e-12 * size))
        .count();
    let n = n - zeros;
    if n == 0 || n > POLY_MAX {
        return None;
    }
    let q = parts.map(|v| bilinear(&v[zeros..]));
    let mut rows = Vec::with_capacity(POLY_ROW * (n + 1));
    for j in 0..=n {
        rows.extend(q.iter().map(|part| part[j] as f32));
    }
    rows.iter().all(|v| v.is_finite()).then_some((n, rows))
}

/// The first column's tally down the Routh array, per lane: the sign of its first entry, whether
/// every entry so far has it (all bits set), the last entry and the sign changes.
struct Column<const N: usize> {
    sign: [f32; N],
    ok: [u32; N],
    prev: [f32; N],
    changes: [i32; N],
}

/// Step `t` of the Routh array of degree `n`: `lower` holds row t + 1, whose first entry enters
/// the column, and `upper` row t, which becomes row t + 2 (row k has (n - k) / 2 + 1 entries,
/// then a 0).
#[allow(clippy::needless_range_loop)] // lane by lane, as every loop here
#[inline(always)]
fn routh_step<const N: usize>(
    upper: &mut [[f32; N]; HALF + 1],
    lower: &[[f32; N]; HALF + 1],
    n: usize,
    t: usize,
    c: &mut Column<N>,
) {
    for l in 0..N {
        let e = lower[0][l];
        c.ok[l] &= if e * c.sign[l] > 0.0 { !0 } else { 0 };
        c.changes[l] += i32::from((e < 0.0) != (c.prev[l] < 0.0));
        c.prev[l] = e;
    }
    if t + 1 < n {
        let len = (n - t - 2) / 2 + 1;
        let mut f = [0.0f32; N];
        for l in 0..N {
            f[l] = upper[0][l] / lower[0][l];
        }
        for i in 0..len {
            for l in 0..N {
                upper[i][l] = (-f[l]).mul_add(lower[i + 1][l], upper[i + 1][l]);
            }
        }
        upper[len] = [0.0; N];
    }
}

/// The Routh verdicts ([`routh`]) of the individuals with gains `g`, `N` at a time, into `out`
/// (one entry per `N`, the last block padded with its last individual). A pass of its own, not
/// inlined into the scan: there the compiler kept the lanes' arrays out of vector registers,
/// and the test cost 2.8 k instructions a block of 8 instead of about 500.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub(crate) fn routh_blocks<const N: usize>(
    rows: &[f32],
    n: usize,
    g: [&[f32]; 3],
    out: &mut Vec<([u32; N], [i32; N])>,
) {
    out.clear();
    for b in (0..g[0].len()).step_by(N) {
        let [kp, kd, ki] = block_gains::<N>(g, b);
        out.push(routh::<N>(rows, n, (&kp, &kd, &ki)));
    }
}

/// The Routh verdict of `N` individuals on a scenario's polynomial `rows` of degree `n`
/// ([`polynomial_rows`]): per lane, all bits set where the loop is stable (no sign change and no
/// 0 down the first column), and the count of sign changes, Q's roots in the right half plane
/// where no entry is 0. Lane by lane the shader's `routh`, operation for operation.
#[inline(always)]
pub(crate) fn routh<const N: usize>(
    rows: &[f32],
    n: usize,
    (kp, kd, ki): (&[f32; N], &[f32; N], &[f32; N]),
) -> ([u32; N], [i32; N]) {
    // The array's two latest rows, each with a 0 after its entries: the coefficients of w^n,
    // w^(n-2), ... and of w^(n-1), w^(n-3), .... Each new row overwrites the older one in place.
    let mut x = [[0.0f32; N]; HALF + 1];
    let mut y = [[0.0f32; N]; HALF + 1];
    for j in 0..=n {
        let c: &[f32; POLY_ROW] = rows[POLY_ROW * j..POLY_ROW * (j + 1)]
            .try_into()
            .expect("a row is 7 floats");
        let row = if j % 2 == 0 {
            &mut x[j / 2]
        } else {
            &mut y[j / 2]
        };
        for l in 0..N {
            let with = kp[l].mul_add(c[1], ki[l].mul_add(c[2], kd[l].mul_add(c[3], c[0])));
            let without = kp[l].mul_add(c[5], kd[l].mul_add(c[6], c[4]));
            row[l] = if ki[l] != 0.0 { with } else { without };
        }
    }
    let mut sign = [0.0f32; N];
    let mut ok = [0u32; N];
    let mut prev = [0.0f32; N];
    let changes = [0i32; N];
    let first = x[0];
    for l in 0..N {
        sign[l] = if first[l] > 0.0 { 1.0 } else { -1.0 };
        ok[l] = if first[l] * sign[l] > 0.0 { !0 } else { 0 };
        prev[l] = first[l];
    }
    // Two steps an iteration, each row by name: through references chosen at run time the
    // compiler could not tell the rows apart, and ran the lanes one by one.
    let mut state = Column {
        sign,
        ok,
        prev,
        changes,
    };
    let mut t = 0;
    while t < n {
        routh_step(&mut x, &y, n, t, &mut state);
        if t + 1 < n {
            routh_step(&mut y, &x, n, t + 1, &mut state);
        }
        t += 2;
    }
    let (ok, changes) = (state.ok, state.changes);
    (ok, changes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Q of P(z) = z - a is (1 + w) - a (1 - w) = (1 + a) w + (1 - a).
    #[test]
    fn bilinear_of_a_first_order_factor() {
        assert_eq!(bilinear(&[-0.5, 1.0]), vec![1.5, 0.5]);
    }

    /// Routh's theorem on polynomials with known roots: the sign changes count the roots
    /// outside the unit circle, and the verdict is stable exactly when there are none.
    #[test]
    fn routh_counts_the_roots_outside_the_circle() {
        let cases: [(&[(f64, f64)], i32); 5] = [
            (&[(0.5, 0.0), (-0.9, 0.0), (0.3, 0.9)], 0),
            (&[(0.5, 0.0), (1.2, 0.0), (0.3, 0.9)], 1),
            (&[(0.99, 0.0), (0.999, 0.0), (-0.2, 0.5)], 0),
            (&[(-1.1, 0.0), (0.6, 0.85), (0.1, 0.0)], 3),
            (&[(0.0, 0.0), (1.05, 0.2), (0.2, 0.0), (-0.7, 0.0)], 2),
        ];
        for (roots, outside) in cases {
            // Ascending coefficients of prod (z - r), a complex root with its conjugate.
            let mut p = vec![Complex::new(1.0, 0.0)];
            for &(re, im) in roots {
                let rs = if im == 0.0 {
                    vec![Complex::new(re, 0.0)]
                } else {
                    vec![Complex::new(re, im), Complex::new(re, -im)]
                };
                for r in rs {
                    let mut next = vec![Complex::new(0.0, 0.0); p.len() + 1];
                    for (i, &c) in p.iter().enumerate() {
                        next[i + 1] += c;
                        next[i] -= c * r;
                    }
                    p = next;
                }
            }
            let p: Vec<f64> = p.iter().map(|c| c.re).collect();
            let n = p.len() - 1;
            // The constant part alone, read with ki != 0.
            let rows: Vec<f32> = bilinear(&p)
                .iter()
                .flat_map(|&q| [q as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
                .collect();
            let (ok, changes) = routh::<8>(&rows, n, (&[0.0; 8], &[0.0; 8], &[1.0; 8]));
            assert_eq!(changes, [outside; 8], "{roots:?}");
            assert_eq!(ok[0] != 0, outside == 0, "{roots:?}");
        }
    }
}
