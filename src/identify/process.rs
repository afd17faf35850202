//! Process models (MATLAB `idproc`: P1D, P1DZ, P2D, P2DZ, P2DU, P3D) fitted to a sampled record
//! of any input: steps, PRBS, chirps, multi-step sequences.
//!
//! A candidate is the plant's own realisation ([`Plant::state_space`], the one every simulator
//! steps) sampled by [`discretise`] with the exact zero-order hold and fractional delay
//! (docs/model.md section 2), and simulated for the record's input with the input before the
//! first sample held at the rest level and the state at rest there.
//!
//! The gain (and a zero's Kp Tz, and the output level when it is estimated) enter the output
//! linearly, so they are solved by least squares for every candidate (variable projection) and the
//! searches run over the time constants and the delay only: first a batch of low-discrepancy
//! candidates (rayon, all cores), then Levenberg-Marquardt from the best few. On a long record the
//! batch scores candidates on a window of it ([`Search::window`] samples from just before the
//! first input change) and the refinement then runs on the whole record, so the cost of the global
//! search does not grow with the record.

use std::fmt;
use std::str::FromStr;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Owned};
use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::identify::data::Prepared;
use crate::plant::discretise::{DelayMode, MAX_DELAY_SAMPLES, discretise};
use crate::plant::model::{MAX_ORDER, Plant};
use crate::sim::sim64;

/// Most candidates one global search may score (its memory is 16 bytes a candidate).
pub const MAX_CANDIDATES: usize = 1 << 22;

/// A process-model structure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum Structure {
    P1D,
    P1DZ,
    P2D,
    P2DZ,
    P2DU,
    P3D,
}

impl Structure {
    pub const ALL: [Structure; 6] = [
        Structure::P1D,
        Structure::P2D,
        Structure::P2DU,
        Structure::P3D,
        Structure::P1DZ,
        Structure::P2DZ,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Structure::P1D => "P1D",
            Structure::P1DZ => "P1DZ",
            Structure::P2D => "P2D",
            Structure::P2DZ => "P2DZ",
            Structure::P2DU => "P2DU",
            Structure::P3D => "P3D",
        }
    }

    fn order(self) -> usize {
        match self {
            Structure::P1D | Structure::P1DZ => 1,
            Structure::P2D | Structure::P2DZ | Structure::P2DU => 2,
            Structure::P3D => 3,
        }
    }

    fn has_zero(self) -> bool {
        matches!(self, Structure::P1DZ | Structure::P2DZ)
    }

    /// Time constants (or Tw and Zeta) searched in log space; the delay comes last.
    fn n_lags(self) -> usize {
        match self {
            Structure::P2DU => 2,
            s => s.order(),
        }
    }

    /// Nonlinear parameters: the lags and the delay.
    pub fn n_nonlinear(self) -> usize {
        self.n_lags() + 1
    }

    /// Every free parameter: gain, lags, delay, the zero, and the output level when it is fitted.
    pub fn n_params(self, fit_level: bool) -> usize {
        self.n_nonlinear() + n_linear(self, fit_level)
    }
}

/// Gain, Kp Tz for a zero, the level when estimated.
fn n_linear(s: Structure, fit_level: bool) -> usize {
    1 + usize::from(s.has_zero()) + usize::from(fit_level)
}

impl fmt::Display for Structure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Structure {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Structure::ALL
            .into_iter()
            .find(|m| m.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| {
                Error::invalid(
                    "model",
                    format!("'{s}'; expected one of P1D, P2D, P2DU, P3D, P1DZ, P2DZ"),
                )
            })
    }
}

/// Search settings for one structure.
#[derive(Debug, Clone, Serialize)]
pub struct Search {
    /// Candidates in the batch global search.
    pub candidates: usize,
    /// Best distinct candidates refined by Levenberg-Marquardt.
    pub starts: usize,
    /// Upper end of the delay search in seconds; `None` estimates it from the data.
    pub max_delay: Option<f64>,
    /// Most samples the global search scores candidates on (the refinement uses every sample).
    pub window: usize,
}

