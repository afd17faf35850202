//! Identification wall time and peak memory: PRBS records of the paper's plant with 2 000 and
//! 200 000 samples, every model (six process models and the ARX search), and a 5 000-sample step
//! response into P2D alone. CPU path only: the batch global search runs on rayon; the GPU
//! evaluator computes closed loops, not these.
//!
//! Peak memory is the largest heap in use during one identification, counted by a wrapping
//! global allocator and printed before the timings (it should grow in proportion to the record).

use std::alloc::{GlobalAlloc, Layout, System};
use std::hint::black_box;
use std::sync::atomic::{AtomicUsize, Ordering};

use criterion::{Criterion, criterion_group, criterion_main};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use ibl_gpu::identify::{
    self, ModelChoice, Options, Prepared, Preprocess, Record, Structure, prepare, process,
};
use ibl_gpu::plant::model::Plant;

/// The system allocator, counting the bytes in use and their peak.
struct Counting;

static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to `System` unchanged; only counters are updated.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = IN_USE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) };
        IN_USE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// The paper's plant at Ts = 0.01 s, with 1 % output noise (uniform, same variance as 1 %
/// normal), driven by `u`.
fn record(u: Vec<f64>) -> Prepared {
    let ts = 0.01;
    let n = u.len();
    let clean =
        process::simulate(&Plant::paper(), ts, &u, u[0]).expect("the paper's plant simulates");
    let scale = 0.01 * 21.635 * 10.0 * 3f64.sqrt();
    let mut rng = Pcg64::seed_from_u64(1);
    let y: Vec<f64> = clean
        .iter()
        .map(|v| 3.29 + v + scale * (2.0 * rng.random::<f64>() - 1.0))
        .collect();
    let t: Vec<f64> = (0..n).map(|k| k as f64 * ts).collect();
    prepare(
        &Record::new(t, u, y).expect("valid record"),
        &Preprocess::default(),
    )
    .expect("prepares")
}

/// A PRBS between 0 and 10 N m, one random bit every 0.5 s, after 1 s at rest at 0.
fn prbs(n: usize) -> Vec<f64> {
    let mut rng = Pcg64::seed_from_u64(2);
    let mut level = 0.0;
    (0..n)
        .map(|k| {
            if k >= 100 && k % 50 == 0 {
                level = if rng.random::<bool>() { 10.0 } else { 0.0 };
            }
            level
        })
        .collect()
}

fn peak_of(data: &Prepared, opts: &Options) -> usize {
    let before = IN_USE.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    identify::identify(data, opts).expect("fits");
    PEAK.load(Ordering::Relaxed) - before
}

fn bench(c: &mut Criterion) {
    let step = record(
        (0..5000)
            .map(|k| if k >= 500 { 10.0 } else { 0.0 })
            .collect(),
    );
    let small = record(prbs(2_000));
    let large = record(prbs(200_000));
    let p2d = Options {
        models: vec![ModelChoice::Process(Structure::P2D)],
        ..Options::default()
    };
    let all = Options::default();
    for (name, data) in [("2000", &small), ("200000", &large)] {
        let peak = peak_of(data, &all);
        println!(
            "identify all models, {name} samples: peak heap {:.1} MB ({:.0} bytes a sample)",
            peak as f64 / 1e6,
            peak as f64 / data.len() as f64
        );
    }
    let mut g = c.benchmark_group("identify");
    g.sample_size(10);
    g.bench_function("p2d_step_5000_samples", |b| {
        b.iter(|| identify::identify(black_box(&step), &p2d).expect("fits"))
    });
    g.bench_function("all_models_prbs_2000_samples", |b| {
        b.iter(|| identify::identify(black_box(&small), &all).expect("fits"))
    });
    g.bench_function("all_models_prbs_200000_samples", |b| {
        b.iter(|| identify::identify(black_box(&large), &all).expect("fits"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
