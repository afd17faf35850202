//! The external drive (`--drive`, `[drive]`) and the damper study (`ibl-gpu damper`): what the MR
//! damper's constraint costs on the step and on gait tracking.

use std::path::Path;

use ibl_gpu::control::controller::{Actuator, Gains};
use ibl_gpu::control::damper;
use ibl_gpu::control::drive::{DriveSection, DriveSource, parse_csv};
use ibl_gpu::eval::select::Device;
use ibl_gpu::experiments::damper::{Experiment, run};
use ibl_gpu::ga::{Bounds, GaConfig};
use ibl_gpu::io::config::Settings;
use ibl_gpu::setup::{self, GaitExperiment};
use ibl_gpu::sim::sim64;

use super::util::run_cli;

const DAMPER: Actuator = Actuator::MrDamper {
    damper_max: 10.0,
    damper_off: 0.05,
};

fn inverse_drive() -> Settings {
    Settings {
        drive: DriveSection {
            source: DriveSource::Inverse,
            scale: 1.0,
        },
        ..Settings::default()
    }
}

fn gait(settings: &Settings) -> GaitExperiment {
    GaitExperiment::from_settings(settings, None).unwrap()
}

#[test]
fn drive_csv_is_interpolated_onto_the_samples_and_held_past_its_ends() {
    let v = parse_csv("time,torque\n0,0\n1,2\n", "t", 0.25, 6).unwrap();
    assert_eq!(v, vec![0.0, 0.5, 1.0, 1.5, 2.0, 2.0]);
    // A header `k` makes the first column sample indices; before the first row the first value.
    let v = parse_csv("k,torque\n1,1\n3,3\n", "k", 0.1, 5).unwrap();
    assert_eq!(v, vec![1.0, 1.0, 2.0, 3.0, 3.0]);
    // One row: a constant torque.
    assert_eq!(parse_csv("0,0.5\n", "c", 0.1, 3).unwrap(), vec![0.5; 3]);
    for (text, needle) in [
        ("", "no data rows"),
        ("time,torque\n", "no data rows"),
        ("0,1\n1,nan\n", "not a finite number"),
        ("0,1\n1,2\n1,3\n", "increase strictly"),
        ("0,1\n2,2\n1,3\n", "increase strictly"),
        ("0,1\n1\n", "two columns"),
        ("0,1\n1,x\n", "not a number"),
    ] {
        let e = parse_csv(text, "bad.csv", 0.1, 4).unwrap_err().to_string();
        assert!(e.contains(needle) && e.contains("bad.csv"), "{text:?}: {e}");
    }
    assert!("".parse::<DriveSource>().is_err());
    assert_eq!(
        "inverse".parse::<DriveSource>().unwrap(),
        DriveSource::Inverse
    );
}

#[test]
fn inverse_drive_holds_the_step_and_plays_the_gait_without_a_controller() {
    // Step: the drive is r / K, so with no integral action y settles at r for any kp (the loop's
    // y = K (kp (r - y) + r / K) has the root y = r), and with no gains at all too.
    let mut s = inverse_drive();
    s.simulation.horizon = 800;
    let sc = s.scenario().unwrap();
    let k = s.plant.transfer_function().unwrap().dc_gain();
    assert_eq!(sc.drive, vec![1.0 / k]);
    for g in [Gains::new(0.0, 0.0, 0.0), Gains::new(0.5, 0.2, 0.0)] {
        let y = *sim64::simulate(&sc, g).y.last().unwrap();
        assert!((y - 1.0).abs() < 1e-4, "{g:?}: {y}");
    }
    // Gait: the reference through the inverse model makes the knee follow with no controller
    // (the sampling leaves an O(Ts^2 r'') error), where without the drive it stays at rest.
    let zero = Gains::new(0.0, 0.0, 0.0);
    let (_, m) = gait(&s).tracking.run(zero);
    let (_, idle) = gait(&Settings::default()).tracking.run(zero);
    assert!(
        m.last_stride.rms < 0.05 && idle.last_stride.rms > 10.0,
        "{} {}",
        m.last_stride.rms,
        idle.last_stride.rms
    );
    // The drive scales.
    let mut half = s.clone();
    half.drive.scale = 0.5;
    assert_eq!(half.scenario().unwrap().drive, vec![0.5 / k]);
}

