//! Data shared bit for bit by the host, the f32 CPU kernel and the WGSL shader: every
//! `#[repr(C)]` struct the shader reads or writes, the codes in its fields, and the conversion of
//! a [`Scenario`] into the struct the kernels read ([`ScenarioParams::new`]).
//!
//! Keep in sync with shaders/evaluate.wgsl: [`ScenarioParams`] is `struct Scenario`,
//! [`StepMetrics`] is `struct Metrics`, [`DispatchParams`] is `struct Params`, and each constant
//! here is the shader's of the same name. Only u32/f32 scalars and 4-wide groups (vec4 on the
//! WGSL side, each at a 16-byte offset); no vec3. tests/suite/shader_layout.rs parses the WGSL
//! with naga and checks every size and member offset, and every shared constant, against this
//! file.

use bytemuck::{Pod, Zeroable};

use crate::control::controller::{Actuator, AntiWindup, LoopOrder};
use crate::control::objective::{ObjectiveKind, Penalty};
use crate::plant::cascade::{Cascade, cascade};
use crate::sim::scenario::{Scenario, Setpoint};

pub const FLAG_LIU: u32 = 1;
/// Set by [`ScenarioParams::with_lean_flag`]: the scenario may run the lean loop (see there).
pub const FLAG_LEAN: u32 = 2;
/// Set with [`FLAG_LEAN`] when the plant fields hold the cascade form ([`crate::plant::cascade`]):
/// `phi` bidiagonal with the poles on the diagonal and ones above it, `gamma_a` zero,
/// `gamma_b` the cascade's beta (the last exactly 1), `c` = (gain, 0, ..), `cv` the rate row in
/// those coordinates.
pub const FLAG_CASCADE: u32 = 4;
/// With [`FLAG_CASCADE`]: the last cascade state is the delay line's (its pole is 0).
pub const FLAG_DELAY_STATE: u32 = 8;

pub const ACTUATOR_IDEAL: u32 = 0;
pub const ACTUATOR_MR_DAMPER: u32 = 1;

pub const AW_NONE: u32 = 0;
pub const AW_CLAMPING: u32 = 1;
pub const AW_BACK_CALCULATION: u32 = 2;

pub const COST_PAPER: u32 = 0;
pub const COST_PAPER_NEG_ERROR: u32 = 1;
pub const COST_IAE: u32 = 2;
pub const COST_ISE: u32 = 3;
pub const COST_ITAE: u32 = 4;
pub const COST_TRACKING: u32 = 5;

/// One scenario as the kernels see it (all f32, discretised on the host in f64). 256 bytes.
/// Keep in sync with `struct Scenario` in shaders/evaluate.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct ScenarioParams {
    /// Phi by rows, zero-padded to 4x4. WGSL: `array<vec4<f32>, 4>`.
    pub phi: [[f32; 4]; 4],
    pub gamma_a: [f32; 4],
    pub gamma_b: [f32; 4],
    pub c: [f32; 4],
    /// Paper weights (w1, w2, w3, w4), w1, w2, w4 already multiplied by Ts for the integral reading.
    pub w: [f32; 4],
    /// Row vector giving the output's time derivative from the state (C A), for the damper.
    pub cv: [f32; 4],
    pub order: u32,
    /// Whole samples of delay d.
    pub delay: u32,
    pub horizon: u32,
    pub flags: u32,
    pub anti_windup: u32,
    pub cost_kind: u32,
    pub window_start: u32,
    /// Start of this scenario's samples in the reference buffer.
    pub ref_offset: u32,
    /// 0: a step of `ref_amplitude`; else the number of reference samples.
    pub ref_len: u32,
    /// Start of the feedforward torque samples in the reference buffer.
    pub ff_offset: u32,
    /// 0: no feedforward; else the number of feedforward samples (held past the end).
    pub ff_len: u32,
    /// ACTUATOR_IDEAL or ACTUATOR_MR_DAMPER.
    pub actuator: u32,
    pub ts: f32,
    pub u_min: f32,
    pub u_max: f32,
    pub ref_amplitude: f32,
    /// Derivative setpoint weight: 1 on error, 0 on measurement.
    pub beta: f32,
    /// Derivative filter: D = d_alpha D + kd d_gain (s - s_prev).
    pub d_alpha: f32,
    pub d_gain: f32,
    /// Back-calculation gain times Ts.
    pub kb_ts: f32,
    pub band: f32,
    /// 0, or 1 for a 1-based t_u.
    pub tu_offset: f32,
    pub torque_weight: f32,
    /// Weight of this scenario in a weighted-sum reduction.
    pub weight: f32,
    /// MR damper: largest braking torque.
    pub damper_max: f32,
    /// MR damper: off-state viscous coefficient (torque per unit output rate).
    pub damper_off: f32,
    /// Start of the external drive torque samples in the reference buffer.
    pub drive_offset: u32,
    /// 0: no drive; else the number of drive samples (held past the end). Added to the torque
    /// after the actuator, so an MR damper does not constrain it.
    pub drive_len: u32,
}

