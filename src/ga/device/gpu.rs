//! The device GA's host side: shaders/ga.wgsl and the evaluation shader over two device-resident
//! population buffers (ping-pong), many generations recorded into each command buffer. The host
//! waits on the device only to read the final population, its costs, the best individual and
//! the whole history, in one transfer; with a stopping rule or a live progress display it also
//! polls a small buffer (the state and the last batch's records) after every batch of
//! [`POLL_EVERY`] generations. Target and stall are decided on the device (the generations after
//! a stop leave the population unchanged); the wall-clock budget is checked at each poll.
//!
//! A test hook, `IBL_GPU_FAULT=oom@G` or `IBL_GPU_FAULT=lost@G`, fails the run at the batch that
//! reaches generation G with a buffer request the device refuses or a destroyed device, to check
//! that such failures end the run with an error and leave nothing written.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use super::twin::fresh_state;
use super::{PaperSpec, SORT_BLOCK, STATS_WG, Spec, stop_reason, twin};
use crate::error::{Error, Result};
use crate::eval::batch::Population;
use crate::eval::gpu::GpuEvaluator;
use crate::eval::gpu::adapter::one_line;
use crate::eval::gpu::evaluator::scoped;
use crate::eval::gpu::resources::{self, storage_entry};
use crate::ga::config::GaConfig;
use crate::ga::observer::{GenerationStats, Observer};
use crate::ga::outcome::Outcome;
use crate::ga::{Bounds, StopReason};
use crate::sim::layout::{GaParams, GaRecord, GaState};

/// The shader source, compiled in.
pub const SHADER: &str = include_str!("../../../shaders/ga.wgsl");

/// Generations between polls when the run must watch its state.
pub const POLL_EVERY: usize = 10;

/// Generations per command buffer when nothing is polled.
const RECORD_EVERY: usize = 32;

/// Workgroup of the per-individual passes (`init`, `breed`).
const WG: u32 = 64;

/// Workgroup of the paper GA's `paper_keys` and `paper_sort`.
const SORT_WG: u32 = 256;

/// An injected failure (the `IBL_GPU_FAULT` test hook).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fault {
    OutOfMemory(usize),
    DeviceLost(usize),
}

impl Fault {
    /// `IBL_GPU_FAULT` as `oom@G` or `lost@G`; anything else is no fault.
    pub fn from_env() -> Option<Fault> {
        let v = std::env::var("IBL_GPU_FAULT").ok()?;
        let (kind, at) = v.split_once('@')?;
        let at: usize = at.trim().parse().ok()?;
        match kind.trim() {
            "oom" => Some(Fault::OutOfMemory(at)),
            "lost" => Some(Fault::DeviceLost(at)),
            _ => None,
        }
    }

    fn at(self) -> usize {
        match self {
            Fault::OutOfMemory(g) | Fault::DeviceLost(g) => g,
        }
    }
}

/// How a device run is driven.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// Poll every [`POLL_EVERY`] generations so that the observer sees progress while the run
    /// goes (otherwise it sees every generation at the end).
    pub live: bool,
    pub fault: Option<Fault>,
}

/// What a device run returns besides its outcome.
#[derive(Debug, Clone, Copy)]
pub struct DeviceRun {
    /// GPU-to-host transfers the run waited on.
    pub read_backs: u64,
}

/// [`buffer`](crate::eval::gpu::resources::buffer) in whole 16-byte units: the GA's buffers hold
/// vec4-aligned records.
fn buffer(
    device: &wgpu::Device,
    label: &str,
    size: u64,
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    resources::buffer(device, label, size.max(16).next_multiple_of(16), usage)
}

/// The passes, their buffers and bind groups for one run.
struct Passes {
    init: wgpu::ComputePipeline,
    stats_partial: wgpu::ComputePipeline,
    stats_final: wgpu::ComputePipeline,
    select_count: wgpu::ComputePipeline,
    select_pick: wgpu::ComputePipeline,
    breed: wgpu::ComputePipeline,
    pops: [wgpu::Buffer; 2],
    state: wgpu::Buffer,
    history: wgpu::Buffer,
    /// `ga[p]` reads population p and writes population 1 - p.
    ga: [wgpu::BindGroup; 2],
    /// `eval[p]` evaluates population p.
    eval: [wgpu::BindGroup; 2],
    /// The paper GA's passes (`None`: the modern GA).
    paper: Option<PaperPasses>,
}

