//! One TOML (or JSON) file describes a problem: plant, sampling, controller, objective, and the
//! sections of the commands that need more (`[ga]`, `[bounds]`, `[track]`, `[robust]`). Command-line
//! flags override the file, which overrides the paper's defaults.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::control::controller::Controller;
use crate::control::drive::DriveSection;
use crate::control::objective::Objective;
use crate::error::{Error, Result};
use crate::plant::discretise::DelayMode;
use crate::plant::ensemble::check_count;
use crate::plant::model::Plant;
use crate::sim::scenario::{Scenario, Setpoint};

/// Sampling and reference.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Simulation {
    /// Sample time in s (paper: 0.1).
    pub ts: f64,
    /// Samples per run (paper: 100, i.e. 10 s).
    pub horizon: usize,
    pub delay_mode: DelayMode,
    /// Step amplitude of the reference.
    pub step: f64,
}

impl Default for Simulation {
    fn default() -> Self {
        Simulation {
            ts: 0.1,
            horizon: 100,
            delay_mode: DelayMode::Exact,
            step: 1.0,
        }
    }
}

/// Everything a simulating command reads. Sections it does not know are kept raw for the
/// command that owns them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Settings {
    pub plant: Plant,
    pub simulation: Simulation,
    pub controller: Controller,
    pub objective: Objective,
    /// The external drive torque (`[drive]`, `--drive`), see [`crate::control::drive`].
    pub drive: DriveSection,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ga: Option<toml::Table>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bounds: Option<toml::Table>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub track: Option<toml::Table>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub robust: Option<toml::Table>,
}

fn read(path: &Path) -> Result<String> {
    std::fs::read_to_string(path)
        .map_err(|e| Error::input(path.display().to_string(), format!("cannot read: {e}")))
}

fn is_json(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
}

/// First line of a parser's message: the binary prints one line.
pub(crate) fn one_line(e: impl std::fmt::Display) -> String {
    e.to_string()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .collect::<Vec<_>>()
        .join(" ")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

impl Settings {
    /// Reads a TOML (or, by extension, JSON) settings file.
    pub fn load(path: &Path) -> Result<Settings> {
        let text = read(path)?;
        let name = path.display().to_string();
        if is_json(path) {
            serde_json::from_str(&text).map_err(|e| Error::input(name, one_line(e)))
        } else {
            toml::from_str(&text).map_err(|e| Error::input(name, one_line(e)))
        }
    }

    /// The step-response scenario these settings describe, with their drive.
    pub fn scenario(&self) -> Result<Scenario> {
        self.scenario_without_drive()?
            .with_drive(self.step_drive()?)
    }

    /// The step drive these settings give on their plant (empty: none).
    pub fn step_drive(&self) -> Result<Vec<f64>> {
        let sim = &self.simulation;
        self.drive
            .for_step(&self.plant, sim.step, sim.ts, sim.horizon)
    }

    /// The step-response scenario without any drive; the caller adds one (an ensemble of plants
    /// shares the nominal plant's drive: the body does not know which plant it drives).
    pub fn scenario_without_drive(&self) -> Result<Scenario> {
        Scenario::new(
            &self.plant,
            self.simulation.ts,
            self.simulation.delay_mode,
            self.simulation.horizon,
            self.controller,
            Setpoint::Step {
                amplitude: self.simulation.step,
            },
            self.objective,
        )
    }

    /// Parses a command's own section, rejecting unknown keys.
    pub fn section<T: for<'de> Deserialize<'de> + Default>(
        table: &Option<toml::Table>,
        name: &str,
    ) -> Result<T> {
        match table {
            None => Ok(T::default()),
            Some(t) => T::deserialize(toml::Value::Table(t.clone()))
                .map_err(|e| Error::input(format!("[{name}]"), one_line(e))),
        }
    }
}

/// Reads a plant file: a `Plant` object (`{"type": "P2D", "Kp": ..}`), or a document with a
/// top-level `plant` holding one (what `identify --out` writes), in JSON or TOML.
pub fn load_plant(path: &Path) -> Result<Plant> {
    #[derive(Deserialize)]
    struct Wrapped {
        plant: Plant,
    }
    let text = read(path)?;
    let name = path.display().to_string();
    let plant = if is_json(path) {
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| Error::input(&name, one_line(e)))?;
        if v.get("discrete_model").is_some() {
            return Err(Error::input(
                &name,
                "holds a discrete-time model (identify's ARX); this command needs a continuous plant: a process model file or a transfer function",
            ));
        }
        if v.get("plant").is_some() {
            serde_json::from_value::<Wrapped>(v).map(|w| w.plant)
        } else {
            serde_json::from_value::<Plant>(v)
        }
        .map_err(|e| Error::input(&name, one_line(e)))?
    } else {
        let v: toml::Table = toml::from_str(&text).map_err(|e| Error::input(&name, one_line(e)))?;
        let v = toml::Value::Table(v);
        if v.get("plant").is_some() {
            Wrapped::deserialize(v).map(|w| w.plant)
        } else {
            Plant::deserialize(v)
        }
        .map_err(|e| Error::input(&name, one_line(e)))?
    };
    plant
        .transfer_function()
        .map_err(|e| Error::input(&name, e.to_string()))?;
    Ok(plant)
}

/// A JSON list of plant objects (`model::Plant`), e.g. several identified models.
pub fn load_models(path: &Path) -> Result<Vec<Plant>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::input(path.display().to_string(), e.to_string()))?;
    let plants: Vec<Plant> = serde_json::from_str(&text)
        .map_err(|e| Error::input(path.display().to_string(), e.to_string()))?;
    check_count(plants.len())
        .map_err(|e| Error::input(path.display().to_string(), e.to_string()))?;
    for (i, p) in plants.iter().enumerate() {
        p.transfer_function()
            .map_err(|e| Error::input(path.display().to_string(), format!("model {i}: {e}")))?;
    }
    Ok(plants)
}
