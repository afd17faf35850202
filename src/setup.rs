//! From the settings file to the library's typed inputs: the one place that reads the schema
//! ([`Settings`]) beyond the scenario it describes. Everything below (plant, control, sim, eval,
//! ga, experiments) takes problems, scenarios, GA configurations and bounds, never settings.
//!
//! - the problem a tune minimises ([`build_problem`]), its box and GA ([`bounds_from_settings`],
//!   [`ga_from_settings`], [`ga_with_defaults`]) and the paper's preset ([`apply_preset`]);
//! - the gait experiment of `[track]` ([`TrackSection`], [`GaitExperiment`], [`gait_problem`]);
//! - the inputs of the studies: robust tuning ([`robust_problem`], [`robust_study`]), the damper
//!   study ([`damper_study`]) and the paper's readings ([`readings`]).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::control::controller::Actuator;
use crate::control::objective::{ObjectiveKind, Weights};
use crate::error::{Error, Result, positive};
use crate::eval::batch::Problem;
use crate::experiments::damper::{DamperStudy, Experiment};
use crate::experiments::reproduce::{READINGS, Reading};
use crate::experiments::robust::{EnsembleSpec, RobustStudy};
use crate::experiments::statistics::{Robust, Statistic};
use crate::ga::{Bounds, GaConfig};
use crate::io::config::{Settings, load_models, load_plant};
use crate::plant::ensemble::{Sampling, check_count, draw};
use crate::plant::model::Plant;
use crate::plant::uncertainty::Uncertainty;
use crate::sim::gait::{self, Axis, GaitReference, Seam};
use crate::sim::reference::{LeadIn, Reference, effective_delay};
use crate::sim::track::{self, TrackOptions, Tracking};

/// The cost a tune minimises, from the settings: one step-response scenario with the settings'
/// objective, or with the tracking objective (`--objective gait`) the `[track]` experiment at the
/// settings' sample time ([`gait_problem`]).
pub fn build_problem(settings: &Settings) -> Result<Problem> {
    if settings.objective.kind == ObjectiveKind::Tracking {
        return gait_problem(settings, Some(settings.simulation.ts));
    }
    Ok(Problem::single(settings.scenario()?))
}

/// The `[bounds]` table of a problem file: `kp = [lo, hi]` etc.; a missing gain keeps `base`.
pub fn bounds_from_settings(settings: &Settings, base: Bounds) -> Result<Bounds> {
    #[derive(serde::Deserialize, Default)]
    #[serde(deny_unknown_fields)]
    struct Table {
        kp: Option<[f64; 2]>,
        kd: Option<[f64; 2]>,
        ki: Option<[f64; 2]>,
    }
    let t: Table = Settings::section(&settings.bounds, "bounds")?;
    let b = Bounds {
        kp: t.kp.unwrap_or(base.kp),
        kd: t.kd.unwrap_or(base.kd),
        ki: t.ki.unwrap_or(base.ki),
    };
    b.validate()?;
    Ok(b)
}

/// The `[ga]` table of a problem file; keys it does not name keep their defaults.
pub fn ga_from_settings(settings: &Settings) -> Result<GaConfig> {
    Settings::section(&settings.ga, "ga")
}

/// A study's own GA size, for what the `[ga]` table leaves out: studies that tune several times
/// a run want smaller runs than a tune's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GaDefaults {
    pub pop: usize,
    pub generations: usize,
    /// None: the table's or the GA's default seed.
    pub seed: Option<u64>,
}

/// The `[ga]` table, with `defaults` for the population, generations and seed where the table
/// does not give them. Not validated: the caller may still change it.
pub fn ga_with_defaults(settings: &Settings, defaults: GaDefaults) -> Result<GaConfig> {
    let mut cfg = ga_from_settings(settings)?;
    let table = settings.ga.as_ref();
    let given = |keys: &[&str]| table.is_some_and(|t| keys.iter().any(|k| t.contains_key(*k)));
    if !given(&["pop", "population"]) {
        cfg.pop = defaults.pop;
    }
    if !given(&["generations"]) {
        cfg.generations = defaults.generations;
    }
    if let Some(seed) = defaults.seed.filter(|_| !given(&["seed"])) {
        cfg.seed = seed;
    }
    Ok(cfg)
}