/// The paper GA's passes and its group-1 buffers (shaders/ga.wgsl, "the paper's GA").
struct PaperPasses {
    keys: wgpu::ComputePipeline,
    sort: wgpu::ComputePipeline,
    sort_local: wgpu::ComputePipeline,
    sum_partial: wgpu::ComputePipeline,
    sum_final: wgpu::ComputePipeline,
    copies: wgpu::ComputePipeline,
    left: wgpu::ComputePipeline,
    select_count: wgpu::ComputePipeline,
    scan: wgpu::ComputePipeline,
    scan_groups: wgpu::ComputePipeline,
    breed: wgpu::ComputePipeline,
    /// Group 1, bound at one dynamic offset per bitonic step.
    group: wgpu::BindGroup,
    /// The bitonic sort's dispatches in order: local or global, and the step's offset into
    /// the step uniform.
    steps: Vec<(bool, u32)>,
    /// Workgroups of `paper_keys` (one key per invocation), of a global bitonic step (one
    /// pair), of a local one (a block) and of `paper_breed` (one pair of slots).
    key_groups: u32,
    sort_groups: u32,
    block_groups: u32,
    pair_groups: u32,
}

const STATE_BYTES: u64 = std::mem::size_of::<GaState>() as u64;
const RECORD_BYTES: u64 = std::mem::size_of::<GaRecord>() as u64;

impl Passes {
    fn new(ev: &GpuEvaluator, spec: &Spec, params: &GaParams) -> Result<Passes> {
        let ctx = ev.context();
        let device = &ctx.device;
        let queue = &ctx.queue;
        let module = scoped(device, "shader ga.wgsl", || {
            device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("ga.wgsl"),
                source: wgpu::ShaderSource::Wgsl(SHADER.into()),
            })
        })?;
        let entries = [
            storage_entry(0, true),
            storage_entry(1, true),
            storage_entry(2, false),
            storage_entry(3, false),
            storage_entry(4, false),
            storage_entry(5, false),
            storage_entry(6, true),
            wgpu::BindGroupLayoutEntry {
                binding: 7,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            },
            storage_entry(8, false),
        ];
        let layout = scoped(device, "ga bind group layout", || {
            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("ga"),
                entries: &entries,
            })
        })?;
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("ga"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline_in = |pipeline_layout: &wgpu::PipelineLayout, entry: &str| {
            scoped(device, &format!("ga pass {entry}"), || {
                device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: Some(pipeline_layout),
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: wgpu::PipelineCompilationOptions::default(),
                    cache: None,
                })
            })
        };
        let pipeline = |entry: &str| pipeline_in(&pipeline_layout, entry);
        let usage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_SRC
            | wgpu::BufferUsages::COPY_DST;
        let stride = params.stride as u64;
        let pops = [
            buffer(device, "population a", 12 * stride, usage),
            buffer(device, "population b", 12 * stride, usage),
        ];
        let state = buffer(device, "ga state", STATE_BYTES, usage);
        queue.write_buffer(&state, 0, bytemuck::bytes_of(&fresh_state()));
        let hist = buffer(device, "selection counts", 4 * 256, usage);
        let history = buffer(
            device,
            "ga history",
            RECORD_BYTES * spec.generations as u64,
            usage,
        );
        let tables = buffer(device, "ga tables", 4 * spec.tables.len() as u64, usage);
        queue.write_buffer(&tables, 0, bytemuck::cast_slice(&spec.tables));
        let uniform = buffer(
            device,
            "ga params",
            std::mem::size_of::<GaParams>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        queue.write_buffer(&uniform, 0, bytemuck::bytes_of(params));
        let groups = spec.n.div_ceil(STATS_WG) as u64;
        let partials = buffer(device, "ga partials", 16 * groups, usage);
        let costs = ev.resident_costs();
        let bind = |cur: &wgpu::Buffer, next: &wgpu::Buffer| {
            let res = [
                (0, costs),
                (1, cur),
                (2, next),
                (3, &state),
                (4, &hist),
                (5, &history),
                (6, &tables),
                (7, &uniform),
                (8, &partials),
            ];
            let entries: Vec<wgpu::BindGroupEntry> = res
                .iter()
                .map(|&(binding, b)| wgpu::BindGroupEntry {
                    binding,
                    resource: b.as_entire_binding(),
                })
                .collect();
            device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("ga"),
                layout: &layout,
                entries: &entries,
            })
        };
        let ga = [bind(&pops[0], &pops[1]), bind(&pops[1], &pops[0])];
        let eval = [
            ev.resident_bind_group(&pops[0]),
            ev.resident_bind_group(&pops[1]),
        ];
        let paper = match &spec.paper {
            None => None,
            Some(ps) => Some(PaperPasses::new(ev, spec, ps, &layout, &pipeline_in)?),
        };
        Ok(Passes {
            paper,
            init: pipeline("init")?,
            stats_partial: pipeline("stats_partial")?,
            stats_final: pipeline("stats_final")?,
            select_count: pipeline("select_count")?,
            select_pick: pipeline("select_pick")?,
            breed: pipeline("breed")?,
            pops,
            state,
            history,
            ga,
            eval,
        })
    }
}

