//! A GA for populations of thousands to millions: tournament selection, blend (BLX-alpha) or
//! simulated-binary crossover, Gaussian or polynomial mutation, elitism. Offspring are bred in
//! pairs; every gene is brought back into the box after each operator.
//!
//! Breeding must stay well below the cost of evaluating the population (100 closed-loop
//! samples per individual), so a generation is bred in blocks of 128 pairs whose random
//! fields, parents and genes stay in the L1 cache: one pass over the costs makes every
//! individual's order key, one pass over the keys picks the elite, then per block the random
//! words are expanded into 16-bit fields, the parents are drawn and gathered, and per gene
//! one branch-free loop per child crosses, mutates and repairs (vectorised with AVX-512 / AVX2
//! / NEON where present, bit-identical to the scalar path: no fused multiply-add, the same
//! IEEE operations in the same order) before the two children are interleaved into the next
//! generation. Nothing is allocated once the buffers have their size (one block buffer a
//! thread). The blocks are bred on every core, one rayon task a block: a block's random fields
//! depend on its pairs' indices alone, so a seed breeds the same generations on any number of
//! threads.
//!
//! The random words of a generation are eight SplitMix64 sequences, one key each from the
//! run's stream ([`Draws::split`]), word p of each belonging to pair p: so a block reads its
//! words wherever it lies, and the sequences a configuration does not read are never expanded.
//! Decisions and uniforms take 16 bits each (Pc, Pm and the blend point are resolved to
//! 1/65536). Gaussian steps come from a table of the normal quantile function (4097 points, 16
//! steps between neighbours: the normal distribution truncated at about +-3.7 sigma), a lookup
//! instead of a logarithm and a sine.

use std::sync::OnceLock;

use serde::{Deserialize, Serialize};

use super::bounds::{BoundHandling, Box32, repair};
use super::genes::{DIM, gene, gene_mut};
use rayon::prelude::*;

use super::rng::{Draws, SplitMix};
use super::strategy::{Context, Strategy};
use crate::eval::batch::Population;

/// Per-gene mutation probability when none is given.
pub const DEFAULT_PM: f64 = 0.1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum CrossoverKind {
    /// BLX-alpha: each child gene uniform on the parents' interval widened by alpha each side.
    #[default]
    Blend,
    /// Simulated binary crossover (Deb and Agrawal 1995) with distribution index eta-c.
    Sbx,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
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
    Gaussian {
        sigma: f32,
        sigma_end: f32,
    },
    Polynomial {
        eta: f32,
    },
}

#[derive(Debug, Clone)]
pub struct ModernGa {
    pub pc: f32,
    pub pm: f32,
    pub tournament: usize,
    pub elite: usize,
    pub crossover: Crossover,
    pub mutation: Mutation,
    pub(super) scratch: Scratch,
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
            scratch: Scratch::default(),
        }
    }
}

/// The largest elite kept in a sorted buffer during one scan of the keys; above it the keys
/// are partitioned.
const ELITE_BUFFER: usize = 128;

/// Offspring pairs bred together: their fields, parents and genes (about 12 KB) stay in L1.
const BLOCK: usize = 128;

/// SplitMix64 sequences per generation: word p of each belongs to pair p (see [`tap`]).
const WORDS: usize = 8;

/// Sequences 2..8, split into 16-bit fields; sequences 0 and 1 (the pairwise tournament's
/// draws) are read where they are made.
const FIELD_WORDS: usize = WORDS - 2;

/// Buffers reused across generations, so that breeding does not allocate.
#[derive(Debug, Clone, Default)]
pub struct Scratch {
    /// Every individual's key, cost order above index ([`order_key`]): tournaments and elites.
    keys: Vec<u64>,
    /// The elite's keys, best first.
    best: Vec<u64>,
    /// Keys being partitioned for a large elite.
    sel: Vec<u64>,
}

