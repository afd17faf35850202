//! The external drive: a torque on the knee from outside the controller (the body swinging the
//! thigh, the hip's drive), see [`Scenario::drive`](crate::sim::scenario::Scenario::drive). A pure
//! damper starting at rest never moves the knee, so comparing an MR damper with an ideal
//! actuator only means something with a drive that supplies the motion for both.
//!
//! Sources:
//! - `inverse`: what the model says the body must supply for the output to follow the reference
//!   with no controller at all. For a step that is the static torque r / K that holds the setpoint
//!   (the exact inverse of a step is impulsive, which no body supplies); for gait tracking the
//!   reference through the delay-free inverse of the model, previewed by the delay, as
//!   [`crate::sim::reference`] computes its feedforward. The controller then only corrects, and a damper
//!   only shapes the approach by braking.
//! - a CSV file of (time in s, or sample index, torque in N m), resampled onto the sample grid.
//!
//! `scale` multiplies either: below 1 the body supplies too little (only an active actuator can
//! make up the rest), above 1 too much (a damper can brake the excess).

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result, finite};
use crate::plant::model::Plant;
use crate::sim::reference::{self, Reference};

/// Where the drive torque comes from.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DriveSource {
    #[default]
    None,
    /// The reference through the inverse model (see the module comment).
    Inverse,
    /// A CSV file: (time in s, or sample index under a header `k` or `sample`; torque in N m).
    File(PathBuf),
}

impl FromStr for DriveSource {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "" => Err(Error::invalid(
                "drive",
                "is empty: give none, inverse or a CSV file",
            )),
            "none" => Ok(DriveSource::None),
            "inverse" => Ok(DriveSource::Inverse),
            p => Ok(DriveSource::File(PathBuf::from(p))),
        }
    }
}

impl TryFrom<String> for DriveSource {
    type Error = Error;
    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

impl From<DriveSource> for String {
    fn from(d: DriveSource) -> String {
        d.to_string()
    }
}

impl fmt::Display for DriveSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriveSource::None => f.write_str("none"),
            DriveSource::Inverse => f.write_str("inverse"),
            DriveSource::File(p) => write!(f, "{}", p.display()),
        }
    }
}

/// The `[drive]` section of a settings file (`--drive`, `--drive-scale`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveSection {
    pub source: DriveSource,
    /// Factor on the drive torque.
    pub scale: f64,
}

impl Default for DriveSection {
    fn default() -> Self {
        DriveSection {
            source: DriveSource::None,
            scale: 1.0,
        }
    }
}

impl DriveSection {
    pub fn is_none(&self) -> bool {
        self.source == DriveSource::None
    }

    pub fn validate(&self) -> Result<()> {
        finite("drive-scale", self.scale)?;
        Ok(())
    }

    /// The drive of a step experiment on `plant`: `horizon` samples at `ts` (one held sample
    /// for `inverse`); empty for none.
    pub fn for_step(
        &self,
        plant: &Plant,
        amplitude: f64,
        ts: f64,
        horizon: usize,
    ) -> Result<Vec<f64>> {
        self.validate()?;
        match &self.source {
            DriveSource::None => Ok(Vec::new()),
            DriveSource::Inverse => {
                let k = plant.transfer_function()?.dc_gain();
                if !k.is_finite() || k == 0.0 {
                    return Err(Error::invalid(
                        "drive",
                        format!(
                            "inverse needs a finite, nonzero DC gain K (r / K holds the step), the plant's is {k}"
                        ),
                    ));
                }
                Ok(vec![self.scale * amplitude / k])
            }
            DriveSource::File(p) => Ok(scaled(load_csv(p, ts, horizon)?, self.scale)),
        }
    }

    /// The drive of a tracking experiment of `reference` (as the loop sees it, lead-in
    /// included) on `plant`, whose dead time as sampled is `delay`.
    pub fn for_reference(
        &self,
        plant: &Plant,
        reference: &dyn Reference,
        delay: f64,
        ts: f64,
        horizon: usize,
    ) -> Result<Vec<f64>> {
        self.validate()?;
        match &self.source {
            DriveSource::None => Ok(Vec::new()),
            // The drive enters the plant with the commands' dead time but not through the
            // controller, so its preview is the delay alone (no extra sample in the Liu order).
            DriveSource::Inverse => Ok(scaled(
                reference::inverse_feedforward(
                    &plant.transfer_function()?,
                    reference,
                    delay,
                    ts,
                    horizon,
                )?,
                self.scale,
            )),
            DriveSource::File(p) => Ok(scaled(load_csv(p, ts, horizon)?, self.scale)),
        }
    }
}

fn scaled(mut v: Vec<f64>, s: f64) -> Vec<f64> {
    for x in &mut v {
        *x *= s;
    }
    v
}

pub fn load_csv(path: &Path, ts: f64, horizon: usize) -> Result<Vec<f64>> {
    let name = path.display().to_string();
    let text = crate::io::table::read_text(path)?;
    parse_csv(&text, &name, ts, horizon)
}

/// Reads (time or sample, torque) rows and resamples them at t_j = j ts, j = 0..horizon-1, by
/// linear interpolation, held at the first and last rows' torque outside the file's span (as
/// every sequence in a scenario is held past its end). The first column is time in s unless the
/// header names it `k` or `sample`. An optional header row, `#` comments, at least one row,
/// strictly increasing first column, finite numbers.
pub fn parse_csv(text: &str, source: &str, ts: f64, horizon: usize) -> Result<Vec<f64>> {
    let err = |reason: String| Error::input(source, reason);
    let (header, rows) = crate::io::xy_csv::read(
        text,
        source,
        crate::io::xy_csv::Columns {
            x: "time or sample",
            y: "torque",
        },
    )?;
    if rows.is_empty() {
        return Err(err("has no data rows (time or sample, torque)".into()));
    }
    let per_sample = matches!(header.as_deref(), Some("k" | "sample" | "samples"));
    let unit = if per_sample { 1.0 } else { ts };
    let mut out = Vec::with_capacity(horizon);
    let mut i = 0;
    for j in 0..horizon {
        let t = j as f64 * unit;
        while i + 1 < rows.len() && rows[i + 1].0 <= t {
            i += 1;
        }
        let (x0, y0) = rows[i];
        let v = if t <= x0 || i + 1 == rows.len() {
            y0
        } else {
            let (x1, y1) = rows[i + 1];
            y0 + (y1 - y0) * (t - x0) / (x1 - x0)
        };
        out.push(v);
    }
    Ok(out)
}