impl PaperPasses {
    fn new(
        ev: &GpuEvaluator,
        spec: &Spec,
        ps: &PaperSpec,
        group0: &wgpu::BindGroupLayout,
        pipeline_in: &dyn Fn(&wgpu::PipelineLayout, &str) -> Result<wgpu::ComputePipeline>,
    ) -> Result<PaperPasses> {
        let ctx = ev.context();
        let device = &ctx.device;
        let queue = &ctx.queue;
        let rw = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        let n = spec.n as u64;
        let entries = [
            storage_entry(0, false),
            storage_entry(1, false),
            storage_entry(2, false),
            storage_entry(3, true),
            storage_entry(4, false),
            storage_entry(5, false),
            wgpu::BindGroupLayoutEntry {
                binding: 6,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Uniform,
                    has_dynamic_offset: true,
                    min_binding_size: wgpu::BufferSize::new(16),
                },
                count: None,
            },
        ];
        let layout = scoped(device, "paper ga bind group layout", || {
            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("paper ga"),
                entries: &entries,
            })
        })?;
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("paper ga"),
            bind_group_layouts: &[Some(group0), Some(&layout)],
            immediate_size: 0,
        });
        let order = buffer(device, "paper order", 8 * ps.n_pad as u64, rw);
        let counts = buffer(device, "paper counts", 4 * n, rw);
        let rems = buffer(device, "paper remainders", 4 * n, rw);
        let pm = buffer(device, "paper pm", 4 * n, rw);
        queue.write_buffer(&pm, 0, bytemuck::cast_slice(&ps.pm_slots));
        let groups = spec.n.div_ceil(STATS_WG) as u64;
        let pgroups = buffer(device, "paper groups", 8 * groups, rw);
        let pstate = buffer(device, "paper state", 16, rw);
        let align = device.limits().min_uniform_buffer_offset_alignment.max(16) as u64;
        let sort_steps = ps.sort_steps();
        let mut bytes = vec![0u8; (align as usize) * sort_steps.len().max(1)];
        let half = (ps.n_pad / 2) as u32;
        for (i, &(_, k, j)) in sort_steps.iter().enumerate() {
            let at = i * align as usize;
            bytes[at..at + 16].copy_from_slice(bytemuck::cast_slice(&[k, j, half, 0u32]));
        }
        let step = buffer(
            device,
            "paper sort steps",
            bytes.len() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        queue.write_buffer(&step, 0, &bytes);
        let res = [&order, &counts, &rems, &pm, &pgroups, &pstate];
        let mut bind: Vec<wgpu::BindGroupEntry> = res
            .iter()
            .enumerate()
            .map(|(b, buf)| wgpu::BindGroupEntry {
                binding: b as u32,
                resource: buf.as_entire_binding(),
            })
            .collect();
        bind.push(wgpu::BindGroupEntry {
            binding: 6,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: &step,
                offset: 0,
                size: wgpu::BufferSize::new(16),
            }),
        });
        let group = scoped(device, "paper ga bind group", || {
            device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("paper ga"),
                layout: &layout,
                entries: &bind,
            })
        })?;
        let p = |entry: &str| pipeline_in(&pipeline_layout, entry);
        Ok(PaperPasses {
            keys: p("paper_keys")?,
            sort: p("paper_sort")?,
            sort_local: p("paper_sort_local")?,
            sum_partial: p("paper_sum_partial")?,
            sum_final: p("paper_sum_final")?,
            copies: p("paper_copies")?,
            left: p("paper_left")?,
            select_count: p("paper_select_count")?,
            scan: p("paper_scan")?,
            scan_groups: p("paper_scan_groups")?,
            breed: p("paper_breed")?,
            group,
            steps: sort_steps
                .iter()
                .enumerate()
                .map(|(i, s)| (s.0, i as u32 * align as u32))
                .collect(),
            key_groups: (ps.n_pad as u32).div_ceil(SORT_WG),
            sort_groups: half.div_ceil(SORT_WG),
            block_groups: (ps.n_pad as u32).div_ceil(SORT_BLOCK as u32),
            pair_groups: (spec.n as u32).div_ceil(2).div_ceil(WG),
        })
    }

    /// Records one paper breeding after the statistics: `ga` is group 0 of this parity.
    fn record(
        &self,
        pass: &mut wgpu::ComputePass,
        ga: &wgpu::BindGroup,
        select_pick: &wgpu::ComputePipeline,
        rounds: u32,
        stat_groups: u32,
    ) {
        pass.set_bind_group(0, ga, &[]);
        pass.set_bind_group(1, &self.group, &[0]);
        pass.set_pipeline(&self.keys);
        pass.dispatch_workgroups(self.key_groups, 1, 1);
        for &(local, offset) in &self.steps {
            pass.set_bind_group(1, &self.group, &[offset]);
            if local {
                pass.set_pipeline(&self.sort_local);
                pass.dispatch_workgroups(self.block_groups, 1, 1);
            } else {
                pass.set_pipeline(&self.sort);
                pass.dispatch_workgroups(self.sort_groups, 1, 1);
            }
        }
        pass.set_bind_group(1, &self.group, &[0]);
        for (pipe, groups) in [
            (&self.sum_partial, stat_groups),
            (&self.sum_final, 1),
            (&self.copies, stat_groups),
            (&self.left, 1),
        ] {
            pass.set_pipeline(pipe);
            pass.dispatch_workgroups(groups, 1, 1);
        }
        for _ in 0..rounds {
            pass.set_pipeline(&self.select_count);
            pass.dispatch_workgroups(stat_groups, 1, 1);
            pass.set_pipeline(select_pick);
            pass.dispatch_workgroups(1, 1, 1);
        }
        for (pipe, groups) in [
            (&self.scan, stat_groups),
            (&self.scan_groups, 1),
            (&self.breed, self.pair_groups),
        ] {
            pass.set_pipeline(pipe);
            pass.dispatch_workgroups(groups, 1, 1);
        }
    }
}

