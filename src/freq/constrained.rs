//! Tuning under robustness constraints: an evaluator that computes each individual's cost and,
//! on the same device, its Ms, stability and (when asked) phase and gain margins, and folds the
//! constraints into the one cost the GA ranks.
//!
//! The GA sees one f32 per individual, so the constraint enters through that number:
//! - [`Ranking::FeasibleFirst`] (the modern GA, whose tournaments and elite compare costs only
//!   by order): a feasible individual keeps its cost J (capped at [`FEASIBLE_CAP`]); an
//!   infeasible one gets [`INFEASIBLE`] (1 + v), v its [`violation`] (> 0; an unstable one's
//!   plus its [`divergence`]). Every feasible key is
//!   below every infeasible one, so the order is exactly feasibility first, then J among the
//!   feasible and the violation among the infeasible (Deb's feasibility rules, Deb 2000,
//!   Comput. Methods Appl. Mech. Engrg. 186, 311-338).
//! - [`Ranking::Penalty`] (the paper GA, whose proportional selection needs a finite fitness
//!   1/(J + eps) that keeps the cost's scale): J + [`PENALTY`] v, a documented finite penalty;
//!   it does not guarantee a feasible winner, which is why the f64 check of the winner reports
//!   whether it is.
//!
//! Margins are of the linear loop (docs/model.md section 8); a robust problem's individual is
//! judged on its worst plant (worst Ms, stable only if stable on every plant, worst margins).

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::eval::batch::{BatchEvaluator, Population, Problem};
use crate::freq::batch::{MarginBatch, MarginOut, Needs};
use crate::freq::constraints::Constraints;
use crate::freq::gpu::GpuMargins;

/// How the constraints enter the cost.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Ranking {
    /// Feasible individuals by J, then infeasible ones by their violation.
    FeasibleFirst,
    /// J + PENALTY x violation.
    Penalty,
}

/// The key of an infeasible individual is INFEASIBLE (1 + v): above every feasible cost, and
/// 1e30 (1 + v) stays a finite f32 for every v up to the cap [`MAX_VIOLATION`].
pub const INFEASIBLE: f32 = 1.0e30;

/// A feasible individual's cost above this (never one of a stable loop over a finite horizon)
/// ranks as this.
pub const FEASIBLE_CAP: f32 = 0.5e30;

/// Violations are capped here (an unstable loop with an infinite grid Ms).
pub const MAX_VIOLATION: f32 = 1.0e6;

/// The paper GA's penalty per unit of violation, in units of the cost: an unstable individual
/// pays at least 1000 (the paper's J is about 12 at its optimum), an Ms 1 % above the limit 10.
pub const PENALTY: f64 = 1000.0;

/// How far an individual's f32 margins are from the limits: 0 when it meets them; 1 when the
/// closed loop is unstable, whatever its figures; otherwise the sum of the relative excesses
/// (Ms / ms_max - 1, (pm_min - PM) / pm_min, and for the gain margin
/// (ln gm_min - |ln GM|) / ln gm_min). NaN figures count as the worst.
///
/// Why an unstable loop's figures are not read: they measure nothing a limit means (at kp = 20
/// the paper's loop has a grid Ms near 1.1), and ranking unstable loops by them favoured the
/// box's high-gain corner: with them, about 6 % of the population of `tune --ms-max 1.4` was
/// stable in generations 1 to 30 and 90 % only from generation 38; without them, 90 % from
/// generation 9 and all but a few from generation 13.
pub fn violation(c: &Constraints, o: &MarginOut) -> f32 {
    if o.stable != 1 {
        return 1.0;
    }
    let mut v = 0.0f32;
    if let Some(lim) = c.ms_max {
        v += excess(o.ms / lim as f32 - 1.0);
    }
    if let Some(lim) = c.pm_min {
        v += excess((lim as f32 - o.pm_deg) / lim as f32);
    }
    if let Some(lim) = c.gm_min {
        let l = (lim as f32).ln();
        v += excess((l - o.gm.ln().abs()) / l);
    }
    v.min(MAX_VIOLATION)
}

/// One limit's relative excess `x` as the violation counts it: none below the limit, NaN as
/// the worst.
#[inline(always)]
fn excess(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else if x.is_nan() {
        MAX_VIOLATION
    } else {
        0.0
    }
}

