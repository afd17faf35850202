//! Both GAs in the shape of GPU compute passes: the whole generation loop on the device
//! ([`gpu`], shaders/ga.wgsl) and its CPU twin ([`twin`]), on the same counter-based random
//! numbers ([`philox`]), so that a seed gives the same run on either.
//!
//! One generation of the modern GA, after the evaluation of population P with costs c:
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
//! The history's means are kept as f32 sums (tree order) and divided on the host.
//!
//! The paper GA (docs/model.md section 5) after the same statistics pass:
//!
//! 1. order: the keys (cost total order, index), which give the fitness order, sorted best
//!    first by a bitonic network (Batcher 1968) over the population padded to a power of two
//!    N: blocks of [`SORT_BLOCK`] keys sorted in workgroup memory in one dispatch, then per merge
//!    length k > SORT_BLOCK the steps with distance j >= SORT_BLOCK as global passes and the rest
//!    in one more workgroup-memory pass. That is 1 dispatch at the paper's 30 (N = 32), 36 at
//!    65 536 and 78 at 1 048 576 (a plain global network: 15, 136 and 210), each global pass
//!    reading and writing the 8-byte keys once, in order. Chosen by cost at n up to 2^20:
//!    counting ranks (each key against all) is one pass but n^2 comparisons, 10^12 at 2^20; a
//!    radix sort over the 32-bit cost key needs a stable multi-pass scatter with per-workgroup
//!    histograms and scans, more passes and code than the bitonic merges for keys that already
//!    tie-break by index; the bitonic network is data-independent, so no branch depends on the
//!    keys, and its O(N log^2 N) work at 2^20 is some 66 coalesced global passes, comparable to
//!    one evaluation of 100 steps. The keys are distinct, so the order is the same whatever
//!    sorts them (the twin sorts with the standard library);
//! 2. fitness f = 1 / (J + 1e-10) in f32 (0 where not positive and finite), summed in index
//!    order by the statistics' fixed tree; one share's worth u = sum / n; per rank, share = f / u
//!    (a quotient, so no product meets the subtraction below), copies = floor(share),
//!    remainder = share - floor(share) (exact); a sum that is not positive and finite keeps
//!    everyone once, best first, as the host does;
//! 3. the `left` = n - sum(copies) leftover slots (none when rounding assigned n or more) to
//!    the largest remainders, ties to the better rank: the `left`-th smallest key
//!    (not(remainder bits), rank) by the modern GA's radix selection, and one more copy for
//!    every key at or below it;
//! 4. the slots' end positions by a prefix sum of the copies in rank order (integers: exact in
//!    any order); slot s takes the rank whose slots first end after s (a binary search), and
//!    slots past every rank's end (rounding fell short) the best, as on the host, which also
//!    drops the copies past slot n;
//! 5. one invocation per pair of slots (2p, 2p + 1): with probability Pc (Philox block
//!    (p, g, 0, 2): word 0 the decision, word 1 the weight a, cut to 12 bits) the arithmetic
//!    crossover x0 + a (x1 - x0) and x1 - a (x1 - x0), the difference cut to 12 bits so the
//!    product is exact, of the reproduced pair (or the pre-reproduction pair, as the MATLAB
//!    program); then per slot s < n - 1 and gene j, with the slot's Pm (the constant or the
//!    graded schedule, rounded once from f64 to units of 2^-24 by the host), a uniform draw from
//!    the box (blocks (s, g, 1, 2) for the decisions and (s, g, 2, 2) for the draws); the last
//!    slot gets the generation's best (the smallest key), which is what the host's two writes
//!    of the best leave there. Clamped into the box after each operator, as on the host.
//!
//! What differs from the host paper GA ([`super::paper`]): the fitness, its sum, the shares
//! and the remainders are f32, not f64, so a share within a few f32 ulps of an integer, or two
//! remainders within an ulp, can round to another apportionment than the host's (on the test
//! costs of tests/suite/device_paper_ga.rs none does); among equal costs the lower index ranks
//! better (the host ranks the higher index first, MATLAB's stable ascending sort read from the
//! end); the random numbers are Philox draws keyed by (pair or slot, generation, block), not
//! one sequential stream, and the crossover weight has 12 bits; so a seed gives another run
//! than on the host, of the same distribution of results (tests/suite/device_paper_ga.rs checks
//! the paper preset over 50 seeds by a Mann-Whitney U test). The paper passes bind 14 storage
//! buffers ([`PAPER_STORAGE_BUFFERS`]); an adapter allowing fewer breeds the paper GA on the
//! host. Division: the fitness and the shares divide, and lavapipe's f32 division is correctly
//! rounded, so the twin matches it bit for bit there; GPUs may divide to within an ulp or two
//! (WGSL allows 2.5 ulp), and there, as for the evaluation, the contract is the result's
//! quality, not its bits.
//!
//! What stays on the host: the CVaR reduction over plants (a sort per individual), the
//! `--time` budget (polled between batches of generations), the f64 re-scoring of the final
//! candidates (the truth, docs/model.md section 4), and any run under robustness constraints
//! (ranked through the margins evaluator).

pub mod gpu;
pub mod philox;
pub mod twin;

use super::bounds::{BoundHandling, Bounds};
use super::config::{GaConfig, GaKind};
use super::modern::{CrossoverKind, MutationKind, normal_quantile};
use super::outcome::History;
use super::paper::{self, CrossoverSource};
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