#[test]
fn the_ideal_actuator_tunes_at_least_as_well_as_the_damper_on_the_same_drive() {
    // The library's damper study (what `ibl-gpu damper` runs) on the paper's problem with the
    // inverse drive, on the CPU kernel.
    let mut settings = inverse_drive();
    settings.controller.actuator = DAMPER;
    let study = setup::damper_study(&settings, Experiment::Both, None).unwrap();
    let ga = GaConfig {
        pop: 512,
        generations: 40,
        seed: 7,
        ..GaConfig::default()
    };
    let report = run(&study, &ga, &Bounds::PAPER, &mut Device::cpu(), &mut ()).unwrap();
    assert_eq!(report.seed, 7);
    assert_eq!(report.damper, DAMPER);
    assert_eq!(report.device.as_ref().unwrap().kind, "cpu");
    let names: Vec<&str> = report.experiments.iter().map(|c| c.name).collect();
    assert_eq!(names, ["step", "gait"]);
    for c in report.experiments.iter() {
        let name = c.name;
        let [si, sd] = &c.scenarios;
        assert_eq!(si.drive, sd.drive, "{name}: the same drive in both");
        assert_eq!(si.controller.actuator, Actuator::Ideal, "{name}");
        assert_eq!(sd.controller.actuator, DAMPER, "{name}");
        let (ri, rd) = (&c.ideal, &c.mr_damper);
        // The re-scored costs are the f64 truth of the winners' gains.
        assert_eq!(ri.cost, sim64::cost(si, ri.gains));
        assert_eq!(rd.cost, sim64::cost(sd, rd.gains));
        assert_eq!(c.cost_increase, rd.cost - ri.cost);
        // The ideal actuator can apply any torque the damper can; 0.1 % covers the GA's noise.
        assert!(
            ri.cost <= rd.cost * (1.0 + 1e-3),
            "{name}: ideal {:?} {} vs damper {:?} {}",
            ri.gains,
            ri.cost,
            rd.gains,
            rd.cost
        );
        // The damper winner only dissipates, at every sample (f64 trace).
        let tr = sim64::simulate(sd, rd.gains);
        assert_eq!(
            tr.y, rd.trace.y,
            "{name}: the report's trace is the winner's"
        );
        for k in 0..tr.t.len() {
            assert!(
                tr.torque_a[k] * tr.rate[k] <= 0.0 && tr.torque_b[k] * tr.rate[k] <= 0.0,
                "{name}: k {k}"
            );
        }
        let u = rd.actuator_use;
        assert_eq!(u, damper::actuator_use(sd, &tr, c.window_start), "{name}");
        assert!(u.max_power <= 0.0 && u.work_in == 0.0, "{name}: {u:?}");
        assert!((0.0..=1.0).contains(&u.adding_share), "{name}: {u:?}");
        assert!(u.clipped_share.is_some_and(|c| (0.0..=1.0).contains(&c)));
        // The ideal winner is measured without a damper's range.
        let ui = ri.actuator_use;
        assert!(ui.clipped_share.is_none(), "{name}: {ui:?}");
    }
    // The gait arms are measured over the last stride.
    let g = report.experiments.gait.as_ref().unwrap();
    assert_eq!(g.window_start, gait(&settings).tracking.window_start());
    assert!(g.window_start > 0);
}

