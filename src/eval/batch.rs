//! Whole-population evaluation: the boundary between an optimiser and the hardware. The GA moves
//! its population, then makes one [`BatchEvaluator::evaluate`] call per generation.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::control::controller::Gains;
use crate::error::{Error, Result};
use crate::sim::kernel::{self, Scratch};
use crate::sim::layout::{self, ScenarioParams};
use crate::sim::scenario::Scenario;
use crate::sim::sim64;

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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Reduction {
    #[default]
    Mean,
    Max,
    /// sum of weight_s cost_s with the scenarios' weights.
    WeightedSum,
    /// CVaR at the problem's `cvar_alpha`: the mean of the ceil((1 - alpha) S) largest costs.
    /// Needs a sort per individual, so the GPU evaluator reads the per-scenario costs back and
    /// reduces them here, with the same code as the CPU path.
    Cvar,
}

/// Everything one cost evaluation needs: one or more scenarios and how to reduce over them.
#[derive(Debug, Clone)]
pub struct Problem {
    pub scenarios: Vec<Scenario>,
    /// Weight per scenario (weighted sum); same length as `scenarios`.
    pub weights: Vec<f64>,
    pub reduction: Reduction,
    /// The level of [`Reduction::Cvar`], in (0, 1); unused by the other reductions.
    pub cvar_alpha: f64,
}

/// CVaR level of a problem that does not set one.
pub const DEFAULT_CVAR_ALPHA: f64 = 0.9;

