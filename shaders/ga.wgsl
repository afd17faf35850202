// The modern GA on the device: the passes that turn one evaluated population into the next
// without the host (src/ga/device/mod.rs says what they compute; src/ga/device/twin.rs is their
// CPU twin, function for function).
//
// Random numbers are Philox-4x32-10 (Salmon, Moraes, Dror and Shaw 2011, "Parallel random
// numbers: as easy as 1, 2, 3"), a counter-based generator: block b of individual i at breeding
// generation g is philox((i, g, b, 0), seed), so no random state lives anywhere. WGSL has no
// 32 x 32 -> 64-bit multiply; `mul_wide` builds it from 16-bit halves.
//
// No pass has a division, a square root or a transcendental (tables, computed on the host in
// f64, replace the normal quantile and the SBX and polynomial powers), and every product that
// meets an addition is exact (`keep12`, `keep20`), so whether a compiler contracts the two into
// an fma changes no bit (SPIR-V lets drivers contract, and on lavapipe explicit fmas did not
// reproduce the CPU's correctly rounded ones bit for bit). Reductions run in a fixed tree order and
// every comparison of individuals is by (cost order, index), so the result is a function of the
// costs alone.

// Keep in sync with `layout::GaParams` (src/sim/layout.rs); tests/suite/shader_layout.rs checks
// the layouts with naga.
struct GaParams {
    n: u32,
    stride: u32,
    elite: u32,
    index_bytes: u32,
    seed_lo: u32,
    seed_hi: u32,
    tournament: u32,
    flags: u32,
    pc24: u32,
    pm24: u32,
    stall: u32,
    max_generations: u32,
    target_cost: f32,
    alpha: f32,
    blend_span: f32,
    sigma: f32,
    sigma_end: f32,
    sigma_ratio: f32,
    sigma_span: u32,
    _pad: u32,
    lo: vec4<f32>,
    hi: vec4<f32>,
    width: vec4<f32>,
}

// Keep in sync with `layout::GaState`.
struct GaState {
    generation: u32,
    stopped: u32,
    since_best: u32,
    best_set: u32,
    best_cost: f32,
    best_kp: f32,
    best_kd: f32,
    best_ki: f32,
    sigma: f32,
    need: u32,
    prefix_hi: u32,
    prefix_lo: u32,
    digit_round: u32,
    _pad: array<u32, 3>,
}

// Keep in sync with `layout::GaRecord`.
struct GaRecord {
    best: f32,
    sum: f32,
    finite: u32,
    best_so_far: f32,
}

// Keep in sync with `layout::GaPartial`.
struct GaPartial {
    sum: f32,
    finite: u32,
    key_hi: u32,
    key_lo: u32,
}

// The codes of src/sim/layout.rs, under the same names.
const GA_SBX: u32 = 1u;
const GA_POLYNOMIAL: u32 = 2u;
const GA_REFLECT: u32 = 4u;
const GA_TARGET: u32 = 8u;
const GA_STALL: u32 = 16u;
const GA_STOP_GENERATIONS: u32 = 1u;
const GA_STOP_TARGET: u32 = 2u;
const GA_STOP_STALL: u32 = 3u;

// Points of each table: TABLE_POINTS + 1 values at (i + 0.5) / (TABLE_POINTS + 1).
// Keep in sync with `device::TABLE_POINTS`.
const TABLE_POINTS: u32 = 4096u;
// The tables' offsets in `tables`: the normal quantile, SBX's spread factor, polynomial
// mutation's mstep.
const T_NORMAL: u32 = 0u;
const T_SBX: u32 = 4097u;
const T_POLY: u32 = 8194u;
// The first Philox block of the tournaments' contenders (blocks 0..2 hold the operators' words).
const CONTENDER_WORD: u32 = 12u;
const STATS_WG: u32 = 256u;

@group(0) @binding(0) var<storage, read> costs: array<f32>;
// Structure of arrays: kp at [0, stride), kd at [stride, 2 stride), ki at [2 stride, 3 stride).
@group(0) @binding(1) var<storage, read> cur: array<f32>;
@group(0) @binding(2) var<storage, read_write> next: array<f32>;
@group(0) @binding(3) var<storage, read_write> state: GaState;
@group(0) @binding(4) var<storage, read_write> hist: array<atomic<u32>, 256>;
@group(0) @binding(5) var<storage, read_write> history: array<GaRecord>;
@group(0) @binding(6) var<storage, read> tables: array<f32>;
@group(0) @binding(7) var<uniform> params: GaParams;
@group(0) @binding(8) var<storage, read_write> partials: array<GaPartial>;

