//! `shaders/margins.wgsl` on a wgpu device: the per-individual Ms and stability of
//! [`crate::freq::batch`] on the GPU.
//!
//! Built once per [`MarginBatch`] (module, pipeline, tables), then each call only writes the gains,
//! dispatches, copies to a staging buffer and maps it (the shape of `eval::gpu::evaluator`).
//! Populations larger than one dispatch run chunk by chunk.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use bytemuck::{Pod, Zeroable};

use crate::error::{Error, Result};
use crate::eval::gpu::GpuContext;
use crate::eval::gpu::adapter::one_line;
use crate::eval::gpu::resources::{binding_entry, buffer};
use crate::freq::batch::{MarginBatch, MarginOut};

/// The shader source, compiled in.
pub const SHADER: &str = include_str!("../../shaders/margins.wgsl");

/// Keep in sync with `@workgroup_size` in the shader.
pub const WORKGROUP: u32 = 64;

/// Keep in sync with `struct Params` in the shader.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Pod, Zeroable)]
pub struct Params {
    pub count: u32,
    pub stride: u32,
    pub n_scenarios: u32,
    /// Which figures, and the ranking's shortcuts ([`MarginBatch::flags`]).
    pub flags: u32,
}

struct Buffers {
    cap: u32,
    gains: wgpu::Buffer,
    out: wgpu::Buffer,
    staging: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
}

/// The margin shader on one device for one [`MarginBatch`].
pub struct GpuMargins {
    ctx: GpuContext,
    n_scenarios: u32,
    flags: u32,
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
    headers: wgpu::Buffer,
    table: wgpu::Buffer,
    params: wgpu::Buffer,
    bufs: Option<Buffers>,
    max_chunk: u32,
    device_chunk: u32,
}

/// Runs `f` inside validation, out-of-memory and internal error scopes; what they catch is an
/// error.
fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T> {
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let value = f();
    let errors = [
        pollster::block_on(validation.pop()),
        pollster::block_on(oom.pop()),
        pollster::block_on(internal.pop()),
    ];
    match errors.into_iter().flatten().next() {
        Some(e) => Err(Error::Gpu(format!("{what}: {}", one_line(e)))),
        None => Ok(value),
    }
}

