//! Gait tracking, the paper's section 5 (Fig. 13): the gait angle is the PID's setpoint, the knee
//! starts at rest, and the error is judged over the last of N strides. Optionally two degrees of
//! freedom: the known reference is also fed forward through the inverse of the delay-free plant
//! model, previewed by the delay, and the PID acts on what remains.
//!
//! Feedforward: with y = G0(s) e^{-Ls} u, the input that makes y = r is u(t) = (G0^{-1} r)(t + L),
//! i.e. num(d/dt) u = den(d/dt) r(t + L). For a numerator of degree 0 (the paper's model) that is
//! u(t) = (den(d/dt) r)(t + L) / K, computed analytically from the spline's derivatives. A numerator
//! with zeros is split into a polynomial part (derivatives again) plus a strictly proper filter of
//! r, integrated from rest. The zero-order hold applies u[k] over [t_k, t_k + Ts), so sample k
//! holds the inverse's average over that interval, previewed by L (one more Ts in the Liu loop
//! order, where u[k] is computed a sample early). Averages rather than point samples: the
//! spline's r'' has a kink at every knot, and point samples of it alias (sample and knot spacings
//! beat) into a slow drift of the slow plant; averages are exact for the derivative terms and
//! leave an O(Ts^2 r'') output error.

use std::path::PathBuf;

use nalgebra::DVector;
use serde::{Deserialize, Serialize};

use crate::batch::Problem;
use crate::config::{Settings, load_plant};
use crate::controller::{Controller, Gains, LoopOrder};
use crate::discretise::{DelayMode, split_delay};
use crate::error::{Error, Result, non_negative, positive};
use crate::gait::{self, Axis, GaitReference, Seam};
use crate::model::{Plant, TransferFunction};
use crate::objective::{Objective, ObjectiveKind};
use crate::scenario::{MAX_HORIZON, Scenario, Setpoint};
use crate::sim64::{self, Evaluation, Trace};

/// Tracking's sample time unless one is given: 103 samples per 1.03 s stride (the paper's 0.1 s
/// would give ten, too few to resolve the swing peak).
pub const DEFAULT_TS: f64 = 0.01;
pub const DEFAULT_STRIDES: usize = 5;
/// Strides over which the setpoint eases in from rest.
pub const DEFAULT_LEAD_IN: f64 = 1.0;
/// deg of RMS error per N m of RMS torque in the tracking cost.
pub const DEFAULT_TORQUE_WEIGHT: f64 = 0.01;
/// Below this many samples per stride the output warns that Ts is coarse.
pub const COARSE_SAMPLES_PER_STRIDE: f64 = 50.0;
/// Stance is 0..60 % of the gait cycle, swing 60..100 %.
pub const STANCE_END_PERCENT: f64 = 60.0;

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
    let lead = tf.num.iter().position(|&c| c != 0.0).unwrap_or(n - 1);
    let num: Vec<f64> = tf.num[lead..].to_vec();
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

/// What a tracking run needs beyond plant, sampling and controller.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackOptions {
    pub strides: usize,
    /// Strides over which the setpoint eases in from rest; 0: the reference from t = 0.
    pub lead_in: f64,
    /// The model whose delay-free inverse is fed forward; `None`: PID alone.
    pub feedforward: Option<Plant>,
    pub torque_weight: f64,
}

impl Default for TrackOptions {
    fn default() -> Self {
        TrackOptions {
            strides: DEFAULT_STRIDES,
            lead_in: DEFAULT_LEAD_IN,
            feedforward: None,
            torque_weight: DEFAULT_TORQUE_WEIGHT,
        }
    }
}

/// A built tracking experiment.
#[derive(Debug, Clone)]
pub struct Tracking {
    /// Setpoint = sampled reference, objective = tracking over the last stride, feedforward set.
    pub scenario: Scenario,
    /// Stride time (s).
    pub period: f64,
    pub strides: usize,
    pub lead_in: f64,
    /// (start, end) of the lead-in ramp in s, when there is one.
    pub lead_in_window: Option<(f64, f64)>,
    /// Feedforward preview (s): the model's delay (+ Ts in the Liu order).
    pub preview: Option<f64>,
}

