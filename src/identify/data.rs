//! Input/output records: loading (CSV in the layouts labs write, MATLAB MAT-files), validation
//! and the preprocessing of the paper's section 3.1 (window, offset removal, drift removal,
//! zero-phase low-pass filtering). The input may be anything sampled: a step, PRBS, a chirp.
//!
//! Sampling must be uniform: a record whose sample intervals differ by more than
//! [`UNIFORM_TOLERANCE`] is refused (not resampled), because every model is simulated with an exact
//! zero-order hold at one sample time and a resampled record would no longer be the measured one.

use std::io::{BufRead, BufReader, Read};
use std::path::Path;

use serde::Serialize;

use crate::error::{Error, Result, positive};
use crate::io::mat;
use crate::io::table::{self, Format, Layout};
use crate::limits::show_bytes;

/// Largest relative deviation of one sample interval from the mean interval that still counts as
/// uniform sampling. Times printed with a few decimals carry rounding of that order.
pub const UNIFORM_TOLERANCE: f64 = 0.01;

/// Fewest samples a record may have: one at rest before the input changes and two after it.
pub const MIN_SAMPLES: usize = 3;

/// Header names that hold sample indices rather than times.
const INDEX_NAMES: [&str; 8] = ["sample", "samples", "k", "n", "index", "idx", "num", "step"];

/// MAT-file variable names tried, in order, when none is given.
const TIME_NAMES: [&str; 2] = ["t", "time"];
const INPUT_NAMES: [&str; 2] = ["u", "input"];
const OUTPUT_NAMES: [&str; 2] = ["y", "output"];

/// Unit of the time column.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum TimeUnit {
    #[default]
    S,
    Ms,
    Us,
    Min,
}

impl TimeUnit {
    pub fn seconds(self) -> f64 {
        match self {
            TimeUnit::S => 1.0,
            TimeUnit::Ms => 1e-3,
            TimeUnit::Us => 1e-6,
            TimeUnit::Min => 60.0,
        }
    }
}

/// Which columns hold what. A column is named by its header (or by its 1-based position, the
/// only way in a file without a header); `None` takes the default: in a CSV time, input, output
/// = columns 1, 2, 3 (with `ts` and two columns, input and output = columns 1, 2 and the row
/// number is the sample index); in a MAT-file the first of t/time, u/input, y/output present.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    pub time: Option<String>,
    pub input: Option<String>,
    pub output: Option<String>,
    /// The time column holds sample indices (or there is none) and this is the sample time in
    /// seconds.
    pub ts: Option<f64>,
    pub time_unit: TimeUnit,
    /// Delimiter, decimal mark and header of a CSV.
    pub format: Format,
}

/// A uniformly sampled input/output record, times in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub t: Vec<f64>,
    pub u: Vec<f64>,
    pub y: Vec<f64>,
    pub ts: f64,
    pub input_name: String,
    pub output_name: String,
}

impl Record {
    /// Checks lengths, finiteness and uniform increasing time; `ts` is the mean interval.
    pub fn new(t: Vec<f64>, u: Vec<f64>, y: Vec<f64>) -> Result<Self> {
        if t.len() != u.len() || t.len() != y.len() {
            return Err(Error::invalid(
                "record",
                format!(
                    "t, u and y have lengths {}, {}, {}",
                    t.len(),
                    u.len(),
                    y.len()
                ),
            ));
        }
        for (name, v) in [("time", &t), ("input", &u), ("output", &y)] {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::invalid(name, format!("sample {i} is {}", v[i])));
            }
        }
        let ts = check_time(&t, |i| format!("sample {i}"))?;
        Ok(Record {
            t,
            u,
            y,
            ts,
            input_name: "u".into(),
            output_name: "y".into(),
        })
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
}

