//! The paper GA on the device (src/ga/device, shaders/ga.wgsl "the paper's GA"): its
//! apportionment against the host's f64 one, the shader against its CPU twin bit for bit on the
//! software adapter, the read-backs of a run, the stopping rules, failures mid-run, and its
//! quality against the host paper GA over 50 seeds by a one-sided Mann-Whitney U test.

use ibl_gpu::eval::batch::CpuEvaluator;
use ibl_gpu::eval::gpu::GpuEvaluator;
use ibl_gpu::experiments::tune;
use ibl_gpu::ga::device::{gpu, twin};
use ibl_gpu::ga::paper::{self, CrossoverSource, PmSchedule};
use ibl_gpu::ga::{Bounds, GaConfig, Outcome};

use super::device_ga::{assert_same, check_failure_mid_run, check_stopping_rules, problem};
use super::util::{gpu as context, run_cli};

fn config(pop: usize, generations: usize, seed: u64) -> GaConfig {
    GaConfig {
        pop,
        generations,
        seed,
        ..GaConfig::paper()
    }
}

/// The device's f32 apportionment (sort, fitness sum, floors, largest remainders, slot ends)
/// gives the host's f64 `paper::reproduce` slot for slot on distinct costs: the two differ
/// only where an f32 share lands on the other side of an integer or a remainder tie than the
/// f64 one, which these cost spreads (4 significant digits apart at least) never reach.
#[test]
fn device_apportionment_equals_the_hosts() {
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let mut scratch = paper::Scratch::default();
    let mut checked = 0;
    for n in [2usize, 30, 31, 257, 1000] {
        for case in 0..40 {
            // Costs 8..48 on a grid of 1e-3 (distinct by construction: a shuffled ramp), one
            // case in four with a dominant individual (many copies of one parent).
            let mut costs: Vec<f32> = (0..n)
                .map(|i| 8.0 + (i as f32 * 40.0 / n as f32 * 1000.0).round() / 1000.0)
                .collect();
            for i in (1..n).rev() {
                costs.swap(i, (next() % (i as u64 + 1)) as usize);
            }
            if case % 4 == 0 {
                let k = (next() % n as u64) as usize;
                costs[k] = 0.01;
            }
            let host_best = paper::reproduce(&costs, &mut scratch);
            let (parents, best) = twin::paper_parents(&costs);
            assert_eq!(best as usize, host_best, "n {n} case {case}: best");
            let host: Vec<u32> = scratch.slots.iter().map(|&s| s as u32).collect();
            assert_eq!(parents, host, "n {n} case {case}: slots");
            checked += 1;
        }
    }
    assert_eq!(checked, 200);
    // No finite cost: no shares, everyone keeps one slot, best first; among equal costs the
    // device ranks the lower index first (the host the higher: MATLAB's ascending sort read
    // from the end), so the two orders are each other's reverse.
    let costs = vec![f32::INFINITY; 31];
    let (parents, best) = twin::paper_parents(&costs);
    assert_eq!(parents, (0..31).collect::<Vec<u32>>());
    assert_eq!(best, 0);
    paper::reproduce(&costs, &mut scratch);
    assert_eq!(scratch.slots, (0..31).rev().collect::<Vec<usize>>());
}

/// Both Pm schedules, both crossover sources, odd and even populations, one of 1100 (five
/// partial sums, a two-byte rank, and a sort of 2048 keys: blocks of 512 in workgroup memory
/// merged by global steps).
fn variants() -> Vec<(&'static str, GaConfig)> {
    vec![
        ("constant pm, n 30", config(30, 20, 7)),
        (
            "graded pm, n 31",
            GaConfig {
                pm_schedule: PmSchedule::Graded,
                ..config(31, 20, 11)
            },
        ),
        (
            "graded pm, pre-reproduction crossover, pc 0.6, n 1100",
            GaConfig {
                pm_schedule: PmSchedule::Graded,
                crossover_source: CrossoverSource::PreReproduction,
                pc: 0.6,
                ..config(1100, 20, u64::MAX - 5)
            },
        ),
        ("constant pm, n 2", config(2, 20, 3)),
    ]
}

/// The shader and its twin over the same costs (the twin evaluating through the same GPU
/// evaluator) give the same run bit for bit over 20 generations, read back once.
#[test]
fn paper_device_ga_equals_its_cpu_twin_bit_for_bit() {
    let Some(ctx) = context() else { return };
    let p = problem();
    let b = Bounds::PAPER;
    for (what, cfg) in variants() {
        let mut ev = GpuEvaluator::new(ctx, &p).unwrap();
        let (dev, run) = gpu::run(&cfg, &b, &mut ev, &mut (), gpu::Options::default()).unwrap();
        assert_eq!(run.read_backs, 1, "{what}");
        let host = twin::run(&cfg, &b, &mut ev, &mut ()).unwrap();
        assert_same(&dev, &host, what);
        assert_eq!(dev.generations, 20, "{what}");
        // The best of each generation is carried into the last slot: the generation's best
        // never rises, and it searches.
        let h = &dev.history.best;
        assert!(h.windows(2).all(|w| w[1] <= w[0]), "{what}: {h:?}");
        if cfg.pop > 2 {
            assert!(h[19] < h[0], "{what}: no progress {h:?}");
        }
        for i in 0..dev.population.len() {
            assert!(
                b.contains(dev.population.gains(i)),
                "{what}: {i} outside the box"
            );
        }
    }
}

