//! Robust tuning over plant ensembles: the project's GA on the batch evaluators (the GPU evaluates
//! pop x M closed loops a generation) minimising a robust statistic of the per-plant cost, the
//! winner against the winner on the nominal plant alone on a held-out ensemble ([`run`]), and
//! per-plant reports of gains on an ensemble ([`ensemble_report`]).

use std::path::PathBuf;

use rayon::prelude::*;
use serde::Serialize;

use crate::control::controller::{Actuator, Gains};
use crate::control::drive::DriveSection;
use crate::control::stepinfo::{StepInfoOptions, step_info};
use crate::error::Result;
use crate::eval::batch::Problem;
use crate::eval::select::DeviceInfo;
use crate::experiments::statistics::{Distribution, Robust, Statistic, distribution};
use crate::experiments::tune::ConstrainedOutcome;
use crate::experiments::tune::Scored;
use crate::experiments::{EvaluatorFactory, StudyObserver, tune_on_constrained};
use crate::freq::constraints::Constraints;
use crate::freq::summary::{Analyses, LoopMargins};
use crate::ga::{Bounds, GaConfig, History, StopReason};
use crate::plant::ensemble::Sampling;
use crate::plant::model::Plant;
use crate::plant::uncertainty::Uncertainty;
use crate::sim::sim64;
use crate::sim::stability::stable_fraction;

/// f64 per-plant costs of one individual (the truth).
pub fn per_plant_f64(problem: &Problem, g: Gains) -> Vec<f64> {
    problem
        .scenarios
        .par_iter()
        .map(|sc| sim64::cost(sc, g))
        .collect()
}

/// One individual on every plant of an ensemble: cost, overshoot and settling time per plant.
#[derive(Debug, Clone, Serialize)]
pub struct EnsembleReport {
    pub gains: Gains,
    pub costs: Vec<f64>,
    pub overshoot: Vec<f64>,
    /// NaN where the response does not settle within the horizon.
    pub settling_time: Vec<f64>,
    pub cost: Distribution,
    pub overshoot_dist: Distribution,
    pub settling_dist: Distribution,
    pub unsettled: usize,
    pub stable_fraction: f64,
    pub robust: f64,
}

/// Simulates `g` on every plant in f64 and summarises the per-plant figures; overshoot and
/// settling time relative to the reference's final value (`stepinfo`).
pub fn ensemble_report(problem: &Problem, g: Gains, robust: Robust) -> Result<EnsembleReport> {
    let rows: Vec<(f64, f64, f64)> = problem
        .scenarios
        .par_iter()
        .map(|sc| {
            let ev = sim64::evaluate(sc, g);
            let info = step_info(
                &ev.trace.t,
                &ev.trace.y,
                sc.setpoint.final_value(),
                StepInfoOptions::default(),
            )
            .map(|i| (i.overshoot, i.settling_time))
            .unwrap_or((f64::NAN, f64::NAN));
            (ev.cost, info.0, info.1)
        })
        .collect();
    let costs: Vec<f64> = rows.iter().map(|r| r.0).collect();
    let overshoot: Vec<f64> = rows.iter().map(|r| r.1).collect();
    let settling_time: Vec<f64> = rows.iter().map(|r| r.2).collect();
    let a = robust.alpha;
    Ok(EnsembleReport {
        gains: g,
        cost: distribution(&costs, a),
        overshoot_dist: distribution(&overshoot, a),
        settling_dist: distribution(&settling_time, a),
        unsettled: settling_time.iter().filter(|v| v.is_nan()).count(),
        stable_fraction: stable_fraction(&problem.scenarios, g),
        robust: robust.of(&costs),
        costs,
        overshoot,
        settling_time,
    })
}

/// How the tuning and held-out ensembles are made.
#[derive(Debug, Clone, PartialEq)]
pub struct EnsembleSpec {
    pub uncertainty: Uncertainty,
    pub sampling: Sampling,
    /// Plants M of the tuning ensemble.
    pub plants: usize,
    /// Plants of the held-out ensemble; None: M.
    pub eval_plants: Option<usize>,
    pub seed: u64,
    pub eval_seed: u64,
    /// A JSON list of models to tune over and judge on, instead of drawing.
    pub models: Option<PathBuf>,
}

/// The comparison's inputs, as [`crate::setup::robust_study`] builds them from settings.
#[derive(Debug, Clone)]
pub struct RobustStudy {
    pub robust: Robust,
    pub spec: EnsembleSpec,
    /// The plant the ensembles are drawn around (in process form), or with a model file the
    /// settings' plant.
    pub nominal_plant: Plant,
    /// One scenario per plant of the tuning ensemble, reduced by `robust`.
    pub tuning: Problem,
    /// The same over the held-out ensemble.
    pub held_out: Problem,
    /// The nominal plant alone.
    pub nominal: Problem,
    /// The drive (for the report: the scenarios hold its torque).
    pub drive: DriveSection,
    /// Robustness limits: on the worst plant of the tuning ensemble for the robust winner, on
    /// the nominal plant for the nominal one.
    pub constraints: Constraints,
}

/// The robust winner's tuning run.
#[derive(Debug, Clone, Serialize)]
pub struct TuningSummary {
    pub plants: usize,
    pub seed: u64,
    pub generations: usize,
    pub stop: StopReason,
    pub evaluations: u64,
    /// evaluations x plants.
    pub closed_loops: u64,
    pub elapsed_s: f64,
    pub evaluate_s: f64,
    pub evaluations_per_s: f64,
    pub history: History,
    pub rescored: Vec<Scored>,
}

/// The held-out ensemble.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct HeldOut {
    pub plants: usize,
    pub seed: u64,
}