// --- Philox-4x32-10 ---

// The 64-bit product of two u32 as (high, low) words, from 16-bit halves.
fn mul_wide(a: u32, b: u32) -> vec2<u32> {
    let a0 = a & 0xffffu;
    let a1 = a >> 16u;
    let b0 = b & 0xffffu;
    let b1 = b >> 16u;
    let p00 = a0 * b0;
    let p01 = a0 * b1;
    let p10 = a1 * b0;
    let p11 = a1 * b1;
    // The middle column: at most 3 (2^16 - 1) < 2^18 after the shifts.
    let mid = (p00 >> 16u) + (p01 & 0xffffu) + (p10 & 0xffffu);
    let hi = p11 + (p01 >> 16u) + (p10 >> 16u) + (mid >> 16u);
    let lo = (mid << 16u) | (p00 & 0xffffu);
    return vec2<u32>(hi, lo);
}

fn philox(ctr: vec4<u32>, key: vec2<u32>) -> vec4<u32> {
    var c = ctr;
    var k = key;
    for (var r = 0u; r < 10u; r++) {
        let p0 = mul_wide(0xD2511F53u, c.x);
        let p1 = mul_wide(0xCD9E8D57u, c.z);
        c = vec4<u32>(p1.x ^ c.y ^ k.x, p1.y, p0.x ^ c.w ^ k.y, p0.y);
        k = k + vec2<u32>(0x9E3779B9u, 0xBB67AE85u);
    }
    return c;
}

fn block(i: u32, g: u32, b: u32, stream: u32) -> vec4<u32> {
    return philox(vec4<u32>(i, g, b, stream), vec2<u32>(params.seed_lo, params.seed_hi));
}

// --- draws ---

// Uniform in [0, 1) from the top 24 bits (exact in f32).
fn unit24(w: u32) -> f32 {
    return f32(w >> 8u) * (1.0 / 16777216.0);
}

// True with probability p24 / 2^24.
fn chance(w: u32, p24: u32) -> bool {
    return (w >> 8u) < p24;
}

// An index in 0..n: the high word of w n.
fn index_below(w: u32, n: u32) -> u32 {
    return mul_wide(w, n).x;
}

// v with its low significand bits cleared: 12 (or 20) significant bits are left, so that the
// product of two such numbers (or of one and a 4-bit fraction) is exact in f32, and adding it
// rounds once whether or not the compiler contracts the multiply and the add into an fma.
fn keep12(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) & 0xfffff000u);
}

fn keep20(v: f32) -> f32 {
    return bitcast<f32>(bitcast<u32>(v) & 0xfffffff0u);
}

// Table `t` at the top 16 bits of w: point v >> 4, then linear in the low 4 bits.
fn table16(t: u32, w: u32) -> f32 {
    let v = w >> 16u;
    let i = t + (v >> 4u);
    let a = tables[i];
    let b = tables[i + 1u];
    let f = f32(v & 15u) * 0.0625;
    return a + keep20(b - a) * f;
}

// --- order ---

// f32 total order as an unsigned integer (NaN above +inf).
fn order_key(c: f32) -> u32 {
    let b = bitcast<u32>(c);
    return select(b | 0x80000000u, ~b, (b >> 31u) == 1u);
}

// (a_hi, a_lo) < (b_hi, b_lo)
fn key_less(a_hi: u32, a_lo: u32, b_hi: u32, b_lo: u32) -> bool {
    return a_hi < b_hi || (a_hi == b_hi && a_lo < b_lo);
}

// Digit `r` (8 bits, most significant first) of individual i's key: 4 of the cost order, then
// `index_bytes` of the index.
fn digit(hi: u32, lo: u32, r: u32) -> u32 {
    if (r < 4u) {
        return (hi >> (24u - 8u * r)) & 255u;
    }
    return (lo >> (8u * (params.index_bytes - 1u - (r - 4u)))) & 255u;
}

// True when the digits before round r equal those of the prefix.
fn prefix_matches(hi: u32, lo: u32, r: u32) -> bool {
    if (r == 0u) {
        return true;
    }
    if (r <= 4u) {
        let shift = 32u - 8u * r;
        return (hi >> shift) == (state.prefix_hi >> shift);
    }
    if (hi != state.prefix_hi) {
        return false;
    }
    let shift = 8u * (params.index_bytes - (r - 4u));
    // shift < 32: r > 4 leaves fewer than index_bytes digits.
    return (lo >> shift) == (state.prefix_lo >> shift);
}

