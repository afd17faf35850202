//! `ibl-gpu damper`: what the semi-active MR damper's constraint costs (the study is
//! [`ibl_gpu::experiments::damper`]): for the step and for gait tracking, the same problem tuned
//! with the ideal actuator and with the damper on the evaluator `--device` picks.
//!
//! Both arms get the same drive (the body's torque, `--drive`, `inverse` unless given): without
//! one a damper never moves the knee from rest, and with different ones the comparison would not
//! isolate the constraint.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;

use ibl_gpu::control::controller::Actuator;
use ibl_gpu::control::drive::DriveSource;
use ibl_gpu::control::objective::ObjectiveKind;
use ibl_gpu::control::stepinfo::StepInfo;
use ibl_gpu::experiments::damper::{self, Arm, Comparison, Experiment};
use ibl_gpu::ga::{GaConfig, GaKind};
use ibl_gpu::io::config::Settings;
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::{Panel, Series};
use ibl_gpu::setup::{self, GaDefaults};
use ibl_gpu::sim::scenario::Scenario;
use ibl_gpu::sim::track::TrackMetrics;

use super::args::{
    ActuatorKind, BoxArgs, DeviceArgs, GaChoice, ImageFormat, Progress, SimArgs, json_with_settings,
};

#[derive(Debug, Args)]
pub struct DamperArgs {
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub search_box: BoxArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    /// The step response (the step objective, [simulation]), gait tracking (the tracking cost,
    /// [track], Ts 0.01 s unless --ts), or both
    #[arg(long, value_enum, default_value_t = Experiment::Both)]
    pub experiment: Experiment,
    /// Which GA; the rest of its settings come from the `[ga]` table of --config [default: modern]
    #[arg(long, value_enum, help_heading = "GA")]
    pub ga: Option<GaKind>,
    /// GA population of every tuning run [default: 1024, or the `[ga]` table's]
    #[arg(long, help_heading = "GA")]
    pub pop: Option<usize>,
    /// GA generations [default: 60, or the `[ga]` table's]
    #[arg(long, help_heading = "GA")]
    pub generations: Option<usize>,
    /// GA seed, the same for both actuators [default: 1, or the `[ga]` table's]
    #[arg(long, help_heading = "GA")]
    pub seed: Option<u64>,
    /// Individuals of each final population re-scored in f64 [default: 32]
    #[arg(long, help_heading = "GA")]
    pub rescore: Option<usize>,
    /// Print one JSON object instead of the tables
    #[arg(long)]
    pub json: bool,
    /// Write report.json, and per experiment a CSV of both responses and their plot
    /// (step.csv, step.svg, gait.csv, gait.svg) into this folder
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Image format of the plots in --out
    #[arg(long, value_enum, default_value_t = ImageFormat::Svg)]
    pub image: ImageFormat,
    /// No progress bar and no device line on stderr (warnings still print)
    #[arg(long, short)]
    pub quiet: bool,
}

/// Two tuning runs per experiment, so fewer individuals than `tune`'s 4096 x 100: at this size
/// repeated seeds agree on the winners' costs to a fraction of a percent.
const DEFAULT_POP: usize = 1024;
const DEFAULT_GENERATIONS: usize = 60;

fn ga_config(a: &DamperArgs, settings: &Settings) -> Result<GaConfig> {
    super::args::ga_config(
        settings,
        GaChoice {
            defaults: GaDefaults {
                pop: DEFAULT_POP,
                generations: DEFAULT_GENERATIONS,
                seed: None,
            },
            flag_kind: a.ga,
            flag_pop: a.pop,
            flag_generations: a.generations,
            flag_seed: a.seed,
            flag_rescore: a.rescore,
        },
    )
}

const NAMES: [&str; 2] = ["ideal", "mr-damper"];

/// Per-interval mean of a torque applied over [t_k, t_k + tau) and [t_k + tau, t_k + Ts).
fn mean_torque(sc: &Scenario, a: &[f64], b: &[f64]) -> Vec<f64> {
    let fa = sc.plant.tau / sc.plant.ts;
    a.iter()
        .zip(b)
        .map(|(x, y)| fa * x + (1.0 - fa) * y)
        .collect()
}

fn drive_felt(sc: &Scenario, n: usize) -> Vec<f64> {
    let d = sc.plant.d as isize;
    let a: Vec<f64> = (0..n as isize).map(|k| sc.drive_at(k - d - 1)).collect();
    let b: Vec<f64> = (0..n as isize).map(|k| sc.drive_at(k - d)).collect();
    mean_torque(sc, &a, &b)
}