/// Number of samples k >= 0 with k ts < t (up to rounding).
fn samples_before(t: f64, ts: f64) -> usize {
    (t / ts - 1e-9).ceil().max(0.0) as usize
}

impl Tracking {
    pub fn new(
        plant: &Plant,
        ts: f64,
        mode: DelayMode,
        controller: Controller,
        reference: &dyn Reference,
        period: f64,
        opts: &TrackOptions,
    ) -> Result<Tracking> {
        positive("Ts", ts)?;
        positive("stride time", period)?;
        if opts.strides == 0 {
            return Err(Error::invalid("strides", "must be at least 1"));
        }
        non_negative("lead-in", opts.lead_in)?;
        let n = opts.strides as f64;
        if opts.lead_in > n - 1.0 {
            return Err(Error::invalid(
                "lead-in",
                format!(
                    "{} strides of lead-in leave no stride to measure out of {}: use more strides or --lead-in 0",
                    opts.lead_in, opts.strides
                ),
            ));
        }
        non_negative("torque weight", opts.torque_weight)?;
        // Checked before any sample is made: a huge stride count must fail, not allocate.
        let span = n * period / ts;
        // NaN fails too.
        if span.is_nan() || span > MAX_HORIZON as f64 {
            return Err(Error::invalid(
                "strides",
                format!(
                    "{} strides of {period} s at Ts = {ts} s are {span:.3e} samples, above the supported {MAX_HORIZON}",
                    opts.strides
                ),
            ));
        }
        let horizon = samples_before(n * period, ts);
        let window_start = samples_before((n - 1.0) * period, ts);
        if window_start >= horizon || horizon - window_start < 2 {
            return Err(Error::invalid(
                "Ts",
                format!("{ts} s leaves fewer than 2 samples in a {period} s stride"),
            ));
        }
        // The ramp starts when the first input can reach the output: the model's delay with
        // feedforward, else the plant's.
        let delay_of = |p: &Plant| effective_delay(p.delay(), ts, mode);
        let start = opts.feedforward.as_ref().map_or(delay_of(plant), delay_of);
        let lead_window = (opts.lead_in > 0.0).then_some((start, opts.lead_in * period));
        if let Some((s, e)) = lead_window
            && e <= s
        {
            return Err(Error::invalid(
                "lead-in",
                format!(
                    "{} strides ({e} s) end before the delay ({s} s) has passed",
                    opts.lead_in
                ),
            ));
        }
        let ramped;
        let r: &dyn Reference = match lead_window {
            Some((start, end)) => {
                ramped = LeadIn {
                    inner: reference,
                    start,
                    end,
                };
                &ramped
            }
            None => reference,
        };
        let samples: Vec<f64> = (0..horizon)
            .map(|k| r.derivatives(k as f64 * ts)[0])
            .collect();
        let objective = Objective {
            kind: ObjectiveKind::Tracking,
            window_start,
            torque_weight: opts.torque_weight,
            ..Objective::default()
        };
        let mut scenario = Scenario::new(
            plant,
            ts,
            mode,
            horizon,
            controller,
            Setpoint::Samples(samples),
            objective,
        )?;
        let mut preview = None;
        if let Some(model) = &opts.feedforward {
            let extra = if controller.loop_order == LoopOrder::Liu {
                ts
            } else {
                0.0
            };
            let p = delay_of(model) + extra;
            let ff = inverse_feedforward(&model.transfer_function()?, r, p, ts, horizon)?;
            scenario = scenario.with_feedforward(ff)?;
            preview = Some(p);
        }
        Ok(Tracking {
            scenario,
            period,
            strides: opts.strides,
            lead_in: opts.lead_in,
            lead_in_window: lead_window,
            preview,
        })
    }

    pub fn ts(&self) -> f64 {
        self.scenario.ts()
    }

