// Per-individual maximum sensitivity and Nyquist stability of the sampled loop, one individual
// per invocation: the twin of `src/freq/batch.rs` (same grid, same tables, same operations, fma
// where it has mul_add). The tables hold, per fine grid point, t0, t1, t2 (re, im) with
// L = kp t0 + ki t1 + kd t2; the host builds them in f64.

struct Header {
    offset: u32,
    points: u32,
    stride: u32,
    coarse: u32,
    integrators: u32,
    unstable: u32,
    g1: f32,
    ts: f32,
    e1_re: f32,
    e1_im: f32,
    tail: f32,
    // Spans in the span skip's prefix, 0 for none.
    prefix: u32,
    // Degree of the closed-loop polynomial whose rows follow the prefix's floats; 0 for none.
    degree: u32,
}

struct MarginOut {
    ms: f32,
    stable: u32,
    half_turns: i32,
    expected: i32,
    // The worst phase margin (degrees) and gain margin; infinity where there is none or where
    // the flags do not ask for it.
    pm_deg: f32,
    gm: f32,
}

struct Params {
    count: u32,
    // Gains are laid out kp[0..stride], kd[stride..2 stride], ki[2 stride..3 stride].
    stride: u32,
    n_scenarios: u32,
    // Which figures (FLAG_MS, FLAG_PM, FLAG_GM), the ranking's shortcuts (FLAG_LEAN) and the
    // span skip (FLAG_SKIP): the CPU twin's `MarginBatch::flags`.
    flags: u32,
}

@group(0) @binding(0) var<storage, read> headers: array<Header>;
@group(0) @binding(1) var<storage, read> table: array<f32>;
@group(0) @binding(2) var<storage, read> gains: array<f32>;
@group(0) @binding(3) var<storage, read_write> results: array<MarginOut>;
@group(0) @binding(4) var<uniform> params: Params;

const PI: f32 = 3.14159265358979;

// WGSL has no isinf/isnan, and a compiler may assume NaN away in comparisons: test the bits.
fn not_finite(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x7f800000u) == 0x7f800000u;
}

fn infinity() -> f32 {
    return bitcast<f32>(0x7f800000u);
}

// The sentinel for "none yet" in comparisons: WGSL lets an implementation assume that no
// arithmetic sees an infinity, so a large finite value stands in for the CPU twin's inf.
const BIG: f32 = 3.0e38;

// W = 1 + L at fine point i of the table at `off`; g = (kp, kd, ki).
fn w_at(off: u32, i: u32, g: vec3<f32>) -> vec2<f32> {
    let b = off + 6u * i;
    let re = fma(g.x, table[b], fma(g.z, table[b + 2u], fma(g.y, table[b + 4u], 1.0)));
    let im = fma(g.x, table[b + 1u], fma(g.z, table[b + 3u], g.y * table[b + 5u]));
    return vec2<f32>(re, im);
}

fn norm2(w: vec2<f32>) -> f32 {
    return fma(w.x, w.x, w.y * w.y);
}

fn cross2(a: vec2<f32>, b: vec2<f32>) -> f32 {
    return a.x * b.y - a.y * b.x;
}

// +1 / -1 when the chord a -> b crosses the negative real axis downwards / upwards.
fn crossing(a: vec2<f32>, b: vec2<f32>, c: f32) -> i32 {
    let down = (a.y >= 0.0) && (b.y < 0.0) && (c > 0.0);
    let up = (a.y < 0.0) && (b.y >= 0.0) && (c < 0.0);
    return select(0, 1, down) - select(0, 1, up);
}

fn wide(a: vec2<f32>, b: vec2<f32>) -> bool {
    return fma(a.x, b.x, a.y * b.y) <= abs(cross2(a, b));
}

// Point i with |W|^2 = v between neighbours `before` and `after`: if a local minimum, it enters
// the two deepest so far.
struct Minima {
    v1: f32,
    i1: u32,
    v2: f32,
    i2: u32,
}

fn insert_minimum(m: Minima, before: f32, v: f32, after: f32, i: u32) -> Minima {
    var r = m;
    if (v < before && v <= after) {
        if (v < m.v1) {
            r = Minima(v, i, m.v1, m.i1);
        } else if (v < m.v2) {
            r = Minima(m.v1, m.i1, v, i);
        }
    }
    return r;
}

