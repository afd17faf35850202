//! Robust tuning: ensembles, robust statistics, stability screening, the MR damper and
//! the `robust` command.

use ibl_gpu::control::controller::{Actuator, Controller, Gains, LoopOrder};
use ibl_gpu::control::objective::Objective;
use ibl_gpu::eval::batch::{self, BatchEvaluator, CpuEvaluator, Population, Problem};
use ibl_gpu::experiments::robust;
use ibl_gpu::experiments::statistics::{self, Robust, Statistic};
use ibl_gpu::experiments::tune;
use ibl_gpu::ga::{Bounds, GaConfig};
use ibl_gpu::io::config::Settings;
use ibl_gpu::plant::discretise::DelayMode;
use ibl_gpu::plant::ensemble::{self, Sampling};
use ibl_gpu::plant::model::Plant;
use ibl_gpu::plant::uncertainty::{Uncertainty, process_form};
use ibl_gpu::setup::robust_problem;
use ibl_gpu::sim::kernel::{self, Scratch};
use ibl_gpu::sim::scenario::{Scenario, Setpoint};
use ibl_gpu::sim::{sim64, stability};

use super::util::run_cli;

const STATS: [Statistic; 3] = [Statistic::Mean, Statistic::Worst, Statistic::Cvar];

fn stat(s: Statistic, alpha: f64) -> Robust {
    Robust::new(s, alpha).unwrap()
}

fn ensemble(spec: &str, m: usize, seed: u64) -> Vec<Plant> {
    let u = Uncertainty::parse(spec).unwrap();
    ensemble::draw(&Plant::paper(), &u, m, Sampling::Lhs, seed)
        .unwrap()
        .plants
}

fn settings_with(plant: Plant) -> Settings {
    Settings {
        plant,
        ..Settings::default()
    }
}

#[test]
fn paper_model_factors_into_the_spec_p2d() {
    // docs/model.md section 1: T1 ~ 5.925 s, T2 ~ 1.305 s; J(paper gains) = 12.5101 on either form.
    let p = process_form(&Plant::paper()).unwrap();
    let Plant::P2D { kp, tp1, tp2, td } = p.clone() else {
        panic!("{p:?}")
    };
    assert!((kp - 21.635).abs() < 1e-12 && td == 0.15);
    assert!(
        (tp1 - 5.925).abs() < 1e-3 && (tp2 - 1.305).abs() < 1e-3,
        "{tp1} {tp2}"
    );
    let sc = settings_with(p).scenario().unwrap();
    assert!((sim64::cost(&sc, Gains::PAPER) - 12.5101).abs() < 5e-5);
}

#[test]
fn identical_plants_give_exactly_the_nominal_cost() {
    let nominal = process_form(&Plant::paper()).unwrap();
    let plants = ensemble("K=0%,T1=0%", 7, 3);
    assert!(plants.iter().all(|p| *p == nominal));
    let sc = settings_with(nominal).scenario().unwrap();
    let gains = [Gains::PAPER, Gains::new(3.0, 0.2, 0.4)];
    let pop = Population::from_gains(&gains);
    let mut one = vec![0.0; 2];
    CpuEvaluator::new(&Problem::single(sc.clone()))
        .evaluate(&pop, &mut one)
        .unwrap();
    for s in STATS {
        let prob = robust_problem(&Settings::default(), &plants, stat(s, 0.8)).unwrap();
        for g in gains {
            let j = sim64::cost(&sc, g);
            let c = robust::per_plant_f64(&prob, g);
            assert_eq!(stat(s, 0.8).of(&c), j, "{s:?}");
            // The f64 re-scoring of a tuning run reduces through the problem.
            assert_eq!(batch::cost_f64(&prob, g), j, "{s:?}");
        }
        // The f32 batch evaluator the GA runs on equals the kernel on the nominal plant, bit
        // for bit.
        let mut out = vec![0.0; 2];
        CpuEvaluator::new(&prob).evaluate(&pop, &mut out).unwrap();
        assert_eq!(out, one, "{s:?}");
    }
}

