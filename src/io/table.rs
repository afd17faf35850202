//! Numeric tables as labs write them: every CSV ibl-gpu reads (identification records, the gait
//! reference, drive torques) goes through [`read`].
//!
//! - The delimiter is sniffed from the first lines (tab, semicolon, comma, then runs of
//!   whitespace: the first that splits every sampled line into the same number of fields, at least
//!   two, all numbers below the first line) unless [`Format::delimiter`] names it.
//! - The decimal mark is a point unless the numbers show a comma (possible only when the
//!   delimiter is not a comma, or inside quotes) and never a point; both in one file is refused.
//!   [`Format::decimal_comma`] forces the comma.
//! - A first line whose every field is a non-number is a header; one whose every field is a number
//!   is data (no row is ever taken for names); a mixed one is refused. [`Format::no_header`] says
//!   there is none.
//! - `#` starts a comment line; blank lines are skipped; a UTF-8 byte-order mark is dropped;
//!   fields may be quoted with `"`; every cell must be a finite number.
//!
//! The file is streamed line by line (a line longer than [`MAX_LINE_BYTES`] is refused, so a file
//! without line breaks is never read whole), only the columns the caller selects are kept, and a
//! file is refused before reading when it is larger than [`MAX_FILE_BYTES`] or than the memory
//! its numbers could take.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::limits::show_bytes;

/// Longest line read.
pub const MAX_LINE_BYTES: usize = 1 << 20;
/// Largest file read.
pub const MAX_FILE_BYTES: u64 = 1 << 30;
/// Most rows a table may have.
pub const MAX_ROWS: usize = 20_000_000;
/// Lines the delimiter and header are decided on.
const SNIFF_LINES: usize = 64;

/// The field separator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Delimiter {
    /// Sniffed from the first lines.
    #[default]
    Auto,
    Comma,
    Semicolon,
    Tab,
    /// Runs of spaces and tabs.
    Whitespace,
}

impl Delimiter {
    pub fn name(self) -> &'static str {
        match self {
            Delimiter::Auto => "auto",
            Delimiter::Comma => "comma",
            Delimiter::Semicolon => "semicolon",
            Delimiter::Tab => "tab",
            Delimiter::Whitespace => "whitespace",
        }
    }

    fn char(self) -> Option<char> {
        match self {
            Delimiter::Comma => Some(','),
            Delimiter::Semicolon => Some(';'),
            Delimiter::Tab => Some('\t'),
            Delimiter::Auto | Delimiter::Whitespace => None,
        }
    }
}

/// How to read a table; the default sniffs everything.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Format {
    pub delimiter: Delimiter,
    /// The decimal mark is a comma (otherwise detected).
    pub decimal_comma: bool,
    /// The first line is data, not a header.
    pub no_header: bool,
    /// Rows may have more fields than the first (extra fields are ignored).
    pub flexible: bool,
    /// What a row holds, for messages ("two columns (percent, angle)"); default: the first
    /// line's field count.
    pub expect: Option<String>,
}

/// What the reader knows when the caller picks columns.
#[derive(Debug, Clone)]
pub struct Layout<'a> {
    /// Column names, when the file has a header.
    pub names: Option<&'a [String]>,
    /// Fields in the first line.
    pub width: usize,
    /// Line number of the first line (for messages).
    pub first_line: u64,
}

/// A table as read: the selected columns in the order asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub names: Option<Vec<String>>,
    /// The selected columns' names (or "column N" without a header).
    pub selected: Vec<String>,
    pub columns: Vec<Vec<f64>>,
    /// The line number of each row.
    pub lines: Vec<u64>,
    /// What was used (after sniffing).
    pub delimiter: Delimiter,
    pub decimal_comma: bool,
}

impl Table {
    pub fn rows(&self) -> usize {
        self.lines.len()
    }
}