// The smallest |W|^2 near scan point c: the fine window, then the complex quadratic.
fn refine(h: Header, c_min: u32, g: vec3<f32>) -> f32 {
    let off = h.offset;
    let s = h.stride;
    let nf = h.points;
    var lo = 0u;
    if (s * c_min >= s) {
        lo = s * c_min - s;
    }
    let hi = min(s * c_min + s, nf - 1u);
    var q0 = BIG;
    var jm = lo;
    var wb = vec2<f32>(0.0, 0.0);
    var w0 = wb;
    var wa = wb;
    var w_prev = wb;
    var capture = false;
    for (var j = lo; j <= hi; j++) {
        let w = w_at(off, j, g);
        let q = norm2(w);
        if (capture) {
            wa = w;
            capture = false;
        }
        if (q < q0) {
            q0 = q;
            jm = j;
            wb = w_prev;
            w0 = w;
            capture = true;
        }
        w_prev = w;
    }
    var q_peak = q0;
    if (jm > lo && jm < hi) {
        let b = vec2<f32>(0.5 * (wa.x - wb.x), 0.5 * (wa.y - wb.y));
        let c2 = vec2<f32>(0.5 * fma(-2.0, w0.x, wa.x + wb.x), 0.5 * fma(-2.0, w0.y, wa.y + wb.y));
        let qb = norm2(wb);
        let qa = norm2(wa);
        let curv = fma(-2.0, q0, qb) + qa;
        var x = 0.0;
        if (curv > 0.0) {
            x = clamp(-(qa - qb) / (2.0 * curv), -1.0, 1.0);
        }
        for (var it = 0; it < 3; it++) {
            let p = vec2<f32>(fma(x, fma(x, c2.x, b.x), w0.x), fma(x, fma(x, c2.y, b.y), w0.y));
            let dp = vec2<f32>(fma(2.0 * x, c2.x, b.x), fma(2.0 * x, c2.y, b.y));
            let f = fma(dp.x, p.x, dp.y * p.y);
            let fp = fma(2.0, fma(c2.x, p.x, c2.y * p.y), norm2(dp));
            if (fp > 0.0) {
                x = clamp(x - f / fp, -1.0, 1.0);
            }
        }
        let p = vec2<f32>(fma(x, fma(x, c2.x, b.x), w0.x), fma(x, fma(x, c2.y, b.y), w0.y));
        q_peak = min(norm2(p), q0);
    }
    return q_peak;
}

// |L|^2 - 1 at W.
fn l2m1(w: vec2<f32>) -> f32 {
    let lr = w.x - 1.0;
    return fma(lr, lr, w.y * w.y) - 1.0;
}

// The signed |W|^2 of a gain crossover (|L| = 1): |W| = 2 sin(|PM|/2), PM < 0 where Im L > 0.
fn pm_key(w: vec2<f32>) -> f32 {
    let q = norm2(w);
    return select(q, -q, w.y > 0.0);
}

fn pm_of_key(k: f32) -> f32 {
    let s = min(0.5 * sqrt(abs(k)), 1.0);
    let half = atan2(s, sqrt(max(1.0 - s * s, 0.0)));
    let deg = 2.0 * half * (180.0 / PI);
    return select(deg, -deg, k < 0.0);
}

// The gain crossover on the chord a -> b as a pm_key, BIG where there is none.
fn gain_crossing(a: vec2<f32>, b: vec2<f32>, la: f32, lb: f32) -> f32 {
    if ((la < 0.0) == (lb < 0.0)) {
        return BIG;
    }
    let t = la / (la - lb);
    return pm_key(vec2<f32>(fma(t, b.x - a.x, a.x), fma(t, b.y - a.y, a.y)));
}

// |L| at the phase crossover on the chord a -> b, BIG where there is none.
fn phase_crossing(a: vec2<f32>, b: vec2<f32>) -> f32 {
    if ((a.y < 0.0) == (b.y < 0.0)) {
        return BIG;
    }
    let t = a.y / (a.y - b.y);
    let re = fma(t, b.x - a.x, a.x);
    return select(BIG, 1.0 - re, re < 1.0);
}

// The complex quadratic W(x) = w0 + b x + c2 x^2 through the fine points c - 1, c, c + 1 around
// the chord from fine point i (value p) to i + 1 (value q), with c kept inside the grid and
// x = 0 at c: where both crossing refinements start (the CPU twin's `quadratic`).
struct Quadratic {
    c: u32,
    w0: vec2<f32>,
    b: vec2<f32>,
    c2: vec2<f32>,
    p: vec2<f32>,
    q: vec2<f32>,
}

