//! The CPU twin of shaders/ga.wgsl: the same passes, function for function, on the same Philox
//! draws, tables and exact products, over any [`BatchEvaluator`]. Fed the costs the device
//! computes (the GPU evaluator itself), it reproduces a device run bit for bit on an IEEE
//! adapter; on the CPU kernel, whose costs agree with the shader's to an ulp or two, it is the
//! same algorithm, equal in quality.

use std::time::Instant;

use rayon::prelude::*;

use super::philox::{mul_wide, philox};
use super::{STATS_WG, Spec, history, stop_reason};
use crate::control::controller::Gains;
use crate::error::Result;
use crate::eval::batch::{BatchEvaluator, Population};
use crate::ga::config::GaConfig;
use crate::ga::observer::{GenerationStats, Observer};
use crate::ga::outcome::Outcome;
use crate::ga::{Bounds, StopReason};
use crate::sim::layout::{self, GaParams, GaRecord, GaState};

/// Offsets of the tables in [`Spec::tables`].
const T_NORMAL: usize = 0;
const T_SBX: usize = super::TABLE_POINTS + 1;
const T_POLY: usize = 2 * (super::TABLE_POINTS + 1);

#[inline(always)]
fn block(p: &GaParams, i: u32, g: u32, b: u32, stream: u32) -> [u32; 4] {
    philox([i, g, b, stream], [p.seed_lo, p.seed_hi])
}

#[inline(always)]
fn unit24(w: u32) -> f32 {
    (w >> 8) as f32 * (1.0 / 16_777_216.0)
}

#[inline(always)]
fn chance(w: u32, p24: u32) -> bool {
    (w >> 8) < p24
}

/// The shader's `keep12`: 12 significant bits, so that products of two are exact.
#[inline(always)]
fn keep12(v: f32) -> f32 {
    f32::from_bits(v.to_bits() & 0xffff_f000)
}

/// 20 significant bits (a product with a 4-bit fraction is exact).
#[inline(always)]
fn keep20(v: f32) -> f32 {
    f32::from_bits(v.to_bits() & 0xffff_fff0)
}

#[inline(always)]
fn table16(tables: &[f32], t: usize, w: u32) -> f32 {
    let v = w >> 16;
    let i = t + (v >> 4) as usize;
    let (a, b) = (tables[i], tables[i + 1]);
    let f = (v & 15) as f32 * 0.0625;
    a + keep20(b - a) * f
}

/// f32 total order as an unsigned integer (NaN above +inf).
#[inline(always)]
pub fn order_key(c: f32) -> u32 {
    let b = c.to_bits();
    if b >> 31 == 1 { !b } else { b | 0x8000_0000 }
}

#[inline(always)]
fn key_less(a: (u32, u32), b: (u32, u32)) -> bool {
    a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
}