/// Cost recorded for an individual whose run is not finite (NaN gains, overflow): +inf on
/// every path.
pub const NON_FINITE_COST: f32 = f32::INFINITY;

impl ScenarioParams {
    /// The f32 description of `sc` the CPU kernel and the shader read. `ref_offset` is where
    /// `sc`'s samples ([`reference_samples`]) start in the shared sample buffer; `weight` is its
    /// weight in a weighted-sum reduction.
    pub fn new(sc: &Scenario, ref_offset: u32, weight: f32) -> ScenarioParams {
        let p = &sc.plant;
        let n = p.order();
        let ts = p.ts;
        let c = &sc.controller;
        let o = &sc.objective;
        let mut sp: ScenarioParams = Zeroable::zeroed();
        for i in 0..n {
            for j in 0..n {
                sp.phi[i][j] = p.phi[(i, j)] as f32;
            }
            sp.gamma_a[i] = p.gamma_a[i] as f32;
            sp.gamma_b[i] = p.gamma_b[i] as f32;
            sp.c[i] = p.c[i] as f32;
        }
        sp.order = n as u32;
        sp.delay = p.d as u32;
        sp.horizon = sc.horizon as u32;
        if c.loop_order == LoopOrder::Liu {
            sp.flags |= FLAG_LIU;
        }
        sp.anti_windup = match c.anti_windup {
            AntiWindup::None => AW_NONE,
            AntiWindup::Clamping => AW_CLAMPING,
            AntiWindup::BackCalculation => AW_BACK_CALCULATION,
        };
        sp.cost_kind = match (o.kind, o.penalty) {
            (ObjectiveKind::Paper, Penalty::FallingOutput) => COST_PAPER,
            (ObjectiveKind::Paper, Penalty::NegativeError) => COST_PAPER_NEG_ERROR,
            (ObjectiveKind::Iae, _) => COST_IAE,
            (ObjectiveKind::Ise, _) => COST_ISE,
            (ObjectiveKind::Itae, _) => COST_ITAE,
            (ObjectiveKind::Tracking, _) => COST_TRACKING,
        };
        sp.window_start = o.window_start as u32;
        sp.ref_offset = ref_offset;
        sp.ref_len = match &sc.setpoint {
            Setpoint::Step { .. } => 0,
            Setpoint::Samples(s) => s.len() as u32,
        };
        sp.ff_offset = ref_offset + sp.ref_len;
        sp.ff_len = sc.feedforward.len() as u32;
        sp.drive_offset = sp.ff_offset + sp.ff_len;
        sp.drive_len = sc.drive.len() as u32;
        match c.actuator {
            Actuator::Ideal => sp.actuator = ACTUATOR_IDEAL,
            Actuator::MrDamper {
                damper_max,
                damper_off,
            } => {
                sp.actuator = ACTUATOR_MR_DAMPER;
                sp.damper_max = damper_max as f32;
                sp.damper_off = damper_off as f32;
            }
        }
        let cv = p.c.transpose() * &p.a_continuous;
        for i in 0..n {
            sp.cv[i] = cv[i] as f32;
        }
        sp.ts = ts as f32;
        sp.u_min = c.u_min as f32;
        sp.u_max = c.u_max as f32;
        sp.ref_amplitude = sc.setpoint.final_value() as f32;
        sp.beta = c.beta() as f32;
        sp.d_alpha = (c.filter_tf / (c.filter_tf + ts)) as f32;
        sp.d_gain = (1.0 / (c.filter_tf + ts)) as f32;
        sp.kb_ts = (c.back_calc_gain * ts) as f32;
        let w = o.weights;
        let scale = if o.integral { ts } else { 1.0 };
        sp.w = [
            (scale * w.w1) as f32,
            (scale * w.w2) as f32,
            w.w3 as f32,
            (scale * w.w4) as f32,
        ];
        sp.band = o.band as f32;
        sp.tu_offset = if o.tu_one_based { 1.0 } else { 0.0 };
        sp.torque_weight = o.torque_weight as f32;
        sp.weight = weight;
        let sp = sp.with_lean_flag();
        match cascade(p) {
            Some(cs) if sp.flags & FLAG_LEAN != 0 => sp.with_cascade(&cs),
            _ => sp,
        }
    }

