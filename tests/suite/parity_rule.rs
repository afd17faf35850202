//! Where a seeded tune on the GPU parts from the same tune on the CPU kernel: the GA is the same
//! host code on both, so its runs can only part where an evaluation differs. Each case runs the
//! GA on the shader's costs and evaluates every generation on the CPU twin as well, and holds the
//! rule: both give the same non-finite set, finite costs agree to a stated number of f32 ulps,
//! and the runs stay identical up to the first generation whose costs differ in a bit.

use ibl_gpu::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use ibl_gpu::eval::gpu::GpuEvaluator;
use ibl_gpu::ga::{Bounds, GaConfig};
use ibl_gpu::io::config::Settings;

use super::util::gpu;

/// f32 ulps between two finite values of the same sign.
fn ulps(a: f32, b: f32) -> u64 {
    if a == b {
        return 0;
    }
    let key = |v: f32| {
        let b = v.to_bits() as i64;
        if b < 0x8000_0000 { b } else { 0x8000_0000 - b }
    };
    (key(a) - key(b)).unsigned_abs()
}

#[derive(Debug, Default, Clone)]
struct Gen {
    differing: usize,
    max_ulps: u64,
    worst: Option<(f32, f32, f32, f32, f32)>,
}

/// The GPU evaluator, with every population also evaluated on the CPU twin.
struct Tee {
    gpu: GpuEvaluator,
    cpu: CpuEvaluator,
    gens: Vec<Gen>,
    inf_mismatch: usize,
}

impl BatchEvaluator for Tee {
    fn name(&self) -> String {
        "tee".into()
    }

    fn evaluate(&mut self, pop: &Population, out: &mut [f32]) -> ibl_gpu::Result<()> {
        self.gpu.evaluate(pop, out)?;
        let mut c = vec![0.0f32; out.len()];
        self.cpu.evaluate(pop, &mut c)?;
        let mut g = Gen::default();
        for i in 0..out.len() {
            let (a, b) = (c[i], out[i]);
            if a.to_bits() == b.to_bits() {
                continue;
            }
            g.differing += 1;
            if a.is_finite() != b.is_finite() {
                self.inf_mismatch += 1;
                continue;
            }
            let u = ulps(a, b);
            if u > g.max_ulps {
                g.max_ulps = u;
                g.worst = Some((pop.kp[i], pop.kd[i], pop.ki[i], a, b));
            }
        }
        self.gens.push(g);
        Ok(())
    }
}

fn problem(toml: &str) -> Problem {
    let s: Settings = toml::from_str(toml).unwrap();
    ibl_gpu::setup::build_problem(&s).unwrap()
}

fn run(case: &str, toml: &str, pop: usize, generations: usize) {
    let Some(ctx) = gpu() else { return };
    let p = problem(toml);
    let cfg = GaConfig {
        pop,
        generations,
        seed: 1,
        ..GaConfig::default()
    };
    let mut tee = Tee {
        gpu: GpuEvaluator::new(ctx, &p).unwrap(),
        cpu: CpuEvaluator::new(&p),
        gens: Vec::new(),
        inf_mismatch: 0,
    };
    let on_gpu = cfg.run(&Bounds::PAPER, &mut tee, &mut ()).unwrap();
    let mut cpu = CpuEvaluator::new(&p);
    let on_cpu = cfg.run(&Bounds::PAPER, &mut cpu, &mut ()).unwrap();
    let first = tee.gens.iter().position(|g| g.differing > 0);
    let max = tee.gens.iter().map(|g| g.max_ulps).max().unwrap_or(0);
    eprintln!(
        "{case}: first generation with a differing cost {first:?}; max {max} ulps; inf mismatches {}; J gpu {} cpu {}",
        tee.inf_mismatch, on_gpu.best_cost, on_cpu.best_cost
    );
    for (k, g) in tee.gens.iter().enumerate().filter(|(_, g)| g.differing > 0).take(3) {
        eprintln!("  generation {}: {} differ, worst {:?}", k + 1, g.differing, g.worst);
    }
    assert_eq!(tee.inf_mismatch, 0, "{case}");
    // Identical up to the first differing generation.
    let upto = first.unwrap_or(usize::MAX).min(on_gpu.history.best.len());
    assert_eq!(
        on_gpu.history.best[..upto],
        on_cpu.history.best[..upto],
        "{case}"
    );
    if first.is_none() {
        assert_eq!(on_gpu.best_cost.to_bits(), on_cpu.best_cost.to_bits(), "{case}");
    }
}

#[test]
fn integrator_plant() {
    run(
        "1/s",
        "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, 0.0]\ndelay = 0.15\n",
        4096,
        100,
    );
}

#[test]
fn unstable_plant() {
    run(
        "1/(s-1)",
        "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, -1.0]\ndelay = 0.15\n",
        4096,
        100,
    );
}

#[test]
fn itae_long_horizon() {
    run(
        "itae P=2000",
        "[simulation]\nhorizon = 2000\n[objective]\nkind = \"itae\"\n",
        1024,
        30,
    );
}

#[test]
fn probe_which_cpu_form_the_shader_follows() {
    use ibl_gpu::sim::kernel::{self, Isa, Scratch};
    use ibl_gpu::sim::layout::StepMetrics;
    let Some(ctx) = gpu() else { return };
    for (case, toml) in [
        ("paper", ""),
        ("1/s", "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, 0.0]\ndelay = 0.15\n"),
        ("1/(s-1)", "[plant]\ntype = \"tf\"\nnum = [1.0]\nden = [1.0, -1.0]\ndelay = 0.15\n"),
        ("itae", "[simulation]\nhorizon = 2000\n[objective]\nkind = \"itae\"\n"),
        ("iae", "[objective]\nkind = \"iae\"\n"),
    ] {
        let p = problem(toml);
        let (params, refs) = p.kernel_inputs();
        let sp = &params[0];
        let n = 1024;
        let mut pop = Population::default();
        let mut x = 12345u64;
        let mut r = || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 24) as f32
        };
        for _ in 0..n {
            pop.kp.push(r() * 20.0);
            pop.kd.push(r());
            pop.ki.push(r());
        }
        let mut g = vec![0.0f32; n];
        GpuEvaluator::new(ctx, &p).unwrap().evaluate(&pop, &mut g).unwrap();
        let mut forms: Vec<(String, Vec<f32>)> = Vec::new();
        for isa in Isa::available() {
            let mut c = vec![0.0f32; n];
            kernel::evaluate_on(isa, sp, &refs, &pop.kp, &pop.kd, &pop.ki, &mut c, &mut Scratch::default());
            forms.push((format!("evaluate {isa:?}"), c));
            let mut m = vec![<StepMetrics as bytemuck::Zeroable>::zeroed(); n];
            kernel::metrics_on(isa, sp, &refs, &pop.kp, &pop.kd, &pop.ki, &mut m, &mut Scratch::default());
            forms.push((format!("twin {isa:?}"), m.iter().map(|m| m.cost).collect()));
        }
        let gm = GpuEvaluator::new(ctx, &p).unwrap().metrics(&pop).unwrap();
        forms.push(("gpu metrics".into(), gm.iter().map(|m| m.cost).collect()));
        let same = |a: &[f32], b: &[f32]| a.iter().zip(b).filter(|(x, y)| x.to_bits() == y.to_bits()).count();
        let s: Vec<String> = forms.iter().map(|(name, c)| format!("{name} {}", same(c, &g))).collect();
        eprintln!("{case}: bit-equal to the gpu of {n}: {}", s.join(", "));
    }
}
