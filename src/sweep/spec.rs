//! The sweep spec (docs/cluster.md): a command, the base configuration, and the axes whose
//! cartesian product is the cases.

use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::io::config::Settings;

/// The commands a sweep runs, each case as one run of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SweepCommand {
    Tune,
    Robust,
    Identify,
}

impl SweepCommand {
    pub fn name(self) -> &'static str {
        match self {
            SweepCommand::Tune => "tune",
            SweepCommand::Robust => "robust",
            SweepCommand::Identify => "identify",
        }
    }

    /// Whether the command reads a `--config` file (identify takes flags only).
    pub fn takes_config(self) -> bool {
        self != SweepCommand::Identify
    }

    /// The axis key whose `files` each case passes as a file of its own: the plant of a tune or
    /// robust run, the record of an identify run.
    pub fn file_key(self) -> &'static str {
        match self {
            SweepCommand::Identify => "data",
            _ => "plant",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    command: SweepCommand,
    #[serde(default)]
    base: toml::Table,
    #[serde(default)]
    axis: Vec<RawAxis>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAxis {
    key: String,
    values: Option<Vec<toml::Value>>,
    files: Option<String>,
}

/// One value of an axis: a configuration value, or a file (relative to the spec's folder, as
/// the spec names it or its glob found it).
#[derive(Debug, Clone, PartialEq)]
pub enum AxisValue {
    Value(toml::Value),
    File(PathBuf),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Axis {
    /// A dotted key of the configuration file (`controller.u_max`), `args.FLAG` for a command
    /// flag, or the command's file key (`plant`, `data`).
    pub key: String,
    pub values: Vec<AxisValue>,
}

/// A parsed spec. File paths in it are relative to `root`, the spec's folder; cases run there.
#[derive(Debug, Clone, PartialEq)]
pub struct Spec {
    pub command: SweepCommand,
    pub base: toml::Table,
    pub axes: Vec<Axis>,
    pub root: PathBuf,
    /// The spec's own text, part of every case's fingerprint.
    pub text: String,
}

/// The most cases one spec may hold: beyond it a spec is a mistake (an axis listed twice, a
/// glob over a whole disk), not a cohort.
pub const MAX_CASES: usize = 1_000_000;

impl Spec {
    /// Reads and checks a spec file. Every case is checked again, configuration and all, by
    /// [`crate::sweep::cases`] before a sweep runs anything.
    pub fn load(path: &Path) -> Result<Spec> {
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::input(&name, format!("cannot read: {e}")))?;
        let root = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."))
            .to_path_buf();
        Spec::parse(&text, &root).map_err(|e| match e {
            Error::Invalid { name: n, reason } => Error::input(&name, format!("{n}: {reason}")),
            other => other,
        })
    }

    /// Parses spec text whose relative paths are relative to `root`.
    pub fn parse(text: &str, root: &Path) -> Result<Spec> {
        let raw: RawSpec = toml::from_str(text)
            .map_err(|e| Error::invalid("spec", crate::io::config::one_line(e)))?;
        let command = raw.command;
        check_base(command, &raw.base)?;
        let mut axes: Vec<Axis> = Vec::with_capacity(raw.axis.len());
        for a in raw.axis {
            if axes.iter().any(|b| b.key == a.key) {
                return Err(Error::invalid(
                    "spec",
                    format!("axis '{}' is given twice", a.key),
                ));
            }
            let values = match (a.values, a.files) {
                (Some(_), Some(_)) => {
                    return Err(Error::invalid(
                        "spec",
                        format!("axis '{}' has both values and files", a.key),
                    ));
                }
                (None, None) => {
                    return Err(Error::invalid(
                        "spec",
                        format!("axis '{}' has neither values nor files", a.key),
                    ));
                }
                (Some(v), None) => {
                    if a.key == command.file_key() {
                        v.into_iter()
                            .map(|v| match v {
                                toml::Value::String(s) => Ok(AxisValue::File(PathBuf::from(s))),
                                _ => Err(Error::invalid(
                                    "spec",
                                    format!("axis '{}' lists file names (strings)", a.key),
                                )),
                            })
                            .collect::<Result<Vec<_>>>()?
                    } else {
                        check_key(command, &a.key)?;
                        v.into_iter().map(AxisValue::Value).collect()
                    }
                }
                (None, Some(pattern)) => {
                    if a.key != command.file_key() {
                        return Err(Error::invalid(
                            "spec",
                            format!(
                                "axis '{}': files are for the key '{}' of {}",
                                a.key,
                                command.file_key(),
                                command.name()
                            ),
                        ));
                    }
                    glob_files(root, &pattern)?
                        .into_iter()
                        .map(AxisValue::File)
                        .collect()
                }
            };
            if values.is_empty() {
                return Err(Error::invalid("spec", format!("axis '{}' is empty", a.key)));
            }
            axes.push(Axis { key: a.key, values });
        }
        let spec = Spec {
            command,
            base: raw.base,
            axes,
            root: root.to_path_buf(),
            text: text.to_string(),
        };
        let n = spec.case_count()?;
        if n == 0 {
            return Err(Error::invalid("spec", "no cases"));
        }
        Ok(spec)
    }

    /// The number of cases, the product of the axis lengths (1 with no axis).
    pub fn case_count(&self) -> Result<usize> {
        self.axes
            .iter()
            .try_fold(1usize, |n, a| n.checked_mul(a.values.len()))
            .filter(|&n| n <= MAX_CASES)
            .ok_or_else(|| {
                Error::invalid(
                    "spec",
                    format!("more than {MAX_CASES} cases (the product of the axis lengths)"),
                )
            })
    }
}

/// The base holds tables of the configuration file and `args`, the command's flags.
fn check_base(command: SweepCommand, base: &toml::Table) -> Result<()> {
    for (k, v) in base {
        if k == "args" {
            if !v.is_table() {
                return Err(Error::invalid(
                    "spec",
                    "[base.args] must be a table of flags",
                ));
            }
            continue;
        }
        if !command.takes_config() {
            return Err(Error::invalid(
                "spec",
                format!(
                    "[base.{k}]: {} takes no configuration file; give its options in [base.args]",
                    command.name()
                ),
            ));
        }
        check_key(command, k)?;
    }
    Ok(())
}

/// Sections of the configuration file (`io::config::Settings`).
const SECTIONS: [&str; 9] = [
    "plant",
    "simulation",
    "controller",
    "objective",
    "drive",
    "ga",
    "bounds",
    "track",
    "robust",
];

/// A key's first part must name a configuration section (or `args`); the rest is checked when
/// each case's configuration is parsed, strictly.
fn check_key(command: SweepCommand, key: &str) -> Result<()> {
    let first = key.split('.').next().unwrap_or("");
    if key.split('.').any(str::is_empty) {
        return Err(Error::invalid(
            "spec",
            format!("axis key '{key}' is not a dotted key"),
        ));
    }
    if first == "args" {
        if key.split('.').count() != 2 {
            return Err(Error::invalid(
                "spec",
                format!("axis key '{key}': a flag is args.NAME"),
            ));
        }
        return Ok(());
    }
    if !command.takes_config() {
        return Err(Error::invalid(
            "spec",
            format!(
                "unknown key '{key}': {} takes the keys data and args.FLAG",
                command.name()
            ),
        ));
    }
    if !SECTIONS.contains(&first) {
        return Err(Error::invalid(
            "spec",
            format!(
                "unknown key '{key}': the configuration's sections are {}",
                SECTIONS.join(", ")
            ),
        ));
    }
    Ok(())
}

/// The files a glob relative to `root` matches, sorted, relative to `root` again.
fn glob_files(root: &Path, pattern: &str) -> Result<Vec<PathBuf>> {
    let full = root.join(pattern);
    let full = full.to_string_lossy();
    let paths = glob::glob(&full)
        .map_err(|e| Error::invalid("spec", format!("glob '{pattern}': {}", e.msg)))?;
    let mut out = Vec::new();
    for p in paths {
        let p = p.map_err(|e| Error::invalid("spec", format!("glob '{pattern}': {e}")))?;
        if !p.is_file() {
            continue;
        }
        let rel = p.strip_prefix(root).map(Path::to_path_buf).unwrap_or(p);
        out.push(rel);
    }
    out.sort();
    if out.is_empty() {
        return Err(Error::invalid(
            "spec",
            format!("glob '{pattern}' matches no file"),
        ));
    }
    Ok(out)
}

/// Checks that a case's configuration table is one the command accepts: strict parsing of every
/// section, the GA's and the box's included.
pub fn check_settings(command: SweepCommand, table: &toml::Table) -> Result<()> {
    if !command.takes_config() {
        return Ok(());
    }
    let settings: Settings = Settings::deserialize(toml::Value::Table(table.clone()))
        .map_err(|e| Error::invalid("configuration", crate::io::config::one_line(e)))?;
    crate::setup::ga_from_settings(&settings)?.validate()?;
    crate::setup::bounds_from_settings(&settings, crate::ga::Bounds::PAPER)?;
    settings.controller.validate()?;
    settings.scenario_without_drive()?;
    Ok(())
}