    pub fn horizon(&self) -> usize {
        self.scenario.horizon
    }

    /// First sample of the last stride (the cost window's start).
    pub fn window_start(&self) -> usize {
        self.scenario.objective.window_start
    }

    pub fn samples_per_stride(&self) -> f64 {
        self.period / self.ts()
    }

    /// The GA's problem: this one scenario (tracking cost over the last stride).
    pub fn problem(&self) -> Problem {
        Problem::single(self.scenario.clone())
    }

    /// Simulates in f64 and measures.
    pub fn run(&self, g: Gains) -> (Evaluation, TrackMetrics) {
        let ev = sim64::evaluate(&self.scenario, g);
        let m = self.metrics(&ev.trace, ev.cost);
        (ev, m)
    }

    /// The figures over the last stride.
    pub fn metrics(&self, tr: &Trace, cost: f64) -> TrackMetrics {
        let w0 = self.window_start();
        let p = tr.y.len();
        let t0 = (self.strides - 1) as f64 * self.period;
        let mut all = Acc::default();
        let mut stance = Acc::default();
        let mut swing = Acc::default();
        let mut torque = Acc::default();
        let mut ff = Acc::default();
        let c = &self.scenario.controller;
        let at_limit = |u: f64| u == c.u_min || u == c.u_max;
        for k in w0..p {
            let e = tr.e[k];
            all.add(e);
            if gait::phase_percent(tr.t[k], self.period) < STANCE_END_PERCENT {
                stance.add(e);
            } else {
                swing.add(e);
            }
            torque.add(tr.u[k]);
            if !self.scenario.feedforward.is_empty() {
                ff.add(self.scenario.feedforward_at(k));
            }
        }
        let ts = self.ts();
        let (ri, rv) = refined_peak(&tr.r, w0, p);
        // The knee's peak is sought within half a stride either side of the reference's; where
        // that runs past the end, one stride earlier (the motion is periodic by then).
        let stride = self.period / ts;
        let half = 0.5 * stride;
        let centre = if ri + half <= p as f64 || ri - stride - half < 0.0 {
            ri
        } else {
            ri - stride
        };
        let lo = (centre - half).ceil().max(0.0) as usize;
        let hi = ((centre + half).ceil() as usize).min(p);
        let (yi, yv) = refined_peak(&tr.y, lo, hi);
        let rt = ri * ts - t0;
        let yt = rt + (yi - centre) * ts;
        TrackMetrics {
            cost,
            last_stride: all.stats(),
            stance: stance.stats(),
            swing: swing.stats(),
            peak: PeakFlexion {
                reference: rv,
                reference_time: rt,
                angle: yv,
                angle_time: yt,
                error: yv - rv,
                timing_error: yt - rt,
                timing_error_percent: 100.0 * (yt - rt) / self.period,
            },
            torque_peak: torque.max_abs,
            torque_rms: torque.rms(),
            feedforward_peak: (ff.n > 0).then_some(ff.max_abs),
            saturated_samples: tr.u.iter().filter(|&&u| at_limit(u)).count(),
            saturated_last_stride: tr.u[w0..].iter().filter(|&&u| at_limit(u)).count(),
            samples_last_stride: p - w0,
        }
    }
}

#[derive(Default)]
struct Acc {
    n: usize,
    sq: f64,
    max_abs: f64,
}

impl Acc {
    fn add(&mut self, v: f64) {
        self.n += 1;
        self.sq += v * v;
        self.max_abs = self.max_abs.max(v.abs());
    }
    fn rms(&self) -> f64 {
        if self.n == 0 {
            0.0
        } else {
            (self.sq / self.n as f64).sqrt()
        }
    }
    fn stats(&self) -> ErrorStats {
        ErrorStats {
            rms: self.rms(),
            max_abs: self.max_abs,
            samples: self.n,
        }
    }
}