/// Fails, naming the sizes, when a file of `size` bytes is above [`MAX_FILE_BYTES`] or when
/// `factor` times its size exceeds what a run may allocate (`crate::limits::budget`).
pub fn check_file_size(size: u64, factor: u64, source: &str) -> Result<()> {
    if size > MAX_FILE_BYTES {
        return Err(Error::input(
            source,
            format!(
                "{} is above the {} limit for a data file",
                show_bytes(size),
                show_bytes(MAX_FILE_BYTES)
            ),
        ));
    }
    let avail = crate::limits::budget();
    let need = size.saturating_mul(factor);
    if need > avail {
        return Err(Error::input(
            source,
            format!(
                "{} could take {} of memory to read, more than the {} available",
                show_bytes(size),
                show_bytes(need),
                show_bytes(avail)
            ),
        ));
    }
    Ok(())
}

/// Opens `path` for [`read`] after checking its size (numbers kept take at most 8 bytes for
/// every 2 bytes of text, a digit and a separator).
pub fn open(path: &Path) -> Result<BufReader<std::fs::File>> {
    let name = path.display().to_string();
    let file =
        std::fs::File::open(path).map_err(|e| Error::input(&name, format!("cannot read: {e}")))?;
    let meta = file
        .metadata()
        .map_err(|e| Error::input(&name, format!("cannot read: {e}")))?;
    if meta.is_dir() {
        return Err(Error::input(&name, "is a folder, not a file"));
    }
    check_file_size(meta.len(), 8, &name)?;
    Ok(BufReader::new(file))
}

/// Reads a whole text file after the same size checks (for tables parsed from text).
pub fn read_text(path: &Path) -> Result<String> {
    let mut r = open(path)?;
    let mut text = String::new();
    r.read_to_string(&mut text)
        .map_err(|e| Error::input(path.display().to_string(), format!("cannot read: {e}")))?;
    Ok(text)
}

/// Reads a table from `r`; `source` names it in messages. `select` gets the layout (names or
/// width) and returns the indices of the columns to keep.
pub fn read(
    r: impl BufRead,
    source: &str,
    fmt: &Format,
    select: &mut dyn FnMut(&Layout) -> Result<Vec<usize>>,
) -> Result<Table> {
    let fail = |reason: String| Error::input(source, reason);
    let mut lines = Lines::new(r, source);
    // The first content lines decide the delimiter and the header.
    let mut sample: Vec<(u64, String)> = Vec::new();
    while sample.len() < SNIFF_LINES {
        match lines.next_content()? {
            Some(l) => sample.push(l),
            None => break,
        }
    }
    if sample.is_empty() {
        return Err(fail(
            "empty file: expected a header line and data rows".into(),
        ));
    }
    if fmt.decimal_comma && fmt.delimiter == Delimiter::Comma {
        return Err(fail(
            "--decimal-comma with a comma delimiter: the decimal mark and the separator must differ"
                .into(),
        ));
    }
    // Spreadsheets may name the separator on a first line of its own, "sep=;".
    let hinted = sample[0]
        .1
        .strip_prefix("sep=")
        .and_then(|rest| match rest {
            "," => Some(Delimiter::Comma),
            ";" => Some(Delimiter::Semicolon),
            "\t" | "" => Some(Delimiter::Tab),
            _ => None,
        });
    if hinted.is_some() {
        sample.remove(0);
        if sample.is_empty() {
            return Err(fail("no lines after the 'sep=' line".into()));
        }
    }
    let delimiter = match (fmt.delimiter, hinted) {
        (Delimiter::Auto, Some(d)) => d,
        (Delimiter::Auto, None) => sniff(&sample).ok_or_else(|| {
            fail(format!(
                "cannot tell the delimiter from the first lines (line {}: '{}'): expected at least two columns separated by tab, semicolon, comma or spaces; name it with --delimiter",
                sample[0].0,
                clip(&sample[0].1)
            ))
        })?,
        (d, _) => d,
    };
    if fmt.decimal_comma && delimiter == Delimiter::Comma {
        return Err(fail(
            "--decimal-comma, but the columns are separated by commas: name the separator with --delimiter"
                .into(),
        ));
    }
    let mut mark = if fmt.decimal_comma {
        Mark::Comma(0)
    } else {
        Mark::Unknown
    };
    let (first_no, first_text) = &sample[0];
    let first_no = *first_no;
    let first = split(first_text, delimiter);
    let numeric = first
        .iter()
        .filter(|f| number_like(f, fmt.decimal_comma))
        .count();
    let header = if fmt.no_header {
        false
    } else if numeric == 0 {
        true
    } else if numeric == first.len() {
        false
    } else {
        return Err(fail(format!(
            "line {first_no}: some fields are numbers and some are not ('{}'): a header must name every column, and data rows hold only numbers",
            clip(&first.join("', '"))
        )));
    };
    let names: Option<Vec<String>> = header.then(|| first.iter().map(|s| s.to_string()).collect());
    let width = first.len();
    if width < 2 {
        return Err(fail(format!(
            "line {first_no}: one column; a table needs at least two (name the delimiter with --delimiter)"
        )));
    }
    let picked = select(&Layout {
        names: names.as_deref(),
        width,
        first_line: first_no,
    })?;
    let col_name = |i: usize| match &names {
        Some(n) => format!("'{}'", n[i]),
        None => format!("{}", i + 1),
    };
    let selected: Vec<String> = picked
        .iter()
        .map(|&i| match &names {
            Some(n) => n[i].clone(),
            None => format!("column {}", i + 1),
        })
        .collect();
    let need = picked.iter().max().map_or(0, |m| m + 1);
    let mut columns: Vec<Vec<f64>> = vec![Vec::new(); picked.len()];
    let mut row_lines: Vec<u64> = Vec::new();

    let mut take = |no: u64, text: &str, mark: &mut Mark| -> Result<()> {
        let fields = split(text, delimiter);
        if fields.len() != width && !(fmt.flexible && fields.len() >= need) {
            let expect = fmt
                .expect
                .clone()
                .unwrap_or_else(|| format!("{width} fields like line {first_no}"));
            return Err(fail(format!(
                "line {no}: {} field(s), expected {expect}",
                fields.len()
            )));
        }
        if row_lines.len() >= MAX_ROWS {
            return Err(fail(format!(
                "more than {MAX_ROWS} rows; at most that many are read"
            )));
        }
        for (slot, &c) in picked.iter().enumerate() {
            let v = finite_number(fields[c], mark, no)
                .map_err(|why| fail(format!("line {no}, column {}: {why}", col_name(c))))?;
            columns[slot].push(v);
        }
        row_lines.push(no);
        Ok(())
    };
    for (no, text) in sample.iter().skip(usize::from(header)) {
        take(*no, text, &mut mark)?;
    }
    drop(sample);
    while let Some((no, text)) = lines.next_content()? {
        take(no, &text, &mut mark)?;
    }
    Ok(Table {
        names,
        selected,
        columns,
        lines: row_lines,
        delimiter,
        decimal_comma: matches!(mark, Mark::Comma(_)),
    })
}

