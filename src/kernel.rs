//! The f32 closed-loop kernel: twin of `shaders/evaluate.wgsl`, written in shader style on purpose
//! (same loop shape, same operation order, `mul_add` where the shader has `fma`), with a group of
//! lanes in place of one invocation. Keep the two in step; the parity tests compare them.
//!
//! The inner loop uses only + - * / and fused multiply-adds, min/max, select and a ring buffer
//! of past inputs, so the shader can mirror it exactly. Which lane type runs is chosen at run
//! time ([`Isa`]): AVX-512, AVX2 + FMA, or portable lane loops.
#![allow(clippy::needless_range_loop)] // index loops mirror the WGSL

use crate::lanes::{Lane, MAX_WIDTH, Portable};
use crate::layout::{self, NON_FINITE_COST, ScenarioParams};

/// Ring length for delay `d`: the step reads u[k-d]; a power of two so the index is a mask.
pub fn ring_len(delay: u32) -> usize {
    (delay as usize + 1).next_power_of_two()
}

/// Scratch a thread reuses across groups: the delay line, `ring_len * width` floats.
#[derive(Default)]
pub struct Scratch {
    ring: Vec<f32>,
}

/// The instruction set a kernel call runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Isa {
    /// Plain lane loops, eight lanes; no fused multiply-add.
    Portable,
    /// x86-64 AVX2 + FMA: two groups of eight lanes interleaved.
    Avx2,
    /// x86-64 AVX-512F: two groups of sixteen lanes interleaved.
    Avx512,
}

impl Isa {
    /// The widest instruction set this CPU has (checked once, then cached by std).
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Portable
    }

    /// Every instruction set this CPU can run, narrowest first.
    pub fn available() -> Vec<Isa> {
        let best = Isa::detect();
        [Isa::Portable, Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|&i| i <= best)
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2+fma",
            Isa::Avx512 => "avx512f",
        }
    }

    /// Individuals stepped together.
    pub fn width(self) -> usize {
        match self {
            Isa::Portable => Portable::WIDTH,
            Isa::Avx2 => 16,
            Isa::Avx512 => 32,
        }
    }
}

/// Evaluates `kp.len()` individuals on one scenario; `out[i]` is individual i's cost.
/// Costs that are not finite (NaN gains, overflow) are `+inf`.
pub fn evaluate(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: &[f32],
    kd: &[f32],
    ki: &[f32],
    out: &mut [f32],
    scratch: &mut Scratch,
) {
    evaluate_on(Isa::detect(), sc, refs, kp, kd, ki, out, scratch)
}

/// [`evaluate`] on a chosen instruction set; one this CPU lacks runs the portable kernel.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_on(
    isa: Isa,
    sc: &ScenarioParams,
    refs: &[f32],
    kp: &[f32],
    kd: &[f32],
    ki: &[f32],
    out: &mut [f32],
    scratch: &mut Scratch,
) {
    let n = kp.len();
    assert!(kd.len() == n && ki.len() == n && out.len() == n);
    let g = Gains { kp, kd, ki };
    #[cfg(target_arch = "x86_64")]
    if isa != Isa::Portable && isa <= Isa::detect() {
        // SAFETY: the CPU has the features these functions are compiled for (checked above).
        unsafe {
            match isa {
                Isa::Avx512 => x86::costs_avx512(sc, refs, g, out, scratch),
                _ => x86::costs_avx2(sc, refs, g, out, scratch),
            }
        }
        return;
    }
    let _ = isa;
    costs::<Portable>(sc, refs, g, out, scratch);
}

/// Like [`evaluate`], with every figure of [`StepMetrics`] per individual. The metrics twin of
/// the shader's `METRICS` specialisation; `out[i].cost` equals `evaluate`'s `out[i]` exactly on
/// the same instruction set.
pub fn metrics(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: &[f32],
    kd: &[f32],
    ki: &[f32],
    out: &mut [StepMetrics],
    scratch: &mut Scratch,
) {
    metrics_on(Isa::detect(), sc, refs, kp, kd, ki, out, scratch)
}