fn is_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7fffffffu) < 0x7f800000u;
}

fn inf() -> f32 {
    return bitcast<f32>(0x7f800000u);
}

fn rmax(a: f32, b: f32) -> f32 {
    return select(b, a, a > b);
}

fn rmin(a: f32, b: f32) -> f32 {
    return select(b, a, a < b);
}

// `bounds::repair`: mirror at the face crossed (with GA_REFLECT), then clamp.
fn repair(lo: f32, hi: f32, x: f32) -> f32 {
    var v = x;
    if ((params.flags & GA_REFLECT) != 0u) {
        let below = lo + (lo - v);
        let above = hi - (v - hi);
        v = select(v, below, v < lo);
        v = select(v, above, v > hi);
    }
    return rmin(rmax(v, lo), hi);
}

fn gene(j: u32, i: u32) -> f32 {
    return cur[j * params.stride + i];
}

// --- passes ---

// The first population: uniform in the box (stream 1 of individual i).
@compute @workgroup_size(64)
fn init(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    let w = block(i, 0u, 0u, 1u);
    for (var j = 0u; j < 3u; j++) {
        // lo + width u with u's 24 bits in two exact products of 12.
        let u = w[j] >> 8u;
        let hi_part = f32(u >> 12u) * (1.0 / 4096.0);
        let lo_part = f32(u & 0xfffu) * (1.0 / 16777216.0);
        let width = keep12(params.width[j]);
        let x = (params.lo[j] + width * hi_part) + width * lo_part;
        next[j * params.stride + i] = repair(params.lo[j], params.hi[j], x);
    }
}

var<workgroup> wsum: array<f32, STATS_WG>;
var<workgroup> wcount: array<u32, STATS_WG>;
var<workgroup> whi: array<u32, STATS_WG>;
var<workgroup> wlo: array<u32, STATS_WG>;

// Slot t takes slot t + s: a fixed tree, the same in the twin.
fn combine(t: u32, s: u32) {
    wsum[t] = wsum[t] + wsum[t + s];
    wcount[t] = wcount[t] + wcount[t + s];
    if (key_less(whi[t + s], wlo[t + s], whi[t], wlo[t])) {
        whi[t] = whi[t + s];
        wlo[t] = wlo[t + s];
    }
}

fn tree(t: u32) {
    for (var s = STATS_WG / 2u; s > 0u; s = s / 2u) {
        workgroupBarrier();
        if (t < s) {
            combine(t, s);
        }
    }
    workgroupBarrier();
}

// Per workgroup of 256 individuals: the sum and count of the finite costs and the smallest key.
@compute @workgroup_size(256)
fn stats_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let i = gid.x;
    var sum = 0.0;
    var count = 0u;
    var hi = 0xffffffffu;
    var lo = 0xffffffffu;
    if (i < params.n) {
        let c = costs[i];
        if (is_finite(c)) {
            sum = c;
            count = 1u;
        }
        hi = order_key(c);
        lo = i;
    }
    wsum[t] = sum;
    wcount[t] = count;
    whi[t] = hi;
    wlo[t] = lo;
    tree(t);
    // After a stop the record is not read; the partials may be rewritten.
    if (t == 0u) {
        partials[wg.x] = GaPartial(wsum[0], wcount[0], whi[0], wlo[0]);
    }
}