/// Reads a table from text.
pub fn read_str(
    text: &str,
    source: &str,
    fmt: &Format,
    select: &mut dyn FnMut(&Layout) -> Result<Vec<usize>>,
) -> Result<Table> {
    read(text.as_bytes(), source, fmt, select)
}

/// The decimal mark as far as the file has shown it (with the line that showed it).
#[derive(Debug, Clone, Copy)]
enum Mark {
    Unknown,
    Point(u64),
    Comma(u64),
}

/// A field as a number (finite or not), learning the decimal mark from it.
fn parse_number(field: &str, mark: &mut Mark, line: u64) -> std::result::Result<f64, String> {
    if field.is_empty() {
        return Err("empty cell".into());
    }
    let has_comma = field.contains(',');
    let has_point = field.contains('.');
    if has_comma && has_point {
        return Err(format!(
            "'{}' has both '.' and ',' (thousands separators are not read)",
            clip(field)
        ));
    }
    match (*mark, has_comma, has_point) {
        (Mark::Point(at), true, _) => {
            return Err(format!(
                "'{}' has a decimal comma, but line {at} has a decimal point; set --decimal-comma or make them agree",
                clip(field)
            ));
        }
        (Mark::Comma(at), _, true) => {
            let why = if at == 0 {
                "--decimal-comma".to_string()
            } else {
                format!("from line {at}")
            };
            return Err(format!(
                "'{}' has a decimal point, but the file's decimal mark is a comma ({why})",
                clip(field)
            ));
        }
        (Mark::Unknown, true, _) => *mark = Mark::Comma(line),
        (Mark::Unknown, _, true) => *mark = Mark::Point(line),
        _ => {}
    }
    let parsed = if has_comma {
        field.replace(',', ".").parse()
    } else {
        field.parse()
    };
    parsed.map_err(|_| format!("'{}' is not a number", clip(field)))
}