/// Largest value of v[lo..hi] and its (fractional) sample index, refined by the parabola through
/// the neighbours (which may lie outside the window).
fn refined_peak(v: &[f64], lo: usize, hi: usize) -> (f64, f64) {
    let mut i = lo;
    for k in lo..hi {
        if v[k] > v[i] {
            i = k;
        }
    }
    if i == 0 || i + 1 >= v.len() {
        return (i as f64, v[i]);
    }
    let (a, b, c) = (v[i - 1], v[i], v[i + 1]);
    let curv = a - 2.0 * b + c;
    if curv >= 0.0 {
        return (i as f64, b);
    }
    let delta = 0.5 * (a - c) / curv;
    (i as f64 + delta, b - 0.25 * (a - c) * delta)
}

/// RMS and largest |value| over some samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorStats {
    pub rms: f64,
    pub max_abs: f64,
    pub samples: usize,
}

/// The swing-phase peak of the reference against the knee's, over the last stride. Times are
/// from the start of that stride (s); errors are knee minus reference (positive: late or high).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PeakFlexion {
    pub reference: f64,
    pub reference_time: f64,
    pub angle: f64,
    pub angle_time: f64,
    pub error: f64,
    pub timing_error: f64,
    pub timing_error_percent: f64,
}

/// Figures over the last stride (angles in deg, torques in N m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrackMetrics {
    /// The tracking objective: RMS(e) + torque_weight RMS(u).
    pub cost: f64,
    pub last_stride: ErrorStats,
    /// 0..60 % of the stride.
    pub stance: ErrorStats,
    /// 60..100 %.
    pub swing: ErrorStats,
    pub peak: PeakFlexion,
    pub torque_peak: f64,
    pub torque_rms: f64,
    /// Largest |feedforward torque| in the last stride.
    pub feedforward_peak: Option<f64>,
    /// Samples with the torque at a limit, whole run.
    pub saturated_samples: usize,
    pub saturated_last_stride: usize,
    pub samples_last_stride: usize,
}

/// The `[track]` section of a settings file; the `track` command's flags override it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackSection {
    /// Reference CSV (percent or time, angle in deg); none: the embedded Fukuchi et al. curve.
    pub reference: Option<PathBuf>,
    pub axis: Axis,
    pub seam: Seam,
    /// s; default 1.03 (or the file's own time axis).
    pub stride_time: Option<f64>,
    pub strides: usize,
    pub lead_in: f64,
    pub feedforward: bool,
    /// Model for the feedforward inverse; none: the simulated plant (a perfect model).
    pub feedforward_plant: Option<PathBuf>,
    pub torque_weight: f64,
    /// s; default 0.01 ([simulation] ts is the step problem's).
    pub ts: Option<f64>,
}

impl Default for TrackSection {
    fn default() -> Self {
        TrackSection {
            reference: None,
            axis: Axis::Auto,
            seam: Seam::Drop,
            stride_time: None,
            strides: DEFAULT_STRIDES,
            lead_in: DEFAULT_LEAD_IN,
            feedforward: false,
            feedforward_plant: None,
            torque_weight: DEFAULT_TORQUE_WEIGHT,
            ts: None,
        }
    }
}

impl TrackSection {
    /// The `[track]` section of `settings` (defaults where absent).
    pub fn from_settings(settings: &Settings) -> Result<Self> {
        Settings::section(&settings.track, "track")
    }

    pub fn load_reference(&self) -> Result<GaitReference> {
        if let Some(t) = self.stride_time {
            positive("stride time", t)?;
        }
        match &self.reference {
            Some(p) => GaitReference::load(p, self.axis, self.stride_time, self.seam),
            None => GaitReference::embedded(
                self.stride_time.unwrap_or(gait::DEFAULT_STRIDE_TIME),
                self.seam,
            ),
        }
    }
}

/// A gait tracking experiment built from settings: the reference and the tracking scenario.
#[derive(Debug, Clone)]
pub struct GaitSetup {
    pub section: TrackSection,
    pub reference: GaitReference,
    pub tracking: Tracking,
    /// The model fed forward, when feedforward is on.
    pub feedforward_plant: Option<Plant>,
}

