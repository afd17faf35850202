//! The run loop: draw the first generation, then evaluate, record, test the stopping rules and
//! breed, one [`BatchEvaluator::evaluate`] call per generation.

use std::time::{Duration, Instant};

use super::bounds::{BoundHandling, Bounds};
use super::genes::resize;
use super::observer::{GenerationStats, Observer};
use super::outcome::{History, Outcome};
use super::rng::Draws;
use super::stopping::{StopReason, Stopping};
use super::strategy::{Context, Strategy};
use crate::control::controller::Gains;
use crate::error::{Error, Result};
use crate::eval::batch::{BatchEvaluator, Population};

/// Generations of history allocated up front.
const HISTORY_ROOM: usize = 1 << 14;

/// Everything a run is given besides the strategy, the evaluator and the observer.
#[derive(Debug, Clone, Copy)]
pub struct RunSpec<'a> {
    /// Individuals per generation ([`GaConfig::pop`](super::GaConfig::pop)).
    pub pop: usize,
    pub bounds: &'a Bounds,
    pub bound_handling: BoundHandling,
    pub stopping: Stopping,
    pub seed: u64,
}

/// Runs `strategy` until a stopping rule ends it.
///
/// Fails if an argument is out of range (fewer than 2 individuals, no generations, a bad box)
/// or the evaluator fails; the GA itself never fails.
pub fn run(
    strategy: &mut dyn Strategy,
    spec: &RunSpec,
    evaluator: &mut dyn BatchEvaluator,
    observer: &mut dyn Observer,
) -> Result<Outcome> {
    let RunSpec {
        pop: n,
        bounds,
        bound_handling,
        seed,
        ..
    } = *spec;
    let stop = &spec.stopping;
    if n < 2 {
        return Err(Error::invalid(
            "population",
            format!("{n} individuals: needs at least 2"),
        ));
    }
    if n > u32::MAX as usize {
        return Err(Error::invalid("population", "at most 2^32 - 1 individuals"));
    }
    bounds.validate()?;
    stop.validate()?;
    let b32 = bounds.f32_box();
    let start = Instant::now();
    let mut rng = Draws::new(seed);
    let mut pop = Population::default();
    let mut next = Population::default();
    let mut costs = vec![0.0f32; n];
    // Room for the record of every generation (up to a bound: a run under a time budget may
    // allow far more generations than it takes).
    let room = stop.generations.min(HISTORY_ROOM);
    let mut history = History {
        best: Vec::with_capacity(room),
        mean: Vec::with_capacity(room),
        best_so_far: Vec::with_capacity(room),
        non_finite: Vec::with_capacity(room),
    };
    let mut evaluating = Duration::ZERO;
    let mut evaluations = 0u64;
    let mut best = (f64::INFINITY, Gains::new(f64::NAN, f64::NAN, f64::NAN));
    let mut shown_so_far = f64::INFINITY;
    let mut since_best = 0usize;
    let ctx0 = Context {
        bounds: &b32,
        bound_handling,
        generation: 0,
        max_generations: stop.generations,
    };
    strategy.initialise(n, &ctx0, &mut pop, &mut rng);
    resize(&mut next, n);
    let mut g = 0;
    let reason = loop {
        let t = Instant::now();
        evaluator.evaluate(&pop, &mut costs)?;
        evaluating += t.elapsed();
        evaluations += n as u64;
        g += 1;

        let Summary {
            best_at,
            sum,
            finite,
        } = summarise(&costs);
        let bc = best_at.map_or(f32::INFINITY, |i| costs[i]);
        let bi = best_at.unwrap_or(0);
        let gen_best = if bc.is_finite() {
            bc as f64
        } else {
            f64::INFINITY
        };
        if gen_best < best.0 || best.1.kp.is_nan() {
            if gen_best < best.0 {
                since_best = 0;
            }
            best = (gen_best, pop.gains(bi));
        } else {
            since_best += 1;
        }
        let mean = if finite > 0 {
            sum / finite as f64
        } else {
            f64::NAN
        };
        // What the history and the progress show: the costs, where the evaluator ranks by keys.
        let (shown_best, shown_mean) = evaluator.reported().unwrap_or((gen_best, mean));
        shown_so_far = shown_so_far.min(shown_best);
        history.best.push(shown_best);
        history.mean.push(shown_mean);
        history.best_so_far.push(shown_so_far);
        history.non_finite.push(n - finite);
        let elapsed = start.elapsed();
        observer.observe(&GenerationStats {
            generation: g,
            max_generations: stop.generations,
            best: shown_best,
            mean: shown_mean,
            best_so_far: shown_so_far,
            evaluations,
            elapsed,
        });

        if stop.target.is_some_and(|t| best.0 <= t) {
            break StopReason::Target;
        }
        if g >= stop.generations {
            break StopReason::Generations;
        }
        if stop.stall.is_some_and(|s| since_best >= s) {
            break StopReason::Stall;
        }
        if stop.time_s.is_some_and(|t| elapsed.as_secs_f64() >= t) {
            break StopReason::Time;
        }
        let ctx = Context {
            bounds: &b32,
            bound_handling,
            generation: g - 1,
            max_generations: stop.generations,
        };
        strategy.breed(&ctx, &pop, &costs, &mut next, &mut rng);
        std::mem::swap(&mut pop, &mut next);
    };
    Ok(Outcome {
        population: pop,
        costs,
        best: best.1,
        best_cost: best.0,
        history,
        generations: g,
        evaluations,
        elapsed: start.elapsed(),
        evaluating,
        stop: reason,
    })
}

