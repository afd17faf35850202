//! What the semi-active MR damper's constraint costs. For the step and for gait tracking, the
//! same problem (plant, drive, limits, objective, GA and seed) is tuned twice, with the ideal
//! actuator and with the damper, each re-scored in f64 as a tune is; the report gives both
//! winners' costs and key metrics and how often the damper had to drop the command because it
//! would have added energy.
//!
//! Both arms get the same drive (the body's torque): without one a damper never moves the knee
//! from rest, and with different ones the comparison would not isolate the constraint.
//!
//! The ideal actuator can apply every torque the damper can, so over all torque signals its
//! optimum is at least as good. Over PID gains that is not a theorem (the damper's switching is
//! a nonlinearity no linear PID reproduces), which is why the study measures it rather than
//! assuming it.

use serde::Serialize;

use crate::freq::summary::{Analyses, LoopMargins};

use crate::control::controller::{Actuator, Gains};
use crate::control::damper::{ActuatorUse, actuator_use};
use crate::control::drive::DriveSection;
use crate::control::objective::PaperTerms;
use crate::control::stepinfo::{StepInfo, StepInfoOptions, step_info};
use crate::error::{Error, Result};
use crate::eval::batch::Problem;
use crate::eval::select::DeviceInfo;
use crate::experiments::tune::TuneReport;
use crate::experiments::{EvaluatorFactory, StudyObserver, tune_on};
use crate::ga::{Bounds, GaConfig, StopReason};
use crate::sim::scenario::Scenario;
use crate::sim::sim64::{self, Trace};
use crate::sim::track::{TrackMetrics, Tracking};

/// Which experiments the study runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Experiment {
    Step,
    Gait,
    Both,
}

impl Experiment {
    pub fn step(self) -> bool {
        self != Experiment::Gait
    }
    pub fn gait(self) -> bool {
        self != Experiment::Step
    }
}

/// The study's inputs: each experiment with the ideal actuator (first) and with the damper.
#[derive(Debug, Clone)]
pub struct DamperStudy {
    pub experiment: Experiment,
    /// The damper of the second arm.
    pub damper: Actuator,
    /// The drive both arms get (for the report: the scenarios hold its torque).
    pub drive: DriveSection,
    /// The step-response scenario of each arm, when `experiment` includes the step.
    pub step: Option<[Scenario; 2]>,
    /// The gait tracking experiment of each arm, when it includes gait.
    pub gait: Option<[Tracking; 2]>,
}

/// How an arm's tuning run went.
#[derive(Debug, Clone, Serialize)]
pub struct ArmTuning {
    pub generations: usize,
    pub stop: StopReason,
    pub evaluations: u64,
    pub elapsed_s: f64,
    pub evaluator: String,
    pub history_best: Vec<f64>,
}

/// One actuator's tuned winner on one experiment.
#[derive(Debug, Clone, Serialize)]
pub struct Arm {
    pub gains: Gains,
    /// The winner's f64 cost.
    pub cost: f64,
    /// The cost the GA saw.
    pub cost_f32: f64,
    /// J's terms (the step, paper objective).
    pub terms: Option<PaperTerms>,
    /// Step metrics relative to the setpoint (the step).
    pub step_info: Option<StepInfo>,
    /// Gait metrics over the last stride (gait).
    pub tracking: Option<TrackMetrics>,
    pub actuator_use: ActuatorUse,
    /// The winner's f64 margins in the loop with the ideal actuator (the damper is nonlinear:
    /// the linear loop is the same for both arms; the notes say when the damper is in the loop).
    pub margins_ideal_actuator_loop: Option<LoopMargins>,
    /// Gains of the winner within 0.1 % of the box's width from its upper face.
    pub gains_at_upper_bound: Vec<&'static str>,
    pub tuning: ArmTuning,
    /// The winner's f64 run.
    #[serde(skip)]
    pub trace: Trace,
}

