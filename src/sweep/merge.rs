//! Merging the case records of one sweep, from one folder or many, into one JSON-lines or CSV
//! file: one line a case in case order, the same bytes however the cases were sharded.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{Error, Result};
use crate::sweep::record::{Record, Status, case_of};

/// The records found, in case order, and what is missing.
#[derive(Debug, Clone)]
pub struct Merged {
    pub records: Vec<Record>,
    pub cases: usize,
    pub missing: Vec<usize>,
    pub failed: Vec<usize>,
}

/// Reads every case record in `dirs`. All must come from one sweep (the same fingerprint); a case
/// found twice must agree in its deterministic part.
pub fn collect(dirs: &[PathBuf]) -> Result<Merged> {
    if dirs.is_empty() {
        return Err(Error::invalid("merge", "no folder given"));
    }
    let mut by_case: BTreeMap<usize, (Record, PathBuf)> = BTreeMap::new();
    let mut sweep: Option<(String, usize)> = None;
    for dir in dirs {
        let entries = std::fs::read_dir(dir).map_err(|e| {
            Error::input(
                dir.display().to_string(),
                format!("cannot read the folder: {e}"),
            )
        })?;
        let mut names: Vec<(usize, PathBuf)> = Vec::new();
        for e in entries {
            let e = e.map_err(|e| Error::input(dir.display().to_string(), e.to_string()))?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(n) = case_of(&name) {
                names.push((n, e.path()));
            }
        }
        names.sort();
        for (n, path) in names {
            let Some(r) = Record::read(&path)? else {
                continue;
            };
            if r.case != n {
                return Err(Error::input(
                    path.display().to_string(),
                    format!("holds case {} under the name of case {n}", r.case),
                ));
            }
            match &sweep {
                None => sweep = Some((r.sweep.clone(), r.cases)),
                Some((s, c)) if *s != r.sweep || *c != r.cases => {
                    return Err(Error::input(
                        path.display().to_string(),
                        "is from another sweep (or an edited spec) than the first record read",
                    ));
                }
                Some(_) => {}
            }
            if let Some((old, old_path)) = by_case.get(&n) {
                if old.deterministic() != r.deterministic() {
                    return Err(Error::input(
                        path.display().to_string(),
                        format!("case {n} differs from {}", old_path.display()),
                    ));
                }
                continue;
            }
            by_case.insert(n, (r, path));
        }
    }
    let Some((_, cases)) = sweep else {
        return Err(Error::invalid(
            "merge",
            "no case record (case-NNNNNN.json) in the folders given",
        ));
    };
    let missing = (0..cases).filter(|n| !by_case.contains_key(n)).collect();
    let records: Vec<Record> = by_case.into_values().map(|(r, _)| r).collect();
    let failed = records
        .iter()
        .filter(|r| r.status == Status::Error)
        .map(|r| r.case)
        .collect();
    Ok(Merged {
        records,
        cases,
        missing,
        failed,
    })
}

/// The merge as JSON lines: each record's deterministic part, one a line.
pub fn jsonl(m: &Merged) -> Vec<u8> {
    let mut out = Vec::new();
    for r in &m.records {
        out.extend(
            serde_json::to_string(&r.deterministic())
                .unwrap_or_default()
                .into_bytes(),
        );
        out.push(b'\n');
    }
    out
}

/// The merge as CSV: case, the axes, status and error, then every scalar of the result under its
/// dotted path (arrays left out), columns in name order over all records. Numbers are written as
/// JSON writes them, which reads back to the same f64.
pub fn csv(m: &Merged) -> Result<Vec<u8>> {
    let mut axes: Vec<String> = Vec::new();
    let mut fields: std::collections::BTreeSet<String> = Default::default();
    let mut flat: Vec<BTreeMap<String, String>> = Vec::with_capacity(m.records.len());
    for r in &m.records {
        for k in r.axes.keys() {
            if !axes.contains(k) {
                axes.push(k.clone());
            }
        }
        let mut f = BTreeMap::new();
        if let Some(v) = &r.result {
            flatten(v, "", &mut f);
        }
        fields.extend(f.keys().cloned());
        flat.push(f);
    }
    let mut w = ::csv::Writer::from_writer(Vec::new());
    let mut header: Vec<String> = vec!["case".into()];
    header.extend(axes.iter().cloned());
    header.extend(["device", "isa", "status", "error"].map(String::from));
    header.extend(fields.iter().cloned());
    w.write_record(&header).map_err(csv_err)?;
    for (r, f) in m.records.iter().zip(&flat) {
        let mut row: Vec<String> = vec![r.case.to_string()];
        for a in &axes {
            row.push(r.axes.get(a).map(scalar_text).unwrap_or_default());
        }
        row.push(r.device.clone());
        row.push(r.isa.clone());
        row.push(match r.status {
            Status::Ok => "ok".into(),
            Status::Error => "error".into(),
        });
        row.push(r.error.clone().unwrap_or_default());
        for k in &fields {
            row.push(f.get(k).cloned().unwrap_or_default());
        }
        w.write_record(&row).map_err(csv_err)?;
    }
    w.into_inner()
        .map_err(|e| Error::invalid("merge", e.to_string()))
}

fn csv_err(e: ::csv::Error) -> Error {
    Error::invalid("merge", e.to_string())
}

fn scalar_text(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        Value::Null => String::new(),
        other => other.to_string(),
    }
}

fn flatten(v: &Value, path: &str, out: &mut BTreeMap<String, String>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                flatten(x, &p, out);
            }
        }
        Value::Array(_) => {}
        other => {
            out.insert(path.to_string(), scalar_text(other));
        }
    }
}

/// What a merge's format is, by the output's extension.
pub fn is_csv(path: &Path) -> Result<bool> {
    match path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .as_deref()
    {
        Some("csv") => Ok(true),
        Some("jsonl") | Some("ndjson") => Ok(false),
        _ => Err(Error::invalid(
            "merge output",
            format!("{}: the name must end in .jsonl or .csv", path.display()),
        )),
    }
}
