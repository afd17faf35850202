//! The gain flags of every command that takes gains (simulate, track, margins, export): the
//! parallel gains, the ideal form's Ti and Td, and `--gains FILE` (a small gains file or a
//! report with best gains, `FILE#ARM` for one of a report's arms) with `--label`. Flags win over
//! files: each gain flag replaces that gain in every set.

use anyhow::{Result, bail};
use clap::Args;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::error::non_negative;
use ibl_gpu::io::gains;

#[derive(Debug, Clone, Default, Args)]
pub struct GainArgs {
    /// Proportional gain [default: the paper's 0.6733, or the --gains file's]
    #[arg(long, allow_hyphen_values = true, help_heading = "Gains")]
    pub kp: Option<f64>,
    /// Derivative gain (parallel form) [default: the paper's 0.7145]
    #[arg(
        long,
        conflicts_with = "td",
        allow_hyphen_values = true,
        help_heading = "Gains"
    )]
    pub kd: Option<f64>,
    /// Integral gain (parallel form) [default: the paper's 0.0952]
    #[arg(
        long,
        conflicts_with = "ti",
        allow_hyphen_values = true,
        help_heading = "Gains"
    )]
    pub ki: Option<f64>,
    /// Integral time of the ideal form kp (1 + 1/(Ti s) + Td s); `inf` for none
    #[arg(long, allow_hyphen_values = true, help_heading = "Gains")]
    pub ti: Option<f64>,
    /// Derivative time of the ideal form
    #[arg(long, allow_hyphen_values = true, help_heading = "Gains")]
    pub td: Option<f64>,
    /// Gains from a file: `kp kd ki` or `kp ti td` (TOML or JSON, e.g. tune's gains.toml) or a
    /// JSON report with best gains (tune, robust, damper, simulate, track; FILE#ARM picks one of
    /// several, e.g. report.json#nominal or report.json#step-ideal)
    #[arg(long = "gains", value_name = "FILE", help_heading = "Gains")]
    pub files: Vec<String>,
    /// Name of the matching --gains set in tables, CSV columns and legends
    #[arg(long = "label", value_name = "NAME", help_heading = "Gains")]
    pub labels: Vec<String>,
}

fn checked(g: Gains) -> Result<Gains> {
    non_negative("kp", g.kp)?;
    non_negative("kd", g.kd)?;
    non_negative("ki", g.ki)?;
    Ok(g)
}

/// One set of gains and its name.
#[derive(Debug, Clone, PartialEq)]
pub struct GainSet {
    pub label: String,
    pub gains: Gains,
    /// Where the gains came from, for the header.
    pub source: String,
}

impl GainArgs {
    fn any_flag(&self) -> bool {
        self.kp.is_some()
            || self.kd.is_some()
            || self.ki.is_some()
            || self.ti.is_some()
            || self.td.is_some()
    }

    /// The flags over `base`: a gain flag replaces that gain; Ti and Td set ki = kp / Ti and
    /// kd = kp Td from the resulting kp.
    fn over(&self, base: Gains) -> Result<Gains> {
        let mut g = base;
        if let Some(kp) = self.kp {
            g.kp = kp;
        }
        if let Some(kd) = self.kd {
            g.kd = kd;
        }
        if let Some(ki) = self.ki {
            g.ki = ki;
        }
        if let Some(ti) = self.ti {
            g.ki = Gains::from_ideal(g.kp, ti, 0.0)?.ki;
        }
        if let Some(td) = self.td {
            g.kd = Gains::from_ideal(g.kp, f64::INFINITY, td)?.kd;
        }
        checked(g)
    }

    /// Every set the flags name: one per `--gains` file (flags applied over each), else one
    /// from the flags over the paper's gains (the ideal form with no Ti given has no integral).
    pub fn sets(&self) -> Result<Vec<GainSet>> {
        if self.labels.len() > self.files.len().max(1) {
            bail!(
                "{} --label for {} gain set(s): one --label per --gains",
                self.labels.len(),
                self.files.len().max(1)
            );
        }
        if self.files.is_empty() {
            let g = if self.ti.is_some() || self.td.is_some() {
                let kp = self.kp.unwrap_or(Gains::PAPER.kp);
                checked(Gains::from_ideal(
                    kp,
                    self.ti.unwrap_or(f64::INFINITY),
                    self.td.unwrap_or(0.0),
                )?)?
            } else {
                self.over(Gains::PAPER)?
            };
            let source = if self.any_flag() {
                "the gain flags"
            } else {
                "the paper's gains (no --gains or gain flags)"
            };
            let label = self.labels.first().cloned().unwrap_or_else(|| {
                if self.any_flag() {
                    "given gains".into()
                } else {
                    "paper".into()
                }
            });
            return Ok(vec![GainSet {
                label,
                gains: g,
                source: source.into(),
            }]);
        }
        let mut out = Vec::with_capacity(self.files.len());
        for (i, spec) in self.files.iter().enumerate() {
            let f = gains::load(spec)?;
            let g = self.over(f.gains)?;
            let label = self.labels.get(i).cloned().unwrap_or(f.label);
            let mut source = match &f.command {
                Some(c) => format!("{spec} (a {c} report)"),
                None => spec.clone(),
            };
            if self.any_flag() {
                source.push_str(", with the gain flags over it");
            }
            out.push(GainSet {
                label,
                gains: g,
                source,
            });
        }
        let mut seen = std::collections::HashSet::new();
        for s in &out {
            if !seen.insert(s.label.as_str()) {
                bail!(
                    "two gain sets are both labelled '{}': give --label for each --gains",
                    s.label
                );
            }
        }
        Ok(out)
    }

    /// The one set of a command that takes one.
    pub fn one(&self, command: &str) -> Result<GainSet> {
        if self.files.len() > 1 {
            bail!("{command} takes one --gains, not {}", self.files.len());
        }
        Ok(self.sets()?.remove(0))
    }
}