fn write(out: &mut Outputs, c: &Comparison, dir: &Path, image: ImageFormat) -> Result<()> {
    let [ti, td] = [&c.ideal.trace, &c.mr_damper.trace];
    let sc = &c.scenarios[1];
    let n = ti.t.len();
    let torque_i = mean_torque(&c.scenarios[0], &ti.torque_a, &ti.torque_b);
    let torque_d = mean_torque(sc, &td.torque_a, &td.torque_b);
    let drive = drive_felt(sc, n);
    out.put_csv(
        &dir.join(format!("{}.csv", c.name)),
        &[
            "t",
            "r",
            "drive",
            "y_ideal",
            "u_ideal",
            "y_damper",
            "u_damper",
            "torque_damper",
            "rate_damper",
        ],
        &[
            &ti.t, &ti.r, &drive, &ti.y, &torque_i, &td.y, &td.u, &torque_d, &td.rate,
        ],
    )?;
    let (ji, jd) = (c.ideal.cost, c.mr_damper.cost);
    out.put_plot(
        &dir.join(format!("{}.{}", c.name, image.ext())),
        &[
            Panel {
                title: format!(
                    "{}: ideal actuator (cost {ji:.4}) vs MR damper (cost {jd:.4})",
                    c.name
                ),
                x_label: "time / s".into(),
                y_label: "knee angle / deg".into(),
                series: vec![
                    Series::new("reference r", &ti.t, &ti.r, 7).dashed(),
                    Series::new("ideal actuator", &ti.t, &ti.y, 0),
                    Series::new("MR damper", &td.t, &td.y, 1),
                ],
                log_y: false,
            },
            Panel {
                title: "Torque on the knee (interval means, after the dead time)".into(),
                x_label: "time / s".into(),
                y_label: "torque / N m".into(),
                series: vec![
                    Series::stairs("ideal actuator", &ti.t, &torque_i, 0),
                    Series::stairs("MR damper", &td.t, &torque_d, 1),
                    Series::new("drive (body)", &ti.t, &drive, 2).dashed(),
                ],
                log_y: false,
            },
        ],
    )?;
    Ok(())
}

fn print(c: &Comparison) {
    println!("{}:", c.description);
    let row = |label: &str, f: &dyn Fn(&Arm) -> String| {
        let mut line = format!("  {label:<34}");
        for a in c.arms() {
            line.push_str(&format!("{:>26}", f(a)));
        }
        println!("{line}");
    };
    let mut head = format!("  {:<34}", "");
    for n in NAMES {
        head.push_str(&format!("{n:>26}"));
    }
    println!("{head}");
    row("gains kp / kd / ki", &|a| {
        let b = &a.gains;
        format!("{:.4} / {:.4} / {:.4}", b.kp, b.kd, b.ki)
    });
    row("cost (f64)", &|a| format!("{:.6}", a.cost));
    if c.ideal.step_info.is_some() {
        let si = |a: &Arm, f: fn(&StepInfo) -> f64| a.step_info.as_ref().map_or(f64::NAN, f);
        row("rise time / s", &|a| {
            format!("{:.3}", si(a, |s| s.rise_time))
        });
        row("settling time (2 %) / s", &|a| {
            format!("{:.3}", si(a, |s| s.settling_time))
        });
        row("overshoot / %", &|a| {
            format!("{:.3}", si(a, |s| s.overshoot))
        });
        row("output at the end", &|a| {
            format!("{:.4}", a.trace.y.last().copied().unwrap_or(f64::NAN))
        });
    }
    if c.ideal.tracking.is_some() {
        let tm = |a: &Arm, f: fn(&TrackMetrics) -> f64| a.tracking.as_ref().map_or(f64::NAN, f);
        row("RMS error / deg", &|a| {
            format!("{:.4}", tm(a, |m| m.last_stride.rms))
        });
        row("max |error| / deg", &|a| {
            format!("{:.4}", tm(a, |m| m.last_stride.max_abs))
        });
        row("peak flexion error / deg", &|a| {
            format!("{:+.3}", tm(a, |m| m.peak.error))
        });
        row("peak timing error / s", &|a| {
            format!("{:+.4}", tm(a, |m| m.peak.timing_error))
        });
        row("command RMS / N m", &|a| {
            format!("{:.3}", tm(a, |m| m.torque_rms))
        });
    }
    row("time command adds energy / %", &|a| {
        format!("{:.2}", 100.0 * a.actuator_use.adding_share)
    });
    row(
        "time braking is clipped / %",
        &|a| match a.actuator_use.clipped_share {
            Some(c) => format!("{:.2}", 100.0 * c),
            None => "-".into(),
        },
    );
    row("actuator work in / out", &|a| {
        format!(
            "{:.4} / {:.4}",
            a.actuator_use.work_in, a.actuator_use.work_out
        )
    });
    let fig = |a: &Arm, f: fn(&ibl_gpu::freq::summary::LoopMargins) -> String| {
        a.margins_ideal_actuator_loop
            .as_ref()
            .map_or("-".to_string(), f)
    };
    row("ideal-actuator loop GM dB / PM deg", &|a| {
        fig(a, |m| {
            format!(
                "{} / {}",
                m.gain_margin_db.map_or("inf".into(), |x| format!("{x:.2}")),
                m.phase_margin_deg
                    .map_or("inf".into(), |x| format!("{x:.2}"))
            )
        })
    });
    row("ideal-actuator loop Ms / Mt", &|a| {
        fig(a, |m| format!("{:.4} / {:.4}", m.ms, m.mt))
    });
    row("ideal-actuator loop DM s / stable", &|a| {
        fig(a, |m| {
            format!(
                "{} / {}",
                m.delay_margin_s.map_or("inf".into(), |x| format!("{x:.4}")),
                if m.stable { "yes" } else { "no" }
            )
        })
    });
    for (n, a) in NAMES.iter().zip(c.arms()) {
        for g in &a.gains_at_upper_bound {
            println!(
                "  warning: the {n} winner's {g} is at the edge of the search box: widen it (--{g}-range) to see whether the GA stopped there"
            );
        }
    }
    let (ji, jd) = (c.ideal.cost, c.mr_damper.cost);
    println!(
        "  the constraint costs {:+.6} ({:+.2} %); the damper drops the command {:.2} % of the time",
        jd - ji,
        100.0 * (jd / ji - 1.0),
        100.0 * c.mr_damper.actuator_use.adding_share
    );
}

