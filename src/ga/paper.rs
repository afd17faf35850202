//! The paper's GA exactly as docs/model.md section 5 defines it (after the MATLAB program in Liu's
//! "Advanced PID control", which the paper's 30 x 100 run comes from):
//!
//! 1. fitness f_i = 1 / (J_i + 1e-10);
//! 2. proportional reproduction: floor(f_i / sum f * N) copies of each individual, the remaining
//!    slots to the largest remainders; the new population is ordered best first;
//! 3. arithmetic crossover of consecutive pairs (1, 2), (3, 4), ... with probability Pc:
//!    child_i = a x_{i+1} + (1 - a) x_i and child_{i+1} = a x_i + (1 - a) x_{i+1}, a ~ U[0, 1);
//!    the best individual is then written into the last slot;
//! 4. per-gene mutation with probability Pm, replacing the gene by a uniform draw from its box;
//!    the best individual is again written into the last slot.
//!
//! Variants: the program's rank-graded Pm_i = 0.10 - i 0.01 / N (i = 1..N, slot i of the
//! reproduced, best-first population) instead of the constant Pm, and its literal crossover,
//! which crosses the population from before reproduction (its `Kpid`, not `TempE`).

use serde::{Deserialize, Serialize};

use super::bounds::BoundHandling;
use super::genes::{DIM, gene, gene_mut};
use super::rng::Draws;
use super::strategy::{Context, Strategy};
use crate::eval::batch::Population;

/// The mutation probability the paper states.
pub const PAPER_PM: f64 = 0.033;

/// Added to J before inverting, as the MATLAB program does.
pub const FITNESS_EPS: f64 = 1e-10;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum PmSchedule {
    /// The same Pm for every slot (the paper: 0.033).
    #[default]
    Constant,
    /// Pm_i = 0.10 - i 0.01 / N, slot i = 1..N (the MATLAB program).
    Graded,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum CrossoverSource {
    /// Cross the reproduced population (what the algorithm describes).
    #[default]
    Reproduced,
    /// Cross the population from before reproduction (what the MATLAB program literally does).
    PreReproduction,
}

/// Mutation probability of slot `i` (0-based) of `n`.
pub fn pm_at(schedule: PmSchedule, pm: f64, i: usize, n: usize) -> f64 {
    match schedule {
        PmSchedule::Constant => pm,
        PmSchedule::Graded => 0.10 - (i + 1) as f64 * 0.01 / n as f64,
    }
}

/// Buffers of [`reproduce`], kept across generations (breeding then allocates only the radix
/// sort's own buffer).
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    /// Parent of each slot of the new population, best first.
    pub slots: Vec<usize>,
    /// Every individual as (fitness bits << 64 | index), sorted: rank k's individual.
    order: Vec<u128>,
    /// Every individual as (falling cost order << 32 | index), while ranking.
    by_cost: Vec<u64>,
    fitness: Vec<f64>,
    copies: Vec<usize>,
    /// Every rank as (remainder bits << 64 | rank).
    remainders: Vec<u128>,
}

/// A fitness or a remainder, both finite and >= +0, as an integer of the same order (the
/// IEEE bit pattern of a non-negative double is monotone in its value).
#[inline(always)]
fn key(x: f64, i: usize) -> u128 {
    debug_assert!(x >= 0.0 && x.is_sign_positive());
    ((x.to_bits() as u128) << 64) | i as u128
}

/// The index in a [`key`].
#[inline(always)]
fn index(k: u128) -> usize {
    k as u64 as usize
}

/// `f32::total_cmp` order reversed, as an unsigned integer: a higher cost, a lower key.
#[inline(always)]
fn falling(c: f32) -> u32 {
    let b = c.to_bits();
    !(if b >> 31 == 1 { !b } else { b | 0x8000_0000 })
}

/// Fills `s.order` with every individual's [`key`], ascending (fitness, index).
///
/// Fitness is a non-increasing function of the cost, so the costs' falling order (equal costs
/// in index order) is nearly always the fitness order: it is sorted on 32-bit keys, then
/// checked to have fitness rise strictly wherever the cost changes. Where it does not (distinct
/// costs of equal fitness: every cost without a share has 0, and two tiny costs can round to
/// one 1 / (J + eps)), the fitness keys themselves are sorted.
fn rank(costs: &[f32], s: &mut Scratch) {
    let n = costs.len();
    let fitness = &s.fitness;
    s.order.clear();
    if n <= u32::MAX as usize {
        s.by_cost.clear();
        s.by_cost.extend(
            costs
                .iter()
                .enumerate()
                .map(|(i, &c)| ((falling(c) as u64) << 32) | i as u64),
        );
        // Stable on the cost half, and the keys start in index order.
        radsort::sort_by_key(&mut s.by_cost, |&k| (k >> 32) as u32);
        let at = |k: u64| k as u32 as usize;
        let agrees = s.by_cost.windows(2).all(|w| {
            let (fa, fb) = (fitness[at(w[0])], fitness[at(w[1])]);
            if w[0] >> 32 == w[1] >> 32 {
                fa == fb
            } else {
                fa < fb
            }
        });
        if agrees {
            s.order
                .extend(s.by_cost.iter().map(|&k| key(fitness[at(k)], at(k))));
            return;
        }
    }
    s.order
        .extend(fitness.iter().enumerate().map(|(i, &f)| key(f, i)));
    // Stable on the fitness half, and the keys start in index order.
    radsort::sort_by_key(&mut s.order, |&k| (k >> 64) as u64);
}

