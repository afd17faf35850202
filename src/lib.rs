//! ibl-gpu: identify, tune and check the PID controller of a prosthetic knee braked by a
//! magneto-rheological damper, after Xie et al., "The bionic design and system identification of intelligent bionic leg with magneto-rheological damper" (the intelligent bionic leg, IBL).
//!
//! The f64 reference simulator ([`sim64`]) is the truth; the f32 kernel ([`kernel`]) and the WGSL
//! shader compute the same numbers for whole populations at once.

pub mod batch;
pub mod cascade;
pub mod config;
pub mod controller;
pub mod damper;
pub mod device;
pub mod discretise;
pub mod drive;
pub mod error;
pub mod ga;
pub mod gait;
pub mod gpu;
pub mod identify;
pub mod kernel;
pub mod lanes;
pub mod layout;
pub mod model;
pub mod objective;
pub mod output;
pub mod plot;
pub mod robust;
pub mod scenario;
pub mod sim64;
pub mod stepinfo;
pub mod track;
pub mod tune;
pub mod xy_csv;

pub use error::{Error, Result};

/// Recorded in every JSON report.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