// One workgroup: the partials in a fixed order, then the generation's record, the best so far,
// the stopping rules and the next breeding's sigma and selection state.
@compute @workgroup_size(256)
fn stats_final(@builtin(local_invocation_index) t: u32) {
    // No early return: the barriers below need uniform control flow.
    let groups = (params.n + STATS_WG - 1u) / STATS_WG;
    var sum = 0.0;
    var count = 0u;
    var hi = 0xffffffffu;
    var lo = 0xffffffffu;
    for (var w = t; w < groups; w += STATS_WG) {
        let p = partials[w];
        sum = sum + p.sum;
        count = count + p.finite;
        if (key_less(p.key_hi, p.key_lo, hi, lo)) {
            hi = p.key_hi;
            lo = p.key_lo;
        }
    }
    wsum[t] = sum;
    wcount[t] = count;
    whi[t] = hi;
    wlo[t] = lo;
    tree(t);
    if (t != 0u || state.stopped != 0u) {
        return;
    }
    // The lowest cost below +inf, else +inf at individual 0 (as the host engine).
    let finite_best = whi[0] < order_key(inf());
    let gen_best = select(inf(), costs[wlo[0]], finite_best);
    let bi = select(0u, wlo[0], finite_best);
    let g = state.generation + 1u;
    if (gen_best < state.best_cost || state.best_set == 0u) {
        if (gen_best < state.best_cost) {
            state.since_best = 0u;
        }
        state.best_cost = gen_best;
        state.best_kp = gene(0u, bi);
        state.best_kd = gene(1u, bi);
        state.best_ki = gene(2u, bi);
        state.best_set = 1u;
    } else {
        state.since_best = state.since_best + 1u;
    }
    history[g - 1u] = GaRecord(gen_best, wsum[0], wcount[0], state.best_cost);
    state.generation = g;
    if ((params.flags & GA_TARGET) != 0u && state.best_cost <= params.target_cost) {
        state.stopped = GA_STOP_TARGET;
    } else if (g >= params.max_generations) {
        state.stopped = GA_STOP_GENERATIONS;
    } else if ((params.flags & GA_STALL) != 0u && state.since_best >= params.stall) {
        state.stopped = GA_STOP_STALL;
    }
    // Breeding generation g - 1 (0-based) comes next: sigma falls geometrically over
    // `sigma_span` of them, by one multiplication a generation.
    let bg = g - 1u;
    if (bg == 0u) {
        state.sigma = params.sigma;
    } else if (bg >= params.sigma_span) {
        state.sigma = params.sigma_end;
    } else {
        state.sigma = state.sigma * params.sigma_ratio;
    }
    state.need = params.elite;
    state.prefix_hi = 0u;
    state.prefix_lo = 0u;
    state.digit_round = 0u;
}

var<workgroup> local_hist: array<atomic<u32>, 256>;

// One radix round of the elite threshold (the `elite`-th smallest key): counts the keys whose
// digits so far match the prefix, by their digit of this round.
@compute @workgroup_size(256)
fn select_count(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    atomicStore(&local_hist[t], 0u);
    workgroupBarrier();
    let i = gid.x;
    let r = state.digit_round;
    if (i < params.n && state.stopped == 0u) {
        let hi = order_key(costs[i]);
        if (prefix_matches(hi, i, r)) {
            atomicAdd(&local_hist[digit(hi, i, r)], 1u);
        }
    }
    workgroupBarrier();
    let h = atomicLoad(&local_hist[t]);
    if (h != 0u) {
        atomicAdd(&hist[t], h);
    }
}

// One invocation: the digit where the rank sought falls, appended to the prefix; clears the
// counts for the next round.
@compute @workgroup_size(1)
fn select_pick() {
    if (state.stopped != 0u) {
        return;
    }
    let r = state.digit_round;
    var need = state.need;
    var cum = 0u;
    var found = false;
    var d = 0u;
    for (var b = 0u; b < 256u; b++) {
        let h = atomicLoad(&hist[b]);
        if (!found && cum + h >= need) {
            found = true;
            d = b;
            need = need - cum;
        }
        cum = cum + h;
        atomicStore(&hist[b], 0u);
    }
    state.need = need;
    if (r < 4u) {
        state.prefix_hi = state.prefix_hi | (d << (24u - 8u * r));
    } else {
        state.prefix_lo = state.prefix_lo | (d << (8u * (params.index_bytes - 1u - (r - 4u))));
    }
    state.digit_round = r + 1u;
}

// The winner of one tournament: the smallest (cost order, index) of `k` contenders from words
// `first..first + k` of individual i's blocks.
fn tournament(i: u32, g: u32, first: u32) -> u32 {
    let k = params.tournament;
    var best_hi = 0xffffffffu;
    var best_lo = 0xffffffffu;
    var b = first / 4u;
    var w = block(i, g, b, 0u);
    for (var c = 0u; c < k; c++) {
        let word = first + c;
        if (word / 4u != b) {
            b = word / 4u;
            w = block(i, g, b, 0u);
        }
        let idx = index_below(w[word % 4u], params.n);
        let hi = order_key(costs[idx]);
        if (key_less(hi, idx, best_hi, best_lo)) {
            best_hi = hi;
            best_lo = idx;
        }
    }
    return best_lo;
}

