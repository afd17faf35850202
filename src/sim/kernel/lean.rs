//! The lean loop's fast form: CPU only, with no counterpart in shaders/evaluate.wgsl.
//!
//! It is the lean branch of the twin's `evaluate_one` (evaluate.rs) operation for operation, with
//! less loop control, for the scenarios most runs are made of (the paper's among them): the
//! delay line is a linear buffer (the command of step k at slot d + 1 + k - k0, read back d
//! steps later at slot k - k0 + 1 and once more, as the older input, a step after that; one
//! pointer bump a step) whose last d + 1 commands move to its front every [`CHUNK`] steps; the cost window splits the horizon into two loops instead of a test a step;
//! the sample index comes from a table, not a counter; and symmetric limits clamp in one
//! instruction ([`Lane::clamp_symmetric`], the same value as max/min for every command that is
//! not NaN). The sums, the cost and the plant step are the twin's own functions.
//!
//! Its costs are the twin's bit for bit. tests/suite/kernel_parity.rs guards that: in
//! `lean_buffer_chunks_and_window_split_are_exact` (odd and long horizons, a delay longer than a
//! chunk, a late window) and `every_instruction_set_and_both_loops_agree` (every instruction set)
//! the cost pass runs this loop and the metrics pass runs the twin, and their costs must agree
//! bit for bit.

use super::evaluate::{
    DENSE, GENERAL, Sums, error_order, finish, is_finite, pen_start, plant_step,
};
use crate::sim::lanes::Lane;
use crate::sim::layout::{self, ScenarioParams};

/// Steps between moves of the delay buffer.
pub(super) const CHUNK: usize = 128;

/// Whether the fast form runs: the lean loop without an external drive, with symmetric limits
/// (the paper's +-10; others take the twin, which clamps in two instructions).
#[inline(always)]
pub(super) fn applies<const FORM: u8>(sc: &ScenarioParams) -> bool {
    FORM != GENERAL && sc.drive_len == 0 && sc.u_min == -sc.u_max
}

/// Slots of the delay buffer: d + 1 commands carried over, then one chunk.
pub(super) fn slots(sc: &ScenarioParams) -> usize {
    sc.delay as usize + 1 + CHUNK
}

/// What the steps read and never change, hoisted from the scenario.
struct LoopConstants<L> {
    horizon: usize,
    d: usize,
    u_min: L,
    kits: L,
    /// kp + kd' + ki Ts and -kd': the lean PID (`evaluate_one`).
    k_sum: L,
    neg_kdg: L,
    /// -c, for the error r - c . x, and the step's t_u band: scalars for `Lane::splat_each`.
    neg_c: [f32; 4],
    band: f32,
}

/// The cost of one group over the whole horizon: the twin's `evaluate_one` without metrics, bit
/// for bit. `buf` holds [`slots`] slots of `L::WIDTH` floats; `kf`, [`CHUNK`] floats, is the
/// table of one chunk's sample indices.
#[inline(always)]
pub(super) fn evaluate_one<L: Lane, const N: usize, const COST: u32, const FORM: u8>(
    sc: &ScenarioParams,
    kp: L,
    kd: L,
    ki: L,
    buf: &mut [f32],
    kf: &mut [f32],
) -> L {
    let kdg = kd * L::splat(sc.d_gain);
    let kits = ki * L::splat(sc.ts);
    let lc = LoopConstants {
        horizon: sc.horizon as usize,
        d: sc.delay as usize,
        u_min: L::splat(sc.u_min),
        kits,
        k_sum: kp + kdg + kits,
        neg_kdg: L::zero() - kdg,
        neg_c: sc.c.map(|v| -v),
        band: sc.band * sc.ref_amplitude.abs(),
    };
    let w = L::WIDTH;
    let d = lc.d;
    debug_assert!(buf.len() >= (d + 1 + CHUNK) * w);
    // Only the first d + 1 slots are read before they are written: the inputs before time 0.
    // (Zeroing the whole buffer, 16 KiB a group, took a tenth of the time at P = 100.)
    buf[..(d + 1) * w].fill(0.0);
    let mut lp = LeanLoop {
        x: [L::zero(); N],
        s_prev: L::zero(),
        integ: L::zero(),
        q: L::zero(),
        sums: Sums::new(pen_start::<L, FORM>(sc)),
        tu: L::splat(lc.horizon as f32),
    };
    debug_assert_eq!(kf.len(), CHUNK);
    let window = sc.window_start as usize;
    let mut k0 = 0;
    while k0 < lc.horizon {
        let end = (k0 + CHUNK).min(lc.horizon);
        let split = window.clamp(k0, end);
        // The chunk's sample indices as f32 (exact below 2^24 > MAX_HORIZON), which the steps
        // read as broadcast loads; one chunk's worth, so the table does not grow with P.
        for (j, v) in kf.iter_mut().enumerate() {
            *v = (k0 + j) as f32;
        }
        lp.span::<COST, FORM, false>(&lc, sc, k0, k0..split, buf, kf);
        lp.span::<COST, FORM, true>(&lc, sc, k0, split..end, buf, kf);
        if end < lc.horizon {
            // The last d + 1 commands are the next chunk's u[k - d - 1] and u[k - d] for its
            // first steps.
            buf.copy_within(CHUNK * w..(CHUNK + d + 1) * w, 0);
        }
        k0 = end;
    }
    let finite_gains = is_finite(kp) & is_finite(kd) & is_finite(ki);
    finish(sc, COST, &lp.sums, lp.tu, finite_gains)
}

