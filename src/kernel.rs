//! The f32 closed-loop kernel: twin of `shaders/evaluate.wgsl`, written in shader style on purpose
//! (same loop shape, same operation order), with a group of [`LANES`] individuals in place of one
//! invocation. Keep the two in step; the parity tests compare them.
//!
//! The inner loop uses only + - * /, min/max, select and a ring buffer of past inputs, so the
//! shader can mirror it exactly. No fused multiply-add on either side.
#![allow(clippy::needless_range_loop)] // index loops mirror the WGSL

use crate::lanes::{LANES, V};
use crate::layout::{self, NON_FINITE_COST, ScenarioParams};

/// Ring length for delay `d`: the step reads u[k-d] and u[k-d-1].
pub fn ring_len(delay: u32) -> usize {
    (delay as usize + 2).next_power_of_two()
}

/// Scratch a thread reuses across groups.
#[derive(Default)]
pub struct Scratch {
    ring: Vec<V>,
}

/// Evaluates `kp.len()` individuals on one scenario; `out[i]` is individual i's cost.
/// Costs that are not finite (NaN gains, overflow) are `+inf`.
#[multiversion::multiversion(targets(
    "x86_64+avx512f+avx512bw+avx512vl+avx512dq",
    "x86_64+avx2+fma",
    "aarch64+neon"
))]
pub fn evaluate(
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
    let rl = ring_len(sc.delay);
    scratch.ring.resize(rl, V::zero());
    let mut start = 0;
    while start < n {
        let len = LANES.min(n - start);
        let mut g = [V::zero(); 3];
        for l in 0..len {
            g[0].0[l] = kp[start + l];
            g[1].0[l] = kd[start + l];
            g[2].0[l] = ki[start + l];
        }
        let cost = dispatch(sc, refs, g[0], g[1], g[2], &mut scratch.ring);
        out[start..start + len].copy_from_slice(&cost.0[..len]);
        start += len;
    }
}

#[inline(always)]
fn dispatch(sc: &ScenarioParams, refs: &[f32], kp: V, kd: V, ki: V, ring: &mut [V]) -> V {
    // Order and cost are compile-time so the common case carries no dead arithmetic; the loop
    // order and anti-windup mode are loop-invariant branches.
    macro_rules! by_cost {
        ($n:literal) => {
            match sc.cost_kind {
                layout::COST_PAPER => {
                    group::<$n, { layout::COST_PAPER }>(sc, refs, kp, kd, ki, ring)
                }
                layout::COST_PAPER_NEG_ERROR => {
                    group::<$n, { layout::COST_PAPER_NEG_ERROR }>(sc, refs, kp, kd, ki, ring)
                }
                layout::COST_IAE => group::<$n, { layout::COST_IAE }>(sc, refs, kp, kd, ki, ring),
                layout::COST_ISE => group::<$n, { layout::COST_ISE }>(sc, refs, kp, kd, ki, ring),
                layout::COST_ITAE => group::<$n, { layout::COST_ITAE }>(sc, refs, kp, kd, ki, ring),
                _ => group::<$n, { layout::COST_TRACKING }>(sc, refs, kp, kd, ki, ring),
            }
        };
    }
    match sc.order {
        1 => by_cost!(1),
        2 => by_cost!(2),
        3 => by_cost!(3),
        _ => by_cost!(4),
    }
}

