//! Subcommands, one file each. Each `run` returns `anyhow::Result`; `main` prints the error.

use clap::{Parser, Subcommand};

pub mod args;
mod identify;
mod simulate;
mod track;

#[derive(Debug, Parser)]
#[command(
    name = "ibl-gpu",
    version,
    about = "Identify, GA-tune and check the PID controller of a prosthetic knee (GPU or CPU)"
)]
pub struct Cli {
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
}

pub fn run() -> anyhow::Result<()> {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        // Help and version print and exit 0; usage errors exit 2 with clap's message.
        Err(e) => e.exit(),
    };
    match cli.command {
        Command::Simulate(a) => simulate::run(a),
        Command::Identify(a) => identify::run(a),
        Command::Track(a) => track::run(a),
    }
}
