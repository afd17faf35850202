//! Per-individual maximum sensitivity and closed-loop stability in f32, for tuning under a
//! robustness constraint: the CPU twin of `shaders/margins.wgsl`, operation for operation
//! (`mul_add` where the shader has `fma`).
//!
//! The gains enter the loop linearly, L = kp t0 + ki t1 + kd t2 with t_j = b_j G (the controller's
//! unit-gain terms times the plant, `LoopModel::controller_basis`), so each scenario's tables are
//! computed once in f64 on the host, exactly, and each individual costs three complex
//! multiply-adds per grid point. Per individual and scenario:
//! - Ms: a scan of |1 + L|^2 on the scan grid keeps its two deepest local minima (a sharp peak of
//!   |S| can be sampled below a broad one); around each, the fine points of the two scan steps
//!   beside it, then the complex quadratic through the fine minimum and its neighbours,
//!   minimised in |.|^2 (the grid is uniform in u and 1 + L is smooth in u, so the quadratic keeps
//!   its accuracy however close 1 + L comes to 0).
//! - Stability: the Nyquist count of `freq::nyquist` on the same grid: the continuous change of
//!   arg H, H = (z - 1)^m (1 + L), over 0 <= theta <= pi, from H(1) (closed form) to the first
//!   grid point, then over the grid as arg W_end - arg W_1 + 2 pi (signed crossings of the
//!   negative real axis by the chords), plus m (pi - theta_1)/2 for the (z - 1)^m factor.
//!   Stable when that is pi (m + P). A small grid Ms does not make a loop stable (at kp = 20 the
//!   paper's loop has a grid Ms near 1.1 and is unstable), which is why both are computed.
//!   A batch made [`MarginBatch::for_ranking`] that computes Ms alone takes the verdict instead
//!   from the Routh test of the closed-loop polynomial (`freq::routh`, for degrees up to
//!   `routh::POLY_MAX`; the count above it): the same half turns where both are right, at about
//!   half the count's instructions, and an unstable individual's scan is left out altogether.
//!
//! - With [`MarginBatch::with_classical`], the worst phase and gain margins: the scan's worst
//!   crossing chords refined on their fine points. Two phase crossings within one scan step (L
//!   grazing the negative real axis) leave Im L with one sign at both ends of the chord and are
//!   missed (2 gains in 4 000 of the paper's box): the f64 check of a constrained winner sees them.
//!
//! Over several scenarios (an ensemble) an individual's Ms is the worst one and it is stable when
//! it is stable on every plant.
//!
//! What makes it cheap: the scan stops per individual where the rest of the band cannot change
//! the result (the band cut, see `scan`: past it |L| < 1, so no crossing, no gain crossover, and
//! no |W| below what the scan has); where Ms alone is asked for, it runs span by span and reads
//! a span's scan points only where the span may hold the Ms peak or a change to the count (the
//! span skip, see `scan_spans`: near the paper's constrained optimum about 4 of a block's spans
//! are read, and in them only the deepest points are tracked unless the count needs them);
//! the refinement runs across the lanes, once per distinct scan point to refine; the args of the
//! count are a polynomial atan2 that runs across the lanes; and a batch made
//! [`MarginBatch::for_ranking`] computes only the figures the constraints read, refining them
//! only for stable individuals (an unstable one is infeasible whatever they are), and stops an
//! individual's scan as soon as the cut finds it unstable (PERFORMANCE.md).
//!
//! Why this grid ([`BATCH_DU`], [`BATCH_STRIDE`], [`BATCH_DECADES`]): on 10 000 random stable
//! gains of the paper's box the f32 Ms is within 1e-4 + 3e-5 Ms of the f64 peak refined on the
//! exact response (`Analysis`), and below 4e-5 where Ms <= 2 (the loops a robustness constraint
//! accepts), 25 times inside the 0.1 % the constrained tuning needs; the Nyquist verdict agrees
//! with the closed-loop eigenvalues on all of them. A scan step of 0.2 misjudged the stability
//! of 1 loop in 3 000 near -1 and missed Ms by up to 18 %; 0.1 with single-minimum refinement
//! missed a sharp peak beside a broad one by 0.4 %.

use bytemuck::{Pod, Zeroable};
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::freq::grid;
use crate::freq::nyquist;
use crate::freq::response::{LoopModel, z_minus_one};
use crate::freq::routh::{self, POLY_ROW};
use crate::sim::scenario::Scenario;

/// Step in u = ln w + w/w_c of the scan: 10 points per unit of ln w (23 a decade); the delay's
/// phase turns by less than 0.1 rad a step. The scan finds the Ms peak and counts the
/// encirclements; a chord that turns by more than pi/4 is split into the fine points under it.
pub const BATCH_DU: f64 = 0.1;

/// Fine points per scan step. The Ms peak is refined on the fine grid (step
/// BATCH_DU / BATCH_STRIDE = 0.025) around the scan's minima of |1 + L|^2, then by the complex
/// quadratic through the fine minimum and its neighbours. Measured on random stable gains of the
/// paper's box against the f64 peak of `Analysis`: the parabola through |1 + L|^2 at step 0.05
/// is off by up to 2e-3 where the loop has lightly damped zeros (|1 + L| then curves within a
/// few steps); the complex quadratic at 0.025 stays below 5e-5 for Ms <= 2.
pub const BATCH_STRIDE: usize = 4;

/// The grid starts this many decades below pi/Ts (and at most 1/100 of the slowest plant pole):
/// below it, for any gains, only the integrator and at most one slow closed-loop mode act, which
/// turn H by less than pi/2, so the first chord (from H(1)) cannot mislead the count.
pub const BATCH_DECADES: f64 = 4.0;

/// One scenario's header. Keep in sync with `struct Header` in `shaders/margins.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct Header {
    /// First float of this scenario's table: 6 floats (t0, t1, t2 as re, im) per fine point,
    /// then 3 per scan point (the band cut's bounds of |t0|, |t1|, |t2| from there on), then 3
    /// per span of [`SPAN`] scan steps (the span skip's tubes per unit gain, `tube`), then the
    /// 3 of the span skip's prefix (`prefix`), then [`routh::POLY_ROW`] per coefficient of the
    /// closed-loop polynomial (`degree`).
    pub offset: u32,
    /// Fine points: stride (coarse - 1) + 1.
    pub points: u32,
    /// Fine points per scan step.
    pub stride: u32,
    /// Scan points.
    pub coarse: u32,
    /// Plant poles at z = 1.
    pub integrators: u32,
    /// Plant poles outside the unit circle.
    pub unstable: u32,
    /// G(1), or lim (z-1)^{m_p} G(z) with plant integrators (only its sign is used).
    pub g1: f32,
    pub ts: f32,
    /// z - 1 at the first grid point.
    pub e1_re: f32,
    pub e1_im: f32,
    /// (pi - theta_1) / 2: what arg(z - 1) turns by from the first grid point to z = -1.
    pub tail: f32,
    /// Spans in the span skip's prefix (`scan_spans`), 0 for none.
    pub prefix: u32,
    /// Degree of the closed-loop polynomial whose rows follow the prefix's floats
    /// ([`routh::polynomial_rows`]); 0 for none, and then the ranking batch keeps the Nyquist
    /// count.
    pub degree: u32,
}

impl Header {
    /// Spans of [`SPAN`] scan steps (the last may be shorter).
    pub fn spans(&self) -> usize {
        (self.coarse as usize - 1).div_ceil(SPAN)
    }

    /// Floats of this scenario's table.
    pub fn floats(&self) -> usize {
        self.polynomial() + self.polynomial_floats()
    }

    /// First float of the closed-loop polynomial's rows, from the table's start.
    fn polynomial(&self) -> usize {
        6 * self.points as usize + 3 * self.coarse as usize + 3 * self.spans() + 3
    }

    fn polynomial_floats(&self) -> usize {
        match self.degree {
            0 => 0,
            n => POLY_ROW * (n as usize + 1),
        }
    }
}

/// The largest distance of each t_j over the fine points `fa..=fb` from the chord between t_j
/// at its ends, at the place x(f) in [0, 1] along the chord: in f64 from the f32 table `fine`
/// (the scenario's, from its first float), rounded up. One x for the three terms, so that W,
/// their sum with the gains, stays within sum |k_j| D_j of W's own chord at x(f).
fn deviations(fine: &[f32], fa: usize, fb: usize, x: impl Fn(usize) -> f64) -> [f32; 3] {
    let at = |f: usize, j: usize| (fine[6 * f + 2 * j] as f64, fine[6 * f + 2 * j + 1] as f64);
    std::array::from_fn(|j| {
        let (ta, tb) = (at(fa, j), at(fb, j));
        let mut dev = 0.0f64;
        for f in fa..=fb {
            let (x, t) = (x(f), at(f, j));
            let lin = (ta.0 + x * (tb.0 - ta.0), ta.1 + x * (tb.1 - ta.1));
            dev = dev.max((t.0 - lin.0).hypot(t.1 - lin.1));
        }
        (dev * (1.0 + 1e-6)) as f32
    })
}

/// The span skip's table (`scan_spans`): per span of [`SPAN`] scan steps, from scan point
/// k SPAN to the next (or to the last), the [`deviations`] of its fine points, x linear in the
/// fine index.
fn span_deviations(fine: &[f32], points: usize, stride: usize) -> Vec<[f32; 3]> {
    let coarse = (points - 1) / stride + 1;
    (0..coarse - 1)
        .step_by(SPAN)
        .map(|a| {
            let (fa, fb) = (stride * a, (stride * (a + SPAN)).min(points - 1));
            deviations(fine, fa, fb, |f| (f - fa) as f64 / (fb - fa) as f64)
        })
        .collect()
}

/// The span skip's tube per unit gain over a span (or the prefix) with deviations `d` and the
/// band cut's bounds `m` at its start: CUT_MARGIN D_j + SPAN_ROUNDING M_j in f64, rounded up, so
/// that a lane's tube, CUT_MARGIN E plus the rounding allowance SPAN_ROUNDING
/// (1 + |kp| M0 + |ki| M1 + |kd| M2), is sum |k_j| T_j + SPAN_ROUNDING (`scan_spans`).
fn tube(d: &[f32; 3], m: &[f32; 3]) -> [f32; 3] {
    std::array::from_fn(|j| {
        let t = CUT_MARGIN as f64 * d[j] as f64 + SPAN_ROUNDING as f64 * m[j] as f64;
        (t * (1.0 + 1e-6)) as f32
    })
}

/// How tight the prefix's chord must be for each of t0 and t1 alone: its deviation at most
/// this fraction of the term's least magnitude over the prefix.
///
/// Why a prefix: below the loop's corners W is dominated by the integral term t1 (or, without
/// it, by the flat kp t0), and every span there is far from 0: on the paper's loop under
/// `tune --ms-max 1.4` no individual reads one of the first 5 spans, yet each was a test of
/// its own. A chord over all of them clears them with one test, if its deviations are
/// measured along t1: t1 ~ 1/w runs along a line but not at a steady pace in the grid's
/// index, which put the linear deviation of a 5-span chord above |W| there. Measured on that
/// run's individuals, the chord over spans 0 to 4 (t0's deviation 0.49 of |t0|, t1's 0.15)
/// clears every lane; over spans 0 to 5 (1.19 and 1.18) none.
const PREFIX_TIGHTNESS: f64 = 0.5;

