//! `ibl-gpu landscape`: J on a dense grid of the box through the batch evaluator, the grid's
//! minimum made precise in f64, and slices through it as heatmaps (the study is
//! [`ibl_gpu::experiments::landscape`]).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ibl_gpu::experiments::landscape;
use ibl_gpu::ga::GENES;
use ibl_gpu::io::output::Outputs;
use ibl_gpu::io::plot::{Heatmap, render_heatmap_bytes};
use ibl_gpu::setup;

use super::args::{BoxArgs, DeviceArgs, ImageFormat, Progress, SimArgs, json_with_settings};

#[derive(Debug, Args)]
pub struct LandscapeArgs {
    /// Grid points per gain (N^3 closed loops)
    #[arg(long, value_name = "N", default_value_t = 128)]
    pub grid: usize,
    #[command(flatten)]
    pub search_box: BoxArgs,
    #[command(flatten)]
    pub sim: SimArgs,
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    pub json: bool,
    /// Write the slices (CSV and heatmaps) and minimum.json into this folder
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// Also write the whole grid to grid.csv in --out (N^3 rows)
    #[arg(long, requires = "out")]
    pub grid_csv: bool,
    /// Image format of the heatmaps
    #[arg(long, value_enum, default_value_t = ImageFormat::Png)]
    pub image: ImageFormat,
    /// The Ms level of the feasible region drawn over J (stable, Ms <= X) [default: 1.4]
    #[arg(long, value_name = "X", allow_hyphen_values = true)]
    pub ms_max: Option<f64>,
    /// No progress bar and no device line on stderr (warnings still print)
    #[arg(long, short)]
    pub quiet: bool,
}

