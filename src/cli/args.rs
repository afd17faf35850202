//! What the subcommands share: the flags of every command that simulates (the paper's values as
//! defaults; `--config FILE` supplies them from TOML, flags override it), the search box, the
//! device, a study's GA size, image formats, and the progress bar the studies report to.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use ibl_gpu::control::controller::{Actuator, AntiWindup, DerivativeOn, LoopOrder};
use ibl_gpu::control::drive::DriveSource;
use ibl_gpu::control::objective::{ObjectiveKind, Penalty};
use ibl_gpu::eval::batch::{BatchEvaluator, Problem};
use ibl_gpu::eval::select::{Device, DeviceChoice, DeviceInfo, Probe};
use ibl_gpu::experiments::{EvaluatorFactory, StudyObserver};
use ibl_gpu::ga::{Bounds, GaConfig, GaKind, GenerationStats};
use ibl_gpu::io::config::{Settings, load_plant};
use ibl_gpu::plant::discretise::DelayMode;
use ibl_gpu::setup::{self, GaDefaults};

#[derive(Debug, Clone, Default, Args)]
pub struct SimArgs {
    /// Problem file (TOML; .json also read): [plant], [simulation], [controller], [objective], ...
    #[arg(long, value_name = "FILE", help_heading = "Problem")]
    pub config: Option<PathBuf>,
    /// Plant file (JSON or TOML): a model such as {"type": "P2D", "Kp": .., "Tp1": .., "Tp2": .., "Td": ..}
    /// or `identify --out` output. Default: the paper's model 21.635 e^{-0.15 s}/(7.733 s^2 + 7.23 s + 1).
    #[arg(long, value_name = "FILE", help_heading = "Problem")]
    pub plant: Option<PathBuf>,
    /// Sample time in s [default: 0.1]
    #[arg(long, allow_hyphen_values = true, help_heading = "Problem")]
    pub ts: Option<f64>,
    /// Samples per run [default: 100]
    #[arg(long, help_heading = "Problem")]
    pub horizon: Option<usize>,
    /// How the delay is sampled [default: exact]
    #[arg(long, value_enum, help_heading = "Problem")]
    pub delay_mode: Option<DelayMode>,
    /// Loop order [default: textbook]
    #[arg(long = "loop", value_enum, help_heading = "Problem")]
    pub loop_order: Option<LoopOrder>,
    /// Lower torque limit [default: -10]
    #[arg(long, allow_hyphen_values = true, help_heading = "Problem")]
    pub u_min: Option<f64>,
    /// Upper torque limit [default: 10]
    #[arg(long, allow_hyphen_values = true, help_heading = "Problem")]
    pub u_max: Option<f64>,
    /// Reference step amplitude [default: 1]
    #[arg(long, allow_hyphen_values = true, help_heading = "Problem")]
    pub step: Option<f64>,
    /// Actuator between the PID and the knee: ideal (the commanded torque), or a semi-active MR
    /// damper that passes the command only where it opposes the knee's rate [default: ideal]
    #[arg(long, value_enum, help_heading = "Actuator")]
    pub actuator: Option<ActuatorKind>,
    /// MR damper: largest braking torque in N m [default: 10]
    #[arg(long, allow_hyphen_values = true, help_heading = "Actuator")]
    pub damper_max: Option<f64>,
    /// MR damper: off-state viscous coefficient, N m per unit output rate [default: 0.05]
    #[arg(long, allow_hyphen_values = true, help_heading = "Actuator")]
    pub damper_off: Option<f64>,
    /// External drive torque on the knee (the body's), added beside the actuator's with the same
    /// dead time and not through it: `none`, `inverse` (what the model says holds the setpoint:
    /// r/K for a step; for gait the reference through the delay-free inverse model, previewed by
    /// the delay), or a CSV of (time in s, or sample index under a header `k`, torque in N m),
    /// interpolated linearly and held past its ends [default: none]
    #[arg(long, value_name = "none|inverse|FILE.csv", value_parser = parse_drive, help_heading = "Actuator")]
    pub drive: Option<DriveSource>,
    /// Factor on the drive torque [default: 1]
    #[arg(long, allow_hyphen_values = true, help_heading = "Actuator")]
    pub drive_scale: Option<f64>,
    /// What the derivative acts on [default: error]
    #[arg(long, value_enum, help_heading = "Controller")]
    pub derivative: Option<DerivativeOn>,
    /// Derivative filter time constant Tf in s, kd s/(Tf s + 1); 0 = none [default: 0]
    #[arg(long, allow_hyphen_values = true, help_heading = "Controller")]
    pub filter_tf: Option<f64>,
    /// Integrator anti-windup [default: none]
    #[arg(long, value_enum, help_heading = "Controller")]
    pub anti_windup: Option<AntiWindup>,
    /// Back-calculation gain Kb in 1/s [default: 1]
    #[arg(long, allow_hyphen_values = true, help_heading = "Controller")]
    pub back_calc_gain: Option<f64>,
    /// Cost [default: paper]
    #[arg(long, value_enum, help_heading = "Objective")]
    pub objective: Option<ObjectiveKind>,
    /// Weight of sum |e| [default: 0.999]
    #[arg(long, allow_hyphen_values = true, help_heading = "Objective")]
    pub w1: Option<f64>,
    /// Weight of sum u^2 [default: 0.001]
    #[arg(long, allow_hyphen_values = true, help_heading = "Objective")]
    pub w2: Option<f64>,
    /// Weight of the rise time t_u [default: 2]
    #[arg(long, allow_hyphen_values = true, help_heading = "Objective")]
    pub w3: Option<f64>,
    /// Weight of the overshoot penalty [default: 100]
    #[arg(long, allow_hyphen_values = true, help_heading = "Objective")]
    pub w4: Option<f64>,
    /// What the w4 penalty sees [default: falling-output]
    #[arg(long, value_enum, help_heading = "Objective")]
    pub penalty: Option<Penalty>,
    /// Multiply J's sums by Ts (eq. 7 read as an integral)
    #[arg(long, help_heading = "Objective")]
    pub integral: bool,
    /// Count t_u from k = 1 (MATLAB indexing)
    #[arg(long, help_heading = "Objective")]
    pub tu_one_based: bool,
}

