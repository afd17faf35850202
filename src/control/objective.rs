//! The cost of one closed-loop run: the paper's J (docs/model.md section 4) and the classical integrals.
//!
//! Every path (f64 reference, f32 kernel, WGSL) accumulates the same running sums and ends with the
//! same [`finish`] formula; only the arithmetic width differs.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, finite, non_negative};

/// What is minimised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum ObjectiveKind {
    /// The paper's J.
    #[default]
    Paper,
    /// Ts sum |e|.
    Iae,
    /// Ts sum e^2.
    Ise,
    /// Ts sum t |e|.
    Itae,
    /// RMS(e) + torque_weight RMS(u), over the samples from `window_start` on (gait tracking).
    #[cfg_attr(feature = "cli", value(alias = "gait"))]
    #[serde(alias = "gait")]
    Tracking,
}

/// Which samples J's w4 term penalises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Penalty {
    /// w4 (y(k-1) - y(k)) wherever the output falls (the MATLAB program behind the paper).
    #[default]
    FallingOutput,
    /// w4 |e(k)| wherever e(k) < 0 (eq. 8 as printed).
    NegativeError,
}

/// The paper's weights w1..w4 (section 4: 0.999, 0.001, 2.0, 100).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
// A table giving only some weights keeps the paper's value for the others.
#[serde(deny_unknown_fields, default)]
pub struct Weights {
    pub w1: f64,
    pub w2: f64,
    pub w3: f64,
    pub w4: f64,
}

impl Default for Weights {
    fn default() -> Self {
        Weights {
            w1: 0.999,
            w2: 0.001,
            w3: 2.0,
            w4: 100.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Objective {
    pub kind: ObjectiveKind,
    pub weights: Weights,
    pub penalty: Penalty,
    /// Multiply J's sums by Ts (eq. 7 read as an integral).
    pub integral: bool,
    /// t_u counted from k = 1 (MATLAB indexing) instead of k = 0.
    pub tu_one_based: bool,
    /// t_u band: |y - r| < band |r| (0.05: 0.95 < y < 1.05 for a unit step).
    pub band: f64,
    /// First sample the sums include (tracking: the last stride).
    pub window_start: usize,
    /// Tracking cost weight on RMS torque.
    pub torque_weight: f64,
}

impl Default for Objective {
    fn default() -> Self {
        Objective {
            kind: ObjectiveKind::Paper,
            weights: Weights::default(),
            penalty: Penalty::FallingOutput,
            integral: false,
            tu_one_based: false,
            band: 0.05,
            window_start: 0,
            torque_weight: 0.0,
        }
    }
}

impl Objective {
    pub fn validate(&self, horizon: usize) -> Result<()> {
        for (n, w) in [
            ("w1", self.weights.w1),
            ("w2", self.weights.w2),
            ("w3", self.weights.w3),
            ("w4", self.weights.w4),
        ] {
            non_negative(n, w)?;
        }
        finite("band", self.band)?;
        if !(self.band > 0.0 && self.band < 1.0) {
            return Err(Error::invalid(
                "band",
                format!("{} must lie in (0, 1)", self.band),
            ));
        }
        non_negative("torque weight", self.torque_weight)?;
        if self.window_start >= horizon {
            return Err(Error::invalid(
                "cost window",
                format!(
                    "starts at sample {} but the horizon has {horizon}",
                    self.window_start
                ),
            ));
        }
        Ok(())
    }
}

/// Running sums over the cost window.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Sums {
    /// sum |e|
    pub abs_e: f64,
    /// sum u^2
    pub u2: f64,
    /// sum of the w4 penalty's base (falls of y, or |e| where e < 0)
    pub penalty: f64,
    /// sum e^2
    pub e2: f64,
    /// sum k |e|
    pub k_abs_e: f64,
    /// first sample in the t_u band
    pub tu_sample: Option<usize>,
    /// samples in the window
    pub count: usize,
}

/// J split into its four terms (w1, w2, w4 and w3 parts).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PaperTerms {
    pub error: f64,
    pub effort: f64,
    pub penalty: f64,
    pub rise: f64,
    pub t_u: f64,
    pub total: f64,
}

/// J's terms from the sums.
pub fn paper_terms(obj: &Objective, s: &Sums, ts: f64, horizon: usize) -> PaperTerms {
    let scale = if obj.integral { ts } else { 1.0 };
    let w = obj.weights;
    let t_u = match s.tu_sample {
        Some(k) => (k as f64 + if obj.tu_one_based { 1.0 } else { 0.0 }) * ts,
        None => horizon as f64 * ts,
    };
    let error = scale * w.w1 * s.abs_e;
    let effort = scale * w.w2 * s.u2;
    let penalty = scale * w.w4 * s.penalty;
    let rise = w.w3 * t_u;
    PaperTerms {
        error,
        effort,
        penalty,
        rise,
        t_u,
        total: error + effort + penalty + rise,
    }
}

/// The cost from the sums. Any non-finite result is +inf, identically on every path.
pub fn finish(obj: &Objective, s: &Sums, ts: f64, horizon: usize) -> f64 {
    let cost = match obj.kind {
        ObjectiveKind::Paper => paper_terms(obj, s, ts, horizon).total,
        ObjectiveKind::Iae => ts * s.abs_e,
        ObjectiveKind::Ise => ts * s.e2,
        ObjectiveKind::Itae => ts * ts * s.k_abs_e,
        ObjectiveKind::Tracking => {
            let n = s.count.max(1) as f64;
            (s.e2 / n).sqrt() + obj.torque_weight * (s.u2 / n).sqrt()
        }
    };
    if cost.is_finite() {
        cost
    } else {
        f64::INFINITY
    }
}