/// The span skip's prefix (`scan_spans`): the most spans from the band's start, at least 2
/// and short of the band's end, over which one chord keeps t0 and t1 within
/// [`PREFIX_TIGHTNESS`] (0: none), with its [`deviations`], x where t1 projects on its chord.
fn prefix(fine: &[f32], points: usize, stride: usize) -> (u32, [f32; 3]) {
    let coarse = (points - 1) / stride + 1;
    let at = |f: usize, j: usize| (fine[6 * f + 2 * j] as f64, fine[6 * f + 2 * j + 1] as f64);
    let mut best = (0, [0.0; 3]);
    for k in 2.. {
        if k * SPAN >= coarse - 1 {
            break;
        }
        let fb = stride * k * SPAN;
        let (ta, tb) = (at(0, 1), at(fb, 1));
        let d = (tb.0 - ta.0, tb.1 - ta.1);
        let nn = d.0 * d.0 + d.1 * d.1;
        if !(nn > 0.0 && nn.is_finite()) {
            break;
        }
        let x = |f: usize| {
            let t = at(f, 1);
            (((t.0 - ta.0) * d.0 + (t.1 - ta.1) * d.1) / nn).clamp(0.0, 1.0)
        };
        let dev = deviations(fine, 0, fb, x);
        let tight = (0..2).all(|j| {
            let least = (0..=fb)
                .map(|f| at(f, j).0.hypot(at(f, j).1))
                .fold(f64::INFINITY, f64::min);
            dev[j] as f64 <= PREFIX_TIGHTNESS * least
        });
        if !tight {
            break;
        }
        best = (k as u32, dev);
    }
    best
}

/// One individual's result. Keep in sync with `struct MarginOut` in `shaders/margins.wgsl`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct MarginOut {
    /// The worst Ms over the scenarios (+inf for non-finite gains or 1 + L = 0 on the grid).
    pub ms: f32,
    /// 1 when stable on every scenario.
    pub stable: u32,
    /// The count of the first scenario where it is unstable (else of the last one), in half
    /// turns, and what stability needs: for diagnostics.
    pub half_turns: i32,
    pub expected: i32,
    /// The worst (smallest, signed) phase margin in degrees over the gain crossovers on the grid
    /// and over the scenarios; +inf where there is none. Computed only by a batch built
    /// [`MarginBatch::with_classical`] (else +inf).
    pub pm_deg: f32,
    /// The worst gain margin (closest to 1 in ratio, upwards or downwards) over the phase
    /// crossovers and the scenarios; +inf where there is none. Only with
    /// [`MarginBatch::with_classical`].
    pub gm: f32,
}

impl MarginOut {
    /// Where the worst over the scenarios starts: Ms 0, stable, no crossing.
    const FOLD_START: MarginOut = MarginOut {
        ms: 0.0,
        stable: 1,
        half_turns: 0,
        expected: 0,
        pm_deg: f32::INFINITY,
        gm: f32::INFINITY,
    };

    /// One more scenario's least |W|^2 `q` into the worst Ms so far (a NaN Ms, none expected
    /// from finite gains, counts as infinite).
    #[inline(always)]
    fn fold_ms(&mut self, q: f32) {
        let ms = 1.0 / q.sqrt();
        self.ms = self.ms.max(if ms.is_finite() { ms } else { f32::INFINITY });
    }

    /// One more scenario's verdict: stable while every scenario is, with the count of the first
    /// one where it is not.
    #[inline(always)]
    fn fold_verdict(&mut self, stable: u32, half_turns: i32, expected: i32) {
        if self.stable == 1 {
            self.half_turns = half_turns;
            self.expected = expected;
            self.stable = stable;
        }
    }

    /// What an individual with non-finite gains gets: unstable, every figure infinite.
    pub const NON_FINITE: MarginOut = MarginOut {
        ms: f32::INFINITY,
        stable: 0,
        half_turns: 0,
        expected: 0,
        pm_deg: f32::INFINITY,
        gm: f32::INFINITY,
    };
}

/// The tables of one or more scenarios (an ensemble), built once.
#[derive(Debug, Clone)]
pub struct MarginBatch {
    pub headers: Vec<Header>,
    pub table: Vec<f32>,
    /// Each scenario's grid (rad/s), for reports.
    pub omega: Vec<Vec<f64>>,
    /// Also the worst phase and gain margins per individual ([`MarginOut::pm_deg`],
    /// [`MarginOut::gm`]): a few more operations per scan step, so off unless asked for.
    pub classical: bool,
    /// Set by [`MarginBatch::for_ranking`]: [`MarginBatch::evaluate`] then computes only what
    /// a constrained ranking reads.
    pub ranking: Option<Needs>,
    /// Where only Ms is computed, the scan passes over spans that cannot hold its minimum
    /// (`scan`); on unless turned off ([`MarginBatch::with_span_skip`]), for studies and tests.
    pub span_skip: bool,
}

/// The figures a constrained ranking reads ([`MarginBatch::for_ranking`]): an unstable
/// individual is infeasible whatever its figures, which the ranking does not read
/// (`constrained::violation`), so it keeps the scan's unrefined ones (its Ms over the scan
/// points, a lower bound of the refined one; its chords' linear phase margin and gain-margin
/// key); a stable one gets the refined figures asked for. A figure not asked for is NaN (Ms)
/// or +inf (PM, GM).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Needs {
    pub ms: bool,
    pub pm: bool,
    pub gm: bool,
}

/// [`crate::freq::gpu::Params::flags`] bits: which figures, and the ranking's shortcuts.
pub const FLAG_MS: u32 = 1;
pub const FLAG_PM: u32 = 2;
pub const FLAG_GM: u32 = 4;
pub const FLAG_LEAN: u32 = 8;
/// Set where only Ms is computed and [`MarginBatch::span_skip`] is on: the scan skips spans
/// (`scan`).
pub const FLAG_SKIP: u32 = 16;

/// The batch grid of the sampled loop `model` with open-loop facts `ol`.
/// The fine grid of the sampled loop `model` (open-loop facts `ol`): `stride` points per scan
/// step of at most `du`, a whole number of scan steps.
pub fn batch_grid(
    model: &LoopModel,
    ol: &nyquist::OpenLoop,
    du: f64,
    stride: usize,
    decades: f64,
) -> Vec<f64> {
    let hi = model.omega_nyquist();
    let mut lo = hi * 10f64.powf(-decades);
    if let Some(slow) = ol.slowest_pole_rad_s {
        lo = lo.min(0.01 * slow);
    }
    let wc = 1.0 / model.loop_delay();
    grid::warped_n(lo, hi, wc, stride * grid::steps(lo, hi, wc, du) + 1)
}

impl MarginBatch {
    /// The tables on the batch grid ([`BATCH_DU`], [`BATCH_STRIDE`], [`BATCH_DECADES`]).
    pub fn new(scenarios: &[Scenario]) -> Result<Self> {
        MarginBatch::with_grid(scenarios, BATCH_DU, BATCH_STRIDE, BATCH_DECADES)
    }

    /// The tables on another grid (scan step `du` in u, `stride` fine points a step, `decades`
    /// below pi/Ts): for studies of the grid's accuracy.
    pub fn with_grid(scenarios: &[Scenario], du: f64, stride: usize, decades: f64) -> Result<Self> {
        if !(du > 0.0 && du.is_finite() && decades > 0.0 && decades.is_finite() && stride >= 1) {
            return Err(Error::invalid(
                "margin grid",
                "step, stride and span must be > 0",
            ));
        }
        if scenarios.is_empty() {
            return Err(Error::invalid("margins", "needs at least one scenario"));
        }
        let mut headers = Vec::with_capacity(scenarios.len());
        let mut table = Vec::new();
        let mut omega = Vec::with_capacity(scenarios.len());
        for sc in scenarios {
            let model = LoopModel::sampled(sc);
            let ol = nyquist::open_loop(sc);
            if ol.on_circle > 0 {
                return Err(Error::invalid(
                    "plant",
                    "has poles on the unit circle away from z = 1: its Nyquist count is undefined",
                ));
            }
            if !ol.g1.is_finite() || ol.g1 == 0.0 {
                return Err(Error::invalid("plant", "its gain at z = 1 is not finite"));
            }
            let w = batch_grid(&model, &ol, du, stride, decades);
            let coarse = (w.len() - 1) / stride + 1;
            let offset = u32::try_from(table.len())
                .map_err(|_| Error::invalid("margins", "the tables exceed 2^32 floats"))?;
            let last = w.len() - 1;
            for (i, &wi) in w.iter().enumerate() {
                let g = model.plant(wi);
                let b = model.controller_basis(wi);
                for bj in b {
                    let t = bj * g;
                    // At theta = pi the response is real; rounding would invent a crossing.
                    let im = if i == last { 0.0 } else { t.im };
                    table.push(t.re as f32);
                    table.push(im as f32);
                }
            }
            // The band cut's bounds (`scan`): per scan point c, the largest |t_j| of the f32
            // table over the fine points from stride c on, rounded up.
            let fine = &table[offset as usize..];
            let mut suffix = [0.0f64; 3];
            let mut bounds = vec![[0.0f32; 3]; coarse];
            for i in (0..w.len()).rev() {
                for (j, m) in suffix.iter_mut().enumerate() {
                    let v = (fine[6 * i + 2 * j] as f64).hypot(fine[6 * i + 2 * j + 1] as f64);
                    *m = m.max(v);
                }
                if i % stride == 0 {
                    bounds[i / stride] = suffix.map(|m| (m * (1.0 + 1e-6)) as f32);
                }
            }
            table.extend(bounds.iter().flatten());
            let dev = span_deviations(&table[offset as usize..], w.len(), stride);
            let (prefix, prefix_dev) = prefix(&table[offset as usize..], w.len(), stride);
            for (d, m) in dev.iter().zip(bounds.iter().step_by(SPAN)) {
                table.extend(tube(d, m));
            }
            table.extend(tube(&prefix_dev, &bounds[0]));
            let degree = match routh::polynomial_rows(sc) {
                Some((n, rows)) => {
                    table.extend(rows);
                    n as u32
                }
                None => 0,
            };
            if table[offset as usize..].iter().any(|v| !v.is_finite()) {
                return Err(Error::invalid(
                    "plant",
                    "its frequency response overflows f32 on the margin grid",
                ));
            }
            let theta1 = w[0] * sc.plant.ts;
            let e1 = z_minus_one(theta1);
            headers.push(Header {
                offset,
                points: w.len() as u32,
                stride: stride as u32,
                coarse: coarse as u32,
                integrators: ol.integrators as u32,
                unstable: ol.unstable as u32,
                g1: ol.g1 as f32,
                ts: sc.plant.ts as f32,
                e1_re: e1.re as f32,
                e1_im: e1.im as f32,
                tail: (0.5 * (std::f64::consts::PI - theta1)) as f32,
                prefix,
                degree,
            });
            omega.push(w);
        }
        Ok(MarginBatch {
            headers,
            table,
            omega,
            classical: false,
            ranking: None,
            span_skip: true,
        })
    }

    /// The same tables, also computing the phase and gain margins per individual (or not).
    pub fn with_classical(mut self, on: bool) -> Self {
        self.classical = on;
        self
    }