/// [`metrics`] on a chosen instruction set; one this CPU lacks runs the portable kernel.
#[allow(clippy::too_many_arguments)]
pub fn metrics_on(
    isa: Isa,
    sc: &ScenarioParams,
    refs: &[f32],
    kp: &[f32],
    kd: &[f32],
    ki: &[f32],
    out: &mut [StepMetrics],
    scratch: &mut Scratch,
) {
    let n = kp.len();
    assert!(kd.len() == n && ki.len() == n && out.len() == n);
    let g = Gains { kp, kd, ki };
    #[cfg(target_arch = "x86_64")]
    if isa != Isa::Portable && isa <= Isa::detect() {
        // SAFETY: as in `evaluate_on`.
        unsafe {
            match isa {
                Isa::Avx512 => x86::metrics_avx512(sc, refs, g, out, scratch),
                _ => x86::metrics_avx2(sc, refs, g, out, scratch),
            }
        }
        return;
    }
    let _ = isa;
    all_metrics::<Portable>(sc, refs, g, out, scratch);
}

/// A population's gains, structure of arrays.
#[derive(Clone, Copy)]
struct Gains<'a> {
    kp: &'a [f32],
    kd: &'a [f32],
    ki: &'a [f32],
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use crate::lanes::{F32x8, F32x16, Pair};

    /// A kernel entry compiled for one instruction set, so that the lane wrappers inline into
    /// code where their intrinsics are native.
    macro_rules! entry {
        ($name:ident, $features:literal, $run:ident, $lane:ty, $out:ty) => {
            #[target_feature(enable = $features)]
            pub(super) fn $name(
                sc: &ScenarioParams,
                refs: &[f32],
                g: Gains,
                out: &mut [$out],
                s: &mut Scratch,
            ) {
                $run::<$lane>(sc, refs, g, out, s)
            }
        };
    }

    entry!(costs_avx512, "avx512f", costs, Pair<F32x16>, f32);
    entry!(costs_avx2, "avx2,fma", costs, Pair<F32x8>, f32);
    entry!(
        metrics_avx512,
        "avx512f",
        all_metrics,
        Pair<F32x16>,
        StepMetrics
    );
    entry!(
        metrics_avx2,
        "avx2,fma",
        all_metrics,
        Pair<F32x8>,
        StepMetrics
    );
}

/// Every group of `L::WIDTH` individuals in turn; the last group is padded with zero gains.
/// (A plain loop, not a closure: a closure would not carry the caller's target features, and
/// the lane wrappers would stop inlining into native instructions.)
#[inline(always)]
fn costs<L: Lane>(sc: &ScenarioParams, refs: &[f32], g: Gains, out: &mut [f32], s: &mut Scratch) {
    s.ring.resize(ring_len(sc.delay) * L::WIDTH, 0.0);
    for (c, o) in out.chunks_mut(L::WIDTH).enumerate() {
        let (kp, kd, ki) = g.group::<L>(c, o.len());
        dispatch(sc, refs, kp, kd, ki, &mut s.ring).store(o);
    }
}

impl Gains<'_> {
    /// Group `c` of `L::WIDTH` individuals, `len` of them real, the rest zero gains.
    #[inline(always)]
    fn group<L: Lane>(&self, c: usize, len: usize) -> (L, L, L) {
        let r = c * L::WIDTH..c * L::WIDTH + len;
        (
            L::load(&self.kp[r.clone()], 0.0),
            L::load(&self.kd[r.clone()], 0.0),
            L::load(&self.ki[r], 0.0),
        )
    }
}

#[inline(always)]
fn dispatch<L: Lane>(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: L,
    kd: L,
    ki: L,
    ring: &mut [f32],
) -> L {
    // Order, cost and the lean loop are compile-time so the common case carries no dead
    // arithmetic; the rest of the general loop's options are loop-invariant branches.
    macro_rules! by_cost {
        ($n:literal, $s:literal) => {{
            const P: u32 = layout::COST_PAPER;
            const PN: u32 = layout::COST_PAPER_NEG_ERROR;
            const IAE: u32 = layout::COST_IAE;
            const ISE: u32 = layout::COST_ISE;
            const ITAE: u32 = layout::COST_ITAE;
            const TRACK: u32 = layout::COST_TRACKING;
            match sc.cost_kind {
                P => group::<L, $n, P, $s>(sc, refs, kp, kd, ki, ring),
                PN => group::<L, $n, PN, $s>(sc, refs, kp, kd, ki, ring),
                IAE => group::<L, $n, IAE, $s>(sc, refs, kp, kd, ki, ring),
                ISE => group::<L, $n, ISE, $s>(sc, refs, kp, kd, ki, ring),
                ITAE => group::<L, $n, ITAE, $s>(sc, refs, kp, kd, ki, ring),
                _ => group::<L, $n, TRACK, $s>(sc, refs, kp, kd, ki, ring),
            }
        }};
    }
    match (sc.order, simple(sc)) {
        (1, true) => by_cost!(1, true),
        (1, false) => by_cost!(1, false),
        (2, true) => by_cost!(2, true),
        (2, false) => by_cost!(2, false),
        (3, true) => by_cost!(3, true),
        (3, false) => by_cost!(3, false),
        (_, true) => by_cost!(4, true),
        (_, false) => by_cost!(4, false),
    }
}

