//! One closed-loop run in f64 with its step metrics: what `simulate` reports for given gains and
//! what a tuning run reports for its winner.

use crate::control::controller::Gains;
use crate::control::stepinfo::{StepInfo, StepInfoOptions, step_info};
use crate::error::Result;
use crate::freq::summary::{self, LoopMargins};
use crate::plant::model::Plant;
use crate::sim::scenario::Scenario;
use crate::sim::sim64;

/// The value a step response settles to, as MATLAB's `stepinfo(sys)` takes it: the closed loop's
/// DC gain times the step (1 with integral action; kp G(0) / (1 + kp G(0)) without, which is 1
/// again when the plant integrates, G(0) infinite, and 0 with no proportional action).
pub fn final_value(sc: &Scenario, g: Gains, plant_dc: f64) -> f64 {
    let r = sc.setpoint.final_value();
    if g.ki != 0.0 {
        r
    } else if g.kp == 0.0 {
        0.0
    } else {
        let l = g.kp * plant_dc;
        if l.is_infinite() {
            r
        } else {
            r * l / (1.0 + l)
        }
    }
}

/// The f64 run of some gains: trace, cost and J terms, and step metrics.
#[derive(Debug, Clone)]
pub struct Details {
    pub ev: sim64::Evaluation,
    pub info: StepInfo,
    /// The loop's f64 margins (docs/model.md section 8), with the notes on what they leave out.
    pub margins: LoopMargins,
}

/// Simulates `g` on `sc`, whose continuous plant is `plant`, and measures the step against the
/// loop's own final value ([`final_value`]).
pub fn details(sc: &Scenario, plant: &Plant, g: Gains) -> Result<Details> {
    details_with(sc, plant, g, None)
}

/// [`details`], with `g`'s margins on `sc` where the caller has them already.
pub fn details_with(
    sc: &Scenario,
    plant: &Plant,
    g: Gains,
    margins: Option<LoopMargins>,
) -> Result<Details> {
    let ev = sim64::evaluate(sc, g);
    let plant_dc = plant.transfer_function()?.dc_gain();
    let info = step_info(
        &ev.trace.t,
        &ev.trace.y,
        final_value(sc, g, plant_dc),
        StepInfoOptions::default(),
    )?;
    let margins = match margins {
        Some(m) => m,
        None => summary::summary(std::slice::from_ref(sc), g)?,
    };
    Ok(Details { ev, info, margins })
}

/// The margins of a loop in a metrics table: the sampled loop's (docs/model.md section 8).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct MarginSummary {
    pub gain_margin_db: Option<f64>,
    pub phase_margin_deg: Option<f64>,
    pub delay_margin_s: Option<f64>,
    pub ms: f64,
    pub stable: bool,
}

/// The sampled loop's margins of `g` on `sc`.
pub fn margin_summary(sc: &Scenario, g: Gains) -> Result<MarginSummary> {
    let m = crate::freq::Analysis::sampled(sc, None)?.margins(g);
    Ok(MarginSummary {
        gain_margin_db: m.gain_margin_db,
        phase_margin_deg: m.phase_margin_deg,
        delay_margin_s: m.delay_margin_s,
        ms: m.ms,
        stable: m.stable,
    })
}