impl SimArgs {
    /// Defaults, then the config file, then the flags.
    pub fn settings(&self) -> Result<Settings> {
        let mut s = match &self.config {
            Some(p) => Settings::load(p)?,
            None => Settings::default(),
        };
        if let Some(p) = &self.plant {
            s.plant = load_plant(p)?;
        }
        let sim = &mut s.simulation;
        set(&mut sim.ts, self.ts);
        set(&mut sim.horizon, self.horizon);
        set(&mut sim.delay_mode, self.delay_mode);
        set(&mut sim.step, self.step);
        let c = &mut s.controller;
        set(&mut c.loop_order, self.loop_order);
        set(&mut c.u_min, self.u_min);
        set(&mut c.u_max, self.u_max);
        set(&mut c.derivative_on, self.derivative);
        set(&mut c.filter_tf, self.filter_tf);
        set(&mut c.anti_windup, self.anti_windup);
        set(&mut c.back_calc_gain, self.back_calc_gain);
        self.apply_actuator(&mut c.actuator)?;
        set(&mut s.drive.source, self.drive.clone());
        set(&mut s.drive.scale, self.drive_scale);
        s.drive.validate()?;
        let o = &mut s.objective;
        set(&mut o.kind, self.objective);
        set(&mut o.weights.w1, self.w1);
        set(&mut o.weights.w2, self.w2);
        set(&mut o.weights.w3, self.w3);
        set(&mut o.weights.w4, self.w4);
        set(&mut o.penalty, self.penalty);
        o.integral |= self.integral;
        o.tu_one_based |= self.tu_one_based;
        Ok(s)
    }
}

/// `--actuator`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ActuatorKind {
    Ideal,
    MrDamper,
}

/// Range and off-state damping of `--actuator mr-damper` unless given.
pub const DEFAULT_DAMPER_MAX: f64 = 10.0;
pub const DEFAULT_DAMPER_OFF: f64 = 0.05;

fn parse_drive(s: &str) -> std::result::Result<DriveSource, String> {
    s.parse().map_err(|e: ibl_gpu::Error| e.to_string())
}

