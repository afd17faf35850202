//! Genetic algorithms over the PID gains (kp, kd, ki), in the argmin particle-swarm shape: the
//! engine owns the population, moves all of it, then makes one
//! [`BatchEvaluator::evaluate`](crate::eval::batch::BatchEvaluator::evaluate) call per
//! generation (the boundary to the CPU kernel or the GPU).
//!
//! - [`paper`]: the paper's GA exactly as docs/model.md section 5 defines it, with its variants.
//! - [`modern`]: tournament selection, blend or simulated-binary crossover, Gaussian or
//!   polynomial mutation, elitism; for populations of thousands to millions.
//! - [`local`]: f64 pattern search that polishes a GA's best inside the box.
//! - [`grid`]: exhaustive scan of the box, the independent check of the global basin.
//!
//! Around them: the search box ([`bounds`]), the genome ([`genes`]), the random stream
//! ([`rng`]), the seam a GA implements ([`strategy`]), the run loop ([`engine`]) with its
//! stopping rules ([`stopping`]), progress hook ([`observer`]) and result ([`outcome`]), and
//! the serialisable configuration of a whole run ([`config`]).
//!
//! Every random draw happens on the calling thread in a fixed order, and evaluation is pure, so
//! a seed fixes the path whatever the number of threads: on the CPU path the same seed gives a
//! bit-identical result.

pub mod bounds;
pub mod config;
pub mod device;
pub mod duration;
pub mod engine;
pub mod genes;
pub mod grid;
pub mod local;
pub mod modern;
pub mod observer;
pub mod outcome;
pub mod paper;
pub mod rng;
pub mod stopping;
pub mod strategy;

pub use bounds::{BoundHandling, Bounds, Box32, repair};
pub use config::{DEFAULT_SEED, GaConfig, GaKind};
pub use duration::parse_duration;
pub use engine::{RunSpec, run};
pub use genes::{DIM, GENES, gene, gene_mut, resize};
pub use observer::{GenerationStats, Observer};
pub use outcome::{History, Outcome};
pub use rng::{Draws, SplitMix, Words};
pub use stopping::{StopReason, Stopping};
pub use strategy::{Context, Strategy};
