//! Subcommands, one file each. Each `run` returns `anyhow::Result`; `main` prints the error.

use clap::{Parser, Subcommand};

pub mod args;
mod bench;
mod check_device;
mod constraints;
mod damper;
mod devices;
mod export;
pub mod gains;
mod identify;
mod landscape;
mod margins;
pub mod report;
mod reproduce;
mod robust;
mod simulate;
mod sweep;
mod track;
mod tune;

#[derive(Debug, Parser)]
#[command(
    name = "ibl-gpu",
    version,
    about = "Identify, GA-tune and check the PID controller of a prosthetic knee (GPU or CPU)"
)]
pub struct Cli {
    /// Size of every figure drawn, in pixels (e.g. 1200x800) [default: each figure's own]
    #[arg(long, global = true, value_name = "WxH")]
    pub plot_size: Option<String>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate the closed loop with given PID gains: J, its terms, step metrics, CSV, plot.
    Simulate(simulate::SimulateArgs),
    /// Identify process models and ARX from a step-response record (the paper's section 3).
    Identify(identify::IdentifyArgs),
    /// Track the normal knee gait over several strides (the paper's section 5), optionally with feedforward.
    Track(track::TrackArgs),
    /// Tune over an ensemble of uncertain plants (mean, worst case or CVaR) and compare with the nominal winner on a held-out ensemble.
    Robust(robust::RobustArgs),
    /// What the MR damper's constraint costs: step and gait tuned with the ideal actuator and with the damper, same drive (inverse unless --drive).
    Damper(damper::DamperArgs),
    /// List the GPU adapters (backend, type, limits) and say which one `--device auto` uses.
    Devices(devices::DevicesArgs),
    /// GA-tune the PID gains: best gains (J re-scored in f64), J terms, step metrics, history.
    Tune(Box<tune::TuneArgs>),
    /// The paper's tuning experiment under every delay mode and loop order, as a report.
    Reproduce(reproduce::ReproduceArgs),
    /// J on a dense grid of the box: its minimum and heatmap slices through it.
    Landscape(landscape::LandscapeArgs),
    /// Gain, phase and delay margins, Ms, Mt and bandwidth of the loop with given gains; Bode and Nyquist.
    Margins(margins::MarginsArgs),
    /// Export the controller for a target: C99 source (--format c), or C(z), the difference equation and C(s) (--format tf or json).
    Export(export::ExportArgs),
    /// Time whole GA runs at several population sizes on the CPU and the GPU.
    Bench(bench::BenchArgs),
    /// Check the GPU against the CPU kernel (every plant order, the GA passes) and time both.
    CheckDevice(check_device::CheckDeviceArgs),
    /// Run a cohort sweep's cases (sharded for Slurm or Kubernetes, resumable), or merge its records.
    Sweep(sweep::SweepArgs),
}

/// Help and version print and exit 0 (and a bare `ibl-gpu` prints its help); an argument error
/// becomes one line with a pointer to `--help`, printed by `main` like any other error.
fn usage_error(e: clap::Error) -> anyhow::Error {
    use clap::error::ErrorKind;
    match e.kind() {
        ErrorKind::DisplayHelp
        | ErrorKind::DisplayVersion
        | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand => e.exit(),
        _ => {
            // The message is the text before clap's usage block; some kinds (missing required
            // arguments) list the arguments on the lines after the first.
            let text = e.render().to_string();
            let lines: Vec<&str> = text
                .lines()
                .map(str::trim)
                .take_while(|l| !l.starts_with("Usage:") && !l.starts_with("tip:"))
                .filter(|l| !l.is_empty())
                .collect();
            let joined = if lines.is_empty() {
                "invalid arguments".to_string()
            } else {
                lines.join(" ")
            };
            let first = joined.strip_prefix("error: ").unwrap_or(&joined);
            anyhow::anyhow!("{first} (see --help)")
        }
    }
}

pub fn run() -> anyhow::Result<()> {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => return Err(usage_error(e)),
    };
    if let Some(s) = &cli.plot_size {
        let (w, h) = ibl_gpu::io::plot::parse_size(s)?;
        ibl_gpu::io::plot::set_size(w, h)?;
    }
    match cli.command {
        Command::Simulate(a) => simulate::run(a),
        Command::Identify(a) => identify::run(a),
        Command::Track(a) => track::run(a),
        Command::Robust(a) => robust::run(a),
        Command::Damper(a) => damper::run(a),
        Command::Devices(a) => devices::run(a),
        Command::Tune(a) => tune::run(*a),
        Command::Reproduce(a) => reproduce::run(a),
        Command::Landscape(a) => landscape::run(a),
        Command::Bench(a) => bench::run(a),
        Command::Margins(a) => margins::run(a),
        Command::Export(a) => export::run(a),
        Command::CheckDevice(a) => check_device::run(a),
        Command::Sweep(a) => sweep::run(a),
    }
}
