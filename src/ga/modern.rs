//! A GA for populations of thousands to millions: tournament selection, blend (BLX-alpha) or
//! simulated-binary crossover, Gaussian or polynomial mutation, elitism. Offspring are bred in
//! pairs; every gene is brought back into the box after each operator.
//!
//! The per-individual work is a handful of random draws and a few flops, so at 4096
//! individuals it costs far less than one closed-loop evaluation (100 samples) per individual.

use serde::{Deserialize, Serialize};

use super::{Context, DIM, Draws, Strategy, gene, gene_mut};
use crate::batch::Population;

/// Per-gene mutation probability when none is given.
pub const DEFAULT_PM: f64 = 0.1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CrossoverKind {
    /// BLX-alpha: each child gene uniform on the parents' interval widened by alpha each side.
    #[default]
    Blend,
    /// Simulated binary crossover (Deb and Agrawal 1995) with distribution index eta-c.
    Sbx,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum MutationKind {
    /// Add N(0, (sigma width)^2); sigma falls geometrically from sigma to sigma-end.
    #[default]
    Gaussian,
    /// Deb's polynomial mutation with distribution index eta-m.
    Polynomial,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Crossover {
    Blend { alpha: f32 },
    Sbx { eta: f32 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mutation {
    /// Standard deviations as fractions of the box width, at the first and the last generation.
    Gaussian { sigma: f32, sigma_end: f32 },
    Polynomial { eta: f32 },
}

#[derive(Debug, Clone)]
pub struct ModernGa {
    pub pc: f32,
    pub pm: f32,
    pub tournament: usize,
    pub elite: usize,
    pub crossover: Crossover,
    pub mutation: Mutation,
    /// Index scratch for the elite selection.
    pub(super) idx: Vec<u32>,
    /// The second value of the last Box-Muller pair.
    pub(super) spare: Option<f32>,
}

impl Default for ModernGa {
    fn default() -> Self {
        ModernGa {
            pc: 0.9,
            pm: DEFAULT_PM as f32,
            tournament: 2,
            elite: 1,
            crossover: Crossover::Blend { alpha: 0.5 },
            mutation: Mutation::Gaussian {
                sigma: 0.1,
                sigma_end: 0.001,
            },
            idx: Vec::new(),
            spare: None,
        }
    }
}

#[inline(always)]
fn tournament(k: usize, costs: &[f32], rng: &mut Draws) -> usize {
    let n = costs.len();
    if k == 2 {
        let (a, b) = rng.index2(n);
        return if costs[b] < costs[a] { b } else { a };
    }
    let mut best = rng.index(n);
    for _ in 1..k {
        let c = rng.index(n);
        if costs[c] < costs[best] {
            best = c;
        }
    }
    best
}

impl ModernGa {
    #[inline(always)]
    fn normal(&mut self, rng: &mut Draws) -> f32 {
        match self.spare.take() {
            Some(z) => z,
            None => {
                let (a, b) = rng.normal_pair();
                self.spare = Some(b);
                a
            }
        }
    }

    /// Mutation step of one gene as a fraction of its box width, for the chosen operator.
    #[inline(always)]
    fn mutation_step(&mut self, sigma: f32, rng: &mut Draws) -> f32 {
        match self.mutation {
            Mutation::Gaussian { .. } => sigma * self.normal(rng),
            Mutation::Polynomial { eta } => {
                let u = rng.unit();
                let e = 1.0 / (eta + 1.0);
                if u < 0.5 {
                    (2.0 * u).powf(e) - 1.0
                } else {
                    1.0 - (2.0 * (1.0 - u)).powf(e)
                }
            }
        }
    }
}

impl Strategy for ModernGa {
    fn breed(
        &mut self,
        ctx: &Context,
        pop: &Population,
        costs: &[f32],
        next: &mut Population,
        rng: &mut Draws,
    ) {
        let n = pop.len();
        let b = ctx.bounds;
        let how = ctx.handling;

        // Elites: the `elite` lowest costs, best first, ties by index (deterministic).
        let e = self.elite.min(n - 1);
        if e > 0 {
            self.idx.clear();
            self.idx.extend(0..n as u32);
            let cmp = |a: &u32, b: &u32| {
                costs[*a as usize]
                    .total_cmp(&costs[*b as usize])
                    .then(a.cmp(b))
            };
            self.idx.select_nth_unstable_by(e - 1, cmp);
            self.idx[..e].sort_unstable_by(cmp);
            for j in 0..DIM {
                let (src, dst) = (gene(pop, j), gene_mut(next, j));
                for (d, &s) in dst[..e].iter_mut().zip(&self.idx[..e]) {
                    *d = src[s as usize];
                }
            }
        }

        let sigma = match self.mutation {
            Mutation::Gaussian { sigma, sigma_end } => {
                let span = ctx.generations.saturating_sub(2).max(1) as f64;
                let f = (ctx.generation as f64 / span).min(1.0);
                (sigma as f64 * (sigma_end as f64 / sigma as f64).powf(f)) as f32
            }
            Mutation::Polynomial { .. } => 0.0,
        };

        let (kp, kd, ki) = (&pop.kp, &pop.kd, &pop.ki);
        let mut i = e;
        while i < n {
            let p1 = tournament(self.tournament, costs, rng);
            let p2 = tournament(self.tournament, costs, rng);
            let x1 = [kp[p1], kd[p1], ki[p1]];
            let x2 = [kp[p2], kd[p2], ki[p2]];
            let (mut c1, mut c2) = (x1, x2);
            if rng.unit() < self.pc {
                match self.crossover {
                    Crossover::Blend { alpha } => {
                        let s = 1.0 + 2.0 * alpha;
                        for j in 0..DIM {
                            let (u1, u2) = rng.unit2();
                            let d = x2[j] - x1[j];
                            c1[j] = b.repair(j, x1[j] + (u1 * s - alpha) * d, how);
                            c2[j] = b.repair(j, x1[j] + (u2 * s - alpha) * d, how);
                        }
                    }
                    Crossover::Sbx { eta } => {
                        let ex = 1.0 / (eta + 1.0);
                        for j in 0..DIM {
                            let u = rng.unit();
                            let beta = if u <= 0.5 {
                                (2.0 * u).powf(ex)
                            } else {
                                (1.0 / (2.0 * (1.0 - u))).powf(ex)
                            };
                            let (a, c) = (x1[j], x2[j]);
                            c1[j] = b.repair(j, 0.5 * ((1.0 + beta) * a + (1.0 - beta) * c), how);
                            c2[j] = b.repair(j, 0.5 * ((1.0 - beta) * a + (1.0 + beta) * c), how);
                        }
                    }
                }
            }
            for c in [&mut c1, &mut c2] {
                let (u0, u1) = rng.unit2();
                let u2 = rng.unit();
                for (j, u) in [u0, u1, u2].into_iter().enumerate() {
                    if u < self.pm {
                        let step = self.mutation_step(sigma, rng);
                        c[j] = b.repair(j, c[j] + step * b.width[j], how);
                    }
                }
            }
            for j in 0..DIM {
                let g = gene_mut(next, j);
                g[i] = c1[j];
                if i + 1 < n {
                    g[i + 1] = c2[j];
                }
            }
            i += 2;
        }
    }
}