impl Default for Search {
    fn default() -> Self {
        Search {
            candidates: 4096,
            starts: 4,
            max_delay: None,
            window: 20_000,
        }
    }
}

impl Search {
    /// Fails on settings no search can run with, or whose memory is beyond [`MAX_CANDIDATES`].
    pub fn validate(&self) -> Result<()> {
        if self.candidates == 0 || self.starts == 0 {
            return Err(Error::invalid(
                "search",
                "candidates and starts must be >= 1",
            ));
        }
        if self.candidates > MAX_CANDIDATES {
            return Err(Error::invalid(
                "--candidates",
                format!(
                    "{} is above the supported {MAX_CANDIDATES} (the search keeps 16 bytes a candidate)",
                    self.candidates
                ),
            ));
        }
        if self.starts > self.candidates {
            return Err(Error::invalid(
                "--starts",
                format!(
                    "{} refinements from {} candidates",
                    self.starts, self.candidates
                ),
            ));
        }
        if self.window < 16 {
            return Err(Error::invalid(
                "search window",
                format!("{} samples; at least 16", self.window),
            ));
        }
        if let Some(m) = self.max_delay
            && !(m.is_finite() && m >= 0.0)
        {
            return Err(Error::invalid("--max-delay", format!("{m} must be >= 0")));
        }
        Ok(())
    }
}

/// A fitted process model.
#[derive(Debug, Clone)]
pub struct ProcessFit {
    pub plant: Plant,
    /// Estimated constant output level (when the preprocessing leaves one), else `None`.
    pub level: Option<f64>,
    /// Model output on the record, from the shared simulator ([`simulate`]).
    pub yhat: Vec<f64>,
    pub sse: f64,
    /// Free parameters: gain, lags, delay, zero, level.
    pub n_params: usize,
    /// Candidates simulated by the global search and function evaluations of the refinement.
    pub evaluations: usize,
}

/// Time-constant bounds of the search and the clamp the refinement respects, in seconds.
#[derive(Debug, Clone, Copy)]
struct Bounds {
    t_lo: f64,
    t_hi: f64,
    td_max: f64,
    /// The refinement stays within these (log time constants outside make expm overflow or
    /// lose a lag below numerical resolution).
    t_min: f64,
    t_max: f64,
    td_limit: f64,
}

const ZETA_LO: f64 = 0.05;
/// P2DU is the underdamped pair: with Zeta > 1 it would duplicate P2D.
const ZETA_HI: f64 = 1.0;

/// The samples one stage of the fit sees: the input (its deviation from `u_init` drives the
/// model; before the first sample it is at rest) and the output.
struct Slice<'a> {
    u: &'a [f64],
    y: &'a [f64],
    u_init: f64,
    yty: f64,
    sum_y: f64,
}

impl<'a> Slice<'a> {
    fn new(u: &'a [f64], y: &'a [f64], u_init: f64) -> Self {
        Slice {
            u,
            y,
            u_init,
            yty: y.iter().map(|v| v * v).sum(),
            sum_y: y.iter().sum(),
        }
    }

    fn len(&self) -> usize {
        self.y.len()
    }
}

/// A candidate sampled by [`discretise`], in fixed-size arrays for the search's inner loop: the
/// unit-gain model's state update, its output row c, and the rows of its output rate
/// c A x + c B u(t - L) (the zero's basis).
struct Sampled {
    n: usize,
    phi: [[f64; MAX_ORDER]; MAX_ORDER],
    ga: [f64; MAX_ORDER],
    gb: [f64; MAX_ORDER],
    c: [f64; MAX_ORDER],
    cv: [f64; MAX_ORDER],
    cb: f64,
    d: usize,
}

