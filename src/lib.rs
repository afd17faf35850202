//! ibl-gpu: identify, tune and check the PID controller of a prosthetic knee braked by a
//! magneto-rheological damper, after Xie et al., "The bionic design and system identification of intelligent bionic leg with magneto-rheological damper" (the intelligent bionic leg, IBL).
//!
//! The f64 reference simulator ([`sim64`]) is the truth; the f32 kernel ([`kernel`]) and the WGSL
//! shader compute the same numbers for whole populations at once.

pub mod control;
pub mod error;
pub mod eval;
pub mod experiments;
pub mod freq;
pub mod ga;
pub mod identify;
pub mod io;
pub mod plant;
pub mod sim;

pub use error::{Error, Result};

/// Recorded in every JSON report.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