/// A named experiment: everything it fixes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Preset {
    /// The paper's run: 30 individuals, 100 generations, Pc 0.9, Pm 0.033, its GA, weights,
    /// box (kp [0, 20], kd [0, 1], ki [0, 1]), Ts 0.1 s, P 100.
    Paper,
}

/// What the caller set explicitly, which a preset leaves as it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Pinned {
    pub ts: bool,
    pub horizon: bool,
    pub objective: bool,
    /// w1 .. w4.
    pub weights: [bool; 4],
}

/// Sets what `preset` fixes in `settings`, `ga` and `bounds`, except what `pinned` names.
pub fn apply_preset(
    preset: Preset,
    settings: &mut Settings,
    ga: &mut GaConfig,
    bounds: &mut Bounds,
    pinned: Pinned,
) {
    match preset {
        Preset::Paper => {
            let p = GaConfig::paper();
            ga.kind = p.kind;
            ga.pop = p.pop;
            ga.generations = p.generations;
            ga.pc = p.pc;
            ga.pm = p.pm;
            *bounds = Bounds::PAPER;
            if !pinned.ts {
                settings.simulation.ts = 0.1;
            }
            if !pinned.horizon {
                settings.simulation.horizon = 100;
            }
            let o = &mut settings.objective;
            if !pinned.objective {
                o.kind = ObjectiveKind::Paper;
            }
            let w = Weights::default();
            let slots = [
                (&mut o.weights.w1, w.w1),
                (&mut o.weights.w2, w.w2),
                (&mut o.weights.w3, w.w3),
                (&mut o.weights.w4, w.w4),
            ];
            for ((slot, v), keep) in slots.into_iter().zip(pinned.weights) {
                if !keep {
                    *slot = v;
                }
            }
        }
    }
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
    /// s; default 0.01 (`[simulation] ts` is the step problem's).
    pub ts: Option<f64>,
}

