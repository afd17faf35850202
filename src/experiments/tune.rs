//! A whole tuning run as a library call: the GA on a batch evaluator, then the best few of the
//! final population re-scored in f64 (docs/model.md section 4: an f32 ranking can misorder
//! individuals at the rise-time edge) and the best of those taken ([`tune`]); with the winner's
//! f64 run, step metrics and, on the gait objective, its gait against the paper's gains ([`run`]).
//!
//! Under robustness constraints ([`tune_constrained`]) the evaluator also computes each
//! individual's margins on the same device and folds them into the cost
//! (`freq::constrained`); the re-scored candidates are then checked in f64 as well, and the
//! winner is the best f64 cost among those that meet the constraints in f64.

use rayon::prelude::*;
use serde::{Serialize, Serializer};

use crate::control::controller::Gains;
use crate::control::objective::{PaperTerms, Sums};
use crate::control::stepinfo::StepInfo;
use crate::error::{Error, Result};
use crate::eval::batch::{self, BatchEvaluator, Population, Problem};
use crate::eval::select::DeviceInfo;
use crate::experiments::simulate::{Details, details_with};
use crate::experiments::track::GaitComparison;
use crate::experiments::{EvaluatorFactory, StudyObserver, tune_on_constrained};
use crate::freq::constrained::{ConstrainedEvaluator, Ranking};
use crate::freq::constraints::Constraints;
use crate::freq::summary::{Analyses, LoopMargins};
use crate::ga::{Bounds, GaConfig, GaKind, History, Observer, Outcome, StopReason};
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
    /// The f32 cost the GA's evaluator computed.
    pub j_f32: f64,
    /// Under constraints: the key the GA ranked it by (`freq::constrained`; a feasible
    /// individual's is its `j_f32`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub key: Option<f64>,
    /// Under constraints: whether it meets them in f64.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feasible: Option<bool>,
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
    /// The GA's history. Under constraints it is of the feasible individuals' J (best, mean,
    /// best so far; +inf and NaN where none was feasible), not of the ranking's keys, and
    /// `constrained.feasible_per_generation` counts them.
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
    /// Under robustness constraints: what they were and how the winner meets them.
    pub constrained: Option<ConstrainedOutcome>,
}

/// How a constrained run went: the limits, how the GA ranked, and the winner's f64 check.
#[derive(Debug, Clone, Serialize)]
pub struct ConstrainedOutcome {
    pub constraints: Constraints,
    pub ranking: Ranking,
    /// Where each individual's margins were computed.
    pub margin_device: String,
    /// Time spent on the margins (inside `evaluate_s`).
    pub margin_s: f64,
    /// The winner meets the constraints in f64 (on every plant).
    pub feasible: bool,
    /// What the f64 check finds missing, one line per violation.
    pub violations: Vec<String>,
    /// The f32 batch's verdict on the winner (the one the GA ranked by).
    pub feasible_f32: bool,
    /// The f64 check disagrees with the f32 batch on the winner.
    pub disagrees: bool,
    /// The winner's f32 batch figures (worst over the plants).
    pub ms_f32: f64,
    pub pm_deg_f32: Option<f64>,
    pub gm_f32: Option<f64>,
    /// The winner's f64 margins (worst over the plants).
    pub margins: LoopMargins,
    /// Re-scored candidates that meet the constraints in f64.
    pub feasible_candidates: usize,
    /// Individuals of each generation that meet the constraints on the f32 batch.
    pub feasible_per_generation: Vec<usize>,
    /// The final population's costs J and verdicts (the outcome's costs are the keys it was
    /// ranked by), for `population.csv`.
    #[serde(skip)]
    pub final_population: FinalPopulation,
    /// Why the margins moved from the GPU to the CPU mid-run, if they did.
    pub fallback: Option<String>,
}

/// A constrained run's final population in costs: per individual its f32 J and whether it
/// meets the constraints on the f32 batch.
#[derive(Debug, Clone, Default)]
pub struct FinalPopulation {
    pub j_f32: Vec<f32>,
    pub feasible: Vec<bool>,
}

/// The ranking a GA kind needs (`freq::constrained`).
pub fn ranking_for(kind: GaKind) -> Ranking {
    match kind {
        GaKind::Modern => Ranking::FeasibleFirst,
        GaKind::Paper => Ranking::Penalty,
    }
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
            key: None,
            feasible: None,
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
    tune_constrained(
        problem,
        evaluator,
        ga,
        bounds,
        &Constraints::default(),
        observer,
    )
}