/// Keys a workgroup of the paper GA's sort orders in its memory. Keep in sync with
/// `SORT_BLOCK` in shaders/ga.wgsl.
pub const SORT_BLOCK: usize = 512;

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
    /// The paper GA's own inputs (`None`: the modern GA).
    pub paper: Option<PaperSpec>,
}

/// What the paper GA's passes need besides [`GaParams`].
#[derive(Debug, Clone)]
pub struct PaperSpec {
    /// Each slot's Pm in units of 2^-24 ([`paper::pm_at`] rounded once from f64).
    pub pm_slots: Vec<u32>,
    /// The population padded to a power of two (the bitonic sort's length).
    pub n_pad: usize,
}

impl PaperSpec {
    /// The bitonic sort's dispatches in their order, as (local, k, j): first the blocks of
    /// [`SORT_BLOCK`] sorted in workgroup memory (k = 0), then per merge length k = 2 SORT_BLOCK,
    /// ..., n_pad the global steps j = k / 2, ..., SORT_BLOCK and one local pass for the rest.
    pub fn sort_steps(&self) -> Vec<(bool, u32, u32)> {
        let mut steps = vec![(true, 0, 0)];
        let mut k = 2 * SORT_BLOCK;
        while k <= self.n_pad {
            let mut j = k / 2;
            while j >= SORT_BLOCK {
                steps.push((false, k as u32, j as u32));
                j /= 2;
            }
            steps.push((true, k as u32, (SORT_BLOCK / 2) as u32));
            k *= 2;
        }
        steps
    }
}

/// Storage buffers per shader stage the paper GA's passes bind (the modern GA's 8 and the
/// paper's 6); an adapter with fewer breeds the paper GA on the host.
pub const PAPER_STORAGE_BUFFERS: u32 = 14;

/// True when `ga` runs on the device GA: either kind within its limits.
pub fn supports(ga: &GaConfig) -> bool {
    let common = ga.pop <= 1 << 31 && ga.generations <= MAX_GENERATIONS;
    common
        && match ga.kind {
            GaKind::Modern => ga.tournament <= u32::MAX as usize,
            GaKind::Paper => true,
        }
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
                    "the device GA runs at most {MAX_GENERATIONS} generations of at most 2^31 individuals"
                ),
            ));
        }
        let n = ga.pop;
        let b = bounds.f32_box();
        let index_bytes = (u32::BITS - ((n - 1) as u32).leading_zeros())
            .div_ceil(8)
            .max(1);
        let pad = |v: [f32; 3]| [v[0], v[1], v[2], 0.0];
        let mut stops = 0;
        if ga.target.is_some() {
            stops |= layout::GA_TARGET;
        }
        if ga.stall.is_some() {
            stops |= layout::GA_STALL;
        }
        // What both kinds read; the paper's passes leave the modern operators' fields at 0.
        let common = GaParams {
            n: n as u32,
            stride: n as u32,
            elite: 0,
            index_bytes,
            seed_lo: ga.seed as u32,
            seed_hi: (ga.seed >> 32) as u32,
            tournament: 0,
            flags: stops,
            pc24: p24(ga.pc),
            pm24: p24(ga.pm()),
            stall: ga.stall.unwrap_or(0).min(u32::MAX as usize) as u32,
            max_generations: ga.generations as u32,
            target_cost: ga.target.map_or(0.0, f32_at_most),
            alpha: 0.0,
            blend_span: 0.0,
            sigma: 0.0,
            sigma_end: 0.0,
            sigma_ratio: 1.0,
            sigma_span: 1,
            _pad: 0,
            lo: pad(b.lo),
            hi: pad(b.hi),
            width: pad(b.width),
        };
        if ga.kind == GaKind::Paper {
            let mut flags = stops;
            if ga.crossover_source == CrossoverSource::PreReproduction {
                flags |= layout::GA_PAPER_PRE;
            }
            let pm_slots = (0..n)
                .map(|i| p24(paper::pm_at(ga.pm_schedule, ga.pm(), i, n)))
                .collect();
            return Ok(Spec {
                params: GaParams { flags, ..common },
                // Unread by the paper passes; the binding needs a buffer.
                tables: vec![0.0; 4],
                n,
                generations: ga.generations,
                rounds: 4 + index_bytes,
                time_s: ga.time_s,
                paper: Some(PaperSpec {
                    pm_slots,
                    n_pad: n.next_power_of_two(),
                }),
            });
        }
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
        let mut flags = stops;
        if ga.crossover == CrossoverKind::Sbx {
            flags |= layout::GA_SBX;
        }
        if ga.mutation == MutationKind::Polynomial {
            flags |= layout::GA_POLYNOMIAL;
        }
        if ga.bound_handling == BoundHandling::Reflect {
            flags |= layout::GA_REFLECT;
        }
        let params = GaParams {
            elite: ga.elite() as u32,
            tournament: ga.tournament as u32,
            flags,
            alpha: ga.alpha as f32,
            blend_span: (1.0 + 2.0 * ga.alpha) as f32,
            sigma: ga.sigma as f32,
            sigma_end: ga.sigma_end as f32,
            sigma_ratio: (ga.sigma_end / ga.sigma).powf(1.0 / span as f64) as f32,
            sigma_span: span.min(u32::MAX as usize) as u32,
            ..common
        };
        Ok(Spec {
            params,
            tables,
            n,
            generations: ga.generations,
            rounds: 4 + index_bytes,
            time_s: ga.time_s,
            paper: None,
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