// The next population: the elite (keys up to the threshold) stay in place, every other slot
// gets a child of two tournament winners, crossed with probability Pc, each gene mutated with
// probability Pm and repaired after each operator. After a stop it copies the population.
@compute @workgroup_size(64)
fn breed(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n) {
        return;
    }
    let s = params.stride;
    let hi = order_key(costs[i]);
    let elite = params.elite > 0u && !key_less(state.prefix_hi, state.prefix_lo, hi, i);
    if (state.stopped != 0u || elite) {
        next[i] = cur[i];
        next[s + i] = cur[s + i];
        next[2u * s + i] = cur[2u * s + i];
        return;
    }
    let g = state.generation - 1u;
    let k = params.tournament;
    let a = tournament(i, g, CONTENDER_WORD);
    let b = tournament(i, g, CONTENDER_WORD + k);
    let w0 = block(i, g, 0u, 0u);
    let w1 = block(i, g, 1u, 0u);
    let w2 = block(i, g, 2u, 0u);
    let crossing = chance(w0.x, params.pc24);
    let sbx = (params.flags & GA_SBX) != 0u;
    let poly = (params.flags & GA_POLYNOMIAL) != 0u;
    // SBX: the first child or its mirror about the parents' mean.
    let mirror = (w1.w >> 31u) == 1u;
    let sigma = state.sigma;
    for (var j = 0u; j < 3u; j++) {
        let lo = params.lo[j];
        let hi_j = params.hi[j];
        let x = gene(j, a);
        let y = gene(j, b);
        var crossed: f32;
        if (sbx) {
            // 0.5 ((1 + beta) x + (1 - beta) y) = m + 0.5 beta (x - y), or its mirror m - ...
            let beta = keep12(table16(T_SBX, w0[j + 1u]));
            let half = keep12(0.5 * (x - y));
            let m = 0.5 * (x + y);
            crossed = select(m + beta * half, m - beta * half, mirror);
        } else {
            // x + t (y - x), t uniform on [-alpha, 1 + alpha).
            let t = keep12(keep12(unit24(w0[j + 1u]) * params.blend_span) - params.alpha);
            crossed = x + t * keep12(y - x);
        }
        let c = select(x, repair(lo, hi_j, crossed), crossing);
        var mstep: f32;
        var scale: f32;
        if (poly) {
            mstep = table16(T_POLY, w2[j]);
            scale = params.width[j];
        } else {
            mstep = table16(T_NORMAL, w2[j]);
            scale = sigma * params.width[j];
        }
        let mutated = repair(lo, hi_j, c + keep12(mstep) * keep12(scale));
        next[j * s + i] = select(c, mutated, chance(w1[j], params.pm24));
    }
}

// --- the paper's GA (docs/model.md section 5) ---
//
// One generation after `stats_partial` and `stats_final`: the population sorted best first by
// key (bitonic: `paper_keys`, then `paper_sort_local` and `paper_sort`), the f32 fitness 1 / (J + 1e-10) summed in a fixed tree
// (`paper_sum_partial`, `paper_sum_final`), each rank's floor(share) copies and remainder
// (`paper_copies`), the leftover slots to the largest remainders, ties to the better rank (radix
// selection of the threshold: `paper_left`, then `paper_select_count` and `select_pick` per
// digit), the slots' end positions by a prefix sum in rank order (`paper_scan`,
// `paper_scan_groups`), and per pair of slots the parents found by binary search over those ends,
// arithmetic crossover, uniform mutation and the best into the last slot (`paper_breed`).

// Keep in sync with `layout::GA_PAPER_PRE`: cross the population from before reproduction.
const GA_PAPER_PRE: u32 = 32u;
// Philox stream of the paper GA's breeding draws (0: the modern GA's, 1: the first population).
const PAPER_STREAM: u32 = 2u;

// The paper GA's running values, written by its passes.
struct PaperState {
    // The fitness sum, and sum / n (one share's worth of fitness).
    sum: f32,
    unit: f32,
    // Slots left after the floors (they go to the largest remainders).
    left: u32,
    // Copies assigned by the floors, accumulated by `paper_copies`.
    total: atomic<u32>,
}

// One bitonic step: the length k of the runs being merged and the compare distance j (for
// `paper_sort_local`, the first distance; k == 0: sort the blocks from scratch).
struct SortStep {
    k: u32,
    j: u32,
    // Pairs compared (the padded length / 2).
    half: u32,
    _pad: u32,
}

// Per workgroup of 256 ranks: its fitness partial sum, then its ranks' slot offset.
struct PaperGroup {
    sum: f32,
    offset: u32,
}