#[test]
fn batch_reductions_are_the_robust_statistics_of_the_per_plant_kernel_costs() {
    // The CPU batch evaluator's reduced cost is the statistic of the per-plant f32 costs taken
    // in f64, for every statistic and a few CVaR levels, bit for bit.
    let plants = ensemble("K=20%,T1=20%,T2=20%,L=0.05", 10, 9);
    let gains: Vec<Gains> = (0..40)
        .map(|i| Gains::new(0.2 + 0.1 * i as f64, 0.02 * i as f64, 0.01 * i as f64))
        .collect();
    let pop = Population::from_gains(&gains);
    let per: Vec<Vec<f32>> = plants
        .iter()
        .map(|p| {
            let mut out = vec![0.0; pop.len()];
            CpuEvaluator::new(&Problem::single(
                settings_with(p.clone()).scenario().unwrap(),
            ))
            .evaluate(&pop, &mut out)
            .unwrap();
            out
        })
        .collect();
    for (s, alpha) in [
        (Statistic::Mean, 0.9),
        (Statistic::Worst, 0.9),
        (Statistic::Cvar, 0.5),
        (Statistic::Cvar, 0.8),
        (Statistic::Cvar, 0.95),
    ] {
        let r = stat(s, alpha);
        let prob = robust_problem(&Settings::default(), &plants, r).unwrap();
        let mut out = vec![0.0; pop.len()];
        CpuEvaluator::new(&prob).evaluate(&pop, &mut out).unwrap();
        for i in 0..pop.len() {
            let c: Vec<f64> = per.iter().map(|v| v[i] as f64).collect();
            assert_eq!(out[i], r.of(&c) as f32, "{s:?} {alpha} individual {i}");
        }
    }
}

#[test]
fn worst_is_above_mean_and_cvar_between() {
    let plants = ensemble("K=20%,T1=20%,T2=20%,L=0.05", 32, 5);
    let prob = robust_problem(&Settings::default(), &plants, stat(Statistic::Mean, 0.9)).unwrap();
    for g in [Gains::PAPER, Gains::new(2.0, 0.5, 0.2)] {
        let c = robust::per_plant_f64(&prob, g);
        let (m, w) = (statistics::mean(&c), statistics::worst(&c));
        assert!(w > m, "{w} {m}");
        for alpha in [0.5, 0.75, 0.9] {
            let v = statistics::cvar(&c, alpha);
            assert!(m <= v && v <= w, "alpha {alpha}: {m} {v} {w}");
        }
        // Edge levels: the whole ensemble, and the single worst plant.
        assert_eq!(statistics::cvar(&c, 0.01), m);
        assert_eq!(statistics::cvar(&c, 0.99), w);
    }
}

#[test]
fn latin_hypercube_puts_one_plant_in_each_stratum_and_is_seeded() {
    let m = 20;
    let plants = ensemble("K=10%,L=0.1..0.2", m, 11);
    let mut k_strata: Vec<usize> = plants
        .iter()
        .map(|p| match p {
            Plant::P2D { kp, .. } => {
                let (lo, hi) = (21.635 * 0.9, 21.635 * 1.1);
                ((kp - lo) / (hi - lo) * m as f64).floor() as usize
            }
            _ => unreachable!(),
        })
        .collect();
    k_strata.sort();
    assert_eq!(k_strata, (0..m).collect::<Vec<_>>());
    assert!(plants.iter().all(|p| (0.1..=0.2).contains(&p.delay())));
    assert_eq!(plants, ensemble("K=10%,L=0.1..0.2", m, 11));
    assert_ne!(plants, ensemble("K=10%,L=0.1..0.2", m, 12));
}

#[test]
fn bad_uncertainty_and_statistics_are_refused() {
    let nominal = Plant::paper();
    let draw = |s: &str, m: usize| {
        Uncertainty::parse(s).and_then(|u| ensemble::draw(&nominal, &u, m, Sampling::Uniform, 1))
    };
    for s in [
        "K=100%",
        "T1=6",
        "L=0.2",
        "T2=-1..2",
        "X=1",
        "K",
        "K=abc",
        "K=1%,K=2%",
    ] {
        let e = draw(s, 4).unwrap_err().to_string();
        assert!(e.contains("uncertainty"), "{s}: {e}");
    }
    assert!(
        draw("K=10%", 0)
            .unwrap_err()
            .to_string()
            .contains("M must be")
    );
    for a in [0.0, 1.0, -0.5, f64::NAN] {
        assert!(Robust::new(Statistic::Cvar, a).is_err(), "{a}");
    }
}