impl Arm {
    fn new(
        report: &TuneReport,
        trace: Trace,
        usage: ActuatorUse,
        terms: Option<PaperTerms>,
        step_info: Option<StepInfo>,
        tracking: Option<TrackMetrics>,
        loop_of: (&Scenario, &Scenario),
    ) -> Self {
        let r = report;
        // The linear loop is the ideal arm's; the notes are of the arm's own loop.
        let margins = Analyses::new(std::slice::from_ref(loop_of.0))
            .ok()
            .map(|a| {
                let mut m = a.summary(r.best.gains());
                m.notes = crate::freq::notes::nonlinear_notes(loop_of.1, r.best.gains());
                m
            });
        Arm {
            margins_ideal_actuator_loop: margins,
            gains: r.best.gains(),
            cost: r.best.j,
            cost_f32: r.best.j_f32,
            terms,
            step_info,
            tracking,
            actuator_use: usage,
            gains_at_upper_bound: at_upper_bound(r),
            tuning: ArmTuning {
                generations: r.generations,
                stop: r.stop,
                evaluations: r.evaluations,
                elapsed_s: r.elapsed_s,
                evaluator: r.evaluator.clone(),
                history_best: r.history.best_so_far.clone(),
            },
            trace,
        }
    }
}

/// One experiment, both arms.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// "step" or "gait".
    #[serde(skip)]
    pub name: &'static str,
    pub description: String,
    pub ideal: Arm,
    pub mr_damper: Arm,
    /// Damper cost minus ideal cost.
    pub cost_increase: f64,
    pub cost_ratio: f64,
    /// First sample of the cost window (the last stride for gait).
    pub window_start: usize,
    /// The ideal arm's scenario and the damper arm's.
    #[serde(skip)]
    pub scenarios: [Scenario; 2],
}

impl Comparison {
    fn new(
        name: &'static str,
        description: String,
        [ideal, mr_damper]: [Arm; 2],
        window_start: usize,
        scenarios: [Scenario; 2],
    ) -> Self {
        let (ji, jd) = (ideal.cost, mr_damper.cost);
        Comparison {
            name,
            description,
            cost_increase: jd - ji,
            cost_ratio: jd / ji,
            ideal,
            mr_damper,
            window_start,
            scenarios,
        }
    }

    pub fn arms(&self) -> [&Arm; 2] {
        [&self.ideal, &self.mr_damper]
    }
}

/// The experiments that ran.
#[derive(Debug, Clone, Serialize)]
pub struct Experiments {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub step: Option<Comparison>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gait: Option<Comparison>,
}

impl Experiments {
    /// Those that ran, step first.
    pub fn iter(&self) -> impl Iterator<Item = &Comparison> {
        self.step.iter().chain(self.gait.iter())
    }
}

/// What the study ran with (the caller adds the settings it came from).
#[derive(Debug, Clone, Serialize)]
pub struct DamperConfiguration {
    pub experiment: Experiment,
    /// The GA of every run, with its defaults made explicit.
    pub ga: GaConfig,
    pub bounds: Bounds,
}

/// The study's report.
#[derive(Debug, Clone, Serialize)]
pub struct DamperReport {
    pub version: &'static str,
    pub command: &'static str,
    pub seed: u64,
    /// What evaluated the first run.
    pub device: Option<DeviceInfo>,
    pub evaluator: String,
    pub damper: Actuator,
    pub drive: DriveSection,
    pub experiments: Experiments,
    pub configuration: DamperConfiguration,
}