// (cost order, index) by rank, best first, over the population padded to a power of two
// (the padding's keys sort last).
@group(1) @binding(0) var<storage, read_write> order: array<vec2<u32>>;
// Per rank: floor(share) (then the end of its slots within its workgroup) and the remainder.
@group(1) @binding(1) var<storage, read_write> counts: array<u32>;
@group(1) @binding(2) var<storage, read_write> rems: array<f32>;
// Per slot: its mutation probability in units of 2^-24 (the constant or the graded schedule).
@group(1) @binding(3) var<storage, read> pm_slots: array<u32>;
@group(1) @binding(4) var<storage, read_write> pgroups: array<PaperGroup>;
@group(1) @binding(5) var<storage, read_write> pstate: PaperState;
@group(1) @binding(6) var<uniform> step: SortStep;

// The sort keys of this generation: (cost order, index) per individual, padding last.
@compute @workgroup_size(256)
fn paper_keys(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x;
    if (t >= 2u * step.half || state.stopped != 0u) {
        return;
    }
    var hi = 0xffffffffu;
    if (t < params.n) {
        hi = order_key(costs[t]);
    }
    order[t] = vec2<u32>(hi, t);
}

// The compare-exchange of positions a < b of a bitonic step merging runs of length k: the
// smaller key first where the run of a is ascending ((a & k) == 0), last where descending.
fn exchange(x: vec2<u32>, y: vec2<u32>, a: u32, k: u32) -> bool {
    let up = (a & k) == 0u;
    return key_less(y.x, y.y, x.x, x.y) == up;
}

// One global compare-exchange step (k, j) of a bitonic sort (Batcher 1968): pair t.
@compute @workgroup_size(256)
fn paper_sort(@builtin(global_invocation_id) gid: vec3<u32>) {
    let t = gid.x;
    if (t >= step.half || state.stopped != 0u) {
        return;
    }
    let j = step.j;
    let a = 2u * j * (t / j) + (t % j);
    let b = a + j;
    let x = order[a];
    let y = order[b];
    if (exchange(x, y, a, step.k)) {
        order[a] = y;
        order[b] = x;
    }
}

// Elements a workgroup sorts in its memory: 2 per invocation.
const SORT_BLOCK: u32 = 512u;
var<workgroup> wkeys: array<vec2<u32>, SORT_BLOCK>;

// The steps of a bitonic sort that stay within blocks of SORT_BLOCK, in workgroup memory:
// with step.k == 0 every step of k = 2 .. min(n_pad, SORT_BLOCK) (the blocks sorted), else
// the steps j = step.j, step.j / 2, ..., 1 of the merge of length step.k.
@compute @workgroup_size(256)
fn paper_sort_local(@builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let len = min(2u * step.half, SORT_BLOCK);
    let base = wg.x * len;
    let live = state.stopped == 0u;
    if (live && t < len) {
        wkeys[t] = order[base + t];
    }
    if (live && t + 256u < len) {
        wkeys[t + 256u] = order[base + t + 256u];
    }
    var k = step.k;
    var j = step.j;
    var last_k = step.k;
    if (step.k == 0u) {
        k = 2u;
        j = 1u;
        last_k = len;
    }
    loop {
        workgroupBarrier();
        if (t < len / 2u) {
            let a = 2u * j * (t / j) + (t % j);
            let b = a + j;
            let x = wkeys[a];
            let y = wkeys[b];
            if (exchange(x, y, base + a, k)) {
                wkeys[a] = y;
                wkeys[b] = x;
            }
        }
        if (j > 1u) {
            j = j / 2u;
        } else if (k < last_k) {
            k = 2u * k;
            j = k / 2u;
        } else {
            break;
        }
    }
    workgroupBarrier();
    if (live && t < len) {
        order[base + t] = wkeys[t];
    }
    if (live && t + 256u < len) {
        order[base + t + 256u] = wkeys[t + 256u];
    }
}

// f = 1 / (J + 1e-10), and 0 where that is not a positive finite number.
fn fitness(c: f32) -> f32 {
    let f = 1.0 / (c + 1e-10);
    return select(0.0, f, is_finite(f) && f > 0.0);
}

// Slot t takes slot t + s: the sum-only form of `tree`.
fn sum_tree(t: u32) {
    for (var s = STATS_WG / 2u; s > 0u; s = s / 2u) {
        workgroupBarrier();
        if (t < s) {
            wsum[t] = wsum[t] + wsum[t + s];
        }
    }
    workgroupBarrier();
}

// Per workgroup of 256 individuals (index order): the sum of their fitness.
@compute @workgroup_size(256)
fn paper_sum_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let i = gid.x;
    var f = 0.0;
    if (i < params.n) {
        f = fitness(costs[i]);
    }
    wsum[t] = f;
    sum_tree(t);
    if (t == 0u) {
        pgroups[wg.x].sum = wsum[0];
    }
}