impl Sampled {
    fn new(plant: &Plant, ts: f64) -> Option<Sampled> {
        let ss = plant.state_space().ok()?;
        let dm = discretise(&ss, ts, DelayMode::Exact).ok()?;
        let n = dm.order();
        if n > MAX_ORDER {
            return None;
        }
        let cv = dm.c.transpose() * &dm.a_continuous;
        let mut st = Sampled {
            n,
            phi: [[0.0; MAX_ORDER]; MAX_ORDER],
            ga: [0.0; MAX_ORDER],
            gb: [0.0; MAX_ORDER],
            c: [0.0; MAX_ORDER],
            cv: [0.0; MAX_ORDER],
            cb: ss.c.dot(&ss.b),
            d: dm.d,
        };
        for i in 0..n {
            for j in 0..n {
                st.phi[i][j] = dm.phi[(i, j)];
            }
            st.ga[i] = dm.gamma_a[i];
            st.gb[i] = dm.gamma_b[i];
            st.c[i] = dm.c[i];
            st.cv[i] = cv[i];
        }
        Some(st)
    }

    /// Steps the unit-gain model over `sl` and calls `emit(k, s0, s1)` at every sample with
    /// s0 = c x[k] (the response to the input's deviation from rest) and, when `ZERO`, its rate
    /// s1 = c A x[k] + c B u[k-d-1]: the held input just before t_k - L (docs/model.md section 2).
    fn run<const ZERO: bool>(&self, sl: &Slice, emit: impl FnMut(usize, f64, f64)) {
        match self.n {
            1 => self.run_n::<1, ZERO>(sl, emit),
            2 => self.run_n::<2, ZERO>(sl, emit),
            3 => self.run_n::<3, ZERO>(sl, emit),
            _ => self.run_n::<MAX_ORDER, ZERO>(sl, emit),
        }
    }

    fn run_n<const N: usize, const ZERO: bool>(
        &self,
        sl: &Slice,
        mut emit: impl FnMut(usize, f64, f64),
    ) {
        let mut phi = [[0.0; N]; N];
        let (mut ga, mut gb, mut c, mut cv) = ([0.0; N], [0.0; N], [0.0; N], [0.0; N]);
        for i in 0..N {
            phi[i].copy_from_slice(&self.phi[i][..N]);
            ga[i] = self.ga[i];
            gb[i] = self.gb[i];
            c[i] = self.c[i];
            cv[i] = self.cv[i];
        }
        let (u, u0, len, d) = (sl.u, sl.u_init, sl.len(), self.d);
        let mut x = [0.0; N];
        let mut step = |k: usize, x: &mut [f64; N], ua: f64, ub: f64| {
            let s0 = dot(&c, x);
            let s1 = if ZERO {
                dot(&cv, x) + self.cb * ua
            } else {
                0.0
            };
            emit(k, s0, s1);
            let mut nx = [0.0; N];
            for (i, nxi) in nx.iter_mut().enumerate() {
                let mut acc = ga[i] * ua + gb[i] * ub;
                for (p, xj) in phi[i].iter().zip(x.iter()) {
                    acc += p * xj;
                }
                *nxi = acc;
            }
            *x = nx;
        };
        // Samples whose delayed inputs lie before the record see the rest (deviation 0).
        let head = (d + 1).min(len);
        for k in 0..head {
            let ub = if k == d { u[0] - u0 } else { 0.0 };
            step(k, &mut x, 0.0, ub);
        }
        for k in head..len {
            step(k, &mut x, u[k - d - 1] - u0, u[k - d] - u0);
        }
    }
}

fn dot<const N: usize>(a: &[f64; N], b: &[f64; N]) -> f64 {
    a.iter().zip(b).map(|(p, q)| p * q).sum()
}

/// The fitting problem: a structure on a record.
struct Fitter<'a> {
    s: Structure,
    ts: f64,
    fit_level: bool,
    bounds: Bounds,
    full: Slice<'a>,
    window: Slice<'a>,
    /// Whether `window` is the whole record.
    whole: bool,
}