    /// Sets or clears [`FLAG_LEAN`] from the other fields. The lean loop (the `lean` branch of
    /// `evaluate_one` in src/sim/kernel/evaluate.rs and in the shader) leaves out arithmetic that changes nothing for the scenario: the
    /// derivative filter's `d_alpha * deriv` where d_alpha = 0, the derivative's own setpoint
    /// error where beta = 1 (it is e), the sample lookups of a step reference without
    /// feedforward, and anti-windup where it is off or the limits are infinite. It also takes e
    /// straight from the state and the output's fall from e's change. The Liu order and the MR
    /// damper keep the general loop.
    pub fn with_lean_flag(mut self) -> ScenarioParams {
        let windup_free =
            self.anti_windup == AW_NONE || !(self.u_min.is_finite() || self.u_max.is_finite());
        let lean = self.ref_len == 0
            && self.ff_len == 0
            && windup_free
            && self.flags & FLAG_LIU == 0
            && self.actuator == ACTUATOR_IDEAL
            && self.d_alpha == 0.0
            && self.beta == 1.0;
        self.flags = (self.flags & !FLAG_LEAN) | if lean { FLAG_LEAN } else { 0 };
        self
    }

    /// Puts the plant fields in cascade form and sets [`FLAG_CASCADE`]; only for a lean scenario
    /// (the ideal actuator: a damper acts on the delayed commands with the present rate, which a
    /// state that carries w[k-1] could not follow).
    pub fn with_cascade(mut self, cs: &Cascade) -> ScenarioParams {
        assert!(
            self.flags & FLAG_LEAN != 0,
            "the cascade form is for lean scenarios"
        );
        let n = cs.order();
        self.phi = [[0.0; 4]; 4];
        self.gamma_a = [0.0; 4];
        self.gamma_b = [0.0; 4];
        self.c = [0.0; 4];
        self.cv = [0.0; 4];
        for i in 0..n {
            self.phi[i][i] = cs.poles[i] as f32;
            if i + 1 < n {
                self.phi[i][i + 1] = 1.0;
            }
            self.gamma_b[i] = cs.beta[i] as f32;
            self.cv[i] = cs.rate[i] as f32;
        }
        self.c[0] = cs.gain as f32;
        self.order = n as u32;
        self.flags |= FLAG_CASCADE;
        if cs.delay_state {
            self.flags |= FLAG_DELAY_STATE;
        }
        self
    }
}

/// The samples the kernels read from the shared sample buffer for `sc`: the reference (none for
/// a step), then the feedforward, then the drive, at the offsets [`ScenarioParams::new`] gives
/// them.
pub fn reference_samples(sc: &Scenario) -> Vec<f32> {
    let mut out: Vec<f32> = match &sc.setpoint {
        Setpoint::Step { .. } => Vec::new(),
        Setpoint::Samples(s) => s.iter().map(|&v| v as f32).collect(),
    };
    out.extend(sc.feedforward.iter().map(|&v| v as f32));
    out.extend(sc.drive.iter().map(|&v| v as f32));
    out
}

/// "Never happened" for the sample fields of [`StepMetrics`].
pub const NEVER: u32 = u32::MAX;

/// One individual's closed-loop figures on one scenario, from one pass over the horizon.
/// Keep in sync with `struct Metrics` in shaders/evaluate.wgsl.
///
/// The step figures follow python-control's `step_info` (rise 10-90 %, settling 2 %, overshoot
/// in percent) relative to the reference's final value, without interpolation. Every float is
/// `+inf` and every sample [`NEVER`] for non-finite gains; a float that is not finite is `+inf`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable, serde::Serialize)]
pub struct StepMetrics {
    /// The scenario's cost, bit for bit what `kernel::evaluate` returns.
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

/// One dispatch's sizes, the shader's uniform. Keep in sync with `struct Params` in
/// shaders/evaluate.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct DispatchParams {
    /// Individuals in this chunk.
    pub count: u32,
    /// Capacity of the per-individual buffers: kd starts at `gains[stride]`, scenario s's costs at
    /// `costs[s * stride]`.
    pub stride: u32,
    pub n_scenarios: u32,
    /// One of the `REDUCE_*` codes.
    pub reduction: u32,
}