#[test]
fn robust_gains_beat_nominal_gains_worst_case_on_a_held_out_ensemble() {
    let spec = "K=30%,T1=30%,T2=30%,L=0.1";
    let tune_plants = ensemble(spec, 24, 1);
    let held_out = ensemble(spec, 48, 1001);
    let worst = stat(Statistic::Worst, 0.9);
    let tune_prob = robust_problem(&Settings::default(), &tune_plants, worst).unwrap();
    let eval = robust_problem(&Settings::default(), &held_out, worst).unwrap();
    let nominal = Problem::single(
        settings_with(process_form(&Plant::paper()).unwrap())
            .scenario()
            .unwrap(),
    );
    // The project's GA, as `ibl-gpu robust` runs it (on the CPU kernel here).
    let ga = GaConfig {
        pop: 48,
        generations: 40,
        seed: 7,
        ..GaConfig::default()
    };
    let run = |p: &Problem| {
        let (rep, _) =
            tune::tune(p, &mut CpuEvaluator::new(p), &ga, &Bounds::PAPER, &mut ()).unwrap();
        rep.best.gains()
    };
    let (g_rob, g_nom) = (run(&tune_prob), run(&nominal));
    let w_rob = statistics::worst(&robust::per_plant_f64(&eval, g_rob));
    let w_nom = statistics::worst(&robust::per_plant_f64(&eval, g_nom));
    assert!(
        w_rob < w_nom,
        "robust {g_rob:?} {w_rob} vs nominal {g_nom:?} {w_nom}"
    );
}

fn wide(order: LoopOrder) -> Controller {
    Controller {
        u_min: -1e12,
        u_max: 1e12,
        loop_order: order,
        ..Controller::default()
    }
}

#[test]
fn stability_screen_agrees_with_simulation() {
    // Without limits the loop is linear: bounded and converging iff every pole of the
    // delay-augmented matrix is inside the unit circle.
    let (mut stable, mut unstable) = (0, 0);
    for (ts, order) in [
        (0.1, LoopOrder::Textbook),
        (0.05, LoopOrder::Textbook),
        (0.1, LoopOrder::Liu),
    ] {
        let sc = Scenario::new(
            &Plant::paper(),
            ts,
            DelayMode::Exact,
            4000,
            wide(order),
            Setpoint::Step { amplitude: 1.0 },
            Objective::default(),
        )
        .unwrap();
        for g in [
            Gains::PAPER,
            Gains::new(0.3, 0.0, 0.02),
            Gains::new(1.0, 0.5, 0.1),
            Gains::new(5.0, 0.0, 0.0),
            Gains::new(20.0, 1.0, 1.0),
            Gains::new(10.0, 0.0, 1.0),
            Gains::new(2.0, 1.0, 0.5),
        ] {
            let rho = stability::spectral_radius(&sc, g);
            if rho > 0.996 && rho < 1.007 {
                continue; // too slow to classify within 4000 samples
            }
            let y = sim64::simulate(&sc, g).y;
            let tail = y[y.len() - 50..].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let change = (y[y.len() - 1] - y[y.len() - 2]).abs();
            if stability::is_stable(&sc, g) {
                stable += 1;
                assert!(
                    change < 1e-4 && tail.is_finite(),
                    "{g:?} ts {ts} {order:?}: rho {rho}, change {change}"
                );
            } else {
                unstable += 1;
                assert!(
                    tail.is_nan() || tail >= 1e6,
                    "{g:?} ts {ts} {order:?}: rho {rho}, tail {tail}"
                );
            }
        }
    }
    assert!(
        stable >= 3 && unstable >= 3,
        "{stable} stable, {unstable} unstable"
    );
}

const DAMPER: Actuator = Actuator::MrDamper {
    damper_max: 4.0,
    damper_off: 0.3,
};

