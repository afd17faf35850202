//! Local refinement in f64 inside the box: a Hooke-Jeeves pattern search (compass polls along
//! each gain, a pattern move after each success, halved steps after each failure).
//!
//! J is piecewise smooth with jumps of w3 Ts where the first in-band sample moves (SPEC
//! section 4), so gradient methods are out; a poll-based search needs only comparisons and
//! stops on the better side of such an edge.

use serde::Serialize;

use super::{Bounds, DIM};
use crate::batch::{self, Problem};
use crate::controller::Gains;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// First step per gain, as a fraction of its box width.
    pub initial_step: f64,
    /// Stop once every step is below this fraction of its box width.
    pub min_step: f64,
    /// Cost evaluations at most.
    pub max_evaluations: usize,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            initial_step: 1e-2,
            min_step: 1e-10,
            max_evaluations: 5000,
        }
    }
}

/// Where a refinement ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Refined {
    pub gains: Gains,
    pub cost: f64,
    pub start_cost: f64,
    pub evaluations: usize,
}

/// Pattern search from `start` on a batch cost function (`costs` returns one cost per point).
/// Every point it evaluates lies in `bounds`; the result is never worse than `start`.
pub fn pattern_search(
    costs: &mut dyn FnMut(&[[f64; DIM]]) -> Vec<f64>,
    start: [f64; DIM],
    bounds: &Bounds,
    opt: &RefineOptions,
) -> Refined {
    let width: Vec<f64> = (0..DIM)
        .map(|j| {
            let [lo, hi] = bounds.range(j);
            hi - lo
        })
        .collect();
    let mut x = bounds.clamp(start);
    let mut fx = costs(&[x])[0];
    let start_cost = fx;
    let mut evals = 1usize;
    let mut step: Vec<f64> = width.iter().map(|w| w * opt.initial_step).collect();
    let mut polls: Vec<[f64; DIM]> = Vec::with_capacity(2 * DIM);
    while evals < opt.max_evaluations && (0..DIM).any(|j| step[j] > opt.min_step * width[j]) {
        polls.clear();
        for j in 0..DIM {
            for s in [1.0, -1.0] {
                let mut y = x;
                y[j] += s * step[j];
                let y = bounds.clamp(y);
                if y != x {
                    polls.push(y);
                }
            }
        }
        if polls.is_empty() {
            break;
        }
        let c = costs(&polls);
        evals += polls.len();
        let (bi, fb) = c
            .iter()
            .copied()
            .enumerate()
            .fold((0, f64::INFINITY), |a, (i, v)| if v < a.1 { (i, v) } else { a });
        if fb < fx {
            let y = polls[bi];
            // Pattern move: keep going in the direction that just paid off.
            let mut z = y;
            for j in 0..DIM {
                z[j] += y[j] - x[j];
            }
            let z = bounds.clamp(z);
            (x, fx) = (y, fb);
            if z != y && evals < opt.max_evaluations {
                let fz = costs(&[z])[0];
                evals += 1;
                if fz < fx {
                    (x, fx) = (z, fz);
                }
            }
        } else {
            for s in step.iter_mut() {
                *s *= 0.5;
            }
        }
    }
    Refined {
        gains: Gains::new(x[0], x[1], x[2]),
        cost: fx,
        start_cost,
        evaluations: evals,
    }
}

/// Refines `start` on `problem` with the f64 reference simulator.
pub fn refine(problem: &Problem, start: Gains, bounds: &Bounds, opt: &RefineOptions) -> Refined {
    let mut f = |pts: &[[f64; DIM]]| {
        let g: Vec<Gains> = pts.iter().map(|p| Gains::new(p[0], p[1], p[2])).collect();
        batch::costs_f64(problem, &g)
    };
    pattern_search(&mut f, start.as_array(), bounds, opt)
}

/// Refines each start and returns the best result (ties: the earliest start).
pub fn refine_best(
    problem: &Problem,
    starts: &[Gains],
    bounds: &Bounds,
    opt: &RefineOptions,
) -> Option<Refined> {
    let mut best: Option<Refined> = None;
    for &s in starts {
        let r = refine(problem, s, bounds, opt);
        if best.is_none_or(|b| r.cost < b.cost) {
            best = Some(r);
        }
    }
    best
}
