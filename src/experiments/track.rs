//! Gait tracking as a study (the paper's section 5): some gains on a built tracking experiment,
//! with the PID alone beside PID + feedforward when there is feedforward, and what the user should
//! know about the run (coarse sampling, saturation, a feedforward the limits cut) as data.

use serde::Serialize;

use crate::control::controller::{Actuator, Gains};
use crate::freq::summary::{self, LoopMargins};
use crate::plant::model::Plant;
use crate::sim::gait::{self, Axis, GaitReference, Seam};
use crate::sim::sim64::Trace;
use crate::sim::track::{COARSE_SAMPLES_PER_STRIDE, DEFAULT_TS, TrackMetrics, Tracking};

/// The reference curve as the report describes it.
#[derive(Debug, Clone, Serialize)]
pub struct ReferenceInfo {
    pub source: String,
    /// The data's source, for the embedded curve.
    pub citation: Option<&'static str>,
    pub axis: Axis,
    pub axis_reason: String,
    pub seam: Seam,
    pub seam_mismatch_deg: Option<f64>,
    pub knots: usize,
    pub interpolation: &'static str,
    pub stride_time: f64,
    pub data_stride_time: Option<f64>,
}

impl ReferenceInfo {
    fn new(r: &GaitReference, stride_time: f64) -> Self {
        ReferenceInfo {
            source: r.source.clone(),
            citation: (r.source == "embedded").then_some(gait::CITATION),
            axis: r.axis,
            axis_reason: r.axis_reason.clone(),
            seam: r.seam,
            seam_mismatch_deg: r.seam_mismatch,
            knots: r.spline().knots().0.len(),
            interpolation: "periodic cubic spline (C2 at the seam)",
            stride_time,
            data_stride_time: r.data_stride_time,
        }
    }
}

/// How the plant was sampled.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Discretisation {
    pub ts: f64,
    /// Whole samples of delay.
    pub d: usize,
    /// The fractional rest of the delay (s).
    pub tau: f64,
    pub order: usize,
}

/// The model fed forward and its preview.
#[derive(Debug, Clone, Serialize)]
pub struct FeedforwardInfo {
    pub model: Plant,
    pub preview_s: Option<f64>,
}

/// One gait-tracking run and, with feedforward, the PID alone for comparison.
#[derive(Debug, Clone, Serialize)]
pub struct TrackReport {
    pub version: &'static str,
    pub command: &'static str,
    pub gains: Gains,
    pub reference: ReferenceInfo,
    pub strides: usize,
    pub lead_in_strides: f64,
    pub lead_in_window_s: Option<(f64, f64)>,
    pub ts: f64,
    pub samples_per_stride: f64,
    pub horizon: usize,
    pub window_start: usize,
    pub discretisation: Discretisation,
    pub torque_weight: f64,
    pub feedforward: Option<FeedforwardInfo>,
    pub metrics: TrackMetrics,
    pub metrics_pid_only: Option<TrackMetrics>,
    /// The gains' f64 margins on the tracking loop (docs/model.md section 8); None where the
    /// loop cannot be analysed.
    pub margins: Option<LoopMargins>,
    /// Things the user should know about the run, one sentence each.
    pub warnings: Vec<String>,
    /// The f64 run.
    #[serde(skip)]
    pub trace: Trace,
    /// The PID alone, with feedforward.
    #[serde(skip)]
    pub trace_pid_only: Option<Trace>,
}

/// Runs `g` on `tracking` (built from `reference`, feeding `feedforward` forward if given) in
/// f64 and measures the last stride.
pub fn run(
    reference: &GaitReference,
    tracking: &Tracking,
    feedforward: Option<&Plant>,
    g: Gains,
) -> TrackReport {
    let tr = tracking;
    let (ev, m) = tr.run(g);
    let pid_only = feedforward.map(|_| tr.without_feedforward().run(g));
    let mut warnings = setup_warnings(tr, feedforward.is_some());
    let c = &tr.scenario.controller;
    if m.saturated_samples > 0 {
        warnings.push(format!(
            "the torque sat at its limits [{}, {}] N m in {} of {} samples ({} of {} in the last stride): \
             the limits, not the controller, bound the tracking (widen them with --u-min/--u-max)",
            c.u_min,
            c.u_max,
            m.saturated_samples,
            tr.horizon(),
            m.saturated_last_stride,
            m.samples_last_stride
        ));
    }
    if let Some(pk) = m.feedforward_peak
        && (pk > c.u_max || -pk < c.u_min)
    {
        warnings.push(format!(
            "the feedforward alone asks for up to {pk:.1} N m, beyond the limits [{}, {}] N m",
            c.u_min, c.u_max
        ));
    }
    let p = &tr.scenario.plant;
    TrackReport {
        version: crate::VERSION,
        command: "track",
        margins: summary::summary(std::slice::from_ref(&tr.scenario), g).ok(),
        gains: g,
        reference: ReferenceInfo::new(reference, tr.period),
        strides: tr.strides,
        lead_in_strides: tr.lead_in,
        lead_in_window_s: tr.lead_in_window,
        ts: tr.ts(),
        samples_per_stride: tr.samples_per_stride(),
        horizon: tr.horizon(),
        window_start: tr.window_start(),
        discretisation: Discretisation {
            ts: p.ts,
            d: p.d,
            tau: p.tau,
            order: p.order(),
        },
        torque_weight: tr.scenario.objective.torque_weight,
        feedforward: feedforward.map(|fp| FeedforwardInfo {
            model: fp.clone(),
            preview_s: tr.preview,
        }),
        metrics: m,
        metrics_pid_only: pid_only.as_ref().map(|p| p.1),
        warnings,
        trace: ev.trace,
        trace_pid_only: pid_only.map(|p| p.0.trace),
    }
}

/// What the set-up alone says: a sample time too coarse for the swing, a feedforward that inverts
/// the plant as if an active actuator applied it.
fn setup_warnings(t: &Tracking, feedforward: bool) -> Vec<String> {
    let mut w = Vec::new();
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
    if feedforward && c.actuator != Actuator::Ideal {
        w.push(format!(
            "the feedforward inverts the plant as if the torque were applied as commanded, \
             but the actuator is {} (it can only brake)",
            c.actuator.name()
        ));
    }
    w
}

/// For a tuning run on the gait objective: the tuned gains against the paper's on the gait
/// experiment they were tuned on.
#[derive(Debug, Clone, Serialize)]
pub struct GaitComparison {
    pub paper_gains: TrackMetrics,
    pub tuned_gains: TrackMetrics,
    pub stride_time: f64,
    pub strides: usize,
    pub ts: f64,
    pub feedforward: bool,
    pub torque_weight: f64,
}

impl GaitComparison {
    pub fn new(t: &Tracking, tuned: Gains) -> Self {
        GaitComparison {
            paper_gains: t.run(Gains::PAPER).1,
            tuned_gains: t.run(tuned).1,
            stride_time: t.period,
            strides: t.strides,
            ts: t.ts(),
            feedforward: t.preview.is_some(),
            torque_weight: t.scenario.objective.torque_weight,
        }
    }
}