/// Fails unless `t` has at least [`MIN_SAMPLES`] strictly increasing, uniformly spaced values;
/// returns the sample time. `at(i)` names sample i in messages (a line number for files).
fn check_time(t: &[f64], at: impl Fn(usize) -> String) -> Result<f64> {
    if t.len() < MIN_SAMPLES {
        return Err(Error::invalid(
            "record",
            format!(
                "{} samples; identification needs at least {MIN_SAMPLES}",
                t.len()
            ),
        ));
    }
    for i in 1..t.len() {
        if t[i] <= t[i - 1] {
            return Err(Error::invalid(
                "time",
                format!(
                    "{}: time {} does not increase (previous {})",
                    at(i),
                    t[i],
                    t[i - 1]
                ),
            ));
        }
    }
    // The median interval is the reference, so that the message names the odd interval.
    let mut dts: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    dts.sort_by(f64::total_cmp);
    let median = dts[dts.len() / 2];
    for i in 1..t.len() {
        let dt = t[i] - t[i - 1];
        if (dt - median).abs() > UNIFORM_TOLERANCE * median {
            return Err(Error::invalid(
                "time",
                format!(
                    "{}: interval {dt} differs from the usual {median} by more than {} %; nonuniform sampling is not supported (resample the record first)",
                    at(i),
                    UNIFORM_TOLERANCE * 100.0
                ),
            ));
        }
    }
    Ok((t[t.len() - 1] - t[0]) / (t.len() - 1) as f64)
}

/// Reads a record from a CSV or (by its `.mat` name or its header) a MATLAB MAT-file.
pub fn load(path: &Path, opts: &LoadOptions) -> Result<Record> {
    let name = path.display().to_string();
    let mat_name = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("mat"));
    let mut head = [0u8; 20];
    let looks_mat = std::fs::File::open(path)
        .and_then(|mut f| f.read(&mut head))
        .map(|n| mat::is_mat(&head[..n]))
        .unwrap_or(false);
    if mat_name || looks_mat {
        return load_mat(path, opts);
    }
    let file = table::open(path)?;
    read_csv(file, &name, opts)
}

/// Reads a CSV record (see [`load`]).
pub fn load_csv(path: &Path, opts: &LoadOptions) -> Result<Record> {
    let name = path.display().to_string();
    read_csv(table::open(path)?, &name, opts)
}

/// Reads CSV text; `source` names it in messages.
pub fn read_csv(reader: impl Read, source: &str, opts: &LoadOptions) -> Result<Record> {
    read_table(BufReader::new(reader), source, opts)
}

fn read_table(reader: impl BufRead, source: &str, opts: &LoadOptions) -> Result<Record> {
    let fail = |reason: String| Error::input(source, reason);
    if let Some(ts) = opts.ts {
        positive("--ts", ts).map_err(|e| fail(e.to_string()))?;
    }
    let mut has_time = true;
    let mut select = |l: &Layout| -> Result<Vec<usize>> {
        let cols = pick_columns(l, opts).map_err(fail)?;
        has_time = cols.0.is_some();
        Ok(cols.0.into_iter().chain([cols.1, cols.2]).collect())
    };
    let tab = table::read(reader, source, &opts.format, &mut select)?;
    let n = tab.rows();
    match n {
        0 => return Err(fail("no data rows after the header".into())),
        n if n < MIN_SAMPLES => {
            return Err(fail(format!(
                "{n} data row(s); identification needs at least {MIN_SAMPLES}"
            )));
        }
        _ => {}
    }
    let mut columns = tab.columns.into_iter();
    let raw_t = if has_time { columns.next() } else { None };
    let u = columns.next().expect("the input column was selected");
    let y = columns.next().expect("the output column was selected");
    let scale = opts.ts.unwrap_or(opts.time_unit.seconds());
    let t: Vec<f64> = match raw_t {
        Some(t) => t.into_iter().map(|v| v * scale).collect(),
        None => (0..n).map(|k| k as f64 * scale).collect(),
    };
    let lines = &tab.lines;
    let ts = check_time(&t, |i| format!("line {}", lines[i])).map_err(|e| match e {
        Error::Invalid { reason, .. } => fail(reason),
        other => other,
    })?;
    let k = usize::from(has_time);
    Ok(Record {
        t,
        u,
        y,
        ts,
        input_name: tab.selected[k].clone(),
        output_name: tab.selected[k + 1].clone(),
    })
}