/// One pass over a generation's costs.
struct Summary {
    /// The first index of the lowest cost below +inf (what a scan keeping the first strictly
    /// lower cost finds); None if every cost is +inf or NaN.
    best_at: Option<usize>,
    /// The finite costs' sum, in eight partial sums over the indices mod 8, added in order
    /// (the same mean every run, without one long chain of dependent additions).
    sum: f64,
    finite: usize,
}

/// `f32` order as an `i32` for every value but NaN (NaN: above everything). -0 and +0 stay
/// distinct keys, so the key only finds the lowest value; its first index comes from `==`.
#[inline(always)]
fn order_key(c: f32) -> i32 {
    let b = c.to_bits() as i32;
    if c.is_nan() {
        i32::MAX
    } else {
        b ^ (((b >> 31) as u32) >> 1) as i32
    }
}

/// The value of an [`order_key`] (other than NaN's).
fn from_key(k: i32) -> f32 {
    f32::from_bits((k ^ (((k >> 31) as u32) >> 1) as i32) as u32)
}

#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn summarise(costs: &[f32]) -> Summary {
    let (mut part, mut count, mut low) = ([0.0f64; 8], [0u32; 8], [i32::MAX; 8]);
    let chunks = costs.chunks_exact(8);
    let rest = chunks.remainder();
    for chunk in chunks {
        for k in 0..8 {
            let c = chunk[k];
            let ok = c.is_finite();
            part[k] += if ok { c as f64 } else { 0.0 };
            count[k] += ok as u32;
            low[k] = low[k].min(order_key(c));
        }
    }
    for (k, &c) in rest.iter().enumerate() {
        let ok = c.is_finite();
        part[k] += if ok { c as f64 } else { 0.0 };
        count[k] += ok as u32;
        low[k] = low[k].min(order_key(c));
    }
    let low = low.into_iter().min().unwrap_or(i32::MAX);
    let best_at = if low < order_key(f32::INFINITY) {
        let m = from_key(low);
        costs.iter().position(|&c| c == m)
    } else {
        None
    };
    Summary {
        best_at,
        sum: part.iter().sum(),
        finite: count.iter().map(|&c| c as usize).sum(),
    }
}