#[test]
fn mr_damper_only_dissipates() {
    // The law itself over signs and magnitudes, including the clamp and w = 0.
    let vals = [-50.0, -4.0, -1.0, -1e-3, 0.0, 1e-3, 0.5, 4.0, 30.0];
    for &u in &vals {
        for &w in &vals {
            let t = DAMPER.apply(u, w);
            assert!(t * w <= 0.0, "u {u} w {w} -> {t}");
            if u * w < 0.0 {
                assert_eq!(t, u.clamp(-4.0, 4.0));
            } else {
                assert_eq!(t, -0.3 * w);
            }
        }
    }
    assert_eq!(Actuator::Ideal.apply(7.0, 1.0), 7.0);
    // In the loop (CPU reference): every torque entering the plant times the rate is <= 0.
    // From rest w = 0, so a pure damper never starts a motion: y stays 0 whatever the gains, and
    // J's error and rise terms are those of doing nothing (zero gains, ideal actuator); only the
    // commanded effort differs.
    let c = Controller {
        actuator: DAMPER,
        ..Controller::default()
    };
    let sc = Scenario::new(
        &Plant::paper(),
        0.1,
        DelayMode::Exact,
        100,
        c,
        Setpoint::Step { amplitude: 1.0 },
        Objective::default(),
    )
    .unwrap();
    let idle = sim64::evaluate(
        &settings_with(Plant::paper()).scenario().unwrap(),
        Gains::new(0.0, 0.0, 0.0),
    )
    .terms
    .unwrap();
    let gains = [
        Gains::PAPER,
        Gains::new(5.0, 0.5, 0.5),
        Gains::new(0.0, 0.0, 0.0),
    ];
    for g in gains {
        let ev = sim64::evaluate(&sc, g);
        let tr = &ev.trace;
        for k in 0..tr.t.len() {
            assert!(tr.torque_a[k] * tr.rate[k] <= 0.0 && tr.torque_b[k] * tr.rate[k] <= 0.0);
        }
        assert!(tr.y.iter().all(|&y| y == 0.0));
        let t = ev.terms.unwrap();
        assert_eq!((t.error, t.rise, t.penalty), (idle.error, idle.rise, 0.0));
        assert!(ev.cost >= idle.error + idle.rise);
    }
    // The f32 kernel agrees with the f64 reference.
    let pop = Population::from_gains(&gains);
    let (params, refs) = Problem::single(sc.clone()).kernel_inputs();
    assert_eq!(params[0].actuator, ibl_gpu::sim::layout::ACTUATOR_MR_DAMPER);
    let mut out = vec![0.0f32; gains.len()];
    kernel::evaluate(
        &params[0],
        &refs,
        &pop.kp,
        &pop.kd,
        &pop.ki,
        &mut out,
        &mut Scratch::default(),
    );
    for (o, g) in out.iter().zip(gains) {
        let j = sim64::cost(&sc, g);
        assert!(
            ((*o as f64) - j).abs() <= 1e-4 * j.abs(),
            "{g:?}: {o} vs {j}"
        );
    }
}

/// The damper study's drive (see `Scenario::drive`): a swing-like torque on the knee that
/// passes the actuator.
fn driven(actuator: Actuator, ts: f64, horizon: usize) -> Scenario {
    let drive: Vec<f64> = (0..horizon)
        .map(|k| 2.0 * (std::f64::consts::TAU * k as f64 * ts / 1.1).sin())
        .collect();
    Scenario::new(
        &Plant::paper(),
        ts,
        DelayMode::Exact,
        horizon,
        Controller {
            actuator,
            ..Controller::default()
        },
        Setpoint::Step { amplitude: 1.0 },
        Objective::default(),
    )
    .unwrap()
    .with_drive(drive)
    .unwrap()
}

