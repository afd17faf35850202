//! The discrete controller the simulators run (docs/model.md section 3), exported for a target:
//! C99 source a microcontroller compiles ([`c`]), and its transfer functions and difference
//! equation ([`tf`]). docs/export.md says what is exported and how a different sample time
//! re-discretises the gains.

pub mod c;
pub mod tf;

use serde::Serialize;

use crate::control::controller::{Controller, Gains};
use crate::error::{Result, positive};

/// What is exported: the gains, every controller option, and the sample time of the target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Target {
    pub gains: Gains,
    pub controller: Controller,
    /// The target's sample time in s.
    pub ts: f64,
    /// The sample time the gains were tuned (or simulated) at.
    pub tuned_ts: f64,
}

impl Target {
    pub fn new(gains: Gains, controller: Controller, ts: f64, tuned_ts: f64) -> Result<Target> {
        positive("ts", ts)?;
        positive("tuned ts", tuned_ts)?;
        controller.validate()?;
        for (n, x) in [("kp", gains.kp), ("kd", gains.kd), ("ki", gains.ki)] {
            crate::error::finite(n, x)?;
        }
        Ok(Target {
            gains,
            controller,
            ts,
            tuned_ts,
        })
    }

    /// The target samples at another rate than the tuning: the continuous gains kp, kd (N m s)
    /// and ki (N m / s) and the filter's Tf are kept, and the control law of docs/model.md
    /// section 3 is evaluated with the target's Ts (the integral's rectangle and the
    /// derivative's backward difference over the new interval).
    pub fn resampled(&self) -> bool {
        (self.ts - self.tuned_ts).abs() > 1e-12 * self.tuned_ts
    }
}