/// A field as a finite number.
fn finite_number(field: &str, mark: &mut Mark, line: u64) -> std::result::Result<f64, String> {
    let v = parse_number(field, mark, line)?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{} is not a finite number", clip(field)))
    }
}

/// Whether `field` reads as a number (NaN and infinities included: they are refused as data,
/// not taken for names).
fn number_like(field: &str, decimal_comma: bool) -> bool {
    let mut mark = if decimal_comma {
        Mark::Comma(0)
    } else {
        Mark::Unknown
    };
    parse_number(field, &mut mark, 0).is_ok()
}

/// The first delimiter (tab, semicolon, comma, whitespace) that splits every sampled line into
/// the same number (>= 2) of fields, preferring one that leaves a clean table (the first line all
/// names or all numbers, every other line all numbers); failing that, the first that splits the
/// first line in two or more.
fn sniff(sample: &[(u64, String)]) -> Option<Delimiter> {
    const ORDER: [Delimiter; 4] = [
        Delimiter::Tab,
        Delimiter::Semicolon,
        Delimiter::Comma,
        Delimiter::Whitespace,
    ];
    let consistent = |d: Delimiter| {
        let w = split(&sample[0].1, d).len();
        w >= 2 && sample.iter().all(|(_, l)| split(l, d).len() == w)
    };
    // Every line after the first all numbers, and the first all numbers or all names.
    let numeric = |d: Delimiter| {
        let head = split(&sample[0].1, d);
        let names = head.iter().filter(|f| !number_like(f, false)).count();
        (names == 0 || names == head.len())
            && sample
                .iter()
                .skip(1)
                .all(|(_, l)| split(l, d).iter().all(|f| number_like(f, false)))
    };
    ORDER
        .iter()
        .copied()
        .find(|&d| consistent(d) && numeric(d))
        .or_else(|| ORDER.iter().copied().find(|&d| consistent(d)))
        // A ragged file: the first line decides, and the odd line is named when it is read.
        .or_else(|| {
            ORDER
                .iter()
                .copied()
                .find(|&d| split(&sample[0].1, d).len() >= 2)
        })
}

/// Splits a line into trimmed fields; quotes (`"a;b"`, `""` for a quote) protect delimiters.
/// Trailing empty fields (a separator at the end of every line) are dropped.
fn split(line: &str, d: Delimiter) -> Vec<&str> {
    let mut out: Vec<&str> = match d.char() {
        None => line.split_whitespace().collect(),
        Some(sep) => {
            let mut fields = Vec::new();
            let mut start = 0;
            let mut quoted = false;
            for (i, ch) in line.char_indices() {
                if ch == '"' {
                    quoted = !quoted;
                } else if ch == sep && !quoted {
                    fields.push(&line[start..i]);
                    start = i + ch.len_utf8();
                }
            }
            fields.push(&line[start..]);
            fields
                .into_iter()
                .map(|f| {
                    let f = f.trim();
                    f.strip_prefix('"')
                        .and_then(|g| g.strip_suffix('"'))
                        .unwrap_or(f)
                        .trim()
                })
                .collect()
        }
    };
    while out.len() > 1 && out.last().is_some_and(|f| f.is_empty()) {
        out.pop();
    }
    out
}

/// At most 60 characters of `s`, control characters escaped, for messages.
fn clip(s: &str) -> String {
    let esc: String = s.chars().flat_map(char::escape_default).collect();
    if esc.chars().count() > 60 {
        format!("{}...", esc.chars().take(60).collect::<String>())
    } else {
        esc
    }
}

/// Content lines (not blank, not `#` comments) with their line numbers, read with a length cap.
struct Lines<R> {
    r: R,
    source: String,
    no: u64,
    buf: Vec<u8>,
}

impl<R: BufRead> Lines<R> {
    fn new(r: R, source: &str) -> Self {
        Lines {
            r,
            source: source.to_string(),
            no: 0,
            buf: Vec::new(),
        }
    }

