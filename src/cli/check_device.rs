//! `ibl-gpu check-device`: the shader against the CPU kernel on the chosen adapter (every plant
//! order, random gains including unstable ones), the device GA against its CPU twin, and both
//! evaluators' throughput (`ibl_gpu::eval::gpu::check`). Exit 2 when the adapter disagrees.

use anyhow::{Result, bail};
use clap::Args;
use serde_json::json;

use ibl_gpu::eval::gpu::check::check;
use ibl_gpu::eval::gpu::{AdapterQuery, GpuContext};

#[derive(Debug, Args)]
pub struct CheckDeviceArgs {
    /// Adapter: a case-insensitive substring of its name (default: WGPU_ADAPTER_NAME, else the
    /// best adapter, software ones included)
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
    /// Random gains per plant (and one in 16 more, unstable)
    #[arg(long, default_value_t = 16_384)]
    pub individuals: usize,
    /// Seed of the gains and of the GA run
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print one JSON object instead of the table
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: CheckDeviceArgs) -> Result<()> {
    if a.individuals == 0 {
        bail!("--individuals: must be at least 1");
    }
    let ctx = GpuContext::request(&AdapterQuery {
        name: a.adapter.clone(),
        hardware_only: false,
    })?;
    let r = check(&ctx, a.individuals, a.seed)?;
    if a.json {
        let v = json!({ "version": ibl_gpu::VERSION, "command": "check-device", "seed": a.seed, "check": r });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "ibl-gpu {} check-device on {}",
            ibl_gpu::VERSION,
            ctx.describe()
        );
        println!("shader against the CPU kernel (docs/model.md section 4):");
        for c in &r.cases {
            println!(
                "  order {} {:<48} {:>6} individuals: {} identical, {} within 1e-4 (max {:.1e}), {} both unstable, {} disagree",
                c.order,
                c.plant,
                c.individuals,
                c.identical,
                c.close,
                c.max_rel_diff_stable,
                c.both_unstable,
                c.disagree
            );
        }
        for (kind, g) in [("modern", &r.ga), ("paper", &r.paper_ga)] {
            println!(
                "device GA ({kind}) against its CPU twin, {} x {}: {}; best J device {:.6}, twin {:.6}; {} read-back(s)",
                g.pop,
                g.generations,
                match g.first_difference {
                    None if g.identical => "identical".to_string(),
                    None => "same history, populations differ".to_string(),
                    Some(g) => format!("part at generation {g}"),
                },
                g.device_best,
                g.twin_best,
                g.read_backs
            );
        }
        let t = &r.throughput;
        println!(
            "throughput, {} x {}: gpu {:.3e} individual-steps/s ({:.2} ms), cpu {:.3e} ({:.2} ms)",
            t.pop,
            t.horizon,
            t.gpu_steps_per_s,
            t.gpu_s * 1e3,
            t.cpu_steps_per_s,
            t.cpu_s * 1e3
        );
        println!(
            "{}",
            if r.ok {
                "agreement: ok"
            } else {
                "agreement: FAILED"
            }
        );
    }
    if !r.ok {
        bail!("the adapter's costs disagree with the CPU kernel's (see above)");
    }
    Ok(())
}