/// `p . x` over the first N entries: `dot_order` in the shader.
#[inline(always)]
fn dot<L: Lane, const N: usize>(p: &[f32; 4], x: &[L; N]) -> L {
    let mut acc = L::splat(p[0]) * x[0];
    for i in 1..N {
        acc = L::splat(p[i]).mul_add(x[i], acc);
    }
    acc
}

/// One row of the state update, phi_i . x + ga_i u_a + gb_i u_b: `step_row` in the shader.
/// The inputs first and x[0] last, so that the chain from the state to the next state is as
/// short as the row allows.
#[inline(always)]
fn step_row<L: Lane, const N: usize>(
    p: &[f32; 4],
    x: &[L; N],
    ga: f32,
    gb: f32,
    ua: L,
    ub: L,
) -> L {
    let mut acc = L::splat(ga).mul_add(ua, L::splat(gb) * ub);
    for j in (0..N).rev() {
        acc = L::splat(p[j]).mul_add(x[j], acc);
    }
    acc
}

/// What a step needs from the reference: r, the derivative path's setpoint beta r, and J's
/// t_u band |r| * band.
#[inline(always)]
fn reference<L: Lane>(sc: &ScenarioParams, refs: &[f32], k: usize, fixed: &(L, L, L)) -> (L, L, L) {
    if sc.ref_len == 0 {
        return *fixed;
    }
    let r = refs[sc.ref_offset as usize + k.min(sc.ref_len as usize - 1)];
    (
        L::splat(r),
        L::splat(sc.beta * r),
        L::splat(sc.band * r.abs()),
    )
}

/// The step reference's (r, beta r, band |r|), hoisted out of the loop.
#[inline(always)]
fn fixed_reference<L: Lane>(sc: &ScenarioParams) -> (L, L, L) {
    let r = sc.ref_amplitude;
    (
        L::splat(r),
        L::splat(sc.beta * r),
        L::splat(sc.band * r.abs()),
    )
}

/// The loop state every variant shares, hoisted from the scenario.
struct Setup<L: Lane> {
    horizon: usize,
    d: usize,
    mask: usize,
    u_min: L,
    u_max: L,
    limited: bool,
    kdg: L,
    kits: L,
    d_alpha: L,
    kb_ts: L,
    liu: bool,
    mr: bool,
    dmax: L,
    neg_off: L,
    fixed: (L, L, L),
    /// -c, for the lean loop's error r - c . x.
    neg_c: [L; 4],
}

#[inline(always)]
fn setup<L: Lane>(sc: &ScenarioParams, kd: L, ki: L, ring: &mut [f32]) -> Setup<L> {
    ring.fill(0.0);
    Setup {
        horizon: sc.horizon as usize,
        d: sc.delay as usize,
        mask: ring.len() / L::WIDTH - 1,
        u_min: L::splat(sc.u_min),
        u_max: L::splat(sc.u_max),
        // Without finite limits the clamp is the identity (a NaN command ends non-finite either
        // way), so the common unlimited loop skips it.
        limited: sc.u_min.is_finite() || sc.u_max.is_finite(),
        kdg: kd * L::splat(sc.d_gain),
        kits: ki * L::splat(sc.ts),
        d_alpha: L::splat(sc.d_alpha),
        kb_ts: L::splat(sc.kb_ts),
        liu: sc.flags & layout::FLAG_LIU != 0,
        mr: sc.actuator == layout::ACTUATOR_MR_DAMPER,
        dmax: L::splat(sc.damper_max),
        neg_off: L::splat(-sc.damper_off),
        fixed: fixed_reference(sc),
        neg_c: sc.c.map(|v| L::splat(-v)),
    }
}