/// One group over the whole horizon. Mirrors `evaluate_one` in the shader.
#[inline(always)]
fn group<const N: usize, const COST: u32>(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: V,
    kd: V,
    ki: V,
    ring: &mut [V],
) -> V {
    let horizon = sc.horizon as usize;
    let d = sc.delay as usize;
    let mask = ring.len() - 1;
    for slot in ring.iter_mut() {
        *slot = V::zero();
    }
    let ts = sc.ts;
    let u_min = V::splat(sc.u_min);
    let u_max = V::splat(sc.u_max);
    let zero = V::zero();
    let kdg = kd * V::splat(sc.d_gain);
    let kits = ki * V::splat(ts);
    let d_alpha = V::splat(sc.d_alpha);
    let kb_ts = V::splat(sc.kb_ts);
    let liu = sc.flags & layout::FLAG_LIU != 0;
    let mr = sc.actuator == layout::ACTUATOR_MR_DAMPER;
    let dmax = V::splat(sc.damper_max);
    let neg_off = V::splat(-sc.damper_off);
    let paper = COST == layout::COST_PAPER || COST == layout::COST_PAPER_NEG_ERROR;

    let mut x = [zero; N];
    let mut s_prev = zero;
    let mut deriv = zero;
    let mut integ = zero;
    let mut u_prev = zero;
    let mut y_prev = zero;
    let mut acc_abs = zero;
    let mut acc_u2 = zero;
    let mut acc_pen = zero;
    let mut acc_e2 = zero;
    let mut acc_kabs = zero;
    let never = V::splat(horizon as f32);
    let mut tu = never;

    for k in 0..horizon {
        let r = if sc.ref_len == 0 {
            sc.ref_amplitude
        } else {
            refs[sc.ref_offset as usize + k.min(sc.ref_len as usize - 1)]
        };
        let rv = V::splat(r);
        let mut y = V::splat(sc.c[0]) * x[0];
        for i in 1..N {
            y = y + V::splat(sc.c[i]) * x[i];
        }
        let e = rv - y;
        let s = V::splat(sc.beta * r) - y;
        deriv = d_alpha * deriv + kdg * (s - s_prev);
        s_prev = s;
        let integ_new = integ + kits * e;
        let u_ff = if sc.ff_len == 0 {
            0.0
        } else {
            refs[sc.ff_offset as usize + k.min(sc.ff_len as usize - 1)]
        };
        let v = kp * e + deriv + integ_new + V::splat(u_ff);
        let u_c = v.max(u_min).min(u_max);
        integ = match sc.anti_windup {
            layout::AW_NONE => integ_new,
            layout::AW_CLAMPING => {
                let winding = v.gt(u_max).and(e.gt(zero)).or(v.lt(u_min).and(e.lt(zero)));
                V::select(integ_new, integ, winding)
            }
            _ => integ_new + kb_ts * (u_c - v),
        };
        let u = if liu { u_prev } else { u_c };
        u_prev = u_c;

        let ae = e.abs();
        if paper {
            let in_band = ae.lt(V::splat(sc.band * r.abs()));
            tu = tu.min(V::select(never, V::splat(k as f32), in_band));
        }
        if k >= sc.window_start as usize {
            match COST {
                layout::COST_PAPER => {
                    acc_abs = acc_abs + ae;
                    acc_u2 = acc_u2 + u * u;
                    acc_pen = acc_pen + (y_prev - y).max(zero);
                }
                layout::COST_PAPER_NEG_ERROR => {
                    acc_abs = acc_abs + ae;
                    acc_u2 = acc_u2 + u * u;
                    acc_pen = acc_pen + (-e).max(zero);
                }
                layout::COST_IAE => acc_abs = acc_abs + ae,
                layout::COST_ISE => acc_e2 = acc_e2 + e * e,
                layout::COST_ITAE => acc_kabs = acc_kabs + V::splat(k as f32) * ae,
                _ => {
                    acc_e2 = acc_e2 + e * e;
                    acc_u2 = acc_u2 + u * u;
                }
            }
        }
        y_prev = y;

        ring[k & mask] = u;
        let mut u_b = ring[k.wrapping_sub(d) & mask];
        let mut u_a = ring[k.wrapping_sub(d + 1) & mask];
        if mr {
            let mut w = V::splat(sc.cv[0]) * x[0];
            for i in 1..N {
                w = w + V::splat(sc.cv[i]) * x[i];
            }
            u_b = damper(u_b, w, dmax, neg_off);
            u_a = damper(u_a, w, dmax, neg_off);
        }
        let mut xn = [zero; N];
        for i in 0..N {
            let mut acc = V::splat(sc.phi[i][0]) * x[0];
            for j in 1..N {
                acc = acc + V::splat(sc.phi[i][j]) * x[j];
            }
            xn[i] = acc + V::splat(sc.gamma_a[i]) * u_a + V::splat(sc.gamma_b[i]) * u_b;
        }
        x = xn;
    }

    let cost = match COST {
        layout::COST_PAPER | layout::COST_PAPER_NEG_ERROR => {
            let t_u = V::select(never, tu + sc.tu_offset, tu.lt(never)) * V::splat(ts);
            V::splat(sc.w[0]) * acc_abs
                + V::splat(sc.w[1]) * acc_u2
                + V::splat(sc.w[3]) * acc_pen
                + V::splat(sc.w[2]) * t_u
        }
        layout::COST_IAE => V::splat(ts) * acc_abs,
        layout::COST_ISE => V::splat(ts) * acc_e2,
        layout::COST_ITAE => V::splat(ts * ts) * acc_kabs,
        _ => {
            let count = V::splat((horizon - sc.window_start as usize) as f32);
            let rms_e = (acc_e2 / count).sqrt();
            let rms_u = (acc_u2 / count).sqrt();
            rms_e + V::splat(sc.torque_weight) * rms_u
        }
    };
    let big = V::splat(f32::MAX);
    let finite_gains = kp.abs().le(big).and(kd.abs().le(big)).and(ki.abs().le(big));
    V::select(
        V::splat(NON_FINITE_COST),
        cost,
        cost.le(big).and(finite_gains),
    )
}

