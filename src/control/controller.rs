//! The PID controller and the loop around it (docs/model.md section 3).

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, finite, non_negative, positive};

/// Parallel-form gains in the paper's order (kp, kd, ki): u = kp e + kd de/dt + ki int e.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gains {
    pub kp: f64,
    pub kd: f64,
    pub ki: f64,
}

impl Gains {
    /// The gains the paper's GA reports (section 4).
    pub const PAPER: Gains = Gains {
        kp: 0.6733,
        kd: 0.7145,
        ki: 0.0952,
    };

    pub const fn new(kp: f64, kd: f64, ki: f64) -> Self {
        Gains { kp, kd, ki }
    }

    /// Ideal form kp (1 + 1/(Ti s) + Td s), paper eq. (5)/(6): ki = kp / Ti, kd = kp Td.
    /// `ti = inf` means no integral action.
    pub fn from_ideal(kp: f64, ti: f64, td: f64) -> Result<Self> {
        finite("kp", kp)?;
        non_negative("Td", td)?;
        if ti.is_nan() || ti <= 0.0 {
            return Err(Error::invalid(
                "Ti",
                format!("{ti} must be > 0 (inf for no integral)"),
            ));
        }
        Ok(Gains::new(kp, kp * td, kp / ti))
    }

    /// (Ti, Td) of the ideal form; Ti is infinite without integral action.
    pub fn ideal(&self) -> (f64, f64) {
        let ti = if self.ki == 0.0 {
            f64::INFINITY
        } else {
            self.kp / self.ki
        };
        let td = if self.kp == 0.0 {
            f64::NAN
        } else {
            self.kd / self.kp
        };
        (ti, td)
    }

    pub fn as_array(&self) -> [f64; 3] {
        [self.kp, self.kd, self.ki]
    }

    pub fn is_finite(&self) -> bool {
        self.kp.is_finite() && self.kd.is_finite() && self.ki.is_finite()
    }
}

/// When the control law reads the error relative to the plant update.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum LoopOrder {
    /// u(k) from e(k) (docs/model.md section 3).
    #[default]
    Textbook,
    /// u(k) from the PID state after sample k-1, as the MATLAB program the paper's GA comes
    /// from: one more sample of lag.
    Liu,
}

impl LoopOrder {
    pub fn name(self) -> &'static str {
        match self {
            LoopOrder::Textbook => "textbook",
            LoopOrder::Liu => "liu",
        }
    }
}

/// What the derivative term differentiates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum DerivativeOn {
    /// d e / dt, as the paper (a kick at a setpoint step).
    #[default]
    Error,
    /// -d y / dt: no kick.
    Measurement,
}

/// What the integrator does while the output is limited.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum AntiWindup {
    #[default]
    None,
    /// Conditional integration: hold the integrator while saturated and e pushes further out.
    Clamping,
    /// Feed (u - v) back into the integrator with gain Kb (1/s).
    BackCalculation,
}

/// What turns the commanded torque into the torque the knee feels.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Actuator {
    /// The commanded torque, as the paper's simulation.
    #[default]
    Ideal,
    /// Semi-active magneto-rheological damper: it can only brake. The command passes (within
    /// +-`damper_max`) where it opposes the output rate w; elsewhere the damper gives its
    /// off-state viscous torque -`damper_off` w.
    MrDamper { damper_max: f64, damper_off: f64 },
}

impl Actuator {
    /// The torque applied for command `u` at output rate `w`. Its product with `w` is never
    /// positive: the damper only dissipates.
    pub fn apply(&self, u: f64, w: f64) -> f64 {
        match *self {
            Actuator::Ideal => u,
            Actuator::MrDamper {
                damper_max,
                damper_off,
            } => {
                if u * w < 0.0 {
                    u.clamp(-damper_max, damper_max)
                } else {
                    // (-c) w, not -(c w): the f32 kernels compute it this way.
                    (-damper_off) * w
                }
            }
        }
    }

    pub fn validate(&self) -> Result<()> {
        if let Actuator::MrDamper {
            damper_max,
            damper_off,
        } = *self
        {
            positive("damper-max", damper_max)?;
            non_negative("damper-off", damper_off)?;
        }
        Ok(())
    }

    pub fn name(&self) -> &'static str {
        match self {
            Actuator::Ideal => "ideal",
            Actuator::MrDamper { .. } => "mr-damper",
        }
    }
}

/// Everything about the controller except its gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Controller {
    pub u_min: f64,
    pub u_max: f64,
    pub loop_order: LoopOrder,
    pub derivative_on: DerivativeOn,
    /// Time constant of the first-order derivative filter kd s / (Tf s + 1); 0 = none.
    pub filter_tf: f64,
    pub anti_windup: AntiWindup,
    /// Back-calculation gain Kb in 1/s (Simulink's PID block defaults to 1).
    pub back_calc_gain: f64,
    /// The actuator between the controller and the knee; ideal unless configured.
    pub actuator: Actuator,
}

impl Default for Controller {
    fn default() -> Self {
        Controller {
            u_min: -10.0,
            u_max: 10.0,
            loop_order: LoopOrder::Textbook,
            derivative_on: DerivativeOn::Error,
            filter_tf: 0.0,
            anti_windup: AntiWindup::None,
            back_calc_gain: 1.0,
            actuator: Actuator::Ideal,
        }
    }
}

impl Controller {
    pub fn validate(&self) -> Result<()> {
        finite("u-min", self.u_min)?;
        finite("u-max", self.u_max)?;
        if self.u_min >= self.u_max {
            return Err(Error::invalid(
                "limits",
                format!("u-min {} must be below u-max {}", self.u_min, self.u_max),
            ));
        }
        non_negative("derivative filter Tf", self.filter_tf)?;
        positive("back-calculation gain", self.back_calc_gain)?;
        self.actuator.validate()?;
        Ok(())
    }

    /// Setpoint weight of the derivative term: s = beta r - y.
    pub fn beta(&self) -> f64 {
        match self.derivative_on {
            DerivativeOn::Error => 1.0,
            DerivativeOn::Measurement => 0.0,
        }
    }
}