#[test]
fn actuator_use_counts_the_time_the_command_would_add_energy() {
    // A damper given the ideal winner's command sequence: where that command times the rate is
    // positive the damper drops it, so its applied torque there is exactly the off-state one.
    let [_, mr] = setup::damper_arms(&inverse_drive(), DAMPER);
    let sc = mr.scenario().unwrap();
    let tr = sim64::simulate(&sc, Gains::new(2.0, 0.5, 0.1));
    let u = damper::actuator_use(&sc, &tr, 0);
    let d = sc.plant.d;
    let mut dropped = 0usize;
    for k in d..tr.t.len() {
        let w = tr.rate[k];
        if tr.u[k - d] * w > 0.0 {
            dropped += 1;
            assert_eq!(tr.torque_b[k], -0.05 * w);
        }
    }
    // The paper's delay is 1.5 samples: half of each interval holds u[k-d-1], half u[k-d], so
    // the share lies within half a share of the u[k-d] count.
    let share_b = dropped as f64 / tr.t.len() as f64;
    assert!(u.adding_share > 0.0, "{u:?}");
    assert!((u.adding_share - share_b).abs() <= 0.5 * share_b + 1e-12);
}

fn file(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_string()
}

#[test]
fn bad_drive_and_damper_input_exits_2_with_one_line_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let nan = file(dir.path(), "nan.csv", "t,torque\n0,1\n0.5,NaN\n");
    let empty = file(dir.path(), "empty.csv", "");
    let back = file(dir.path(), "back.csv", "0,1\n1,1\n0.5,1\n");
    let missing = dir.path().join("missing.csv");
    let missing = missing.to_str().unwrap();
    let out = dir.path().join("out");
    let small = ["--pop", "8", "--generations", "2", "--device", "cpu"];
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["damper", "--drive", &nan], "finite"),
        (vec!["damper", "--drive", &empty], "no data rows"),
        (vec!["damper", "--drive", &back], "increase strictly"),
        (vec!["damper", "--drive", missing], "cannot read"),
        (vec!["damper", "--drive-scale", "nan"], "drive-scale"),
        (vec!["damper", "--drive", "none"], "--drive none"),
        (vec!["damper", "--actuator", "ideal"], "--actuator"),
        (vec!["damper", "--damper-max", "0"], "damper-max"),
        (vec!["damper", "--damper-off", "-1"], "damper-off"),
        (vec!["simulate", "--drive", &nan], "finite"),
        (
            vec!["simulate", "--damper-max", "3"],
            "--actuator mr-damper",
        ),
        (vec!["track", "--drive", &back], "increase strictly"),
        (vec!["tune", "--drive", &empty], "no data rows"),
        (vec!["robust", "--drive", &nan], "finite"),
    ];
    for (args, needle) in cases {
        let mut a = args.clone();
        if a[0] != "simulate" && a[0] != "track" {
            a.extend(small);
        }
        if a[0] == "damper" || a[0] == "tune" {
            a.extend(["--out", out.to_str().unwrap()]);
        }
        let (code, stdout, err) = run_cli(&a);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(stdout.is_empty(), "{args:?}: {stdout}");
        assert!(!out.exists(), "{args:?} left {}", out.display());
    }
}