    /// The same tables, for ranking under constraints: [`MarginBatch::evaluate`] (and the
    /// shader built from this batch) computes only what `needs` says, refined only for stable
    /// individuals ([`Needs`]). [`MarginBatch::individual`] still computes every figure.
    pub fn for_ranking(mut self, needs: Needs) -> Self {
        self.ranking = Some(needs);
        self
    }

    /// The same tables, with the span skip on or off (the results differ at most in which
    /// second local minimum of |1 + L| is refined).
    pub fn with_span_skip(mut self, on: bool) -> Self {
        self.span_skip = on;
        self
    }

    /// The same tables, with the span skip's prefix (`scan_spans`) turned off: for studies and
    /// tests (the results differ at most in which second local minimum of |1 + L| is refined).
    pub fn without_prefix(mut self) -> Self {
        for h in &mut self.headers {
            h.prefix = 0;
        }
        self
    }

    /// The same tables without the closed-loop polynomials: the ranking batch then judges
    /// stability by the Nyquist count, as the other batches do (for studies and tests).
    pub fn without_polynomial(mut self) -> Self {
        for h in &mut self.headers {
            h.degree = 0;
        }
        self
    }

    /// What [`MarginBatch::evaluate`] computes, as the shader's flags.
    pub fn flags(&self) -> u32 {
        self.with_skip(match self.ranking {
            Some(n) => {
                FLAG_LEAN
                    | if n.ms { FLAG_MS } else { 0 }
                    | if n.pm { FLAG_PM } else { 0 }
                    | if n.gm { FLAG_GM } else { 0 }
            }
            None if self.classical => FLAG_MS | FLAG_PM | FLAG_GM,
            None => FLAG_MS,
        })
    }

    /// `flags` with [`FLAG_SKIP`] where it applies.
    fn with_skip(&self, flags: u32) -> u32 {
        let ms_only = flags & (FLAG_MS | FLAG_PM | FLAG_GM) == FLAG_MS;
        flags
            | if ms_only && self.span_skip {
                FLAG_SKIP
            } else {
                0
            }
    }

    /// Grid points per individual, summed over the scenarios.
    pub fn points(&self) -> usize {
        self.headers.iter().map(|h| h.points as usize).sum()
    }

    /// Every individual's worst Ms and stability verdict, on all cores, in blocks of
    /// [`WIDE_LANES`] individuals where the CPU has AVX-512, else of [`LANES`].
    pub fn evaluate(
        &self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        out: &mut [MarginOut],
    ) -> Result<()> {
        if wide_lanes() {
            self.evaluate_in_blocks::<WIDE_LANES>(kp, kd, ki, out)
        } else {
            self.evaluate_in_blocks::<LANES>(kp, kd, ki, out)
        }
    }

    /// [`MarginBatch::evaluate`] in blocks of `N` individuals side by side, whatever the CPU
    /// (for tests and benches; the results do not depend on `N`).
    pub fn evaluate_in_blocks<const N: usize>(
        &self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        out: &mut [MarginOut],
    ) -> Result<()> {
        same_lengths(kp, kd, ki, out)?;
        let flags = self.flags();
        if flags & FLAG_SKIP != 0 {
            let lean = flags & FLAG_LEAN != 0;
            let chunk = GROUPED_CHUNK;
            out.par_chunks_mut(chunk).enumerate().for_each(|(c, o)| {
                let r = c * chunk..c * chunk + o.len();
                let g = [&kp[r.clone()], &kd[r.clone()], &ki[r]];
                grouped_ms::<N>(&self.headers, &self.table, g, lean, o);
            });
            return Ok(());
        }
        let chunk = CHUNK.div_ceil(N) * N;
        out.par_chunks_mut(chunk).enumerate().for_each(|(c, o)| {
            for (b, ob) in o.chunks_mut(N).enumerate() {
                let base = c * chunk + b * N;
                let [a, b, c] = lanes::<N>([kp, kd, ki], |l| base + l.min(ob.len() - 1));
                let r = self.block::<N>(flags, &a, &b, &c);
                ob.copy_from_slice(&r[..ob.len()]);
            }
        });
        Ok(())
    }

    /// The individuals at `idx` only (the rest of `out` untouched): for evaluators that need
    /// margins of part of a population.
    pub fn evaluate_subset(
        &self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        idx: &[u32],
        out: &mut [MarginOut],
    ) -> Result<()> {
        let n = same_lengths(kp, kd, ki, out)?;
        if idx.iter().any(|&i| i as usize >= n) {
            return Err(Error::invalid(
                "subset",
                "an index is outside the population",
            ));
        }
        let results = if wide_lanes() {
            self.subset_in_blocks::<WIDE_LANES>(kp, kd, ki, idx)
        } else {
            self.subset_in_blocks::<LANES>(kp, kd, ki, idx)
        };
        for (&i, r) in idx.iter().zip(results) {
            out[i as usize] = r;
        }
        Ok(())
    }

    fn subset_in_blocks<const N: usize>(
        &self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        idx: &[u32],
    ) -> Vec<MarginOut> {
        let flags = self.flags();
        idx.par_chunks(N)
            .flat_map_iter(|ix| {
                let [a, b, c] = lanes::<N>([kp, kd, ki], |l| ix[l.min(ix.len() - 1)] as usize);
                let r = self.block::<N>(flags, &a, &b, &c);
                r.into_iter().take(ix.len())
            })
            .collect()
    }

    /// One individual over every scenario, every figure (classical ones where the batch is
    /// [`MarginBatch::with_classical`]), whatever [`MarginBatch::for_ranking`] says.
    pub fn individual(&self, kp: f32, kd: f32, ki: f32) -> MarginOut {
        let flags = self.with_skip(if self.classical {
            FLAG_MS | FLAG_PM | FLAG_GM
        } else {
            FLAG_MS
        });
        self.block::<LANES>(flags, &[kp; LANES], &[kd; LANES], &[ki; LANES])[0]
    }

    fn block<const N: usize>(
        &self,
        flags: u32,
        kp: &[f32; N],
        kd: &[f32; N],
        ki: &[f32; N],
    ) -> [MarginOut; N] {
        let (h, t, g) = (&self.headers[..], &self.table[..], [kp, kd, ki]);
        let (lean, skip) = (flags & FLAG_LEAN != 0, flags & FLAG_SKIP != 0);
        match flags & (FLAG_MS | FLAG_PM | FLAG_GM) {
            0 => block::<false, false, false, N>(h, t, g, lean, false),
            FLAG_MS => block::<true, false, false, N>(h, t, g, lean, skip),
            FLAG_PM => block::<false, true, false, N>(h, t, g, lean, false),
            FLAG_GM => block::<false, false, true, N>(h, t, g, lean, false),
            f if f == FLAG_MS | FLAG_PM => block::<true, true, false, N>(h, t, g, lean, false),
            f if f == FLAG_MS | FLAG_GM => block::<true, false, true, N>(h, t, g, lean, false),
            f if f == FLAG_PM | FLAG_GM => block::<false, true, true, N>(h, t, g, lean, false),
            _ => block::<true, true, true, N>(h, t, g, lean, false),
        }
    }
}

/// The population's size, if the gains and the output agree on it.
fn same_lengths(kp: &[f32], kd: &[f32], ki: &[f32], out: &[MarginOut]) -> Result<usize> {
    let n = kp.len();
    if kd.len() != n || ki.len() != n || out.len() != n {
        return Err(Error::invalid(
            "population",
            "kp, kd, ki and the output differ in length",
        ));
    }
    Ok(n)
}

/// Individuals evaluated side by side on the CPU: the scan over the grid runs on all of them at
/// once, in vector registers (8 f32 fill an AVX2 register; 16 spilled the scan's state to the
/// stack and ran 20 % slower); the shader runs one individual per invocation with the same
/// operations.
pub const LANES: usize = 8;

/// Individuals side by side where the CPU has AVX-512, whose 32 registers of 16 f32 hold the
/// scan's state of 16 as AVX2's 16 registers hold that of 8 (`wide_lanes`).
pub const WIDE_LANES: usize = 16;

/// Individuals a rayon task evaluates: a few blocks, so that the tasks outnumber the cores.
const CHUNK: usize = 128;

/// Individuals a rayon task evaluates where Ms alone is asked for ([`grouped_ms`]): the more
/// individuals, the fuller the refinement's passes, while a population of 4096 still makes 16
/// tasks.
const GROUPED_CHUNK: usize = 256;

/// Whether blocks of [`WIDE_LANES`] run in vector registers here: the AVX-512 subset that
/// `block`'s widest version is built for.
fn wide_lanes() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512dq")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// atan(a) = a P(a^2) on [0, 1], a least-squares fit equioscillating to 1.7e-6 rad (in f32).
const ATAN: [f32; 6] = [
    0.999_977_2,
    -0.332_622_83,
    0.193_540_33,
    -0.116_426_36,
    0.052_647_196,
    -0.011_719_069,
];

/// arg w = atan2(w.1, w.0) to 2e-6 rad, signed zeros as atan2 (arg(-0, x < 0) = -pi): without
/// branches, so that it runs across the lanes in vector registers (a call to libm's atan2 per
/// lane cost a third of the margins' time). The Nyquist count only rounds a sum of three of
/// them to a multiple of pi. The shader's `arg`, operation for operation.
#[inline(always)]
fn arg(w: (f32, f32)) -> f32 {
    let (ax, ay) = (w.0.abs(), w.1.abs());
    let hi = ax.max(ay);
    let a = if hi > 0.0 { ax.min(ay) / hi } else { 0.0 };
    let s = a * a;
    let p = ATAN[5]
        .mul_add(s, ATAN[4])
        .mul_add(s, ATAN[3])
        .mul_add(s, ATAN[2])
        .mul_add(s, ATAN[1])
        .mul_add(s, ATAN[0]);
    let r = p * a;
    let r = if ay > ax {
        std::f32::consts::FRAC_PI_2 - r
    } else {
        r
    };
    let r = if w.0.is_sign_negative() {
        std::f32::consts::PI - r
    } else {
        r
    };
    r.copysign(w.1)
}

/// W = 1 + L at fine point `i` (the shader's `w_at`).
#[inline(always)]
fn w_at(t: &[f32], i: usize, kp: f32, kd: f32, ki: f32) -> (f32, f32) {
    w_row(row(t, i), kp, kd, ki)
}

/// Fine point `i`'s row of the table: t0, t1, t2 as (re, im). Taken once for all lanes, so that
/// its bounds are checked once.
#[inline(always)]
fn row(t: &[f32], i: usize) -> &[f32; 6] {
    t[6 * i..6 * i + 6].try_into().expect("a row is 6 floats")
}

/// W = 1 + L from a fine point's row ([`row`]).
#[inline(always)]
fn w_row(r: &[f32; 6], kp: f32, kd: f32, ki: f32) -> (f32, f32) {
    let re = kp.mul_add(r[0], ki.mul_add(r[2], kd.mul_add(r[4], 1.0)));
    let im = kp.mul_add(r[1], ki.mul_add(r[3], kd * r[5]));
    (re, im)
}

#[inline(always)]
fn norm2(w: (f32, f32)) -> f32 {
    w.0.mul_add(w.0, w.1 * w.1)
}