impl Default for TrackSection {
    fn default() -> Self {
        TrackSection {
            reference: None,
            axis: Axis::Auto,
            seam: Seam::Drop,
            stride_time: None,
            strides: track::DEFAULT_STRIDES,
            lead_in: track::DEFAULT_LEAD_IN,
            feedforward: false,
            feedforward_plant: None,
            torque_weight: track::DEFAULT_TORQUE_WEIGHT,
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

/// A gait tracking experiment built from settings: the reference, the tracking scenario and the
/// model fed forward.
#[derive(Debug, Clone)]
pub struct GaitExperiment {
    pub section: TrackSection,
    pub reference: GaitReference,
    pub tracking: Tracking,
    /// The model fed forward, when feedforward is on.
    pub feedforward_plant: Option<Plant>,
}

impl GaitExperiment {
    /// The `[track]` experiment of `settings`; `ts` as in [`GaitExperiment::new`].
    pub fn from_settings(settings: &Settings, ts: Option<f64>) -> Result<Self> {
        GaitExperiment::new(settings, TrackSection::from_settings(settings)?, ts)
    }

    /// `ts` is the sample time the user gave on the command line, if any; it wins over `[track]
    /// ts`, which wins over [`track::DEFAULT_TS`].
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
        let ts = ts.or(section.ts).unwrap_or(track::DEFAULT_TS);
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
        Ok(GaitExperiment {
            section,
            reference,
            tracking,
            feedforward_plant: ff_plant,
        })
    }
}

/// Tracking's sample time: `flag` (the command line's `--ts`), else `[track] ts`, else
/// [`track::DEFAULT_TS`]. (`[simulation] ts` is the step problem's.)
pub fn gait_ts(settings: &Settings, flag: Option<f64>) -> Result<f64> {
    Ok(flag
        .or(TrackSection::from_settings(settings)?.ts)
        .unwrap_or(track::DEFAULT_TS))
}

/// What `tune --objective gait` minimises: the tracking cost (RMS error over the last stride plus
/// the torque weight times RMS torque) of the gait experiment the settings' `[track]` section
/// describes, on the settings' plant, controller and delay mode. `ts` as in [`GaitExperiment::new`].
pub fn gait_problem(settings: &Settings, ts: Option<f64>) -> Result<Problem> {
    Ok(GaitExperiment::from_settings(settings, ts)?
        .tracking
        .problem())
}

/// One scenario per plant, everything else from `settings`, reduced by `robust`: the problem the
/// GA and the batch evaluators (CPU kernel or GPU) run, and the f64 re-scoring reduces.
pub fn robust_problem(settings: &Settings, plants: &[Plant], robust: Robust) -> Result<Problem> {
    check_count(plants.len())?;
    let mut scenarios = Vec::with_capacity(plants.len());
    // The drive comes from the body, which does not know which plant it drives: the nominal
    // plant's for every member.
    let drive = settings.step_drive()?;
    for p in plants {
        let mut s = settings.clone();
        s.plant = p.clone();
        scenarios.push(s.scenario_without_drive()?.with_drive(drive.clone())?);
    }
    let n = scenarios.len();
    Problem::new(scenarios, vec![1.0; n], robust.reduction())?.with_cvar_alpha(robust.alpha)
}

/// `robust`'s default parameter ranges around the model.
pub const DEFAULT_UNCERTAINTY: &str = "K=10%,T1=20%,T2=20%,L=0.05";

/// The `[robust]` section of a settings file: how `robust` draws its ensembles and which
/// statistic it minimises; the command's flags override it. A robust report records the
/// resolved section in its settings (`configuration.settings.robust`), so `robust --config
/// REPORT` draws the same ensembles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RobustSection {
    /// Parameter ranges around the model (`K=10%,T1=20%,L=0.05`, see
    /// [`Uncertainty::parse`]).
    pub uncertainty: String,
    /// A JSON list of plant models to tune over instead of drawing (also the held-out set).
    pub models: Option<PathBuf>,
    /// Plants M of the tuning ensemble.
    pub plants: usize,
    /// Plants of the held-out ensemble; none: M.
    pub eval_plants: Option<usize>,
    pub sampling: Sampling,
    /// Seed of the tuning ensemble.
    pub seed: u64,
    /// Seed of the held-out ensemble.
    pub eval_seed: u64,
    pub stat: Statistic,
    /// CVaR level alpha in (0, 1).
    pub cvar_alpha: f64,
}

impl Default for RobustSection {
    fn default() -> Self {
        RobustSection {
            uncertainty: DEFAULT_UNCERTAINTY.to_string(),
            models: None,
            plants: 64,
            eval_plants: None,
            sampling: Sampling::Lhs,
            seed: 1,
            eval_seed: 2,
            stat: Statistic::Cvar,
            cvar_alpha: 0.9,
        }
    }
}

impl RobustSection {
    /// The `[robust]` section of `settings` (defaults where absent).
    pub fn from_settings(settings: &Settings) -> Result<Self> {
        Settings::section(&settings.robust, "robust")
    }

    /// The section as a settings table, as a report records it.
    pub fn to_table(&self) -> Result<toml::Table> {
        toml::Table::try_from(self).map_err(|e| Error::invalid("[robust]", e.to_string()))
    }

    /// The statistic, its CVaR level checked.
    pub fn statistic(&self) -> Result<Robust> {
        Robust::new(self.stat, self.cvar_alpha)
    }

