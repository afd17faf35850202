//! Every knob of a GA run in one serialisable configuration (the `[ga]` table of a problem
//! file), and the strategy and run it describes.

use serde::{Deserialize, Serialize};

use super::bounds::{BoundHandling, Bounds};
use super::duration::de_seconds;
use super::engine::{RunSpec, run};
use super::observer::Observer;
use super::outcome::Outcome;
use super::stopping::Stopping;
use super::strategy::Strategy;
use super::{modern, paper};
use crate::error::{Error, Result};
use crate::eval::batch::BatchEvaluator;

/// The seed used when none is given (recorded in every report).
pub const DEFAULT_SEED: u64 = 1;

/// Which GA.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum GaKind {
    /// docs/model.md section 5: proportional reproduction, arithmetic crossover, uniform mutation.
    Paper,
    /// Tournament selection, blend/SBX crossover, Gaussian/polynomial mutation, elitism.
    #[default]
    Modern,
}

impl GaKind {
    pub fn name(self) -> &'static str {
        match self {
            GaKind::Paper => "paper",
            GaKind::Modern => "modern",
        }
    }
}

/// Every knob of a GA run, as the `[ga]` table of a problem file spells it and as reports
/// record it. Options of the other GA kind are kept but unused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaConfig {
    pub kind: GaKind,
    #[serde(alias = "population")]
    pub pop: usize,
    pub generations: usize,
    /// Crossover probability (per pair).
    pub pc: f64,
    /// Mutation probability per gene; `None`: the kind's default (paper 0.033, modern 0.1).
    pub pm: Option<f64>,
    pub seed: u64,
    pub bound_handling: BoundHandling,
    pub target: Option<f64>,
    pub stall: Option<usize>,
    /// Wall-clock budget: seconds, or a string such as "2s", "500ms", "1m".
    #[serde(deserialize_with = "de_seconds", default, alias = "time")]
    pub time_s: Option<f64>,
    /// Individuals of the final population re-scored in f64 (docs/model.md section 4).
    pub rescore: usize,
    /// Paper GA: constant Pm, or the MATLAB program's graded Pm_i = 0.10 - i 0.01 / N.
    pub pm_schedule: paper::PmSchedule,
    /// Paper GA: cross the reproduced population, or (literally, as the MATLAB program) the
    /// population from before reproduction.
    pub crossover_source: paper::CrossoverSource,
    /// Modern GA: tournament size.
    pub tournament: usize,
    pub crossover: modern::CrossoverKind,
    /// BLX-alpha's alpha.
    pub alpha: f64,
    /// SBX distribution index.
    pub eta_c: f64,
    pub mutation: modern::MutationKind,
    /// Gaussian mutation: standard deviation at the first generation, as a fraction of the
    /// box width; it falls geometrically to `sigma_end` at the last.
    pub sigma: f64,
    pub sigma_end: f64,
    /// Polynomial mutation distribution index.
    pub eta_m: f64,
    /// Individuals copied unchanged into the next generation; `None`: 1 % of the population
    /// (at least 1).
    pub elite: Option<usize>,
    /// Breed on the host even where the evaluator is a GPU that could keep the population
    /// (either GA otherwise runs wholly on the device there: [`super::device`]).
    pub on_host: bool,
}

impl Default for GaConfig {
    fn default() -> Self {
        GaConfig {
            kind: GaKind::Modern,
            pop: 4096,
            generations: 100,
            pc: 0.9,
            pm: None,
            seed: DEFAULT_SEED,
            bound_handling: BoundHandling::Clamp,
            target: None,
            stall: None,
            time_s: None,
            rescore: 32,
            pm_schedule: paper::PmSchedule::Constant,
            crossover_source: paper::CrossoverSource::Reproduced,
            tournament: 2,
            crossover: modern::CrossoverKind::Blend,
            alpha: 0.5,
            eta_c: 15.0,
            mutation: modern::MutationKind::Gaussian,
            sigma: 0.1,
            sigma_end: 0.001,
            eta_m: 20.0,
            elite: None,
            on_host: false,
        }
    }
}

fn probability(name: &str, p: f64) -> Result<()> {
    if (0.0..=1.0).contains(&p) {
        Ok(())
    } else {
        Err(Error::invalid(name, format!("{p} must lie in [0, 1]")))
    }
}

impl GaConfig {
    /// The paper's GA as the paper states it: 30 individuals, 100 generations, Pc 0.9,
    /// Pm 0.033 (docs/model.md section 5).
    pub fn paper() -> Self {
        GaConfig {
            kind: GaKind::Paper,
            pop: 30,
            generations: 100,
            pc: 0.9,
            pm: Some(paper::PAPER_PM),
            ..GaConfig::default()
        }
    }

    /// The mutation probability this run uses.
    pub fn pm(&self) -> f64 {
        self.pm.unwrap_or(match self.kind {
            GaKind::Paper => paper::PAPER_PM,
            GaKind::Modern => modern::DEFAULT_PM,
        })
    }

