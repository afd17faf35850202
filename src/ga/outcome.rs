//! What a run returns: its last population, its best individual and its per-generation record.

use std::time::Duration;

use serde::Serialize;

use super::stopping::StopReason;
use crate::control::controller::Gains;
use crate::eval::batch::Population;

/// Per-generation record of a run (f32 costs, as the evaluator returned them; where it ranks by
/// keys, the costs it reports instead: see `BatchEvaluator::reported`).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct History {
    /// Best cost of each evaluated population (under constraints: of its feasible individuals,
    /// +inf where none is).
    pub best: Vec<f64>,
    /// Mean of the finite costs of each population (NaN if none was finite; under constraints,
    /// of the feasible individuals).
    pub mean: Vec<f64>,
    /// Best cost seen up to and including each generation.
    pub best_so_far: Vec<f64>,
    /// Individuals with a non-finite cost in each population.
    pub non_finite: Vec<usize>,
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct Outcome {
    /// The last evaluated population and its costs.
    pub population: Population,
    pub costs: Vec<f32>,
    /// The best individual ever evaluated and its (f32) cost.
    pub best: Gains,
    pub best_cost: f64,
    pub history: History,
    /// Populations evaluated (generation 1 is the initial population).
    pub generations: usize,
    pub evaluations: u64,
    /// Whole run, operators included.
    pub elapsed: Duration,
    /// Inside `evaluate` alone.
    pub evaluating: Duration,
    pub stop: StopReason,
}

impl Outcome {
    pub fn evaluations_per_second(&self) -> f64 {
        self.evaluations as f64 / self.elapsed.as_secs_f64().max(1e-12)
    }

    /// Indices of the `k` lowest f32 costs of the final population, best first; ties by index.
    pub fn lowest(&self, k: usize) -> Vec<usize> {
        let c = &self.costs;
        let k = k.min(c.len());
        let mut idx: Vec<usize> = (0..c.len()).collect();
        if k == 0 {
            return Vec::new();
        }
        let cmp = |a: &usize, b: &usize| c[*a].total_cmp(&c[*b]).then(a.cmp(b));
        idx.select_nth_unstable_by(k - 1, cmp);
        idx.truncate(k);
        idx.sort_unstable_by(cmp);
        idx
    }
}