/// +1 / -1 when the chord from `a` to `b` crosses the negative real axis downwards / upwards
/// (`freq::nyquist::crossing`); `cross` = a.re b.im - a.im b.re.
#[inline(always)]
fn crossing(a: (f32, f32), b: (f32, f32), cross: f32) -> i32 {
    let down = (a.1 >= 0.0) & (b.1 < 0.0) & (cross > 0.0);
    let up = (a.1 < 0.0) & (b.1 >= 0.0) & (cross < 0.0);
    i32::from(down) - i32::from(up)
}

/// The crossings of the fine chords under the scan chord ending at scan point `c` (stride `s`),
/// for one lane's gains `g` = (kp, kd, ki): where the scan chord turns by pi/4 or more.
#[inline(always)]
fn fine_crossings(t: &[f32], s: usize, c: usize, g: [f32; 3]) -> i32 {
    let [kp, kd, ki] = g;
    let mut turns = 0;
    let mut f = w_at(t, s * (c - 1), kp, kd, ki);
    for j in 1..=s {
        let e = w_at(t, s * (c - 1) + j, kp, kd, ki);
        turns += crossing(f, e, cross(f, e));
        f = e;
    }
    turns
}

#[inline(always)]
fn cross(a: (f32, f32), b: (f32, f32)) -> f32 {
    a.0 * b.1 - a.1 * b.0
}

/// Point `i` with |W|^2 = `v` between neighbours `before` and `after`: if it is a local minimum,
/// it enters the two deepest so far (v1, i1, v2, i2). Selects of whole values, so that the
/// compiler keeps them in vector registers.
#[inline(always)]
fn insert_minimum(
    m: (f32, u32, f32, u32),
    before: f32,
    v: f32,
    after: f32,
    i: u32,
) -> (f32, u32, f32, u32) {
    let (v1, i1, v2, i2) = m;
    let is_min = (v < before) & (v <= after);
    let lt1 = is_min & (v < v1);
    let lt2 = is_min & !lt1 & (v < v2);
    (
        if lt1 { v } else { v1 },
        if lt1 { i } else { i1 },
        if lt1 {
            v1
        } else if lt2 {
            v
        } else {
            v2
        },
        if lt1 {
            i1
        } else if lt2 {
            i
        } else {
            i2
        },
    )
}

/// What the scan leaves per individual: the two deepest local minima of |W|^2 on the scan
/// points before the individual's cut (a sharp peak of |S| can be sampled below a broad one;
/// both are refined), the stability verdict, and the worst crossing chords.
struct Scan<const N: usize> {
    first: [u32; N],
    second: [u32; N],
    /// The deepest |W|^2 on the scan points (the scan's Ms of an individual not refined), with
    /// the span skip's Q.
    v_first: [f32; N],
    stable: [u32; N],
    half_turns: [i32; N],
    expected: [i32; N],
    /// W at pi/Ts, for the classical margins (`scan` only; `scan_spans` leaves 0).
    last_re: [f32; N],
    last_im: [f32; N],
    /// With the classical margins: the scan chord (ending at scan point `pm_chord`, 0: none)
    /// with the worst gain crossover and its key, and the same for the phase crossovers.
    pm_chord: [u32; N],
    gm_chord: [u32; N],
    pm_key: [f32; N],
    gm_key: [f32; N],
}

/// The worst-phase-margin key of a gain crossover at W = 1 + L with |L| = 1: there
/// |W| = 2 sin(|PM|/2), and PM < 0 exactly where Im L > 0, so the signed |W|^2 orders the
/// crossovers as their phase margins do (smaller: worse).
#[inline(always)]
fn pm_key(w: (f32, f32)) -> f32 {
    let q = norm2(w);
    if w.1 > 0.0 { -q } else { q }
}

/// The phase margin in degrees of a [`pm_key`]: 2 asin(|W|/2), written with atan2 (which the
/// shader's adapters implement accurately, as the Nyquist count needs).
#[inline(always)]
fn pm_of_key(k: f32) -> f32 {
    let s = (0.5 * k.abs().sqrt()).min(1.0);
    let half = s.atan2((1.0 - s * s).max(0.0).sqrt());
    let deg = 2.0 * half * (180.0 / std::f32::consts::PI);
    if k < 0.0 { -deg } else { deg }
}

/// The gain crossover on the chord from `a` to `b` (where |L|^2 - 1 is `la`, `lb`), as a
/// [`pm_key`] (+inf: none); linear in W along the chord.
#[inline(always)]
fn gain_crossing(a: (f32, f32), b: (f32, f32), la: f32, lb: f32) -> f32 {
    let hit = (la < 0.0) != (lb < 0.0);
    let t = la / (la - lb);
    let w = (t.mul_add(b.0 - a.0, a.0), t.mul_add(b.1 - a.1, a.1));
    if hit { pm_key(w) } else { f32::INFINITY }
}

/// |L| at the phase crossover on the chord from `a` to `b` (Im W changes sign with Re L < 0
/// there), or +inf: none.
#[inline(always)]
fn phase_crossing(a: (f32, f32), b: (f32, f32)) -> f32 {
    let hit = (a.1 < 0.0) != (b.1 < 0.0);
    let t = a.1 / (a.1 - b.1);
    let re = t.mul_add(b.0 - a.0, a.0);
    if hit & (re < 1.0) {
        1.0 - re
    } else {
        f32::INFINITY
    }
}

/// How far a gain margin |L| = `r` is from 1, as max(r, 1/r): the worst crossing is the
/// smallest.
#[inline(always)]
fn gm_key(r: f32) -> f32 {
    r.max(1.0 / r)
}

/// |L|^2 - 1 at W.
#[inline(always)]
fn l2m1(w: (f32, f32)) -> f32 {
    let lr = w.0 - 1.0;
    lr.mul_add(lr, w.1 * w.1) - 1.0
}

/// The complex quadratic W(x) = w0 + b x + c2 x^2 through the fine points c - 1, c, c + 1
/// around the chord from fine point `i` (value `p`) to `i + 1` (value `q`), with the centre c
/// kept inside the grid; x = 0 at c. Both crossing refinements start from it.
struct Quadratic {
    c: usize,
    w0: (f32, f32),
    b: (f32, f32),
    c2: (f32, f32),
    p: (f32, f32),
    q: (f32, f32),
}

#[inline(always)]
fn quadratic(t: &[f32], i: usize, nf: usize, g: [f32; 3]) -> Quadratic {
    let [kp, kd, ki] = g;
    let c = (i + 1).clamp(1, nf - 2);
    let wb = w_at(t, c - 1, kp, kd, ki);
    let w0 = w_at(t, c, kp, kd, ki);
    let wa = w_at(t, c + 1, kp, kd, ki);
    let b = (0.5 * (wa.0 - wb.0), 0.5 * (wa.1 - wb.1));
    let c2 = (
        0.5 * (-2.0f32).mul_add(w0.0, wa.0 + wb.0),
        0.5 * (-2.0f32).mul_add(w0.1, wa.1 + wb.1),
    );
    let (p, q) = (w_at(t, i, kp, kd, ki), w_at(t, i + 1, kp, kd, ki));
    Quadratic { c, w0, b, c2, p, q }
}

/// |L| at the phase crossover between fine points `i` and `i + 1` (where Im W changes sign), or
/// +inf where Re L > 0 there: Newton's method on Im W(x) = 0 on the complex quadratic through
/// three fine points, as [`gain_crossing_fine`] (the linear estimate is off by up to 5e-4 in GM
/// on lower gain margins, where L turns fast).
#[inline(always)]
fn phase_crossing_fine(t: &[f32], i: usize, nf: usize, g: [f32; 3]) -> f32 {
    let Quadratic { c, w0, b, c2, p, q } = quadratic(t, i, nf, g);
    let lo = i as f32 - c as f32;
    let mut x = lo + p.1 / (p.1 - q.1);
    for _ in 0..3 {
        let f = x.mul_add(x.mul_add(c2.1, b.1), w0.1);
        let fp = (2.0 * x).mul_add(c2.1, b.1);
        if fp != 0.0 {
            x = (x - f / fp).clamp(lo, lo + 1.0);
        }
    }
    let re = x.mul_add(x.mul_add(c2.0, b.0), w0.0);
    if re < 1.0 { 1.0 - re } else { f32::INFINITY }
}

/// The gain crossover between fine points `i` and `i + 1` (where |L|^2 - 1 changes sign) as a
/// [`pm_key`]: on the complex quadratic through three fine points around it, Newton's method on
/// |L(x)|^2 - 1 from the chord's linear estimate. Where L runs close to the unit circle the
/// crossing is ill-conditioned along the curve (the phase changes fast while |L| stays near 1),
/// and the linear estimate's O(h^2) error in position moves the phase margin by up to 0.1 deg at
/// the fine step; the quadratic makes it O(h^3).
#[inline(always)]
fn gain_crossing_fine(t: &[f32], i: usize, nf: usize, g: [f32; 3]) -> f32 {
    // The chord's linear estimate is from p, q; x = 0 at the centre point c.
    let Quadratic { c, w0, b, c2, p, q } = quadratic(t, i, nf, g);
    let (lp, lq) = (l2m1(p), l2m1(q));
    let mut x = (i as f32 - c as f32) + lp / (lp - lq);
    let lo = i as f32 - c as f32;
    for _ in 0..3 {
        // L(x) = W(x) - 1 and its derivative.
        let l = (
            x.mul_add(x.mul_add(c2.0, b.0), w0.0) - 1.0,
            x.mul_add(x.mul_add(c2.1, b.1), w0.1),
        );
        let dl = ((2.0 * x).mul_add(c2.0, b.0), (2.0 * x).mul_add(c2.1, b.1));
        let f = l.0.mul_add(l.0, l.1 * l.1) - 1.0;
        let fp = 2.0 * l.0.mul_add(dl.0, l.1 * dl.1);
        if fp != 0.0 {
            x = (x - f / fp).clamp(lo, lo + 1.0);
        }
    }
    let w = (
        x.mul_add(x.mul_add(c2.0, b.0), w0.0),
        x.mul_add(x.mul_add(c2.1, b.1), w0.1),
    );
    pm_key(w)
}

/// Scan points between two tests of the band cut.
pub const CUT_EVERY: usize = 4;

/// Scan steps per span of the span skip (`scan_spans`), which also tests the band cut at every
/// span's end. Measured on the paper's loop with the point-by-point scan it replaced: spans of 4
/// read about as many scan points as spans of 8 but test twice as many spans.
pub const SPAN: usize = 8;

/// The band cut's margin on its bound of |L| and on |W|^2: covers the f32 rounding of W and of
/// the bound (relative 1e-6) and the refinement's quadratic, which dips between fine points by
/// far less than 6 % of |W|^2 on a grid that resolves |W|.
pub const CUT_MARGIN: f32 = 1.0625;

/// The span skip's allowance for rounding, relative to 1 + |kp| M0 + |ki| M1 + |kd| M2 (the band
/// cut's bound at the span's start, which bounds |W| there): W is a sum of terms of at most that
/// size, rounded a few times in f32 at each fine point and at the span's ends, and the chord's
/// distance from 0 is rounded in the same way.
pub const SPAN_ROUNDING: f32 = 4e-6;