/// (time, input, output) column indices for a table's layout.
fn pick_columns(
    l: &Layout,
    opts: &LoadOptions,
) -> std::result::Result<(Option<usize>, usize, usize), String> {
    let listing = || match l.names {
        Some(n) => n.join(", "),
        None => format!("{} unnamed", l.width),
    };
    let find = |wanted: &str, role: &str| -> std::result::Result<usize, String> {
        if let Some(names) = l.names
            && let Some(i) = names
                .iter()
                .position(|h| h == wanted)
                .or_else(|| names.iter().position(|h| h.eq_ignore_ascii_case(wanted)))
        {
            return Ok(i);
        }
        match wanted.trim().parse::<usize>() {
            Ok(p) if (1..=l.width).contains(&p) => Ok(p - 1),
            Ok(p) => Err(format!(
                "--{role}-col {p}: the file has {} column(s)",
                l.width
            )),
            Err(_) if l.names.is_none() => Err(format!(
                "has no header (line {} holds numbers), so columns go by position: --{role}-col N, not '{wanted}' (or add a header line)",
                l.first_line
            )),
            Err(_) => Err(format!("no column '{wanted}' (columns: {})", listing())),
        }
    };
    let by_position = |i: usize, role: &str| -> std::result::Result<usize, String> {
        if i < l.width {
            Ok(i)
        } else {
            Err(format!(
                "no {role} column: {} column(s) ({}), name it with --{role}-col",
                l.width,
                listing()
            ))
        }
    };
    // Two columns and a sample time: the rows are the samples.
    let row_index_time = opts.time.is_none() && opts.ts.is_some() && l.width == 2;
    let time_col = match (&opts.time, row_index_time) {
        (Some(name), _) => Some(find(name, "time")?),
        (None, true) => None,
        (None, false) => Some(by_position(0, "time")?),
    };
    let shift = usize::from(time_col.is_some());
    let input_col = match &opts.input {
        Some(name) => find(name, "input")?,
        None => by_position(shift, "input")?,
    };
    let output_col = match &opts.output {
        Some(name) => find(name, "output")?,
        None => by_position(shift + 1, "output")?,
    };
    if let (Some(tc), Some(names)) = (time_col, l.names) {
        let index_like = INDEX_NAMES
            .iter()
            .any(|n| names[tc].eq_ignore_ascii_case(n));
        if index_like && opts.ts.is_none() {
            return Err(format!(
                "column '{}' holds sample indices: give the sample time with --ts",
                names[tc]
            ));
        }
    }
    if input_col == output_col || Some(input_col) == time_col || Some(output_col) == time_col {
        return Err("the time, input and output columns must be different".into());
    }
    Ok((time_col, input_col, output_col))
}

/// Reads a record from a MATLAB Level 5 MAT-file: vectors named by the options or the defaults
/// t/time, u/input, y/output; with `ts` and no time named, the samples are the vectors' elements.
pub fn load_mat(path: &Path, opts: &LoadOptions) -> Result<Record> {
    let source = path.display().to_string();
    let vars = mat::read(path)?;
    record_from_mat(&vars, &source, opts)
}