/// The controller's half of a step: from the error to the command applied this step, with the
/// integrator's anti-windup. Shared by `group` and `metrics_group`; in the shader it is inline.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn control<L: Lane>(
    st: &Setup<L>,
    sc: &ScenarioParams,
    refs: &[f32],
    k: usize,
    kp: L,
    e: L,
    s: L,
    c: &mut Controller<L>,
) -> L {
    c.deriv = st.d_alpha.mul_add(c.deriv, st.kdg * (s - c.s_prev));
    c.s_prev = s;
    let integ_new = st.kits.mul_add(e, c.integ);
    let mut v = kp.mul_add(e, c.deriv) + integ_new;
    if sc.ff_len != 0 {
        v = v + L::splat(refs[sc.ff_offset as usize + k.min(sc.ff_len as usize - 1)]);
    }
    let u_c = if st.limited {
        v.max(st.u_min).min(st.u_max)
    } else {
        v
    };
    c.integ = match sc.anti_windup {
        layout::AW_NONE => integ_new,
        layout::AW_CLAMPING => {
            let zero = L::zero();
            let winding = (v.gt(st.u_max) & e.gt(zero)) | (v.lt(st.u_min) & e.lt(zero));
            L::select(integ_new, c.integ, winding)
        }
        _ => st.kb_ts.mul_add(u_c - v, integ_new),
    };
    let u = if st.liu { c.u_prev } else { u_c };
    c.u_prev = u_c;
    u
}

/// Whether a scenario runs the lean loop (`layout::FLAG_LEAN`, decided on the host).
fn simple(sc: &ScenarioParams) -> bool {
    sc.flags & layout::FLAG_LEAN != 0
}

/// The plant's half of a step: the delay line, the actuator, and the state update.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn advance<L: Lane, const N: usize, const SIMPLE: bool, const METRICS: bool>(
    st: &Setup<L>,
    sc: &ScenarioParams,
    refs: &[f32],
    k: usize,
    u: L,
    x: &mut [L; N],
    u_b_prev: &mut L,
    max_power: &mut L,
    ring: &mut [f32],
) {
    let w = L::WIDTH;
    // u_b = u[k-d], u_a = u[k-d-1] = the previous step's u_b; the ring starts zeroed, so inputs
    // before time 0 are 0.
    let slot = (k & st.mask) * w;
    let old = (k.wrapping_sub(st.d) & st.mask) * w;
    debug_assert!(slot + w <= ring.len() && old + w <= ring.len());
    // SAFETY: both slots lie in the ring: its length is (mask + 1) * w.
    let (dst, src) = unsafe {
        (
            ring.get_unchecked_mut(slot..slot + w).as_mut_ptr(),
            ring.get_unchecked(old..old + w).as_ptr(),
        )
    };
    // SAFETY: w floats at each pointer, as just sliced.
    u.store(unsafe { std::slice::from_raw_parts_mut(dst, w) });
    let mut u_b = L::load(unsafe { std::slice::from_raw_parts(src, w) }, 0.0);
    let mut u_a = *u_b_prev;
    *u_b_prev = u_b;
    if METRICS || (!SIMPLE && st.mr) {
        // The delay line holds commands; the damper acts on them with the rate of now.
        let rate = dot(&sc.cv, x);
        if !SIMPLE && st.mr {
            u_b = damper(u_b, rate, st.dmax, st.neg_off);
            u_a = damper(u_a, rate, st.dmax, st.neg_off);
        }
        if METRICS {
            *max_power = max_power.max((u_a * rate).max(u_b * rate));
        }
    }
    if sc.drive_len != 0 {
        // The body's drive comes on top of the actuator's torque, with the commands' dead time.
        let last = (sc.drive_offset + sc.drive_len - 1) as usize;
        let at = |j: usize| refs[(sc.drive_offset as usize + j).min(last)];
        let d = st.d;
        let db = if k >= d { at(k - d) } else { 0.0 };
        let da = if k > d { at(k - d - 1) } else { 0.0 };
        u_a = u_a + L::splat(da);
        u_b = u_b + L::splat(db);
    }
    let mut xn = [L::zero(); N];
    for i in 0..N {
        xn[i] = step_row(&sc.phi[i], x, sc.gamma_a[i], sc.gamma_b[i], u_a, u_b);
    }
    *x = xn;
}