impl<'a> Fitter<'a> {
    fn new(s: Structure, data: &'a Prepared, search: &Search) -> Result<Self> {
        let ts = data.ts;
        let span = data.span_after_first_change().max(ts);
        let record = data.len() as f64 * ts;
        let td_max = match search.max_delay {
            Some(m) => m,
            None => estimate_max_delay(data),
        };
        let td_limit = (record.max(td_max)).min(MAX_DELAY_SAMPLES as f64 * ts);
        // Before the first change the input is at rest, so a window starting there starts at rest.
        let n = data.len();
        let start = data
            .first_change
            .saturating_sub(search.window / 10)
            .min(n.saturating_sub(search.window));
        let end = (start + search.window).min(n);
        Ok(Fitter {
            s,
            ts,
            fit_level: data.fit_level,
            bounds: Bounds {
                t_lo: 0.1 * ts,
                t_hi: 3.0 * span,
                td_max,
                t_min: 1e-3 * ts,
                t_max: 1e3 * span,
                td_limit,
            },
            full: Slice::new(&data.u, &data.y, data.u_init),
            window: Slice::new(&data.u[start..end], &data.y[start..end], data.u_init),
            whole: start == 0 && end == n,
        })
    }

    /// Candidate i of the low-discrepancy (Halton) design, in search coordinates:
    /// [ln T..., (ln Zeta for P2DU), Td / Ts].
    fn candidate(&self, i: usize) -> Vec<f64> {
        const PRIMES: [usize; 5] = [2, 3, 5, 7, 11];
        let b = self.bounds;
        let nl = self.s.n_lags();
        (0..=nl)
            .map(|j| {
                let h = halton(i + 1, PRIMES[j]);
                if j == nl {
                    h * b.td_max / self.ts
                } else if self.s == Structure::P2DU && j == 1 {
                    ZETA_LO.ln() + h * (ZETA_HI.ln() - ZETA_LO.ln())
                } else {
                    b.t_lo.ln() + h * (b.t_hi.ln() - b.t_lo.ln())
                }
            })
            .collect()
    }

    /// (lags, delay) in seconds from search coordinates. The delay is |theta| Ts, a reflection
    /// that keeps the cost smooth at Td = 0; the lags are clamped to the refinement bounds.
    fn decode(&self, theta: &[f64]) -> (Vec<f64>, f64) {
        let b = self.bounds;
        let nl = self.s.n_lags();
        let lags = (0..nl)
            .map(|j| {
                if self.s == Structure::P2DU && j == 1 {
                    theta[j].exp().clamp(1e-3, ZETA_HI)
                } else {
                    theta[j].exp().clamp(b.t_min, b.t_max)
                }
            })
            .collect();
        let td = (theta[nl].abs() * self.ts).min(b.td_limit);
        (lags, td)
    }

    /// The plant of `theta` with gain `kp` and zero `tz` (ignored by structures without one).
    fn plant(&self, theta: &[f64], kp: f64, tz: f64) -> Plant {
        let (mut lags, td) = self.decode(theta);
        if self.s != Structure::P2DU {
            // A cascade of lags is symmetric in them; report the slowest first.
            lags.sort_by(|a, b| b.total_cmp(a));
        }
        match self.s {
            Structure::P1D => Plant::P1D {
                kp,
                tp1: lags[0],
                td,
            },
            Structure::P1DZ => Plant::P1DZ {
                kp,
                tp1: lags[0],
                tz,
                td,
            },
            Structure::P2D => Plant::P2D {
                kp,
                tp1: lags[0],
                tp2: lags[1],
                td,
            },
            Structure::P2DZ => Plant::P2DZ {
                kp,
                tp1: lags[0],
                tp2: lags[1],
                tz,
                td,
            },
            Structure::P2DU => Plant::P2DU {
                kp,
                tw: lags[0],
                zeta: lags[1],
                td,
            },
            Structure::P3D => Plant::P3D {
                kp,
                tp1: lags[0],
                tp2: lags[1],
                tp3: lags[2],
                td,
            },
        }
    }