fn quadratic(off: u32, i: u32, nf: u32, g: vec3<f32>) -> Quadratic {
    let c = clamp(i + 1u, 1u, nf - 2u);
    let wb = w_at(off, c - 1u, g);
    let w0 = w_at(off, c, g);
    let wa = w_at(off, c + 1u, g);
    let b = vec2<f32>(0.5 * (wa.x - wb.x), 0.5 * (wa.y - wb.y));
    let c2 = vec2<f32>(0.5 * fma(-2.0, w0.x, wa.x + wb.x), 0.5 * fma(-2.0, w0.y, wa.y + wb.y));
    return Quadratic(c, w0, b, c2, w_at(off, i, g), w_at(off, i + 1u, g));
}

// The gain crossover between fine points i and i + 1 as a pm_key: Newton's method on
// |L(x)|^2 - 1 on the complex quadratic through three fine points (the CPU twin's
// `gain_crossing_fine`).
fn gain_crossing_fine(off: u32, i: u32, nf: u32, g: vec3<f32>) -> f32 {
    let qd = quadratic(off, i, nf, g);
    let c = qd.c;
    let w0 = qd.w0;
    let b = qd.b;
    let c2 = qd.c2;
    let lp = l2m1(qd.p);
    let lq = l2m1(qd.q);
    let lo = f32(i) - f32(c);
    var x = lo + lp / (lp - lq);
    for (var it = 0; it < 3; it++) {
        let l = vec2<f32>(fma(x, fma(x, c2.x, b.x), w0.x) - 1.0, fma(x, fma(x, c2.y, b.y), w0.y));
        let dl = vec2<f32>(fma(2.0 * x, c2.x, b.x), fma(2.0 * x, c2.y, b.y));
        let f = fma(l.x, l.x, l.y * l.y) - 1.0;
        let fp = 2.0 * fma(l.x, dl.x, l.y * dl.y);
        if (fp != 0.0) {
            x = clamp(x - f / fp, lo, lo + 1.0);
        }
    }
    return pm_key(vec2<f32>(fma(x, fma(x, c2.x, b.x), w0.x), fma(x, fma(x, c2.y, b.y), w0.y)));
}

// |L| at the phase crossover between fine points i and i + 1, BIG where Re L > 0 there:
// Newton's method on Im W(x) = 0 on the complex quadratic (the CPU twin's `phase_crossing_fine`).
fn phase_crossing_fine(off: u32, i: u32, nf: u32, g: vec3<f32>) -> f32 {
    let qd = quadratic(off, i, nf, g);
    let c = qd.c;
    let w0 = qd.w0;
    let b = qd.b;
    let c2 = qd.c2;
    let p = qd.p;
    let q = qd.q;
    let lo = f32(i) - f32(c);
    var x = lo + p.y / (p.y - q.y);
    for (var it = 0; it < 3; it++) {
        let f = fma(x, fma(x, c2.y, b.y), w0.y);
        let fp = fma(2.0 * x, c2.y, b.y);
        if (fp != 0.0) {
            x = clamp(x - f / fp, lo, lo + 1.0);
        }
    }
    let re = fma(x, fma(x, c2.x, b.x), w0.x);
    return select(BIG, 1.0 - re, re < 1.0);
}

fn gm_key(r: f32) -> f32 {
    return max(r, 1.0 / r);
}