/// [`DispatchParams::reduction`]: how the shader's reduce pass combines an individual's
/// per-scenario costs (`batch::Reduction`; CVaR is reduced on the host).
pub const REDUCE_MEAN: u32 = 0;
pub const REDUCE_MAX: u32 = 1;
pub const REDUCE_WEIGHTED_SUM: u32 = 2;
pub const REDUCE_ON_HOST: u32 = 3;

/// The device GA's constants, the uniform of shaders/ga.wgsl (`struct GaParams`); see
/// `crate::ga::device`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GaParams {
    /// Individuals, and the stride of the structure-of-arrays gains (kd at `stride`).
    pub n: u32,
    pub stride: u32,
    /// Individuals kept in place each generation.
    pub elite: u32,
    /// Bytes of the index part of the selection key (enough for n - 1).
    pub index_bytes: u32,
    pub seed_lo: u32,
    pub seed_hi: u32,
    pub tournament: u32,
    /// `GA_SBX | GA_POLYNOMIAL | GA_REFLECT | GA_TARGET | GA_STALL | GA_PAPER_PRE`.
    pub flags: u32,
    /// Pc and Pm in units of 2^-24.
    pub pc24: u32,
    pub pm24: u32,
    pub stall: u32,
    pub max_generations: u32,
    /// The target rounded down to f32 (`best <= target` then reads as in f64).
    pub target_cost: f32,
    pub alpha: f32,
    pub blend_span: f32,
    pub sigma: f32,
    pub sigma_end: f32,
    /// sigma(g + 1) / sigma(g) of the Gaussian schedule.
    pub sigma_ratio: f32,
    /// Breeding generations over which sigma falls.
    pub sigma_span: u32,
    pub _pad: u32,
    pub lo: [f32; 4],
    pub hi: [f32; 4],
    pub width: [f32; 4],
}

/// [`GaParams::flags`].
pub const GA_SBX: u32 = 1;
pub const GA_POLYNOMIAL: u32 = 2;
pub const GA_REFLECT: u32 = 4;
pub const GA_TARGET: u32 = 8;
pub const GA_STALL: u32 = 16;
/// The paper GA's crossover of the population from before reproduction.
pub const GA_PAPER_PRE: u32 = 32;

/// [`GaState::stopped`]: why the device GA stopped (0: it runs).
pub const GA_STOP_GENERATIONS: u32 = 1;
pub const GA_STOP_TARGET: u32 = 2;
pub const GA_STOP_STALL: u32 = 3;
/// Set by the host only: the wall-clock budget, checked between batches of generations.
pub const GA_STOP_TIME_HOST: u32 = 4;

/// The device GA's running state (`struct GaState` in shaders/ga.wgsl), written by its passes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GaState {
    /// Populations evaluated so far.
    pub generation: u32,
    pub stopped: u32,
    pub since_best: u32,
    pub best_set: u32,
    /// The best individual ever evaluated and its cost.
    pub best_cost: f32,
    pub best_kp: f32,
    pub best_kd: f32,
    pub best_ki: f32,
    /// The Gaussian step of the coming breeding, as a fraction of the box width.
    pub sigma: f32,
    /// Radix selection of the elite threshold: the rank still sought, the key's digits found
    /// so far (high word: cost order, low word: index) and the digit round.
    pub need: u32,
    pub prefix_hi: u32,
    pub prefix_lo: u32,
    pub digit_round: u32,
    pub _pad: [u32; 3],
}

/// One generation's record (`struct GaRecord` in shaders/ga.wgsl).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GaRecord {
    /// The generation's best cost (+inf when none is finite).
    pub best: f32,
    /// The sum and the count of its finite costs.
    pub sum: f32,
    pub finite: u32,
    pub best_so_far: f32,
}

/// One workgroup's partial statistics (`struct GaPartial` in shaders/ga.wgsl).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Pod, Zeroable)]
pub struct GaPartial {
    pub sum: f32,
    pub finite: u32,
    /// The smallest (cost order, index) key.
    pub key_hi: u32,
    pub key_lo: u32,
}