/// The PID's memory.
struct Controller<L> {
    s_prev: L,
    deriv: L,
    integ: L,
    u_prev: L,
}

impl<L: Lane> Controller<L> {
    #[inline(always)]
    fn new() -> Self {
        Controller {
            s_prev: L::zero(),
            deriv: L::zero(),
            integ: L::zero(),
            u_prev: L::zero(),
        }
    }
}

/// The non-finite rule: `+inf` unless the value and every gain are finite.
#[inline(always)]
fn finite_gains<L: Lane>(kp: L, kd: L, ki: L) -> L::Mask {
    let big = L::splat(f32::MAX);
    kp.abs().le(big) & kd.abs().le(big) & ki.abs().le(big)
}

/// A step's front half, from the state to the command: the error e, the output's fall
/// y[k-1] - y[k] (J's penalty) and the command u applied this step.
///
/// The lean loop (`simple`) takes e straight from the state, r - c . x in fused steps, and the
/// fall from the error's change (equal for a fixed r; see `pen_start` for k = 0), and folds
/// the PID sum into two fused steps: fewer operations and a shorter chain from the state to the
/// command, on which the loop's speed hangs. The general loop is the shader's, step for step.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn front<L: Lane, const N: usize, const SIMPLE: bool>(
    st: &Setup<L>,
    sc: &ScenarioParams,
    refs: &[f32],
    k: usize,
    (rv, sv): (L, L),
    kp: L,
    x: &[L; N],
    c: &mut Controller<L>,
    y_prev: &mut L,
) -> (L, L, L) {
    if SIMPLE {
        let mut e = rv;
        for i in (0..N).rev() {
            e = st.neg_c[i].mul_add(x[i], e);
        }
        let de = e - c.s_prev;
        c.s_prev = e;
        c.integ = st.kits.mul_add(e, c.integ);
        let u = kp
            .mul_add(e, st.kdg.mul_add(de, c.integ))
            .max(st.u_min)
            .min(st.u_max);
        // At k = 0 this is r, not the true fall 0: `pen_start` cancels it exactly.
        return (e, de, u);
    }
    let y = dot(&sc.c, x);
    let e = rv - y;
    let u = control(st, sc, refs, k, kp, e, sv - y, c);
    let fall = *y_prev - y;
    *y_prev = y;
    (e, fall, u)
}

/// The penalty sum's start. The lean loop's fall at k = 0 is e[0] - 0 = r exactly (x = 0), where
/// the output does not move: starting from -max(r, 0) cancels that term exactly (x + -x = 0)
/// instead of testing k on every step.
#[inline(always)]
fn pen_start<L: Lane, const SIMPLE: bool>(sc: &ScenarioParams, st: &Setup<L>) -> L {
    // Only J's falling-output penalty sums the fall.
    if SIMPLE && sc.window_start == 0 && sc.cost_kind != layout::COST_PAPER_NEG_ERROR {
        L::zero() - st.fixed.0.max(L::zero())
    } else {
        L::zero()
    }
}

