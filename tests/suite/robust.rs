//! Robust tuning (issue 7): ensembles, robust statistics, stability screening, the MR damper and
//! the `robust` command.

use std::process::Command;

use ibl_gpu::batch::{BatchEvaluator, CpuEvaluator, Population, Problem};
use ibl_gpu::config::Settings;
use ibl_gpu::controller::{Actuator, Controller, Gains, LoopOrder};
use ibl_gpu::discretise::DelayMode;
use ibl_gpu::kernel::{self, Scratch};
use ibl_gpu::model::Plant;
use ibl_gpu::objective::Objective;
use ibl_gpu::robust::{self, EnsembleEvaluator, Robust, Sampling, SearchSettings, Statistic};
use ibl_gpu::scenario::{Scenario, Setpoint};
use ibl_gpu::sim64;

fn ensemble(spec: &str, m: usize, seed: u64) -> Vec<Plant> {
    let u = robust::Uncertainty::parse(spec).unwrap();
    robust::draw(&Plant::paper(), &u, m, Sampling::Lhs, seed)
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
    // SPEC section 1: T1 ~ 5.925 s, T2 ~ 1.305 s; J(paper gains) = 12.5101 on either form.
    let p = robust::process_form(&Plant::paper()).unwrap();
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
    let nominal = robust::process_form(&Plant::paper()).unwrap();
    let plants = ensemble("K=0%,T1=0%", 7, 3);
    assert!(plants.iter().all(|p| *p == nominal));
    let prob = robust::problem(&Settings::default(), &plants).unwrap();
    let sc = settings_with(nominal).scenario().unwrap();
    for g in [Gains::PAPER, Gains::new(3.0, 0.2, 0.4)] {
        let j = sim64::cost(&sc, g);
        let c = robust::per_plant_f64(&prob, g);
        assert_eq!(robust::mean(&c), j);
        assert_eq!(robust::worst(&c), j);
        assert_eq!(robust::cvar(&c, 0.9), j);
    }
    // The f32 ensemble evaluator equals the plain kernel on the nominal plant, bit for bit.
    let pop = Population::from_gains(&[Gains::PAPER, Gains::new(3.0, 0.2, 0.4)]);
    let mut one = vec![0.0; 2];
    CpuEvaluator::new(&Problem::single(sc))
        .evaluate(&pop, &mut one)
        .unwrap();
    for stat in [Statistic::Mean, Statistic::Worst, Statistic::Cvar] {
        let mut out = vec![0.0; 2];
        EnsembleEvaluator::new(&prob, Robust::new(stat, 0.8).unwrap())
            .evaluate(&pop, &mut out)
            .unwrap();
        assert_eq!(out, one, "{stat:?}");
    }
}

#[test]
fn worst_is_above_mean_and_cvar_between() {
    let plants = ensemble("K=20%,T1=20%,T2=20%,L=0.05", 32, 5);
    let prob = robust::problem(&Settings::default(), &plants).unwrap();
    for g in [Gains::PAPER, Gains::new(2.0, 0.5, 0.2)] {
        let c = robust::per_plant_f64(&prob, g);
        let (m, w) = (robust::mean(&c), robust::worst(&c));
        assert!(w > m, "{w} {m}");
        for alpha in [0.5, 0.75, 0.9] {
            let v = robust::cvar(&c, alpha);
            assert!(m <= v && v <= w, "alpha {alpha}: {m} {v} {w}");
        }
        // Edge levels: the whole ensemble, and the single worst plant.
        assert_eq!(robust::cvar(&c, 0.01), m);
        assert_eq!(robust::cvar(&c, 0.99), w);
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
        robust::Uncertainty::parse(s)
            .and_then(|u| robust::draw(&nominal, &u, m, Sampling::Uniform, 1))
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
    let tune = robust::problem(&Settings::default(), &tune_plants).unwrap();
    let eval = robust::problem(&Settings::default(), &held_out).unwrap();
    let nominal = Problem::single(
        settings_with(robust::process_form(&Plant::paper()).unwrap())
            .scenario()
            .unwrap(),
    );
    let ga = SearchSettings {
        population: 48,
        generations: 40,
        seed: 7,
        bounds: SearchSettings::PAPER_BOX,
    };
    let worst = Robust::new(Statistic::Worst, 0.9).unwrap();
    let (g_rob, _) = robust::search(&mut EnsembleEvaluator::new(&tune, worst), &ga).unwrap();
    let (g_nom, _) = robust::search(&mut EnsembleEvaluator::new(&nominal, worst), &ga).unwrap();
    let w_rob = robust::worst(&robust::per_plant_f64(&eval, g_rob));
    let w_nom = robust::worst(&robust::per_plant_f64(&eval, g_nom));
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
            let rho = robust::spectral_radius(&sc, g);
            if rho > 0.996 && rho < 1.007 {
                continue; // too slow to classify within 4000 samples
            }
            let y = sim64::simulate(&sc, g).y;
            let tail = y[y.len() - 50..].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let change = (y[y.len() - 1] - y[y.len() - 2]).abs();
            if robust::is_stable(&sc, g) {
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
    assert_eq!(params[0].actuator, ibl_gpu::layout::ACTUATOR_MR_DAMPER);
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

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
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
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}

#[test]
fn cli_robust_runs_and_reports_both_winners() {
    let dir = tempfile::tempdir().unwrap();
    let plot = dir.path().join("robust.svg");
    let json = dir.path().join("robust.json");
    let (code, out, err) = run(&[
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
