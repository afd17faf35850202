//! The margins a report gives for its winner: the classical figures of the linear loop in f64
//! ([`LoopMargins`]), of one plant or the worst over an ensemble, with the notes on what the
//! linear loop leaves out.

use rayon::prelude::*;
use serde::Serialize;

use crate::control::controller::Gains;
use crate::error::{Error, Result};
use crate::freq::constraints::{Constraints, Verdict};
use crate::freq::margins::{Analysis, Margins};
use crate::freq::notes::nonlinear_notes;
use crate::sim::scenario::Scenario;

/// What the margins describe, for every report.
pub const WHAT: &str = "the sampled loop (exact ZOH and delay) with the ideal actuator and no \
                        torque limits, f64";

/// A winner's margins in f64: on one plant, or over an ensemble the worst of each figure (each
/// may come from another plant). `None`: no such crossing in the band (MATLAB reports inf).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LoopMargins {
    pub gain_margin: Option<f64>,
    pub gain_margin_db: Option<f64>,
    pub phase_crossover_rad_s: Option<f64>,
    pub phase_margin_deg: Option<f64>,
    pub gain_crossover_rad_s: Option<f64>,
    pub delay_margin_s: Option<f64>,
    pub ms: f64,
    pub ms_rad_s: f64,
    pub mt: f64,
    pub bandwidth_rad_s: Option<f64>,
    /// Stable on every plant.
    pub stable: bool,
    /// Plants the figures are over (1: a single loop).
    pub plants: usize,
    /// The plant with the largest Ms (0 for a single loop).
    pub worst_ms_plant: usize,
    /// Plants on which the closed loop is unstable.
    pub unstable_plants: usize,
    pub what: &'static str,
    /// When the linear loop is not the whole loop (limits active in the first plant's step, the
    /// MR damper in the loop).
    pub notes: Vec<String>,
}

/// The analyses of some scenarios, built once for many gains.
#[derive(Debug, Clone)]
pub struct Analyses {
    analyses: Vec<Analysis>,
    first: Scenario,
}

impl Analyses {
    pub fn new(scenarios: &[Scenario]) -> Result<Self> {
        let first = scenarios
            .first()
            .ok_or_else(|| Error::invalid("margins", "needs at least one scenario"))?
            .clone();
        let analyses = scenarios
            .par_iter()
            .map(|sc| Analysis::sampled(sc, None))
            .collect::<Result<Vec<_>>>()?;
        Ok(Analyses { analyses, first })
    }

    /// Every plant's margins of `g`.
    pub fn margins(&self, g: Gains) -> Vec<Margins> {
        self.analyses.par_iter().map(|a| a.margins(g)).collect()
    }

    /// `g`'s margins, the worst over the plants, with the notes.
    pub fn summary(&self, g: Gains) -> LoopMargins {
        let mut s = worst(&self.margins(g));
        s.notes = nonlinear_notes(&self.first, g);
        s
    }

    /// Whether `g` meets `c` on every plant, and its margins; the violations named by plant
    /// where there are several.
    pub fn check(&self, c: &Constraints, g: Gains) -> (Verdict, LoopMargins) {
        let all = self.margins(g);
        let verdict = by_plant(all.iter().map(|m| c.check(m)).collect());
        let mut s = worst(&all);
        s.notes = nonlinear_notes(&self.first, g);
        (verdict, s)
    }

    /// [`Analyses::check`]'s verdict alone, from only the figures `c` reads
    /// ([`Analysis::verdict`]).
    pub fn verdict(&self, c: &Constraints, g: Gains) -> Verdict {
        by_plant(self.analyses.par_iter().map(|a| a.verdict(c, g)).collect())
    }
}

/// The plants' verdicts as one, each violation named by its plant where there are several.
fn by_plant(all: Vec<Verdict>) -> Verdict {
    let several = all.len() > 1;
    let violations: Vec<String> = all
        .into_iter()
        .enumerate()
        .flat_map(|(i, v)| {
            v.violations.into_iter().map(move |v| {
                if several {
                    format!("plant {i}: {v}")
                } else {
                    v
                }
            })
        })
        .collect();
    Verdict {
        feasible: violations.is_empty(),
        violations,
    }
}

/// The worst of each figure over `all` (at least one).
pub fn worst(all: &[Margins]) -> LoopMargins {
    let by_ms = (0..all.len())
        .max_by(|&a, &b| all[a].ms.total_cmp(&all[b].ms))
        .unwrap_or(0);
    let gm = (0..all.len())
        .filter(|&i| all[i].gain_margin.is_some())
        .min_by(|&a, &b| {
            let k = |i: usize| all[i].gain_margin.map_or(f64::INFINITY, |g| g.ln().abs());
            k(a).total_cmp(&k(b))
        });
    let pm = (0..all.len())
        .filter(|&i| all[i].phase_margin_deg.is_some())
        .min_by(|&a, &b| {
            let k = |i: usize| all[i].phase_margin_deg.map_or(f64::INFINITY, f64::abs);
            k(a).total_cmp(&k(b))
        });
    let dm = all
        .iter()
        .filter_map(|m| m.delay_margin_s)
        .min_by(f64::total_cmp);
    let bw = all
        .iter()
        .filter_map(|m| m.bandwidth_rad_s)
        .min_by(f64::total_cmp);
    let unstable = all.iter().filter(|m| !m.stable).count();
    LoopMargins {
        gain_margin: gm.and_then(|i| all[i].gain_margin),
        gain_margin_db: gm.and_then(|i| all[i].gain_margin_db),
        phase_crossover_rad_s: gm.and_then(|i| all[i].phase_crossover_rad_s),
        phase_margin_deg: pm.and_then(|i| all[i].phase_margin_deg),
        gain_crossover_rad_s: pm.and_then(|i| all[i].gain_crossover_rad_s),
        delay_margin_s: dm,
        ms: all[by_ms].ms,
        ms_rad_s: all[by_ms].ms_rad_s,
        mt: all.iter().map(|m| m.mt).fold(f64::NEG_INFINITY, f64::max),
        bandwidth_rad_s: bw,
        stable: unstable == 0,
        plants: all.len(),
        worst_ms_plant: by_ms,
        unstable_plants: unstable,
        what: WHAT,
        notes: Vec::new(),
    }
}

/// `g`'s margins on `scenarios` (the worst over them), with the notes.
pub fn summary(scenarios: &[Scenario], g: Gains) -> Result<LoopMargins> {
    Ok(Analyses::new(scenarios)?.summary(g))
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("inf".to_string(), |x| format!("{x:.digits$}"))
}

impl LoopMargins {
    /// The figures in one line, as the commands print them.
    pub fn line(&self) -> String {
        let over = if self.plants > 1 {
            format!(" (worst of {} plants)", self.plants)
        } else {
            String::new()
        };
        format!(
            "margins{over}: GM {} dB, PM {} deg, DM {} s, Ms {:.4}, Mt {:.4}, {}",
            opt(self.gain_margin_db, 2),
            opt(self.phase_margin_deg, 2),
            opt(self.delay_margin_s, 4),
            self.ms,
            self.mt,
            if self.stable {
                "stable".to_string()
            } else if self.plants > 1 {
                format!("unstable on {} plants", self.unstable_plants)
            } else {
                "unstable".to_string()
            }
        )
    }
}