/// The record held by a MAT-file's variables (see [`load_mat`]).
pub fn record_from_mat(vars: &[mat::Variable], source: &str, opts: &LoadOptions) -> Result<Record> {
    let fail = |reason: String| Error::input(source, reason);
    if let Some(ts) = opts.ts {
        positive("--ts", ts).map_err(|e| fail(e.to_string()))?;
    }
    let listing = || {
        if vars.is_empty() {
            "none".to_string()
        } else {
            vars.iter()
                .map(|v| format!("{} ({})", v.name, v.shape()))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    let lookup = |name: &str| {
        vars.iter()
            .find(|v| v.name == name)
            .or_else(|| vars.iter().find(|v| v.name.eq_ignore_ascii_case(name)))
    };
    let pick = |given: &Option<String>, defaults: &[&str], role: &str| {
        let found = match given {
            Some(n) => lookup(n),
            None => defaults.iter().find_map(|d| lookup(d)),
        };
        found.ok_or_else(|| {
            let wanted = match given {
                Some(n) => format!("'{n}'"),
                None => defaults.join(" or "),
            };
            fail(format!(
                "no numeric variable {wanted} for the {role} (numeric arrays: {}; structs, cells and objects such as iddata are not read: save the signals as vectors)",
                listing()
            ))
        })
    };
    let time = if opts.time.is_none() && opts.ts.is_some() {
        None
    } else {
        match pick(&opts.time, &TIME_NAMES, "time") {
            Ok(v) => Some(v),
            Err(_) if opts.time.is_none() => {
                return Err(fail(format!(
                    "no time vector (t or time; numeric arrays: {}): name it with --time-col or give the sample time with --ts",
                    listing()
                )));
            }
            Err(e) => return Err(e),
        }
    };
    let input = pick(&opts.input, &INPUT_NAMES, "input")?;
    let output = pick(&opts.output, &OUTPUT_NAMES, "output")?;
    let vector = |v: &mat::Variable| -> Result<Vec<f64>> {
        if v.complex {
            return Err(fail(format!("variable '{}' is complex", v.name)));
        }
        let data = v.vector().ok_or_else(|| {
            fail(format!(
                "variable '{}' is a {} array, not a vector",
                v.name,
                v.shape()
            ))
        })?;
        if let Some(i) = data.iter().position(|x| !x.is_finite()) {
            return Err(fail(format!(
                "variable '{}', element {}: {} is not a finite number",
                v.name,
                i + 1,
                data[i]
            )));
        }
        Ok(data.to_vec())
    };
    let u = vector(input)?;
    let y = vector(output)?;
    let n = u.len();
    if y.len() != n {
        return Err(fail(format!(
            "'{}' has {} elements and '{}' {}",
            input.name,
            n,
            output.name,
            y.len()
        )));
    }
    let scale = opts.ts.unwrap_or(opts.time_unit.seconds());
    let t: Vec<f64> = match time {
        Some(tv) => {
            let t = vector(tv)?;
            if t.len() != n {
                return Err(fail(format!(
                    "'{}' has {} elements and '{}' {}",
                    tv.name,
                    t.len(),
                    input.name,
                    n
                )));
            }
            t.into_iter().map(|v| v * scale).collect()
        }
        None => (0..n).map(|k| k as f64 * scale).collect(),
    };
    if n < MIN_SAMPLES {
        return Err(fail(format!(
            "{n} sample(s); identification needs at least {MIN_SAMPLES}"
        )));
    }
    let ts = check_time(&t, |i| format!("element {}", i + 1)).map_err(|e| match e {
        Error::Invalid { reason, .. } => fail(reason),
        other => other,
    })?;
    Ok(Record {
        t,
        u,
        y,
        ts,
        input_name: input.name.clone(),
        output_name: output.name.clone(),
    })
}

/// Bytes of working memory identification needs per sample (record copies, model outputs,
/// residuals, the refinement's Jacobian and the ARX regressors), an upper estimate.
pub const BYTES_PER_SAMPLE: u64 = 512;

/// Fails, naming the sizes, when identifying `samples` samples would need more memory than the
/// run may allocate (`crate::limits::budget`: the memory available, or IBL_GPU_MEMORY_LIMIT).
pub fn check_memory(samples: usize, source: &str) -> Result<()> {
    let need = samples as u64 * BYTES_PER_SAMPLE;
    let avail = crate::limits::budget();
    if need > avail {
        return Err(Error::input(
            source,
            format!(
                "{samples} samples need about {} of memory to identify, more than the {} available",
                show_bytes(need),
                show_bytes(avail)
            ),
        ));
    }
    Ok(())
}

/// How the rest levels are removed before fitting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Offset {
    /// Subtract the levels before the input first changes: the record then starts at rest near 0.
    #[default]
    Initial,
    /// Subtract the means (the paper's "mean value of the data should be zero"); the process fits
    /// then estimate a constant output level, because a step response's mean is not its rest
    /// level (ARX has none: MATLAB's `arx` on mean-removed data).
    Mean,
    /// Keep the data as they are and estimate the output level.
    None,
}

/// Zero-phase Butterworth low-pass, run forward and backward (filtfilt).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Lowpass {
    pub cutoff_hz: f64,
    /// 1 or 2 (the forward-backward pass doubles it).
    pub order: usize,
}