    /// The unit-gain model of `theta`, sampled; its zero (if any) is left to the rate basis.
    fn sampled(&self, theta: &[f64]) -> Option<Sampled> {
        Sampled::new(&self.plant(theta, 1.0, 0.0), self.ts)
    }

    fn n_linear(&self) -> usize {
        n_linear(self.s, self.fit_level)
    }

    /// The normal equations G beta = r of the linear parameters from the sums of the columns
    /// [c0 = s0 + u_init, (c1 = s1), (1)] and their products with y.
    fn normal_equations(&self, m: &Moments, sl: &Slice) -> (DMatrix<f64>, DVector<f64>) {
        let zero = self.s.has_zero();
        let rows: [([f64; 3], f64); 3] = [
            ([m.s00, m.s01, m.s0], m.s0y),
            ([m.s01, m.s11, m.s1], m.s1y),
            ([m.s0, m.s1, sl.len() as f64], sl.sum_y),
        ];
        let used: Vec<usize> = std::iter::once(0)
            .chain(zero.then_some(1))
            .chain(self.fit_level.then_some(2))
            .collect();
        let p = used.len();
        let g = DMatrix::from_fn(p, p, |i, j| rows[used[i]].0[used[j]]);
        let r = DVector::from_fn(p, |i, _| rows[used[i]].1);
        (g, r)
    }

    /// The column sums for `theta` on `sl`, without storing the columns.
    fn moments(&self, st: &Sampled, sl: &Slice) -> Moments {
        let mut m = Moments::default();
        let u0 = sl.u_init;
        let y = sl.y;
        if self.s.has_zero() {
            st.run::<true>(sl, |k, s0, s1| {
                let c0 = s0 + u0;
                m.s00 += c0 * c0;
                m.s0 += c0;
                m.s0y += c0 * y[k];
                m.s01 += c0 * s1;
                m.s11 += s1 * s1;
                m.s1 += s1;
                m.s1y += s1 * y[k];
            });
        } else {
            st.run::<false>(sl, |k, s0, _| {
                let c0 = s0 + u0;
                m.s00 += c0 * c0;
                m.s0 += c0;
                m.s0y += c0 * y[k];
            });
        }
        m
    }

    /// Sum of squared errors of `theta` at its projection, SSE = y^T y - beta^T r, without
    /// forming the model output.
    fn batch_cost(&self, theta: &[f64], sl: &Slice) -> f64 {
        let Some(st) = self.sampled(theta) else {
            return f64::INFINITY;
        };
        let (g, r) = self.normal_equations(&self.moments(&st, sl), sl);
        match solve_small(&g, &r) {
            Some(beta) => {
                let sse = sl.yty - beta.dot(&r);
                if sse.is_finite() {
                    sse.max(0.0)
                } else {
                    f64::INFINITY
                }
            }
            None => f64::INFINITY,
        }
    }

    /// Least-squares linear parameters for `theta` on `sl` and the residuals y - yhat there.
    fn project(&self, theta: &[f64], sl: &Slice) -> Option<(Vec<f64>, DVector<f64>)> {
        let st = self.sampled(theta)?;
        let n = sl.len();
        let mut c0 = vec![0.0; n];
        let mut c1 = if self.s.has_zero() {
            vec![0.0; n]
        } else {
            Vec::new()
        };
        let u0 = sl.u_init;
        if self.s.has_zero() {
            st.run::<true>(sl, |k, s0, s1| {
                c0[k] = s0 + u0;
                c1[k] = s1;
            });
        } else {
            st.run::<false>(sl, |k, s0, _| c0[k] = s0 + u0);
        }
        let mut m = Moments::default();
        for (k, &a) in c0.iter().enumerate() {
            m.s00 += a * a;
            m.s0 += a;
            m.s0y += a * sl.y[k];
        }
        for (k, &b) in c1.iter().enumerate() {
            m.s01 += c0[k] * b;
            m.s11 += b * b;
            m.s1 += b;
            m.s1y += b * sl.y[k];
        }
        let (g, r) = self.normal_equations(&m, sl);
        let beta = solve_small(&g, &r)?;
        let level = if self.fit_level {
            beta[beta.len() - 1]
        } else {
            0.0
        };
        let b1 = if self.s.has_zero() { beta[1] } else { 0.0 };
        let resid = DVector::from_fn(n, |k, _| {
            let zero_part = if c1.is_empty() { 0.0 } else { b1 * c1[k] };
            sl.y[k] - (beta[0] * c0[k] + zero_part + level)
        });
        if resid.iter().any(|v| !v.is_finite()) {
            return None;
        }
        Some((beta.iter().copied().collect(), resid))
    }
}

