//! Two-column numeric tables, (x, y) with x strictly increasing: the gait reference and the
//! drive torque are both read this way, through the shared table reader ([`crate::io::table`]:
//! delimiter and decimal mark sniffed, header detected, `#` comments).

use crate::error::{Error, Result};
use crate::io::table::{self, Format};

/// A file as read: its header's first field (lower case), if it has a header, and the rows.
pub type Table = (Option<String>, Vec<(f64, f64)>);

/// What the columns hold, for the error messages ("percent or time", "angle").
pub struct Columns<'a> {
    pub x: &'a str,
    pub y: &'a str,
}

/// An optional header row (its first field, lower case), then the (x, y) rows: extra columns
/// ignored; every number finite, x strictly increasing. Zero rows is not an error here: callers
/// need different counts.
pub fn read(text: &str, source: &str, cols: Columns) -> Result<Table> {
    let err = |reason: String| Error::input(source, reason);
    if text.trim_start_matches('\u{feff}').lines().all(|l| {
        let t = l.trim();
        t.is_empty() || t.starts_with('#')
    }) {
        return Ok((None, Vec::new()));
    }
    let fmt = Format {
        flexible: true,
        expect: Some(format!("two columns ({}, {})", cols.x, cols.y)),
        ..Format::default()
    };
    let t = table::read_str(text, source, &fmt, &mut |_| Ok(vec![0, 1]))?;
    let header = t.names.as_ref().map(|n| n[0].to_ascii_lowercase());
    let mut rows: Vec<(f64, f64)> = Vec::with_capacity(t.rows());
    for (i, &line) in t.lines.iter().enumerate() {
        let (x, y) = (t.columns[0][i], t.columns[1][i]);
        if let Some(&(p, _)) = rows.last()
            && x <= p
        {
            return Err(err(format!(
                "line {line}: first column {x} is not above the previous row's {p} ({} must increase strictly)",
                cols.x
            )));
        }
        rows.push((x, y));
    }
    Ok((header, rows))
}