/// The MR damper (`controller::Actuator::apply`): the command within +-dmax where it opposes
/// the output rate w, else the off-state torque (-c) w.
#[inline(always)]
fn damper(u: V, w: V, dmax: V, neg_off: V) -> V {
    let brake = (u * w).lt(V::zero());
    let lo = V::zero() - dmax;
    V::select(neg_off * w, u.max(lo).min(dmax), brake)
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
    pub _pad: [u32; 2],
}

/// Like [`evaluate`], with every figure of [`StepMetrics`] per individual. The metrics twin of
/// the shader's `METRICS` specialisation; `out[i].cost` equals `evaluate`'s `out[i]` exactly.
pub fn metrics(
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
    let rl = ring_len(sc.delay);
    scratch.ring.resize(rl, V::zero());
    let mut start = 0;
    while start < n {
        let len = LANES.min(n - start);
        let mut g = [V::zero(); 3];
        for l in 0..len {
            g[0].0[l] = kp[start + l];
            g[1].0[l] = kd[start + l];
            g[2].0[l] = ki[start + l];
        }
        let m = match sc.order {
            1 => metrics_group::<1>(sc, refs, g[0], g[1], g[2], &mut scratch.ring),
            2 => metrics_group::<2>(sc, refs, g[0], g[1], g[2], &mut scratch.ring),
            3 => metrics_group::<3>(sc, refs, g[0], g[1], g[2], &mut scratch.ring),
            _ => metrics_group::<4>(sc, refs, g[0], g[1], g[2], &mut scratch.ring),
        };
        out[start..start + len].copy_from_slice(&m[..len]);
        start += len;
    }
}

