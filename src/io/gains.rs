//! Gains from a file: a small gains file (`kp kd ki`, or `kp ti td`; TOML or JSON, what
//! `tune --out` writes as `gains.toml`) or any JSON report that holds best gains, recognised by
//! its `command` field (docs/reports.md says where each report keeps them).
//!
//! A report with several gain sets (robust: the robust and the nominal winner; damper: one per
//! experiment and actuator) is read as `FILE#ARM`; without an arm it gives the set that matches
//! the report's own configuration (robust: the robust winner; damper: the damper arm of its first
//! experiment, whose actuator the report's settings hold).

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::control::controller::Gains;
use crate::error::{Error, Result};

/// Gains read from a file, with where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct GainsFile {
    pub gains: Gains,
    /// A short name for tables and legends: the file's stem, with the arm if one was taken.
    pub label: String,
    /// The command that wrote the report, if it is one.
    pub command: Option<String>,
}

/// `FILE` or `FILE#ARM`: the path and the arm. A path that exists as written wins over a `#`
/// inside it.
pub fn split_arm(spec: &str) -> (PathBuf, Option<String>) {
    if Path::new(spec).exists() {
        return (PathBuf::from(spec), None);
    }
    match spec.rsplit_once('#') {
        Some((p, arm)) if !p.is_empty() && !arm.is_empty() => {
            (PathBuf::from(p), Some(arm.to_string()))
        }
        _ => (PathBuf::from(spec), None),
    }
}

fn is_json(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"))
}

/// Reads `spec` (`FILE` or `FILE#ARM`).
pub fn load(spec: &str) -> Result<GainsFile> {
    let (path, arm) = split_arm(spec);
    let name = path.display().to_string();
    let text = std::fs::read_to_string(&path)
        .map_err(|e| Error::input(&name, format!("cannot read: {e}")))?;
    let value: Value = if is_json(&path) {
        serde_json::from_str(&text).map_err(|e| Error::input(&name, one_line(e)))?
    } else {
        let t: toml::Table = toml::from_str(&text).map_err(|e| Error::input(&name, one_line(e)))?;
        toml_to_json(toml::Value::Table(t))
    };
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| name.clone());
    from_value(&value, arm.as_deref(), &stem).map_err(|reason| Error::input(&name, reason))
}

/// The gains a parsed file holds; `Err` is the reason, without the file name.
pub fn from_value(
    v: &Value,
    arm: Option<&str>,
    stem: &str,
) -> std::result::Result<GainsFile, String> {
    let Some(obj) = v.as_object() else {
        return Err("expected a table of gains or a JSON report".into());
    };
    let Some(command) = obj.get("command") else {
        if let Some(a) = arm {
            return Err(format!("a gains file has no arm '{a}' (only reports do)"));
        }
        let gains = small_file(obj)?;
        return Ok(GainsFile {
            gains,
            label: stem.to_string(),
            command: None,
        });
    };
    let command = command
        .as_str()
        .ok_or("`command` is not a string")?
        .to_string();
    let (slot, arm_name) = report_slot(v, &command, arm)?;
    let gains = gains_object(slot).map_err(|e| format!("{command} report: {e}"))?;
    let label = match arm_name {
        Some(a) => format!("{stem}#{a}"),
        None => stem.to_string(),
    };
    Ok(GainsFile {
        gains,
        label,
        command: Some(command),
    })
}

/// The arms a report offers: (name, JSON pointer to its gains object).
pub fn arms(v: &Value, command: &str) -> Vec<(String, String)> {
    match command {
        "robust" => vec![
            ("robust".into(), "/robust/gains".into()),
            ("nominal".into(), "/nominal/gains".into()),
        ],
        "damper" => {
            let mut out = Vec::new();
            for exp in ["step", "gait"] {
                if v.pointer(&format!("/experiments/{exp}")).is_some() {
                    for (arm, key) in [("mr-damper", "mr_damper"), ("ideal", "ideal")] {
                        out.push((
                            format!("{exp}-{arm}"),
                            format!("/experiments/{exp}/{key}/gains"),
                        ));
                    }
                }
            }
            out
        }
        _ => ["/best", "/gains", "/minimum"]
            .iter()
            .filter(|p| v.pointer(p).is_some())
            .map(|p| (String::new(), p.to_string()))
            .take(1)
            .collect(),
    }
}

fn report_slot<'a>(
    v: &'a Value,
    command: &str,
    arm: Option<&str>,
) -> std::result::Result<(&'a Value, Option<String>), String> {
    let offered = arms(v, command);
    if offered.is_empty() {
        return Err(format!("a `{command}` report holds no best gains"));
    }
    let (name, pointer) = match arm {
        None => offered[0].clone(),
        Some(a) => {
            let names: Vec<&str> = offered
                .iter()
                .map(|o| o.0.as_str())
                .filter(|n| !n.is_empty())
                .collect();
            match offered.iter().find(|o| o.0 == a) {
                Some(o) => o.clone(),
                None if names.is_empty() => {
                    return Err(format!(
                        "a `{command}` report has one set of gains, no arm '{a}'"
                    ));
                }
                None => {
                    return Err(format!(
                        "a `{command}` report has no arm '{a}' (arms: {})",
                        names.join(", ")
                    ));
                }
            }
        }
    };
    let slot = v
        .pointer(&pointer)
        .ok_or_else(|| format!("a `{command}` report holds no best gains (no {pointer})"))?;
    Ok((
        slot,
        (!name.is_empty() && offered.len() > 1).then_some(name),
    ))
}

