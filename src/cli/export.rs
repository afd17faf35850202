//! `ibl-gpu export`: the controller for a target, as C99 source (`--format c`: ibl_pid.h,
//! ibl_pid.c) or as transfer functions and the difference equation (`--format tf`: MATLAB and
//! python-control lines; `--format json`: the same as a report).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;

use ibl_gpu::export::Target;
use ibl_gpu::export::c::{CType, generate};
use ibl_gpu::export::tf::{script, transfer};
use ibl_gpu::io::output::Outputs;

use super::args::SimArgs;
use super::gains::GainArgs;
use super::report::stamp;

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub gains: GainArgs,
    #[command(flatten)]
    pub sim: SimArgs,
    /// What to write: c (ibl_pid.h and ibl_pid.c), tf (C(z), C(s) and the difference equation as
    /// MATLAB / python-control lines), json (the same as a JSON report)
    #[arg(long, value_name = "c|tf|json", default_value = "c")]
    pub format: String,
    /// Folder to write into (ibl_pid.h + ibl_pid.c, ibl_pid_tf.txt or ibl_pid.json); without it the
    /// text goes to stdout
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Arithmetic of the C code [default: float]
    #[arg(long, value_enum)]
    pub c_type: Option<CType>,
}

pub fn run(a: ExportArgs) -> Result<()> {
    let format = a.format.trim().to_ascii_lowercase();
    if !["c", "tf", "json"].contains(&format.as_str()) {
        bail!(
            "--format {}: unknown export format (c, tf or json)",
            a.format
        );
    }
    if let Some(dir) = &a.out
        && dir.exists()
        && !dir.is_dir()
    {
        bail!("--out {}: is a file, not a folder", dir.display());
    }
    let set = a.gains.one("export")?;
    let settings = a.sim.settings()?;
    // The tuning's Ts is the configuration's; --ts is the target's.
    let tuned_ts = match &a.sim.config {
        Some(p) => ibl_gpu::io::config::Settings::load(p)?.simulation.ts,
        None => ibl_gpu::io::config::Simulation::default().ts,
    };
    let target = Target::new(
        set.gains,
        settings.controller,
        settings.simulation.ts,
        tuned_ts,
    )?;
    let provenance = vec![
        format!("gains from {}", set.source),
        match &a.sim.config {
            Some(p) => format!("configuration {}", p.display()),
            None => "configuration: the defaults and flags".into(),
        },
        format!("command line: {}", super::report::command_line().join(" ")),
    ];
    let files: Vec<(&str, String)> = match format.as_str() {
        "c" => {
            let src = generate(&target, a.c_type.unwrap_or_default(), &provenance);
            vec![("ibl_pid.h", src.header), ("ibl_pid.c", src.source)]
        }
        "tf" => vec![("ibl_pid_tf.txt", script(&transfer(&target)))],
        _ => {
            let mut v = serde_json::json!({
                "version": ibl_gpu::VERSION,
                "command": "export",
                "gains": set.gains,
                "gains_source": set.source,
                "target": target,
                "resampled": target.resampled(),
                "transfer": transfer(&target),
                "settings": settings,
            });
            stamp(&mut v);
            vec![("ibl_pid.json", serde_json::to_string_pretty(&v)? + "\n")]
        }
    };
    match &a.out {
        None => {
            for (name, text) in &files {
                if files.len() > 1 {
                    println!("/* ---- {name} ---- */");
                }
                print!("{text}");
            }
        }
        Some(dir) => {
            // The header and the source appear together or not at all (docs: --out DIR is one
            // output folder, replaced as a whole).
            let mut outputs = Outputs::new();
            outputs.folder(dir).context("--out")?;
            for (name, text) in &files {
                outputs.put(&dir.join(name), text.clone().into_bytes())?;
            }
            outputs.publish()?;
            if target.resampled() {
                eprintln!(
                    "note: exported at Ts = {} s, tuned at {} s: the continuous gains are kept and the law re-evaluated at the new Ts (docs/export.md)",
                    target.ts, target.tuned_ts
                );
            }
            println!(
                "wrote {}",
                files
                    .iter()
                    .map(|(n, _)| dir.join(n).display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    Ok(())
}