/// Preprocessing, applied in this order: window, drift removal, offset removal, low-pass.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Preprocess {
    /// Keep samples with from <= t <= to (seconds, the record's time axis).
    pub from: Option<f64>,
    pub to: Option<f64>,
    /// Subtract the straight line fitted to the output before the input first changes.
    pub detrend: bool,
    pub offset: Offset,
    pub lowpass: Option<Lowpass>,
    /// With [`Offset::Initial`]: trust the removed rest level instead of estimating a residual
    /// output level in the fit. The rest level from a few noisy samples before the first change
    /// biases the gain, so by default every process fit estimates it.
    pub fixed_level: bool,
}

/// A record ready for fitting.
#[derive(Debug, Clone, PartialEq)]
pub struct Prepared {
    /// Times in seconds on the record's axis (for plots).
    pub t: Vec<f64>,
    pub u: Vec<f64>,
    pub y: Vec<f64>,
    pub ts: f64,
    /// The input level before the first sample: the models start at rest at this level.
    pub u_init: f64,
    /// Whether the process fits estimate a constant output level (all but `initial` with
    /// `fixed_level`).
    pub fit_level: bool,
    /// First sample whose input differs from the initial level (by a tenth of its range).
    pub first_change: usize,
    /// How the rest levels were removed.
    pub offset: Offset,
    /// Levels subtracted from u and y.
    pub u_offset: f64,
    pub y_offset: f64,
    pub input_name: String,
    pub output_name: String,
}

impl Prepared {
    pub fn len(&self) -> usize {
        self.y.len()
    }

    pub fn is_empty(&self) -> bool {
        self.y.is_empty()
    }

    /// Duration from the first input change to the last sample.
    pub fn span_after_first_change(&self) -> f64 {
        (self.len() - self.first_change) as f64 * self.ts
    }

    /// The first `n` samples, with the same offsets and rest (the estimation part of a split).
    pub fn head(&self, n: usize) -> Result<Prepared> {
        if n >= self.len() || n < MIN_SAMPLES {
            return Err(Error::invalid(
                "--split",
                format!(
                    "{n} estimation samples of {}; each part needs at least {MIN_SAMPLES}",
                    self.len()
                ),
            ));
        }
        if self.first_change >= n {
            return Err(Error::invalid(
                "--split",
                format!(
                    "the input first changes at sample {}, after the {n} estimation samples: nothing to identify from",
                    self.first_change
                ),
            ));
        }
        let mut p = self.clone();
        p.t.truncate(n);
        p.u.truncate(n);
        p.y.truncate(n);
        Ok(p)
    }
}

/// Smallest range that is not a constant: a relative 1e-12 of the signal's magnitude.
fn is_constant(v: &[f64]) -> Option<(f64, f64)> {
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        });
    let range = hi - lo;
    (range <= 1e-12 * hi.abs().max(lo.abs()).max(f64::MIN_POSITIVE)).then_some((lo, range))
}