/// Sums of the regression columns: c0 = s0 + u_init, c1 = s1 (the zero's basis), and y.
#[derive(Debug, Default, Clone, Copy)]
struct Moments {
    s00: f64,
    s0: f64,
    s0y: f64,
    s01: f64,
    s11: f64,
    s1: f64,
    s1y: f64,
}

/// Solves the small normal equations G beta = r by SVD, dropping directions the data do not
/// determine (a zero basis when the delay passes the record's end, say).
fn solve_small(g: &DMatrix<f64>, r: &DVector<f64>) -> Option<DVector<f64>> {
    if g.iter().chain(r.iter()).any(|v| !v.is_finite()) {
        return None;
    }
    let svd = g.clone().svd(true, true);
    let smax = svd.singular_values.max();
    if smax <= 0.0 {
        return Some(DVector::zeros(r.len()));
    }
    svd.solve(r, smax * 1e-13).ok()
}

/// The radical-inverse (van der Corput) value of `i` in base `b`.
fn halton(mut i: usize, b: usize) -> f64 {
    let mut f = 1.0;
    let mut x = 0.0;
    while i > 0 {
        f /= b as f64;
        x += f * (i % b) as f64;
        i /= b;
    }
    x
}

/// An upper bound for the delay: the time from the first input change to where the output first
/// covers 20 % of its largest excursion from rest (no response can start after it), plus two
/// samples; at least 2 Ts.
fn estimate_max_delay(d: &Prepared) -> f64 {
    let first = d.first_change.min(d.len() - 1);
    let pre = first.max(1);
    let rest = d.y[..pre].iter().sum::<f64>() / pre as f64;
    let peak = d.y[first..]
        .iter()
        .fold(0.0f64, |m, v| m.max((v - rest).abs()));
    let k20 = (first..d.len())
        .find(|&k| (d.y[k] - rest).abs() >= 0.2 * peak)
        .unwrap_or(d.len());
    ((k20 - first) as f64 * d.ts + 2.0 * d.ts).max(2.0 * d.ts)
}

/// Levenberg-Marquardt over the nonlinear parameters on one slice, the linear ones projected out.
struct Refine<'f, 'a> {
    fit: &'f Fitter<'a>,
    sl: &'f Slice<'a>,
    theta: DVector<f64>,
    /// Residuals at `theta` (None when the model cannot be simulated there).
    resid: Option<DVector<f64>>,
    evaluations: usize,
}

impl Refine<'_, '_> {
    fn residuals_at(&self, theta: &[f64]) -> Option<DVector<f64>> {
        self.fit.project(theta, self.sl).map(|p| p.1)
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Refine<'_, '_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.theta.copy_from(x);
        self.resid = self.residuals_at(x.as_slice());
        self.evaluations += 1;
    }