pub fn run(a: LandscapeArgs) -> Result<()> {
    let settings = a.sim.settings()?;
    let bounds = a.search_box.bounds(&settings)?;
    let problem = setup::build_problem(&settings)?;
    ibl_gpu::limits::grid(a.grid)?;
    if a.grid_csv {
        // Three f64 gain columns, the cost and about 60 bytes of text a row.
        let n = a.grid as u64;
        let rows = n.saturating_mul(n).saturating_mul(n);
        ibl_gpu::limits::check("n", &format!("grid.csv of {}^3 rows", a.grid), rows, 96)?;
    }
    let mut outputs = Outputs::new();
    if let Some(dir) = &a.out {
        outputs.folder(dir).context("--out")?;
    }
    let mut progress = Progress::new(a.quiet, "points");
    let level = a.ms_max.unwrap_or(landscape::DEFAULT_MS_LEVEL);
    let result = landscape::run_with_level(
        &problem,
        a.grid,
        &bounds,
        level,
        &mut a.device.evaluators().quiet(a.quiet),
        &mut progress,
    );
    progress.finish();
    let land = result?;
    let report = json_with_settings(&land, &["settings"], &settings)?;
    let (sc, slices, m) = (&land.scan, &land.slices, land.minimum_gains());

    if let Some(dir) = &a.out {
        for s in slices {
            let (na, nb) = (GENES[s.a], GENES[s.b]);
            let (mut xc, mut yc) = (Vec::new(), Vec::new());
            for &y in &s.ys {
                for &x in &s.xs {
                    xc.push(x);
                    yc.push(y);
                }
            }
            let stable: Vec<f64> = s.stable.iter().map(|&b| f64::from(u8::from(b))).collect();
            let feasible = s.feasible(level);
            let feas: Vec<f64> = feasible.iter().map(|&b| f64::from(u8::from(b))).collect();
            outputs.put_csv(
                &dir.join(format!("slice_{na}_{nb}.csv")),
                &[na, nb, "j_f32", "ms_f32", "stable", "feasible"],
                &[&xc, &yc, &s.values, &s.ms, &stable, &feas],
            )?;
            let fixed = 3 - s.a - s.b;
            let at = m.as_array();
            let path = dir.join(format!("slice_{na}_{nb}.{}", a.image.ext()));
            let bytes = render_heatmap_bytes(
                &path,
                &Heatmap {
                    title: format!(
                        "log10 J over {na}, {nb} at {} = {:.4} (minimum J = {:.4})",
                        GENES[fixed], at[fixed], land.minimum.j
                    ),
                    x_label: gain_axis(na),
                    y_label: gain_axis(nb),
                    xs: s.xs.clone(),
                    ys: s.ys.clone(),
                    values: s.values.clone(),
                    marker: Some((at[s.a], at[s.b])),
                    reference: {
                        let p = ibl_gpu::control::controller::Gains::PAPER.as_array();
                        Some((p[s.a], p[s.b], "paper's gains".into()))
                    },
                    value_label: "J".into(),
                    log: true,
                    clip_quantile: 0.9,
                },
            )?;
            // The Ms layer: J where the loop is stable with Ms <= level, grey elsewhere.
            let masked: Vec<f64> = s
                .values
                .iter()
                .zip(&feasible)
                .map(|(&v, &f)| if f { v } else { f64::NAN })
                .collect();
            let ms_path = dir.join(format!("slice_{na}_{nb}_ms.{}", a.image.ext()));
            let ms_bytes = render_heatmap_bytes(
                &ms_path,
                &Heatmap {
                    title: format!(
                        "log10 J where stable with Ms <= {level} (grey: not), {na}, {nb} at {} = {:.4}",
                        GENES[fixed], at[fixed]
                    ),
                    x_label: gain_axis(na),
                    y_label: gain_axis(nb),
                    xs: s.xs.clone(),
                    ys: s.ys.clone(),
                    values: masked,
                    marker: Some((at[s.a], at[s.b])),
                    reference: {
                        let p = ibl_gpu::control::controller::Gains::PAPER.as_array();
                        Some((p[s.a], p[s.b], "paper's gains".into()))
                    },
                    value_label: "J".into(),
                    log: true,
                    clip_quantile: 0.9,
                },
            )?;
            outputs.put(&path, bytes)?;
            outputs.put(&ms_path, ms_bytes)?;
        }
        if a.grid_csv {
            let n = sc.costs.len();
            let (mut kp, mut kd, mut ki) = (
                Vec::with_capacity(n),
                Vec::with_capacity(n),
                Vec::with_capacity(n),
            );
            for i in 0..n {
                let g = sc.point(i);
                kp.push(g.kp);
                kd.push(g.kd);
                ki.push(g.ki);
            }
            let j: Vec<f64> = sc.costs.iter().map(|&v| v as f64).collect();
            outputs.put_csv(
                &dir.join("grid.csv"),
                &["kp", "kd", "ki", "j_f32"],
                &[&kp, &kd, &ki, &j],
            )?;
        }
        outputs.put(
            &dir.join("minimum.json"),
            serde_json::to_string_pretty(&report)?.into_bytes(),
        )?;
        outputs.publish()?;
    }

    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    println!(
        "ibl-gpu {} landscape: {}^3 = {} closed loops in {:.3} s ({:.3e} evaluations/s)",
        ibl_gpu::VERSION,
        a.grid,
        land.grid.points,
        land.elapsed_s,
        land.evaluations_per_s
    );
    println!(
        "box kp [{}, {}], kd [{}, {}], ki [{}, {}]",
        bounds.kp[0], bounds.kp[1], bounds.kd[0], bounds.kd[1], bounds.ki[0], bounds.ki[1]
    );
    let g = &land.grid_minimum;
    println!(
        "grid minimum   kp = {:.6}, kd = {:.6}, ki = {:.6}   J = {:.6} (f64; f32 grid value {:.6})",
        g.kp, g.kd, g.ki, g.j, g.j_f32
    );
    let r = &land.minimum;
    println!(
        "refined (f64)  kp = {:.6}, kd = {:.6}, ki = {:.6}   J = {:.6}  ({} evaluations)",
        r.kp, r.kd, r.ki, r.j, r.evaluations
    );
    println!("J of the paper's gains = {:.6}", land.j_paper_gains);
    for s in &land.ms_layer.slices {
        println!(
            "Ms layer {} - {}: {:.1} % stable, {:.1} % stable with Ms <= {}, lowest J there {}",
            GENES[s.genes[0]],
            GENES[s.genes[1]],
            100.0 * s.stable_fraction,
            100.0 * s.feasible_fraction,
            land.ms_layer.ms_level,
            s.feasible_min_j_f32
                .map_or("-".to_string(), |j| format!("{j:.4}"))
        );
    }
    if let Some(dir) = &a.out {
        println!("wrote {}", dir.display());
    }
    Ok(())
}

/// A gain's axis title with its unit (torque in N m over knee angle in deg).
fn gain_axis(name: &str) -> String {
    match name {
        "kp" => "kp / (N m/deg)".into(),
        "kd" => "kd / (N m s/deg)".into(),
        "ki" => "ki / (N m/(deg s))".into(),
        other => other.into(),
    }
}
