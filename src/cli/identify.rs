//! `ibl-gpu identify`: process models and ARX from a lab record of any input (the paper's
//! section 3), with validation data and a residual analysis.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use ibl_gpu::identify::{
    self, ArxSearch, Criterion, LoadOptions, Lowpass, Offset, Options, Preprocess, Search,
    TimeUnit, Validation, load, parse_models, prepare, process::MAX_CANDIDATES, report,
};
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::table::{Delimiter, Format};

#[derive(Debug, Args)]
pub struct IdentifyArgs {
    /// Record: a CSV (time, input, output; columns 1, 2, 3 unless named) or a MATLAB .mat file
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
    /// Column holding the time (or, with --ts, the sample index): a header name or a 1-based
    /// position; in a .mat file a variable name [default: t or time]
    #[arg(long, value_name = "NAME|N")]
    pub time_col: Option<String>,
    /// Column holding the input (e.g. torque) [.mat default: u or input]
    #[arg(long, value_name = "NAME|N")]
    pub input_col: Option<String>,
    /// Column holding the output (e.g. knee angle) [.mat default: y or output]
    #[arg(long, value_name = "NAME|N")]
    pub output_col: Option<String>,
    /// Sample time in seconds: the time column holds sample indices, or there is none (a
    /// two-column CSV or a .mat file without t: the sample number)
    #[arg(long, value_name = "SECONDS")]
    pub ts: Option<f64>,
    /// Unit of the time column
    #[arg(long, value_enum, default_value_t = TimeUnit::S)]
    pub time_unit: TimeUnit,
    /// Field separator of a CSV [default: sniffed]
    #[arg(long, value_enum, default_value_t = Delimiter::Auto)]
    pub delimiter: Delimiter,
    /// Numbers are written with a decimal comma (detected when unambiguous)
    #[arg(long)]
    pub decimal_comma: bool,
    /// The CSV has no header line: its first line is data, columns go by position
    #[arg(long)]
    pub no_header: bool,
    /// Unit of the input, for the report (e.g. "N m") [default: the column name]
    #[arg(long)]
    pub input_unit: Option<String>,
    /// Unit of the output, for the report (e.g. deg) [default: the column name]
    #[arg(long)]
    pub output_unit: Option<String>,
    /// Use only samples at or after this time (seconds, the file's clock)
    #[arg(long, value_name = "SECONDS")]
    pub from: Option<f64>,
    /// Use only samples at or before this time
    #[arg(long, value_name = "SECONDS")]
    pub to: Option<f64>,
    /// Rest levels to remove: before the input first changes (initial), the means (mean; a level is fitted), none
    #[arg(long, value_enum, default_value_t = Offset::Initial)]
    pub offset: Offset,
    /// With --offset initial: trust the removed rest level (no output level estimated in the fit)
    #[arg(long)]
    pub fixed_level: bool,
    /// Subtract the straight line fitted to the output before the input first changes (a slow drift)
    #[arg(long)]
    pub detrend: bool,
    /// Zero-phase Butterworth low-pass cut-off in Hz, applied to input and output alike
    #[arg(long, value_name = "HZ")]
    pub lowpass: Option<f64>,
    /// Order of that filter (1 or 2; forward-backward doubles it)
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub lowpass_order: u8,
    /// A second experiment to validate on (read and preprocessed like FILE): the winner is the
    /// best fit % there
    #[arg(long, value_name = "FILE", conflicts_with = "split")]
    pub validate: Option<PathBuf>,
    /// Estimate on this fraction of the record and validate on the rest (e.g. 0.7)
    #[arg(long, value_name = "FRACTION")]
    pub split: Option<f64>,
    /// Models to fit: a list of P1D, P2D, P2DU, P3D, P1DZ, P2DZ, ARX, or "all"
    #[arg(long, default_value = "all")]
    pub models: String,
    /// ARX orders searched: NA,NB,NK, each a number or LO:HI (the delay as MATLAB's delayest picks it)
    #[arg(long, default_value = "1:4,1:4,0:20")]
    pub arx: String,
    /// How the winner is chosen without validation data
    #[arg(long, value_enum, default_value_t = Criterion::Aic)]
    pub select: Criterion,
    /// Candidates per process model in the batch global search
    #[arg(long, default_value_t = 4096, value_parser = clap::value_parser!(u64).range(1..=MAX_CANDIDATES as u64))]
    pub candidates: u64,
    /// Best distinct candidates refined by Levenberg-Marquardt
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub starts: u64,
    /// Largest delay searched, in seconds [default: from the data]
    #[arg(long, value_name = "SECONDS")]
    pub max_delay: Option<f64>,
    /// Lags of the residual analysis
    #[arg(long, default_value_t = identify::resid::DEFAULT_LAGS as u64, value_parser = clap::value_parser!(u64).range(1..=1000))]
    pub lags: u64,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
    /// Draw the data against every model, the residuals and their correlations (.svg or .png)
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
    /// Write every model as a plant file into this folder (NAME.json; ARX as a discrete model),
    /// or, for a name ending in .json, the winner alone
    #[arg(long, value_name = "DIR|FILE.json")]
    pub out: Option<PathBuf>,
}