/// The shader's compare-and-pick max and min.
#[inline(always)]
fn rmax(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

#[inline(always)]
fn rmin(a: f32, b: f32) -> f32 {
    if a < b { a } else { b }
}

#[inline(always)]
fn repair(p: &GaParams, lo: f32, hi: f32, x: f32) -> f32 {
    let mut v = x;
    if p.flags & layout::GA_REFLECT != 0 {
        let below = lo + (lo - v);
        let above = hi - (v - hi);
        v = if v < lo { below } else { v };
        v = if v > hi { above } else { v };
    }
    rmin(rmax(v, lo), hi)
}

fn genes(pop: &Population) -> [&[f32]; 3] {
    [&pop.kp, &pop.kd, &pop.ki]
}

/// The `init` pass.
pub fn init(spec: &Spec) -> Population {
    let p = &spec.params;
    let n = spec.n;
    let mut pop = Population {
        kp: vec![0.0; n],
        kd: vec![0.0; n],
        ki: vec![0.0; n],
    };
    for i in 0..n {
        let w = block(p, i as u32, 0, 0, 1);
        for (j, g) in [&mut pop.kp, &mut pop.kd, &mut pop.ki]
            .into_iter()
            .enumerate()
        {
            let u = w[j] >> 8;
            let hi_part = (u >> 12) as f32 * (1.0 / 4096.0);
            let lo_part = (u & 0xfff) as f32 * (1.0 / 16_777_216.0);
            let width = keep12(p.width[j]);
            let x = (p.lo[j] + width * hi_part) + width * lo_part;
            g[i] = repair(p, p.lo[j], p.hi[j], x);
        }
    }
    pop
}

/// (sum, finite count, key) of one tree slot.
type Slot = (f32, u32, (u32, u32));

const PAD: Slot = (0.0, 0, (u32::MAX, u32::MAX));

/// The shader's `tree`: slot t takes slot t + s, s = 128, 64, ..., 1.
fn tree(w: &mut [Slot; STATS_WG]) -> Slot {
    let mut s = STATS_WG / 2;
    while s > 0 {
        for t in 0..s {
            let (a, b) = (w[t], w[t + s]);
            let key = if key_less(b.2, a.2) { b.2 } else { a.2 };
            w[t] = (a.0 + b.0, a.1 + b.1, key);
        }
        s /= 2;
    }
    w[0]
}

/// The `stats_partial` and `stats_final` passes.
pub fn stats(
    spec: &Spec,
    costs: &[f32],
    pop: &Population,
    st: &mut GaState,
    records: &mut Vec<GaRecord>,
) {
    if st.stopped != 0 {
        return;
    }
    let p = &spec.params;
    let n = spec.n;
    let groups = n.div_ceil(STATS_WG);
    let partials: Vec<Slot> = (0..groups)
        .map(|g| {
            let mut w = [PAD; STATS_WG];
            for (t, slot) in w.iter_mut().enumerate() {
                let i = g * STATS_WG + t;
                if i < n {
                    let c = costs[i];
                    let finite = c.is_finite();
                    *slot = (
                        if finite { c } else { 0.0 },
                        finite as u32,
                        (order_key(c), i as u32),
                    );
                }
            }
            tree(&mut w)
        })
        .collect();
    let mut w = [PAD; STATS_WG];
    for (t, slot) in w.iter_mut().enumerate() {
        let (mut sum, mut count, mut key) = (0.0f32, 0u32, (u32::MAX, u32::MAX));
        for part in partials.iter().skip(t).step_by(STATS_WG) {
            sum += part.0;
            count += part.1;
            if key_less(part.2, key) {
                key = part.2;
            }
        }
        *slot = (sum, count, key);
    }
    let (sum, count, key) = tree(&mut w);
    let finite_best = key.0 < order_key(f32::INFINITY);
    let gen_best = if finite_best {
        costs[key.1 as usize]
    } else {
        f32::INFINITY
    };
    let bi = if finite_best { key.1 as usize } else { 0 };
    let g = st.generation + 1;
    if gen_best < st.best_cost || st.best_set == 0 {
        if gen_best < st.best_cost {
            st.since_best = 0;
        }
        st.best_cost = gen_best;
        st.best_kp = pop.kp[bi];
        st.best_kd = pop.kd[bi];
        st.best_ki = pop.ki[bi];
        st.best_set = 1;
    } else {
        st.since_best += 1;
    }
    records.push(GaRecord {
        best: gen_best,
        sum,
        finite: count,
        best_so_far: st.best_cost,
    });
    st.generation = g;
    if p.flags & layout::GA_TARGET != 0 && st.best_cost <= p.target_cost {
        st.stopped = layout::GA_STOP_TARGET;
    } else if g >= p.max_generations {
        st.stopped = layout::GA_STOP_GENERATIONS;
    } else if p.flags & layout::GA_STALL != 0 && st.since_best >= p.stall {
        st.stopped = layout::GA_STOP_STALL;
    }
    let bg = g - 1;
    st.sigma = if bg == 0 {
        p.sigma
    } else if bg >= p.sigma_span {
        p.sigma_end
    } else {
        st.sigma * p.sigma_ratio
    };
}

/// The `select_count` / `select_pick` rounds: their result, the `elite`-th smallest key
/// (keys are distinct, so it is the same whatever finds it).
pub fn select(spec: &Spec, costs: &[f32], st: &mut GaState) {
    if st.stopped != 0 {
        return;
    }
    let e = spec.params.elite as usize;
    if e == 0 {
        (st.prefix_hi, st.prefix_lo) = (0, 0);
        return;
    }
    let mut keys: Vec<u64> = costs
        .iter()
        .enumerate()
        .map(|(i, &c)| ((order_key(c) as u64) << 32) | i as u64)
        .collect();
    let (_, t, _) = keys.select_nth_unstable(e - 1);
    st.prefix_hi = (*t >> 32) as u32;
    st.prefix_lo = *t as u32;
}

/// The winner of one tournament.
fn tournament(p: &GaParams, costs: &[f32], i: u32, g: u32, first: u32) -> usize {
    let mut best = (u32::MAX, u32::MAX);
    let mut b = first / 4;
    let mut w = block(p, i, g, b, 0);
    for c in 0..p.tournament {
        let word = first + c;
        if word / 4 != b {
            b = word / 4;
            w = block(p, i, g, b, 0);
        }
        let idx = mul_wide(w[(word % 4) as usize], p.n).0;
        let key = (order_key(costs[idx as usize]), idx);
        if key_less(key, best) {
            best = key;
        }
    }
    best.1 as usize
}

/// One slot of the `breed` pass.
fn child(spec: &Spec, costs: &[f32], pop: &Population, st: &GaState, i: usize) -> [f32; 3] {
    let p = &spec.params;
    let cur = genes(pop);
    let key = (order_key(costs[i]), i as u32);
    let elite = p.elite > 0 && !key_less((st.prefix_hi, st.prefix_lo), key);
    if st.stopped != 0 || elite {
        return [cur[0][i], cur[1][i], cur[2][i]];
    }
    let g = st.generation - 1;
    let iu = i as u32;
    let a = tournament(p, costs, iu, g, super::CONTENDER_WORD);
    let b = tournament(p, costs, iu, g, super::CONTENDER_WORD + p.tournament);
    let w0 = block(p, iu, g, 0, 0);
    let w1 = block(p, iu, g, 1, 0);
    let w2 = block(p, iu, g, 2, 0);
    let cross = chance(w0[0], p.pc24);
    let sbx = p.flags & layout::GA_SBX != 0;
    let poly = p.flags & layout::GA_POLYNOMIAL != 0;
    let mirror = (w1[3] >> 31) == 1;
    let sigma = st.sigma;
    let t = &spec.tables;
    std::array::from_fn(|j| {
        let (lo, hi) = (p.lo[j], p.hi[j]);
        let (x, y) = (cur[j][a], cur[j][b]);
        let crossed = if sbx {
            let beta = keep12(table16(t, T_SBX, w0[j + 1]));
            let half = keep12(0.5 * (x - y));
            let m = 0.5 * (x + y);
            if mirror {
                m - beta * half
            } else {
                m + beta * half
            }
        } else {
            let tt = keep12(keep12(unit24(w0[j + 1]) * p.blend_span) - p.alpha);
            x + tt * keep12(y - x)
        };
        let c = if cross { repair(p, lo, hi, crossed) } else { x };
        let (step, scale) = if poly {
            (table16(t, T_POLY, w2[j]), p.width[j])
        } else {
            (table16(t, T_NORMAL, w2[j]), sigma * p.width[j])
        };
        let mutated = repair(p, lo, hi, c + keep12(step) * keep12(scale));
        if chance(w1[j], p.pm24) { mutated } else { c }
    })
}

/// The `breed` pass, into `next`.
pub fn breed(spec: &Spec, costs: &[f32], pop: &Population, st: &GaState, next: &mut Population) {
    let n = spec.n;
    let kids: Vec<[f32; 3]> = (0..n)
        .into_par_iter()
        .with_min_len(1024)
        .map(|i| child(spec, costs, pop, st, i))
        .collect();
    for (j, g) in [&mut next.kp, &mut next.kd, &mut next.ki]
        .into_iter()
        .enumerate()
    {
        g.clear();
        g.extend(kids.iter().map(|k| k[j]));
    }
}

/// Philox stream of the paper GA's breeding draws. Keep in sync with shaders/ga.wgsl.
const PAPER_STREAM: u32 = 2;

/// The shader's `fitness`: 1 / (J + 1e-10) in f32, 0 where not a positive finite number.
#[inline(always)]
fn fitness(c: f32) -> f32 {
    let f = 1.0 / (c + 1e-10);
    if f.is_finite() && f > 0.0 { f } else { 0.0 }
}

/// The shader's `sum_tree` over one workgroup.
fn sum_tree(w: &mut [f32; STATS_WG]) -> f32 {
    let mut s = STATS_WG / 2;
    while s > 0 {
        for t in 0..s {
            w[t] += w[t + s];
        }
        s /= 2;
    }
    w[0]
}

/// `paper_sum_partial` and `paper_sum_final`: the fitness sum in the shader's order.
fn fitness_sum(costs: &[f32]) -> f32 {
    let partials: Vec<f32> = costs
        .chunks(STATS_WG)
        .map(|c| {
            let mut w = [0.0f32; STATS_WG];
            for (slot, &j) in w.iter_mut().zip(c) {
                *slot = fitness(j);
            }
            sum_tree(&mut w)
        })
        .collect();
    let mut w = [0.0f32; STATS_WG];
    for (t, slot) in w.iter_mut().enumerate() {
        let mut sum = 0.0f32;
        for p in partials.iter().skip(t).step_by(STATS_WG) {
            sum += p;
        }
        *slot = sum;
    }
    sum_tree(&mut w)
}

/// The parent of every slot (the passes from `paper_sort` to `paper_scan_groups`, and
/// `parent`), and the best individual.
pub fn paper_parents(costs: &[f32]) -> (Vec<u32>, u32) {
    let n = costs.len();
    // Keys are distinct, so any sort gives the bitonic network's order.
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.sort_unstable_by_key(|&i| (order_key(costs[i as usize]), i));
    let sum = fitness_sum(costs);
    let unit = sum / n as f32;
    let shares = sum > 0.0 && sum.is_finite() && unit > 0.0;
    let mut counts = vec![1u32; n];
    let mut rems = vec![0.0f32; n];
    if shares {
        for k in 0..n {
            let share = fitness(costs[order[k] as usize]) / unit;
            let fl = share.floor();
            counts[k] = fl as u32;
            rems[k] = share - fl;
        }
    }
    let total: u32 = counts.iter().fold(0u32, |a, &c| a.wrapping_add(c));
    let left = n as u32 - total.min(n as u32);
    if left > 0 {
        let key = |k: usize| (!rems[k].to_bits(), k as u32);
        let mut keys: Vec<(u32, u32)> = (0..n).map(key).collect();
        let (_, &mut thr, _) = keys.select_nth_unstable(left as usize - 1);
        for (k, c) in counts.iter_mut().enumerate() {
            if !key_less(thr, key(k)) {
                *c += 1;
            }
        }
    }
    let mut ends = counts;
    let mut run = 0u32;
    for e in ends.iter_mut() {
        run = run.wrapping_add(*e);
        *e = run;
    }
    let parents = (0..n as u32)
        .map(|s| {
            let k = ends.partition_point(|&e| e <= s);
            order[if k == n { 0 } else { k }]
        })
        .collect();
    (parents, order[0])
}

/// The shader's `uniform_gene`.
#[inline(always)]
fn uniform_gene(p: &GaParams, j: usize, w: u32) -> f32 {
    let u = w >> 8;
    let hi_part = (u >> 12) as f32 * (1.0 / 4096.0);
    let lo_part = (u & 0xfff) as f32 * (1.0 / 16_777_216.0);
    let width = keep12(p.width[j]);
    clamp_gene(p, j, (p.lo[j] + width * hi_part) + width * lo_part)
}

#[inline(always)]
fn clamp_gene(p: &GaParams, j: usize, x: f32) -> f32 {
    rmin(rmax(x, p.lo[j]), p.hi[j])
}

/// The `paper_breed` pass, into `next` (the paper GA's whole breeding after the statistics).
pub fn paper_breed(
    spec: &Spec,
    costs: &[f32],
    pop: &Population,
    st: &GaState,
    next: &mut Population,
) {
    let n = spec.n;
    if st.stopped != 0 {
        next.clone_from(pop);
        return;
    }
    let p = &spec.params;
    let paper = spec.paper.as_ref().expect("a paper spec");
    let (parents, best) = paper_parents(costs);
    let cur = genes(pop);
    let g = st.generation - 1;
    let at = |i: u32| -> [f32; 3] { std::array::from_fn(|j| cur[j][i as usize]) };
    let place = |s: usize, x: [f32; 3]| -> [f32; 3] {
        if s == n - 1 {
            return at(best);
        }
        let p24 = paper.pm_slots[s];
        let d = block(p, s as u32, g, 1, PAPER_STREAM);
        let u = block(p, s as u32, g, 2, PAPER_STREAM);
        std::array::from_fn(|j| {
            if chance(d[j], p24) {
                uniform_gene(p, j, u[j])
            } else {
                x[j]
            }
        })
    };
    let kids: Vec<[f32; 3]> = (0..n.div_ceil(2))
        .into_par_iter()
        .with_min_len(512)
        .flat_map_iter(|pair| {
            let (s0, s1) = (2 * pair, 2 * pair + 1);
            let mut x0 = at(parents[s0]);
            if s1 >= n {
                return vec![place(s0, x0)];
            }
            let mut x1 = at(parents[s1]);
            let w = block(p, pair as u32, g, 0, PAPER_STREAM);
            if chance(w[0], p.pc24) {
                let (y0, y1) = if p.flags & layout::GA_PAPER_PRE != 0 {
                    (at(s0 as u32), at(s1 as u32))
                } else {
                    (x0, x1)
                };
                let a = keep12(unit24(w[1]));
                for j in 0..3 {
                    let d = a * keep12(y1[j] - y0[j]);
                    x0[j] = clamp_gene(p, j, y0[j] + d);
                    x1[j] = clamp_gene(p, j, y1[j] - d);
                }
            }
            vec![place(s0, x0), place(s1, x1)]
        })
        .collect();
    for (j, gene) in [&mut next.kp, &mut next.kd, &mut next.ki]
        .into_iter()
        .enumerate()
    {
        gene.clear();
        gene.extend(kids.iter().map(|k| k[j]));
    }
}

/// A fresh state: nothing evaluated, no best yet.
pub fn fresh_state() -> GaState {
    GaState {
        best_cost: f32::INFINITY,
        best_kp: f32::NAN,
        best_kd: f32::NAN,
        best_ki: f32::NAN,
        ..bytemuck::Zeroable::zeroed()
    }
}

/// A whole device-GA run on the CPU over `evaluator`, one generation at a time (the observer
/// sees each as it ends; the `--time` budget is checked after each).
pub fn run(
    ga: &GaConfig,
    bounds: &Bounds,
    evaluator: &mut dyn BatchEvaluator,
    observer: &mut dyn Observer,
) -> Result<Outcome> {
    let spec = Spec::new(ga, bounds)?;
    let start = Instant::now();
    let mut pop = init(&spec);
    let mut next = pop.clone();
    let mut costs = vec![0.0f32; spec.n];
    let mut st = fresh_state();
    let mut records = Vec::with_capacity(spec.generations);
    let mut evaluating = std::time::Duration::ZERO;
    let mut time_up = false;
    loop {
        let t = Instant::now();
        evaluator.evaluate(&pop, &mut costs)?;
        evaluating += t.elapsed();
        stats(&spec, &costs, &pop, &mut st, &mut records);
        let r = records.last().expect("one record a generation");
        observer.observe(&GenerationStats {
            generation: st.generation as usize,
            max_generations: spec.generations,
            best: r.best as f64,
            mean: if r.finite > 0 {
                r.sum as f64 / r.finite as f64
            } else {
                f64::NAN
            },
            best_so_far: r.best_so_far as f64,
            evaluations: st.generation as u64 * spec.n as u64,
            elapsed: start.elapsed(),
        });
        if st.stopped != 0 {
            break;
        }
        if spec
            .time_s
            .is_some_and(|t| start.elapsed().as_secs_f64() >= t)
        {
            time_up = true;
            break;
        }
        if spec.paper.is_some() {
            paper_breed(&spec, &costs, &pop, &st, &mut next);
        } else {
            select(&spec, &costs, &mut st);
            breed(&spec, &costs, &pop, &st, &mut next);
        }
        std::mem::swap(&mut pop, &mut next);
    }
    let stop = if time_up {
        StopReason::Time
    } else {
        stop_reason(st.stopped)
    };
    Ok(outcome(
        &spec, pop, costs, &st, &records, start, evaluating, stop,
    ))
}

/// The [`Outcome`] of a finished run.
#[allow(clippy::too_many_arguments)] // a run's every result
pub(crate) fn outcome(
    spec: &Spec,
    population: Population,
    costs: Vec<f32>,
    st: &GaState,
    records: &[GaRecord],
    start: Instant,
    evaluating: std::time::Duration,
    stop: StopReason,
) -> Outcome {
    let g = st.generation as usize;
    Outcome {
        population,
        costs,
        best: Gains::new(st.best_kp as f64, st.best_kd as f64, st.best_ki as f64),
        best_cost: if st.best_cost.is_finite() {
            st.best_cost as f64
        } else {
            f64::INFINITY
        },
        history: history(&records[..g.min(records.len())], spec.n),
        generations: g,
        evaluations: g as u64 * spec.n as u64,
        elapsed: start.elapsed(),
        evaluating,
        stop,
    }
}