// The worst phase margin and the worst crossing's |L| of the scan chords pc, gc (0: none),
// refined on their fine points, with the band's ends: the CPU twin's `classical`.
fn classical(h: Header, pc: u32, gc: u32, gm_on: bool, last: vec2<f32>, g: vec3<f32>) -> vec2<f32> {
    let off = h.offset;
    let s = h.stride;
    var pk = BIG;
    if (pc > 0u) {
        let base = s * (pc - 1u);
        var la = l2m1(w_at(off, base, g));
        for (var j = 1u; j <= s; j++) {
            let lb = l2m1(w_at(off, base + j, g));
            if ((la < 0.0) != (lb < 0.0)) {
                pk = min(pk, gain_crossing_fine(off, base + j - 1u, h.points, g));
            }
            la = lb;
        }
    }
    var r_best = BIG;
    if (gc > 0u) {
        let base = s * (gc - 1u);
        var a = w_at(off, base, g);
        for (var j = 1u; j <= s; j++) {
            let b = w_at(off, base + j, g);
            if (phase_crossing(a, b) < BIG) {
                let r = phase_crossing_fine(off, base + j - 1u, h.points, g);
                if (r < BIG && gm_key(r) < gm_key(r_best)) {
                    r_best = r;
                }
            }
            a = b;
        }
    }
    if (gm_on && last.x < 1.0) {
        let r = 1.0 - last.x;
        if (gm_key(r) < gm_key(r_best)) {
            r_best = r;
        }
    }
    if (gm_on && g.z == 0.0 && h.integrators == 0u && g.x * h.g1 < 0.0) {
        let r = -(g.x * h.g1);
        if (gm_key(r) < gm_key(r_best)) {
            r_best = r;
        }
    }
    var pm = BIG;
    if (pk < BIG) {
        pm = pm_of_key(pk);
    }
    var gm = BIG;
    if (r_best < BIG) {
        gm = 1.0 / r_best;
    }
    return vec2<f32>(pm, gm);
}

// atan(a) = a P(a^2) on [0, 1] (the CPU twin's ATAN).
const ATAN0: f32 = 0.9999772;
const ATAN1: f32 = -0.33262283;
const ATAN2: f32 = 0.19354033;
const ATAN3: f32 = -0.11642636;
const ATAN4: f32 = 0.052647196;
const ATAN5: f32 = -0.011719069;

fn sign_bit(x: f32) -> bool {
    return (bitcast<u32>(x) & 0x80000000u) != 0u;
}

// arg w to 2e-6 rad, signed zeros as atan2: the CPU twin's `arg`.
fn arg(w: vec2<f32>) -> f32 {
    let ax = abs(w.x);
    let ay = abs(w.y);
    let hi = max(ax, ay);
    var a = 0.0;
    if (hi > 0.0) {
        a = min(ax, ay) / hi;
    }
    let s = a * a;
    let p = fma(fma(fma(fma(fma(ATAN5, s, ATAN4), s, ATAN3), s, ATAN2), s, ATAN1), s, ATAN0);
    var r = p * a;
    if (ay > ax) {
        r = 0.5 * PI - r;
    }
    if (sign_bit(w.x)) {
        r = PI - r;
    }
    return select(r, -r, sign_bit(w.y));
}

const FLAG_MS: u32 = 1u;
const FLAG_PM: u32 = 2u;
const FLAG_GM: u32 = 4u;
const FLAG_LEAN: u32 = 8u;
const FLAG_SKIP: u32 = 16u;
// The band cut (the CPU twin's `scan`): tested every CUT_EVERY scan points, with CUT_MARGIN.
const CUT_EVERY: u32 = 4u;
const CUT_MARGIN: f32 = 1.0625;
const SPAN_ROUNDING: f32 = 4e-6;
const SPAN: u32 = 8u;

// The Nyquist count's start (src/freq/nyquist.rs): H = (z - 1)^m W at the first grid point,
// relative to H(1)'s sign, and arg W at both ends (w1, w_end).
struct Start {
    // arg H_1 + arg W_end - arg W_1.
    base: f32,
    // m (pi - theta_1) / 2.
    tail: f32,
    // m + P, the half turns of a stable loop.
    expected: i32,
    // H(1) is finite and nonzero.
    valid: bool,
}

fn count_start(h: Header, g: vec3<f32>, w1: vec2<f32>, w_end: vec2<f32>) -> Start {
    var m = h.integrators;
    if (g.z != 0.0) {
        m += 1u;
    }
    let expected = i32(m + h.unstable);
    var h1: f32;
    if (g.z != 0.0) {
        h1 = g.z * h.ts * h.g1;
    } else if (h.integrators == 0u) {
        h1 = fma(g.x, h.g1, 1.0);
    } else {
        h1 = g.x * h.g1;
    }
    let valid = !(h1 == 0.0 || not_finite(h1));
    var hv = w1;
    for (var k = 0u; k < m; k++) {
        hv = vec2<f32>(hv.x * h.e1_re - hv.y * h.e1_im, fma(hv.x, h.e1_im, hv.y * h.e1_re));
    }
    let sign = select(-1.0, 1.0, h1 > 0.0);
    let base = arg(sign * hv) + (arg(w_end) - arg(w1));
    let tail = f32(m) * h.tail;
    return Start(base, tail, expected, valid);
}