/// The paper preset on the device: `ga_on_device`, and one transfer for 100 generations.
#[test]
fn paper_preset_breeds_on_the_device_and_reads_back_once() {
    if context().is_none() {
        return;
    }
    let (code, stdout, stderr) =
        run_cli(&["tune", "--preset", "paper", "--device", "gpu", "--json"]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["device"]["ga_on_device"], true);
    let rb = v["device"]["read_backs"].as_u64().unwrap();
    assert!((1..=2).contains(&rb), "read_backs {rb}");
    assert_eq!(v["generations"], 100);
    let (code, stdout, stderr) = run_cli(&[
        "tune",
        "--ga",
        "paper",
        "--pop",
        "64",
        "--generations",
        "10",
        "--device",
        "gpu",
        "--json",
        "--ga-on-host",
    ]);
    assert_eq!(code, 0, "{stderr}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["device"]["ga_on_device"], false);
    assert_eq!(v["device"]["read_backs"], 10);
}

/// Target and stall on the paper device path stop at the generation the twin stops at; the
/// wall-clock budget at the first poll.
#[test]
fn paper_stopping_rules_work_on_the_device() {
    check_stopping_rules(&config(30, 100, 5), 14, 3);
}

/// A device that refuses a buffer or is lost mid-run of the paper GA: one line, exit 2, no
/// output folder.
#[test]
fn paper_device_failure_mid_run_is_an_error_and_writes_nothing() {
    check_failure_mid_run(&["--preset", "paper"]);
}

/// One-sided Mann-Whitney U test (Mann and Whitney 1947, "On a test of whether one of two
/// random variables is stochastically larger than the other", Ann. Math. Statist. 18, 50-60)
/// of "x is stochastically larger than y": U = R_x - n_x (n_x + 1) / 2 with R_x the sum of x's
/// mid-ranks in the pooled sample (U counts the pairs with x > y, ties a half), and its normal
/// approximation z = (U - n_x n_y / 2) / sigma_U, sigma_U^2 = n_x n_y / 12 ((N + 1) -
/// sum (t^3 - t) / (N (N - 1))) over the tie groups of sizes t (Lehmann 1975,
/// "Nonparametrics", section 1.4). Returns (U, z).
fn mann_whitney(x: &[f64], y: &[f64]) -> (f64, f64) {
    let mut pooled: Vec<(f64, bool)> = x
        .iter()
        .map(|&v| (v, true))
        .chain(y.iter().map(|&v| (v, false)))
        .collect();
    pooled.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = pooled.len();
    let (mut r_x, mut ties) = (0.0, 0.0);
    let mut i = 0;
    while i < n {
        let mut j = i;
        while j + 1 < n && pooled[j + 1].0 == pooled[i].0 {
            j += 1;
        }
        let mid = (i + j) as f64 / 2.0 + 1.0;
        let t = (j - i + 1) as f64;
        ties += t * t * t - t;
        r_x += mid * pooled[i..=j].iter().filter(|p| p.1).count() as f64;
        i = j + 1;
    }
    let (nx, ny, nn) = (x.len() as f64, y.len() as f64, n as f64);
    let u = r_x - nx * (nx + 1.0) / 2.0;
    let var = nx * ny / 12.0 * ((nn + 1.0) - ties / (nn * (nn - 1.0)));
    (u, (u - nx * ny / 2.0) / var.sqrt())
}

/// The upper 1 % point of the standard normal (alpha = 0.01, one-sided).
const Z_99: f64 = 2.326_347_874;

/// The paper preset (30 x 100) over 50 seeds: the final f64 J (the best of the final
/// population and the best ever, re-scored in f64) of the device-shaped paper GA is not
/// stochastically larger than the host paper GA's, by a one-sided Mann-Whitney U test at
/// alpha = 0.01 (reject "not worse" when z > 2.326). The device-shaped runs go through the twin
/// on the CPU kernel (the twin equals the shader bit for bit on the same costs, tested above).
/// The test can fail: the same statistic rejects a run of 15 generations against the host's
/// 100.
#[test]
fn paper_device_ga_is_not_worse_than_the_host_paper_ga_over_50_seeds() {
    let p = problem();
    let b = Bounds::PAPER;
    let mut cpu = CpuEvaluator::new(&p);
    let j = |out: &Outcome| tune::rescore(&p, &tune::candidates(out, 30))[0].j;
    let (mut dev, mut host, mut short) = (Vec::new(), Vec::new(), Vec::new());
    for seed in 1..=50 {
        let cfg = GaConfig {
            seed,
            ..GaConfig::paper()
        };
        dev.push(j(&twin::run(&cfg, &b, &mut cpu, &mut ()).unwrap()));
        host.push(j(&cfg.run(&b, &mut cpu, &mut ()).unwrap()));
        let cut = GaConfig {
            generations: 15,
            ..cfg
        };
        short.push(j(&twin::run(&cut, &b, &mut cpu, &mut ()).unwrap()));
    }
    let (u, z) = mann_whitney(&dev, &host);
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        (s[24] + s[25]) / 2.0
    };
    assert!(
        z <= Z_99,
        "device-shaped paper GA worse than the host's: U {u}, z {z:.3}; medians {} vs {}",
        median(&dev),
        median(&host)
    );
    let (u_short, z_short) = mann_whitney(&short, &host);
    assert!(
        z_short > Z_99,
        "the test does not see 15 generations as worse: U {u_short}, z {z_short:.3}"
    );
    // No run goes below the problem's optimum, J 8.3993 (the host GA at 65 536 x 100,
    // PERFORMANCE.md): the f64 re-scoring is the truth whatever the GA's f32 fitness.
    assert!(dev.iter().chain(&host).all(|&v| v > 8.3993 * (1.0 - 1e-4)));
}
