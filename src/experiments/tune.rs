//! A whole tuning run as a library call: the GA on a batch evaluator, then the best few of the
//! final population re-scored in f64 (docs/model.md section 4: an f32 ranking can misorder
//! individuals at the rise-time edge) and the best of those taken ([`tune`]); with the winner's
//! f64 run, step metrics and, on the gait objective, its gait against the paper's gains ([`run`]).

use serde::{Serialize, Serializer};

use crate::control::controller::Gains;
use crate::control::objective::{PaperTerms, Sums};
use crate::control::stepinfo::StepInfo;
use crate::error::{Error, Result};
use crate::eval::batch::{self, BatchEvaluator, Problem};
use crate::eval::select::DeviceInfo;
use crate::experiments::simulate::{Details, details};
use crate::experiments::track::GaitComparison;
use crate::experiments::{EvaluatorFactory, StudyObserver, tune_on};
use crate::ga::{Bounds, GaConfig, History, Observer, Outcome, StopReason};
use crate::plant::model::Plant;
use crate::sim::track::Tracking;

/// One individual re-scored in f64.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scored {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
    /// The f64 cost (the truth).
    pub j: f64,
    /// The cost the GA saw.
    pub j_f32: f64,
}

impl Scored {
    pub fn gains(&self) -> Gains {
        Gains::new(self.kp, self.kd, self.ki)
    }
}

/// What a tuning run found, without the problem-specific detail (terms, step metrics) the
/// command adds.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    pub best: Scored,
    /// The re-scored candidates, best f64 first.
    pub rescored: Vec<Scored>,
    pub history: History,
    pub generations: usize,
    pub evaluations: u64,
    pub elapsed_s: f64,
    /// Time inside the evaluator; the rest is the GA's own work and the re-scoring.
    pub evaluate_s: f64,
    pub evaluations_per_s: f64,
    pub stop: StopReason,
    pub evaluator: String,
    pub seed: u64,
    /// The GA settings with every default made explicit.
    pub ga: GaConfig,
    pub bounds: Bounds,
}

/// Candidates for re-scoring: the best-ever individual, then the `k` lowest f32 costs of the
/// final population, without duplicates.
pub fn candidates(out: &Outcome, k: usize) -> Vec<(Gains, f64)> {
    let mut v: Vec<(Gains, f64)> = Vec::with_capacity(k + 1);
    v.push((out.best, out.best_cost));
    for i in out.lowest(k) {
        let g = out.population.gains(i);
        if !v.iter().any(|(h, _)| *h == g) {
            v.push((g, out.costs[i] as f64));
        }
    }
    v
}

/// Re-scores `cands` in f64, best first (ties keep the given order).
pub fn rescore(problem: &Problem, cands: &[(Gains, f64)]) -> Vec<Scored> {
    let gains: Vec<Gains> = cands.iter().map(|c| c.0).collect();
    let j = batch::costs_f64(problem, &gains);
    let mut v: Vec<Scored> = cands
        .iter()
        .zip(j)
        .map(|(&(g, j32), j)| Scored {
            kp: g.kp,
            kd: g.kd,
            ki: g.ki,
            j,
            j_f32: j32,
        })
        .collect();
    v.sort_by(|a, b| a.j.total_cmp(&b.j));
    v
}

/// Runs the GA `ga` on `problem` inside `bounds`, with `evaluator` (built for `problem`).
pub fn tune(
    problem: &Problem,
    evaluator: &mut dyn BatchEvaluator,
    ga: &GaConfig,
    bounds: &Bounds,
    observer: &mut dyn Observer,
) -> Result<(TuneReport, Outcome)> {
    let out = ga.run(bounds, evaluator, observer)?;
    let rescored = rescore(problem, &candidates(&out, ga.rescore));
    let best = *rescored
        .first()
        .ok_or_else(|| Error::invalid("population", "nothing to re-score"))?;
    if !best.j.is_finite() {
        return Err(Error::invalid(
            "plant",
            format!(
                "every cost of the run is non-finite (best f64 J = {}): no gains in the box \
                 give this plant a finite cost; check its gain and units, or the box",
                best.j
            ),
        ));
    }
    let report = TuneReport {
        best,
        rescored,
        history: out.history.clone(),
        generations: out.generations,
        evaluations: out.evaluations,
        elapsed_s: out.elapsed.as_secs_f64(),
        evaluate_s: out.evaluating.as_secs_f64(),
        evaluations_per_s: out.evaluations_per_second(),
        stop: out.stop,
        evaluator: evaluator.name(),
        seed: ga.seed,
        ga: ga.resolved(),
        bounds: *bounds,
    };
    Ok((report, out))
}

/// A tuning run as `tune` reports it. Serialises as its JSON report.
#[derive(Debug, Clone)]
pub struct TuneRun {
    pub report: TuneReport,
    /// The final population and its f32 costs.
    pub outcome: Outcome,
    /// The winner's f64 run on the problem's first scenario.
    pub details: Details,
    pub device: DeviceInfo,
    /// On the gait objective: the winner against the paper's gains on the gait.
    pub gait: Option<GaitComparison>,
}

/// Tunes `problem` on the evaluator `evaluators` builds and measures the winner in f64. `plant`
/// is the continuous plant of the problem's first scenario (its DC gain gives the step metrics'
/// final value); `gait` is the tracking experiment when `problem` is its gait problem.
pub fn run(
    problem: &Problem,
    plant: &Plant,
    gait: Option<&Tracking>,
    ga: &GaConfig,
    bounds: &Bounds,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<TuneRun> {
    let (report, outcome, device) = tune_on(problem, ga, bounds, evaluators, observer)?;
    let best = report.best.gains();
    let details = details(&problem.scenarios[0], plant, best)?;
    Ok(TuneRun {
        gait: gait.map(|t| GaitComparison::new(t, best)),
        report,
        outcome,
        details,
        device,
    })
}

/// The JSON report of a [`TuneRun`].
#[derive(Serialize)]
struct TuneRecord<'a> {
    version: &'static str,
    command: &'static str,
    best: &'a Scored,
    terms: &'a Option<PaperTerms>,
    sums: &'a Sums,
    step_info: &'a StepInfo,
    history: &'a History,
    generations: usize,
    stop: &'a StopReason,
    evaluations: u64,
    elapsed_s: f64,
    evaluate_s: f64,
    evaluations_per_s: f64,
    device: &'a DeviceInfo,
    evaluator: &'a str,
    seed: u64,
    rescored: &'a [Scored],
    configuration: Configuration<'a>,
    #[serde(skip_serializing_if = "Option::is_none")]
    gait: Option<&'a GaitComparison>,
}

/// What a run was configured with (the caller adds the settings it came from).
#[derive(Serialize)]
struct Configuration<'a> {
    ga: &'a GaConfig,
    bounds: &'a Bounds,
}

impl Serialize for TuneRun {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let r = &self.report;
        let ev = &self.details.ev;
        TuneRecord {
            version: crate::VERSION,
            command: "tune",
            best: &r.best,
            terms: &ev.terms,
            sums: &ev.sums,
            step_info: &self.details.info,
            history: &r.history,
            generations: r.generations,
            stop: &r.stop,
            evaluations: r.evaluations,
            elapsed_s: r.elapsed_s,
            evaluate_s: r.evaluate_s,
            evaluations_per_s: r.evaluations_per_s,
            device: &self.device,
            evaluator: &r.evaluator,
            seed: r.seed,
            rescored: &r.rescored,
            configuration: Configuration {
                ga: &r.ga,
                bounds: &r.bounds,
            },
            gait: self.gait.as_ref(),
        }
        .serialize(s)
    }
}