    fn params(&self) -> DVector<f64> {
        self.theta.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        self.resid.clone()
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        // Central differences of the residuals (whose sign is the negated model's): the
        // simulation is exact to rounding, so steps of 1e-6 in log time constants and in delay
        // samples give derivatives good to about 1e-8.
        let m = self.sl.len();
        let n = self.theta.len();
        let mut jac = DMatrix::zeros(m, n);
        let mut th = self.theta.as_slice().to_vec();
        for j in 0..n {
            let h = 1e-6 * th[j].abs().max(1.0);
            let orig = th[j];
            th[j] = orig + h;
            let rp = self.residuals_at(&th)?;
            th[j] = orig - h;
            let rm = self.residuals_at(&th)?;
            th[j] = orig;
            jac.set_column(j, &((rp - rm) / (2.0 * h)));
        }
        Some(jac)
    }
}

/// Refines `start` on `sl` with at most `patience` (n + 1) evaluations; returns (theta, SSE,
/// evaluations), never worse than the start.
fn refine(fit: &Fitter, sl: &Slice, start: &[f64], patience: usize) -> (Vec<f64>, f64, usize) {
    let lm = LevenbergMarquardt::new()
        .with_ftol(1e-12)
        .with_xtol(1e-10)
        .with_gtol(1e-12)
        .with_patience(patience);
    let theta = DVector::from_vec(start.to_vec());
    let mut problem = Refine {
        fit,
        sl,
        theta: theta.clone(),
        resid: None,
        evaluations: 0,
    };
    problem.set_params(&theta);
    let start_sse = problem
        .resid
        .as_ref()
        .map_or(f64::INFINITY, |r| r.norm_squared());
    let (done, _report) = lm.minimize(problem);
    let sse = done
        .resid
        .as_ref()
        .map_or(f64::INFINITY, |r| r.norm_squared());
    if sse.is_finite() && sse <= start_sse {
        (done.theta.as_slice().to_vec(), sse, done.evaluations)
    } else {
        (start.to_vec(), start_sse, done.evaluations)
    }
}

/// Fits structure `s` to `data`.
pub fn fit(s: Structure, data: &Prepared, search: &Search) -> Result<ProcessFit> {
    search.validate()?;
    let fitter = Fitter::new(s, data, search)?;
    let costs: Vec<f64> = (0..search.candidates)
        .into_par_iter()
        .map(|i| fitter.batch_cost(&fitter.candidate(i), &fitter.window))
        .collect();
    let mut order: Vec<usize> = (0..costs.len()).filter(|&i| costs[i].is_finite()).collect();
    order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
    let starts = distinct_starts(&fitter, &order, search.starts);
    if starts.is_empty() {
        return Err(Error::invalid(
            s.name(),
            "no candidate of the global search could be simulated on this record",
        ));
    }
    let first: Vec<(Vec<f64>, f64, usize)> = starts
        .par_iter()
        .map(|&i| refine(&fitter, &fitter.window, &fitter.candidate(i), 25))
        .collect();
    let mut evals: usize = first.iter().map(|r| r.2).sum();
    let mut best = pick(first);
    if !fitter.whole {
        // The window found the basin and its optimum; from there Gauss-Newton steps on the whole
        // record converge in a few iterations.
        let finals: Vec<(Vec<f64>, f64, usize)> = best
            .iter()
            .take(1)
            .map(|r| refine(&fitter, &fitter.full, &r.0, 3))
            .collect();
        evals += finals.iter().map(|r| r.2).sum::<usize>();
        best = pick(finals);
    }
    let theta = best
        .into_iter()
        .next()
        .map(|r| r.0)
        .ok_or_else(|| Error::invalid(s.name(), "the refined model cannot be simulated"))?;
    let (beta, resid) = fitter
        .project(&theta, &fitter.full)
        .ok_or_else(|| Error::invalid(s.name(), "the refined model cannot be simulated"))?;
    let kp = beta[0];
    let tz = if s.has_zero() { beta[1] / beta[0] } else { 0.0 };
    let level = data.fit_level.then(|| beta[beta.len() - 1]);
    let plant = fitter.plant(&theta, kp, tz);
    let yhat: Vec<f64> = simulate(&plant, data.ts, &data.u, data.u_init)
        .map_err(|e| Error::invalid(s.name(), format!("the fitted model {e}")))?
        .into_iter()
        .map(|v| v + level.unwrap_or(0.0))
        .collect();
    Ok(ProcessFit {
        plant,
        level,
        yhat,
        sse: resid.norm_squared(),
        n_params: s.n_nonlinear() + fitter.n_linear(),
        evaluations: search.candidates + evals,
    })
}