/// Where `--out` writes.
enum Out {
    Dir(PathBuf),
    File(PathBuf),
}

/// Checks the output paths (and locks an output folder) before any work, so that a bad one
/// costs nothing; `outputs` then publishes them together.
fn plan_outputs(a: &IdentifyArgs, outputs: &mut Outputs) -> Result<Option<Out>> {
    if let Some(p) = &a.plot {
        outputs.plot(p).context("--plot")?;
    }
    let Some(o) = &a.out else { return Ok(None) };
    let json = o
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if json && !o.is_dir() {
        outputs.file(o).context("--out")?;
        return Ok(Some(Out::File(o.clone())));
    }
    if o.exists() && !o.is_dir() {
        bail!(
            "--out {}: is a file; give a folder for every model, or a name ending in .json for the winner",
            o.display()
        );
    }
    outputs.folder(o).context("--out")?;
    Ok(Some(Out::Dir(o.clone())))
}

/// "P2D" -> "P2D.json", "ARX[2 2 1]" -> "ARX.json".
fn file_name(model: &str) -> String {
    let stem: String = model
        .chars()
        .take_while(|c| c.is_ascii_alphanumeric())
        .collect();
    format!("{stem}.json")
}

pub fn run(a: IdentifyArgs) -> Result<()> {
    if let Some(f) = a.split
        && !(f > 0.0 && f < 1.0)
    {
        bail!("invalid --split: {f}: the estimation fraction must lie strictly between 0 and 1");
    }
    let load_opts = LoadOptions {
        time: a.time_col.clone(),
        input: a.input_col.clone(),
        output: a.output_col.clone(),
        ts: a.ts,
        time_unit: a.time_unit,
        format: Format {
            delimiter: a.delimiter,
            decimal_comma: a.decimal_comma,
            no_header: a.no_header,
            ..Format::default()
        },
    };
    let opts = Options {
        models: parse_models(&a.models)?,
        search: Search {
            candidates: a.candidates as usize,
            starts: a.starts as usize,
            max_delay: a.max_delay,
            ..Search::default()
        },
        arx: a.arx.parse::<ArxSearch>()?,
        select: a.select,
        lags: a.lags as usize,
    };
    opts.search.validate()?;
    let mut outputs = Outputs::new();
    let out = plan_outputs(&a, &mut outputs)?;
    let rec = load(&a.file, &load_opts)?;
    let pp = Preprocess {
        from: a.from,
        to: a.to,
        detrend: a.detrend,
        offset: a.offset,
        fixed_level: a.fixed_level,
        lowpass: a.lowpass.map(|cutoff_hz| Lowpass {
            cutoff_hz,
            order: a.lowpass_order as usize,
        }),
    };
    let mut data = prepare(&rec, &pp).with_context(|| a.file.display().to_string())?;
    let val_data = match &a.validate {
        Some(p) => {
            let vrec = load(p, &load_opts)?;
            let vpp = Preprocess {
                from: None,
                to: None,
                ..pp.clone()
            };
            Some(prepare(&vrec, &vpp).with_context(|| p.display().to_string())?)
        }
        None => None,
    };
    if let Some(u) = &a.input_unit {
        data.input_name = u.clone();
    }
    if let Some(u) = &a.output_unit {
        data.output_name = u.clone();
    }
    let validation = match (&val_data, a.split) {
        (Some(v), _) => Validation::Data(v),
        (None, Some(f)) => Validation::Split(f),
        (None, None) => Validation::None,
    };
    let id = identify::identify_with(&data, validation, &opts)?;

    // Everything is rendered before anything is written.
    let files: Vec<(PathBuf, String, String)> = match &out {
        None => Vec::new(),
        Some(Out::File(p)) => {
            let m = id.winner();
            let text = serde_json::to_string_pretty(&report::model_file(m, &id, &data))?;
            vec![(p.clone(), text + "\n", m.name.clone())]
        }
        Some(Out::Dir(d)) => id
            .models
            .iter()
            .map(|m| {
                let text = serde_json::to_string_pretty(&report::model_file(m, &id, &data))?;
                Ok((d.join(file_name(&m.name)), text + "\n", m.name.clone()))
            })
            .collect::<Result<_>>()?,
    };
    if let Some(path) = &a.plot {
        outputs.put(path, report::render_plot(path, &id, &data)?)?;
    }
    for (path, text, _) in &files {
        outputs.put(path, text.clone().into_bytes())?;
    }
    outputs.publish()?;

    if a.json {
        let mut v = report::to_json(&id, &data);
        v["version"] = ibl_gpu::VERSION.into();
        v["source"] = a.file.display().to_string().into();
        v["validate"] = a.validate.as_ref().map(|p| p.display().to_string()).into();
        v["split"] = a.split.into();
        v["options"] = serde_json::to_value(&opts)?;
        v["preprocess"] = serde_json::to_value(&pp)?;
        v["format"] = serde_json::to_value(&load_opts.format)?;
        super::report::stamp(&mut v);
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("ibl-gpu {} identify {}", ibl_gpu::VERSION, a.file.display());
    println!(
        "{} samples at Ts = {} s ({} .. {} s), input first changes at sample {}; input '{}', output '{}'",
        data.len(),
        (data.ts * 1e9).round() / 1e9,
        data.t[0],
        data.t[data.len() - 1],
        data.first_change,
        rec.input_name,
        rec.output_name
    );
    match (&a.validate, a.split) {
        (Some(p), _) => println!(
            "validation: {} ({} samples)",
            p.display(),
            id.validation.as_ref().map_or(0, |v| v.y.len())
        ),
        (None, Some(f)) => println!(
            "validation: the last {} samples (estimation on the first {}, --split {f})",
            id.validation.as_ref().map_or(0, |v| v.y.len()),
            id.estimation_samples
        ),
        (None, None) => {}
    }
    println!(
        "removed offsets: input {}, output {} ({}{}{})",
        data.u_offset,
        data.y_offset,
        match a.offset {
            Offset::Initial => "levels before the input first changes",
            Offset::Mean => "means",
            Offset::None => "none",
        },
        if a.detrend { ", drift removed" } else { "" },
        a.lowpass.map_or(String::new(), |f| format!(
            ", zero-phase low-pass {f} Hz order {}",
            a.lowpass_order
        ))
    );
    println!();
    print!("{}", report::table(&id, &data));
    for (path, _, name) in &files {
        println!("wrote {name} to {}", path.display());
    }
    if let Some(path) = &a.plot {
        println!("wrote {}", path.display());
    }
    Ok(())
}