pub fn run(a: DamperArgs) -> Result<()> {
    if a.sim.actuator.is_some() {
        bail!(
            "--actuator does not apply to damper: it compares the ideal actuator with the MR damper (set the damper with --damper-max and --damper-off)"
        );
    }
    if a.sim.drive == Some(DriveSource::None) {
        bail!(
            "--drive none does not apply to damper: a damper alone never moves the knee from rest (use inverse or a CSV file)"
        );
    }
    let mut sim = a.sim.clone();
    sim.actuator = Some(ActuatorKind::MrDamper);
    let mut settings = sim.settings()?;
    settings.controller.validate()?;
    if settings.drive.is_none() {
        settings.drive.source = DriveSource::Inverse;
    }
    if a.experiment.step() && settings.objective.kind == ObjectiveKind::Tracking {
        bail!(
            "--objective gait does not apply to the step experiment (the gait one always uses the tracking cost): use --experiment gait"
        );
    }
    let ga = ga_config(&a, &settings)?;
    let bounds = a.search_box.bounds(&settings)?;
    let study = setup::damper_study(&settings, a.experiment, a.sim.ts)?;
    let mut outputs = Outputs::new();
    if let Some(dir) = &a.out {
        outputs.folder(dir).context("--out")?;
    }
    let report = damper::run(
        &study,
        &ga,
        &bounds,
        &mut a.device.evaluators().quiet(a.quiet),
        &mut Progress::new(a.quiet, "generations"),
    )?;
    let json = json_with_settings(&report, &["configuration", "settings"], &settings)?;
    if let Some(dir) = &a.out {
        for c in report.experiments.iter() {
            write(&mut outputs, c, dir, a.image)?;
        }
        outputs.put(
            &dir.join("report.json"),
            serde_json::to_string_pretty(&json)?.into_bytes(),
        )?;
        outputs.publish()?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
        return Ok(());
    }
    let Actuator::MrDamper {
        damper_max: dmax,
        damper_off: doff,
    } = report.damper
    else {
        bail!("the damper arm has no damper");
    };
    println!(
        "ibl-gpu {} damper: ideal actuator vs MR damper (braking up to {dmax} N m, off-state {doff} N m per unit rate), drive {} x {}",
        ibl_gpu::VERSION,
        settings.drive.source,
        settings.drive.scale
    );
    let first = &report.configuration.ga;
    println!(
        "{} GA, {} individuals x {} generations, seed {}, the same for both; evaluator: {}",
        first.kind.name(),
        first.pop,
        first.generations,
        report.seed,
        report.evaluator
    );
    for c in report.experiments.iter() {
        print(c);
    }
    if let Some(dir) = &a.out {
        println!("wrote {}", dir.display());
    }
    Ok(())
}
