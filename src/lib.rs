//! ibl-gpu: identify, tune and check the PID controller of a prosthetic knee braked by a
//! magneto-rheological damper, after Xie et al., "The bionic design and system identification of intelligent bionic leg with magneto-rheological damper" (the intelligent bionic leg, IBL).
//!
//! # The data path
//!
//! ```text
//! plant/        continuous model -> exact ZOH sampling with a fractional delay -> cascade form
//! control/      PID (forms, filter, limits, anti-windup), objective J, step metrics, damper, drive
//! sim/          scenario = sampled plant + controller + setpoint + objective
//!               sim64 (f64, the truth)   kernel (f32, the shader's twin)   layout (WGSL structs)
//! eval/         Problem -> BatchEvaluator: CPU kernel or GPU (wgpu) behind one bulk call
//! ga/           the paper's GA and a modern one, moving whole populations through that call
//! identify/     process models and ARX from measured records
//! experiments/  studies: tune, track, reproduce, damper, robust, landscape
//! setup         the settings file (io/config) -> the typed inputs above
//! io/           settings, CSV, atomic output sets, figures
//! ```
//!
//! The definitions every number follows are in `docs/model.md`. The f64 reference simulator
//! ([`sim::sim64`]) is the truth; the f32 kernel ([`sim::kernel`]) and the WGSL shader compute
//! the same numbers for whole populations at once.
//!
//! # Entry points
//!
//! One closed-loop run of the paper's knee with the paper's gains (its J is 12.5101,
//! docs/model.md section 4):
//!
//! ```
//! use ibl_gpu::control::controller::Gains;
//! use ibl_gpu::setup;
//! use ibl_gpu::sim::sim64;
//!
//! let settings = ibl_gpu::io::config::Settings::default(); // the paper's problem
//! let scenario = settings.scenario().unwrap();
//! let run = sim64::evaluate(&scenario, Gains::new(0.6733, 0.7145, 0.0952));
//! assert!((run.cost - 12.5101).abs() < 5e-5);
//! # let _ = setup::build_problem(&settings).unwrap();
//! ```
//!
//! GA tuning on the CPU kernel, the winner re-scored in f64 ([`experiments::tune::tune`]):
//!
//! ```
//! use ibl_gpu::eval::batch::CpuEvaluator;
//! use ibl_gpu::experiments::tune::tune;
//! use ibl_gpu::ga::{Bounds, GaConfig, GaKind};
//!
//! let settings = ibl_gpu::io::config::Settings::default();
//! let problem = ibl_gpu::setup::build_problem(&settings).unwrap();
//! let mut evaluator = CpuEvaluator::new(&problem);
//! let ga = GaConfig { kind: GaKind::Modern, pop: 256, generations: 40, ..GaConfig::default() };
//! let (report, _) = tune(&problem, &mut evaluator, &ga, &Bounds::PAPER, &mut ()).unwrap();
//! // The paper's own gains cost 12.5101; a modest GA already does better.
//! assert!(report.best.j < 12.5101);
//! ```
//!
//! Gait tracking, the paper's experiments, the damper study, robust tuning and the landscape are
//! `run` functions in [`experiments`], fed by [`setup`]; identification is [`identify`].

pub mod control;
pub mod error;
pub mod eval;
pub mod experiments;
pub mod freq;
pub mod ga;
pub mod identify;
pub mod io;
pub mod limits;
pub mod plant;
pub mod setup;
pub mod sim;
pub mod sweep;

pub use error::{Error, Result};

/// Recorded in every JSON report.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
