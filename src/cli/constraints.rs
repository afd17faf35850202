//! The robustness-limit flags of `tune` and `robust` (`--ms-max`, `--pm-min`, `--gm-min`), over
//! the `[constraints]` table of `--config`.

use clap::Args;

use ibl_gpu::freq::constraints::Constraints;
use ibl_gpu::io::config::Settings;

#[derive(Debug, Clone, Default, Args)]
pub struct ConstraintArgs {
    /// Tune under a maximum sensitivity limit Ms <= X (> 1; e.g. 1.4): every individual's Ms and
    /// closed-loop stability are computed on the evaluator, infeasible ones rank behind every
    /// feasible one (modern GA) or pay a penalty (paper GA); the winner is checked in f64
    #[arg(
        long,
        value_name = "X",
        allow_hyphen_values = true,
        help_heading = "Robustness limits"
    )]
    pub ms_max: Option<f64>,
    /// Tune under a phase margin limit in degrees at every gain crossover, in (0, 180)
    #[arg(
        long,
        value_name = "DEG",
        allow_hyphen_values = true,
        help_heading = "Robustness limits"
    )]
    pub pm_min: Option<f64>,
    /// Tune under a gain margin limit, a ratio > 1 (2 = 6 dB)
    #[arg(
        long,
        value_name = "RATIO",
        allow_hyphen_values = true,
        help_heading = "Robustness limits"
    )]
    pub gm_min: Option<f64>,
}

impl ConstraintArgs {
    /// The settings' `[constraints]` with the flags over them, validated.
    pub fn resolve(&self, settings: &Settings) -> ibl_gpu::Result<Constraints> {
        let mut c = settings.constraints;
        c.ms_max = self.ms_max.or(c.ms_max);
        c.pm_min = self.pm_min.or(c.pm_min);
        c.gm_min = self.gm_min.or(c.gm_min);
        c.validate()?;
        Ok(c)
    }
}

/// The limits as a user would write them ("Ms <= 1.4, PM >= 60 deg").
pub fn describe(k: &Constraints) -> String {
    let mut limits = Vec::new();
    if let Some(v) = k.ms_max {
        limits.push(format!("Ms <= {v}"));
    }
    if let Some(v) = k.pm_min {
        limits.push(format!("PM >= {v} deg"));
    }
    if let Some(v) = k.gm_min {
        limits.push(format!("GM >= {v}"));
    }
    limits.join(", ")
}

/// What a constrained run prints about its winner.
pub fn print_constrained(c: &ibl_gpu::experiments::tune::ConstrainedOutcome) {
    println!(
        "constraints {} ({:?} ranking; margins on the {}, {:.3} s): f64 check {}{}",
        describe(&c.constraints),
        c.ranking,
        c.margin_device,
        c.margin_s,
        if c.feasible { "met" } else { "MISSED" },
        if c.disagrees {
            " (the f32 batch's verdict differs)"
        } else {
            ""
        }
    );
    for v in &c.violations {
        println!("  {v}");
    }
    if let Some(last) = c.feasible_per_generation.last() {
        let n = c.final_population.feasible.len();
        println!(
            "  feasible: {last} of {n} in the last generation (f32 batch), {} re-scored candidates (f64)",
            c.feasible_candidates
        );
    }
    if c.feasible_candidates == 0 {
        println!("  no re-scored candidate meets the limits in f64");
    }
    if let Some(f) = &c.fallback {
        println!("  warning: {f}");
    }
}
