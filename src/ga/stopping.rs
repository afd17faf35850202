//! When a run ends, and why it ended.

use serde::Serialize;

use crate::error::{Error, Result};

/// When a run ends (after the generation that meets any rule); a configuration spells these
/// as fields of [`GaConfig`](super::GaConfig).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stopping {
    /// Populations evaluated at most (generation 1 is the initial population).
    pub generations: usize,
    /// Stop once the best (f32) cost is at or below this.
    pub target: Option<f64>,
    /// Stop after this many generations without a new best.
    pub stall: Option<usize>,
    /// Wall-clock budget in seconds.
    pub time_s: Option<f64>,
}

impl Default for Stopping {
    fn default() -> Self {
        Stopping {
            generations: 100,
            target: None,
            stall: None,
            time_s: None,
        }
    }
}

impl Stopping {
    pub fn validate(&self) -> Result<()> {
        if self.generations == 0 {
            return Err(Error::invalid("generations", "must be at least 1"));
        }
        if let Some(t) = self.target.filter(|t| !t.is_finite()) {
            return Err(Error::invalid("target", format!("{t} is not finite")));
        }
        if self.stall == Some(0) {
            return Err(Error::invalid("stall", "must be at least 1 generation"));
        }
        if let Some(t) = self.time_s.filter(|t| !(t.is_finite() && *t > 0.0)) {
            return Err(Error::invalid("time", format!("{t} s must be > 0")));
        }
        Ok(())
    }
}

/// Why a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum StopReason {
    Generations,
    Target,
    Stall,
    Time,
}

impl StopReason {
    pub fn describe(self) -> &'static str {
        match self {
            StopReason::Generations => "generation limit",
            StopReason::Target => "target cost reached",
            StopReason::Stall => "stalled (no new best)",
            StopReason::Time => "wall-clock budget spent",
        }
    }
}
