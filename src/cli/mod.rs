//! Subcommands, one file each. Each `run` returns `anyhow::Result`; `main` prints the error.

use clap::{Parser, Subcommand};

pub mod args;
mod simulate;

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
}

pub fn run() -> anyhow::Result<()> {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        // Help and version print and exit 0; usage errors exit 2 with clap's message.
        Err(e) => e.exit(),
    };
    match cli.command {
        Command::Simulate(a) => simulate::run(a),
    }
}