thread_local! {
    /// The block buffer of this thread, reused by every generation bred on it.
    static BUFFER: std::cell::RefCell<Option<Box<Block>>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f` on this thread's block buffer.
fn with_block<R>(f: impl FnOnce(&mut Block) -> R) -> R {
    BUFFER.with_borrow_mut(|b| f(b.get_or_insert_with(Block::new)))
}

/// What every pair of one generation is bred from.
struct Run<'a> {
    pop: &'a Population,
    costs: &'a [f32],
    keys: &'a [u64],
    seq: &'a [SplitMix; WORDS],
    ops: &'a [GeneOp; DIM],
    /// Offspring slots (the population less the elite).
    slots: usize,
}

/// One block of pairs: the 16-bit fields of their random words (field k of sequence 2 + w in
/// `fields[w][k]`), and their parents' genes.
#[derive(Debug, Clone)]
struct Block {
    fields: [[[u16; BLOCK]; 4]; FIELD_WORDS],
    a: [[f32; BLOCK]; DIM],
    b: [[f32; BLOCK]; DIM],
    /// One gene of both children.
    children: [[f32; BLOCK]; 2],
    /// Both parents of each pair, and the contenders of one pairwise tournament.
    parents: [[u32; BLOCK]; 2],
    contenders: [[u32; BLOCK]; 2],
}

impl Block {
    fn new() -> Box<Block> {
        Box::new(Block {
            fields: [[[0; BLOCK]; 4]; FIELD_WORDS],
            a: [[0.0; BLOCK]; DIM],
            b: [[0.0; BLOCK]; DIM],
            children: [[0.0; BLOCK]; 2],
            parents: [[0; BLOCK]; 2],
            contenders: [[0; BLOCK]; 2],
        })
    }
}

/// Points of the normal quantile table.
const QUANTILES: usize = 4096;

/// Phi^-1((i + 0.5) / (QUANTILES + 1)), i = 0..=QUANTILES: symmetric, finite at both ends.
fn quantile_table() -> &'static [f32; QUANTILES + 1] {
    static T: OnceLock<[f32; QUANTILES + 1]> = OnceLock::new();
    T.get_or_init(|| {
        let mut t = [0.0f32; QUANTILES + 1];
        for (i, v) in t.iter_mut().enumerate() {
            *v = normal_quantile((i as f64 + 0.5) / (QUANTILES + 1) as f64) as f32;
        }
        t
    })
}

/// The standard normal quantile function (P. J. Acklam's rational approximation, relative
/// error below 1.2e-9 on (0, 1)).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    const LOW: f64 = 0.02425;
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// A standard normal variate from 16 random bits: quantile `v >> 4`, then linear in the
/// low 4 bits towards the next one.
#[inline(always)]
fn normal16(table: &[f32; QUANTILES + 1], v: u32) -> f32 {
    let i = (v >> 4) as usize;
    let f = (v & 15) as f32 * (1.0 / 16.0);
    let (a, b) = (table[i], table[i + 1]);
    a + (b - a) * f
}

/// Uniform in [0, 1) from 16 bits.
#[inline(always)]
fn unit16(v: u32) -> f32 {
    v as f32 * (1.0 / 65536.0)
}

/// Where the 16-bit fields of one child's gene `j` live: (sequence, field) of its crossover
/// uniform, mutation decision and mutation step; field k is bits 16k..16k + 16. Sequence 2's
/// field 0 holds the pair's crossover decision; sequences 0 and 1 the two tournaments. SBX's
/// two children share one spread factor (they mirror about the parents' mean), drawn from the
/// first child's field.
const fn tap(child: usize, j: usize) -> [(usize, usize); 3] {
    if child == 0 {
        [(2, 1 + j), (4, j), (6, j)]
    } else {
        let (m, z) = [((4, 3), (6, 3)), ((5, 0), (7, 0)), ((5, 1), (7, 1))][j];
        [(3, j), m, z]
    }
}

/// `f32::total_cmp` order as an unsigned integer.
#[inline(always)]
fn order_key(c: f32) -> u32 {
    let b = c.to_bits();
    if b >> 31 == 1 { !b } else { b | 0x8000_0000 }
}

/// Every individual's key: its cost's total order above its index, so that integer order is
/// (cost, index) order and every key is distinct.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn fill_keys(costs: &[f32], keys: &mut Vec<u64>) {
    keys.clear();
    keys.extend(
        costs
            .iter()
            .enumerate()
            .map(|(i, &c)| ((order_key(c) as u64) << 32) | i as u64),
    );
}

/// The `e` smallest keys, ascending, into `best` (`sel`: room for a large elite).
fn select_elite(keys: &[u64], e: usize, best: &mut Vec<u64>, sel: &mut Vec<u64>) {
    best.clear();
    if e == 0 {
        return;
    }
    if e <= ELITE_BUFFER {
        // The first e keys sorted, then one scan: a key below the buffer's worst displaces
        // it. Keys are distinct, so the result is the e smallest whatever the scan order.
        best.extend_from_slice(&keys[..e]);
        best.sort_unstable();
        let mut worst = best[e - 1];
        for &k in &keys[e..] {
            if k < worst {
                best.pop();
                let at = best.partition_point(|&b| b < k);
                best.insert(at, k);
                worst = best[e - 1];
            }
        }
    } else {
        sel.clear();
        sel.extend_from_slice(keys);
        sel.select_nth_unstable(e - 1);
        sel.truncate(e);
        sel.sort_unstable();
        best.extend_from_slice(sel);
    }
}

/// Everything the child loop needs for one gene.
#[derive(Clone, Copy)]
struct GeneOp {
    lo: f32,
    hi: f32,
    how: BoundHandling,
    sbx: bool,
    polynomial: bool,
    /// BLX-alpha's alpha and 1 + 2 alpha.
    alpha: f32,
    blend_span: f32,
    /// 1 / (eta + 1) of SBX and of polynomial mutation.
    sbx_exp: f32,
    poly_exp: f32,
    /// Mutation step per unit draw: sigma(g) width (Gaussian) or the width (polynomial).
    scale: f32,
    pc16: u32,
    pm16: u32,
}

/// One child's gene `j` for the first `pairs` pairs of a block, from the parents' genes `a`,
/// `b` and the child's 16-bit fields (`decide`: the pair's crossover decision; `fx`, `fm`,
/// `fz`: its crossover uniform, mutation decision and mutation step). Each array is a
/// parameter of its own, so that the compiler knows every element readable and computes both
/// sides of every choice, vector lane by lane.
#[allow(clippy::too_many_arguments)] // the loop's arrays, kept apart for vectorisation
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn child_gene(
    op: &GeneOp,
    second: bool,
    a: &[f32; BLOCK],
    b: &[f32; BLOCK],
    decide: &[u16; BLOCK],
    fx: &[u16; BLOCK],
    fm: &[u16; BLOCK],
    fz: &[u16; BLOCK],
    table: &[f32; QUANTILES + 1],
    pairs: usize,
    out: &mut [f32; BLOCK],
) {
    // One loop per operator combination, with the combination fixed at compile time.
    let f = (op, second, a, b, decide, fx, fm, fz, table, pairs, out);
    match (op.how == BoundHandling::Reflect, op.sbx, op.polynomial) {
        (false, false, false) => child::<false, false, false>(f),
        (false, false, true) => child::<false, false, true>(f),
        (false, true, false) => child::<false, true, false>(f),
        (false, true, true) => child::<false, true, true>(f),
        (true, false, false) => child::<true, false, false>(f),
        (true, false, true) => child::<true, false, true>(f),
        (true, true, false) => child::<true, true, false>(f),
        (true, true, true) => child::<true, true, true>(f),
    }
}

/// The arguments of [`child_gene`].
type ChildArgs<'a> = (
    &'a GeneOp,
    bool,
    &'a [f32; BLOCK],
    &'a [f32; BLOCK],
    &'a [u16; BLOCK],
    &'a [u16; BLOCK],
    &'a [u16; BLOCK],
    &'a [u16; BLOCK],
    &'a [f32; QUANTILES + 1],
    usize,
    &'a mut [f32; BLOCK],
);

/// [`child_gene`] for one operator combination: cross with probability Pc (else copy the
/// child's own parent, `a` for the first child, `b` for the second), repair, mutate with
/// probability Pm, repair.
#[inline(always)]
fn child<const REFLECT: bool, const SBX: bool, const POLY: bool>(
    (op, second, a, b, decide, fx, fm, fz, table, pairs, out): ChildArgs,
) {
    let how = if REFLECT {
        BoundHandling::Reflect
    } else {
        BoundHandling::Clamp
    };
    let (lo, hi, scale, pc16, pm16) = (op.lo, op.hi, op.scale, op.pc16, op.pm16);
    let (alpha, span, sbx_exp, poly_exp) = (op.alpha, op.blend_span, op.sbx_exp, op.poly_exp);
    for p in 0..pairs.min(BLOCK) {
        let (x, y) = (a[p], b[p]);
        let base = if second { y } else { x };
        let crossed = if SBX {
            let u = unit16(fx[p] as u32);
            let beta = if u <= 0.5 {
                (2.0 * u).powf(sbx_exp)
            } else {
                (1.0 / (2.0 * (1.0 - u))).powf(sbx_exp)
            };
            let (p, q) = if second {
                (1.0 - beta, 1.0 + beta)
            } else {
                (1.0 + beta, 1.0 - beta)
            };
            0.5 * (p * x + q * y)
        } else {
            x + (unit16(fx[p] as u32) * span - alpha) * (y - x)
        };
        let c = if (decide[p] as u32) < pc16 {
            repair(lo, hi, crossed, how)
        } else {
            base
        };
        let v = fz[p] as u32;
        let step = if POLY {
            let u = unit16(v);
            if u < 0.5 {
                (2.0 * u).powf(poly_exp) - 1.0
            } else {
                1.0 - (2.0 * (1.0 - u)).powf(poly_exp)
            }
        } else {
            normal16(table, v)
        };
        let mutated = repair(lo, hi, c + step * scale, how);
        out[p] = if (fm[p] as u32) < pm16 { mutated } else { c };
    }
}

/// Expands sequence `s`'s words `first..first + len` into their four 16-bit fields.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn expand(s: SplitMix, first: u64, len: usize, fields: &mut [[u16; BLOCK]; 4]) {
    let [f0, f1, f2, f3] = fields;
    let mut words = s.at(first);
    for p in 0..len.min(BLOCK) {
        let w = words.next_word();
        f0[p] = w as u16;
        f1[p] = (w >> 16) as u16;
        f2[p] = (w >> 32) as u16;
        f3[p] = (w >> 48) as u16;
    }
}

/// The two contenders of pairwise tournaments `first..first + BLOCK`: indices in 0..n from
/// the high and the low 32 bits of sequence `s`'s words.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
fn contenders(s: SplitMix, first: u64, n: u64, i: &mut [u32; BLOCK], j: &mut [u32; BLOCK]) {
    let mut words = s.at(first);
    for (i, j) in i.iter_mut().zip(j.iter_mut()) {
        let w = words.next_word();
        *i = (((w >> 32) * n) >> 32) as u32;
        *j = (((w & 0xffff_ffff) * n) >> 32) as u32;
    }
}

impl ModernGa {
    /// Draws both parents of pairs `first..first + len` and gathers their genes into the
    /// block: pairwise tournaments from sequences 0 and 1 (the better of two is the smaller
    /// key, ties to the lower index, with no branch to mispredict), larger ones from the
    /// run's stream, pair by pair (`rng`: given exactly when the tournament is larger).
    fn parents(
        &self,
        run: &Run,
        first: usize,
        len: usize,
        blk: &mut Block,
        rng: Option<&mut Draws>,
    ) {
        let Run {
            pop,
            costs,
            keys,
            seq,
            ..
        } = *run;
        let n = costs.len();
        let len = len.min(BLOCK);
        let [p0, p1] = &mut blk.parents;
        if self.tournament == 2 {
            let keys = &keys[..n];
            for (s, parent) in seq[..2].iter().zip([p0, p1]) {
                let [i, j] = &mut blk.contenders;
                contenders(*s, first as u64, n as u64, i, j);
                for p in 0..len {
                    parent[p] = keys[i[p] as usize].min(keys[j[p] as usize]) as u32;
                }
            }
        } else {
            let rng = rng.expect("a tournament of more than two draws from the run's stream");
            let k = self.tournament;
            let mut one = || {
                let mut best = rng.index(n);
                for _ in 1..k {
                    let c = rng.index(n);
                    if costs[c] < costs[best] {
                        best = c;
                    }
                }
                best as u32
            };
            for p in 0..len {
                (p0[p], p1[p]) = (one(), one());
            }
        }
        // Slices of one length: one bounds check per parent covers all three genes.
        let genes = [&pop.kp[..n], &pop.kd[..n], &pop.ki[..n]];
        let [p0, p1] = &blk.parents;
        for p in 0..len {
            let (x, y) = (p0[p] as usize, p1[p] as usize);
            for (j, g) in genes.iter().enumerate() {
                blk.a[j][p] = g[x];
                blk.b[j][p] = g[y];
            }
        }
    }

    /// Breeds pairs `first..end` into `out` (every gene's offspring slots from pair `first`'s
    /// on), block by block.
    fn breed_pairs(
        &self,
        run: &Run,
        first: usize,
        end: usize,
        blk: &mut Block,
        out: [&mut [f32]; DIM],
        mut rng: Option<&mut Draws>,
    ) {
        let sbx = matches!(self.crossover, Crossover::Sbx { .. });
        let table = quantile_table();
        for at in (first..end).step_by(BLOCK) {
            let len = BLOCK.min(end - at);
            for (w, &word) in run.seq.iter().enumerate().take(WORDS).skip(2) {
                // SBX reads no field of sequence 3 (see `tap`).
                if !(sbx && w == 3) {
                    expand(word, at as u64, len, &mut blk.fields[w - 2]);
                }
            }
            self.parents(run, at, len, blk, rng.as_deref_mut());
            let children = (2 * len).min(run.slots - 2 * at);
            for (j, op) in run.ops.iter().enumerate() {
                let field = |(w, k): (usize, usize)| &blk.fields[w - 2][k];
                let [c0, c1] = &mut blk.children;
                for (child, o) in [(0, c0), (1, c1)] {
                    let [x, m, z] = tap(child, j);
                    // SBX's children share one spread factor (see `tap`).
                    let x = if sbx { tap(0, j)[0] } else { x };
                    child_gene(
                        op,
                        child == 1,
                        &blk.a[j],
                        &blk.b[j],
                        field((2, 0)),
                        field(x),
                        field(m),
                        field(z),
                        table,
                        len,
                        o,
                    );
                }
                let o = &mut out[j][2 * (at - first)..][..children];
                let mut slots = o.chunks_exact_mut(2);
                for (o, (&x, &y)) in (&mut slots).zip(blk.children[0].iter().zip(&blk.children[1]))
                {
                    o[0] = x;
                    o[1] = y;
                }
                // An odd number of offspring slots: the last pair's first child fills the last.
                if let [o] = slots.into_remainder() {
                    *o = blk.children[0][len - 1];
                }
            }
        }
    }

    /// The Gaussian step's standard deviation at generation `g` of `max` (a fraction of the
    /// box width), falling geometrically from sigma to sigma-end; 1 for polynomial mutation.
    fn sigma(&self, g: usize, max: usize) -> f32 {
        match self.mutation {
            Mutation::Gaussian { sigma, sigma_end } => {
                let span = max.saturating_sub(2).max(1) as f64;
                let f = (g as f64 / span).min(1.0);
                (sigma as f64 * (sigma_end as f64 / sigma as f64).powf(f)) as f32
            }
            Mutation::Polynomial { .. } => 1.0,
        }
    }

    fn gene_op(&self, b: &Box32, j: usize, how: BoundHandling, sigma: f32) -> GeneOp {
        let (alpha, eta_c) = match self.crossover {
            Crossover::Blend { alpha } => (alpha, 0.0),
            Crossover::Sbx { eta } => (0.0, eta),
        };
        let eta_m = match self.mutation {
            Mutation::Polynomial { eta } => eta,
            Mutation::Gaussian { .. } => 0.0,
        };
        GeneOp {
            lo: b.lo[j],
            hi: b.hi[j],
            how,
            sbx: matches!(self.crossover, Crossover::Sbx { .. }),
            polynomial: matches!(self.mutation, Mutation::Polynomial { .. }),
            alpha,
            blend_span: 1.0 + 2.0 * alpha,
            sbx_exp: 1.0 / (eta_c + 1.0),
            poly_exp: 1.0 / (eta_m + 1.0),
            scale: sigma * b.width[j],
            pc16: (self.pc as f64 * 65536.0).round() as u32,
            pm16: (self.pm as f64 * 65536.0).round() as u32,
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
        let e = self.elite.min(n - 1);
        let mut s = std::mem::take(&mut self.scratch);
        fill_keys(costs, &mut s.keys);
        select_elite(&s.keys, e, &mut s.best, &mut s.sel);
        for j in 0..DIM {
            let (src, dst) = (gene(pop, j), gene_mut(next, j));
            for (d, &k) in dst[..e].iter_mut().zip(&s.best) {
                *d = src[k as u32 as usize];
            }
        }

        // The sequences' keys in their fixed order, whether or not a sequence is read.
        let seq: [SplitMix; WORDS] = std::array::from_fn(|_| rng.split());
        let sigma = self.sigma(ctx.generation, ctx.max_generations);
        let ops: [GeneOp; DIM] =
            std::array::from_fn(|j| self.gene_op(ctx.bounds, j, ctx.bound_handling, sigma));
        let slots = n - e;
        let pairs = slots.div_ceil(2);
        let blocks = pairs.div_ceil(BLOCK);
        let run = Run {
            pop,
            costs,
            keys: &s.keys,
            seq: &seq,
            ops: &ops,
            slots,
        };
        let [kp, kd, ki] = [&mut next.kp[e..], &mut next.kd[e..], &mut next.ki[e..]];
        if self.tournament != 2 || blocks < 2 {
            // Larger tournaments draw from the run's stream, pair by pair, so in order.
            with_block(|blk| self.breed_pairs(&run, 0, pairs, blk, [kp, kd, ki], Some(rng)));
        } else {
            // Every pair's draws are words of its own index (see `tap`), so the generation is
            // the same however its blocks are shared out: one task a block, so that a thread
            // that wakes late still takes its part.
            let span = 2 * BLOCK;
            kp.par_chunks_mut(span)
                .zip(kd.par_chunks_mut(span))
                .zip(ki.par_chunks_mut(span))
                .enumerate()
                .for_each(|(b, ((kp, kd), ki))| {
                    let first = b * BLOCK;
                    let end = (first + BLOCK).min(pairs);
                    with_block(|blk| self.breed_pairs(&run, first, end, blk, [kp, kd, ki], None));
                });
        }
        self.scratch = s;
    }
}
