//! Batch Ms evaluation (per-individual maximum sensitivity and Nyquist stability of the sampled
//! loop, `freq::batch` and `shaders/margins.wgsl`) at pop 4096 and 65 536, on the CPU batch and
//! on the GPU adapter (skipped without one), in individual-frequencies per second (fine grid
//! points per individual x individuals); with and without the classical margins (PM, GM); and
//! the J kernel on the same population beside it, for the ratio constrained tuning pays.

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use ibl_gpu::control::controller::Gains;
use ibl_gpu::eval::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use ibl_gpu::eval::gpu::{AdapterQuery, GpuContext};
use ibl_gpu::freq::batch::{MarginBatch, MarginOut, Needs};
use ibl_gpu::freq::gpu::GpuMargins;
use ibl_gpu::io::config::Settings;

fn population(n: usize) -> Population {
    let mut rng = Pcg64::seed_from_u64(9);
    let gains: Vec<Gains> = (0..n)
        .map(|_| {
            Gains::new(
                rng.random_range(0.0..2.0),
                rng.random_range(0.0..1.0),
                rng.random_range(0.0..0.3),
            )
        })
        .collect();
    Population::from_gains(&gains)
}

fn bench(c: &mut Criterion) {
    let sc = Settings::default().scenario().unwrap();
    let problem = Problem::single(sc.clone());
    let batch = MarginBatch::new(std::slice::from_ref(&sc)).unwrap();
    let classical = batch.clone().with_classical(true);
    let points = batch.points() as u64;
    let ctx = GpuContext::request(&AdapterQuery::default()).ok();
    let mut g = c.benchmark_group("margins");
    g.sample_size(10);
    for n in [4096usize, 65_536] {
        let pop = population(n);
        let mut out = vec![MarginOut::NON_FINITE; n];
        g.throughput(Throughput::Elements(points * n as u64));
        g.bench_function(BenchmarkId::new("cpu_ms", n), |b| {
            b.iter(|| batch.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut out).unwrap())
        });
        // Blocks of 8 whatever the CPU: beside `cpu_ms`, what blocks of 16 give on AVX-512.
        g.bench_function(BenchmarkId::new("cpu_ms_8_lanes", n), |b| {
            b.iter(|| {
                batch
                    .evaluate_in_blocks::<8>(&pop.kp, &pop.kd, &pop.ki, &mut out)
                    .unwrap()
            })
        });
        g.bench_function(BenchmarkId::new("cpu_ms_pm_gm", n), |b| {
            b.iter(|| {
                classical
                    .evaluate(&pop.kp, &pop.kd, &pop.ki, &mut out)
                    .unwrap()
            })
        });
        // What a constrained ranking asks (`ConstrainedEvaluator`): `--ms-max`, `--pm-min`.
        for (name, needs) in [
            (
                "cpu_ranking_ms",
                Needs {
                    ms: true,
                    ..Needs::default()
                },
            ),
            (
                "cpu_ranking_pm",
                Needs {
                    pm: true,
                    ..Needs::default()
                },
            ),
        ] {
            let rank = classical.clone().for_ranking(needs);
            g.bench_function(BenchmarkId::new(name, n), |b| {
                b.iter(|| rank.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut out).unwrap())
            });
        }
        if let Some(ctx) = &ctx {
            let mut gm = GpuMargins::new(ctx, &batch).unwrap();
            g.bench_function(BenchmarkId::new("gpu_ms", n), |b| {
                b.iter(|| gm.evaluate(&pop.kp, &pop.kd, &pop.ki, &mut out).unwrap())
            });
        }
        // The J kernel on the same individuals (throughput in the same units, for the ratio).
        let mut ev = CpuEvaluator::new(&problem);
        let mut j = vec![0.0f32; n];
        g.bench_function(BenchmarkId::new("cpu_j_kernel", n), |b| {
            b.iter(|| ev.evaluate(&pop, &mut j).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
