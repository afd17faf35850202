//! The loop in the frequency domain: its exact response ([`response`]: the sampled loop the
//! simulators step, delay and hold included, and the continuous view), classical margins and peak
//! sensitivities with every crossing ([`margins`]), stability by the Nyquist criterion
//! ([`nyquist`]), the f32 batch evaluation of Ms and stability per individual for constrained
//! tuning ([`batch`], with its WGSL twin in [`gpu`]), and the figures ([`plot`]).
//!
//! Margins are of the linear loop with the ideal actuator: torque limits, anti-windup and the MR
//! damper are nonlinear and left out ([`notes`] says when they act).

pub mod batch;
pub mod constrained;
pub mod constraints;
pub mod gpu;
pub mod grid;
pub mod margins;
pub mod notes;
pub mod nyquist;
pub mod plot;
pub mod response;
pub mod routh;
pub mod solve;
pub mod summary;

pub use margins::{Analysis, Margins};
pub use response::{Domain, LoopModel};
