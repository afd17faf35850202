//! The modern GA in the shape of GPU compute passes: the whole generation loop on the device
//! ([`gpu`], shaders/ga.wgsl) and its CPU twin ([`twin`]), on the same counter-based random
//! numbers ([`philox`]), so that a seed gives the same run on either.
//!
//! One generation, after the evaluation of population P with costs c:
//!
//! 1. statistics: per workgroup of 256 individuals the sum and count of the finite costs and the
//!    smallest key (cost total order, index), combined in a fixed binary tree, then the partials
//!    in a fixed order: the generation's record, the best individual ever (ties to the first
//!    generation that reached it), the stall count and the stopping rules (target, stall, the
//!    generation limit), all on the device;
//! 2. the elite threshold: the `elite`-th smallest key by radix selection, 8 bits a round,
//!    4 rounds for the cost and one per byte of the index (every key is distinct, so exactly
//!    `elite` individuals lie at or below it);
//! 3. breeding, one invocation per slot i: an elite individual stays in its slot (elitism in
//!    place: no sort, no compaction); every other slot gets one child of two tournament winners
//!    (the smallest key among `tournament` uniform contenders), crossed with probability Pc
//!    (BLX-alpha, or SBX's child or its mirror by a random bit), each gene mutated with
//!    probability Pm (Gaussian with sigma falling geometrically, by one f32 multiplication a
//!    generation, or polynomial), repaired into the box after each operator.
//!
//! Slot i's draws at breeding generation g are Philox blocks (i, g, b, 0) under the seed: block 0
//! the crossover decision and the three crossover uniforms, block 1 the three mutation decisions
//! and SBX's mirror bit, block 2 the three mutation steps, blocks 3.. the contenders. The first
//! population is block (i, 0, 0, 1): uniform in the box.
//!
//! Transcendentals are tables made on the host in f64 (the normal quantile, SBX's spread factor
//! u -> beta and polynomial mutation's u -> delta at 4097 points, linear between them over 4 more
//! bits, as the host GA's Gaussian table), nothing divides, and every product that meets an
//! addition is exact: its factors are cut to 12 significant bits (20 against a 4-bit fraction),
//! so a compiler that contracts the multiply and the add into an fma, as SPIR-V allows, changes
//! no bit (explicit fmas did not reproduce on lavapipe). The operators lose nothing by it: a
//! crossover point or a mutation step resolved to 2^-12 of itself is as random as before, and
//! the genes themselves keep all 24 bits. So for the same costs the twin and the shader agree bit
//! for bit on lavapipe (tests/suite/device_ga.rs checks whole runs). The evaluation itself is
//! another matter: its costs differ from the CPU kernel's by ulps on lavapipe and on hardware
//! (docs/model.md section 4), so a run on the CPU kernel and one on a GPU part after a few
//! generations; there the contract is the result's quality, not its bits.
//!
//! The history's means are kept as f32 sums (tree order) and divided on the host. What stays on
//! the host: the paper's GA (its proportional fitness 1 / (J + 1e-10), the normalisation and
//! the largest-remainder apportionment are f64, which WGSL lacks, and its operators are a few
//! microseconds at its 30 individuals), the CVaR reduction over plants (a sort per individual),
//! the `--time` budget (polled between batches of generations) and the f64 re-scoring.

pub mod gpu;
pub mod philox;
pub mod twin;

use super::bounds::{BoundHandling, Bounds};
use super::config::{GaConfig, GaKind};
use super::modern::{CrossoverKind, MutationKind, normal_quantile};
use super::outcome::History;
use super::stopping::StopReason;
use crate::error::{Error, Result};
use crate::sim::layout::{self, GaParams, GaRecord};

/// Table points: each table holds `TABLE_POINTS + 1` values. Keep in sync with shaders/ga.wgsl.
pub const TABLE_POINTS: usize = 4096;

/// Philox word where the contenders of the first tournament start (blocks 0..3 hold the
/// operators' words). Keep in sync with shaders/ga.wgsl.
pub const CONTENDER_WORD: u32 = 12;

/// Workgroup of the statistics passes. Keep in sync with `STATS_WG` in shaders/ga.wgsl.
pub const STATS_WG: usize = 256;

/// Most generations a device run records (16 bytes each); a longer run stays on the host.
pub const MAX_GENERATIONS: usize = 1 << 20;

/// The run the passes compute: the shader's uniform and its tables.
#[derive(Debug, Clone)]
pub struct Spec {
    pub params: GaParams,
    /// The normal quantile, SBX's beta and polynomial mutation's delta, each at
    /// (i + 0.5) / (TABLE_POINTS + 1), i = 0..=TABLE_POINTS.
    pub tables: Vec<f32>,
    pub n: usize,
    pub generations: usize,
    /// Selection rounds: 4 for the cost order, one per byte of the index.
    pub rounds: u32,
    pub time_s: Option<f64>,
}

/// True when `ga` runs on the device GA: the modern GA within its limits.
pub fn supports(ga: &GaConfig) -> bool {
    ga.kind == GaKind::Modern
        && ga.pop <= u32::MAX as usize
        && ga.generations <= MAX_GENERATIONS
        && ga.tournament <= u32::MAX as usize
}