/// A feasible individual's key: its cost, capped.
#[inline(always)]
fn feasible_key(j: f32) -> f32 {
    if j < FEASIBLE_CAP { j } else { FEASIBLE_CAP }
}

/// What the modern GA adds to an unstable individual's violation: ln(1 + J) / ln(1 + f32::MAX),
/// in [0, 1] (1 for a non-finite or negative J).
///
/// Why: every unstable loop has a violation of exactly 1, so without it the tournaments among
/// them are coin tosses and most of the population drifts through the box's unstable high-gain
/// region (measured: 94 % of the final population of `tune --ms-max 1.4` had kp > 3). Over a finite horizon an unstable loop's cost grows with how
/// fast it diverges, so ranking them by it leads the search back towards stability; the
/// logarithm keeps costs from 10 to 1e30 apart in an f32 key.
pub fn divergence(j: f32) -> f32 {
    if j.is_finite() && j >= 0.0 {
        (j.ln_1p() / f32::MAX.ln_1p()).min(1.0)
    } else {
        1.0
    }
}

/// The cost the GA ranks, from the evaluator's cost `j` and the violation `v`.
pub fn key(ranking: Ranking, j: f32, v: f32) -> f32 {
    match ranking {
        Ranking::FeasibleFirst if v == 0.0 => feasible_key(j),
        Ranking::FeasibleFirst => INFEASIBLE * (1.0 + v),
        Ranking::Penalty => (j as f64 + PENALTY * v as f64) as f32,
    }
}

/// [`key`] under feasibility first with an Ms limit `lim` alone, as the general loop of
/// `ConstrainedEvaluator::evaluate` gives it: the keys of the stable individuals from their
/// costs `out` in a pass without branches (it runs in vector registers), then those of the
/// unstable ones, few once the population nears the optimum. The general loop took 2 % of a
/// run of `tune --ms-max 1.4`.
fn ms_keys(lim: f32, margins: &[MarginOut], out: &mut [f32]) {
    for (o, m) in out.iter_mut().zip(margins) {
        let v = excess(m.ms / lim - 1.0).min(MAX_VIOLATION);
        let k = if v == 0.0 {
            feasible_key(*o)
        } else {
            INFEASIBLE * (1.0 + v)
        };
        *o = if m.stable == 1 { k } else { *o };
    }
    for (o, m) in out.iter_mut().zip(margins) {
        if m.stable != 1 {
            *o = key(Ranking::FeasibleFirst, *o, 1.0 + divergence(*o));
        }
    }
}

/// One population's feasible individuals: how many, and their best J and sum of finite J.
#[derive(Debug, Clone, Copy)]
struct Tally {
    feasible: usize,
    finite: usize,
    best: f32,
    sum: f64,
}

impl Default for Tally {
    fn default() -> Self {
        Tally {
            feasible: 0,
            finite: 0,
            best: f32::INFINITY,
            sum: 0.0,
        }
    }
}

impl Tally {
    fn add(&mut self, j: f32) {
        self.feasible += 1;
        if j.is_finite() {
            self.finite += 1;
            self.best = self.best.min(j);
            self.sum += j as f64;
        }
    }

    /// From [`Ranking::FeasibleFirst`] keys: the feasible ones are those up to FEASIBLE_CAP.
    /// Eight partial tallies over the indices mod 8, so that the pass runs in vector registers.
    fn of_feasible_keys(keys: &[f32]) -> Tally {
        let (mut n, mut best, mut sum) = ([0u32; 8], [f32::INFINITY; 8], [0.0f64; 8]);
        let chunks = keys.chunks_exact(8);
        let rest = chunks.remainder();
        for c in chunks {
            for l in 0..8 {
                // Selects, not branches or f32::min (keys are never NaN).
                let ok = c[l] <= FEASIBLE_CAP;
                let j = if ok { c[l] } else { 0.0 };
                n[l] += u32::from(ok);
                let m = if ok { j } else { f32::INFINITY };
                best[l] = if m < best[l] { m } else { best[l] };
                sum[l] += j as f64;
            }
        }
        let mut t = Tally::default();
        for &k in rest.iter().filter(|&&k| k <= FEASIBLE_CAP) {
            t.add(k);
        }
        let feasible = t.feasible + n.iter().map(|&c| c as usize).sum::<usize>();
        Tally {
            feasible,
            // A key up to the cap is finite.
            finite: feasible,
            best: best.iter().fold(t.best, |a, &b| a.min(b)),
            sum: t.sum + sum.iter().sum::<f64>(),
        }
    }
}