    fn next_content(&mut self) -> Result<Option<(u64, String)>> {
        loop {
            self.buf.clear();
            let n = (&mut self.r)
                .take(MAX_LINE_BYTES as u64 + 1)
                .read_until(b'\n', &mut self.buf)
                .map_err(|e| Error::input(&self.source, format!("cannot read: {e}")))?;
            if n == 0 {
                return Ok(None);
            }
            self.no += 1;
            if self.buf.len() > MAX_LINE_BYTES && self.buf.last() != Some(&b'\n') {
                return Err(Error::input(
                    &self.source,
                    format!(
                        "line {} is longer than {}: not a text table (a binary file, or one without line breaks?)",
                        self.no,
                        show_bytes(MAX_LINE_BYTES as u64)
                    ),
                ));
            }
            if self.no == 1 {
                if self.buf.starts_with(&[0xff, 0xfe]) || self.buf.starts_with(&[0xfe, 0xff]) {
                    return Err(Error::input(
                        &self.source,
                        "UTF-16 text: save the table as UTF-8 (or plain text)",
                    ));
                }
                if self.buf.starts_with(b"MATLAB 5.0 MAT-file")
                    || self.buf.starts_with(b"MATLAB 7.3 MAT-file")
                {
                    return Err(Error::input(
                        &self.source,
                        "is a MATLAB .mat file: give it a .mat name",
                    ));
                }
                if self.buf.starts_with(&[0xef, 0xbb, 0xbf]) {
                    self.buf.drain(..3);
                }
            }
            if self.buf.contains(&0) {
                return Err(Error::input(
                    &self.source,
                    format!(
                        "line {}: NUL bytes: not a text table (UTF-16? save it as UTF-8)",
                        self.no
                    ),
                ));
            }
            let text = String::from_utf8_lossy(&self.buf);
            let t = text.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            return Ok(Some((self.no, t.to_string())));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(text: &str, fmt: &Format) -> Result<Table> {
        read_str(text, "t", fmt, &mut |l: &Layout| Ok((0..l.width).collect()))
    }

    #[test]
    fn sniffs_delimiters_and_decimal_marks() {
        let f = Format::default();
        for (text, d, comma) in [
            ("t,u,y\n0,1,2.5\n", Delimiter::Comma, false),
            ("t;u;y\n0;1;2,5\n", Delimiter::Semicolon, true),
            ("t\tu\ty\n0\t1\t2,5\n", Delimiter::Tab, true),
            ("t u  y\n0 1   2.5\n", Delimiter::Whitespace, false),
            ("0 1 2,5\n1 1 3,5\n", Delimiter::Whitespace, true),
        ] {
            let t = all(text, &f).unwrap();
            assert_eq!((t.delimiter, t.decimal_comma), (d, comma), "{text:?}");
            assert_eq!(t.columns[2][0], 2.5, "{text:?}");
        }
    }

    #[test]
    fn a_numeric_first_row_is_data() {
        let t = all("0,1,2\n1,1,3\n", &Format::default()).unwrap();
        assert!(t.names.is_none());
        assert_eq!(t.rows(), 2);
        assert_eq!(t.lines, vec![1, 2]);
    }

    #[test]
    fn mixed_first_row_and_mixed_marks_are_refused() {
        let e = all("t,1,2\n0,1,2\n", &Format::default()).unwrap_err();
        assert!(e.to_string().contains("some fields are numbers"), "{e}");
        let e = all("a;b\n1,5;2\n1.5;3\n", &Format::default()).unwrap_err();
        assert!(e.to_string().contains("line 3"), "{e}");
    }

    #[test]
    fn a_sep_line_names_the_delimiter() {
        let t = all("sep=;\nt;u\n0,5;1\n", &Format::default()).unwrap();
        assert_eq!((t.delimiter, t.columns[0][0]), (Delimiter::Semicolon, 0.5));
        assert_eq!(t.names.unwrap(), vec!["t", "u"]);
    }

    #[test]
    fn quoted_decimal_commas_in_a_comma_file() {
        let t = all("\"t\",\"y\"\n\"0,5\",\"1,25\"\n", &Format::default()).unwrap();
        assert_eq!(t.columns[1], vec![1.25]);
    }
}