#[test]
fn simulate_and_track_apply_the_drive_from_flags_and_config() {
    let dir = tempfile::tempdir().unwrap();
    // The flag and the `[drive]` table give the same run, and it is the library's.
    let cfg = file(
        dir.path(),
        "p.toml",
        "[drive]\nsource = \"inverse\"\nscale = 2.0\n",
    );
    let cost = |args: &[&str]| {
        let (code, out, err) = run_cli(args);
        assert_eq!(code, 0, "{args:?}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["cost"].as_f64().unwrap()
    };
    let mut s = inverse_drive();
    s.drive.scale = 2.0;
    s.controller.actuator = DAMPER;
    let truth = sim64::cost(&s.scenario().unwrap(), Gains::PAPER);
    let base = ["simulate", "--json", "--actuator", "mr-damper"];
    let from_flags = cost(&[&base[..], &["--drive", "inverse", "--drive-scale", "2"]].concat());
    let from_file = cost(&[&base[..], &["--config", &cfg]].concat());
    assert_eq!(from_flags, truth);
    assert_eq!(from_file, truth);
    assert_ne!(truth, cost(&base));
    // A CSV drive on the gait: a constant push moves the tracking cost.
    let push = file(dir.path(), "push.csv", "time,torque\n0,0\n1,0.5\n");
    let track_cost = |extra: &[&str]| {
        let (code, out, err) = run_cli(&[&["track", "--json"][..], extra].concat());
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["metrics"]["cost"].as_f64().unwrap()
    };
    assert_ne!(track_cost(&["--drive", &push]), track_cost(&[]));
}

#[test]
fn cli_damper_study_runs_end_to_end_with_json_and_out() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("study");
    let (code, stdout, err) = run_cli(&[
        "damper",
        "--pop",
        "64",
        "--generations",
        "8",
        "--seed",
        "3",
        "--device",
        "cpu",
        "--quiet",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["command"], "damper");
    assert_eq!(v["seed"], 3);
    assert!(v["version"].is_string());
    assert_eq!(v["device"]["kind"], "cpu");
    assert_eq!(v["configuration"]["ga"]["pop"], 64);
    assert_eq!(v["drive"]["source"], "inverse");
    assert_eq!(v["damper"]["kind"], "mr-damper");
    for e in ["step", "gait"] {
        let x = &v["experiments"][e];
        let (ji, jd) = (
            x["ideal"]["cost"].as_f64().unwrap(),
            x["mr_damper"]["cost"].as_f64().unwrap(),
        );
        assert!(ji.is_finite() && jd.is_finite(), "{e}");
        assert_eq!(x["cost_increase"].as_f64().unwrap(), jd - ji);
        let u = &x["mr_damper"]["actuator_use"];
        assert!(u["max_power"].as_f64().unwrap() <= 0.0, "{e}: {u}");
        let share = u["adding_share"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&share), "{e}");
        for f in [format!("{e}.csv"), format!("{e}.svg")] {
            assert!(std::fs::metadata(out.join(&f)).unwrap().len() > 0, "{f}");
        }
    }
    let header = std::fs::read_to_string(out.join("step.csv")).unwrap();
    assert!(
        header.starts_with("t,r,drive,y_ideal,u_ideal,y_damper,u_damper,torque_damper,rate_damper")
    );
    let saved: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(saved, v);
    // The text report.
    let (code, text, err) = run_cli(&[
        "damper",
        "--experiment",
        "step",
        "--pop",
        "32",
        "--generations",
        "4",
        "--device",
        "cpu",
        "--quiet",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        text.contains("mr-damper") && text.contains("the constraint costs"),
        "{text}"
    );
    assert!(!text.contains("gait tracking"), "{text}");
}

/// `damper --device gpu` (lavapipe in CI) against `--device cpu`: the same GA and seed find
/// winners whose f64 costs agree closely.
#[test]
fn cli_damper_on_the_gpu_matches_the_cpu() {
    if super::util::gpu().is_none() {
        return;
    }
    // The host GA on both devices (on the GPU the modern GA would otherwise run on the device,
    // with its own random numbers): the comparison is of the evaluators.
    let dir = tempfile::tempdir().unwrap();
    let host_ga = dir.path().join("host_ga.toml");
    std::fs::write(&host_ga, "[ga]\non_host = true\n").unwrap();
    let mut found = Vec::new();
    for device in ["cpu", "gpu"] {
        let (code, out, err) = run_cli(&[
            "damper",
            "--config",
            host_ga.to_str().unwrap(),
            "--pop",
            "256",
            "--generations",
            "15",
            "--device",
            device,
            "--quiet",
            "--json",
        ]);
        assert_eq!(code, 0, "{device}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["device"]["kind"], device);
        found.push(v["experiments"].clone());
    }
    for e in ["step", "gait"] {
        for arm in ["ideal", "mr_damper"] {
            let c = found[0][e][arm]["cost"].as_f64().unwrap();
            let g = found[1][e][arm]["cost"].as_f64().unwrap();
            assert!(
                (c - g).abs() <= 1e-2 * c.abs(),
                "{e} {arm}: cpu {c}, gpu {g}"
            );
        }
    }
}
