//! One closed-loop experiment: sampled plant, controller, reference, horizon and cost. Every
//! simulator (f64 reference, f32 kernel, WGSL) takes this same description; the f32 kernels read
//! it as `layout::ScenarioParams`.

use crate::control::controller::Controller;
use crate::control::objective::Objective;
use crate::error::{Error, Result, finite};
use crate::plant::discretise::{DelayMode, Discrete, discretise};
use crate::plant::model::Plant;

/// Longest horizon any path accepts (samples).
pub const MAX_HORIZON: usize = 10_000_000;

/// The reference r\[k\].
#[derive(Debug, Clone, PartialEq)]
pub enum Setpoint {
    /// `r[k] = amplitude` for k >= 0.
    Step { amplitude: f64 },
    /// `r[k] = samples[min(k, len - 1)]`: held at its last value past its end.
    Samples(Vec<f64>),
}

impl Setpoint {
    pub fn at(&self, k: usize) -> f64 {
        match self {
            Setpoint::Step { amplitude } => *amplitude,
            Setpoint::Samples(s) => s[k.min(s.len() - 1)],
        }
    }

    /// The value the t_u band and step metrics are relative to.
    pub fn final_value(&self) -> f64 {
        match self {
            Setpoint::Step { amplitude } => *amplitude,
            Setpoint::Samples(s) => *s.last().expect("validated non-empty"),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub plant: Discrete,
    pub horizon: usize,
    pub controller: Controller,
    pub setpoint: Setpoint,
    pub objective: Objective,
    /// Torque added to the PID output at each sample (two-degree-of-freedom control), held at its
    /// last value past its end. Empty: none.
    pub feedforward: Vec<f64>,
    /// External drive: a torque on the knee from outside the controller (the body swinging the
    /// thigh, gravity), held at its last value past its end. It enters the plant beside the
    /// actuator's torque, with the same dead time, and does not pass the actuator: an MR damper
    /// brakes the motion it causes but cannot stop it from acting. Empty: none.
    pub drive: Vec<f64>,
}

impl Scenario {
    /// Discretises `plant` and checks every setting.
    pub fn new(
        plant: &Plant,
        ts: f64,
        delay_mode: DelayMode,
        horizon: usize,
        controller: Controller,
        setpoint: Setpoint,
        objective: Objective,
    ) -> Result<Self> {
        let ss = plant.state_space()?;
        let plant = discretise(&ss, ts, delay_mode)?;
        Scenario::from_discrete(plant, horizon, controller, setpoint, objective)
    }

    pub fn from_discrete(
        plant: Discrete,
        horizon: usize,
        controller: Controller,
        setpoint: Setpoint,
        objective: Objective,
    ) -> Result<Self> {
        if horizon == 0 {
            return Err(Error::invalid("horizon", "must be at least 1 sample"));
        }
        if horizon > MAX_HORIZON {
            return Err(Error::invalid(
                "horizon",
                format!("{horizon} samples is above the supported {MAX_HORIZON}"),
            ));
        }
        controller.validate()?;
        objective.validate(horizon)?;
        match &setpoint {
            Setpoint::Step { amplitude } => {
                finite("step amplitude", *amplitude)?;
            }
            Setpoint::Samples(s) => {
                if s.is_empty() {
                    return Err(Error::invalid("reference", "has no samples"));
                }
                if let Some(i) = s.iter().position(|v| !v.is_finite()) {
                    return Err(Error::invalid(
                        "reference",
                        format!("sample {i} is not finite"),
                    ));
                }
            }
        }
        Ok(Scenario {
            plant,
            horizon,
            controller,
            setpoint,
            objective,
            feedforward: Vec::new(),
            drive: Vec::new(),
        })
    }

    /// Adds an external drive torque sequence (see [`Scenario::drive`]).
    pub fn with_drive(mut self, drive: Vec<f64>) -> Result<Self> {
        if let Some(i) = drive.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid("drive", format!("sample {i} is not finite")));
        }
        self.drive = drive;
        Ok(self)
    }

    /// Drive torque of input sample j (0 before time 0, held past the end), indexed as the
    /// commands the delay line holds.
    pub fn drive_at(&self, j: isize) -> f64 {
        if j < 0 || self.drive.is_empty() {
            0.0
        } else {
            self.drive[(j as usize).min(self.drive.len() - 1)]
        }
    }

    /// Adds a feedforward torque sequence.
    pub fn with_feedforward(mut self, ff: Vec<f64>) -> Result<Self> {
        if let Some(i) = ff.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(
                "feedforward",
                format!("sample {i} is not finite"),
            ));
        }
        self.feedforward = ff;
        Ok(self)
    }

    /// Feedforward torque at sample k.
    pub fn feedforward_at(&self, k: usize) -> f64 {
        if self.feedforward.is_empty() {
            0.0
        } else {
            self.feedforward[k.min(self.feedforward.len() - 1)]
        }
    }

    pub fn ts(&self) -> f64 {
        self.plant.ts
    }
}
