//! Studies built on the lower layers. Each is a `run` function over typed inputs, an evaluator
//! factory and an observer, returning a `Serialize` report: a tuning run with its winner's f64
//! details ([`tune::run`]; [`tune::tune`] is the GA run and re-scoring alone), gait tracking
//! ([`track::run`]), the paper's experiment under every reading ([`reproduce::run`]), the MR
//! damper's cost ([`damper::run`]), robust against nominal tuning ([`robust::run`], with its
//! [`statistics`]) and the cost landscape ([`landscape::run`]); one closed-loop run with its step
//! metrics is [`simulate::details`].
//!
//! Nothing here reads the settings file: [`crate::setup`] turns settings into these inputs. Nothing
//! here prints either: progress goes to a [`StudyObserver`], what a user should know goes into the
//! reports.

use std::time::Duration;

use crate::error::Result;
use crate::eval::batch::{BatchEvaluator, Problem};
use crate::eval::select::{Device, DeviceInfo};
use crate::freq::constraints::Constraints;
use crate::ga::{Bounds, GaConfig, GenerationStats, Observer, Outcome};

pub mod damper;
pub mod landscape;
pub mod reproduce;
pub mod robust;
pub mod simulate;
pub mod statistics;
pub mod track;
pub mod tune;

/// Builds the batch evaluator of each problem a study evaluates (a study may build several),
/// with what it is. A [`Device`] is one; so is any closure of this shape.
pub trait EvaluatorFactory {
    fn open(&mut self, problem: &Problem) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)>;
}

impl<F> EvaluatorFactory for F
where
    F: FnMut(&Problem) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)>,
{
    fn open(&mut self, problem: &Problem) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
        self(problem)
    }
}

impl EvaluatorFactory for Device {
    fn open(&mut self, problem: &Problem) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
        self.evaluator(problem, None)
    }
}

/// What a study tells while it runs. Every method does nothing unless overridden; `()` ignores
/// all of it.
pub trait StudyObserver {
    /// After each generation of the tuning run under way.
    fn generation(&mut self, _stats: &GenerationStats) {}
    /// Whether [`generation`](StudyObserver::generation) should come while the run goes (a
    /// progress display) rather than all at its end (see [`Observer::live`]).
    fn live(&self) -> bool {
        true
    }
    /// A tuning run has ended (successfully or not).
    fn run_finished(&mut self) {}
    /// `done` of `total` units of the study's own work (readings, grid points) after `elapsed`;
    /// `what` describes the last one.
    fn advance(&mut self, _done: u64, _total: u64, _elapsed: Duration, _what: &dyn Fn() -> String) {
    }
}

impl StudyObserver for () {
    fn live(&self) -> bool {
        false
    }
}

/// The GA's observer hook, forwarded to a study's observer.
struct Generations<'a>(&'a mut dyn StudyObserver);

impl Observer for Generations<'_> {
    fn observe(&mut self, stats: &GenerationStats) {
        self.0.generation(stats);
    }
    fn live(&self) -> bool {
        self.0.live()
    }
}

/// One tuning run of `problem` ([`tune::tune`]) on the evaluator `evaluators` builds for it.
pub fn tune_on(
    problem: &Problem,
    ga: &GaConfig,
    bounds: &Bounds,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<(tune::TuneReport, Outcome, DeviceInfo)> {
    tune_on_constrained(
        problem,
        ga,
        bounds,
        &Constraints::default(),
        evaluators,
        observer,
    )
}

/// [`tune_on`] under robustness constraints ([`tune::tune_constrained`]).
pub fn tune_on_constrained(
    problem: &Problem,
    ga: &GaConfig,
    bounds: &Bounds,
    constraints: &Constraints,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<(tune::TuneReport, Outcome, DeviceInfo)> {
    // Refused before the evaluator opens (and announces itself).
    crate::limits::population(ga.pop, problem.scenarios.len())?;
    let (mut evaluator, mut device) = evaluators.open(problem)?;
    // A constrained run ranks through the margins evaluator, which breeds on the host.
    device.ga_on_device = constraints.is_empty() && ga.on_device(evaluator.as_mut());
    let result = tune::tune_constrained(
        problem,
        evaluator.as_mut(),
        ga,
        bounds,
        constraints,
        &mut Generations(observer),
    );
    observer.run_finished();
    let (report, outcome) = result?;
    device.read_backs = evaluator.read_backs();
    Ok((report, outcome, device))
}
