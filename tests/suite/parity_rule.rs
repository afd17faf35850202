//! Why a seeded tune on the GPU can part from the same tune on the CPU kernel, and the rule that
//! holds instead (docs/model.md section 4, "fused or unfused fma").
//!
//! WGSL lets `fma(a, b, c)` be computed as `a * b + c` with two roundings (its accuracy is
//! inherited from that expression), and lavapipe does so; the CPU kernel's AVX2 and AVX-512
//! forms fuse (one rounding), its portable form does not. The first operation where the shader
//! on lavapipe and the FMA kernel part is therefore the first `fma` whose product is inexact in
//! f32: the costs then differ in their last bits (and, on chaotic unstable loops held by the
//! clamp, by more), and a GA whose selection meets such a near-tie takes another path. That is
//! what separated the seeded tunes on 1/s, 1/(s-1) and ITAE at P = 2000 (J 35.038 vs 35.057,
//! 3.6487 vs 3.6506, 0.2659 vs 0.2586).
//!
//! The rule tested here: on lavapipe the shader equals the portable (unfused) kernel bit for bit,
//! cost for cost, and a seeded host GA evaluating on the GPU equals the same GA on the portable
//! kernel bit for bit; the FMA kernel differs from both. The costs of the two forms agree to the 1e-4 relative
//! tolerance of tests/suite/gpu_parity.rs wherever f32 can follow f64 (tested there).

use ibl_gpu::eval::batch::{BatchEvaluator, Population, Problem};
use ibl_gpu::eval::gpu::GpuEvaluator;
use ibl_gpu::ga::{Bounds, GaConfig};
use ibl_gpu::io::config::Settings;
use ibl_gpu::sim::kernel::{self, Isa, Scratch};
use ibl_gpu::sim::layout::ScenarioParams;

use super::util::gpu;

/// The f32 kernel on one instruction set, on one thread.
struct Kernel {
    isa: Isa,
    sp: ScenarioParams,
    refs: Vec<f32>,
    scratch: Scratch,
}

impl Kernel {
    fn new(p: &Problem, isa: Isa) -> Kernel {
        let (params, refs) = p.kernel_inputs();
        assert_eq!(params.len(), 1);
        Kernel {
            isa,
            sp: params[0],
            refs,
            scratch: Scratch::default(),
        }
    }
}

impl BatchEvaluator for Kernel {
    fn name(&self) -> String {
        format!("cpu f32 kernel ({:?})", self.isa)
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> ibl_gpu::Result<()> {
        kernel::evaluate_on(
            self.isa,
            &self.sp,
            &self.refs,
            &pop.kp,
            &pop.kd,
            &pop.ki,
            out,
            &mut self.scratch,
        );
        Ok(())
    }
}

/// The three problems whose seeded tunes parted.
const CASES: [(&str, &str); 3] = [
    (
        "1/s",
        "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, 0.0]\ndelay = 0.15\n",
    ),
    (
        "1/(s-1)",
        "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, -1.0]\ndelay = 0.15\n",
    ),
    (
        "ITAE, P = 2000",
        "[simulation]\nhorizon = 2000\n[objective]\nkind = \"itae\"\n",
    ),
];

fn problem(toml: &str) -> Problem {
    let s: Settings = toml::from_str(toml).unwrap();
    ibl_gpu::setup::build_problem(&s).unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A seeded population of the paper's box.
fn population(n: usize) -> Population {
    let mut pop = Population::default();
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let mut r = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32
    };
    for _ in 0..n {
        pop.kp.push(20.0 * r());
        pop.kd.push(r());
        pop.ki.push(r());
    }
    pop
}

#[test]
fn lavapipe_computes_fma_unfused_as_the_portable_kernel_does() {
    let Some(ctx) = gpu() else { return };
    let pop = population(512);
    let fused = Isa::available().into_iter().find(|&i| i != Isa::Portable);
    for (case, toml) in CASES {
        let p = problem(toml);
        let mut g = vec![0.0f32; pop.len()];
        let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
        ev.evaluate(&pop, &mut g).unwrap();
        let mut c = vec![0.0f32; pop.len()];
        Kernel::new(&p, Isa::Portable)
            .evaluate(&pop, &mut c)
            .unwrap();
        let same = bits(&g) == bits(&c);
        if ev.name().to_lowercase().contains("llvmpipe") {
            assert!(same, "{case}: lavapipe is not the unfused kernel");
        } else {
            eprintln!(
                "{case}: {} equals the unfused kernel bit for bit: {same}",
                ev.name()
            );
        }
        // The fused form parts from the unfused one at the first inexact product.
        if let Some(isa) = fused {
            let mut f = vec![0.0f32; pop.len()];
            Kernel::new(&p, isa).evaluate(&pop, &mut f).unwrap();
            let differ = f
                .iter()
                .zip(&c)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert!(differ > 0, "{case}: {isa:?} equals the unfused kernel");
            assert!(
                f.iter()
                    .zip(&c)
                    .all(|(a, b)| a.is_finite() == b.is_finite()),
                "{case}: the forms disagree on which costs are finite"
            );
        }
    }
}

#[test]
fn a_seeded_tune_on_lavapipe_is_the_same_tune_on_the_unfused_kernel() {
    let Some(ctx) = gpu() else { return };
    for (case, toml) in CASES {
        let p = problem(toml);
        let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
        if !ev.name().to_lowercase().contains("llvmpipe") {
            eprintln!("{case}: not lavapipe ({}), rule not checked", ev.name());
            return;
        }
        let cfg = GaConfig {
            pop: 512,
            generations: 40,
            seed: 1,
            // The host GA on both, so that only the evaluations differ (the device GA has its
            // own twin: tests/suite/device_ga.rs).
            on_host: true,
            ..GaConfig::default()
        };
        let on_gpu = cfg.run(&Bounds::PAPER, &mut ev, &mut ()).unwrap();
        let mut unfused = Kernel::new(&p, Isa::Portable);
        let on_cpu = cfg.run(&Bounds::PAPER, &mut unfused, &mut ()).unwrap();
        let b64 = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<u64>>();
        assert_eq!(
            b64(&on_gpu.history.best),
            b64(&on_cpu.history.best),
            "{case}"
        );
        assert_eq!(
            b64(&on_gpu.history.mean),
            b64(&on_cpu.history.mean),
            "{case}"
        );
        assert_eq!(
            on_gpu.best_cost.to_bits(),
            on_cpu.best_cost.to_bits(),
            "{case}"
        );
        assert_eq!(bits(&on_gpu.costs), bits(&on_cpu.costs), "{case}");
    }
}
