//! Robustness limits on a loop (`--ms-max`, `--pm-min`, `--gm-min`) and whether margins meet
//! them. A loop meets them only if it is stable: a small Ms alone does not make it so.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::freq::margins::{GainCrossover, Margins};

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Constraints {
    /// Largest maximum sensitivity allowed (> 1: every loop with L(pi/Ts) or L(inf) = 0 has
    /// Ms >= 1).
    pub ms_max: Option<f64>,
    /// Smallest phase margin allowed at every gain crossover, degrees, in (0, 180).
    pub pm_min: Option<f64>,
    /// Smallest gain margin allowed, a ratio > 1 (2 = 6 dB): the worst gain margin must be at
    /// least this far from 1, upwards or (for a conditionally stable loop) downwards.
    pub gm_min: Option<f64>,
}

/// Whether a loop meets the limits, and which it misses.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub feasible: bool,
    pub violations: Vec<String>,
}

impl Constraints {
    pub fn validate(&self) -> Result<()> {
        if let Some(v) = self.ms_max
            && !(v.is_finite() && v > 1.0)
        {
            return Err(Error::invalid(
                "ms-max",
                format!("{v} must be a finite number > 1 (Ms of any loop is at least 1)"),
            ));
        }
        if let Some(v) = self.pm_min
            && !(v.is_finite() && v > 0.0 && v < 180.0)
        {
            return Err(Error::invalid(
                "pm-min",
                format!("{v} must be in (0, 180) degrees"),
            ));
        }
        if let Some(v) = self.gm_min
            && !(v.is_finite() && v > 1.0)
        {
            return Err(Error::invalid(
                "gm-min",
                format!("{v} must be a finite ratio > 1 (2 is 6 dB)"),
            ));
        }
        Ok(())
    }

    pub fn is_empty(&self) -> bool {
        self.ms_max.is_none() && self.pm_min.is_none() && self.gm_min.is_none()
    }

    pub fn check(&self, m: &Margins) -> Verdict {
        self.verdict(m.stable, m.ms, &m.gain_crossovers, m.gain_margin)
    }

    /// [`Constraints::check`] from the figures the limits read: `ms` is read only with an Ms
    /// limit, `gain_crossovers` only with a phase-margin limit and the worst gain margin `gm`
    /// only with a gain-margin limit.
    pub fn verdict(
        &self,
        stable: bool,
        ms: f64,
        gain_crossovers: &[GainCrossover],
        gm: Option<f64>,
    ) -> Verdict {
        let mut violations = Vec::new();
        if !stable {
            violations.push("the closed loop is unstable".to_string());
        }
        if let Some(lim) = self.ms_max
            && ms > lim
        {
            violations.push(format!("Ms {ms:.4} > {lim}"));
        }
        if let Some(lim) = self.pm_min
            && let Some(c) = gain_crossovers.iter().find(|c| c.phase_margin_deg < lim)
        {
            violations.push(format!(
                "phase margin {:.3} deg < {lim} at {:.4} rad/s",
                c.phase_margin_deg, c.omega
            ));
        }
        if let (Some(lim), Some(gm)) = (self.gm_min, gm)
            && gm.ln().abs() < lim.ln()
        {
            violations.push(format!("gain margin {gm:.4} is within a factor {lim} of 1"));
        }
        Verdict {
            feasible: violations.is_empty(),
            violations,
        }
    }
}
