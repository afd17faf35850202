//! Whole-population evaluation: the boundary between an optimiser and the hardware. The GA moves
//! its population, then makes one [`BatchEvaluator::evaluate`] call per generation.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::controller::Gains;
use crate::error::{Error, Result};
use crate::kernel::{self, Scratch};
use crate::layout::ScenarioParams;
use crate::scenario::Scenario;
use crate::sim64;

/// Individuals as structure of arrays, the layout the kernels read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Population {
    pub kp: Vec<f32>,
    pub kd: Vec<f32>,
    pub ki: Vec<f32>,
}

impl Population {
    pub fn from_gains(gains: &[Gains]) -> Self {
        let mut p = Population::default();
        p.set_from_gains(gains);
        p
    }

    /// Refills in place, keeping the allocations.
    pub fn set_from_gains(&mut self, gains: &[Gains]) {
        self.kp.clear();
        self.kd.clear();
        self.ki.clear();
        for g in gains {
            self.kp.push(g.kp as f32);
            self.kd.push(g.kd as f32);
            self.ki.push(g.ki as f32);
        }
    }

    pub fn len(&self) -> usize {
        self.kp.len()
    }

    pub fn is_empty(&self) -> bool {
        self.kp.is_empty()
    }

    pub fn gains(&self, i: usize) -> Gains {
        Gains::new(self.kp[i] as f64, self.kd[i] as f64, self.ki[i] as f64)
    }
}

/// How per-scenario costs combine into one cost per individual.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Reduction {
    #[default]
    Mean,
    Max,
    /// sum of weight_s cost_s with the scenarios' weights.
    WeightedSum,
}

/// Everything one cost evaluation needs: one or more scenarios and how to reduce over them.
#[derive(Debug, Clone)]
pub struct Problem {
    pub scenarios: Vec<Scenario>,
    /// Weight per scenario (weighted sum); same length as `scenarios`.
    pub weights: Vec<f64>,
    pub reduction: Reduction,
}

impl Problem {
    pub fn single(sc: Scenario) -> Self {
        Problem {
            scenarios: vec![sc],
            weights: vec![1.0],
            reduction: Reduction::Mean,
        }
    }

    pub fn new(scenarios: Vec<Scenario>, weights: Vec<f64>, reduction: Reduction) -> Result<Self> {
        if scenarios.is_empty() {
            return Err(Error::invalid("problem", "needs at least one scenario"));
        }
        if weights.len() != scenarios.len() {
            return Err(Error::invalid(
                "scenario weights",
                "need one weight per scenario",
            ));
        }
        if weights.iter().any(|w| !w.is_finite() || *w < 0.0) {
            return Err(Error::invalid(
                "scenario weights",
                "must be finite and >= 0",
            ));
        }
        Ok(Problem {
            scenarios,
            weights,
            reduction,
        })
    }

    /// Kernel parameters of every scenario and the concatenated reference samples they index.
    pub fn kernel_inputs(&self) -> (Vec<ScenarioParams>, Vec<f32>) {
        let mut refs = Vec::new();
        let mut params = Vec::with_capacity(self.scenarios.len());
        for (sc, &w) in self.scenarios.iter().zip(&self.weights) {
            params.push(sc.params(refs.len() as u32, w as f32));
            refs.extend(sc.reference_samples_f32());
        }
        (params, refs)
    }

    /// Sum over scenarios of horizon: closed-loop samples per individual.
    pub fn steps_per_individual(&self) -> u64 {
        self.scenarios.iter().map(|s| s.horizon as u64).sum()
    }

    /// Combines one individual's per-scenario costs.
    pub fn reduce(&self, costs: impl Iterator<Item = f64>) -> f64 {
        reduce(self.reduction, &self.weights, costs)
    }
}

/// Shared by every path so the reductions agree (inf stays inf).
pub fn reduce(r: Reduction, weights: &[f64], costs: impl Iterator<Item = f64>) -> f64 {
    let mut acc = match r {
        Reduction::Max => f64::NEG_INFINITY,
        _ => 0.0,
    };
    let mut n = 0usize;
    for (c, &w) in costs.zip(weights) {
        n += 1;
        acc = match r {
            Reduction::Mean => acc + c,
            Reduction::Max => acc.max(c),
            Reduction::WeightedSum => acc + w * c,
        };
    }
    let v = if r == Reduction::Mean {
        acc / n as f64
    } else {
        acc
    };
    if v.is_nan() { f64::INFINITY } else { v }
}

/// One cost per individual for a whole population, on some device.
pub trait BatchEvaluator: Send {
    /// What runs the evaluation, for logs and reports ("cpu f32 kernel, 2 threads", adapter name).
    fn name(&self) -> String;
    /// `out[i]` is individual i's reduced cost; `+inf` where it is not finite.
    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()>;
}

/// Individuals per rayon task: big enough to amortise scheduling, small enough to balance 2..64
/// threads at pop 4096.
const CHUNK: usize = 256;

/// The f32 CPU kernel on every core (rayon). The CPU fallback of the GPU evaluator.
pub struct CpuEvaluator {
    params: Vec<ScenarioParams>,
    refs: Vec<f32>,
    problem: Problem,
}

impl CpuEvaluator {
    pub fn new(problem: &Problem) -> Self {
        let (params, refs) = problem.kernel_inputs();
        CpuEvaluator {
            params,
            refs,
            problem: problem.clone(),
        }
    }

    fn chunk(&self, kp: &[f32], kd: &[f32], ki: &[f32], out: &mut [f32], scratch: &mut Scratch) {
        if self.params.len() == 1 {
            kernel::evaluate(&self.params[0], &self.refs, kp, kd, ki, out, scratch);
            return;
        }
        let n = kp.len();
        let mut per = vec![vec![0.0f32; n]; self.params.len()];
        for (sp, dst) in self.params.iter().zip(per.iter_mut()) {
            kernel::evaluate(sp, &self.refs, kp, kd, ki, dst, scratch);
        }
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.problem.reduce(per.iter().map(|c| c[i] as f64)) as f32;
        }
    }
}

impl BatchEvaluator for CpuEvaluator {
    fn name(&self) -> String {
        format!("cpu f32 kernel, {} threads", rayon::current_num_threads())
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()> {
        let n = pop.len();
        if out.len() != n {
            return Err(Error::invalid(
                "output",
                "length differs from the population",
            ));
        }
        if n <= CHUNK {
            let mut scratch = Scratch::default();
            self.chunk(&pop.kp, &pop.kd, &pop.ki, out, &mut scratch);
            return Ok(());
        }
        let this = &*self;
        out.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each_init(Scratch::default, |scratch, (c, o)| {
                let r = c * CHUNK..c * CHUNK + o.len();
                this.chunk(
                    &pop.kp[r.clone()],
                    &pop.kd[r.clone()],
                    &pop.ki[r],
                    o,
                    scratch,
                );
            });
        Ok(())
    }
}

/// f64 reference costs for a list of gains (the truth; used to re-score and in tests).
pub fn costs_f64(problem: &Problem, gains: &[Gains]) -> Vec<f64> {
    gains.par_iter().map(|&g| cost_f64(problem, g)).collect()
}

/// The reduced f64 cost of one individual.
pub fn cost_f64(problem: &Problem, g: Gains) -> f64 {
    problem.reduce(problem.scenarios.iter().map(|sc| sim64::cost(sc, g)))
}