fn scenario(h: Header, g: vec3<f32>) -> MarginOut {
    let off = h.offset;
    let s = h.stride;
    let nf = h.points;
    let w1 = w_at(off, 0u, g);
    let w_end = w_at(off, nf - 1u, g);
    let f_ms = (params.flags & FLAG_MS) != 0u;
    let f_pm = (params.flags & FLAG_PM) != 0u;
    let f_gm = (params.flags & FLAG_GM) != 0u;
    let lean = (params.flags & FLAG_LEAN) != 0u;

    let st = count_start(h, g, w1, w_end);
    let expected = st.expected;
    let valid = st.valid;
    let base = st.base;
    let tail = st.tail;

    // The scan: the two deepest local minima of |W|^2 and the signed crossings; wide chords
    // split into the fine ones; stopped by the band cut (src/freq/batch.rs `scan`). Ms alone
    // runs `scenario_spans` instead.
    var mins = Minima(BIG, 0u, BIG, 0u);
    var q2 = BIG;
    var q1 = norm2(w1);
    // The scan point in q1.
    var at = 0u;
    var prev = w1;
    var turns = 0;
    var pl = l2m1(w1);
    var pk = BIG;
    var gk = BIG;
    var pc = 0u;
    var gc = 0u;
    let ag = abs(g);
    var end = h.coarse;
    for (var c = 1u; c < h.coarse; c++) {
        let w = w_at(off, s * c, g);
        if (f_pm) {
            let lb = l2m1(w);
            let key = gain_crossing(prev, w, pl, lb);
            if (key < pk) {
                pk = key;
                pc = c;
            }
            pl = lb;
        }
        if (f_gm) {
            let r = phase_crossing(prev, w);
            if (r < BIG && gm_key(r) < gk) {
                gk = gm_key(r);
                gc = c;
            }
        }
        if (f_ms) {
            let q = norm2(w);
            mins = insert_minimum(mins, q2, q1, q, at);
            q2 = q1;
            q1 = q;
        }
        at = c;
        turns += chord_crossings(off, s, c, prev, w, g);
        prev = w;
        if (c % CUT_EVERY == 0u) {
            let mb = off + 6u * nf + 3u * c;
            let bl = CUT_MARGIN * fma(ag.x, table[mb], fma(ag.z, table[mb + 1u], ag.y * table[mb + 2u]));
            let d = 1.0 - bl;
            let deepest = min(mins.v1, q1);
            var done = (!f_ms || d * d > CUT_MARGIN * deepest) && (!f_gm || bl * gk < 1.0);
            if (lean) {
                let x = (base + 2.0 * PI * f32(turns) + tail) / PI;
                done = done || !valid || abs(x - f32(expected)) > 0.5;
            }
            if (done && bl < 1.0) {
                end = c + 1u;
                break;
            }
        }
    }
    if (end < h.coarse) {
        prev = w_end;
    }
    mins = insert_minimum(mins, q2, q1, BIG, at);
    var second = mins.i2;
    if (mins.v2 >= BIG) {
        second = mins.i1;
    }
    var half_turns = 0;
    if (valid) {
        half_turns = i32(round((base + 2.0 * PI * f32(turns) + tail) / PI));
    }
    let stable = valid && half_turns == expected;
    let refined = stable || !lean;
    var ms = 0.0;
    if (f_ms) {
        var q_peak = mins.v1;
        if (refined) {
            q_peak = refine(h, mins.i1, g);
            if (second != mins.i1) {
                q_peak = min(q_peak, refine(h, second, g));
            }
        }
        ms = 1.0 / sqrt(q_peak);
    }
    var pm = BIG;
    var gm = BIG;
    if (f_pm || f_gm) {
        if (refined) {
            let r = classical(h, select(0u, pc, f_pm), select(0u, gc, f_gm), f_gm, prev, g);
            pm = r.x;
            gm = r.y;
        } else {
            if (pk < BIG) {
                pm = pm_of_key(pk);
            }
            gm = gk;
        }
    }
    return MarginOut(ms, select(0u, 1u, stable), half_turns, expected, pm, gm);
}