/// Applies `pp` to `rec`. Fails on an empty window, a constant input (no excitation), a constant
/// output (no response), or a low-pass cut-off at or above the Nyquist frequency.
pub fn prepare(rec: &Record, pp: &Preprocess) -> Result<Prepared> {
    let from = pp.from.unwrap_or(f64::NEG_INFINITY);
    let to = pp.to.unwrap_or(f64::INFINITY);
    if from.is_nan() || to.is_nan() || from > to {
        return Err(Error::invalid(
            "--from/--to",
            format!("window [{from}, {to}] is empty"),
        ));
    }
    let keep: Vec<usize> = (0..rec.len())
        .filter(|&i| rec.t[i] >= from && rec.t[i] <= to)
        .collect();
    if keep.len() < MIN_SAMPLES {
        return Err(Error::invalid(
            "--from/--to",
            format!(
                "window [{from}, {to}] s holds {} sample(s) of the record's {:.6}..{:.6} s; at least {MIN_SAMPLES} are needed",
                keep.len(),
                rec.t[0],
                rec.t[rec.len() - 1]
            ),
        ));
    }
    let t: Vec<f64> = keep.iter().map(|&i| rec.t[i]).collect();
    let mut u: Vec<f64> = keep.iter().map(|&i| rec.u[i]).collect();
    let mut y: Vec<f64> = keep.iter().map(|&i| rec.y[i]).collect();

    if let Some((lo, _)) = is_constant(&u) {
        return Err(Error::invalid(
            format!("input '{}'", rec.input_name),
            format!(
                "constant ({lo}) over the {} samples used: no excitation (identification needs the input to change, with at least one sample before the change)",
                u.len()
            ),
        ));
    }
    if let Some((lo, _)) = is_constant(&y) {
        return Err(Error::invalid(
            format!("output '{}'", rec.output_name),
            format!(
                "constant ({lo}) over the {} samples used: no response to identify a model from",
                y.len()
            ),
        ));
    }
    let range = u.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v))
        - u.iter().fold(f64::INFINITY, |a, &v| a.min(v));
    // A tenth of the swing marks the first change, so that measurement noise on the input does not.
    let first_change = u
        .iter()
        .position(|&v| (v - u[0]).abs() > 0.1 * range)
        .unwrap_or(u.len());
    let pre = first_change;

    if pp.detrend {
        if pre < 3 {
            return Err(Error::invalid(
                "--detrend",
                format!(
                    "needs at least 3 samples before the input first changes at sample {first_change}"
                ),
            ));
        }
        let (a, b) = line_fit(&t[..pre], &y[..pre]);
        for (yi, ti) in y.iter_mut().zip(&t) {
            *yi -= a + b * ti;
        }
    }

    let (u_offset, y_offset) = match pp.offset {
        Offset::Initial => (mean(&u[..pre]), mean(&y[..pre])),
        Offset::Mean => (mean(&u), mean(&y)),
        Offset::None => (0.0, 0.0),
    };
    for v in &mut u {
        *v -= u_offset;
    }
    for v in &mut y {
        *v -= y_offset;
    }
    let u_init = mean(&u[..pre]);

    if let Some(lp) = pp.lowpass {
        let nyquist = 0.5 / rec.ts;
        if !(lp.cutoff_hz > 0.0 && lp.cutoff_hz < nyquist) {
            return Err(Error::invalid(
                "--lowpass",
                format!(
                    "cut-off {} Hz must lie in (0, {nyquist}) Hz (the Nyquist frequency)",
                    lp.cutoff_hz
                ),
            ));
        }
        let f = Butterworth::new(lp.cutoff_hz, rec.ts, lp.order)?;
        // Filtering both signals keeps y = G u: discrete LTI operators commute.
        u = f.filtfilt(&u);
        y = f.filtfilt(&y);
    }

    Ok(Prepared {
        t,
        u,
        y,
        ts: rec.ts,
        u_init,
        fit_level: !(pp.fixed_level && pp.offset == Offset::Initial),
        first_change,
        offset: pp.offset,
        u_offset,
        y_offset,
        input_name: rec.input_name.clone(),
        output_name: rec.output_name.clone(),
    })
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Least-squares line y = a + b t.
fn line_fit(t: &[f64], y: &[f64]) -> (f64, f64) {
    let tm = mean(t);
    let ym = mean(y);
    let sxx: f64 = t.iter().map(|ti| (ti - tm).powi(2)).sum();
    let sxy: f64 = t.iter().zip(y).map(|(ti, yi)| (ti - tm) * (yi - ym)).sum();
    let b = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    (ym - b * tm, b)
}

/// A digital Butterworth low-pass from the bilinear transform with pre-warping, in direct form II
/// transposed: `y[k] = b0 x[k] + z1`, ...
#[derive(Debug, Clone, PartialEq)]
pub struct Butterworth {
    /// Numerator b0..bn and denominator 1, a1..an.
    pub b: Vec<f64>,
    pub a: Vec<f64>,
}

