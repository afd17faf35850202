//! Getting a wgpu device: adapter discovery, the adapter choice and opening the device. Kept apart
//! from using a device ([`super::evaluator`]) so that tests and callers can inject their own.
//!
//! `WGPU_BACKEND` (e.g. `vulkan`, `gl`) names the backends and `WGPU_ADAPTER_NAME` picks an
//! adapter by case-insensitive substring, as `wgpu::util` does; an explicit name wins over it.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::Serialize;

use crate::error::{Error, Result};

/// An instance over `backends`, with wgpu's other environment settings (WGPU_VALIDATION, ...).
pub fn instance(backends: wgpu::Backends) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle().with_env();
    desc.backends = backends;
    wgpu::Instance::new(desc)
}

/// wgpu's error texts span several lines; reports and warnings want one.
pub(crate) fn one_line(e: impl std::fmt::Display) -> String {
    e.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

/// True for software rasterisers (llvmpipe/lavapipe, SwiftShader, WARP): correct, but slower
/// than the CPU kernel, so `auto` does not pick them.
pub fn is_software(info: &wgpu::AdapterInfo) -> bool {
    let name = info.name.to_lowercase();
    info.device_type == wgpu::DeviceType::Cpu
        || [
            "llvmpipe",
            "lavapipe",
            "softpipe",
            "swiftshader",
            "basic render",
        ]
        .iter()
        .any(|s| name.contains(s))
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn backend_rank(b: wgpu::Backend) -> u8 {
    match b {
        wgpu::Backend::Vulkan | wgpu::Backend::Metal | wgpu::Backend::Dx12 => 0,
        _ => 1,
    }
}

/// Every adapter of the backends `WGPU_BACKEND` names, best first: discrete before integrated
/// before software, Vulkan/Metal/DX12 before GL. Without `WGPU_BACKEND`, GL is only probed when
/// no other backend has an adapter: on a headless machine its EGL probe only adds noise.
pub fn adapters() -> Vec<wgpu::Adapter> {
    let enumerate = |b: wgpu::Backends| pollster::block_on(instance(b).enumerate_adapters(b));
    let mut list = match wgpu::Backends::from_env() {
        Some(b) => enumerate(b),
        None => {
            let primary = enumerate(wgpu::Backends::PRIMARY);
            if primary.is_empty() {
                enumerate(wgpu::Backends::SECONDARY)
            } else {
                primary
            }
        }
    };
    list.sort_by_key(|a| {
        let i = a.get_info();
        (
            is_software(&i),
            type_rank(i.device_type),
            backend_rank(i.backend),
        )
    });
    list
}

/// Which adapter to use.
#[derive(Debug, Clone, Default)]
pub struct AdapterQuery {
    /// Case-insensitive substring of the adapter name; `None` reads `WGPU_ADAPTER_NAME`.
    pub name: Option<String>,
    /// Skip software adapters.
    pub hardware_only: bool,
}

impl AdapterQuery {
    fn wanted_name(&self) -> Option<String> {
        self.name
            .clone()
            .or_else(|| std::env::var("WGPU_ADAPTER_NAME").ok())
            .map(|n| n.to_lowercase())
            .filter(|n| !n.is_empty())
    }

    /// The best adapter that matches, or an error that lists what exists. A search for a
    /// hardware adapter that found none on this machine as it is now is not repeated
    /// ([`super::remembered`]).
    pub fn find(&self) -> Result<wgpu::Adapter> {
        if self.hardware_only
            && let Some(m) = super::remembered::absence(self.name.as_deref())
        {
            return Err(Error::Gpu(m));
        }
        self.find_fresh()
    }

    /// [`AdapterQuery::find`] always searching; a hardware search's outcome is remembered.
    pub fn find_fresh(&self) -> Result<wgpu::Adapter> {
        let found = self.search();
        if self.hardware_only {
            match &found {
                Ok(_) => super::remembered::forget(),
                Err(Error::Gpu(m)) => super::remembered::remember_absence(self.name.as_deref(), m),
                Err(_) => {}
            }
        }
        found
    }

    fn search(&self) -> Result<wgpu::Adapter> {
        let all = adapters();
        let name = self.wanted_name();
        let found = all.iter().find(|a| {
            let i = a.get_info();
            name.as_ref()
                .is_none_or(|n| i.name.to_lowercase().contains(n))
                && !(self.hardware_only && is_software(&i))
        });
        if let Some(a) = found {
            return Ok(a.clone());
        }
        let seen: Vec<String> = all
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?}, {:?})", i.name, i.backend, i.device_type)
            })
            .collect();
        let what = match (&name, self.hardware_only) {
            (Some(n), true) => format!("no hardware adapter matches {n:?}"),
            (Some(n), false) => format!("no adapter matches {n:?}"),
            (None, true) => "no hardware GPU adapter".to_string(),
            (None, false) => "no GPU adapter".to_string(),
        };
        let seen = if seen.is_empty() {
            "none".to_string()
        } else {
            seen.join(", ")
        };
        Err(Error::Gpu(format!("{what} (adapters seen: {seen})")))
    }
}