// The crossings of the scan chord from `prev` to `w` (ending at scan point c): of the fine chords
// under it where it turns by pi/4 or more.
fn chord_crossings(off: u32, s: u32, c: u32, prev: vec2<f32>, w: vec2<f32>, g: vec3<f32>) -> i32 {
    if (!wide(prev, w)) {
        return crossing(prev, w, cross2(prev, w));
    }
    var turns = 0;
    var a = prev;
    for (var j = 1u; j <= s; j++) {
        let b = w_at(off, s * (c - 1u) + j, g);
        turns += crossing(a, b, cross2(a, b));
        a = b;
    }
    return turns;
}

// Whether the chord a -> b keeps a distance of more than r1, and of more than r2, from 0
// (src/freq/batch.rs `clear2`).
fn clear2(a: vec2<f32>, b: vec2<f32>, r1: f32, r2: f32) -> vec2<bool> {
    let d = b - a;
    let along = fma(a.x, d.x, a.y * d.y);
    let nn = norm2(d);
    let inside = along < 0.0 && -along < nn;
    let x = cross2(a, b);
    let ends = min(norm2(a), norm2(b));
    let rr1 = r1 * r1;
    let rr2 = r2 * r2;
    var m1 = ends - rr1;
    var m2 = ends - rr2;
    if (inside) {
        m1 = fma(x, x, -(rr1 * nn));
        m2 = fma(x, x, -(rr2 * nn));
    }
    return vec2<bool>(m1 > 0.0, m2 > 0.0);
}

// The scan points an invocation has taken for Ms (`scenario_spans`), as a sequence: the two
// deepest local minima (value, scan point), the last two values and the scan point of the last
// (src/freq/batch.rs `Runs`). BIG: no point (yet).
struct Runs {
    v1: f32,
    i1: u32,
    v2: f32,
    i2: u32,
    q2: f32,
    q1: f32,
    at: u32,
}

// The last value enters the two deepest minima if it is a local minimum.
fn settle(r: Runs, is_min: bool) -> Runs {
    var o = r;
    if (is_min && r.q1 < r.v1) {
        o.v2 = r.v1;
        o.i2 = r.i1;
        o.v1 = r.q1;
        o.i1 = r.at;
    } else if (is_min && r.q1 < r.v2) {
        o.v2 = r.q1;
        o.i2 = r.at;
    }
    return o;
}

// Takes scan point i with |W|^2 = v (BIG: the end).
fn put(r: Runs, v: f32, i: u32) -> Runs {
    var o = settle(r, r.q1 < r.q2 && r.q1 <= v);
    o.q2 = r.q1;
    o.q1 = v;
    o.at = i;
    return o;
}

// Starts a run at scan point i (|W|^2 = v): what putting BIG, then v, leaves.
fn start_run(r: Runs, v: f32, i: u32) -> Runs {
    var o = settle(r, r.q1 < r.q2);
    o.q2 = BIG;
    o.q1 = v;
    o.at = i;
    return o;
}

const POLY_ROW: u32 = 7u;
// Entries of a row of the Routh array (for degrees up to 16), then a 0.
const HALF: u32 = 9u;

struct Verdict {
    stable: bool,
    // Sign changes down the first column: roots outside the unit circle.
    outside: i32,
}

