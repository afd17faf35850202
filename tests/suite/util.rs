//! Shared helpers for the test modules.
#![allow(dead_code)]

use std::sync::OnceLock;

use ibl_gpu::control::controller::{Controller, Gains};
use ibl_gpu::control::objective::Objective;
use ibl_gpu::eval::gpu::{AdapterQuery, GpuContext};
use ibl_gpu::freq::batch::{MarginBatch, MarginOut};
use ibl_gpu::freq::gpu::GpuMargins;
use ibl_gpu::plant::discretise::DelayMode;
use ibl_gpu::plant::model::Plant;
use ibl_gpu::sim::scenario::{Scenario, Setpoint};

/// The paper's problem: its plant, Ts = 0.1, P = 100, unit step, J with the paper's weights.
pub fn paper_scenario() -> Scenario {
    scenario_with(DelayMode::Exact, Controller::default(), 0.1, 100)
}

pub fn scenario_with(mode: DelayMode, controller: Controller, ts: f64, horizon: usize) -> Scenario {
    Scenario::new(
        &Plant::paper(),
        ts,
        mode,
        horizon,
        controller,
        Setpoint::Step { amplitude: 1.0 },
        Objective::default(),
    )
    .unwrap()
}

/// |a - b| / max(|b|, floor): the error of `a` relative to the reference `b`.
pub fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-12)
}

/// |a - b| / max(|a|, |b|), 0 where a == b (equal infinities included): the relative
/// difference of two values neither of which is the reference.
pub fn rel_diff(a: f64, b: f64) -> f64 {
    if a == b {
        return 0.0;
    }
    (a - b).abs() / a.abs().max(b.abs())
}

/// The shared GPU device, or None (with a notice) where there is no adapter; without one a
/// test fails instead when IBL_GPU_REQUIRE_ADAPTER=1 (CI, with lavapipe installed).
pub fn gpu() -> Option<&'static GpuContext> {
    static CTX: OnceLock<Result<GpuContext, String>> = OnceLock::new();
    let ctx = CTX
        .get_or_init(|| GpuContext::request(&AdapterQuery::default()).map_err(|e| e.to_string()));
    match ctx {
        Ok(c) => Some(c),
        Err(e) if std::env::var("IBL_GPU_REQUIRE_ADAPTER").is_ok_and(|v| v == "1") => {
            panic!("IBL_GPU_REQUIRE_ADAPTER=1 but no GPU device: {e}")
        }
        Err(e) => {
            eprintln!("skipping GPU test: {e} (set IBL_GPU_REQUIRE_ADAPTER=1 to fail instead)");
            None
        }
    }
}

/// The shader's margins of every individual of `g` = (kp, kd, ki) on `batch`'s tables.
pub fn shader_margins(ctx: &GpuContext, batch: &MarginBatch, g: [&[f32]; 3]) -> Vec<MarginOut> {
    let mut out = vec![MarginOut::NON_FINITE; g[0].len()];
    GpuMargins::new(ctx, batch)
        .unwrap()
        .evaluate(g[0], g[1], g[2], &mut out)
        .unwrap();
    out
}

/// Runs the real `ibl-gpu` binary: (exit code, stdout, stderr).
pub fn run_cli(args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// kp, kd, ki of each individual, in f32 (the layout of the batch evaluators).
pub fn soa(gains: &[Gains]) -> [Vec<f32>; 3] {
    [
        gains.iter().map(|g| g.kp as f32).collect(),
        gains.iter().map(|g| g.kd as f32).collect(),
        gains.iter().map(|g| g.ki as f32).collect(),
    ]
}