impl GaitSetup {
    /// `ts` is the sample time the user gave on the command line, if any; it wins over `[track]
    /// ts`, which wins over [`DEFAULT_TS`].
    pub fn new(settings: &Settings, section: TrackSection, ts: Option<f64>) -> Result<Self> {
        let reference = section.load_reference()?;
        let ff_plant = if section.feedforward {
            Some(match &section.feedforward_plant {
                Some(p) => load_plant(p)?,
                None => settings.plant.clone(),
            })
        } else {
            None
        };
        let ts = ts.or(section.ts).unwrap_or(DEFAULT_TS);
        let opts = TrackOptions {
            strides: section.strides,
            lead_in: section.lead_in,
            feedforward: ff_plant.clone(),
            torque_weight: section.torque_weight,
        };
        let mode = settings.simulation.delay_mode;
        let mut tracking = Tracking::new(
            &settings.plant,
            ts,
            mode,
            settings.controller,
            &reference,
            reference.stride_time(),
            &opts,
        )?;
        if !settings.drive.is_none() {
            // The drive follows the setpoint the loop sees, lead-in ramp included: a body that
            // swung the full gait from t = 0 would jerk the knee at rest.
            let ramped = tracking.lead_in_window.map(|(start, end)| LeadIn {
                inner: &reference,
                start,
                end,
            });
            let r: &dyn Reference = match &ramped {
                Some(l) => l,
                None => &reference,
            };
            let delay = effective_delay(settings.plant.delay(), ts, mode);
            let drive =
                settings
                    .drive
                    .for_reference(&settings.plant, r, delay, ts, tracking.horizon())?;
            tracking.scenario = tracking.scenario.with_drive(drive)?;
        }
        Ok(GaitSetup {
            section,
            reference,
            tracking,
            feedforward_plant: ff_plant,
        })
    }

    /// The same experiment with the PID alone (the same setpoint, lead-in ramp included).
    pub fn without_feedforward(&self) -> Tracking {
        let t = &self.tracking;
        let mut scenario = t.scenario.clone();
        scenario.feedforward = Vec::new();
        Tracking {
            scenario,
            preview: None,
            ..t.clone()
        }
    }

    /// Things the user should know about the run's set-up.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        let t = &self.tracking;
        let sps = t.samples_per_stride();
        if sps < COARSE_SAMPLES_PER_STRIDE {
            w.push(format!(
                "Ts = {} s gives only {:.1} samples per {} s stride (< {COARSE_SAMPLES_PER_STRIDE}); \
                 the gait's fast swing is under-sampled (tracking defaults to Ts = {DEFAULT_TS} s)",
                t.ts(),
                sps,
                t.period
            ));
        }
        let c = &t.scenario.controller;
        if self.feedforward_plant.is_some() && c.actuator != crate::controller::Actuator::Ideal {
            w.push(format!(
                "the feedforward inverts the plant as if the torque were applied as commanded, \
                 but the actuator is {} (it can only brake)",
                c.actuator.name()
            ));
        }
        w
    }
}

/// Tracking's sample time: `flag` (the command line's `--ts`), else `[track] ts`, else
/// [`DEFAULT_TS`]. (`[simulation] ts` is the step problem's.)
pub fn gait_ts(settings: &Settings, flag: Option<f64>) -> Result<f64> {
    Ok(flag
        .or(TrackSection::from_settings(settings)?.ts)
        .unwrap_or(DEFAULT_TS))
}

/// What `tune --objective gait` minimises: the tracking cost (RMS error over the last stride plus
/// the torque weight times RMS torque) of the gait experiment the settings' `[track]` section
/// describes, on the settings' plant, controller and delay mode. `ts` as in [`GaitSetup::new`].
pub fn gait_problem(settings: &Settings, ts: Option<f64>) -> Result<Problem> {
    let section = TrackSection::from_settings(settings)?;
    Ok(GaitSetup::new(settings, section, ts)?.tracking.problem())
}