// The Routh test of the closed-loop polynomial mapped to the left half plane
// (src/freq/routh.rs `routh`): its coefficients, highest power first, are affine in the gains
// (POLY_ROW floats each: with integral action the constant part and those per unit kp, ki, kd;
// with ki = 0 the constant part and those per unit kp, kd). Stable when the array's first
// column keeps one sign and has no 0.
fn routh(h: Header, g: vec3<f32>) -> Verdict {
    let n = h.degree;
    let p = h.offset + 6u * h.points + 3u * h.coarse + 3u * ((h.coarse - 1u + SPAN - 1u) / SPAN) + 3u;
    // The array's two latest rows: w^n, w^(n-2), ... in x and w^(n-1), ... in y; each new row
    // overwrites the older one in place.
    var x: array<f32, 10>;
    var y: array<f32, 10>;
    for (var j = 0u; j <= n; j++) {
        let o = p + POLY_ROW * j;
        var c: f32;
        if (g.z != 0.0) {
            c = fma(g.x, table[o + 1u], fma(g.z, table[o + 2u], fma(g.y, table[o + 3u], table[o])));
        } else {
            c = fma(g.x, table[o + 5u], fma(g.y, table[o + 6u], table[o + 4u]));
        }
        if (j % 2u == 0u) {
            x[j / 2u] = c;
        } else {
            y[j / 2u] = c;
        }
    }
    let sign = select(-1.0, 1.0, x[0] > 0.0);
    var ok = x[0] * sign > 0.0;
    var prev = x[0];
    var changes = 0;
    for (var t = 0u; t < n; t++) {
        let even = t % 2u == 0u;
        let e = select(x[0], y[0], even);
        ok = ok && e * sign > 0.0;
        if ((e < 0.0) != (prev < 0.0)) {
            changes += 1;
        }
        prev = e;
        if (t + 1u < n) {
            let len = (n - t - 2u) / 2u + 1u;
            if (even) {
                let f = x[0] / y[0];
                for (var i = 0u; i < len; i++) {
                    x[i] = fma(-f, y[i + 1u], x[i + 1u]);
                }
                x[len] = 0.0;
            } else {
                let f = y[0] / x[0];
                for (var i = 0u; i < len; i++) {
                    y[i] = fma(-f, x[i + 1u], y[i + 1u]);
                }
                y[len] = 0.0;
            }
        }
    }
    return Verdict(ok, changes);
}

// Ms alone (FLAG_SKIP): the scan span by span (src/freq/batch.rs `scan_spans`). Per span of SPAN
// scan steps, W stays within a tube of radius CUT_MARGIN E plus the rounding around its chord:
// where the tube misses 0 the span counts as its chord; where it also keeps sqrt(CUT_MARGIN Q)
// from 0 the span cannot hold the Ms peak; else its scan points are read, for the count, for Ms
// or both. The band cut is tested at every span's end.
fn scenario_spans(h: Header, g: vec3<f32>) -> MarginOut {
    let off = h.offset;
    let s = h.stride;
    let nf = h.points;
    let nc = h.coarse;
    let lean = (params.flags & FLAG_LEAN) != 0u;
    // For ranking, the verdict from the closed-loop polynomial where the host gave one, and
    // then no count.
    let poly = lean && h.degree > 0u;
    let w1 = w_at(off, 0u, g);
    var st: Start;
    var verdict = Verdict(true, 0);
    if (poly) {
        verdict = routh(h, g);
        var m = h.integrators;
        if (g.z != 0.0) {
            m += 1u;
        }
        st = Start(0.0, 0.0, i32(m + h.unstable), true);
    } else {
        st = count_start(h, g, w1, w_at(off, nf - 1u, g));
    }
    // The first pass: Q, the least |W|^2 on the span ends (those inside the prefix left out),
    // and sqrt(CUT_MARGIN Q).
    let pre = h.prefix * SPAN;
    var vq = norm2(w1);
    var e = 0u;
    loop {
        if (e >= nc - 1u) {
            break;
        }
        e = max(min(e + SPAN, nc - 1u), pre);
        vq = min(vq, norm2(w_at(off, s * e, g)));
    }
    if (!verdict.stable) {
        // Unstable by the polynomial: the ranking reads no figure of it.
        return MarginOut(1.0 / sqrt(vq), 0u, st.expected - verdict.outside, st.expected, BIG, BIG);
    }
    let reach = sqrt(CUT_MARGIN * vq);
    let bounds = off + 6u * nf;
    let spans = bounds + 3u * nc;
    let ag = abs(g);
    var runs = Runs(BIG, 0u, BIG, 0u, BIG, BIG, 0u);
    var turns = 0;
    var in_run = false;
    var wa = w1;
    // The prefix: where its chord clears both tests, it counts as its chord and its spans are
    // passed over.
    var over_prefix = false;
    var w_pre = w1;
    if (pre > 0u) {
        let md = spans + 3u * ((nc - 1u + SPAN - 1u) / SPAN);
        let tube = fma(ag.x, table[md], fma(ag.z, table[md + 1u], fma(ag.y, table[md + 2u], SPAN_ROUNDING)));
        w_pre = w_at(off, s * pre, g);
        let safe = clear2(wa, w_pre, tube, tube + reach);
        over_prefix = safe.x && safe.y;
        if (over_prefix && !poly) {
            turns += crossing(wa, w_pre, cross2(wa, w_pre));
        }
    }
    var a = 0u;
    loop {
        if (a >= nc - 1u) {
            break;
        }
        var b = min(a + SPAN, nc - 1u);
        var wb = w_pre;
        var safe = vec2<bool>(true, true);
        if (a == 0u && over_prefix) {
            b = pre;
        } else {
            let md = spans + 3u * (a / SPAN);
            let tube = fma(ag.x, table[md], fma(ag.z, table[md + 1u], fma(ag.y, table[md + 2u], SPAN_ROUNDING)));
            wb = w_at(off, s * b, g);
            safe = clear2(wa, wb, tube, tube + reach);
            // Without the count, only Ms reads a span.
            safe.x = safe.x || poly;
            if (safe.x && !poly) {
                turns += crossing(wa, wb, cross2(wa, wb));
            }
            if (!safe.y && !in_run) {
                runs = start_run(runs, norm2(wa), a);
            }
            if (!safe.x || !safe.y) {
                var prev = wa;
                for (var c = a + 1u; c <= b; c++) {
                    let w = w_at(off, s * c, g);
                    if (!safe.y) {
                        runs = put(runs, norm2(w), c);
                    }
                    if (!safe.x) {
                        turns += chord_crossings(off, s, c, prev, w, g);
                    }
                    prev = w;
                }
            }
        }
        in_run = !safe.y;
        let me = bounds + 3u * b;
        let bl = CUT_MARGIN * fma(ag.x, table[me], fma(ag.z, table[me + 1u], ag.y * table[me + 2u]));
        let d = 1.0 - bl;
        var stop = d * d > CUT_MARGIN * min(runs.v1, vq);
        if (lean && !poly) {
            let x = (st.base + 2.0 * PI * f32(turns) + st.tail) / PI;
            stop = stop || !st.valid || abs(x - f32(st.expected)) > 0.5;
        }
        wa = wb;
        a = b;
        if (stop && bl < 1.0) {
            break;
        }
    }
    runs = put(runs, BIG, 0u);
    var second = runs.i2;
    if (runs.v2 >= BIG) {
        second = runs.i1;
    }
    var half_turns = 0;
    if (poly) {
        half_turns = st.expected - verdict.outside;
    } else if (st.valid) {
        half_turns = i32(round((st.base + 2.0 * PI * f32(turns) + st.tail) / PI));
    }
    let stable = st.valid && half_turns == st.expected;
    var q_peak = min(runs.v1, vq);
    if (stable || !lean) {
        q_peak = refine(h, runs.i1, g);
        if (second != runs.i1) {
            q_peak = min(q_peak, refine(h, second, g));
        }
    }
    return MarginOut(1.0 / sqrt(q_peak), select(0u, 1u, stable), half_turns, st.expected, BIG, BIG);
}