/// Where the margins are computed.
enum Engine {
    Cpu,
    Gpu(Box<GpuMargins>),
}

/// An evaluator's costs with the constraints folded in (see the module doc).
pub struct ConstrainedEvaluator<'a> {
    inner: &'a mut dyn BatchEvaluator,
    batch: MarginBatch,
    engine: Engine,
    constraints: Constraints,
    ranking: Ranking,
    margins: Vec<MarginOut>,
    /// The last population's costs J, before the keys.
    costs: Vec<f32>,
    /// How many individuals of each evaluated population met the limits on the f32 batch: what
    /// the keys hide (an infeasible individual's is about 1e30, or J plus a penalty).
    pub feasible_per_generation: Vec<usize>,
    /// The last population's best and mean J of its feasible individuals
    /// ([`BatchEvaluator::reported`]; the run's history records them).
    last_costs: Option<(f64, f64)>,
    /// Time spent on the margins.
    pub margin_time: Duration,
    /// Why the margins moved from the GPU to the CPU batch mid-run.
    pub fallback: Option<String>,
}

impl<'a> ConstrainedEvaluator<'a> {
    /// Wraps `inner` (built for `problem`): the margins of `problem`'s scenarios on the GPU of
    /// `inner` when it has one, else on the CPU's f32 batch.
    pub fn new(
        inner: &'a mut dyn BatchEvaluator,
        problem: &Problem,
        constraints: Constraints,
        ranking: Ranking,
    ) -> Result<Self> {
        constraints.validate()?;
        if constraints.is_empty() {
            return Err(Error::invalid(
                "constraints",
                "a constrained evaluator needs at least one limit",
            ));
        }
        let classical = constraints.pm_min.is_some() || constraints.gm_min.is_some();
        // The ranking reads only the figures a limit names, refined only for stable loops
        // (every unstable one is infeasible); the winner's report asks the batch for every
        // figure (`MarginBatch::individual`).
        let batch = MarginBatch::new(&problem.scenarios)?
            .with_classical(classical)
            .for_ranking(Needs {
                ms: constraints.ms_max.is_some(),
                pm: constraints.pm_min.is_some(),
                gm: constraints.gm_min.is_some(),
            });
        let engine = match inner.gpu_context() {
            Some(ctx) => Engine::Gpu(Box::new(GpuMargins::new(&ctx, &batch)?)),
            None => Engine::Cpu,
        };
        Ok(ConstrainedEvaluator {
            inner,
            batch,
            engine,
            constraints,
            ranking,
            margins: Vec::new(),
            costs: Vec::new(),
            feasible_per_generation: Vec::new(),
            last_costs: None,
            margin_time: Duration::ZERO,
            fallback: None,
        })
    }

    /// The last population's margins.
    pub fn margins(&self) -> &[MarginOut] {
        &self.margins
    }

    /// The last population's costs J (the inner evaluator's), before the constraints made them
    /// keys.
    pub fn costs(&self) -> &[f32] {
        &self.costs
    }

    /// Whether each individual of the last population meets the constraints on the f32 batch.
    pub fn feasible(&self) -> Vec<bool> {
        let c = &self.constraints;
        self.margins
            .iter()
            .map(|m| violation(c, m) == 0.0)
            .collect()
    }

    /// The costs J of `pop` on the wrapped evaluator, without margins or keys (the f32 cost of
    /// an individual that may have left the population, such as the best ever).
    pub fn costs_of(&mut self, pop: &Population, out: &mut [f32]) -> Result<()> {
        self.inner.evaluate(pop, out)
    }

    pub fn batch(&self) -> &MarginBatch {
        &self.batch
    }

