//! Where populations are evaluated: the choice between the WGSL evaluator and the f32 CPU kernel
//! (the binary's `--device` / `--adapter`), and the fallback to the CPU when the GPU fails.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use crate::eval::gpu::{AdapterQuery, AdapterSummary, GpuContext, GpuEvaluator};
use crate::sim::kernel::{self, Scratch};
use crate::sim::layout::StepMetrics;

/// `--device`
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// A hardware GPU if there is one, else the CPU kernel.
    #[default]
    Auto,
    /// Any GPU adapter, software ones (lavapipe) included; an error if there is none.
    Gpu,
    /// The f32 CPU kernel on every core.
    Cpu,
}

/// Where a caller wants populations evaluated: the choice and, for the GPU, an adapter name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Device {
    pub choice: DeviceChoice,
    /// A case-insensitive substring of the adapter's name (default: WGPU_ADAPTER_NAME).
    pub adapter: Option<String>,
}

impl Device {
    /// The CPU kernel.
    pub fn cpu() -> Self {
        Device {
            choice: DeviceChoice::Cpu,
            adapter: None,
        }
    }

    /// The evaluator this device gives for `problem`; see [`open`].
    pub fn evaluator(
        &self,
        problem: &Problem,
        on_fallback: Option<OnFallback>,
    ) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
        open(problem, self.choice, self.adapter.as_deref(), on_fallback)
    }
}

/// Told, once, why a GPU evaluator failed mid-run and the CPU kernel took over (the binary
/// prints it as a warning; the evaluator's name says so afterwards either way).
pub type OnFallback = Box<dyn FnMut(&str) + Send>;

/// What evaluated a run, for the JSON reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeviceInfo {
    /// "gpu" or "cpu".
    pub kind: String,
    /// The evaluator's own name.
    pub name: String,
    /// The adapter, on the GPU path.
    pub adapter: Option<AdapterSummary>,
    /// Why the CPU runs where a GPU was looked for.
    pub note: Option<String>,
    /// GPU-to-host transfers the run waited on (0 on the CPU; a host-bred GPU run waits once a
    /// generation, a device-resident one once at the end plus its polls).
    pub read_backs: u64,
    /// The GA ran wholly on the device (`crate::ga::device`), not bred on the host.
    pub ga_on_device: bool,
}

impl DeviceInfo {
    fn cpu(ev: &CpuEvaluator, note: Option<String>) -> Self {
        DeviceInfo {
            kind: "cpu".into(),
            name: ev.name(),
            adapter: None,
            note,
            read_backs: 0,
            ga_on_device: false,
        }
    }

    /// The one line the binary prints about the choice.
    pub fn line(&self) -> String {
        match &self.note {
            Some(n) => format!("device: {} ({n})", self.name),
            None => format!("device: {}", self.name),
        }
    }
}

fn open_gpu(problem: &Problem, query: &AdapterQuery) -> Result<(GpuEvaluator, AdapterSummary)> {
    let ctx = GpuContext::request(query)?;
    let ev = GpuEvaluator::new(&ctx, problem)?;
    Ok((ev, ctx.summary()))
}

/// The adapter search and device opening of a [`Device`], started on a thread of its own so that
/// it overlaps whatever the caller does before it needs an evaluator (reading settings,
/// building the problem): the tens of milliseconds a Vulkan probe takes leave the critical path
/// of `--device auto`. The choice is still made before any run starts: [`Probe::open`] waits
/// for the probe, then gives every problem an evaluator on the device it found (or the CPU).
pub struct Probe {
    device: Device,
    pending: Option<std::thread::JoinHandle<std::result::Result<GpuContext, String>>>,
    found: Option<std::result::Result<GpuContext, String>>,
}

impl Probe {
    /// Starts probing for `device` (nothing to probe for the CPU).
    pub fn start(device: Device) -> Probe {
        let pending = (device.choice != DeviceChoice::Cpu).then(|| {
            let query = AdapterQuery {
                name: device.adapter.clone(),
                hardware_only: device.choice == DeviceChoice::Auto,
            };
            std::thread::spawn(move || {
                GpuContext::request(&query).map_err(|e| match e {
                    Error::Gpu(m) => m,
                    other => other.to_string(),
                })
            })
        });
        Probe {
            device,
            pending,
            found: None,
        }
    }

    /// The evaluator for `problem`, as [`open`] chooses it, on the probed device.
    pub fn open(
        &mut self,
        problem: &Problem,
        on_fallback: Option<OnFallback>,
    ) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
        problem.check_f32_range()?;
        let choice = self.device.choice;
        if choice == DeviceChoice::Cpu {
            return open(problem, choice, None, on_fallback);
        }
        if let Some(h) = self.pending.take() {
            self.found = Some(
                h.join()
                    .unwrap_or_else(|_| Err("the adapter probe panicked".into())),
            );
        }
        let found = self.found.clone().expect("probed above");
        let opened = found
            .map_err(Error::Gpu)
            .and_then(|ctx| Ok((GpuEvaluator::new(&ctx, problem)?, ctx.summary())));
        gpu_or_cpu(problem, choice, opened, on_fallback)
    }
}

impl Drop for Probe {
    /// Waits for a probe nobody used (an early error): a process should not exit while a
    /// driver initialises on another thread.
    fn drop(&mut self) {
        if let Some(h) = self.pending.take() {
            let _ = h.join();
        }
    }
}