/// One group over the whole horizon. Mirrors `evaluate_one` in the shader.
#[inline(always)]
fn group<L: Lane, const N: usize, const COST: u32, const SIMPLE: bool>(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: L,
    kd: L,
    ki: L,
    ring: &mut [f32],
) -> L {
    let st = setup(sc, kd, ki, ring);
    let zero = L::zero();
    let one = L::splat(1.0);
    let paper = COST == layout::COST_PAPER || COST == layout::COST_PAPER_NEG_ERROR;

    let mut x = [zero; N];
    let mut c = Controller::new();
    let mut u_b_prev = zero;
    let mut y_prev = zero;
    let mut acc_abs = zero;
    let mut acc_u2 = zero;
    let mut acc_pen = pen_start::<L, SIMPLE>(sc, &st);
    let mut acc_e2 = zero;
    let mut acc_kabs = zero;
    let never = L::splat(st.horizon as f32);
    let mut tu = never;
    // f32(k), counted in f32: exact below 2^24 > MAX_HORIZON, and no conversion per step.
    let mut kf = zero;
    // The power figure is the metrics loop's; here it is never touched.
    let mut no_power = zero;

    for k in 0..st.horizon {
        let (rv, sv, band) = if SIMPLE {
            st.fixed
        } else {
            reference(sc, refs, k, &st.fixed)
        };
        let (e, fall, u) =
            front::<L, N, SIMPLE>(&st, sc, refs, k, (rv, sv), kp, &x, &mut c, &mut y_prev);

        let ae = e.abs();
        if paper {
            tu = tu.min_where(kf, ae.lt(band));
        }
        if k >= sc.window_start as usize {
            match COST {
                layout::COST_PAPER => {
                    acc_abs = acc_abs + ae;
                    acc_u2 = u.mul_add(u, acc_u2);
                    acc_pen = acc_pen + fall.max(zero);
                }
                layout::COST_PAPER_NEG_ERROR => {
                    acc_abs = acc_abs + ae;
                    acc_u2 = u.mul_add(u, acc_u2);
                    acc_pen = acc_pen + (zero - e).max(zero);
                }
                layout::COST_IAE => acc_abs = acc_abs + ae,
                layout::COST_ISE => acc_e2 = e.mul_add(e, acc_e2),
                layout::COST_ITAE => acc_kabs = kf.mul_add(ae, acc_kabs),
                _ => {
                    acc_e2 = e.mul_add(e, acc_e2);
                    acc_u2 = u.mul_add(u, acc_u2);
                }
            }
        }
        advance::<L, N, SIMPLE, false>(
            &st,
            sc,
            refs,
            k,
            u,
            &mut x,
            &mut u_b_prev,
            &mut no_power,
            ring,
        );
        kf = kf + one;
    }

    let ts = sc.ts;
    let cost = match COST {
        layout::COST_PAPER | layout::COST_PAPER_NEG_ERROR => {
            let t_u = L::select(never, tu + L::splat(sc.tu_offset), tu.lt(never)) * L::splat(ts);
            L::splat(sc.w[0]) * acc_abs
                + L::splat(sc.w[1]) * acc_u2
                + L::splat(sc.w[3]) * acc_pen
                + L::splat(sc.w[2]) * t_u
        }
        layout::COST_IAE => L::splat(ts) * acc_abs,
        layout::COST_ISE => L::splat(ts) * acc_e2,
        layout::COST_ITAE => L::splat(ts * ts) * acc_kabs,
        _ => {
            let count = L::splat((st.horizon - sc.window_start as usize) as f32);
            let rms_e = (acc_e2 / count).sqrt();
            let rms_u = (acc_u2 / count).sqrt();
            rms_e + L::splat(sc.torque_weight) * rms_u
        }
    };
    let big = L::splat(f32::MAX);
    L::select(
        L::splat(NON_FINITE_COST),
        cost,
        cost.le(big) & finite_gains(kp, kd, ki),
    )
}

/// The MR damper (`controller::Actuator::apply`): the command within +-dmax where it opposes
/// the output rate w, else the off-state torque (-c) w.
#[inline(always)]
fn damper<L: Lane>(u: L, w: L, dmax: L, neg_off: L) -> L {
    let brake = (u * w).lt(L::zero());
    let lo = L::zero() - dmax;
    L::select(neg_off * w, u.max(lo).min(dmax), brake)
}

/// "Never happened" for the sample fields of [`StepMetrics`].
pub const NEVER: u32 = u32::MAX;

/// One individual's closed-loop figures on one scenario, from one pass over the horizon.
/// Keep in sync with `struct Metrics` in shaders/evaluate.wgsl (checked by a naga test).
///
/// The step figures follow python-control's `step_info` (rise 10-90 %, settling 2 %, overshoot
/// in percent) relative to the reference's final value, without interpolation. Every float is
/// `+inf` and every sample [`NEVER`] for non-finite gains; a float that is not finite is `+inf`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable, serde::Serialize)]
pub struct StepMetrics {
    /// The scenario's cost, bit for bit what [`evaluate`] returns.
    pub cost: f32,
    /// Ts sum |e| over the cost window.
    pub iae: f32,
    /// Ts sum e^2 over the cost window.
    pub ise: f32,
    /// Ts^2 sum k |e| over the cost window.
    pub itae: f32,
    /// J's w1, w2, w4 and w3 terms with the scenario's weights.
    pub j_error: f32,
    pub j_effort: f32,
    pub j_penalty: f32,
    pub j_rise: f32,
    /// Percent above the final reference value (0 if none).
    pub overshoot: f32,
    /// max |y|
    pub peak: f32,
    /// First sample in J's t_u band.
    pub tu_sample: u32,
    /// First sample at 10 % and at 90 % of the final reference value.
    pub rise_start: u32,
    pub rise_end: u32,
    /// First sample after which |y - r_final| < 2 % |r_final| for good; NEVER if the record ends
    /// outside the band.
    pub settling_sample: u32,
    /// max over samples of the actuator's torque times the output rate (both ends of each hold
    /// interval): never positive under the MR damper.
    pub max_power: f32,
    pub _pad: u32,
}