    /// The elite count this run uses.
    pub fn elite(&self) -> usize {
        self.elite.unwrap_or((self.pop / 100).max(1))
    }

    pub fn stopping(&self) -> Stopping {
        Stopping {
            generations: self.generations,
            target: self.target,
            stall: self.stall,
            time_s: self.time_s,
        }
    }

    /// The configuration with every default made explicit (what a report records).
    pub fn resolved(&self) -> GaConfig {
        let mut c = self.clone();
        c.pm = Some(self.pm());
        c.elite = Some(self.elite());
        c
    }

    pub fn validate(&self) -> Result<()> {
        if self.pop < 2 {
            return Err(Error::invalid(
                "population",
                format!("{} individuals: needs at least 2", self.pop),
            ));
        }
        crate::limits::population(self.pop, 1)?;
        self.stopping().validate()?;
        probability("pc", self.pc)?;
        probability("pm", self.pm())?;
        if self.rescore == 0 {
            return Err(Error::invalid("rescore", "must be at least 1"));
        }
        if self.kind == GaKind::Modern {
            if self.tournament == 0 || self.tournament > self.pop {
                return Err(Error::invalid(
                    "tournament",
                    format!("{} must lie in 1..={}", self.tournament, self.pop),
                ));
            }
            if self.elite() >= self.pop {
                return Err(Error::invalid(
                    "elite",
                    format!("{} must be below the population {}", self.elite(), self.pop),
                ));
            }
            for (n, v) in [
                ("alpha", self.alpha),
                ("eta-c", self.eta_c),
                ("eta-m", self.eta_m),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(Error::invalid(n, format!("{v} must be finite and >= 0")));
                }
            }
            for (n, v) in [("sigma", self.sigma), ("sigma-end", self.sigma_end)] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(Error::invalid(n, format!("{v} must be finite and > 0")));
                }
            }
        }
        Ok(())
    }

    /// The strategy this configuration describes.
    pub fn strategy(&self) -> Result<Box<dyn Strategy>> {
        self.validate()?;
        Ok(match self.kind {
            GaKind::Paper => Box::new(paper::PaperGa::new(
                self.pc,
                self.pm(),
                self.pm_schedule,
                self.crossover_source,
            )),
            GaKind::Modern => Box::new(modern::ModernGa {
                pc: self.pc as f32,
                pm: self.pm() as f32,
                tournament: self.tournament,
                elite: self.elite(),
                crossover: match self.crossover {
                    modern::CrossoverKind::Blend => modern::Crossover::Blend {
                        alpha: self.alpha as f32,
                    },
                    modern::CrossoverKind::Sbx => modern::Crossover::Sbx {
                        eta: self.eta_c as f32,
                    },
                },
                mutation: match self.mutation {
                    modern::MutationKind::Gaussian => modern::Mutation::Gaussian {
                        sigma: self.sigma as f32,
                        sigma_end: self.sigma_end as f32,
                    },
                    modern::MutationKind::Polynomial => modern::Mutation::Polynomial {
                        eta: self.eta_m as f32,
                    },
                },
                ..modern::ModernGa::default()
            }),
        })
    }

    /// True when a run on `evaluator` keeps its population on the device: either GA within
    /// [`super::device::supports`], not `on_host`, on a GPU evaluator that can hold it (and,
    /// for the paper GA, bind its passes' buffers).
    pub fn on_device(&self, evaluator: &mut dyn BatchEvaluator) -> bool {
        !self.on_host
            && super::device::supports(self)
            && evaluator.gpu().is_some_and(|g| {
                g.can_reside(self.pop)
                    && (self.kind == GaKind::Modern
                        || g.context()
                            .device
                            .limits()
                            .max_storage_buffers_per_shader_stage
                            >= super::device::PAPER_STORAGE_BUFFERS)
            })
    }

    /// Runs this GA on `bounds` with `evaluator`: wholly on the device where
    /// [`GaConfig::on_device`] says so (a device failure is then an error: the run's
    /// population lived there), else with the operators on the host and one evaluation call a
    /// generation.
    pub fn run(
        &self,
        bounds: &Bounds,
        evaluator: &mut dyn BatchEvaluator,
        observer: &mut dyn Observer,
    ) -> Result<Outcome> {
        if self.on_device(evaluator) {
            let gpu = evaluator.gpu().expect("checked by on_device");
            let opts = super::device::gpu::Options {
                live: observer.live(),
                fault: super::device::gpu::Fault::from_env(),
            };
            return super::device::gpu::run(self, bounds, gpu, observer, opts).map(|r| r.0);
        }
        let mut s = self.strategy()?;
        let spec = RunSpec {
            pop: self.pop,
            bounds,
            bound_handling: self.bound_handling,
            stopping: self.stopping(),
            seed: self.seed,
        };
        run(s.as_mut(), &spec, evaluator, observer)
    }
}