fn number(obj: &serde_json::Map<String, Value>, key: &str) -> std::result::Result<f64, String> {
    match obj.get(key) {
        None => Err(format!("missing gain {key}")),
        Some(Value::Number(n)) => n
            .as_f64()
            .filter(|x| x.is_finite())
            .ok_or_else(|| format!("gain {key} is not a finite number")),
        Some(Value::Null) => Err(format!("gain {key} is not a finite number (null)")),
        Some(Value::String(s)) if NON_FINITE.contains(&s.as_str()) => {
            Err(format!("gain {key} = {s} is not a finite number"))
        }
        Some(other) => Err(format!("gain {key} is not a number: {other}")),
    }
}

fn check(g: Gains) -> std::result::Result<Gains, String> {
    for (k, x) in [("kp", g.kp), ("kd", g.kd), ("ki", g.ki)] {
        if !x.is_finite() {
            return Err(format!("gain {k} is not a finite number"));
        }
        if x < 0.0 {
            return Err(format!("gain {k} = {x} must be >= 0"));
        }
    }
    Ok(g)
}

/// A report's gains object: `{kp, kd, ki, ...}` (other keys, such as `j`, are the report's).
fn gains_object(v: &Value) -> std::result::Result<Gains, String> {
    let obj = v.as_object().ok_or("its gains are not an object")?;
    check(Gains::new(
        number(obj, "kp")?,
        number(obj, "kd")?,
        number(obj, "ki")?,
    ))
}

/// A small gains file: exactly `kp, kd, ki` or `kp, ti, td` (TOML's `ti = inf`: no integral),
/// and an optional `label`; nothing else.
fn small_file(obj: &serde_json::Map<String, Value>) -> std::result::Result<Gains, String> {
    for k in obj.keys() {
        if !["kp", "kd", "ki", "ti", "td", "label"].contains(&k.as_str()) {
            return Err(format!(
                "unknown key '{k}' in a gains file (kp, kd, ki or kp, ti, td)"
            ));
        }
    }
    let ideal = obj.contains_key("ti") || obj.contains_key("td");
    let parallel = obj.contains_key("kd") || obj.contains_key("ki");
    if ideal && parallel {
        return Err("mixes parallel (kd, ki) and ideal (ti, td) gains".into());
    }
    if ideal {
        let kp = number(obj, "kp")?;
        let td = number(obj, "td")?;
        // TOML writes an infinite Ti as inf; JSON cannot, so there a missing integral is ki = 0.
        let ti = match obj.get("ti") {
            None => return Err("missing gain ti".into()),
            Some(Value::Number(n)) => n.as_f64().ok_or("gain ti is not a number")?,
            Some(Value::String(s)) if s == "inf" => f64::INFINITY,
            Some(other) => return Err(format!("gain ti is not a number: {other}")),
        };
        let g = Gains::from_ideal(kp, ti, td).map_err(|e| e.to_string())?;
        return check(g);
    }
    check(Gains::new(
        number(obj, "kp")?,
        number(obj, "kd")?,
        number(obj, "ki")?,
    ))
}

/// The `gains.toml` of a tuning run: the gains at full round-trip precision and, as comments,
/// what produced them.
pub fn gains_toml(g: Gains, comment: &[String]) -> String {
    let mut s = String::new();
    for line in comment {
        s.push_str("# ");
        s.push_str(line);
        s.push('\n');
    }
    // `{:?}` of an f64 is its shortest round-trip form, always with a decimal point or exponent.
    s.push_str(&format!(
        "kp = {:?}\nkd = {:?}\nki = {:?}\n",
        g.kp, g.kd, g.ki
    ));
    s
}

/// TOML's inf and nan, which JSON numbers cannot hold, as these strings.
const NON_FINITE: [&str; 4] = ["inf", "-inf", "+inf", "nan"];

/// A TOML document as JSON, non-finite floats kept as the strings of [`NON_FINITE`].
fn toml_to_json(v: toml::Value) -> Value {
    match v {
        toml::Value::String(s) => Value::String(s),
        toml::Value::Integer(i) => Value::from(i),
        toml::Value::Float(f) if f.is_finite() => Value::from(f),
        toml::Value::Float(f) => Value::String(
            if f.is_nan() {
                "nan"
            } else if f > 0.0 {
                "inf"
            } else {
                "-inf"
            }
            .into(),
        ),
        toml::Value::Boolean(b) => Value::Bool(b),
        toml::Value::Datetime(d) => Value::String(d.to_string()),
        toml::Value::Array(a) => Value::Array(a.into_iter().map(toml_to_json).collect()),
        toml::Value::Table(t) => {
            Value::Object(t.into_iter().map(|(k, v)| (k, toml_to_json(v))).collect())
        }
    }
}

fn one_line(e: impl std::fmt::Display) -> String {
    e.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}