/// Every group in turn, as [`costs`], with the figures of [`StepMetrics`].
#[inline(always)]
fn all_metrics<L: Lane>(
    sc: &ScenarioParams,
    refs: &[f32],
    g: Gains,
    out: &mut [StepMetrics],
    s: &mut Scratch,
) {
    s.ring.resize(ring_len(sc.delay) * L::WIDTH, 0.0);
    for (c, o) in out.chunks_mut(L::WIDTH).enumerate() {
        let (kp, kd, ki) = g.group::<L>(c, o.len());
        let ring = &mut s.ring;
        macro_rules! by_order {
            ($s:literal) => {
                match sc.order {
                    1 => metrics_group::<L, 1, $s>(sc, refs, kp, kd, ki, ring),
                    2 => metrics_group::<L, 2, $s>(sc, refs, kp, kd, ki, ring),
                    3 => metrics_group::<L, 3, $s>(sc, refs, kp, kd, ki, ring),
                    _ => metrics_group::<L, 4, $s>(sc, refs, kp, kd, ki, ring),
                }
            };
        }
        // The same loop as `costs` runs, so the cost here is bit for bit the one there.
        let m = if simple(sc) {
            by_order!(true)
        } else {
            by_order!(false)
        };
        let n = o.len();
        o.copy_from_slice(&m[..n]);
    }
}