/// Submits `enc`, waits, and returns the first `bytes` of `staging`.
fn wait_read(
    ev: &GpuEvaluator,
    enc: wgpu::CommandEncoder,
    staging: &wgpu::Buffer,
    bytes: u64,
) -> Result<Vec<u8>> {
    let ctx = ev.context();
    ev.count_read_back();
    scoped(&ctx.device, "submit", || {
        ctx.queue.submit([enc.finish()]);
    })?;
    let slice = staging.slice(0..bytes);
    let (tx, rx) = mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    let deadline = Instant::now() + Duration::from_secs(30);
    let mapped = loop {
        ctx.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {}", one_line(e))))?;
        match rx.recv_timeout(Duration::from_millis(5)) {
            Ok(r) => break r,
            Err(mpsc::RecvTimeoutError::Timeout) if Instant::now() < deadline => {}
            Err(_) => return Err(Error::Gpu("the results never arrived".into())),
        }
    };
    mapped.map_err(|e| Error::Gpu(format!("reading results back: {}", one_line(e))))?;
    let out = {
        let view = slice
            .get_mapped_range()
            .map_err(|e| Error::Gpu(format!("reading results back: {}", one_line(e))))?;
        view.to_vec()
    };
    staging.unmap();
    ev.check_device()?;
    Ok(out)
}