impl SimArgs {
    /// The configured actuator (from the file) changed by the flags; damper flags need a damper.
    fn apply_actuator(&self, a: &mut Actuator) -> Result<()> {
        match self.actuator {
            Some(ActuatorKind::Ideal) => *a = Actuator::Ideal,
            Some(ActuatorKind::MrDamper) if *a == Actuator::Ideal => {
                *a = Actuator::MrDamper {
                    damper_max: DEFAULT_DAMPER_MAX,
                    damper_off: DEFAULT_DAMPER_OFF,
                }
            }
            _ => {}
        }
        match a {
            Actuator::MrDamper {
                damper_max,
                damper_off,
            } => {
                set(damper_max, self.damper_max);
                set(damper_off, self.damper_off);
            }
            Actuator::Ideal if self.damper_max.is_some() || self.damper_off.is_some() => {
                bail!("--damper-max and --damper-off need --actuator mr-damper");
            }
            Actuator::Ideal => {}
        }
        Ok(())
    }
}

/// `*slot = v` where a flag gives `v`.
pub fn set<T>(slot: &mut T, flag: Option<T>) {
    if let Some(v) = flag {
        *slot = v;
    }
}

/// `LO,HI` (or `LO:HI`).
fn parse_range(s: &str) -> std::result::Result<[f64; 2], String> {
    let parts: Vec<&str> = s.split([',', ':']).map(str::trim).collect();
    let bad = || format!("'{s}' is not a range LO,HI (e.g. 0,20)");
    if parts.len() != 2 || parts.iter().any(|p| p.is_empty()) {
        return Err(bad());
    }
    let lo: f64 = parts[0].parse().map_err(|_| bad())?;
    let hi: f64 = parts[1].parse().map_err(|_| bad())?;
    Ok([lo, hi])
}

/// The search box flags.
#[derive(Debug, Clone, Default, Args)]
pub struct BoxArgs {
    /// Search range of kp, LO,HI [default: 0,20]
    #[arg(long, value_name = "LO,HI", value_parser = parse_range, allow_hyphen_values = true, help_heading = "Search box")]
    pub kp_range: Option<[f64; 2]>,
    /// Search range of kd, LO,HI [default: 0,1]
    #[arg(long, value_name = "LO,HI", value_parser = parse_range, allow_hyphen_values = true, help_heading = "Search box")]
    pub kd_range: Option<[f64; 2]>,
    /// Search range of ki, LO,HI [default: 0,1]
    #[arg(long, value_name = "LO,HI", value_parser = parse_range, allow_hyphen_values = true, help_heading = "Search box")]
    pub ki_range: Option<[f64; 2]>,
}

impl BoxArgs {
    /// `base` with the ranges the flags give.
    pub fn apply(&self, base: Bounds) -> ibl_gpu::Result<Bounds> {
        let b = Bounds {
            kp: self.kp_range.unwrap_or(base.kp),
            kd: self.kd_range.unwrap_or(base.kd),
            ki: self.ki_range.unwrap_or(base.ki),
        };
        b.validate()?;
        Ok(b)
    }

    /// The `[bounds]` table of the settings over the paper's box, then the flags.
    pub fn bounds(&self, settings: &Settings) -> ibl_gpu::Result<Bounds> {
        self.apply(setup::bounds_from_settings(settings, Bounds::PAPER)?)
    }
}

/// The device flags.
#[derive(Debug, Clone, Default, PartialEq, Args)]
pub struct DeviceArgs {
    /// Where populations are evaluated: auto (a hardware GPU if one exists, else the CPU),
    /// gpu (any adapter, software ones included), cpu
    #[arg(long, value_enum, default_value_t = DeviceChoice::Auto)]
    pub device: DeviceChoice,
    /// GPU adapter to use: a case-insensitive substring of its name (default: WGPU_ADAPTER_NAME;
    /// `ibl-gpu devices` lists them). WGPU_BACKEND limits the backends.
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
}

impl DeviceArgs {
    /// The evaluators the flags choose, each announced on stderr. The adapter probe starts
    /// here, on its own thread: call it before the setup it may overlap.
    pub fn evaluators(&self) -> Evaluators {
        Evaluators {
            probe: Probe::start(Device {
                choice: self.device,
                adapter: self.adapter.clone(),
            }),
            said: None,
            quiet: false,
        }
    }
}

/// The library's evaluator choice, saying on stderr which evaluator the problems get (once, and
/// again only when it changes, unless quiet) and, always, when a GPU fails mid-run.
pub struct Evaluators {
    probe: Probe,
    /// The device line said last.
    said: Option<String>,
    quiet: bool,
}