@compute @workgroup_size(64)
fn margins(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.count) {
        return;
    }
    let g = vec3<f32>(gains[i], gains[params.stride + i], gains[2u * params.stride + i]);
    if (not_finite(g.x) || not_finite(g.y) || not_finite(g.z)) {
        results[i] = MarginOut(infinity(), 0u, 0, 0, infinity(), infinity());
        return;
    }
    var out = MarginOut(0.0, 1u, 0, 0, BIG, BIG);
    for (var sc = 0u; sc < params.n_scenarios; sc++) {
        var r: MarginOut;
        if ((params.flags & FLAG_SKIP) != 0u) {
            r = scenario_spans(headers[sc], g);
        } else {
            r = scenario(headers[sc], g);
        }
        var ms = r.ms;
        if (not_finite(ms)) {
            ms = infinity();
        }
        out.ms = max(out.ms, ms);
        out.pm_deg = min(out.pm_deg, r.pm_deg);
        if (r.gm < BIG && gm_key(r.gm) < gm_key(out.gm)) {
            out.gm = r.gm;
        }
        if (out.stable == 1u) {
            out.half_turns = r.half_turns;
            out.expected = r.expected;
            out.stable = r.stable;
        }
    }
    // BIG stood in for "none": the host reads infinity, as from the CPU twin.
    if (out.pm_deg >= BIG) {
        out.pm_deg = infinity();
    }
    if (out.gm >= BIG) {
        out.gm = infinity();
    }
    // An Ms not asked for is NaN, as from the CPU twin.
    if ((params.flags & FLAG_MS) == 0u) {
        out.ms = bitcast<f32>(0x7fc00000u);
    }
    results[i] = out;
}
