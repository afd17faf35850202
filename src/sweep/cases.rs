//! The cases of a spec: the cartesian product of its axes, numbered in a documented order, each
//! with the configuration, flags and file it runs with.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::sweep::spec::{AxisValue, Spec, check_settings};

/// One case: its number, the value it takes on each axis, and what it runs with.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub number: usize,
    /// (axis key, value), in the spec's axis order.
    pub choices: Vec<(String, AxisValue)>,
    /// The configuration file's tables: the base with the axis values set at their keys.
    pub config: toml::Table,
    /// The command's flags (`[base.args]` and `args.NAME` axes), in name order.
    pub args: Vec<(String, toml::Value)>,
    /// The case's plant file (tune, robust) or record (identify), relative to the spec's folder.
    pub file: Option<PathBuf>,
}

/// Case `number`'s index on each axis. The first axis varies slowest and the last fastest, as
/// nested loops in the spec's order: case = ((i_1 n_2 + i_2) n_3 + i_3) ...
pub fn indices(lengths: &[usize], number: usize) -> Vec<usize> {
    let mut out = vec![0; lengths.len()];
    let mut rest = number;
    for (slot, &n) in out.iter_mut().zip(lengths).rev() {
        *slot = rest % n;
        rest /= n;
    }
    out
}

impl Spec {
    /// Every case, each checked: its configuration parses strictly and its values are in their
    /// domains, so that a sweep refuses a bad spec before it runs or writes anything.
    pub fn cases(&self) -> Result<Vec<Case>> {
        let n = self.case_count()?;
        let lengths: Vec<usize> = self.axes.iter().map(|a| a.values.len()).collect();
        let mut cases = Vec::with_capacity(n);
        for number in 0..n {
            let case = self.case(number, &indices(&lengths, number))?;
            check_settings(self.command, &case.config).map_err(|e| {
                Error::invalid("spec", format!("case {number} ({}): {e}", case.label()))
            })?;
            cases.push(case);
        }
        Ok(cases)
    }

    fn case(&self, number: usize, idx: &[usize]) -> Result<Case> {
        let mut config = self.base.clone();
        let mut args: Vec<(String, toml::Value)> = match config.remove("args") {
            Some(toml::Value::Table(t)) => t.into_iter().collect(),
            _ => Vec::new(),
        };
        let mut file = None;
        let mut choices = Vec::with_capacity(self.axes.len());
        for (axis, &i) in self.axes.iter().zip(idx) {
            let value = axis.values[i].clone();
            match &value {
                AxisValue::File(p) => file = Some(p.clone()),
                AxisValue::Value(v) => {
                    if let Some(flag) = axis.key.strip_prefix("args.") {
                        args.retain(|(k, _)| k != flag);
                        args.push((flag.to_string(), v.clone()));
                    } else {
                        set_dotted(&mut config, &axis.key, v.clone())?;
                    }
                }
            }
            choices.push((axis.key.clone(), value));
        }
        args.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Case {
            number,
            choices,
            config,
            args,
            file,
        })
    }
}

/// Sets `key` (dotted) in `table`, making the tables on the way.
fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().unwrap_or(key);
    let mut t = table;
    for p in parts {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry.as_table_mut().ok_or_else(|| {
            Error::invalid("spec", format!("axis key '{key}': '{p}' is not a table"))
        })?;
    }
    t.insert(last.to_string(), value);
    Ok(())
}

/// A flag's value on the command line: numbers as Rust prints them (the shortest text that
/// reads back to the same f64), arrays joined by commas (`kp-range = [0, 20]` is `0,20`).
pub fn flag_text(v: &toml::Value) -> Option<String> {
    Some(match v {
        toml::Value::String(s) => s.clone(),
        toml::Value::Integer(i) => i.to_string(),
        toml::Value::Float(f) => f.to_string(),
        toml::Value::Boolean(_) => return None,
        toml::Value::Array(a) => a
            .iter()
            .map(|x| flag_text(x).unwrap_or_default())
            .collect::<Vec<_>>()
            .join(","),
        toml::Value::Datetime(d) => d.to_string(),
        toml::Value::Table(_) => return None,
    })
}

impl Case {
    /// "key=value key=value": the case's axis values, for progress lines and errors.
    pub fn label(&self) -> String {
        self.choices
            .iter()
            .map(|(k, v)| format!("{k}={}", value_text(v)))
            .collect::<Vec<_>>()
            .join(" ")
    }

    /// The flags after the command name: `--NAME VALUE` (`--NAME` for true, nothing for false).
    pub fn flags(&self) -> Result<Vec<String>> {
        let mut out = Vec::new();
        for (k, v) in &self.args {
            match v {
                toml::Value::Boolean(true) => out.push(format!("--{k}")),
                toml::Value::Boolean(false) => {}
                toml::Value::Table(_) => {
                    return Err(Error::invalid(
                        "spec",
                        format!("flag '{k}' cannot take a table"),
                    ));
                }
                other => {
                    out.push(format!("--{k}"));
                    out.push(flag_text(other).unwrap_or_default());
                }
            }
        }
        Ok(out)
    }

    /// The configuration as TOML text, as a `--config` file.
    pub fn config_text(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }

    /// A fingerprint of everything the case's result depends on that the sweep controls: the
    /// command, the configuration, the flags, and the file's name and bytes (read from `root`).
    /// A resumed sweep redoes a case whose fingerprint changed.
    pub fn fingerprint(&self, command: &str, root: &Path) -> Result<u64> {
        let mut h = Fnv::new();
        h.write(command.as_bytes());
        h.write(&[0]);
        h.write(self.config_text().as_bytes());
        h.write(&[0]);
        for f in self.flags()? {
            h.write(f.as_bytes());
            h.write(&[0]);
        }
        if let Some(p) = &self.file {
            h.write(p.to_string_lossy().as_bytes());
            h.write(&[0]);
            // A file that cannot be read fails the case when it runs; its name still counts.
            if let Ok(bytes) = std::fs::read(root.join(p)) {
                h.write(&bytes);
            }
        }
        Ok(h.finish())
    }
}

/// An axis value as text: a number or string as written, a file as its path with `/`.
pub fn value_text(v: &AxisValue) -> String {
    match v {
        AxisValue::File(p) => path_text(p),
        AxisValue::Value(toml::Value::String(s)) => s.clone(),
        AxisValue::Value(other) => other.to_string(),
    }
}

/// A relative path with `/` separators on every system, so that records do not depend on it.
pub fn path_text(p: &Path) -> String {
    p.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// FNV-1a, 64 bits: a stable hash for change detection (the standard library's hasher may
/// change between releases; nothing here needs a cryptographic one).
pub struct Fnv(u64);

impl Fnv {
    pub fn new() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }

    pub fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }

    pub fn finish(&self) -> u64 {
        self.0
    }
}

impl Default for Fnv {
    fn default() -> Self {
        Fnv::new()
    }
}