/// Lane `l`'s tube over a span whose tubes per unit gain are `d` (`tube`).
#[inline(always)]
fn tube_of<const N: usize>(abs: &[[f32; N]; 3], l: usize, d: &[f32]) -> f32 {
    abs[0][l].mul_add(
        d[0],
        abs[1][l].mul_add(d[1], abs[2][l].mul_add(d[2], SPAN_ROUNDING)),
    )
}

/// Whether the chord from `a` to `b` keeps a distance of more than `r1`, and of more than `r2`,
/// from 0: the distance is |a x b| / |b - a| where the nearest point is inside the chord, else
/// that of the nearer end.
#[inline(always)]
fn clear2(a: (f32, f32), b: (f32, f32), r1: f32, r2: f32) -> (bool, bool) {
    let d = (b.0 - a.0, b.1 - a.1);
    let along = a.0.mul_add(d.0, a.1 * d.1);
    let nn = norm2(d);
    let inside = (along < 0.0) & (-along < nn);
    let x = cross(a, b);
    let ends = norm2(a).min(norm2(b));
    let (rr1, rr2) = (r1 * r1, r2 * r2);
    let (m1, m2) = if inside {
        (x.mul_add(x, -(rr1 * nn)), x.mul_add(x, -(rr2 * nn)))
    } else {
        (ends - rr1, ends - rr2)
    };
    (m1 > 0.0, m2 > 0.0)
}

/// The Nyquist count's start for every lane, before the scan: H = (z - 1)^m (1 + L) at the first
/// grid point relative to H(1)'s sign, and the arg of W at both ends of the band. What the count
/// needs besides the scan's crossings. The shader's start of `scenario`, operation for
/// operation, across the lanes (lane by lane it was a tenth of the batch's instructions).
struct Winding<const N: usize> {
    /// arg H_1 + arg W_end - arg W_1.
    base: [f32; N],
    /// m (pi - theta_1) / 2.
    tail: [f32; N],
    /// m + P, the half turns of a stable loop.
    expected: [i32; N],
    /// H(1) is finite and nonzero.
    valid: [bool; N],
}

#[inline(always)]
fn winding<const N: usize>(
    h: &Header,
    t: &[f32],
    kp: [f32; N],
    kd: [f32; N],
    ki: [f32; N],
) -> Winding<N> {
    let (r1, re) = (row(t, 0), row(t, h.points as usize - 1));
    let mut out = Winding {
        base: [0.0; N],
        tail: [0.0; N],
        expected: [0; N],
        valid: [false; N],
    };
    let mut m = [0.0f32; N];
    let mut h1 = [0.0f32; N];
    let mut hv = [(0.0f32, 0.0f32); N];
    for l in 0..N {
        let integral = ki[l] != 0.0;
        m[l] = h.integrators as f32 + if integral { 1.0 } else { 0.0 };
        let plain = if h.integrators == 0 {
            kp[l].mul_add(h.g1, 1.0)
        } else {
            kp[l] * h.g1
        };
        h1[l] = pick(integral, ki[l] * h.ts * h.g1, plain);
        hv[l] = w_row(r1, kp[l], kd[l], ki[l]);
    }
    for k in 0..=h.integrators {
        for l in 0..N {
            let (a, b) = hv[l];
            let z = (a * h.e1_re - b * h.e1_im, a.mul_add(h.e1_im, b * h.e1_re));
            let turn = (k as f32) < m[l];
            hv[l] = (pick(turn, z.0, a), pick(turn, z.1, b));
        }
    }
    for l in 0..N {
        let w1 = w_row(r1, kp[l], kd[l], ki[l]);
        let last = w_row(re, kp[l], kd[l], ki[l]);
        let sign = if h1[l] > 0.0 { 1.0 } else { -1.0 };
        let first = arg((sign * hv[l].0, sign * hv[l].1));
        out.base[l] = first + (arg(last) - arg(w1));
        out.tail[l] = m[l] * h.tail;
        out.expected[l] = m[l] as i32 + h.unstable as i32;
        out.valid[l] = !(h1[l] == 0.0 || h1[l].is_nan());
    }
    out
}

/// The half turns of H over the band, from the winding's start and the scan's crossings.
/// Rounded half to even, as WGSL's `round` does (and as one vector instruction does, where
/// `f32::round`'s half away from zero takes several).
#[inline(always)]
fn half_turns(base: f32, tail: f32, turns: i32) -> i32 {
    let pi = std::f32::consts::PI;
    ((base + 2.0 * pi * turns as f32 + tail) / pi).round_ties_even() as i32
}

/// The scan over the grid's scan points for `N` individuals: the deepest local minima of
/// |W|^2 and the signed crossings of the negative real axis by the chords; a chord that turns
/// by pi/4 or more is replaced by the fine chords under it (`freq::nyquist` halves such
/// intervals instead).
///
/// The band cut: with M_j the largest |t_j| over the fine points from scan point c to pi/Ts
/// (the host's table), B = |kp| M0 + |ki| M1 + |kd| M2 bounds |L| on every fine point the rest
/// of the scan would read. Once B < 1 there, 1 + L keeps Re > 0: no chord crosses the negative
/// real axis (the count is final but for arg W_end, known before the scan) and no gain crossover
/// is left; |W|^2 >= (1 - B)^2, and a phase crossing there has |L| <= B. So an individual's scan
/// stops (every CUT_EVERY points, with CUT_MARGIN on B and |W|^2) once (1 - B)^2 is above its
/// deepest |W|^2 so far (no later point can be the deepest, so the refined Ms is unchanged),
/// and, with the gain margin, 1/B above its worst gain-margin key; for ranking (`lean`), also
/// once B < 1 where the count already says unstable (an unstable individual is not refined).
/// Only the second minimum can differ from a full scan: it is the second deepest before the
/// cut. The bound holds on the fine points, which is all the batch reads (the refinement's
/// quadratic between them is within the margin).
///
/// Where Ms alone is asked for, `scan_spans` runs instead (the span skip). On the CPU a block
/// stops when all its lanes have, and a lane that has stopped feeds +inf to its minima and
/// gain-margin keys, so that it ends as the shader's invocation does.
#[inline(always)]
fn scan<const MS: bool, const PM: bool, const GM: bool, const N: usize>(
    h: &Header,
    t: &[f32],
    g: [&[f32; N]; 3],
    lean: bool,
) -> Scan<N> {
    // By value: the gains stay in registers instead of being read through the references.
    let (kp, kd, ki) = (*g[0], *g[1], *g[2]);
    let s = h.stride as usize;
    let nf = h.points as usize;
    let nc = h.coarse as usize;
    let bound = &t[6 * nf..6 * nf + 3 * nc];
    // Plain loops, not closures: a closure is not compiled for the vector target of `block`
    // (its mul_add became a libm call).
    let wind = winding(h, t, kp, kd, ki);
    let mut abs = [[0.0f32; N]; 3];
    // The count's start as numbers, for the cut's test across the lanes.
    let (base, tail) = (wind.base, wind.tail);
    let (mut expect, mut invalid) = ([0.0f32; N], [0u32; N]);
    for l in 0..N {
        abs[0][l] = kp[l].abs();
        abs[1][l] = ki[l].abs();
        abs[2][l] = kd[l].abs();
        expect[l] = wind.expected[l] as f32;
        invalid[l] = u32::from(!wind.valid[l]);
    }
    let mut pr = [0.0f32; N];
    let mut pi = [0.0f32; N];
    // |W|^2 at the previous two scan points, and the two deepest local minima (value, index).
    let mut q1 = [0.0f32; N];
    let mut q2 = [f32::INFINITY; N];
    for l in 0..N {
        let w = w_at(t, 0, kp[l], kd[l], ki[l]);
        pr[l] = w.0;
        pi[l] = w.1;
        q1[l] = norm2(w);
    }
    let mut v1 = [f32::INFINITY; N];
    let mut v2 = [f32::INFINITY; N];
    let mut i1 = [0u32; N];
    let mut i2 = [0u32; N];
    let mut turns = [0i32; N];
    // The classical margins: |L|^2 - 1 at the previous scan point, the worst keys so far and
    // their chords.
    let mut pl = [0.0f32; N];
    let mut pk = [f32::INFINITY; N];
    let mut gk = [f32::INFINITY; N];
    let mut pc = [0u32; N];
    let mut gc = [0u32; N];
    if PM {
        for l in 0..N {
            pl[l] = l2m1((pr[l], pi[l]));
        }
    }
    // 0 for a lane still scanning, +inf once cut: added to what enters its minima and keys.
    let mut dead = [0.0f32; N];
    let mut end = nc;
    // The scan point in q1 (the one whose neighbours are known once the next is read).
    let mut at = 0u32;
    let mut c = 1;
    while c < nc {
        let tc = row(t, s * c);
        let mut any_wide = false;
        let mut wide = [false; N];
        for l in 0..N {
            let (re, im) = w_row(tc, kp[l], kd[l], ki[l]);
            if MS {
                let q = re.mul_add(re, im * im) + dead[l];
                let m = insert_minimum((v1[l], i1[l], v2[l], i2[l]), q2[l], q1[l], q, at);
                (v1[l], i1[l], v2[l], i2[l]) = m;
                q2[l] = q1[l];
                q1[l] = q;
            }
            let a = (pr[l], pi[l]);
            let x = cross(a, (re, im));
            let is_wide = (a.0.mul_add(re, a.1 * im) <= x.abs()) & (dead[l] == 0.0);
            let k = crossing(a, (re, im), x);
            turns[l] += if is_wide { 0 } else { k };
            wide[l] = is_wide;
            any_wide |= is_wide;
            if PM {
                let lb = l2m1((re, im));
                let key = gain_crossing(a, (re, im), pl[l], lb);
                let worse = key < pk[l];
                pk[l] = if worse { key } else { pk[l] };
                pc[l] = if worse { c as u32 } else { pc[l] };
                pl[l] = lb;
            }
            if GM {
                let r = gm_key(phase_crossing(a, (re, im))) + dead[l];
                let worse = r < gk[l];
                gk[l] = if worse { r } else { gk[l] };
                gc[l] = if worse { c as u32 } else { gc[l] };
            }
            pr[l] = re;
            pi[l] = im;
        }
        at = c as u32;
        if any_wide {
            // Rare (W turning fast near 0): the fine chords under the wide one, lane by lane.
            for l in 0..N {
                if wide[l] {
                    turns[l] += fine_crossings(t, s, c, [kp[l], kd[l], ki[l]]);
                }
            }
        }
        if c % CUT_EVERY == 0 {
            let m = &bound[3 * c..3 * c + 3];
            let mut live = 0u32;
            for l in 0..N {
                let bl =
                    CUT_MARGIN * abs[0][l].mul_add(m[0], abs[1][l].mul_add(m[1], abs[2][l] * m[2]));
                let d = 1.0 - bl;
                let deepest = v1[l].min(q1[l]);
                let mut done = (!MS || d * d > CUT_MARGIN * deepest) & (!GM || bl * gk[l] < 1.0);
                if lean {
                    // Unstable already: the half turns (rounded, as `half_turns`) are not the
                    // expected ones, in floats so that the test runs across the lanes.
                    let pi = std::f32::consts::PI;
                    let x = (base[l] + 2.0 * pi * turns[l] as f32 + tail[l]) / pi;
                    done |= (invalid[l] != 0) | ((x - expect[l]).abs() > 0.5);
                }
                let cut = done & (bl < 1.0);
                dead[l] = if cut { f32::INFINITY } else { dead[l] };
                live |= u32::from(dead[l] == 0.0);
            }
            if live == 0 {
                end = c + 1;
                break;
            }
        }
        c += 1;
    }
    if end < nc {
        for l in 0..N {
            (pr[l], pi[l]) = w_at(t, nf - 1, kp[l], kd[l], ki[l]);
        }
    }
    // The last scan point is a minimum if below its neighbour (beyond it, |W|^2 = inf).
    if MS {
        for l in 0..N {
            let m = insert_minimum(
                (v1[l], i1[l], v2[l], i2[l]),
                q2[l],
                q1[l],
                f32::INFINITY,
                at,
            );
            (v1[l], i1[l], v2[l], i2[l]) = m;
        }
    }
    let mut stable = [0u32; N];
    let mut half = [0i32; N];
    let mut expected = [0i32; N];
    for l in 0..N {
        // Without a second local minimum, refine the first twice (same result).
        i2[l] = if v2[l] < f32::INFINITY { i2[l] } else { i1[l] };
        let valid = wind.valid[l];
        half[l] = if valid {
            half_turns(base[l], tail[l], turns[l])
        } else {
            0
        };
        expected[l] = wind.expected[l];
        stable[l] = u32::from(valid & (half[l] == wind.expected[l]));
    }
    Scan {
        first: i1,
        second: i2,
        v_first: v1,
        stable,
        half_turns: half,
        expected,
        last_re: pr,
        last_im: pi,
        pm_chord: pc,
        gm_chord: gc,
        pm_key: pk,
        gm_key: gk,
    }
}

