//! The GPU path: `shaders/evaluate.wgsl` through wgpu on any adapter (Vulkan, Metal, DX12, GL;
//! lavapipe in CI), computing the same costs as the f32 CPU kernel in [`crate::sim::kernel`].
//!
//! [`adapter`] gets a device; [`evaluator`] uses one. The choice between this path and the CPU
//! kernel is made in [`crate::eval::select`].

pub mod adapter;
pub mod check;
pub mod evaluator;
pub mod remembered;
pub(crate) mod resources;

pub use adapter::{AdapterQuery, AdapterSummary, GpuContext};
pub use evaluator::GpuEvaluator;