/// Refinement results, best (lowest finite SSE) first.
fn pick(mut r: Vec<(Vec<f64>, f64, usize)>) -> Vec<(Vec<f64>, f64, usize)> {
    r.retain(|x| x.1.is_finite());
    r.sort_by(|a, b| a.1.total_cmp(&b.1));
    r
}

/// The best `want` candidates (in `order`) that are not within a tenth of the search box of a
/// better one, so that the refinements explore different basins.
fn distinct_starts(f: &Fitter, order: &[usize], want: usize) -> Vec<usize> {
    let b = f.bounds;
    let nl = f.s.n_lags();
    let scale: Vec<f64> = (0..=nl)
        .map(|j| {
            if j == nl {
                (b.td_max / f.ts).max(1.0)
            } else if f.s == Structure::P2DU && j == 1 {
                ZETA_HI.ln() - ZETA_LO.ln()
            } else {
                b.t_hi.ln() - b.t_lo.ln()
            }
        })
        .collect();
    let mut chosen: Vec<(usize, Vec<f64>)> = Vec::new();
    for &i in order {
        let th = f.candidate(i);
        let far = chosen.iter().all(|(_, c)| {
            let d2: f64 = (0..=nl).map(|j| ((th[j] - c[j]) / scale[j]).powi(2)).sum();
            d2.sqrt() > 0.1
        });
        if far {
            chosen.push((i, th));
            if chosen.len() == want {
                break;
            }
        }
    }
    chosen.into_iter().map(|c| c.0).collect()
}

/// Open-loop response of `plant` to the sampled input `u` (held over each interval) at sample
/// time `ts`, starting at rest at the input level `u_init`: the state is at equilibrium and the
/// input before the first sample is `u_init`. The plant's realisation, its exact sampling and the
/// stepping are the simulators' own ([`Plant::state_space`], [`discretise`], [`sim64::open_loop`]).
/// Fails for a plant the models refuse, or for an integrating plant with `u_init != 0` (it has no
/// rest).
pub fn simulate(plant: &Plant, ts: f64, u: &[f64], u_init: f64) -> Result<Vec<f64>> {
    let ss = plant.state_space()?;
    if u_init != 0.0 && !plant.transfer_function()?.dc_gain().is_finite() {
        return Err(Error::invalid(
            "plant",
            "an integrating plant has no rest at a nonzero input",
        ));
    }
    let p = discretise(&ss, ts, DelayMode::Exact)?;
    Ok(sim64::open_loop(&p, u, u_init))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halton_is_the_radical_inverse() {
        assert_eq!(halton(1, 2), 0.5);
        assert_eq!(halton(3, 2), 0.75);
        assert!((halton(5, 3) - (2.0 / 3.0 + 1.0 / 9.0)).abs() < 1e-15);
    }

    #[test]
    fn p1d_sampled_step_is_the_continuous_response() {
        // A step through an exact ZOH model equals the continuous response at the samples:
        // K (1 - exp(-(t - L) / T)) for t > L.
        let (k, t1, td, ts) = (2.0, 0.7, 0.234, 0.1);
        let u = vec![1.0; 50];
        let y = simulate(&Plant::P1D { kp: k, tp1: t1, td }, ts, &u, 0.0).unwrap();
        for (i, yi) in y.iter().enumerate() {
            let t = i as f64 * ts - td;
            let want = if t > 0.0 {
                k * (1.0 - (-t / t1).exp())
            } else {
                0.0
            };
            assert!((yi - want).abs() < 1e-12, "sample {i}: {yi} vs {want}");
        }
    }
}