/// `group` with every sum accumulated and the step figures tracked. Mirrors `run` with
/// `METRICS` in the shader; the cost arithmetic is `group`'s, operation for operation.
fn metrics_group<const N: usize>(
    sc: &ScenarioParams,
    refs: &[f32],
    kp: V,
    kd: V,
    ki: V,
    ring: &mut [V],
) -> [StepMetrics; LANES] {
    let horizon = sc.horizon as usize;
    let d = sc.delay as usize;
    let mask = ring.len() - 1;
    for slot in ring.iter_mut() {
        *slot = V::zero();
    }
    let ts = sc.ts;
    let u_min = V::splat(sc.u_min);
    let u_max = V::splat(sc.u_max);
    let zero = V::zero();
    let kdg = kd * V::splat(sc.d_gain);
    let kits = ki * V::splat(ts);
    let d_alpha = V::splat(sc.d_alpha);
    let kb_ts = V::splat(sc.kb_ts);
    let liu = sc.flags & layout::FLAG_LIU != 0;
    let mr = sc.actuator == layout::ACTUATOR_MR_DAMPER;
    let dmax = V::splat(sc.damper_max);
    let neg_off = V::splat(-sc.damper_off);
    let neg_error = sc.cost_kind == layout::COST_PAPER_NEG_ERROR;

    let yf = sc.ref_amplitude;
    let sgn = V::splat(if yf >= 0.0 { 1.0 } else { -1.0 });
    let lo = V::splat(0.1 * yf);
    let hi = V::splat(0.9 * yf);
    let settle_band = V::splat(0.02 * yf.abs());
    let yfv = V::splat(yf);

    let mut x = [zero; N];
    let mut s_prev = zero;
    let mut deriv = zero;
    let mut integ = zero;
    let mut u_prev = zero;
    let mut y_prev = zero;
    let mut acc_abs = zero;
    let mut acc_u2 = zero;
    let mut acc_pen = zero;
    let mut acc_e2 = zero;
    let mut acc_kabs = zero;
    let never = V::splat(horizon as f32);
    let mut tu = never;
    let mut rise_start = [NEVER; LANES];
    let mut rise_end = [NEVER; LANES];
    let mut last_out = [0u32; LANES];
    let mut peak = zero;
    let mut y_os = V::splat(f32::NEG_INFINITY);

    for k in 0..horizon {
        let r = if sc.ref_len == 0 {
            sc.ref_amplitude
        } else {
            refs[sc.ref_offset as usize + k.min(sc.ref_len as usize - 1)]
        };
        let rv = V::splat(r);
        let mut y = V::splat(sc.c[0]) * x[0];
        for i in 1..N {
            y = y + V::splat(sc.c[i]) * x[i];
        }
        let e = rv - y;
        let s = V::splat(sc.beta * r) - y;
        deriv = d_alpha * deriv + kdg * (s - s_prev);
        s_prev = s;
        let integ_new = integ + kits * e;
        let u_ff = if sc.ff_len == 0 {
            0.0
        } else {
            refs[sc.ff_offset as usize + k.min(sc.ff_len as usize - 1)]
        };
        let v = kp * e + deriv + integ_new + V::splat(u_ff);
        let u_c = v.max(u_min).min(u_max);
        integ = match sc.anti_windup {
            layout::AW_NONE => integ_new,
            layout::AW_CLAMPING => {
                let winding = v.gt(u_max).and(e.gt(zero)).or(v.lt(u_min).and(e.lt(zero)));
                V::select(integ_new, integ, winding)
            }
            _ => integ_new + kb_ts * (u_c - v),
        };
        let u = if liu { u_prev } else { u_c };
        u_prev = u_c;

        let ae = e.abs();
        let in_band = ae.lt(V::splat(sc.band * r.abs()));
        tu = tu.min(V::select(never, V::splat(k as f32), in_band));
        if k >= sc.window_start as usize {
            acc_abs = acc_abs + ae;
            acc_u2 = acc_u2 + u * u;
            acc_pen = if neg_error {
                acc_pen + (-e).max(zero)
            } else {
                acc_pen + (y_prev - y).max(zero)
            };
            acc_e2 = acc_e2 + e * e;
            acc_kabs = acc_kabs + V::splat(k as f32) * ae;
        }
        for l in 0..LANES {
            let (yl, sl) = (y.0[l], sgn.0[l]);
            if sl * (yl - lo.0[l]) >= 0.0 {
                rise_start[l] = rise_start[l].min(k as u32);
            }
            if sl * (yl - hi.0[l]) >= 0.0 {
                rise_end[l] = rise_end[l].min(k as u32);
            }
            if !((yl - yf).abs() < settle_band.0[l]) {
                last_out[l] = k as u32 + 1;
            }
        }
        peak = peak.max(y.abs());
        y_os = y_os.max(sgn * y);
        y_prev = y;

        ring[k & mask] = u;
        let mut u_b = ring[k.wrapping_sub(d) & mask];
        let mut u_a = ring[k.wrapping_sub(d + 1) & mask];
        if mr {
            let mut w = V::splat(sc.cv[0]) * x[0];
            for i in 1..N {
                w = w + V::splat(sc.cv[i]) * x[i];
            }
            u_b = damper(u_b, w, dmax, neg_off);
            u_a = damper(u_a, w, dmax, neg_off);
        }
        let mut xn = [zero; N];
        for i in 0..N {
            let mut acc = V::splat(sc.phi[i][0]) * x[0];
            for j in 1..N {
                acc = acc + V::splat(sc.phi[i][j]) * x[j];
            }
            xn[i] = acc + V::splat(sc.gamma_a[i]) * u_a + V::splat(sc.gamma_b[i]) * u_b;
        }
        x = xn;
    }

    let t_u = V::select(never, tu + sc.tu_offset, tu.lt(never)) * V::splat(ts);
    let j_error = V::splat(sc.w[0]) * acc_abs;
    let j_effort = V::splat(sc.w[1]) * acc_u2;
    let j_penalty = V::splat(sc.w[3]) * acc_pen;
    let j_rise = V::splat(sc.w[2]) * t_u;
    let iae = V::splat(ts) * acc_abs;
    let ise = V::splat(ts) * acc_e2;
    let itae = V::splat(ts * ts) * acc_kabs;
    let cost = match sc.cost_kind {
        layout::COST_PAPER | layout::COST_PAPER_NEG_ERROR => {
            j_error + j_effort + j_penalty + j_rise
        }
        layout::COST_IAE => iae,
        layout::COST_ISE => ise,
        layout::COST_ITAE => itae,
        _ => {
            let count = V::splat((horizon - sc.window_start as usize) as f32);
            let rms_e = (acc_e2 / count).sqrt();
            let rms_u = (acc_u2 / count).sqrt();
            rms_e + V::splat(sc.torque_weight) * rms_u
        }
    };
    let dy = y_os.abs() - V::splat(yf.abs());
    let overshoot = V::select(zero, (V::splat(100.0) * dy / yfv).abs(), dy.gt(zero));

    let big = V::splat(f32::MAX);
    let finite_gains = kp.abs().le(big).and(kd.abs().le(big)).and(ki.abs().le(big));
    let bad = V::splat(NON_FINITE_COST);
    let checked = |v: V| V::select(bad, v, v.le(big).and(finite_gains));
    let (cost, iae, ise, itae) = (checked(cost), checked(iae), checked(ise), checked(itae));
    let (j_error, j_effort, j_penalty, j_rise) = (
        checked(j_error),
        checked(j_effort),
        checked(j_penalty),
        checked(j_rise),
    );
    let (overshoot, peak) = (checked(overshoot), checked(peak));
    let mut out = [<StepMetrics as bytemuck::Zeroable>::zeroed(); LANES];
    for l in 0..LANES {
        let ok = finite_gains.test(l);
        out[l] = StepMetrics {
            cost: cost.0[l],
            iae: iae.0[l],
            ise: ise.0[l],
            itae: itae.0[l],
            j_error: j_error.0[l],
            j_effort: j_effort.0[l],
            j_penalty: j_penalty.0[l],
            j_rise: j_rise.0[l],
            overshoot: overshoot.0[l],
            peak: peak.0[l],
            tu_sample: if ok && tu.0[l] < never.0[l] {
                tu.0[l] as u32
            } else {
                NEVER
            },
            rise_start: if ok { rise_start[l] } else { NEVER },
            rise_end: if ok { rise_end[l] } else { NEVER },
            settling_sample: if ok && (last_out[l] as usize) < horizon {
                last_out[l]
            } else {
                NEVER
            },
            _pad: [0; 2],
        };
    }
    out
}