impl Problem {
    pub fn single(sc: Scenario) -> Self {
        Problem {
            scenarios: vec![sc],
            weights: vec![1.0],
            reduction: Reduction::Mean,
            cvar_alpha: DEFAULT_CVAR_ALPHA,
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
            cvar_alpha: DEFAULT_CVAR_ALPHA,
        })
    }

    /// Sets the CVaR level; it must lie strictly between 0 and 1.
    pub fn with_cvar_alpha(mut self, alpha: f64) -> Result<Self> {
        check_cvar_alpha(alpha)?;
        self.cvar_alpha = alpha;
        Ok(self)
    }

    /// Kernel parameters of every scenario and the concatenated reference samples they index.
    pub fn kernel_inputs(&self) -> (Vec<ScenarioParams>, Vec<f32>) {
        let mut refs = Vec::new();
        let mut params = Vec::with_capacity(self.scenarios.len());
        for (sc, &w) in self.scenarios.iter().zip(&self.weights) {
            params.push(ScenarioParams::new(sc, refs.len() as u32, w as f32));
            refs.extend(layout::reference_samples(sc));
        }
        (params, refs)
    }

    /// Fails when a sampled plant has an entry beyond the f32 range: the f32 kernels would see
    /// it as infinite and every cost of every individual would be non-finite.
    pub fn check_f32_range(&self) -> Result<()> {
        for sc in &self.scenarios {
            let p = &sc.plant;
            let largest = p
                .phi
                .iter()
                .chain(p.gamma_a.iter())
                .chain(p.gamma_b.iter())
                .chain(p.c.iter())
                // A NaN entry stays the answer (f64::max would drop it).
                .fold(0.0f64, |m, v| {
                    if v.is_nan() || v.abs() > m {
                        v.abs()
                    } else {
                        m
                    }
                });
            if largest.is_nan() || largest > f32::MAX as f64 {
                return Err(Error::invalid(
                    "plant",
                    format!(
                        "its sampled model holds {largest:e}, beyond the f32 range ({:e}) of the \
                         evaluators, so every cost would be non-finite; rescale the plant (its units)",
                        f32::MAX
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Combines one individual's per-scenario costs.
    pub fn reduce(&self, costs: impl Iterator<Item = f64>) -> f64 {
        reduce(self.reduction, &self.weights, self.cvar_alpha, costs)
    }
}

pub fn check_cvar_alpha(alpha: f64) -> Result<()> {
    if alpha.is_finite() && alpha > 0.0 && alpha < 1.0 {
        Ok(())
    } else {
        Err(Error::invalid(
            "cvar-alpha",
            format!("{alpha} must lie strictly between 0 and 1"),
        ))
    }
}

/// Shared by every path so the reductions agree (inf stays inf, NaN becomes +inf).
pub fn reduce(
    r: Reduction,
    weights: &[f64],
    cvar_alpha: f64,
    costs: impl Iterator<Item = f64>,
) -> f64 {
    let v = match r {
        Reduction::Mean => mean(&costs.collect::<Vec<f64>>()),
        Reduction::Cvar => cvar(&costs.collect::<Vec<f64>>(), cvar_alpha),
        Reduction::Max => costs.fold(f64::NEG_INFINITY, f64::max),
        Reduction::WeightedSum => costs.zip(weights).fold(0.0, |acc, (c, &w)| acc + w * c),
    };
    if v.is_nan() { f64::INFINITY } else { v }
}

/// Mean as min + mean(c - min): exact when every cost is equal (M identical plants give the
/// nominal cost bit for bit, on the GPU's f32 reduce pass too), and with less cancellation than
/// a plain sum. Empty or not finite: +inf.
pub fn mean(costs: &[f64]) -> f64 {
    if costs.is_empty() || costs.iter().any(|c| !c.is_finite()) {
        return f64::INFINITY;
    }
    let lo = costs.iter().copied().fold(f64::INFINITY, f64::min);
    lo + costs.iter().map(|c| c - lo).sum::<f64>() / costs.len() as f64
}

/// How many of `n` costs CVaR at `alpha` averages: ceil((1 - alpha) n), at least 1. The 1e-9
/// keeps levels such as 0.75 of 4 from rounding up to one more plant than intended.
pub fn cvar_count(n: usize, alpha: f64) -> usize {
    (((1.0 - alpha) * n as f64) - 1e-9)
        .ceil()
        .clamp(1.0, n.max(1) as f64) as usize
}

/// Mean of the [`cvar_count`] largest costs: CVaR_alpha of the empirical distribution, rounded
/// to whole scenarios. Empty or not finite: +inf.
pub fn cvar(costs: &[f64], alpha: f64) -> f64 {
    if costs.is_empty() || costs.iter().any(|c| !c.is_finite()) {
        return f64::INFINITY;
    }
    let n = costs.len();
    let k = cvar_count(n, alpha);
    if k == n {
        // The same summation as `mean`, so the level that takes every plant gives it exactly.
        return mean(costs);
    }
    let mut v = costs.to_vec();
    // Only which k are largest matters, not their order: a partial selection, not a sort.
    v.select_nth_unstable_by(k - 1, |a, b| b.total_cmp(a));
    v.truncate(k);
    // A fixed order for the sum, so that equal inputs give equal results whatever the selection
    // left behind.
    v.sort_by(|a, b| b.total_cmp(a));
    mean(&v)
}

/// One cost per individual for a whole population, on some device.
pub trait BatchEvaluator: Send {
    /// What runs the evaluation, for logs and reports ("cpu f32 kernel, 2 threads", adapter name).
    fn name(&self) -> String;
    /// `out[i]` is individual i's reduced cost; `+inf` where it is not finite.
    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()>;
    /// The GPU device this evaluator runs on, if any: work added per individual (the margins of
    /// constrained tuning) runs there too.
    fn gpu_context(&self) -> Option<crate::eval::gpu::GpuContext> {
        None
    }
    /// Device-to-host transfers waited on so far (0 where nothing crosses a bus).
    fn read_backs(&self) -> u64 {
        0
    }
    /// The WGSL evaluator underneath, where there is one that still works: a GA can then keep
    /// its population on that device (`crate::ga::device`).
    fn gpu(&mut self) -> Option<&mut crate::eval::gpu::GpuEvaluator> {
        None
    }
    /// The last population's best and mean cost as a reader should see them, where
    /// [`evaluate`](BatchEvaluator::evaluate) hands the GA ranking keys rather than costs (under
    /// robustness constraints: the feasible individuals' J, +inf and NaN where none is
    /// feasible). None: the values it hands over are the costs. The run's history and its
    /// progress show these; the GA still ranks by the keys.
    fn reported(&self) -> Option<(f64, f64)> {
        None
    }
}

thread_local! {
    /// The kernel's scratch of this thread, reused by every evaluation on it.
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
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
        // Each thread keeps its scratch across calls: a small population's call then allocates
        // nothing.
        if n <= CHUNK {
            SCRATCH.with_borrow_mut(|scratch| {
                self.chunk(&pop.kp, &pop.kd, &pop.ki, out, scratch);
            });
            return Ok(());
        }
        let this = &*self;
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(c, o)| {
            let r = c * CHUNK..c * CHUNK + o.len();
            SCRATCH.with_borrow_mut(|scratch| {
                this.chunk(
                    &pop.kp[r.clone()],
                    &pop.kd[r.clone()],
                    &pop.ki[r],
                    o,
                    scratch,
                );
            });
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