/// The state the loop carries from step to step: the plant state, the lean PID's memory (the
/// last error, the integral, and q = I - kd' e of the last step), the cost's sums and t_u's
/// first in-band sample. The delay line's older output u[k - d - 1] is read back from the buffer
/// rather than carried: with every carried value two AVX2 registers, one fewer is what keeps the
/// plant state out of stack slots on the loop's critical chain.
struct LeanLoop<L, const N: usize> {
    x: [L; N],
    s_prev: L,
    integ: L,
    q: L,
    sums: Sums<L>,
    tu: L,
}

impl<L: Lane, const N: usize> LeanLoop<L, N> {
    /// Steps `ks` of the chunk starting at `k0`, whose sample indices are `kf`; `ACC`: inside the
    /// cost window.
    #[inline(always)]
    fn span<const COST: u32, const FORM: u8, const ACC: bool>(
        &mut self,
        lc: &LoopConstants<L>,
        sc: &ScenarioParams,
        k0: usize,
        ks: std::ops::Range<usize>,
        buf: &mut [f32],
        kf: &[f32],
    ) {
        let mut j = ks.start - k0;
        let end = ks.end - k0;
        debug_assert!(end <= kf.len());
        // SAFETY (the index reads below): j < end <= kf.len().
        if L::WIDTH >= 32 {
            // AVX-512's 32 registers hold two steps' values: two steps an iteration, and the
            // register allocator alternates the carried values between two sets of registers
            // instead of copying them back every step.
            while j + 2 <= end {
                self.step::<COST, FORM, ACC>(lc, sc, j, buf, unsafe { *kf.get_unchecked(j) });
                let k1 = unsafe { *kf.get_unchecked(j + 1) };
                self.step::<COST, FORM, ACC>(lc, sc, j + 1, buf, k1);
                j += 2;
            }
        }
        // With AVX2's 16, unrolled steps spilled the plant state to the stack, on the loop's
        // critical chain (a fifth of the throughput lost on an EPYC).
        while j < end {
            self.step::<COST, FORM, ACC>(lc, sc, j, buf, unsafe { *kf.get_unchecked(j) });
            j += 1;
        }
    }

    /// Step j of the chunk, sample index `kf`: the lean branch of `evaluate_one`.
    #[inline(always)]
    fn step<const COST: u32, const FORM: u8, const ACC: bool>(
        &mut self,
        lc: &LoopConstants<L>,
        sc: &ScenarioParams,
        j: usize,
        buf: &mut [f32],
        kf: f32,
    ) {
        let w = L::WIDTH;
        let d = lc.d;
        let paper = COST == layout::COST_PAPER || COST == layout::COST_PAPER_NEG_ERROR;
        let kf = L::splat(kf);
        let r = L::splat_each(&sc.ref_amplitude);
        let e = if FORM == DENSE {
            error_order(&lc.neg_c, &self.x, r)
        } else {
            // The cascade's output is its first state, scaled.
            L::splat_each(&lc.neg_c[0]).mul_add(self.x[0], r)
        };
        let de = e - self.s_prev;
        self.s_prev = e;
        self.integ = lc.kits.mul_add(e, self.integ);
        let u = lc
            .k_sum
            .mul_add(e, self.q)
            .clamp_symmetric(lc.u_min, L::splat_each(&sc.u_max));
        self.q = lc.neg_kdg.mul_add(e, self.integ);
        let ae = e.abs();
        if paper {
            self.tu = self.tu.min_where(kf, ae.lt(L::splat_each(&lc.band)));
        }
        if ACC {
            self.sums.add::<false>(COST, e, ae, u, de, kf);
        }
        debug_assert!((d + j + 2) * w <= buf.len());
        // SAFETY: j < CHUNK, and the buffer holds d + 1 + CHUNK slots of w floats.
        let (u_a, u_b) = unsafe {
            let base = buf.as_mut_ptr();
            u.store(std::slice::from_raw_parts_mut(base.add((d + 1 + j) * w), w));
            (
                L::load(std::slice::from_raw_parts(base.add(j * w), w), 0.0),
                L::load(std::slice::from_raw_parts(base.add((j + 1) * w), w), 0.0),
            )
        };
        plant_step::<L, N, FORM>(sc, &mut self.x, u_a, u_b);
    }
}
