//! One case's record: what a sweep writes per case (docs/cluster.md), and the deterministic part
//! of it that a merge keeps.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::error::{Error, Result};
use crate::sim::kernel::Isa;
use crate::sweep::cases::{Case, path_text};
use crate::sweep::spec::AxisValue;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Status {
    Ok,
    Error,
}

/// A case's record. Everything but `run` is determined by the case's configuration, device and
/// instruction set; `run` holds what is not (timings, the command line, the host's device
/// name), so that merged records do not depend on where or how the cases ran.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub case: usize,
    pub cases: usize,
    /// Fingerprint of the whole sweep (every case's), hex.
    pub sweep: String,
    /// Fingerprint of this case (`Case::fingerprint`), hex.
    pub fingerprint: String,
    pub command: String,
    pub axes: Map<String, Value>,
    /// The device kind the case ran on (cpu, gpu), and the CPU's instruction set.
    pub device: String,
    pub isa: String,
    pub status: Status,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub result: Option<Value>,
    /// The command's one-line error, its machine's paths replaced.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run: Option<Value>,
}

/// Report keys whose values depend on the run, not the case: moved into `run`.
const RUN_KEYS: [&str; 7] = [
    "elapsed_s",
    "evaluator",
    "evaluate_s",
    "evaluations_per_s",
    "wall_s",
    "command_line",
    "device",
];

/// The instruction set this process's CPU kernel runs on.
pub fn isa_name() -> &'static str {
    match Isa::detect() {
        Isa::Portable => "portable",
        Isa::Avx2 => "avx2+fma",
        Isa::Avx512 => "avx512f+dq",
    }
}

/// A case's file name in the output folder.
pub fn file_name(case: usize) -> String {
    format!("case-{case:06}.json")
}

/// The case number a record file's name gives, if it is one.
pub fn case_of(name: &str) -> Option<usize> {
    name.strip_prefix("case-")?
        .strip_suffix(".json")?
        .parse()
        .ok()
}

pub fn axes_json(case: &Case) -> Map<String, Value> {
    let mut m = Map::new();
    for (k, v) in &case.choices {
        let v = match v {
            AxisValue::File(p) => Value::String(path_text(p)),
            AxisValue::Value(t) => toml_to_json(t),
        };
        m.insert(k.clone(), v);
    }
    m
}

fn toml_to_json(v: &toml::Value) -> Value {
    serde_json::to_value(v).unwrap_or(Value::Null)
}

/// Splits a command's JSON report into its deterministic part and the run's details: the
/// `RUN_KEYS` at any depth go to the details, under their dotted paths.
pub fn split_report(mut report: Value) -> (Value, Map<String, Value>) {
    let mut run = Map::new();
    strip(&mut report, "", &mut run);
    (report, run)
}

fn strip(v: &mut Value, path: &str, run: &mut Map<String, Value>) {
    if let Value::Object(m) = v {
        for key in RUN_KEYS {
            if let Some(x) = m.remove(key) {
                let p = if path.is_empty() {
                    key.to_string()
                } else {
                    format!("{path}.{key}")
                };
                run.insert(p, x);
            }
        }
        for (k, x) in m.iter_mut() {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            strip(x, &p, run);
        }
    }
}

impl Record {
    /// The record without its run details: one line of a merge.
    pub fn deterministic(&self) -> Record {
        Record {
            run: None,
            ..self.clone()
        }
    }

    /// Reads a record file; `None` if it is absent, an error if it cannot be parsed.
    pub fn read(path: &Path) -> Result<Option<Record>> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => {
                return Err(Error::input(
                    path.display().to_string(),
                    format!("cannot read: {e}"),
                ));
            }
        };
        serde_json::from_str(&text).map(Some).map_err(|e| {
            Error::input(
                path.display().to_string(),
                format!("not a case record: {e}"),
            )
        })
    }

    /// The record as the file holds it: pretty JSON with a final newline.
    pub fn to_file_text(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }
}

/// Replaces the absolute paths a command's message may name with names that do not depend on
/// the machine: `folders` in order (e.g. the output folder as `<out>`, the spec's as `.`), and
/// the home folder as `~`.
pub fn scrub_paths(message: &str, folders: &[(PathBuf, &str)]) -> String {
    let mut out = message.to_string();
    for (dir, name) in folders {
        let d = dir.to_string_lossy();
        if d.len() > 1 {
            out = out.replace(&format!("{d}/"), &format!("{name}/"));
            out = out.replace(d.as_ref(), name);
        }
    }
    if let Ok(home) = std::env::var("HOME")
        && home.len() > 1
    {
        out = out.replace(&home, "~");
    }
    out
}