// One workgroup: the partials in a fixed order (thread t adds groups t, t + 256, ...), then the
// tree; the fitness sum and one share's worth of it.
@compute @workgroup_size(256)
fn paper_sum_final(@builtin(local_invocation_index) t: u32) {
    let groups = (params.n + STATS_WG - 1u) / STATS_WG;
    var sum = 0.0;
    for (var w = t; w < groups; w += STATS_WG) {
        sum = sum + pgroups[w].sum;
    }
    wsum[t] = sum;
    sum_tree(t);
    if (t == 0u && state.stopped == 0u) {
        pstate.sum = wsum[0];
        pstate.unit = wsum[0] / f32(params.n);
        atomicStore(&pstate.total, 0u);
    }
}

// True when the fitness sum gives shares (else everyone keeps one slot, best first).
fn shares_defined() -> bool {
    return pstate.sum > 0.0 && is_finite(pstate.sum) && pstate.unit > 0.0;
}

var<workgroup> wtotal: atomic<u32>;

// Per rank k: floor(share) copies and the remainder, share = f / (sum / n) (a quotient, so no
// product meets the subtraction that takes the remainder).
@compute @workgroup_size(256)
fn paper_copies(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    if (t == 0u) {
        atomicStore(&wtotal, 0u);
    }
    workgroupBarrier();
    let k = gid.x;
    if (k < params.n && state.stopped == 0u) {
        var c = 1u;
        var r = 0.0;
        if (shares_defined()) {
            let share = fitness(costs[order[k].y]) / pstate.unit;
            let fl = floor(share);
            c = u32(fl);
            r = share - fl;
        }
        counts[k] = c;
        rems[k] = r;
        atomicAdd(&wtotal, c);
    }
    workgroupBarrier();
    if (t == 0u) {
        let s = atomicLoad(&wtotal);
        if (s != 0u) {
            atomicAdd(&pstate.total, s);
        }
    }
}

// One invocation: the slots left after the floors, the rank the selection seeks.
@compute @workgroup_size(1)
fn paper_left() {
    if (state.stopped != 0u) {
        return;
    }
    let total = atomicLoad(&pstate.total);
    let left = params.n - min(total, params.n);
    pstate.left = left;
    state.need = left;
    state.prefix_hi = 0u;
    state.prefix_lo = 0u;
    state.digit_round = 0u;
}

// The remainder key of rank k: larger remainders first, then the better rank.
fn rem_key(k: u32) -> u32 {
    return ~bitcast<u32>(rems[k]);
}

// `select_count` over the remainder keys: the `left`-th smallest is the threshold.
@compute @workgroup_size(256)
fn paper_select_count(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32) {
    atomicStore(&local_hist[t], 0u);
    workgroupBarrier();
    let k = gid.x;
    let r = state.digit_round;
    if (k < params.n && state.stopped == 0u && pstate.left > 0u) {
        let hi = rem_key(k);
        if (prefix_matches(hi, k, r)) {
            atomicAdd(&local_hist[digit(hi, k, r)], 1u);
        }
    }
    workgroupBarrier();
    let h = atomicLoad(&local_hist[t]);
    if (h != 0u) {
        atomicAdd(&hist[t], h);
    }
}

var<workgroup> wscan: array<u32, STATS_WG>;

// Per rank: its copies (one more at or below the remainder threshold), then the inclusive
// prefix sum within the workgroup (integers: exact in any order); the group's total.
@compute @workgroup_size(256)
fn paper_scan(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(local_invocation_index) t: u32, @builtin(workgroup_id) wg: vec3<u32>) {
    let k = gid.x;
    var c = 0u;
    if (k < params.n) {
        c = counts[k];
        let extra = pstate.left > 0u
            && !key_less(state.prefix_hi, state.prefix_lo, rem_key(k), k);
        c = c + select(0u, 1u, extra);
    }
    wscan[t] = c;
    for (var s = 1u; s < STATS_WG; s = s * 2u) {
        workgroupBarrier();
        var v = wscan[t];
        if (t >= s) {
            v = v + wscan[t - s];
        }
        workgroupBarrier();
        wscan[t] = v;
    }
    workgroupBarrier();
    if (k < params.n && state.stopped == 0u) {
        counts[k] = wscan[t];
    }
    if (t == STATS_WG - 1u && state.stopped == 0u) {
        pgroups[wg.x].offset = wscan[t];
    }
}