#[test]
fn driven_knee_under_the_damper_moves_and_the_damper_only_dissipates() {
    // With the body's drive the knee moves, and the damper brakes that motion: every torque it
    // applies times the rate is <= 0 (the CPU reference; the GPU check is in gpu_parity), while
    // the ideal actuator under the same drive does positive work somewhere.
    let sc = driven(DAMPER, 0.02, 400);
    let ideal = driven(Actuator::Ideal, 0.02, 400);
    for g in [
        Gains::PAPER,
        Gains::new(5.0, 0.5, 0.5),
        Gains::new(0.0, 0.0, 0.0),
    ] {
        let tr = sim64::simulate(&sc, g);
        assert!(tr.y.iter().any(|y| y.abs() > 0.01), "{g:?}: no motion");
        for k in 0..tr.t.len() {
            assert!(tr.torque_a[k] * tr.rate[k] <= 0.0 && tr.torque_b[k] * tr.rate[k] <= 0.0);
        }
        // At rest at k = 0 the power is 0, so the largest is exactly 0.
        assert_eq!(sim64::max_actuator_power(&tr), 0.0);
        if g.kp > 0.0 {
            assert!(sim64::max_actuator_power(&sim64::simulate(&ideal, g)) > 0.0);
        }
    }
    // Zero gains: the damper gives only its off-state torque, so it differs from no actuator
    // (an ideal one commanded 0) by that viscous braking alone.
    let free = sim64::simulate(&ideal, Gains::new(0.0, 0.0, 0.0));
    let braked = sim64::simulate(&sc, Gains::new(0.0, 0.0, 0.0));
    let amp = |y: &[f64]| y.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    assert!(
        amp(&braked.y) < amp(&free.y),
        "{} {}",
        amp(&braked.y),
        amp(&free.y)
    );
    // The f32 CPU kernel applies the drive too: its costs follow the f64 reference, with and
    // without the damper, and its power figure stays <= 0 under the damper.
    let gains = [
        Gains::PAPER,
        Gains::new(5.0, 0.5, 0.5),
        Gains::new(0.0, 0.0, 0.0),
    ];
    let pop = Population::from_gains(&gains);
    for s in [&sc, &ideal] {
        let problem = Problem::single(s.clone());
        let mut out = vec![0.0; gains.len()];
        CpuEvaluator::new(&problem)
            .evaluate(&pop, &mut out)
            .unwrap();
        for (g, c) in gains.iter().zip(&out) {
            let truth = sim64::cost(s, *g);
            assert!(
                (*c as f64 - truth).abs() <= 1e-4 * truth.abs(),
                "{g:?}: f32 {c}, f64 {truth}"
            );
        }
    }
    let m = ibl_gpu::eval::select::cpu_metrics(&Problem::single(sc.clone()), &pop);
    assert!(
        m.iter().all(|m| m.max_power <= 0.0 && m.peak > 0.01),
        "{m:?}"
    );
}

#[test]
fn damper_settings_are_validated() {
    for a in [
        Actuator::MrDamper {
            damper_max: 0.0,
            damper_off: 0.1,
        },
        Actuator::MrDamper {
            damper_max: 1.0,
            damper_off: -0.1,
        },
    ] {
        let c = Controller {
            actuator: a,
            ..Controller::default()
        };
        assert!(c.validate().is_err(), "{a:?}");
    }
}