/// One lane per entry: the scan points a lane has taken for Ms (`scan_spans`), as a sequence in
/// which the two deepest local minima are kept: their values and scan points, the last two
/// values and the scan point of the last. +inf: no point (yet).
struct Runs<const N: usize> {
    v1: [f32; N],
    i1: [u32; N],
    v2: [f32; N],
    i2: [u32; N],
    q2: [f32; N],
    q1: [f32; N],
    at: [u32; N],
}

impl<const N: usize> Runs<N> {
    fn new() -> Self {
        let inf = [f32::INFINITY; N];
        Runs {
            v1: inf,
            i1: [0; N],
            v2: inf,
            i2: [0; N],
            q2: inf,
            q1: inf,
            at: [0; N],
        }
    }

    /// Lane `l`'s last value enters the two deepest minima if `is_min` (a local minimum).
    /// Selects of whole values, so that the lanes run in vector registers.
    #[inline(always)]
    fn settle(&mut self, l: usize, is_min: bool) {
        let (q, at) = (self.q1[l], self.at[l]);
        let lt1 = is_min & (q < self.v1[l]);
        let lt2 = is_min & !lt1 & (q < self.v2[l]);
        let (v1, i1) = (self.v1[l], self.i1[l]);
        self.v2[l] = pick(lt1, v1, pick(lt2, q, self.v2[l]));
        self.i2[l] = pick_u(lt1, i1, pick_u(lt2, at, self.i2[l]));
        self.v1[l] = pick(lt1, q, v1);
        self.i1[l] = pick_u(lt1, at, i1);
    }

    /// Every lane `l` takes scan point `i` with |W|^2 = `v[l]` (+inf: a separator between
    /// runs): its last value is now known to be a local minimum or not. A local minimum is
    /// rare (about one a lane a run), so the minima are updated only at a point where some lane
    /// has one, which leaves the others as they are.
    #[allow(clippy::needless_range_loop)] // lane by lane, as every loop here
    #[inline(always)]
    fn put_all(&mut self, v: &[f32; N], i: u32) {
        let mut is_min = [false; N];
        let mut any = false;
        for l in 0..N {
            is_min[l] = (self.q1[l] < self.q2[l]) & (self.q1[l] <= v[l]);
            any |= is_min[l];
        }
        if any {
            for (l, &m) in is_min.iter().enumerate() {
                self.settle(l, m);
            }
        }
        for l in 0..N {
            self.q2[l] = self.q1[l];
            self.q1[l] = v[l];
            self.at[l] = i;
        }
    }

    /// Lane `l` starts a run at scan point `i` (|W|^2 = `v`) if `start`: what putting +inf,
    /// then `v`, leaves.
    #[inline(always)]
    fn start(&mut self, l: usize, start: bool, v: f32, i: u32) {
        self.settle(l, start & (self.q1[l] < self.q2[l]));
        self.q2[l] = pick(start, f32::INFINITY, self.q2[l]);
        self.q1[l] = pick(start, v, self.q1[l]);
        self.at[l] = pick_u(start, i, self.at[l]);
    }
}

/// The inner scan points of the span from scan point `a` to `b` for the lanes that need them
/// (`scan_spans`): lanes not `ms_safe` take them for Ms; with `COUNT`, lanes not `count_safe`
/// count the crossings of their scan chords, split into the fine ones where they turn fast.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn read_span<const COUNT: bool, const N: usize>(
    t: &[f32],
    s: usize,
    (a, b): (usize, usize),
    (kp, kd, ki): ([f32; N], [f32; N], [f32; N]),
    (ms_safe, count_safe): ([u32; N], [u32; N]),
    (mut pr, mut pi): ([f32; N], [f32; N]),
    runs: &mut Runs<N>,
    turns: &mut [i32; N],
) {
    // +inf for a lane that does not take the span: it closes the lane's run as the lane's next
    // start (`Runs::start`) would, and never becomes a minimum.
    let mut off = [0.0f32; N];
    for l in 0..N {
        off[l] = f32::from_bits(f32::INFINITY.to_bits() & ms_safe[l]);
    }
    // The span's values first, then the runs: in one loop the runs' minima did not fit the
    // registers beside the gains and W, and went round the stack on every point.
    debug_assert!(b - a <= SPAN, "a span has at most SPAN scan steps");
    let mut q = [[f32::INFINITY; N]; SPAN];
    for (c, qc) in (a + 1..=b).zip(&mut q) {
        let tc = row(t, s * c);
        let mut any_wide = false;
        let mut wide = [false; N];
        for l in 0..N {
            let w = w_row(tc, kp[l], kd[l], ki[l]);
            qc[l] = norm2(w) + off[l];
            if COUNT {
                let p = (pr[l], pi[l]);
                let x = cross(p, w);
                let own = count_safe[l] == 0;
                let is_wide = own & (p.0.mul_add(w.0, p.1 * w.1) <= x.abs());
                let k = crossing(p, w, x);
                turns[l] += k & (!count_safe[l] & !mask(is_wide)) as i32;
                wide[l] = is_wide;
                any_wide |= is_wide;
                (pr[l], pi[l]) = w;
            }
        }
        if COUNT && any_wide {
            // Rare (W turning fast near 0): the fine chords under the wide one.
            for l in 0..N {
                if wide[l] {
                    turns[l] += fine_crossings(t, s, c, [kp[l], kd[l], ki[l]]);
                }
            }
        }
    }
    for (c, qc) in (a + 1..=b).zip(&q) {
        runs.put_all(qc, c as u32);
    }
}