/// The evaluator `choice` asks for, and what it is ([`DeviceInfo::line`] says it in one line).
///
/// `auto` takes the best hardware adapter (never a software rasteriser such as llvmpipe) and
/// otherwise the CPU kernel; `gpu` takes any adapter and is an error when none can be opened.
/// On the GPU path the evaluator falls back to the CPU kernel, with a warning, if the device is
/// lost or fails mid-run, telling `on_fallback` why.
pub fn open(
    problem: &Problem,
    choice: DeviceChoice,
    adapter: Option<&str>,
    on_fallback: Option<OnFallback>,
) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
    problem.check_f32_range()?;
    let query = |hardware_only| AdapterQuery {
        name: adapter.map(str::to_string),
        hardware_only,
    };
    let (ev, info): (Box<dyn BatchEvaluator>, DeviceInfo) = match choice {
        DeviceChoice::Cpu => {
            let ev = CpuEvaluator::new(problem);
            let info = DeviceInfo::cpu(&ev, None);
            (Box::new(ev), info)
        }
        DeviceChoice::Auto | DeviceChoice::Gpu => {
            let opened = open_gpu(problem, &query(choice == DeviceChoice::Auto));
            return gpu_or_cpu(problem, choice, opened, on_fallback);
        }
    };
    Ok((ev, info))
}

/// The GPU evaluator `opened`, behind the CPU fallback, or for `auto` the CPU kernel when no
/// GPU opened.
fn gpu_or_cpu(
    problem: &Problem,
    choice: DeviceChoice,
    opened: Result<(GpuEvaluator, AdapterSummary)>,
    on_fallback: Option<OnFallback>,
) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
    match opened {
        Ok((ev, summary)) => {
            let info = DeviceInfo {
                kind: "gpu".into(),
                name: ev.name(),
                adapter: Some(summary),
                note: None,
                read_backs: 0,
                ga_on_device: false,
            };
            let mut fb = Fallback::new(Box::new(ev), problem);
            fb.on_fallback = on_fallback;
            Ok((Box::new(fb), info))
        }
        Err(e) if choice == DeviceChoice::Auto => {
            let ev = CpuEvaluator::new(problem);
            let note = match e {
                Error::Gpu(m) => m,
                other => other.to_string(),
            };
            let info = DeviceInfo::cpu(&ev, Some(note));
            Ok((Box::new(ev), info))
        }
        Err(e) => Err(e),
    }
}

/// [`open`] without a fallback hook.
pub fn make_evaluator(
    problem: &Problem,
    choice: DeviceChoice,
    adapter: Option<&str>,
) -> Result<(Box<dyn BatchEvaluator>, DeviceInfo)> {
    open(problem, choice, adapter, None)
}

/// A primary evaluator (the GPU) that hands over to the CPU kernel for good when it fails with
/// a device error: the failed call is redone on the CPU, so a run never stops for it.
pub struct Fallback {
    primary: Option<Box<dyn BatchEvaluator>>,
    cpu: Option<CpuEvaluator>,
    problem: Problem,
    on_fallback: Option<OnFallback>,
}

impl Fallback {
    pub fn new(primary: Box<dyn BatchEvaluator>, problem: &Problem) -> Self {
        Fallback {
            primary: Some(primary),
            cpu: None,
            problem: problem.clone(),
            on_fallback: None,
        }
    }

    /// True once the primary has failed and the CPU kernel runs.
    pub fn fell_back(&self) -> bool {
        self.primary.is_none()
    }
}

impl BatchEvaluator for Fallback {
    fn name(&self) -> String {
        match (&self.primary, &self.cpu) {
            (Some(p), _) => p.name(),
            (None, Some(c)) => format!("{} (after a GPU failure)", c.name()),
            (None, None) => "cpu f32 kernel".into(),
        }
    }

    fn gpu_context(&self) -> Option<GpuContext> {
        self.primary.as_ref().and_then(|p| p.gpu_context())
    }

    fn read_backs(&self) -> u64 {
        self.primary.as_ref().map_or(0, |p| p.read_backs())
    }

    fn gpu(&mut self) -> Option<&mut GpuEvaluator> {
        self.primary.as_mut().and_then(|p| p.gpu())
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> Result<()> {
        if let Some(p) = self.primary.as_mut() {
            match p.evaluate(pop, out) {
                Ok(()) => return Ok(()),
                Err(Error::Gpu(m)) => {
                    if let Some(hook) = self.on_fallback.as_mut() {
                        hook(&format!(
                            "GPU evaluation failed ({m}); continuing on the CPU f32 kernel"
                        ));
                    }
                    self.primary = None;
                }
                Err(e) => return Err(e),
            }
        }
        let problem = &self.problem;
        self.cpu
            .get_or_insert_with(|| CpuEvaluator::new(problem))
            .evaluate(pop, out)
    }
}

/// Every figure of [`StepMetrics`] for every (scenario, individual) on the CPU kernel, in the
/// layout of [`GpuEvaluator::metrics`]: entry `s * n + i` is individual i on scenario s.
pub fn cpu_metrics(problem: &Problem, pop: &Population) -> Vec<StepMetrics> {
    use rayon::prelude::*;
    const CHUNK: usize = 256;
    let (params, refs) = problem.kernel_inputs();
    let n = pop.len();
    let mut out = vec![<StepMetrics as bytemuck::Zeroable>::zeroed(); params.len() * n];
    if n == 0 {
        return out;
    }
    for (sp, dst) in params.iter().zip(out.chunks_mut(n)) {
        dst.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each_init(Scratch::default, |scratch, (c, o)| {
                let r = c * CHUNK..c * CHUNK + o.len();
                kernel::metrics(
                    sp,
                    &refs,
                    &pop.kp[r.clone()],
                    &pop.kd[r.clone()],
                    &pop.ki[r],
                    o,
                    scratch,
                );
            });
    }
    out
}
