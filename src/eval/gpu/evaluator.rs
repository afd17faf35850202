//! The WGSL batch evaluator: `shaders/evaluate.wgsl` on a wgpu device, behind
//! [`BatchEvaluator`].
//!
//! Built once per problem (module, pipelines, scenario buffers), then each call only writes the
//! gains, dispatches, copies to a staging buffer and maps it (the shape of wgpu's
//! `repeated_compute` example). Per-individual buffers grow to the largest population seen, up to
//! one chunk; larger populations run chunk by chunk.
//!
//! Scenarios of one shape (plant order, whole-sample delay) share a pipeline specialised by
//! override constants and run in one dispatch, one workgroup row per scenario.
//!
//! Mean, max and weighted sum over the scenarios run in the shader's reduce pass. CVaR needs a
//! sort per individual, which a one-invocation-per-individual pass does badly, so for it the
//! per-scenario costs come back (S floats per individual, small beside the S x P steps that made
//! them) and `batch::reduce` reduces them: the CPU path's own code, so both give the same number
//! for the same per-scenario costs.

use std::collections::BTreeMap;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use bytemuck::Zeroable;

use super::adapter::{GpuContext, one_line};
use super::resources::{buffer, storage_entry};
use crate::error::{Error, Result};
use crate::eval::batch::{BatchEvaluator, Population, Problem, Reduction};
use crate::sim::layout::{self, DispatchParams, StepMetrics};

/// The shader source, compiled in.
pub const SHADER: &str = include_str!("../../../shaders/evaluate.wgsl");

/// Invocations per workgroup. Keep in sync with `@workgroup_size` in the shader.
pub const WORKGROUP: u32 = 64;

/// Private delay-line length in the shader: delays below it stay in registers; longer ones use a
/// storage-buffer ring. Keep in sync with `SHORT_RING` in the shader.
pub const SHORT_RING: u32 = 16;

/// At most this much scratch for long delay rings (bytes), whatever the device allows.
const RING_BUDGET: u64 = 1 << 30;

/// The shader's code for `r` ([`DispatchParams::reduction`]).
fn reduction_code(r: Reduction) -> u32 {
    match r {
        Reduction::Mean => layout::REDUCE_MEAN,
        Reduction::Max => layout::REDUCE_MAX,
        Reduction::WeightedSum => layout::REDUCE_WEIGHTED_SUM,
        // The shader's reduce pass never runs for it.
        Reduction::Cvar => layout::REDUCE_ON_HOST,
    }
}

/// What a pipeline is specialised on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Shape {
    order: u32,
    delay: u32,
}

impl Shape {
    fn long(self) -> bool {
        self.delay >= SHORT_RING
    }

    /// Slots per invocation of the storage ring: it holds u[k-d] ..= u[k].
    fn ring_len(self) -> u32 {
        if self.long() {
            (self.delay + 1).next_power_of_two()
        } else {
            0
        }
    }
}

struct Group {
    shape: Shape,
    /// First entry in the group list buffer; the group's scenarios follow.
    base: u32,
    len: u32,
    pipeline: wgpu::ComputePipeline,
    metrics_pipeline: Option<wgpu::ComputePipeline>,
}

/// Per-individual buffers for `cap` individuals.
struct Buffers {
    cap: u32,
    gains: wgpu::Buffer,
    costs: wgpu::Buffer,
    /// Only the shader touches it (bound in `bind_group`).
    ring: wgpu::Buffer,
    reduced: wgpu::Buffer,
    staging: wgpu::Buffer,
    /// Staging for every per-scenario cost of a chunk (host-side reductions).
    rows_staging: Option<wgpu::Buffer>,
    metrics: Option<(wgpu::Buffer, wgpu::Buffer)>,
    bind_group: wgpu::BindGroup,
}