/// Proportional reproduction: fills `s.slots` with the parent of each slot of the new
/// population (best first) and returns the index of the best individual.
///
/// A radix sort of integer keys gives the ranks (ascending fitness, equal fitness in index
/// order: MATLAB's stable sort; see `rank`); the leftover slots go to the largest remainders,
/// found by a selection: the set of the `left` largest (remainder, rank) keys is the last `left` of
/// MATLAB's stable ascending sort of the remainders, and only the set matters.
pub fn reproduce(costs: &[f32], s: &mut Scratch) -> usize {
    let n = costs.len();
    s.fitness.clear();
    s.fitness.extend(costs.iter().map(|&j| {
        let f = 1.0 / (j as f64 + FITNESS_EPS);
        // A non-finite cost gets no share (1/inf is 0 already; this also catches J < -eps).
        if f.is_finite() && f > 0.0 { f } else { 0.0 }
    }));
    rank(costs, s);
    let fitness = &s.fitness;
    let best = index(s.order[n - 1]);
    let sum: f64 = fitness.iter().sum();
    s.slots.clear();
    if !(sum > 0.0 && sum.is_finite()) {
        // Nothing to prefer: keep everyone, best first.
        s.slots.extend(s.order.iter().rev().map(|&k| index(k)));
        return best;
    }
    // Copies per rank k (individual order[k]), then the leftover slots to the largest
    // remainders.
    s.copies.clear();
    s.remainders.clear();
    let mut assigned = 0usize;
    let scale = n as f64;
    s.copies.extend(s.order.iter().enumerate().map(|(k, &o)| {
        // The key's high half is the fitness itself; shares lie in [0, n], where truncation
        // is the floor and the integer is exact.
        let share = f64::from_bits((o >> 64) as u64) / sum * scale;
        let c = share as usize;
        assigned += c;
        s.remainders.push(key(share - c as f64, k));
        c
    }));
    let left = n.saturating_sub(assigned).min(n);
    // MATLAB loops from the end of the ascending sort: among equal remainders the better rank
    // wins, which the rank in the key's low bits decides.
    if left > 0 {
        s.remainders.select_nth_unstable(n - left);
        for &r in &s.remainders[n - left..] {
            s.copies[index(r)] += 1;
        }
    }
    for k in (0..n).rev() {
        for _ in 0..s.copies[k] {
            if s.slots.len() < n {
                s.slots.push(index(s.order[k]));
            }
        }
    }
    // Shares sum to n up to rounding; should one slot be left, it goes to the best.
    while s.slots.len() < n {
        s.slots.push(best);
    }
    best
}

/// docs/model.md section 5's GA.
#[derive(Debug, Clone)]
pub struct PaperGa {
    pub pc: f64,
    pub pm: f64,
    pub schedule: PmSchedule,
    pub source: CrossoverSource,
    scratch: Scratch,
}

impl PaperGa {
    pub fn new(pc: f64, pm: f64, schedule: PmSchedule, source: CrossoverSource) -> Self {
        PaperGa {
            pc,
            pm,
            schedule,
            source,
            scratch: Scratch::default(),
        }
    }
}

impl Strategy for PaperGa {
    fn breed(
        &mut self,
        ctx: &Context,
        pop: &Population,
        costs: &[f32],
        next: &mut Population,
        rng: &mut Draws,
    ) {
        let n = pop.len();
        let best = reproduce(costs, &mut self.scratch);
        for j in 0..DIM {
            let (src, dst) = (gene(pop, j), gene_mut(next, j));
            for (d, &s) in dst.iter_mut().zip(&self.scratch.slots) {
                *d = src[s];
            }
        }
        let best_x = [pop.kp[best], pop.kd[best], pop.ki[best]];
        let hold = BoundHandling::Clamp;

        let pc = self.pc as f32;
        let mut i = 0;
        while i + 1 < n {
            if rng.unit() < pc {
                let a = rng.unit();
                for j in 0..DIM {
                    let (x0, x1) = match self.source {
                        CrossoverSource::Reproduced => {
                            let g = gene(next, j);
                            (g[i], g[i + 1])
                        }
                        CrossoverSource::PreReproduction => {
                            let g = gene(pop, j);
                            (g[i], g[i + 1])
                        }
                    };
                    let g = gene_mut(next, j);
                    g[i] = ctx.bounds.repair(j, a * x1 + (1.0 - a) * x0, hold);
                    g[i + 1] = ctx.bounds.repair(j, a * x0 + (1.0 - a) * x1, hold);
                }
            }
            i += 2;
        }
        for (j, &x) in best_x.iter().enumerate() {
            gene_mut(next, j)[n - 1] = x;
        }

        let constant = self.pm as f32;
        for i in 0..n {
            let pm = match self.schedule {
                PmSchedule::Constant => constant,
                PmSchedule::Graded => pm_at(self.schedule, self.pm, i, n) as f32,
            };
            for j in 0..DIM {
                if rng.unit() < pm {
                    let (lo, w) = (ctx.bounds.lo[j], ctx.bounds.width[j]);
                    gene_mut(next, j)[i] = ctx.bounds.repair(j, lo + w * rng.unit(), hold);
                }
            }
        }
        for (j, &x) in best_x.iter().enumerate() {
            gene_mut(next, j)[n - 1] = x;
        }
    }
}