/// The scan where Ms alone is asked for (the span skip), span by span: every lane's result is
/// its own, whatever the block's other lanes do, and equal to the shader's invocation bit for
/// bit.
///
/// Per span of [`SPAN`] scan steps from scan point a to b, W stays within
/// E = |kp| D0 + |ki| D1 + |kd| D2 of the chord from W_a to W_b on every fine point of the span
/// (D_j: the host's span deviations), and the rounding of W adds at most
/// SPAN_ROUNDING (1 + |kp| M0 + |ki| M1 + |kd| M2); the host's table holds both as one tube per
/// unit gain (`tube`). Q, the least |W|^2 on the span ends (a first pass, past the prefix),
/// bounds the deepest fine point from above. Per lane and span:
/// - the count: where the chord keeps clear of 0 by CUT_MARGIN E plus the rounding, the tube
///   around it is convex and misses 0, so every chord under it crosses the negative real axis
///   as the span's chord does, and the span counts as its chord; else its scan chords count,
///   split into the fine ones where they turn fast (as in `scan`);
/// - Ms: where the chord keeps clear by that plus sqrt(CUT_MARGIN Q), no fine point of the span
///   can be the deepest or come within the refinement's reach of it, and the span adds nothing;
///   else its scan points enter the lane's sequence, in whose runs of consecutive spans the two
///   deepest local minima are kept (a run is closed by +inf on both sides).
///
/// The host's prefix (`prefix`: the first spans of the band, where W is dominated by one term
/// and far from 0) is first tested as one span, its deviations measured along t1; a lane that
/// clears it takes its chord and none of its spans.
///
/// A block reads a span's inner scan points when some lane needs them, and each lane takes only
/// what its own tests asked for, so that which lanes share a block changes nothing.
///
/// Without `COUNT` (a ranking batch whose scenario has a closed-loop polynomial), the verdict
/// is `(inside, outside)` from [`routh::routh_blocks`] (all bits set where stable; the sign
/// changes), an unstable lane takes no span, and the spans serve Ms alone.
#[inline(always)]
fn scan_spans<const N: usize, const COUNT: bool>(
    h: &Header,
    t: &[f32],
    g: [&[f32; N]; 3],
    lean: bool,
    (inside, outside): ([u32; N], [i32; N]),
) -> Scan<N> {
    let (kp, kd, ki) = (*g[0], *g[1], *g[2]);
    let s = h.stride as usize;
    let nf = h.points as usize;
    let nc = h.coarse as usize;
    let bound = &t[6 * nf..6 * nf + 3 * nc];
    let tubes = &t[6 * nf + 3 * nc..];
    // The verdict: the count's start, or the closed-loop polynomial's (`routh`, passed in),
    // after which an unstable lane takes nothing more (the ranking refines only stable ones).
    let wind = if COUNT {
        winding(h, t, kp, kd, ki)
    } else {
        let expected =
            std::array::from_fn(|l| (h.integrators + h.unstable) as i32 + i32::from(ki[l] != 0.0));
        Winding {
            base: [0.0; N],
            tail: [0.0; N],
            expected,
            valid: [true; N],
        }
    };
    let mut abs = [[0.0f32; N]; 3];
    for l in 0..N {
        abs[0][l] = kp[l].abs();
        abs[1][l] = ki[l].abs();
        abs[2][l] = kd[l].abs();
    }
    // The block's least |kp|, |ki|, |kd|: the cut's bound of |L| with them is below every lane's.
    let least = abs.map(|a| a.iter().fold(f32::INFINITY, |m, &v| m.min(v)));
    // The first pass: Q over the span ends, and sqrt(CUT_MARGIN Q).
    let r0 = row(t, 0);
    let (mut ar, mut ai) = ([0.0f32; N], [0.0f32; N]);
    let mut vq = [0.0f32; N];
    for l in 0..N {
        (ar[l], ai[l]) = w_row(r0, kp[l], kd[l], ki[l]);
        vq[l] = norm2((ar[l], ai[l]));
    }
    // The ends inside the prefix are left out: W is far from 0 there, which is what the
    // prefix is for.
    let mut c = 0;
    while c < nc - 1 {
        c = (c + SPAN).min(nc - 1).max(h.prefix as usize * SPAN);
        let tc = row(t, s * c);
        for l in 0..N {
            vq[l] = vq[l].min(norm2(w_row(tc, kp[l], kd[l], ki[l])));
        }
    }
    let mut reach = [0.0f32; N];
    for l in 0..N {
        reach[l] = (CUT_MARGIN * vq[l]).sqrt();
    }
    let mut runs = Runs::<N>::new();
    let mut turns = [0i32; N];
    // Per-lane flags as masks (all bits set: true), as wide as the lanes' floats: kept as
    // bools, they were packed to bytes and widened again at every span.
    // Whether the lane took the previous span for Ms.
    let mut in_run = [0u32; N];
    // Past the band cut (or, by the polynomial, unstable).
    let mut done = if COUNT { [0u32; N] } else { inside.map(|m| !m) };
    // The prefix: a lane whose chord over it clears both tests takes the chord's crossing and
    // nothing else there, as a span; when every lane of the block does, its spans are passed
    // over. A lane that does not clear it takes the prefix's spans one by one.
    let pre = h.prefix as usize * SPAN;
    let mut covered = [0u32; N];
    let (mut pr, mut pi) = ([0.0f32; N], [0.0f32; N]);
    let mut jump = false;
    if pre > 0 {
        let d = &tubes[3 * h.spans()..][..3];
        let tb = row(t, s * pre);
        for l in 0..N {
            let wb = w_row(tb, kp[l], kd[l], ki[l]);
            let wa = (ar[l], ai[l]);
            let tube = tube_of(&abs, l, d);
            let (cs, ms) = clear2(wa, wb, tube, tube + reach[l]);
            covered[l] = mask(cs & ms);
            if COUNT {
                let k = crossing(wa, wb, cross(wa, wb));
                turns[l] += k & covered[l] as i32;
            }
            (pr[l], pi[l]) = wb;
        }
        jump = covered.iter().fold(!0, |all, &c| all & c) != 0;
    }
    // Every lane unstable by the polynomial: nothing to read.
    let mut a = if !COUNT && done.iter().all(|&d| d != 0) {
        nc - 1
    } else {
        0
    };
    while a < nc - 1 {
        let (mut count_safe, mut ms_safe) = ([!0u32; N], [!0u32; N]);
        let (mut br, mut bi) = (pr, pi);
        let over_prefix = a == 0 && jump;
        let b = if over_prefix {
            pre
        } else {
            (a + SPAN).min(nc - 1)
        };
        if !over_prefix {
            let d = &tubes[3 * (a / SPAN)..][..3];
            let tb = row(t, s * b);
            // The lanes that took the prefix's chord, while in the prefix.
            let skip = if a < pre { covered } else { [0; N] };
            let (mut read, mut count) = (0u32, 0u32);
            for l in 0..N {
                let wb = w_row(tb, kp[l], kd[l], ki[l]);
                let wa = (ar[l], ai[l]);
                let tube = tube_of(&abs, l, d);
                let (cs, ms) = clear2(wa, wb, tube, tube + reach[l]);
                // A lane past its cut takes nothing more (no chord there crosses).
                ms_safe[l] = mask(ms) | done[l] | skip[l];
                if COUNT {
                    count_safe[l] = mask(cs) | done[l] | skip[l];
                    let k = crossing(wa, wb, cross(wa, wb));
                    turns[l] += k & (count_safe[l] & !skip[l]) as i32;
                }
                read |= !ms_safe[l];
                count |= !count_safe[l];
                (br[l], bi[l]) = wb;
            }
            let count = COUNT && count != 0;
            if (read != 0) | count {
                for l in 0..N {
                    let start = (ms_safe[l] | in_run[l]) == 0;
                    runs.start(l, start, norm2((ar[l], ai[l])), a as u32);
                }
                let (gains, safe, ends) = ((kp, kd, ki), (ms_safe, count_safe), (a, b));
                let (runs, turns) = (&mut runs, &mut turns);
                if count {
                    read_span::<true, N>(t, s, ends, gains, safe, (ar, ai), runs, turns);
                } else {
                    read_span::<false, N>(t, s, ends, gains, safe, (ar, ai), runs, turns);
                }
            }
        }
        // The band cut at the span's end (as in `scan`, per lane). It needs the bound of |L|
        // below 1, which it stays above over most of the band: until the block's least gains
        // bring it there, no lane is cut and the test is passed over. A lane that took the
        // prefix's chord and is cut at the end of one of its spans would be cut at the
        // prefix's end too, where it is tested on its own: the bound of |L| only falls along
        // the band, and the lane's runs and count do not change in between.
        let m = &bound[3 * b..][..3];
        for l in 0..N {
            in_run[l] = !ms_safe[l];
        }
        ar = br;
        ai = bi;
        a = b;
        if CUT_MARGIN * least[0].mul_add(m[0], least[1].mul_add(m[1], least[2] * m[2])) < 1.0 {
            let mut live = 0u32;
            for l in 0..N {
                let bl =
                    CUT_MARGIN * abs[0][l].mul_add(m[0], abs[1][l].mul_add(m[1], abs[2][l] * m[2]));
                let d = 1.0 - bl;
                let deepest = runs.v1[l].min(vq[l]);
                let mut stop = d * d > CUT_MARGIN * deepest;
                if lean && COUNT {
                    let pi = std::f32::consts::PI;
                    let x = (wind.base[l] + 2.0 * pi * turns[l] as f32 + wind.tail[l]) / pi;
                    stop |= !wind.valid[l] | ((x - wind.expected[l] as f32).abs() > 0.5);
                }
                done[l] |= mask(stop & (bl < 1.0));
                live |= !done[l];
            }
            if live == 0 {
                break;
            }
        }
    }
    // +inf closes the last run.
    runs.put_all(&[f32::INFINITY; N], 0);
    let mut stable = [0u32; N];
    let mut half = [0i32; N];
    let mut second = runs.i2;
    // Selects, not branches, so that the lanes stay in vector registers.
    for l in 0..N {
        second[l] = pick_u(runs.v2[l] < f32::INFINITY, runs.i2[l], runs.i1[l]);
        if COUNT {
            let valid = wind.valid[l];
            half[l] = half_turns(wind.base[l], wind.tail[l], turns[l]) & mask(valid) as i32;
            stable[l] = u32::from(valid & (half[l] == wind.expected[l]));
        } else {
            half[l] = wind.expected[l] - outside[l];
            stable[l] = inside[l] & 1;
        }
    }
    Scan {
        first: runs.i1,
        second,
        v_first: std::array::from_fn(|l| runs.v1[l].min(vq[l])),
        stable,
        half_turns: half,
        expected: wind.expected,
        last_re: [0.0; N],
        last_im: [0.0; N],
        pm_chord: [0; N],
        gm_chord: [0; N],
        pm_key: [f32::INFINITY; N],
        gm_key: [f32::INFINITY; N],
    }
}

/// The worst phase margin (degrees; +inf: no gain crossover, or `pm` off) and gain margin
/// (+inf: no phase crossover, or `gm` off) of one individual after the scan: the scan's worst
/// chords refined on the fine points under them ([`gain_crossing_fine`],
/// [`phase_crossing_fine`]), plus the phase crossovers at the ends of the band (L real at w = 0
/// without integral action and at pi/Ts). The shader's `classical`.
#[inline(always)]
fn classical(
    h: &Header,
    t: &[f32],
    chords: (u32, u32),
    last: (f32, f32),
    g: [f32; 3],
    (pm_on, gm_on): (bool, bool),
) -> (f32, f32) {
    let [kp, kd, ki] = g;
    let s = h.stride as usize;
    let nf = h.points as usize;
    let mut pk = f32::INFINITY;
    if pm_on && chords.0 > 0 {
        let base = s * (chords.0 as usize - 1);
        let mut la = l2m1(w_at(t, base, kp, kd, ki));
        for j in 1..=s {
            let lb = l2m1(w_at(t, base + j, kp, kd, ki));
            if (la < 0.0) != (lb < 0.0) {
                pk = pk.min(gain_crossing_fine(t, base + j - 1, nf, g));
            }
            la = lb;
        }
    }
    let mut r_best = f32::INFINITY;
    let mut consider = |r: f32| {
        if gm_key(r) < gm_key(r_best) {
            r_best = r;
        }
    };
    if gm_on {
        if chords.1 > 0 {
            let base = s * (chords.1 as usize - 1);
            let mut a = w_at(t, base, kp, kd, ki);
            for j in 1..=s {
                let b = w_at(t, base + j, kp, kd, ki);
                if phase_crossing(a, b) < f32::INFINITY {
                    consider(phase_crossing_fine(t, base + j - 1, nf, g));
                }
                a = b;
            }
        }
        // L(pi/Ts) is real (the table's last point has Im = 0).
        if last.0 < 1.0 {
            consider(1.0 - last.0);
        }
        // Without integral action or plant integrators, L(0) = kp G(1) is real.
        if ki == 0.0 && h.integrators == 0 && kp * h.g1 < 0.0 {
            consider(-(kp * h.g1));
        }
    }
    let pm = if pk < f32::INFINITY {
        pm_of_key(pk)
    } else {
        f32::INFINITY
    };
    let gm = if r_best < f32::INFINITY {
        1.0 / r_best
    } else {
        f32::INFINITY
    };
    (pm, gm)
}

/// `if c { a } else { b }` by bit masks: the compiler keeps it in vector registers, where a
/// select of a lane of an array became a masked store (microcoded, and slow, on AMD cores).
#[inline(always)]
fn pick(c: bool, a: f32, b: f32) -> f32 {
    pick_m(mask(c), a, b)
}

/// A flag as a mask of the lane's width: all bits set for true.
#[inline(always)]
fn mask(c: bool) -> u32 {
    u32::from(c).wrapping_neg()
}

/// [`pick`] by a mask ([`mask`]).
#[inline(always)]
fn pick_m(m: u32, a: f32, b: f32) -> f32 {
    f32::from_bits((a.to_bits() & m) | (b.to_bits() & !m))
}

/// [`pick_u`] by a mask.
#[inline(always)]
fn pick_mu(m: u32, a: u32, b: u32) -> u32 {
    (a & m) | (b & !m)
}

/// [`pick`] for indices.
#[inline(always)]
fn pick_u(c: bool, a: u32, b: u32) -> u32 {
    pick_mu(mask(c), a, b)
}