impl Butterworth {
    pub fn new(cutoff_hz: f64, ts: f64, order: usize) -> Result<Self> {
        positive("low-pass cut-off", cutoff_hz)?;
        positive("Ts", ts)?;
        let k = (std::f64::consts::PI * cutoff_hz * ts).tan();
        if !(k.is_finite() && k > 0.0) {
            return Err(Error::invalid(
                "low-pass cut-off",
                "must be below the Nyquist frequency",
            ));
        }
        match order {
            1 => {
                let n = 1.0 / (1.0 + k);
                Ok(Butterworth {
                    b: vec![k * n, k * n],
                    a: vec![1.0, (k - 1.0) * n],
                })
            }
            2 => {
                let r2 = std::f64::consts::SQRT_2;
                let n = 1.0 / (1.0 + r2 * k + k * k);
                let b0 = k * k * n;
                Ok(Butterworth {
                    b: vec![b0, 2.0 * b0, b0],
                    a: vec![1.0, 2.0 * (k * k - 1.0) * n, (1.0 - r2 * k + k * k) * n],
                })
            }
            _ => Err(Error::invalid(
                "low-pass order",
                format!("{order}; 1 or 2 are supported"),
            )),
        }
    }

    /// One causal pass, its state started at the steady state for the constant input `x[0]` so
    /// that a signal at rest does not ring.
    pub fn filter(&self, x: &[f64]) -> Vec<f64> {
        let n = self.a.len() - 1;
        let x0 = x.first().copied().unwrap_or(0.0);
        // DC gain is 1: at steady state y = x = x0, and z_i = sum_{j>=i} (b_j - a_j) x0.
        let mut z: Vec<f64> = (1..=n)
            .map(|i| (i..=n).map(|j| self.b[j] - self.a[j]).sum::<f64>() * x0)
            .collect();
        let mut out = Vec::with_capacity(x.len());
        for &xi in x {
            let yi = self.b[0] * xi + z[0];
            for i in 0..n {
                let next = if i + 1 < n { z[i + 1] } else { 0.0 };
                z[i] = self.b[i + 1] * xi - self.a[i + 1] * yi + next;
            }
            out.push(yi);
        }
        out
    }

    /// Forward-backward (zero-phase) filtering with odd reflection at both ends, as scipy's
    /// `filtfilt` does, so that the ends keep their level and slope.
    pub fn filtfilt(&self, x: &[f64]) -> Vec<f64> {
        let n = x.len();
        if n < 2 {
            return x.to_vec();
        }
        let pad = (3 * self.a.len()).min(n - 1);
        let mut ext = Vec::with_capacity(n + 2 * pad);
        ext.extend((1..=pad).rev().map(|i| 2.0 * x[0] - x[i]));
        ext.extend_from_slice(x);
        ext.extend((1..=pad).map(|i| 2.0 * x[n - 1] - x[n - 1 - i]));
        let mut fwd = self.filter(&ext);
        fwd.reverse();
        let mut back = self.filter(&fwd);
        back.reverse();
        back[pad..pad + n].to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn butterworth_has_unit_dc_gain_and_half_power_at_cutoff() {
        for order in [1, 2] {
            let f = Butterworth::new(2.0, 0.01, order).unwrap();
            let dc = f.b.iter().sum::<f64>() / f.a.iter().sum::<f64>();
            assert!((dc - 1.0).abs() < 1e-12, "order {order}: DC gain {dc}");
            // |H(e^{j w Ts})| at the cut-off is 1/sqrt(2) for every Butterworth order.
            let w = 2.0 * std::f64::consts::PI * 2.0 * 0.01;
            let h = |c: &[f64]| {
                let (re, im) = c.iter().enumerate().fold((0.0, 0.0), |(r, i), (k, ck)| {
                    (r + ck * (w * k as f64).cos(), i - ck * (w * k as f64).sin())
                });
                (re * re + im * im).sqrt()
            };
            let mag = h(&f.b) / h(&f.a);
            assert!(
                (mag - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-12,
                "order {order}: {mag}"
            );
        }
    }

    #[test]
    fn filtfilt_has_no_phase_lag() {
        // A 0.5 Hz sine through a 5 Hz zero-phase filter keeps its zero crossings.
        let ts = 0.01;
        let x: Vec<f64> = (0..1000)
            .map(|k| (std::f64::consts::PI * k as f64 * ts).sin())
            .collect();
        let f = Butterworth::new(5.0, ts, 2).unwrap();
        let y = f.filtfilt(&x);
        for k in 200..800 {
            assert!((y[k] - x[k]).abs() < 2e-3, "k {k}: {} vs {}", y[k], x[k]);
        }
    }
}
