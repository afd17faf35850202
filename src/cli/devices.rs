//! `ibl-gpu devices`: the adapters wgpu sees (WGPU_BACKEND applies), best first, with backend,
//! type and the limits that bound one chunk, and what `--device auto` would use. It always
//! searches, and rewrites what auto runs remember of the search (`eval::gpu::remembered`).

use anyhow::Result;
use clap::Args;
use serde_json::json;

use ibl_gpu::eval::gpu::adapter::{self, AdapterQuery, AdapterSummary};

#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Print one JSON object instead of the list
    #[arg(long)]
    pub json: bool,
}

fn mib(bytes: u64) -> String {
    if bytes >= 1 << 30 {
        format!("{:.1} GiB", bytes as f64 / (1u64 << 30) as f64)
    } else {
        format!("{} MiB", bytes >> 20)
    }
}

pub fn run(a: DevicesArgs) -> Result<()> {
    let adapters = adapter::adapters();
    let list: Vec<AdapterSummary> = adapters.iter().map(AdapterSummary::of).collect();
    let auto = AdapterQuery {
        name: None,
        hardware_only: true,
    };
    let auto = match auto.find_fresh() {
        Ok(adapter) => format!("gpu {}", adapter.get_info().name),
        Err(_) => "cpu f32 kernel (no hardware GPU adapter)".to_string(),
    };
    if a.json {
        let v = json!({
            "version": ibl_gpu::VERSION,
            "adapters": list,
            "auto": auto,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    if list.is_empty() {
        println!(
            "no GPU adapter found (WGPU_BACKEND={:?})",
            std::env::var("WGPU_BACKEND").ok()
        );
    }
    for (i, s) in list.iter().enumerate() {
        let kind = if s.software {
            format!("{} (software)", s.device_type)
        } else {
            s.device_type.clone()
        };
        println!("{i}  {}  [{}, {kind}]", s.name, s.backend);
        if !s.driver.is_empty() || !s.driver_info.is_empty() {
            println!("     driver: {} {}", s.driver, s.driver_info);
        }
        println!(
            "     limits: storage binding {}, buffer {}, {} workgroups per dimension, {} invocations per workgroup, {} storage buffers per stage",
            mib(s.max_storage_buffer_binding_size),
            mib(s.max_buffer_size),
            s.max_compute_workgroups_per_dimension,
            s.max_compute_invocations_per_workgroup,
            s.max_storage_buffers_per_shader_stage,
        );
    }
    println!("--device auto uses: {auto}");
    Ok(())
}