/// [`tune`] under robustness constraints (none: [`tune`] itself). Each individual's margins are
/// computed on `evaluator`'s device, the candidates re-scored in f64 and checked against
/// `constraints` in f64 on every plant; the winner is the best f64 cost among the feasible ones
/// (if none is feasible, the best by the GA's ranking, reported as infeasible).
pub fn tune_constrained(
    problem: &Problem,
    evaluator: &mut dyn BatchEvaluator,
    ga: &GaConfig,
    bounds: &Bounds,
    constraints: &Constraints,
    observer: &mut dyn Observer,
) -> Result<(TuneReport, Outcome)> {
    if constraints.is_empty() {
        let out = ga.run(bounds, evaluator, observer)?;
        let rescored = rescore(problem, &candidates(&out, ga.rescore));
        return Ok((
            report(rescored, &out, evaluator.name(), ga, bounds, None)?,
            out,
        ));
    }
    let ranking = ranking_for(ga.kind);
    let mut ev = ConstrainedEvaluator::new(evaluator, problem, *constraints, ranking)?;
    let out = ga.run(bounds, &mut ev, observer)?;
    let analyses = Analyses::new(&problem.scenarios)?;
    // The candidates come with their keys; their f32 costs come from the GA's evaluator.
    let keyed = candidates(&out, ga.rescore);
    let gains: Vec<Gains> = keyed.iter().map(|c| c.0).collect();
    let mut j32 = vec![0.0f32; gains.len()];
    ev.costs_of(&Population::from_gains(&gains), &mut j32)?;
    let with_j: Vec<(Gains, f64)> = gains
        .iter()
        .zip(&j32)
        .map(|(&g, &j)| (g, j as f64))
        .collect();
    let mut rescored = rescore(problem, &with_j);
    for s in &mut rescored {
        // Candidates are distinct gains, so the gains find each one's key.
        s.key = keyed.iter().find(|c| c.0 == s.gains()).map(|c| c.1);
    }
    // Every candidate's verdict from what the limits read; the winner's full margins after.
    let feasible: Vec<bool> = rescored
        .par_iter()
        .map(|s| analyses.verdict(constraints, s.gains()).feasible)
        .collect();
    for (s, &f) in rescored.iter_mut().zip(&feasible) {
        s.feasible = Some(f);
    }
    let feasible_candidates = feasible.iter().filter(|&&f| f).count();
    // Feasible first, then the f64 cost; with none feasible, the GA's own order.
    let mut order: Vec<usize> = (0..rescored.len()).collect();
    if feasible_candidates > 0 {
        order.sort_by(|&a, &b| {
            (!feasible[a])
                .cmp(&!feasible[b])
                .then(rescored[a].j.total_cmp(&rescored[b].j))
        });
    } else {
        let key = |i: usize| rescored[i].key.unwrap_or(f64::INFINITY);
        order.sort_by(|&a, &b| key(a).total_cmp(&key(b)));
    }
    let winner = order[0];
    let (verdict, margins) = analyses.check(constraints, rescored[winner].gains());
    let sorted: Vec<Scored> = order.iter().map(|&i| rescored[i]).collect();
    let g = sorted[0].gains();
    let f32m = ev.batch().individual(g.kp as f32, g.kd as f32, g.ki as f32);
    let v32 = crate::freq::constrained::violation(constraints, &f32m);
    let finite = |x: f32| x.is_finite().then_some(x as f64);
    let outcome = ConstrainedOutcome {
        constraints: *constraints,
        ranking,
        margin_device: ev.margin_device().to_string(),
        margin_s: ev.margin_time.as_secs_f64(),
        feasible: verdict.feasible,
        violations: verdict.violations,
        feasible_f32: v32 == 0.0,
        disagrees: (v32 == 0.0) != verdict.feasible,
        ms_f32: f32m.ms as f64,
        pm_deg_f32: finite(f32m.pm_deg),
        gm_f32: finite(f32m.gm),
        margins,
        feasible_candidates,
        feasible_per_generation: ev.feasible_per_generation.clone(),
        final_population: FinalPopulation {
            j_f32: ev.costs().to_vec(),
            feasible: ev.feasible(),
        },
        fallback: ev.fallback.clone(),
    };
    let name = ev.name();
    drop(ev);
    let rep = report(sorted, &out, name, ga, bounds, Some(outcome))?;
    Ok((rep, out))
}

fn report(
    rescored: Vec<Scored>,
    out: &Outcome,
    evaluator: String,
    ga: &GaConfig,
    bounds: &Bounds,
    constrained: Option<ConstrainedOutcome>,
) -> Result<TuneReport> {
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
    Ok(TuneReport {
        best,
        rescored,
        history: out.history.clone(),
        generations: out.generations,
        evaluations: out.evaluations,
        elapsed_s: out.elapsed.as_secs_f64(),
        evaluate_s: out.evaluating.as_secs_f64(),
        evaluations_per_s: out.evaluations_per_second(),
        stop: out.stop,
        evaluator,
        seed: ga.seed,
        ga: ga.resolved(),
        bounds: *bounds,
        constrained,
    })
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
    run_constrained(
        problem,
        plant,
        gait,
        ga,
        bounds,
        &Constraints::default(),
        evaluators,
        observer,
    )
}

/// [`run`] under robustness constraints ([`tune_constrained`]).
#[allow(clippy::too_many_arguments)]
pub fn run_constrained(
    problem: &Problem,
    plant: &Plant,
    gait: Option<&Tracking>,
    ga: &GaConfig,
    bounds: &Bounds,
    constraints: &Constraints,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<TuneRun> {
    let (report, outcome, device) =
        tune_on_constrained(problem, ga, bounds, constraints, evaluators, observer)?;
    let best = report.best.gains();
    // A constrained run on one plant has the winner's margins on it from its f64 check.
    let known = match (&report.constrained, problem.scenarios.len()) {
        (Some(c), 1) => Some(c.margins.clone()),
        _ => None,
    };
    let details = details_with(&problem.scenarios[0], plant, best, known)?;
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
    /// The winner's f64 margins on the first scenario.
    margins: &'a LoopMargins,
    #[serde(skip_serializing_if = "Option::is_none")]
    constrained: Option<&'a ConstrainedOutcome>,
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
            margins: &self.details.margins,
            constrained: r.constrained.as_ref(),
            configuration: Configuration {
                ga: &r.ga,
                bounds: &r.bounds,
            },
            gait: self.gait.as_ref(),
        }
        .serialize(s)
    }
}