#[test]
fn cli_bad_input_exits_2_with_a_clear_message() {
    let small = ["--pop", "8", "--generations", "2"];
    for (args, needle) in [
        (vec!["--uncertainty", "K=120%"], "uncertainty"),
        (vec!["--uncertainty", "T2=2"], "T2"),
        (vec!["--plants", "0"], "M must be"),
        (vec!["--stat", "median"], "median"),
        (vec!["--cvar-alpha", "1"], "cvar-alpha"),
        (vec!["--cvar-alpha", "0"], "cvar-alpha"),
        (
            vec!["--actuator", "mr-damper", "--damper-max", "0"],
            "damper-max",
        ),
    ] {
        let mut a = vec!["robust"];
        a.extend(&args);
        a.extend(&small);
        let (code, _, err) = run_cli(&a);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn cli_robust_runs_and_reports_both_winners() {
    let dir = tempfile::tempdir().unwrap();
    let plot = dir.path().join("robust.svg");
    let json = dir.path().join("robust.json");
    let (code, out, err) = run_cli(&[
        "robust",
        "--plants",
        "6",
        "--eval-plants",
        "8",
        "--pop",
        "12",
        "--generations",
        "4",
        "--stat",
        "worst",
        "--plot",
        plot.to_str().unwrap(),
        "--out",
        json.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        out.contains("cost worst") && out.contains("stable fraction"),
        "{out}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["held_out"]["plants"], 8);
    assert_eq!(
        v["robust"]["held_out"]["costs"].as_array().unwrap().len(),
        8
    );
    assert!(v["nominal"]["gains"]["kp"].is_number());
    assert!(std::fs::metadata(&plot).unwrap().len() > 0);
}

/// `robust --device gpu` (lavapipe in CI) against `--device cpu`: the same GA and seeds find
/// gains whose f64 robust statistic on the tuning ensemble agrees closely, for each statistic.
#[test]
fn cli_robust_on_the_gpu_matches_the_cpu() {
    if super::util::gpu().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // The host GA on both devices (on the GPU the modern GA would otherwise run on the device,
    // with its own random numbers): the comparison is of the evaluators.
    let host_ga = dir.path().join("host_ga.toml");
    std::fs::write(&host_ga, "[ga]\non_host = true\n").unwrap();
    for stat in ["mean", "worst", "cvar"] {
        let mut found = Vec::new();
        for device in ["cpu", "gpu"] {
            let json = dir.path().join(format!("{stat}_{device}.json"));
            let (code, _, err) = run_cli(&[
                "robust",
                "--config",
                host_ga.to_str().unwrap(),
                "--plants",
                "8",
                "--eval-plants",
                "8",
                "--pop",
                "256",
                "--generations",
                "15",
                "--stat",
                stat,
                "--cvar-alpha",
                "0.75",
                "--device",
                device,
                "--quiet",
                "--out",
                json.to_str().unwrap(),
            ]);
            assert_eq!(code, 0, "{stat} {device}: {err}");
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
            assert_eq!(v["device"]["kind"], device, "{stat}");
            assert_eq!(v["seed"], 1);
            assert!(v["version"].is_string() && v["configuration"]["ga"]["pop"] == 256);
            found.push(v["robust"]["tuning_statistic"].as_f64().unwrap());
        }
        let (c, g) = (found[0], found[1]);
        assert!((c - g).abs() <= 1e-3 * c.abs(), "{stat}: cpu {c}, gpu {g}");
    }
}

/// The `[robust]` table of --config sets the ensembles and the statistic, the flags override
/// it, an unknown key is refused, and a report reruns as a --config to the same winner.
#[test]
fn cli_robust_table_is_read_and_a_report_reruns() {
    let dir = tempfile::tempdir().unwrap();
    let conf = dir.path().join("robust.toml");
    std::fs::write(
        &conf,
        "[robust]\nuncertainty = \"K=5%,L=0.02\"\nplants = 5\neval_plants = 3\nseed = 7\n\
         eval_seed = 9\nstat = \"cvar\"\ncvar_alpha = 0.6\nsampling = \"uniform\"\n",
    )
    .unwrap();
    let run = |extra: &[&str], out: &std::path::Path| {
        let mut a = vec![
            "robust",
            "--pop",
            "8",
            "--generations",
            "3",
            "--device",
            "cpu",
            "-q",
            "--out",
            out.to_str().unwrap(),
        ];
        a.extend(extra);
        let (code, _, err) = run_cli(&a);
        assert_eq!(code, 0, "{extra:?}: {err}");
        assert!(err.is_empty(), "-q prints nothing: {err}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
        v
    };
    let first = dir.path().join("first.json");
    let v = run(&["--config", conf.to_str().unwrap()], &first);
    assert_eq!(v["tuning"]["plants"], 5);
    assert_eq!(v["held_out"]["plants"], 3);
    assert_eq!(v["configuration"]["ensemble_seed"], 7);
    assert_eq!(v["configuration"]["eval_seed"], 9);
    assert_eq!(v["statistic"], "cvar");
    assert_eq!(v["cvar_alpha"], 0.6);
    assert_eq!(v["sampling"], "uniform");
    assert_eq!(v["uncertainty"]["entries"].as_array().unwrap().len(), 2);

    let flagged = dir.path().join("flagged.json");
    let w = run(
        &[
            "--config",
            conf.to_str().unwrap(),
            "--plants",
            "4",
            "--stat",
            "worst",
        ],
        &flagged,
    );
    assert_eq!(w["tuning"]["plants"], 4);
    assert_eq!(w["statistic"], "worst");
    assert_eq!(w["held_out"]["plants"], 3);

    let again = dir.path().join("again.json");
    let r = run(&["--config", first.to_str().unwrap()], &again);
    for key in ["robust", "nominal"] {
        assert_eq!(r[key]["gains"], v[key]["gains"], "{key}");
    }
    assert_eq!(r["held_out"], v["held_out"]);

    std::fs::write(&conf, "[robust]\nplant = 5\n").unwrap();
    let (code, _, err) = run_cli(&["robust", "--config", conf.to_str().unwrap()]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("[robust]") && err.lines().count() == 1,
        "{err}"
    );
}
