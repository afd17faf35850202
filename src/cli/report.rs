//! What every JSON report carries (docs/reports.md): the report format's version and the command
//! line that produced it; and numbers printed for people at a sensible precision.

use serde_json::Value;

/// The version of the JSON reports' layout (docs/reports.md); raised when a field a reader may
/// depend on moves or changes meaning.
pub const SCHEMA_VERSION: u32 = 2;

/// The command line of this process, as given.
pub fn command_line() -> Vec<String> {
    std::env::args().collect()
}

/// Adds `schema_version` and `command_line` to a report object.
pub fn stamp(report: &mut Value) {
    if let Value::Object(m) = report {
        m.insert("schema_version".into(), Value::from(SCHEMA_VERSION));
        m.insert("command_line".into(), Value::from(command_line()));
    }
}

/// `x` to six significant digits without trailing zeros (0.7000000000000001 prints 0.7, a
/// 309-digit number in scientific notation).
pub fn num(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let mag = x.abs().log10().floor() as i32;
    if !(-4..=9).contains(&mag) {
        let s = format!("{x:.5e}");
        let (m, e) = s.split_once('e').unwrap_or((&s, "0"));
        return format!("{}e{e}", trim(m));
    }
    let digits = (5 - mag).clamp(0, 12) as usize;
    trim(&format!("{x:.digits$}")).to_string()
}

fn trim(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

/// A label as a CSV column suffix: letters, digits, '-', '.' and '_' kept, the rest '_'.
pub fn csv_label(label: &str) -> String {
    label
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "-._".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::num;

    #[test]
    fn six_significant_digits() {
        assert_eq!(num(0.7000000000000001), "0.7");
        assert_eq!(num(0.6733), "0.6733");
        assert_eq!(num(12.510123456), "12.5101");
        assert_eq!(num(1e300), "1e300");
        assert_eq!(num(-0.000123456789), "-0.000123457");
    }
}