/// The largest f32 not above `t` (so that `best <= t` in f32 is `best as f64 <= t`).
fn f32_at_most(t: f64) -> f32 {
    let f = t as f32;
    if (f as f64) > t { f.next_down() } else { f }
}

fn table(f: impl Fn(f64) -> f64) -> impl Iterator<Item = f32> {
    (0..=TABLE_POINTS).map(move |i| f((i as f64 + 0.5) / (TABLE_POINTS + 1) as f64) as f32)
}

/// Probability in units of 2^-24.
fn p24(p: f64) -> u32 {
    (p * (1u32 << 24) as f64).round() as u32
}

impl Spec {
    pub fn new(ga: &GaConfig, bounds: &Bounds) -> Result<Self> {
        ga.validate()?;
        bounds.validate()?;
        if !supports(ga) {
            return Err(Error::invalid(
                "ga",
                format!(
                    "the device GA runs the modern GA with at most {MAX_GENERATIONS} generations"
                ),
            ));
        }
        let n = ga.pop;
        let b = bounds.f32_box();
        let span = ga.generations.saturating_sub(2).max(1);
        let eta_c = ga.eta_c;
        let sbx_exp = 1.0 / (eta_c + 1.0);
        let eta_m = ga.eta_m;
        let poly_exp = 1.0 / (eta_m + 1.0);
        let mut tables: Vec<f32> = table(normal_quantile).collect();
        tables.extend(table(|u| {
            if u <= 0.5 {
                (2.0 * u).powf(sbx_exp)
            } else {
                (1.0 / (2.0 * (1.0 - u))).powf(sbx_exp)
            }
        }));
        tables.extend(table(|u| {
            if u < 0.5 {
                (2.0 * u).powf(poly_exp) - 1.0
            } else {
                1.0 - (2.0 * (1.0 - u)).powf(poly_exp)
            }
        }));
        let index_bytes = (u32::BITS - ((n - 1) as u32).leading_zeros())
            .div_ceil(8)
            .max(1);
        let mut flags = 0;
        if ga.crossover == CrossoverKind::Sbx {
            flags |= layout::GA_SBX;
        }
        if ga.mutation == MutationKind::Polynomial {
            flags |= layout::GA_POLYNOMIAL;
        }
        if ga.bound_handling == BoundHandling::Reflect {
            flags |= layout::GA_REFLECT;
        }
        if ga.target.is_some() {
            flags |= layout::GA_TARGET;
        }
        if ga.stall.is_some() {
            flags |= layout::GA_STALL;
        }
        let pad = |v: [f32; 3]| [v[0], v[1], v[2], 0.0];
        let params = GaParams {
            n: n as u32,
            stride: n as u32,
            elite: ga.elite() as u32,
            index_bytes,
            seed_lo: ga.seed as u32,
            seed_hi: (ga.seed >> 32) as u32,
            tournament: ga.tournament as u32,
            flags,
            pc24: p24(ga.pc),
            pm24: p24(ga.pm()),
            stall: ga.stall.unwrap_or(0).min(u32::MAX as usize) as u32,
            max_generations: ga.generations as u32,
            target_cost: ga.target.map_or(0.0, f32_at_most),
            alpha: ga.alpha as f32,
            blend_span: (1.0 + 2.0 * ga.alpha) as f32,
            sigma: ga.sigma as f32,
            sigma_end: ga.sigma_end as f32,
            sigma_ratio: (ga.sigma_end / ga.sigma).powf(1.0 / span as f64) as f32,
            sigma_span: span.min(u32::MAX as usize) as u32,
            _pad: 0,
            lo: pad(b.lo),
            hi: pad(b.hi),
            width: pad(b.width),
        };
        Ok(Spec {
            params,
            tables,
            n,
            generations: ga.generations,
            rounds: 4 + index_bytes,
            time_s: ga.time_s,
        })
    }

    /// Whether the run must look at the device's state while it runs (a stopping rule).
    pub fn has_stopping_rule(&self) -> bool {
        self.params.flags & (layout::GA_TARGET | layout::GA_STALL) != 0 || self.time_s.is_some()
    }
}

/// The stop reason a [`layout::GaState::stopped`] code stands for.
pub fn stop_reason(code: u32) -> StopReason {
    match code {
        layout::GA_STOP_TARGET => StopReason::Target,
        layout::GA_STOP_STALL => StopReason::Stall,
        layout::GA_STOP_TIME_HOST => StopReason::Time,
        _ => StopReason::Generations,
    }
}

/// The history of the first `g` records (the mean divided here, in f64).
pub fn history(records: &[GaRecord], n: usize) -> History {
    let mut h = History::default();
    for r in records {
        h.best.push(r.best as f64);
        h.mean.push(if r.finite > 0 {
            r.sum as f64 / r.finite as f64
        } else {
            f64::NAN
        });
        h.best_so_far.push(r.best_so_far as f64);
        h.non_finite.push(n - r.finite as usize);
    }
    h
}