/// The gains tuned on the ensemble.
#[derive(Debug, Clone, Serialize)]
pub struct RobustWinner {
    pub gains: Gains,
    /// The robust statistic on the tuning ensemble, f64.
    pub tuning_statistic: f64,
    pub tuning_statistic_f32: f64,
    /// Its f64 cost on the nominal plant alone: what `simulate --gains REPORT` reproduces.
    pub nominal_cost: f64,
    pub held_out: EnsembleReport,
    /// f64 margins, the worst over the tuning ensemble's plants.
    pub margins: LoopMargins,
    /// f64 margins on the nominal plant.
    pub margins_nominal_plant: LoopMargins,
    /// Under constraints: how the winner meets them (on the worst tuning plant).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub constrained: Option<ConstrainedOutcome>,
}

/// The gains tuned on the nominal plant alone.
#[derive(Debug, Clone, Serialize)]
pub struct NominalWinner {
    pub gains: Gains,
    pub nominal_cost: f64,
    pub nominal_cost_f32: f64,
    pub elapsed_s: f64,
    pub held_out: EnsembleReport,
    /// f64 margins on the nominal plant.
    pub margins: LoopMargins,
    /// f64 margins, the worst over the tuning ensemble's plants.
    pub margins_tuning_ensemble: LoopMargins,
    /// Under constraints: how the winner meets them (on the nominal plant).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub constrained: Option<ConstrainedOutcome>,
}

/// What the comparison ran with (the caller adds the settings it came from).
#[derive(Debug, Clone, Serialize)]
pub struct RobustConfiguration {
    pub ga: GaConfig,
    pub bounds: Bounds,
    pub models: Option<PathBuf>,
    pub plants: usize,
    pub eval_plants: usize,
    pub ensemble_seed: u64,
    pub eval_seed: u64,
}

/// The comparison's report.
#[derive(Debug, Clone, Serialize)]
pub struct RobustReport {
    pub version: &'static str,
    pub command: &'static str,
    pub seed: u64,
    /// What evaluated the robust tuning.
    pub device: DeviceInfo,
    pub evaluator: String,
    pub statistic: Statistic,
    pub cvar_alpha: f64,
    pub actuator: Actuator,
    pub drive: DriveSection,
    pub uncertainty: Uncertainty,
    pub sampling: Sampling,
    pub tuning: TuningSummary,
    pub held_out: HeldOut,
    pub robust: RobustWinner,
    pub nominal: NominalWinner,
    pub nominal_plant: Plant,
    pub configuration: RobustConfiguration,
}

/// Tunes on the tuning ensemble and on the nominal plant (same `ga` and `bounds`), then judges
/// both winners on the held-out ensemble in f64.
pub fn run(
    study: &RobustStudy,
    ga: &GaConfig,
    bounds: &Bounds,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<RobustReport> {
    let robust = study.robust;
    let c = &study.constraints;
    let (rep, _, device) = tune_on_constrained(&study.tuning, ga, bounds, c, evaluators, observer)?;
    let (rep_nom, _, _) = tune_on_constrained(&study.nominal, ga, bounds, c, evaluators, observer)?;
    let (g_rob, g_nom) = (rep.best.gains(), rep_nom.best.gains());
    let on_tuning = Analyses::new(&study.tuning.scenarios)?;
    let on_nominal = Analyses::new(&study.nominal.scenarios)?;
    let held_rob = ensemble_report(&study.held_out, g_rob, robust)?;
    let held_nom = ensemble_report(&study.held_out, g_nom, robust)?;
    let plants = study.tuning.scenarios.len();
    let eval_plants = study.held_out.scenarios.len();
    let spec = &study.spec;
    Ok(RobustReport {
        version: crate::VERSION,
        command: "robust",
        seed: rep.seed,
        device,
        evaluator: rep.evaluator.clone(),
        statistic: robust.stat,
        cvar_alpha: robust.alpha,
        actuator: study.nominal.scenarios[0].controller.actuator,
        drive: study.drive.clone(),
        uncertainty: spec.uncertainty.clone(),
        sampling: spec.sampling,
        tuning: TuningSummary {
            plants,
            seed: spec.seed,
            generations: rep.generations,
            stop: rep.stop,
            evaluations: rep.evaluations,
            closed_loops: rep.evaluations * plants as u64,
            elapsed_s: rep.elapsed_s,
            evaluate_s: rep.evaluate_s,
            evaluations_per_s: rep.evaluations_per_s,
            history: rep.history.clone(),
            rescored: rep.rescored.clone(),
        },
        held_out: HeldOut {
            plants: eval_plants,
            seed: spec.eval_seed,
        },
        robust: RobustWinner {
            gains: g_rob,
            tuning_statistic: rep.best.j,
            tuning_statistic_f32: rep.best.j_f32,
            nominal_cost: crate::eval::batch::cost_f64(&study.nominal, g_rob),
            held_out: held_rob,
            margins: on_tuning.summary(g_rob),
            margins_nominal_plant: on_nominal.summary(g_rob),
            constrained: rep.constrained.clone(),
        },
        nominal: NominalWinner {
            gains: g_nom,
            nominal_cost: rep_nom.best.j,
            nominal_cost_f32: rep_nom.best.j_f32,
            elapsed_s: rep_nom.elapsed_s,
            held_out: held_nom,
            margins: on_nominal.summary(g_nom),
            margins_tuning_ensemble: on_tuning.summary(g_nom),
            constrained: rep_nom.constrained.clone(),
        },
        nominal_plant: study.nominal_plant.clone(),
        configuration: RobustConfiguration {
            ga: rep.ga.clone(),
            bounds: rep.bounds,
            models: spec.models.clone(),
            plants: spec.plants,
            eval_plants,
            ensemble_seed: spec.seed,
            eval_seed: spec.eval_seed,
        },
    })
}