/// The smallest |W|^2 near scan point `c` for every lane: the fine points of the two scan steps
/// around it, then the complex quadratic through the fine minimum and its neighbours, minimised
/// in |.|^2 by Newton's method from the vertex of the parabola through the three |W|^2. The
/// shader's `refine`, lane by lane, its branches as selects, so that it runs across the lanes
/// in vector registers: the lanes of a block that share `c` (most, in a population gathered
/// near its optimum) cost one pass, where one pass per lane was a third of the batch's time.
#[inline(always)]
fn refine<const N: usize>(h: &Header, t: &[f32], c: usize, g: [&[f32; N]; 3]) -> [f32; N] {
    let (kp, kd, ki) = (*g[0], *g[1], *g[2]);
    let s = h.stride as usize;
    let nf = h.points as usize;
    let lo = (s * c).saturating_sub(s);
    let hi = (s * c + s).min(nf - 1);
    // W at the fine minimum (w0) and before (wb) and after (wa) it; wa and wb are only read
    // where the minimum is inside the window, so that the loop has set them.
    let z = [0.0f32; N];
    // Flags as lane-wide masks ([`mask`]), as in `scan_spans`.
    let (mut q0, mut inside) = ([f32::INFINITY; N], [0u32; N]);
    let (mut wb_re, mut wb_im, mut w0_re, mut w0_im, mut wa_re, mut wa_im) = (z, z, z, z, z, z);
    let (mut pv_re, mut pv_im) = (z, z);
    let mut capture = [0u32; N];
    for j in lo..=hi {
        let tj = row(t, j);
        let interior = mask(j > lo && j < hi);
        for l in 0..N {
            let (re, im) = w_row(tj, kp[l], kd[l], ki[l]);
            let q = norm2((re, im));
            wa_re[l] = pick_m(capture[l], re, wa_re[l]);
            wa_im[l] = pick_m(capture[l], im, wa_im[l]);
            let lower = q < q0[l];
            q0[l] = pick(lower, q, q0[l]);
            inside[l] = pick_mu(mask(lower), interior, inside[l]);
            wb_re[l] = pick(lower, pv_re[l], wb_re[l]);
            wb_im[l] = pick(lower, pv_im[l], wb_im[l]);
            w0_re[l] = pick(lower, re, w0_re[l]);
            w0_im[l] = pick(lower, im, w0_im[l]);
            capture[l] = mask(lower);
            pv_re[l] = re;
            pv_im[l] = im;
        }
    }
    let mut out = q0;
    for l in 0..N {
        let (wa, wb, w0) = (
            (wa_re[l], wa_im[l]),
            (wb_re[l], wb_im[l]),
            (w0_re[l], w0_im[l]),
        );
        let b = (0.5 * (wa.0 - wb.0), 0.5 * (wa.1 - wb.1));
        let c2 = (
            0.5 * (-2.0f32).mul_add(w0.0, wa.0 + wb.0),
            0.5 * (-2.0f32).mul_add(w0.1, wa.1 + wb.1),
        );
        let (qb, qa) = (norm2(wb), norm2(wa));
        let curv = (-2.0f32).mul_add(q0[l], qb) + qa;
        let vertex = (-(qa - qb) / (2.0 * curv)).clamp(-1.0, 1.0);
        let mut x = if curv > 0.0 { vertex } else { 0.0 };
        for _ in 0..3 {
            let p = (
                x.mul_add(x.mul_add(c2.0, b.0), w0.0),
                x.mul_add(x.mul_add(c2.1, b.1), w0.1),
            );
            let dp = ((2.0 * x).mul_add(c2.0, b.0), (2.0 * x).mul_add(c2.1, b.1));
            let f = dp.0.mul_add(p.0, dp.1 * p.1);
            let fp = 2.0f32.mul_add(c2.0.mul_add(p.0, c2.1 * p.1), norm2(dp));
            let step = (x - f / fp).clamp(-1.0, 1.0);
            x = if fp > 0.0 { step } else { x };
        }
        let p = (
            x.mul_add(x.mul_add(c2.0, b.0), w0.0),
            x.mul_add(x.mul_add(c2.1, b.1), w0.1),
        );
        out[l] = pick_m(inside[l], norm2(p).min(q0[l]), q0[l]);
    }
    out
}

/// The gains of `N` individuals, lane `l` from individual `at(l)`.
#[inline(always)]
fn lanes<const N: usize>(g: [&[f32]; 3], at: impl Fn(usize) -> usize) -> [[f32; N]; 3] {
    let mut out = [[0.0f32; N]; 3];
    for l in 0..N {
        let i = at(l);
        for (o, v) in out.iter_mut().zip(g) {
            o[l] = v[i];
        }
    }
    out
}

/// The gains of the block of `N` individuals from `b` on: a copy of `N` in a row, not a
/// gather; the last block of a population padded with its last individual.
#[inline(always)]
pub(crate) fn block_gains<const N: usize>(g: [&[f32]; 3], b: usize) -> [[f32; N]; 3] {
    let m = (g[0].len() - b).min(N);
    match g.map(|v| <[f32; N]>::try_from(&v[b..b + m])) {
        [Ok(kp), Ok(kd), Ok(ki)] => [kp, kd, ki],
        _ => lanes::<N>(g, |l| b + l.min(m - 1)),
    }
}

/// Ms alone (the span skip) for the individuals of `g` = (kp, kd, ki), into `out`: as many
/// [`block`]s of `N` would give, bit for bit, but with the refinements grouped across all of
/// them. Every block is scanned first; then the scan points to refine, sorted, are refined in
/// passes of `N` individuals that share the point. A block's own passes served only its lanes
/// at each distinct point: 2.6 passes a block on the paper's `tune --ms-max 1.4`, where a
/// lane's result does not depend on the others in its pass (`refine` is lane by lane).
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn grouped_ms<const N: usize>(
    headers: &[Header],
    table: &[f32],
    g: [&[f32]; 3],
    lean: bool,
    out: &mut [MarginOut],
) {
    let n = out.len();
    out.fill(MarginOut::FOLD_START);
    let mut q_peak = vec![f32::INFINITY; n];
    // (scan point, individual) to refine, and the same sorted by scan point.
    let mut todo: Vec<(u32, u32)> = Vec::with_capacity(2 * n);
    let mut sorted: Vec<(u32, u32)> = Vec::with_capacity(2 * n);
    let mut starts = Vec::new();
    let mut verdicts = Vec::new();
    for h in headers {
        let t = &table[h.offset as usize..h.offset as usize + h.floats()];
        todo.clear();
        let polynomial = lean && h.degree > 0;
        if polynomial {
            routh::routh_blocks::<N>(&t[h.polynomial()..], h.degree as usize, g, &mut verdicts);
        }
        for b in (0..n).step_by(N) {
            let m = (n - b).min(N);
            let [kp, kd, ki] = block_gains::<N>(g, b);
            let sc = if polynomial {
                scan_spans::<N, false>(h, t, [&kp, &kd, &ki], lean, verdicts[b / N])
            } else {
                scan_spans::<N, true>(h, t, [&kp, &kd, &ki], lean, ([0; N], [0; N]))
            };
            for l in 0..m {
                let i = b + l;
                if sc.stable[l] == 1 || !lean {
                    q_peak[i] = f32::INFINITY;
                    todo.push((sc.first[l], i as u32));
                    if sc.second[l] != sc.first[l] {
                        todo.push((sc.second[l], i as u32));
                    }
                } else {
                    q_peak[i] = sc.v_first[l];
                }
                out[i].fold_verdict(sc.stable[l], sc.half_turns[l], sc.expected[l]);
            }
        }
        // A counting sort: the scan points are few.
        starts.clear();
        starts.resize(h.coarse as usize + 1, 0usize);
        for &(c, _) in &todo {
            starts[c as usize + 1] += 1;
        }
        for c in 1..starts.len() {
            starts[c] += starts[c - 1];
        }
        sorted.resize(todo.len(), (0, 0));
        for &e in &todo {
            let at = &mut starts[e.0 as usize];
            sorted[*at] = e;
            *at += 1;
        }
        for same in sorted.chunk_by(|x, y| x.0 == y.0) {
            for part in same.chunks(N) {
                let [kp, kd, ki] = lanes::<N>(g, |l| part[l.min(part.len() - 1)].1 as usize);
                let r = refine::<N>(h, t, part[0].0 as usize, [&kp, &kd, &ki]);
                for (l, &(_, i)) in part.iter().enumerate() {
                    q_peak[i as usize] = q_peak[i as usize].min(r[l]);
                }
            }
        }
        for (o, &q) in out.iter_mut().zip(&q_peak) {
            o.fold_ms(q);
        }
    }
    for (((o, kp), kd), ki) in out.iter_mut().zip(g[0]).zip(g[1]).zip(g[2]) {
        if !(kp.is_finite() & kd.is_finite() & ki.is_finite()) {
            *o = MarginOut::NON_FINITE;
        }
    }
}

/// `N` individuals over every scenario: the worst figures, stable when stable on all.
/// `MS`, `PM`, `GM`: which figures; `lean`: an unstable individual keeps the scan's figures
/// (its Ms over the scan points, its chords' linear PM and gain-margin key) unrefined.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn block<const MS: bool, const PM: bool, const GM: bool, const N: usize>(
    headers: &[Header],
    table: &[f32],
    g: [&[f32; N]; 3],
    lean: bool,
    skip: bool,
) -> [MarginOut; N] {
    let mut out = [MarginOut::FOLD_START; N];
    for h in headers {
        let t = &table[h.offset as usize..h.offset as usize + h.floats()];
        let sc = if MS && !PM && !GM && skip {
            if lean && h.degree > 0 {
                let (rows, n) = (&t[h.polynomial()..], h.degree as usize);
                let verdict = routh::routh::<N>(rows, n, (g[0], g[1], g[2]));
                scan_spans::<N, false>(h, t, g, lean, verdict)
            } else {
                scan_spans::<N, true>(h, t, g, lean, ([0; N], [0; N]))
            }
        } else {
            scan::<MS, PM, GM, N>(h, t, g, lean)
        };
        // Each lane's refined |W|^2: one pass over the lanes per distinct scan point to refine
        // (a lane's first and second minima, the second where it differs).
        let mut q_peak = sc.v_first;
        if MS {
            let mut todo = [[u32::MAX; 2]; N];
            for l in 0..N {
                if sc.stable[l] == 1 || !lean {
                    q_peak[l] = f32::INFINITY;
                    todo[l][0] = sc.first[l];
                    todo[l][1] = if sc.second[l] != sc.first[l] {
                        sc.second[l]
                    } else {
                        u32::MAX
                    };
                }
            }
            while let Some(&c) = todo.iter().flatten().find(|&&c| c != u32::MAX) {
                let r = refine(h, t, c as usize, g);
                for l in 0..N {
                    for k in &mut todo[l] {
                        if *k == c {
                            q_peak[l] = q_peak[l].min(r[l]);
                            *k = u32::MAX;
                        }
                    }
                }
            }
        }
        for (l, o) in out.iter_mut().enumerate() {
            let gl = [g[0][l], g[1][l], g[2][l]];
            let refined = sc.stable[l] == 1 || !lean;
            let last = (sc.last_re[l], sc.last_im[l]);
            o.fold_ms(q_peak[l]);
            o.fold_verdict(sc.stable[l], sc.half_turns[l], sc.expected[l]);
            if PM || GM {
                let (pm, gm) = if refined {
                    let chords = (sc.pm_chord[l], sc.gm_chord[l]);
                    classical(h, t, chords, last, gl, (PM, GM))
                } else {
                    let pm = if sc.pm_key[l] < f32::INFINITY {
                        pm_of_key(sc.pm_key[l])
                    } else {
                        f32::INFINITY
                    };
                    (pm, sc.gm_key[l])
                };
                o.pm_deg = o.pm_deg.min(pm);
                if gm_key(gm) < gm_key(o.gm) {
                    o.gm = gm;
                }
            }
        }
    }
    for (l, o) in out.iter_mut().enumerate() {
        if !MS {
            o.ms = f32::NAN;
        }
        if !(g[0][l].is_finite() && g[1][l].is_finite() && g[2][l].is_finite()) {
            *o = MarginOut::NON_FINITE;
        }
    }
    out
}