/// The shader on one device for one [`Problem`].
pub struct GpuEvaluator {
    ctx: GpuContext,
    n_scenarios: u32,
    reduction: u32,
    /// What `evaluate` returns when the reduction runs on the host.
    host_reduction: Option<HostReduction>,
    module: wgpu::ShaderModule,
    layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    scenarios: wgpu::Buffer,
    refs: wgpu::Buffer,
    group_list: wgpu::Buffer,
    params: wgpu::Buffer,
    dummy_metrics: wgpu::Buffer,
    groups: Vec<Group>,
    reduce: wgpu::ComputePipeline,
    /// Ring words per individual: the largest long group's len * ring_len.
    ring_words: u64,
    bufs: Option<Buffers>,
    max_chunk: u32,
    device_chunk: u32,
    /// Metrics are 16 times the size of a cost: fewer individuals per dispatch.
    metrics_chunk: u32,
    /// GPU-to-host transfers waited on so far.
    read_backs: std::cell::Cell<u64>,
}

/// A reduction done on the host over read-back per-scenario costs.
struct HostReduction {
    reduction: Reduction,
    weights: Vec<f64>,
    cvar_alpha: f64,
}

/// Runs `f` inside validation, out-of-memory and internal error scopes and turns what they catch
/// into an error.
pub(crate) fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T> {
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

fn storage_with(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    label: &str,
    data: &[u8],
) -> wgpu::Buffer {
    let b = buffer(
        device,
        label,
        data.len() as u64,
        wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
    );
    queue.write_buffer(&b, 0, data);
    b
}

impl GpuEvaluator {
    /// Compiles the pipelines for `problem` on `ctx`. Validation failures and unsupported sizes
    /// are errors, not panics.
    pub fn new(ctx: &GpuContext, problem: &Problem) -> Result<Self> {
        let ctx = ctx.clone();
        if ctx.is_lost() {
            return Err(Error::Gpu("the device is lost".into()));
        }
        let device = &ctx.device;
        let limits = device.limits();
        let (params, refs) = problem.kernel_inputs();
        let n_scenarios = params.len() as u32;
        if n_scenarios == 0 {
            return Err(Error::invalid("problem", "needs at least one scenario"));
        }
        // Whole-problem bindings must fit one binding; the per-individual ones are chunked below.
        let (bind_limit, bind_name) =
            if limits.max_storage_buffer_binding_size <= limits.max_buffer_size {
                (
                    limits.max_storage_buffer_binding_size,
                    "max_storage_buffer_binding_size",
                )
            } else {
                (limits.max_buffer_size, "max_buffer_size")
            };
        crate::limits::device_buffer(
            "the scenarios' parameters",
            std::mem::size_of_val(params.as_slice()) as u64,
            bind_limit,
            bind_name,
        )?;
        crate::limits::device_buffer(
            "the reference, feedforward and drive samples",
            std::mem::size_of_val(refs.as_slice()) as u64,
            bind_limit,
            bind_name,
        )?;

        // Group scenario indices by shape, in index order within a group.
        let mut by_shape: BTreeMap<Shape, Vec<u32>> = BTreeMap::new();
        for (s, p) in params.iter().enumerate() {
            let shape = Shape {
                order: p.order.clamp(1, 4),
                delay: p.delay,
            };
            by_shape.entry(shape).or_default().push(s as u32);
        }
        if by_shape
            .values()
            .any(|v| v.len() as u32 > limits.max_compute_workgroups_per_dimension)
        {
            return Err(Error::Gpu(format!(
                "more scenarios of one shape than the device's {} workgroups per dimension",
                limits.max_compute_workgroups_per_dimension
            )));
        }

        let module = scoped(device, "shader evaluate.wgsl", || {
            device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("evaluate.wgsl"),
                source: wgpu::ShaderSource::Wgsl(SHADER.into()),
            })
        })?;
        let mut entries: Vec<wgpu::BindGroupLayoutEntry> = vec![
            storage_entry(0, true),
            storage_entry(1, true),
            storage_entry(2, true),
            storage_entry(3, false),
            storage_entry(4, false),
            wgpu::BindGroupLayoutEntry {
                binding: 5,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            },
            storage_entry(6, true),
            storage_entry(7, false),
            storage_entry(8, false),
        ];
        entries.sort_by_key(|e| e.binding);
        let layout = scoped(device, "bind group layout", || {
            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("evaluate"),
                entries: &entries,
            })
        })?;
        let pipeline_layout = scoped(device, "pipeline layout", || {
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("evaluate"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            })
        })?;

        let mut groups = Vec::new();
        let mut list = Vec::new();
        let mut ring_words = 0u64;
        for (shape, members) in &by_shape {
            let base = list.len() as u32;
            list.extend_from_slice(members);
            ring_words = ring_words.max(members.len() as u64 * shape.ring_len() as u64);
            let pipeline = Self::pipeline(&ctx, &module, &pipeline_layout, *shape, base, false)?;
            groups.push(Group {
                shape: *shape,
                base,
                len: members.len() as u32,
                pipeline,
                metrics_pipeline: None,
            });
        }
        let reduce = scoped(device, "reduce pipeline", || {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some("reduce"),
                layout: Some(&pipeline_layout),
                module: &module,
                entry_point: Some("reduce"),
                compilation_options: wgpu::PipelineCompilationOptions::default(),
                cache: None,
            })
        })?;

        let queue = &ctx.queue;
        // A step reference has no samples, but a binding cannot be empty.
        let refs = if refs.is_empty() { vec![0.0f32] } else { refs };
        let scenarios = storage_with(device, queue, "scenarios", bytemuck::cast_slice(&params));
        let refs = storage_with(device, queue, "refs", bytemuck::cast_slice(&refs));
        let group_list = storage_with(device, queue, "groups", bytemuck::cast_slice(&list));
        let params = buffer(
            device,
            "params",
            std::mem::size_of::<DispatchParams>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        let dummy_metrics = buffer(
            device,
            "metrics (unused)",
            std::mem::size_of::<StepMetrics>() as u64,
            wgpu::BufferUsages::STORAGE,
        );

        // One chunk must fit one dispatch row and every per-individual binding.
        let binding = limits
            .max_storage_buffer_binding_size
            .min(limits.max_buffer_size);
        let per_individual = [12u64, 4 * n_scenarios as u64];
        let mut device_chunk =
            (limits.max_compute_workgroups_per_dimension as u64) * WORKGROUP as u64;
        for b in per_individual {
            device_chunk = device_chunk.min(binding / b);
        }
        if ring_words > 0 {
            device_chunk = device_chunk.min(binding.min(RING_BUDGET) / (4 * ring_words));
        }
        let device_chunk = device_chunk.min(u32::MAX as u64) as u32;
        if device_chunk == 0 {
            return Err(Error::Gpu(format!(
                "one individual needs more memory than one binding allows ({binding} bytes)"
            )));
        }
        let metrics_bytes = std::mem::size_of::<StepMetrics>() as u64 * n_scenarios as u64;
        let metrics_chunk = (binding / metrics_bytes).min(device_chunk as u64) as u32;
        if metrics_chunk == 0 {
            return Err(Error::Gpu(format!(
                "one individual's metrics need more memory than one binding allows ({binding} bytes)"
            )));
        }
        let reduction = reduction_code(problem.reduction);
        let host_reduction =
            (problem.reduction == Reduction::Cvar && n_scenarios > 1).then(|| HostReduction {
                reduction: problem.reduction,
                weights: problem.weights.clone(),
                cvar_alpha: problem.cvar_alpha,
            });
        Ok(GpuEvaluator {
            ctx,
            n_scenarios,
            reduction,
            host_reduction,
            module,
            layout,
            pipeline_layout,
            scenarios,
            refs,
            group_list,
            params,
            dummy_metrics,
            groups,
            reduce,
            ring_words,
            bufs: None,
            max_chunk: device_chunk,
            device_chunk,
            metrics_chunk,
            read_backs: std::cell::Cell::new(0),
        })
    }

    fn pipeline(
        ctx: &GpuContext,
        module: &wgpu::ShaderModule,
        layout: &wgpu::PipelineLayout,
        shape: Shape,
        base: u32,
        metrics: bool,
    ) -> Result<wgpu::ComputePipeline> {
        let ring_mask = shape.ring_len().max(1) - 1;
        let constants = [
            ("ORDER", shape.order as f64),
            ("DELAY", shape.delay as f64),
            ("LONG_RING", if shape.long() { 1.0 } else { 0.0 }),
            ("RING_MASK", ring_mask as f64),
            ("GROUP_BASE", base as f64),
            ("METRICS", if metrics { 1.0 } else { 0.0 }),
        ];
        let label = format!("evaluate order {} delay {}", shape.order, shape.delay);
        scoped(&ctx.device, &label, || {
            ctx.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(&label),
                    layout: Some(layout),
                    module,
                    entry_point: Some("evaluate"),
                    compilation_options: wgpu::PipelineCompilationOptions {
                        constants: &constants,
                        zero_initialize_workgroup_memory: false,
                    },
                    cache: None,
                })
        })
    }

    /// Caps the individuals per dispatch (at least 1; the device's own limit still applies).
    /// Small values exercise the chunking in tests.
    pub fn with_max_chunk(mut self, individuals: usize) -> Self {
        self.set_max_chunk(individuals);
        self
    }

    pub fn set_max_chunk(&mut self, individuals: usize) {
        let want = individuals.clamp(1, u32::MAX as usize) as u32;
        self.max_chunk = want.min(self.device_chunk);
    }

    /// Individuals per dispatch at most.
    pub fn max_chunk(&self) -> usize {
        self.max_chunk as usize
    }

    /// Makes sure the per-individual buffers hold `cap` individuals (and metrics, and staging
    /// for every per-scenario cost, if asked).
    fn ensure(&mut self, cap: u32, with_metrics: bool, with_rows: bool) {
        let fits = self.bufs.as_ref().is_some_and(|b| {
            b.cap >= cap
                && (!with_metrics || b.metrics.is_some())
                && (!with_rows || b.rows_staging.is_some())
        });
        if fits {
            return;
        }
        // Keep the larger capacity so alternating sizes do not reallocate.
        let cap = cap
            .max(self.bufs.as_ref().map_or(0, |b| b.cap))
            .min(self.max_chunk);
        let with_metrics = with_metrics || self.bufs.as_ref().is_some_and(|b| b.metrics.is_some());
        let with_rows = with_rows || self.bufs.as_ref().is_some_and(|b| b.rows_staging.is_some());
        let device = &self.ctx.device;
        let n = cap as u64;
        let s = self.n_scenarios as u64;
        let storage = wgpu::BufferUsages::STORAGE;
        let gains = buffer(
            device,
            "gains",
            12 * n,
            storage | wgpu::BufferUsages::COPY_DST,
        );
        let costs = buffer(
            device,
            "costs",
            4 * s * n,
            storage | wgpu::BufferUsages::COPY_SRC,
        );
        let ring = buffer(device, "delay ring", 4 * self.ring_words * n, storage);
        let reduced = buffer(
            device,
            "reduced",
            4 * n,
            storage | wgpu::BufferUsages::COPY_SRC,
        );
        let staging = buffer(
            device,
            "staging",
            4 * n,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        let rows_staging = with_rows.then(|| {
            buffer(
                device,
                "per-scenario staging",
                4 * s * n,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            )
        });
        let metrics = with_metrics.then(|| {
            // Indexed by the chunk's own count, so sized for the metrics chunk only.
            let bytes =
                std::mem::size_of::<StepMetrics>() as u64 * s * n.min(self.metrics_chunk as u64);
            (
                buffer(
                    device,
                    "metrics",
                    bytes,
                    storage | wgpu::BufferUsages::COPY_SRC,
                ),
                buffer(
                    device,
                    "metrics staging",
                    bytes,
                    wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                ),
            )
        });
        let metrics_binding = metrics.as_ref().map_or(&self.dummy_metrics, |m| &m.0);
        let bind_group = self.bind(&gains, &costs, &ring, &reduced, metrics_binding);
        self.bufs = Some(Buffers {
            cap,
            gains,
            costs,
            ring,
            reduced,
            staging,
            rows_staging,
            metrics,
            bind_group,
        });
    }

    /// The evaluation's bind group over these per-individual buffers.
    fn bind(
        &self,
        gains: &wgpu::Buffer,
        costs: &wgpu::Buffer,
        ring: &wgpu::Buffer,
        reduced: &wgpu::Buffer,
        metrics: &wgpu::Buffer,
    ) -> wgpu::BindGroup {
        let resources = [
            (0, &self.scenarios),
            (1, &self.refs),
            (2, gains),
            (3, costs),
            (4, ring),
            (5, &self.params),
            (6, &self.group_list),
            (7, reduced),
            (8, metrics),
        ];
        let entries: Vec<wgpu::BindGroupEntry> = resources
            .iter()
            .map(|&(binding, b)| wgpu::BindGroupEntry {
                binding,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("evaluate"),
                layout: &self.layout,
                entries: &entries,
            })
    }

    /// The device this evaluator runs on.
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// GPU-to-host transfers waited on since the evaluator was made.
    pub fn read_backs(&self) -> u64 {
        self.read_backs.get()
    }

    /// Counts a transfer waited on outside this evaluator (a device-resident run's).
    pub(crate) fn count_read_back(&self) {
        self.read_backs.set(self.read_backs.get() + 1);
    }

    /// True when `n` individuals can be evaluated from a device-resident gains buffer: one
    /// dispatch holds them and the reduction runs on the device.
    pub fn can_reside(&self, n: usize) -> bool {
        self.host_reduction.is_none() && n >= 1 && n <= self.max_chunk as usize
    }

    /// Readies the buffers and the parameters for evaluating `n` individuals from buffers the
    /// caller keeps on the device; returns their stride (kd starts at `gains[stride]`).
    pub(crate) fn prepare_resident(&mut self, n: usize) -> Result<u32> {
        self.check_device()?;
        if !self.can_reside(n) {
            return Err(Error::Gpu(format!(
                "{n} individuals cannot stay on the device with this problem"
            )));
        }
        self.ensure(n as u32, false, false);
        let b = self.bufs.as_ref().expect("made above");
        let p = DispatchParams {
            count: n as u32,
            stride: b.cap,
            n_scenarios: self.n_scenarios,
            reduction: self.reduction,
        };
        self.ctx
            .queue
            .write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
        Ok(b.cap)
    }

    /// The evaluation's bind group reading the gains from `gains` (3 stride floats).
    pub(crate) fn resident_bind_group(&self, gains: &wgpu::Buffer) -> wgpu::BindGroup {
        let b = self.bufs.as_ref().expect("prepare_resident first");
        let metrics = b.metrics.as_ref().map_or(&self.dummy_metrics, |m| &m.0);
        self.bind(gains, &b.costs, &b.ring, &b.reduced, metrics)
    }

    /// Where the reduced costs of a resident evaluation land (one f32 per individual).
    pub(crate) fn resident_costs(&self) -> &wgpu::Buffer {
        let b = self.bufs.as_ref().expect("prepare_resident first");
        if self.n_scenarios > 1 {
            &b.reduced
        } else {
            &b.costs
        }
    }

    /// Records the evaluation of the `n` individuals `bind_group` reads into `pass`.
    pub(crate) fn record_resident(
        &self,
        pass: &mut wgpu::ComputePass,
        bind_group: &wgpu::BindGroup,
        n: usize,
    ) {
        let x_groups = (n as u32).div_ceil(WORKGROUP);
        pass.set_bind_group(0, bind_group, &[]);
        for g in &self.groups {
            pass.set_pipeline(&g.pipeline);
            pass.dispatch_workgroups(x_groups, g.len, 1);
        }
        if self.n_scenarios > 1 {
            pass.set_pipeline(&self.reduce);
            pass.dispatch_workgroups(x_groups, 1, 1);
        }
    }

    pub(crate) fn check_device(&self) -> Result<()> {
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

    /// Writes one chunk's gains and parameters and records its dispatches; `reduce`: with the
    /// reduce pass (ignored for metrics and for one scenario).
    fn record(
        &self,
        pop: &Population,
        start: usize,
        len: usize,
        metrics: bool,
        reduce: bool,
    ) -> wgpu::CommandEncoder {
        let b = self
            .bufs
            .as_ref()
            .expect("buffers are made before recording");
        let q = &self.ctx.queue;
        let cap = b.cap as u64;
        let end = start + len;
        q.write_buffer(&b.gains, 0, bytemuck::cast_slice(&pop.kp[start..end]));
        q.write_buffer(&b.gains, 4 * cap, bytemuck::cast_slice(&pop.kd[start..end]));
        q.write_buffer(&b.gains, 8 * cap, bytemuck::cast_slice(&pop.ki[start..end]));
        let p = DispatchParams {
            count: len as u32,
            stride: b.cap,
            n_scenarios: self.n_scenarios,
            reduction: self.reduction,
        };
        q.write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
        let mut enc = self
            .ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("evaluate"),
            });
        let x_groups = (len as u32).div_ceil(WORKGROUP);
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("evaluate"),
                timestamp_writes: None,
            });
            pass.set_bind_group(0, &b.bind_group, &[]);
            for g in &self.groups {
                let pipeline = if metrics {
                    g.metrics_pipeline
                        .as_ref()
                        .expect("metrics pipelines are made first")
                } else {
                    &g.pipeline
                };
                pass.set_pipeline(pipeline);
                pass.dispatch_workgroups(x_groups, g.len, 1);
            }
            if !metrics && reduce && self.n_scenarios > 1 {
                pass.set_pipeline(&self.reduce);
                pass.dispatch_workgroups(x_groups, 1, 1);
            }
        }
        enc
    }

    /// Submits, waits and copies the first `bytes` of `staging` out.
    fn read_back(
        &self,
        enc: wgpu::CommandEncoder,
        staging: &wgpu::Buffer,
        bytes: u64,
        dst: &mut [u8],
    ) -> Result<()> {
        self.read_backs.set(self.read_backs.get() + 1);
        let device = &self.ctx.device;
        scoped(device, "submit", || {
            self.ctx.queue.submit([enc.finish()]);
        })?;
        let slice = staging.slice(0..bytes);
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        // The map callback runs in whichever thread polls the device: where threads share it,
        // another thread's poll may have taken the callback and not yet run it when this poll
        // returns, so wait a little for it, polling again, before calling it lost.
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
        if let Err(e) = mapped {
            return Err(Error::Gpu(format!("reading results back: {}", one_line(e))));
        }
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| Error::Gpu(format!("reading results back: {}", one_line(e))))?;
            dst.copy_from_slice(&view);
        }
        staging.unmap();
        self.check_device()
    }

    /// Every figure of [`StepMetrics`] for every (scenario, individual): entry `s * n + i` is
    /// individual i on scenario s. Not reduced.
    pub fn metrics(&mut self, pop: &Population) -> Result<Vec<StepMetrics>> {
        self.check_device()?;
        check_population(pop)?;
        let n = pop.len();
        let s = self.n_scenarios as usize;
        let mut out = vec![StepMetrics::zeroed(); s * n];
        if n == 0 {
            return Ok(out);
        }
        for gi in 0..self.groups.len() {
            if self.groups[gi].metrics_pipeline.is_none() {
                let g = &self.groups[gi];
                let p = Self::pipeline(
                    &self.ctx,
                    &self.module,
                    &self.pipeline_layout,
                    g.shape,
                    g.base,
                    true,
                )?;
                self.groups[gi].metrics_pipeline = Some(p);
            }
        }
        self.ensure((n as u32).min(self.max_chunk), true, false);
        let chunk = self.max_chunk.min(self.metrics_chunk) as usize;
        let size = std::mem::size_of::<StepMetrics>();
        let mut start = 0;
        while start < n {
            let len = chunk.min(n - start);
            let mut enc = self.record(pop, start, len, true, false);
            let b = self.bufs.as_ref().expect("made above");
            let (mbuf, mstaging) = b.metrics.as_ref().expect("made above");
            let bytes = (s * len * size) as u64;
            enc.copy_buffer_to_buffer(mbuf, 0, mstaging, 0, bytes);
            let mut tmp = vec![StepMetrics::zeroed(); s * len];
            self.read_back(enc, mstaging, bytes, bytemuck::cast_slice_mut(&mut tmp))?;
            for sc in 0..s {
                out[sc * n + start..sc * n + start + len]
                    .copy_from_slice(&tmp[sc * len..(sc + 1) * len]);
            }
            start += len;
        }
        Ok(out)
    }

    /// Every per-scenario cost, not reduced: entry `s * n + i` is individual i on scenario s
    /// (the layout of [`GpuEvaluator::metrics`]).
    pub fn per_scenario_costs(&mut self, pop: &Population) -> Result<Vec<f32>> {
        self.check_device()?;
        check_population(pop)?;
        let n = pop.len();
        let s = self.n_scenarios as usize;
        let mut out = vec![0.0f32; s * n];
        if n == 0 {
            return Ok(out);
        }
        self.ensure((n as u32).min(self.max_chunk), false, true);
        let chunk = self.max_chunk as usize;
        let mut start = 0;
        while start < n {
            let len = chunk.min(n - start);
            let mut enc = self.record(pop, start, len, false, false);
            let b = self.bufs.as_ref().expect("made above");
            let staging = b.rows_staging.as_ref().expect("made above");
            let cap = b.cap as usize;
            // Row s of the costs buffer starts at s * cap; rows end where the chunk does.
            let words = (s - 1) * cap + len;
            let bytes = 4 * words as u64;
            enc.copy_buffer_to_buffer(&b.costs, 0, staging, 0, bytes);
            let mut tmp = vec![0.0f32; words];
            self.read_back(enc, staging, bytes, bytemuck::cast_slice_mut(&mut tmp))?;
            for sc in 0..s {
                out[sc * n + start..sc * n + start + len]
                    .copy_from_slice(&tmp[sc * cap..sc * cap + len]);
            }
            start += len;
        }
        Ok(out)
    }
}