/// Applies an injected fault.
fn inject(ev: &GpuEvaluator, fault: Fault, g: usize) -> Result<()> {
    let ctx = ev.context();
    match fault {
        Fault::OutOfMemory(_) => {
            let size = ctx.device.limits().max_buffer_size.saturating_add(1 << 20);
            scoped(
                &ctx.device,
                &format!("generation {g}: buffer of {size} bytes"),
                || {
                    ctx.device.create_buffer(&wgpu::BufferDescriptor {
                        label: Some("injected fault"),
                        size,
                        usage: wgpu::BufferUsages::STORAGE,
                        mapped_at_creation: false,
                    })
                },
            )?;
            Err(Error::Gpu(format!(
                "generation {g}: the device granted a buffer it should have refused"
            )))
        }
        Fault::DeviceLost(_) => {
            ctx.device.destroy();
            ev.check_device()?;
            Err(Error::Gpu(format!("generation {g}: the device is lost")))
        }
    }
}

/// Runs the GA `ga` (either kind) on `ev`'s device, the population never leaving it.
pub fn run(
    ga: &GaConfig,
    bounds: &Bounds,
    ev: &mut GpuEvaluator,
    observer: &mut dyn Observer,
    opts: Options,
) -> Result<(Outcome, DeviceRun)> {
    let spec = Spec::new(ga, bounds)?;
    let start = Instant::now();
    let before = ev.read_backs();
    let n = spec.n;
    let stride = ev.prepare_resident(n)?;
    let mut params = spec.params;
    params.stride = stride;
    let passes = Passes::new(ev, &spec, &params)?;
    let ctx = ev.context().clone();
    let device = &ctx.device;
    let poll = spec.has_stopping_rule() || opts.live;
    let batch = if poll { POLL_EVERY } else { RECORD_EVERY };
    let x_groups = (n as u32).div_ceil(WG);
    let stat_groups = n.div_ceil(STATS_WG) as u32;
    let poll_staging = poll.then(|| {
        buffer(
            device,
            "ga poll staging",
            STATE_BYTES + RECORD_BYTES * POLL_EVERY as u64,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        )
    });

    let loop_start = Instant::now();
    let mut recorded = 0usize;
    let mut seen = 0usize;
    let mut time_up = false;
    let observe =
        |records: &[GaRecord], first: usize, elapsed: Duration, observer: &mut dyn Observer| {
            for (k, r) in records.iter().enumerate() {
                let g = first + k + 1;
                observer.observe(&GenerationStats {
                    generation: g,
                    max_generations: spec.generations,
                    best: r.best as f64,
                    mean: if r.finite > 0 {
                        r.sum as f64 / r.finite as f64
                    } else {
                        f64::NAN
                    },
                    best_so_far: r.best_so_far as f64,
                    evaluations: g as u64 * n as u64,
                    elapsed,
                });
            }
        };
    while recorded < spec.generations {
        let last = (recorded + batch).min(spec.generations);
        if let Some(f) = opts.fault.filter(|f| f.at() <= last) {
            inject(ev, f, f.at())?;
        }
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("ga generations"),
        });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("ga generations"),
                timestamp_writes: None,
            });
            if recorded == 0 {
                // Population 0 is written by `init` through the bind group that writes it.
                pass.set_pipeline(&passes.init);
                pass.set_bind_group(0, &passes.ga[1], &[]);
                pass.dispatch_workgroups(x_groups, 1, 1);
            }
            for g in recorded + 1..=last {
                let p = (g - 1) % 2;
                ev.record_resident(&mut pass, &passes.eval[p], n);
                pass.set_bind_group(0, &passes.ga[p], &[]);
                pass.set_pipeline(&passes.stats_partial);
                pass.dispatch_workgroups(stat_groups, 1, 1);
                pass.set_pipeline(&passes.stats_final);
                pass.dispatch_workgroups(1, 1, 1);
                if g < spec.generations
                    && let Some(pp) = &passes.paper
                {
                    pp.record(
                        &mut pass,
                        &passes.ga[p],
                        &passes.select_pick,
                        spec.rounds,
                        stat_groups,
                    );
                } else if g < spec.generations {
                    for _ in 0..spec.rounds {
                        pass.set_pipeline(&passes.select_count);
                        pass.dispatch_workgroups(stat_groups, 1, 1);
                        pass.set_pipeline(&passes.select_pick);
                        pass.dispatch_workgroups(1, 1, 1);
                    }
                    pass.set_pipeline(&passes.breed);
                    pass.dispatch_workgroups(x_groups, 1, 1);
                }
            }
        }
        let first = recorded;
        recorded = last;
        match &poll_staging {
            Some(staging) if recorded < spec.generations => {
                enc.copy_buffer_to_buffer(&passes.state, 0, staging, 0, STATE_BYTES);
                let count = (last - first) as u64;
                enc.copy_buffer_to_buffer(
                    &passes.history,
                    RECORD_BYTES * first as u64,
                    staging,
                    STATE_BYTES,
                    RECORD_BYTES * count,
                );
                let bytes = wait_read(ev, enc, staging, STATE_BYTES + RECORD_BYTES * count)?;
                let state: GaState = bytemuck::pod_read_unaligned(&bytes[..STATE_BYTES as usize]);
                let done = (state.generation as usize)
                    .saturating_sub(first)
                    .min(count as usize);
                let recs: Vec<GaRecord> =
                    bytemuck::pod_collect_to_vec(&bytes[STATE_BYTES as usize..]);
                observe(&recs[..done], first, start.elapsed(), observer);
                seen = first + done;
                if state.stopped != 0 {
                    break;
                }
                if spec
                    .time_s
                    .is_some_and(|t| start.elapsed().as_secs_f64() >= t)
                {
                    time_up = true;
                    break;
                }
            }
            _ => {
                scoped(device, "submit", || {
                    ctx.queue.submit([enc.finish()]);
                })?;
            }
        }
    }

    // The one final transfer: state, costs, the last evaluated population, every record.
    let g_rec = recorded as u64;
    let n64 = n as u64;
    let bytes = STATE_BYTES + 16 * n64 + RECORD_BYTES * g_rec;
    let staging = buffer(
        device,
        "ga final staging",
        bytes,
        wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
    );
    let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
        label: Some("ga read-back"),
    });
    enc.copy_buffer_to_buffer(&passes.state, 0, &staging, 0, STATE_BYTES);
    enc.copy_buffer_to_buffer(ev.resident_costs(), 0, &staging, STATE_BYTES, 4 * n64);
    // With no stop before it, the last recorded generation's population; after a stop both
    // buffers hold the stopped population (breeding copies it), so either parity reads it.
    let p = (recorded - 1) % 2;
    for j in 0..3u64 {
        enc.copy_buffer_to_buffer(
            &passes.pops[p],
            4 * j * stride as u64,
            &staging,
            STATE_BYTES + 4 * n64 * (1 + j),
            4 * n64,
        );
    }
    enc.copy_buffer_to_buffer(
        &passes.history,
        0,
        &staging,
        STATE_BYTES + 16 * n64,
        RECORD_BYTES * g_rec,
    );
    let out = wait_read(ev, enc, &staging, bytes)?;
    let evaluating = loop_start.elapsed();
    let at = |k: u64| (STATE_BYTES + 4 * n64 * k) as usize;
    let st: GaState = bytemuck::pod_read_unaligned(&out[..STATE_BYTES as usize]);
    let floats = |k: u64| -> Vec<f32> { bytemuck::pod_collect_to_vec(&out[at(k)..at(k + 1)]) };
    let costs = floats(0);
    let population = Population {
        kp: floats(1),
        kd: floats(2),
        ki: floats(3),
    };
    let records: Vec<GaRecord> = bytemuck::pod_collect_to_vec(&out[at(4)..]);
    let g = st.generation as usize;
    observe(
        &records[seen.min(g)..g],
        seen.min(g),
        start.elapsed(),
        observer,
    );
    let stop = if time_up && st.stopped == 0 {
        StopReason::Time
    } else {
        stop_reason(st.stopped)
    };
    let outcome = twin::outcome(
        &spec, population, costs, &st, &records, start, evaluating, stop,
    );
    Ok((
        outcome,
        DeviceRun {
            read_backs: ev.read_backs() - before,
        },
    ))
}