/// Tunes each experiment of `study` with both actuators (`ga` and `bounds` for every run) on the
/// evaluators `evaluators` builds.
pub fn run(
    study: &DamperStudy,
    ga: &GaConfig,
    bounds: &Bounds,
    evaluators: &mut dyn EvaluatorFactory,
    observer: &mut dyn StudyObserver,
) -> Result<DamperReport> {
    let mut device = None;
    let mut tune = |problem: &Problem| -> Result<TuneReport> {
        let (report, _, dev) = tune_on(problem, ga, bounds, evaluators, observer)?;
        device.get_or_insert(dev);
        Ok(report)
    };
    let step = match &study.step {
        Some(sc) => Some(step_comparison(sc, &mut tune)?),
        None => None,
    };
    let gait = match &study.gait {
        Some(t) => Some(gait_comparison(t, &mut tune)?),
        None => None,
    };
    let experiments = Experiments { step, gait };
    let first = experiments
        .iter()
        .next()
        .ok_or_else(|| Error::invalid("experiment", "the study has no experiment to run"))?;
    Ok(DamperReport {
        version: crate::VERSION,
        command: "damper",
        seed: ga.seed,
        evaluator: first.ideal.tuning.evaluator.clone(),
        device,
        damper: study.damper,
        drive: study.drive.clone(),
        configuration: DamperConfiguration {
            experiment: study.experiment,
            ga: ga.resolved(),
            bounds: *bounds,
        },
        experiments,
    })
}

fn step_comparison(
    scenarios: &[Scenario; 2],
    tune: &mut dyn FnMut(&Problem) -> Result<TuneReport>,
) -> Result<Comparison> {
    let ideal = scenarios[0].clone();
    let mut arm = |sc: &Scenario| -> Result<Arm> {
        let report = tune(&Problem::single(sc.clone()))?;
        let ev = sim64::evaluate(sc, report.best.gains());
        // Relative to the setpoint: whether the knee gets there, not where a loop with this drive
        // would settle.
        let info = step_info(
            &ev.trace.t,
            &ev.trace.y,
            sc.setpoint.final_value(),
            StepInfoOptions::default(),
        )?;
        let usage = actuator_use(sc, &ev.trace, 0);
        Ok(Arm::new(
            &report,
            ev.trace,
            usage,
            ev.terms,
            Some(info),
            None,
            (&ideal, sc),
        ))
    };
    let arms = [arm(&scenarios[0])?, arm(&scenarios[1])?];
    let sc = &scenarios[0];
    let description = format!(
        "step of {} at Ts = {} s over {} samples, cost {:?}",
        sc.setpoint.final_value(),
        sc.ts(),
        sc.horizon,
        sc.objective.kind
    );
    Ok(Comparison::new(
        "step",
        description,
        arms,
        0,
        scenarios.clone(),
    ))
}

fn gait_comparison(
    tracking: &[Tracking; 2],
    tune: &mut dyn FnMut(&Problem) -> Result<TuneReport>,
) -> Result<Comparison> {
    let ideal = tracking[0].scenario.clone();
    let mut arm = |t: &Tracking| -> Result<Arm> {
        let report = tune(&t.problem())?;
        let (ev, m) = t.run(report.best.gains());
        let usage = actuator_use(&t.scenario, &ev.trace, t.window_start());
        Ok(Arm::new(
            &report,
            ev.trace,
            usage,
            None,
            None,
            Some(m),
            (&ideal, &t.scenario),
        ))
    };
    let arms = [arm(&tracking[0])?, arm(&tracking[1])?];
    let t = &tracking[0];
    let description = format!(
        "gait tracking, last of {} strides of {} s at Ts = {} s{}, cost RMS e + {} RMS u",
        t.strides,
        t.period,
        t.ts(),
        if t.preview.is_some() {
            " with feedforward"
        } else {
            ""
        },
        t.scenario.objective.torque_weight
    );
    Ok(Comparison::new(
        "gait",
        description,
        arms,
        t.window_start(),
        [tracking[0].scenario.clone(), tracking[1].scenario.clone()],
    ))
}

/// Gains of the winner within 0.1 % of the box's width from its upper face.
pub fn at_upper_bound(r: &TuneReport) -> Vec<&'static str> {
    let b = &r.bounds;
    let g = r.best.gains();
    [("kp", g.kp, b.kp), ("kd", g.kd, b.kd), ("ki", g.ki, b.ki)]
        .into_iter()
        .filter(|&(_, v, [lo, hi])| {
            let tol = 1e-3 * (hi - lo);
            lo < hi && v >= hi - tol
        })
        .map(|(n, _, _)| n)
        .collect()
}