// One invocation: the groups' totals into their exclusive offsets, in order.
@compute @workgroup_size(1)
fn paper_scan_groups() {
    if (state.stopped != 0u) {
        return;
    }
    let groups = (params.n + STATS_WG - 1u) / STATS_WG;
    var run = 0u;
    for (var w = 0u; w < groups; w++) {
        let c = pgroups[w].offset;
        pgroups[w].offset = run;
        run = run + c;
    }
}

// The end of rank k's slots.
fn slot_end(k: u32) -> u32 {
    return pgroups[k / STATS_WG].offset + counts[k];
}

// The parent of slot s: the first rank whose slots end after s; slots past every rank's (the
// floors and remainders fell short by rounding) go to the best.
fn parent(s: u32) -> u32 {
    var lo = 0u;
    var hi = params.n;
    while (lo < hi) {
        let mid = lo + (hi - lo) / 2u;
        if (slot_end(mid) > s) {
            hi = mid;
        } else {
            lo = mid + 1u;
        }
    }
    return order[select(lo, 0u, lo == params.n)].y;
}

// A uniform draw from gene j's box: lo + width u, as `init` makes it.
fn uniform_gene(j: u32, w: u32) -> f32 {
    let u = w >> 8u;
    let hi_part = f32(u >> 12u) * (1.0 / 4096.0);
    let lo_part = f32(u & 0xfffu) * (1.0 / 16777216.0);
    let width = keep12(params.width[j]);
    return clamp_gene(j, (params.lo[j] + width * hi_part) + width * lo_part);
}

fn clamp_gene(j: u32, x: f32) -> f32 {
    return rmin(rmax(x, params.lo[j]), params.hi[j]);
}

// Slot s of the next population from its (crossed) gene values `x`: per-gene uniform mutation
// with the slot's Pm; the last slot is the best.
fn paper_place(s: u32, x: vec3<f32>, g: u32) {
    let st = params.stride;
    if (s == params.n - 1u) {
        let b = order[0].y;
        for (var j = 0u; j < 3u; j++) {
            next[j * st + s] = gene(j, b);
        }
        return;
    }
    let p24 = pm_slots[s];
    let d = block(s, g, 1u, PAPER_STREAM);
    let u = block(s, g, 2u, PAPER_STREAM);
    for (var j = 0u; j < 3u; j++) {
        next[j * st + s] = select(x[j], uniform_gene(j, u[j]), chance(d[j], p24));
    }
}

// Pair p (slots 2p, 2p + 1): reproduction, arithmetic crossover with probability Pc
// (a x1 + (1 - a) x0 as x0 + a (x1 - x0), the product exact), mutation, the best into the last
// slot. After a stop it copies the population.
@compute @workgroup_size(64)
fn paper_breed(@builtin(global_invocation_id) gid: vec3<u32>) {
    let p = gid.x;
    let s0 = 2u * p;
    if (s0 >= params.n) {
        return;
    }
    let s1 = s0 + 1u;
    let pair = s1 < params.n;
    let st = params.stride;
    if (state.stopped != 0u) {
        for (var j = 0u; j < 3u; j++) {
            next[j * st + s0] = cur[j * st + s0];
            if (pair) {
                next[j * st + s1] = cur[j * st + s1];
            }
        }
        return;
    }
    let g = state.generation - 1u;
    let i0 = parent(s0);
    var x0 = vec3<f32>(gene(0u, i0), gene(1u, i0), gene(2u, i0));
    if (!pair) {
        paper_place(s0, x0, g);
        return;
    }
    let i1 = parent(s1);
    var x1 = vec3<f32>(gene(0u, i1), gene(1u, i1), gene(2u, i1));
    let w = block(p, g, 0u, PAPER_STREAM);
    if (chance(w.x, params.pc24)) {
        var y0 = x0;
        var y1 = x1;
        if ((params.flags & GA_PAPER_PRE) != 0u) {
            y0 = vec3<f32>(gene(0u, s0), gene(1u, s0), gene(2u, s0));
            y1 = vec3<f32>(gene(0u, s1), gene(1u, s1), gene(2u, s1));
        }
        let a = keep12(unit24(w.y));
        for (var j = 0u; j < 3u; j++) {
            let d = a * keep12(y1[j] - y0[j]);
            x0[j] = clamp_gene(j, y0[j] + d);
            x1[j] = clamp_gene(j, y1[j] - d);
        }
    }
    paper_place(s0, x0, g);
    paper_place(s1, x1, g);
}