impl Evaluators {
    /// Without the device line (`-q`): the report's `device` object says the same; the warning
    /// of a mid-run fallback still prints.
    pub fn quiet(mut self, quiet: bool) -> Self {
        self.quiet = quiet;
        self
    }
}

impl EvaluatorFactory for Evaluators {
    fn open(
        &mut self,
        problem: &Problem,
    ) -> ibl_gpu::Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
        let warn = Box::new(|m: &str| eprintln!("warning: {m}"));
        let (ev, info) = self.probe.open(problem, Some(warn))?;
        let line = info.line();
        if self.said.as_deref() != Some(line.as_str()) {
            if !self.quiet {
                eprintln!("{line}");
            }
            self.said = Some(line);
        }
        Ok((ev, info))
    }
}

/// A study's own GA size and its GA flags.
pub struct GaChoice {
    pub defaults: GaDefaults,
    pub flag_kind: Option<GaKind>,
    pub flag_pop: Option<usize>,
    pub flag_generations: Option<usize>,
    pub flag_seed: Option<u64>,
    pub flag_rescore: Option<usize>,
}

/// The `[ga]` table of --config, the study's defaults for what it leaves out, then the flags.
pub fn ga_config(settings: &Settings, c: GaChoice) -> Result<GaConfig> {
    let mut cfg = setup::ga_with_defaults(settings, c.defaults)?;
    set(&mut cfg.kind, c.flag_kind);
    set(&mut cfg.pop, c.flag_pop);
    set(&mut cfg.generations, c.flag_generations);
    set(&mut cfg.seed, c.flag_seed);
    set(&mut cfg.rescore, c.flag_rescore);
    cfg.validate()?;
    Ok(cfg)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ImageFormat {
    Svg,
    Png,
}

impl ImageFormat {
    pub fn ext(self) -> &'static str {
        match self {
            ImageFormat::Svg => "svg",
            ImageFormat::Png => "png",
        }
    }
}

/// A report as the JSON the commands print: through a `serde_json::Value`, whose map keeps keys
/// sorted, with the settings it came from added at `path` (e.g. `["configuration", "settings"]`).
pub fn json_with_settings(
    report: &impl serde::Serialize,
    path: &[&str],
    settings: &Settings,
) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(report)?;
    let mut slot = &mut v;
    for key in path {
        slot = &mut slot[*key];
    }
    *slot = serde_json::to_value(settings)?;
    super::report::stamp(&mut v);
    Ok(v)
}

/// An indicatif bar on stderr, shown only on a terminal and only once a run has taken a
/// second (short runs stay silent).
pub struct Progress {
    enabled: bool,
    bar: Option<ProgressBar>,
    label: &'static str,
}

impl Progress {
    pub fn new(quiet: bool, label: &'static str) -> Self {
        Progress {
            enabled: !quiet && std::io::stderr().is_terminal(),
            bar: None,
            label,
        }
    }

    /// Moves the bar to `pos` of `len` after `elapsed`, with `msg`.
    pub fn update(&mut self, pos: u64, len: u64, elapsed: Duration, msg: impl FnOnce() -> String) {
        if !self.enabled {
            return;
        }
        if self.bar.is_none() {
            if elapsed < Duration::from_secs(1) {
                return;
            }
            let bar = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
            let template = format!(
                "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {} {{msg}}",
                self.label
            );
            if let Ok(style) = ProgressStyle::with_template(&template) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.set_elapsed(elapsed);
            self.bar = Some(bar);
        }
        if let Some(bar) = &self.bar {
            bar.set_length(len);
            bar.set_position(pos);
            bar.set_message(msg());
        }
    }

    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
    }
}

/// A bar per tuning run (over its generations), or over a study's own steps.
impl StudyObserver for Progress {
    fn live(&self) -> bool {
        self.enabled
    }

    fn generation(&mut self, s: &GenerationStats) {
        self.update(
            s.generation as u64,
            s.max_generations as u64,
            s.elapsed,
            || {
                // +inf: a constrained run with no feasible individual yet.
                if s.best_so_far.is_finite() {
                    format!("best J {:.5}", s.best_so_far)
                } else {
                    "best J: none feasible yet".to_string()
                }
            },
        );
    }

    fn run_finished(&mut self) {
        self.finish();
    }

    fn advance(&mut self, done: u64, total: u64, elapsed: Duration, what: &dyn Fn() -> String) {
        self.update(done, total, elapsed, what);
    }
}