    /// Where the margins run.
    pub fn margin_device(&self) -> &'static str {
        match self.engine {
            Engine::Cpu => "cpu f32 batch",
            Engine::Gpu(_) => "gpu",
        }
    }

    fn evaluate_margins(&mut self, pop: &Population) -> Result<()> {
        let n = pop.len();
        self.margins.resize(n, MarginOut::NON_FINITE);
        if let Engine::Gpu(g) = &mut self.engine {
            match g.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut self.margins) {
                Ok(()) => return Ok(()),
                Err(Error::Gpu(m)) => {
                    self.fallback = Some(format!(
                        "GPU margins failed ({m}); continuing on the CPU f32 batch"
                    ));
                    self.engine = Engine::Cpu;
                }
                Err(e) => return Err(e),
            }
        }
        self.batch
            .evaluate(&pop.kp, &pop.kd, &pop.ki, &mut self.margins)
    }
}

impl BatchEvaluator for ConstrainedEvaluator<'_> {
    fn name(&self) -> String {
        let m = match &self.engine {
            Engine::Cpu => "the cpu f32 batch".to_string(),
            Engine::Gpu(_) => "margins.wgsl".to_string(),
        };
        format!("{}; margins on {m}", self.inner.name())
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()> {
        self.inner.evaluate(pop, out)?;
        let t = Instant::now();
        self.evaluate_margins(pop)?;
        self.costs.clear();
        self.costs.extend_from_slice(out);
        let penalty = self.ranking == Ranking::Penalty;
        let mut tally = Tally::default();
        let c = &self.constraints;
        if let (Ranking::FeasibleFirst, Some(lim), None, None) =
            (self.ranking, c.ms_max, c.pm_min, c.gm_min)
        {
            ms_keys(lim as f32, &self.margins, out);
        } else {
            for (o, m) in out.iter_mut().zip(&self.margins) {
                let mut v = violation(c, m);
                if penalty && v == 0.0 {
                    tally.add(*o);
                }
                if self.ranking == Ranking::FeasibleFirst && m.stable != 1 {
                    v += divergence(*o);
                }
                *o = key(self.ranking, *o, v);
            }
        }
        if !penalty {
            // A feasible individual's key is its J (below FEASIBLE_CAP for any stable loop), an
            // infeasible one's far above: the keys alone tell, in a pass that runs across lanes.
            tally = Tally::of_feasible_keys(out);
        }
        self.feasible_per_generation.push(tally.feasible);
        let mean = if tally.finite > 0 {
            tally.sum / tally.finite as f64
        } else {
            f64::NAN
        };
        self.last_costs = Some((tally.best as f64, mean));
        self.margin_time += t.elapsed();
        Ok(())
    }

    fn reported(&self) -> Option<(f64, f64)> {
        self.last_costs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Ms-only pass gives every key the general loop gives, over costs and margins that
    /// take each branch: feasible, above the limit, NaN Ms, unstable, costs NaN, infinite or
    /// above the cap.
    #[test]
    fn ms_keys_are_the_general_keys() {
        let c = Constraints {
            ms_max: Some(1.4),
            ..Default::default()
        };
        let costs = [0.0, 9.2, 12.5, 3e29, 0.7e30, f32::INFINITY, f32::NAN, -1.0];
        let ms = [1.0, 1.3999, 1.4, 1.40001, 2.0, 1e9, f32::INFINITY, f32::NAN];
        let (mut margins, mut out) = (Vec::new(), Vec::new());
        for (&j, &m) in costs.iter().flat_map(|j| ms.iter().map(move |m| (j, m))) {
            for stable in [0, 1] {
                margins.push(MarginOut {
                    ms: m,
                    stable,
                    ..MarginOut::NON_FINITE
                });
                out.push(j);
            }
        }
        let general: Vec<f32> = out
            .iter()
            .zip(&margins)
            .map(|(&j, m)| {
                let d = if m.stable != 1 { divergence(j) } else { 0.0 };
                key(Ranking::FeasibleFirst, j, violation(&c, m) + d)
            })
            .collect();
        ms_keys(1.4, &margins, &mut out);
        for ((a, b), m) in out.iter().zip(&general).zip(&margins) {
            assert_eq!(a.to_bits(), b.to_bits(), "{m:?}: {a} vs {b}");
        }
        // Both sides of the limit occur.
        assert!(out.iter().any(|&k| k < FEASIBLE_CAP) && out.iter().any(|&k| k > FEASIBLE_CAP));
    }
}