impl GpuMargins {
    /// Compiles the pipeline and uploads `batch`'s tables. Validation failures are errors.
    pub fn new(ctx: &GpuContext, batch: &MarginBatch) -> Result<Self> {
        let ctx = ctx.clone();
        if ctx.is_lost() {
            return Err(Error::Gpu("the device is lost".into()));
        }
        let device = &ctx.device;
        let limits = device.limits();
        let binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let table_bytes = 4 * batch.table.len() as u64;
        if table_bytes > binding {
            return Err(Error::Gpu(format!(
                "the margin tables ({table_bytes} bytes) exceed one binding ({binding} bytes)"
            )));
        }
        let module = scoped(device, "shader margins.wgsl", || {
            device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("margins.wgsl"),
                source: wgpu::ShaderSource::Wgsl(SHADER.into()),
            })
        })?;
        let read = wgpu::BufferBindingType::Storage { read_only: true };
        let entries = [
            binding_entry(0, read),
            binding_entry(1, read),
            binding_entry(2, read),
            binding_entry(3, wgpu::BufferBindingType::Storage { read_only: false }),
            binding_entry(4, wgpu::BufferBindingType::Uniform),
        ];
        let layout = scoped(device, "bind group layout", || {
            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("margins"),
                entries: &entries,
            })
        })?;
        let pipeline_layout = scoped(device, "pipeline layout", || {
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("margins"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            })
        })?;
        let pipeline = scoped(device, "margins pipeline", || {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("margins"),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("margins"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                cache: None,
            })
        })?;
        let storage = |label: &str, data: &[u8]| {
            let b = buffer(
                device,
                label,
                data.len() as u64,
                wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            );
            ctx.queue.write_buffer(&b, 0, data);
            b
        };
        let headers = storage("margin headers", bytemuck::cast_slice(&batch.headers));
        let table = storage("margin tables", bytemuck::cast_slice(&batch.table));
        let params = buffer(
            device,
            "margin params",
            std::mem::size_of::<Params>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        // One chunk fits one dispatch row and every per-individual binding.
        let per_individual = [12u64, std::mem::size_of::<MarginOut>() as u64];
        let mut chunk = limits.max_compute_workgroups_per_dimension as u64 * WORKGROUP as u64;
        for b in per_individual {
            chunk = chunk.min(binding / b);
        }
        let device_chunk = chunk.min(u32::MAX as u64) as u32;
        Ok(GpuMargins {
            ctx,
            n_scenarios: batch.headers.len() as u32,
            flags: batch.flags(),
            layout,
            pipeline,
            headers,
            table,
            params,
            bufs: None,
            max_chunk: device_chunk,
            device_chunk,
        })
    }

    /// Caps the individuals per dispatch (at least 1): small values exercise the chunking.
    pub fn with_max_chunk(mut self, individuals: usize) -> Self {
        let want = individuals.clamp(1, u32::MAX as usize) as u32;
        self.max_chunk = want.min(self.device_chunk);
        self
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    fn ensure(&mut self, cap: u32) {
        if self.bufs.as_ref().is_some_and(|b| b.cap >= cap) {
            return;
        }
        let cap = cap
            .max(self.bufs.as_ref().map_or(0, |b| b.cap))
            .min(self.max_chunk);
        let device = &self.ctx.device;
        let n = cap as u64;
        let out_bytes = n * std::mem::size_of::<MarginOut>() as u64;
        let gains = buffer(
            device,
            "margin gains",
            12 * n,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        );
        let out = buffer(
            device,
            "margin results",
            out_bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        );
        let staging = buffer(
            device,
            "margin staging",
            out_bytes,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("margins"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: self.headers.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: self.table.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: gains.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: out.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: self.params.as_entire_binding(),
                },
            ],
        });
        self.bufs = Some(Buffers {
            cap,
            gains,
            out,
            staging,
            bind_group,
        });
    }

    fn check_device(&self) -> Result<()> {
        if self.ctx.is_lost() {
            return Err(Error::Gpu(
                self.ctx
                    .take_error()
                    .unwrap_or_else(|| "the device is lost".into()),
            ));
        }
        if let Some(e) = self.ctx.take_error() {
            return Err(Error::Gpu(e));
        }
        Ok(())
    }

    /// Every individual's worst Ms and stability verdict, as `MarginBatch::evaluate`.
    pub fn evaluate(
        &mut self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        out: &mut [MarginOut],
    ) -> Result<()> {
        self.check_device()?;
        let n = kp.len();
        if kd.len() != n || ki.len() != n || out.len() != n {
            return Err(Error::invalid(
                "population",
                "kp, kd, ki and the output differ in length",
            ));
        }
        if n == 0 {
            return Ok(());
        }
        self.ensure((n as u32).min(self.max_chunk));
        let chunk = self.max_chunk as usize;
        let mut start = 0;
        while start < n {
            let len = chunk.min(n - start);
            self.run_chunk(kp, kd, ki, start, len, &mut out[start..start + len])?;
            start += len;
        }
        Ok(())
    }

    fn run_chunk(
        &self,
        kp: &[f32],
        kd: &[f32],
        ki: &[f32],
        start: usize,
        len: usize,
        dst: &mut [MarginOut],
    ) -> Result<()> {
        let b = self
            .bufs
            .as_ref()
            .expect("buffers are made before a chunk runs");
        let q = &self.ctx.queue;
        let cap = b.cap as u64;
        let end = start + len;
        q.write_buffer(&b.gains, 0, bytemuck::cast_slice(&kp[start..end]));
        q.write_buffer(&b.gains, 4 * cap, bytemuck::cast_slice(&kd[start..end]));
        q.write_buffer(&b.gains, 8 * cap, bytemuck::cast_slice(&ki[start..end]));
        let p = Params {
            count: len as u32,
            stride: b.cap,
            n_scenarios: self.n_scenarios,
            flags: self.flags,
        };
        q.write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
        let device = &self.ctx.device;
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("margins"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("margins"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, &b.bind_group, &[]);
            pass.dispatch_workgroups((len as u32).div_ceil(WORKGROUP), 1, 1);
        }
        let bytes = (len * std::mem::size_of::<MarginOut>()) as u64;
        enc.copy_buffer_to_buffer(&b.out, 0, &b.staging, 0, bytes);
        scoped(device, "submit", || {
            q.submit([enc.finish()]);
        })?;
        let slice = b.staging.slice(0..bytes);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        // Another thread polling the same device may take the callback: wait a little for it.
        let deadline = Instant::now() + Duration::from_secs(10);
        let mapped = loop {
            device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| Error::Gpu(format!("waiting for the device: {}", one_line(e))))?;
            match rx.recv_timeout(Duration::from_millis(5)) {
                Ok(r) => break r,
                Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() < deadline => {}
                Err(_) => return Err(Error::Gpu("the results never arrived".into())),
            }
        };
        mapped.map_err(|e| Error::Gpu(format!("reading results back: {}", one_line(e))))?;
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Gpu(format!("reading results back: {}", one_line(e))))?;
            bytemuck::cast_slice_mut(dst).copy_from_slice(&view);
        }
        b.staging.unmap();
        self.check_device()
    }
}