/// An adapter as `ibl-gpu devices` and the JSON reports show it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    pub software: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_storage_buffers_per_shader_stage: u32,
}

impl AdapterSummary {
    pub fn new(info: &wgpu::AdapterInfo, limits: &wgpu::Limits) -> Self {
        AdapterSummary {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend).to_lowercase(),
            device_type: device_type_name(info.device_type).to_string(),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            software: is_software(info),
            max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
            max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            max_storage_buffers_per_shader_stage: limits.max_storage_buffers_per_shader_stage,
        }
    }

    pub fn of(adapter: &wgpu::Adapter) -> Self {
        AdapterSummary::new(&adapter.get_info(), &adapter.limits())
    }
}

pub fn device_type_name(t: wgpu::DeviceType) -> &'static str {
    match t {
        wgpu::DeviceType::DiscreteGpu => "discrete",
        wgpu::DeviceType::IntegratedGpu => "integrated",
        wgpu::DeviceType::VirtualGpu => "virtual",
        wgpu::DeviceType::Other => "other",
        wgpu::DeviceType::Cpu => "cpu",
    }
}

/// An open device with its queue. Cloning shares the device.
///
/// wgpu's default handler panics on an uncaptured error and a lost device would otherwise go
/// unnoticed until a map fails; both are recorded here instead so that the evaluator can return
/// an error and the caller can fall back to the CPU.
#[derive(Clone)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    lost: Arc<AtomicBool>,
    error: Arc<Mutex<Option<String>>>,
}

impl GpuContext {
    /// Opens `adapter` with its own limits (the defaults cap storage bindings at 128 MiB).
    pub fn open(adapter: &wgpu::Adapter) -> Result<Self> {
        let desc = wgpu::DeviceDescriptor {
            label: Some("ibl-gpu"),
            required_features: wgpu::Features::empty(),
            required_limits: adapter.limits(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) = pollster::block_on(adapter.request_device(&desc)).map_err(|e| {
            Error::Gpu(format!(
                "{}: cannot open the device: {}",
                adapter.get_info().name,
                one_line(e)
            ))
        })?;
        Ok(GpuContext::from_device(device, queue, adapter.get_info()))
    }

    /// Wraps a device the caller opened.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue, info: wgpu::AdapterInfo) -> Self {
        let lost = Arc::new(AtomicBool::new(false));
        let error = Arc::new(Mutex::new(None));
        {
            let lost = lost.clone();
            let error = error.clone();
            device.set_device_lost_callback(move |reason, msg| {
                lost.store(true, Ordering::SeqCst);
                let mut slot = error.lock().unwrap_or_else(|p| p.into_inner());
                slot.get_or_insert(one_line(format!("device lost ({reason:?}): {msg}")));
            });
        }
        {
            let error = error.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                let mut slot = error.lock().unwrap_or_else(|p| p.into_inner());
                slot.get_or_insert(one_line(e));
            }));
        }
        GpuContext {
            device,
            queue,
            info,
            lost,
            error,
        }
    }

    /// Finds an adapter for `query` and opens it.
    pub fn request(query: &AdapterQuery) -> Result<Self> {
        GpuContext::open(&query.find()?)
    }

    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// The first error no scope caught since the last call, if any.
    pub fn take_error(&self) -> Option<String> {
        self.error.lock().unwrap_or_else(|p| p.into_inner()).take()
    }

    pub fn summary(&self) -> AdapterSummary {
        AdapterSummary::new(&self.info, &self.device.limits())
    }

    /// "NAME (backend, type)"
    pub fn describe(&self) -> String {
        format!(
            "{} ({}, {})",
            self.info.name,
            format!("{:?}", self.info.backend).to_lowercase(),
            device_type_name(self.info.device_type)
        )
    }
}