fn check_population(pop: &Population) -> Result<()> {
    let n = pop.kp.len();
    if pop.kd.len() != n || pop.ki.len() != n {
        return Err(Error::invalid(
            "population",
            "kp, kd and ki differ in length",
        ));
    }
    Ok(())
}

impl BatchEvaluator for GpuEvaluator {
    fn name(&self) -> String {
        format!("gpu {}", self.ctx.describe())
    }

    fn gpu_context(&self) -> Option<GpuContext> {
        Some(self.ctx.clone())
    }

    fn read_backs(&self) -> u64 {
        GpuEvaluator::read_backs(self)
    }

    fn gpu(&mut self) -> Option<&mut GpuEvaluator> {
        Some(self)
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()> {
        self.check_device()?;
        check_population(pop)?;
        let n = pop.len();
        if out.len() != n {
            return Err(Error::invalid(
                "output",
                "length differs from the population",
            ));
        }
        if n == 0 {
            return Ok(());
        }
        if self.host_reduction.is_some() {
            let rows = self.per_scenario_costs(pop)?;
            let h = self.host_reduction.as_ref().expect("checked above");
            let s = self.n_scenarios as usize;
            for (i, o) in out.iter_mut().enumerate() {
                let costs = (0..s).map(|sc| rows[sc * n + i] as f64);
                *o =
                    crate::eval::batch::reduce(h.reduction, &h.weights, h.cvar_alpha, costs) as f32;
            }
            return Ok(());
        }
        self.ensure((n as u32).min(self.max_chunk), false, false);
        let chunk = self.max_chunk as usize;
        let mut start = 0;
        while start < n {
            let len = chunk.min(n - start);
            let mut enc = self.record(pop, start, len, false, true);
            let b = self.bufs.as_ref().expect("made above");
            let src = if self.n_scenarios > 1 {
                &b.reduced
            } else {
                &b.costs
            };
            let bytes = 4 * len as u64;
            enc.copy_buffer_to_buffer(src, 0, &b.staging, 0, bytes);
            self.read_back(
                enc,
                &b.staging,
                bytes,
                bytemuck::cast_slice_mut(&mut out[start..start + len]),
            )?;
            start += len;
        }
        Ok(())
    }
}