    /// The ensembles it describes, the ranges parsed.
    pub fn ensembles(&self) -> Result<EnsembleSpec> {
        Ok(EnsembleSpec {
            uncertainty: Uncertainty::parse(&self.uncertainty)?,
            sampling: self.sampling,
            plants: self.plants,
            eval_plants: self.eval_plants,
            seed: self.seed,
            eval_seed: self.eval_seed,
            models: self.models.clone(),
        })
    }
}

/// The robust comparison's inputs: the ensembles `spec` describes around the settings' plant (or
/// read from its model file), each as a problem reduced by `robust`, and the nominal plant alone.
pub fn robust_study(
    settings: &Settings,
    spec: EnsembleSpec,
    robust: Robust,
) -> Result<RobustStudy> {
    let (tuning, held_out, nominal) = match &spec.models {
        Some(path) => {
            let plants = load_models(path)?;
            (plants.clone(), plants, settings.plant.clone())
        }
        None => {
            let m_eval = spec.eval_plants.unwrap_or(spec.plants);
            let u = &spec.uncertainty;
            let t = draw(&settings.plant, u, spec.plants, spec.sampling, spec.seed)?;
            let e = draw(&settings.plant, u, m_eval, spec.sampling, spec.eval_seed)?;
            let nominal = t.nominal.clone();
            (t.plants, e.plants, nominal)
        }
    };
    let mut nominal_settings = settings.clone();
    nominal_settings.plant = nominal.clone();
    Ok(RobustStudy {
        robust,
        tuning: robust_problem(settings, &tuning, robust)?,
        held_out: robust_problem(settings, &held_out, robust)?,
        nominal: Problem::single(nominal_settings.scenario()?),
        nominal_plant: nominal,
        drive: settings.drive.clone(),
        constraints: settings.constraints,
        spec,
    })
}

/// `settings` with the ideal actuator and with `damper`, everything else equal.
pub fn damper_arms(settings: &Settings, damper: Actuator) -> [Settings; 2] {
    let mut ideal = settings.clone();
    ideal.controller.actuator = Actuator::Ideal;
    let mut mr = settings.clone();
    mr.controller.actuator = damper;
    [ideal, mr]
}

/// The damper study's inputs: the settings' problem with the ideal actuator and with the
/// settings' MR damper, on the step and (at the gait's sample time, `ts` winning as in
/// [`gait_ts`]) on the `[track]` experiment, as `experiment` asks.
pub fn damper_study(
    settings: &Settings,
    experiment: Experiment,
    ts: Option<f64>,
) -> Result<DamperStudy> {
    let damper = settings.controller.actuator;
    if damper == Actuator::Ideal {
        return Err(Error::invalid(
            "actuator",
            "the damper study compares the ideal actuator with an MR damper: the settings give none",
        ));
    }
    let arms = damper_arms(settings, damper);
    let step = if experiment.step() {
        Some([arms[0].scenario()?, arms[1].scenario()?])
    } else {
        None
    };
    let gait = if experiment.gait() {
        let ts = gait_ts(&arms[0], ts)?;
        let tracking =
            |s: &Settings| Ok::<_, Error>(GaitExperiment::from_settings(s, Some(ts))?.tracking);
        Some([tracking(&arms[0])?, tracking(&arms[1])?])
    } else {
        None
    };
    Ok(DamperStudy {
        experiment,
        damper,
        drive: settings.drive.clone(),
        step,
        gait,
    })
}

/// The paper's problem under every reading (delay mode x loop order) of [`READINGS`], everything
/// else from `settings`.
pub fn readings(settings: &Settings) -> Result<Vec<Reading>> {
    READINGS
        .iter()
        .map(|&(delay_mode, loop_order)| {
            let mut s = settings.clone();
            s.simulation.delay_mode = delay_mode;
            s.controller.loop_order = loop_order;
            Ok(Reading {
                delay_mode,
                loop_order,
                problem: build_problem(&s)?,
            })
        })
        .collect()
}