/// `group` with every sum accumulated and the step figures tracked. Mirrors `evaluate_one` with
/// `METRICS` in the shader; the cost arithmetic is `group`'s, operation for operation (the
/// figures read y = c . x, which the lean loop's cost never forms).
#[inline(always)]
fn metrics_group<L: Lane, const N: usize, const SIMPLE: bool>(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: L,
    kd: L,
    ki: L,
    ring: &mut [f32],
) -> [StepMetrics; MAX_WIDTH] {
    let st = setup(sc, kd, ki, ring);
    let zero = L::zero();
    let one = L::splat(1.0);
    let neg_error = sc.cost_kind == layout::COST_PAPER_NEG_ERROR;

    // Step figures relative to the reference's final value (python-control's step_info rules).
    let yf = sc.ref_amplitude;
    let sgn = L::splat(if yf >= 0.0 { 1.0 } else { -1.0 });
    let lo = L::splat(0.1 * yf);
    let hi = L::splat(0.9 * yf);
    let settle_band = L::splat(0.02 * yf.abs());
    let yfv = L::splat(yf);

    let mut x = [zero; N];
    let mut c = Controller::new();
    let mut u_b_prev = zero;
    let mut y_prev = zero;
    let mut acc_abs = zero;
    let mut acc_u2 = zero;
    let mut acc_pen = pen_start::<L, SIMPLE>(sc, &st);
    let mut acc_e2 = zero;
    let mut acc_kabs = zero;
    let never = L::splat(st.horizon as f32);
    let mut tu = never;
    // Sample indices as f32 (exact below 2^24); `never` stands for "not yet".
    let mut rise_start = never;
    let mut rise_end = never;
    let mut last_out = zero;
    let mut peak = zero;
    let mut y_os = L::splat(f32::NEG_INFINITY);
    let mut max_power = L::splat(f32::NEG_INFINITY);
    let mut kf = zero;

    for k in 0..st.horizon {
        let (rv, sv, band) = reference(sc, refs, k, &st.fixed);
        let y = dot(&sc.c, &x);
        let mut y_front = y_prev;
        let (e, fall, u) =
            front::<L, N, SIMPLE>(&st, sc, refs, k, (rv, sv), kp, &x, &mut c, &mut y_front);

        let ae = e.abs();
        tu = tu.min_where(kf, ae.lt(band));
        if k >= sc.window_start as usize {
            acc_abs = acc_abs + ae;
            acc_u2 = u.mul_add(u, acc_u2);
            acc_pen = if neg_error {
                acc_pen + (zero - e).max(zero)
            } else {
                acc_pen + fall.max(zero)
            };
            acc_e2 = e.mul_add(e, acc_e2);
            acc_kabs = kf.mul_add(ae, acc_kabs);
        }
        rise_start = rise_start.min_where(kf, (sgn * (y - lo)).ge(zero));
        rise_end = rise_end.min_where(kf, (sgn * (y - hi)).ge(zero));
        last_out = L::select(kf + one, last_out, (y - yfv).abs().lt(settle_band));
        peak = peak.max(y.abs());
        y_os = y_os.max(sgn * y);
        y_prev = y;
        advance::<L, N, SIMPLE, true>(
            &st,
            sc,
            refs,
            k,
            u,
            &mut x,
            &mut u_b_prev,
            &mut max_power,
            ring,
        );
        kf = kf + one;
    }

    let ts = sc.ts;
    let t_u = L::select(never, tu + L::splat(sc.tu_offset), tu.lt(never)) * L::splat(ts);
    let j_error = L::splat(sc.w[0]) * acc_abs;
    let j_effort = L::splat(sc.w[1]) * acc_u2;
    let j_penalty = L::splat(sc.w[3]) * acc_pen;
    let j_rise = L::splat(sc.w[2]) * t_u;
    let iae = L::splat(ts) * acc_abs;
    let ise = L::splat(ts) * acc_e2;
    let itae = L::splat(ts * ts) * acc_kabs;
    let cost = match sc.cost_kind {
        layout::COST_PAPER | layout::COST_PAPER_NEG_ERROR => {
            j_error + j_effort + j_penalty + j_rise
        }
        layout::COST_IAE => iae,
        layout::COST_ISE => ise,
        layout::COST_ITAE => itae,
        _ => {
            let count = L::splat((st.horizon - sc.window_start as usize) as f32);
            let rms_e = (acc_e2 / count).sqrt();
            let rms_u = (acc_u2 / count).sqrt();
            rms_e + L::splat(sc.torque_weight) * rms_u
        }
    };
    let dy = y_os.abs() - L::splat(yf.abs());
    let overshoot = L::select(zero, (L::splat(100.0) * dy / yfv).abs(), dy.gt(zero));

    let big = L::splat(f32::MAX);
    let fin = finite_gains(kp, kd, ki);
    let bad = L::splat(NON_FINITE_COST);
    let checked = |v: L| L::select(bad, v, v.le(big) & fin).to_array();
    let ok = L::select(zero, one, fin).to_array();
    let (cost, iae, ise, itae) = (checked(cost), checked(iae), checked(ise), checked(itae));
    let (j_error, j_effort, j_penalty, j_rise) = (
        checked(j_error),
        checked(j_effort),
        checked(j_penalty),
        checked(j_rise),
    );
    let (overshoot, peak, max_power) = (checked(overshoot), checked(peak), checked(max_power));
    let (tu, never) = (tu.to_array(), st.horizon as f32);
    let (rise_start, rise_end, last_out) = (
        rise_start.to_array(),
        rise_end.to_array(),
        last_out.to_array(),
    );
    let sample = |ok: bool, v: f32| if ok && v < never { v as u32 } else { NEVER };
    let mut out = [<StepMetrics as bytemuck::Zeroable>::zeroed(); MAX_WIDTH];
    for l in 0..L::WIDTH {
        let ok = ok[l] != 0.0;
        out[l] = StepMetrics {
            cost: cost[l],
            iae: iae[l],
            ise: ise[l],
            itae: itae[l],
            j_error: j_error[l],
            j_effort: j_effort[l],
            j_penalty: j_penalty[l],
            j_rise: j_rise[l],
            overshoot: overshoot[l],
            peak: peak[l],
            tu_sample: sample(ok, tu[l]),
            rise_start: sample(ok, rise_start[l]),
            rise_end: sample(ok, rise_end[l]),
            settling_sample: sample(ok, last_out[l]),
            max_power: max_power[l],
            _pad: 0,
        };
    }
    out
}
