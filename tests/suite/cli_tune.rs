//! `ibl-gpu tune`, `reproduce`, `landscape` and `bench` through the real binary (small sizes;
//! the CPU path so that results are reproducible).

use std::path::Path;

use serde_json::Value;

use super::util::run_cli;

fn json(args: &[&str]) -> Value {
    let (code, out, err) = run_cli(args);
    assert_eq!(code, 0, "{args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{args:?}: {e}: {out}"))
}

fn example() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("examples/problem.toml")
        .to_string_lossy()
        .into_owned()
}

#[test]
fn tune_json_reports_f64_best_gains_and_the_run() {
    let args = [
        "tune",
        "--device",
        "cpu",
        "--pop",
        "64",
        "--generations",
        "6",
        "--json",
        "--quiet",
    ];
    let v = json(&args);
    let b = &v["best"];
    let (kp, kd, ki) = (
        b["kp"].as_f64().unwrap(),
        b["kd"].as_f64().unwrap(),
        b["ki"].as_f64().unwrap(),
    );
    assert!((0.0..=20.0).contains(&kp) && (0.0..=1.0).contains(&kd) && (0.0..=1.0).contains(&ki));
    // `best.j` is the f64 J: simulate scores the same gains to the same number (to 1e-10:
    // serde_json's default float parsing may be one ulp off in the gains; f32 differs by 1e-6).
    let (s_kp, s_kd, s_ki) = (kp.to_string(), kd.to_string(), ki.to_string());
    let sim = json(&[
        "simulate", "--kp", &s_kp, "--kd", &s_kd, "--ki", &s_ki, "--json",
    ]);
    let (j, j_sim) = (b["j"].as_f64().unwrap(), sim["cost"].as_f64().unwrap());
    assert!(
        (j - j_sim).abs() <= 1e-10 * j_sim,
        "{j} vs simulate {j_sim}"
    );
    assert_eq!(v["terms"]["total"], b["j"]);
    assert_eq!(v["history"]["best"].as_array().unwrap().len(), 6);
    assert_eq!(v["history"]["mean"].as_array().unwrap().len(), 6);
    assert_eq!(v["evaluations"], 64 * 6);
    assert!(v["evaluations_per_s"].as_f64().unwrap() > 0.0);
    assert_eq!(v["seed"], 1);
    assert_eq!(v["device"]["kind"], "cpu");
    assert_eq!(v["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(v["configuration"]["ga"]["kind"], "modern");
    assert_eq!(v["configuration"]["bounds"]["kp"][1], 20.0);
    assert!(v["step_info"]["rise_time"].is_number());
    // Same seed, same CPU path: the same report (timings aside).
    let w = json(&args);
    assert_eq!(v["best"], w["best"]);
    assert_eq!(v["history"], w["history"]);
}

#[test]
fn preset_paper_is_the_papers_run() {
    let v = json(&["tune", "--preset", "paper", "--device", "cpu", "--json"]);
    let ga = &v["configuration"]["ga"];
    assert_eq!(
        (ga["kind"].as_str(), ga["pop"].as_u64()),
        (Some("paper"), Some(30))
    );
    assert_eq!(
        (
            ga["generations"].as_u64(),
            ga["pc"].as_f64(),
            ga["pm"].as_f64()
        ),
        (Some(100), Some(0.9), Some(0.033))
    );
    assert_eq!(
        v["configuration"]["bounds"]["kd"],
        serde_json::json!([0.0, 1.0])
    );
    assert_eq!(v["configuration"]["settings"]["simulation"]["ts"], 0.1);
    assert_eq!(v["history"]["best"].as_array().unwrap().len(), 100);
    // A flag still wins over the preset.
    let v = json(&[
        "tune",
        "--preset",
        "paper",
        "--pop",
        "10",
        "--generations",
        "3",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(v["configuration"]["ga"]["pop"], 10);
}

#[test]
fn config_file_sets_what_the_flags_set() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("p.toml");
    std::fs::write(
        &cfg,
        "[simulation]\ndelay_mode = \"truncate\"\n[bounds]\nkp = [0.0, 5.0]\n[ga]\nkind = \"paper\"\npop = 20\ngenerations = 4\nseed = 9\npm_schedule = \"graded\"\ntime = \"1m\"\n",
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let v = json(&["tune", "--config", c, "--device", "cpu", "--json"]);
    let ga = &v["configuration"]["ga"];
    assert_eq!(
        (ga["kind"].as_str(), ga["pop"].as_u64(), ga["seed"].as_u64()),
        (Some("paper"), Some(20), Some(9))
    );
    assert_eq!(
        (ga["pm_schedule"].as_str(), ga["time_s"].as_f64()),
        (Some("graded"), Some(60.0))
    );
    assert_eq!(
        v["configuration"]["bounds"]["kp"],
        serde_json::json!([0.0, 5.0])
    );
    assert_eq!(
        v["configuration"]["settings"]["simulation"]["delay_mode"],
        "truncate"
    );
    assert_eq!(v["history"]["best"].as_array().unwrap().len(), 4);
    // Flags override the file.
    let v = json(&[
        "tune",
        "--config",
        c,
        "--seed",
        "3",
        "--kp-range",
        "1,2",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(v["seed"], 3);
    assert_eq!(
        v["configuration"]["bounds"]["kp"],
        serde_json::json!([1.0, 2.0])
    );
    let kp = v["best"]["kp"].as_f64().unwrap();
    assert!((1.0..=2.0).contains(&kp));
    // The shipped example parses and runs.
    let v = json(&[
        "tune",
        "--config",
        &example(),
        "--pop",
        "32",
        "--generations",
        "3",
        "--device",
        "cpu",
        "--json",
    ]);
    // Defaults the file leaves open follow the population the flag sets: 1 % of 32, at least 1.
    assert_eq!(v["configuration"]["ga"]["elite"], 1);
    assert_eq!(v["configuration"]["ga"]["pm"], 0.1);
}

#[test]
fn out_writes_csv_json_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (code, stdout, err) = run_cli(&[
        "tune",
        "--device",
        "cpu",
        "--pop",
        "40",
        "--generations",
        "5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("best gains kp = "), "{stdout}");
    let lines = |f: &str| {
        std::fs::read_to_string(out.join(f))
            .unwrap()
            .lines()
            .count()
    };
    assert_eq!(lines("history.csv"), 6);
    assert_eq!(lines("population.csv"), 41);
    assert_eq!(lines("step.csv"), 101);
    assert!(lines("rescored.csv") > 2);
    for f in ["convergence.svg", "step.svg"] {
        assert!(
            std::fs::read_to_string(out.join(f))
                .unwrap()
                .contains("<svg"),
            "{f}"
        );
    }
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(v["best"]["j"].is_number());
    assert!(out.join("gains.toml").is_file());
    // The outputs and the marker that lets a later run replace the folder.
    assert!(out.join(ibl_gpu::io::output::MARKER).is_file());
    assert_eq!(
        std::fs::read_dir(&out).unwrap().count(),
        9,
        "no temporary files left"
    );
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        1,
        "no staging folder or lock left beside it"
    );
}

#[test]
fn bad_input_is_one_clear_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let bad_ga = dir.path().join("ga.toml");
    std::fs::write(&bad_ga, "[ga]\nkind = \"simulated-annealing\"\n").unwrap();
    let bad_key = dir.path().join("key.toml");
    std::fs::write(&bad_key, "[bounds]\nkq = [0.0, 1.0]\n").unwrap();
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "[ga\npop = ").unwrap();
    let ours: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--pop", "0"], "population"),
        (vec!["--pop", "1"], "population"),
        (vec!["--generations", "0"], "generations"),
        (vec!["--pc", "1.5"], "pc"),
        (vec!["--pm", "2"], "pm"),
        (vec!["--kp-range", "5,1"], "inverted"),
        (vec!["--ki-range", "0.5,0.5"], "empty"),
        (vec!["--time", "soon"], "time"),
        (
            vec!["--config", bad_ga.to_str().unwrap()],
            "simulated-annealing",
        ),
        (vec!["--config", bad_key.to_str().unwrap()], "kq"),
        (vec!["--config", broken.to_str().unwrap()], "broken.toml"),
        (vec!["--config", "/nonexistent/problem.toml"], "nonexistent"),
    ];
    for (args, needle) in ours {
        let mut full = vec!["tune", "--device", "cpu"];
        full.extend(&args);
        let (code, out, err) = run_cli(&full);
        assert_eq!(code, 2, "{args:?}: stdout {out} stderr {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(
            err.starts_with("ibl-gpu: ") && err.contains(needle),
            "{args:?}: {err}"
        );
    }
    // Names clap knows the choices of: clap's message as one line with a pointer to --help.
    for args in [
        ["--ga", "annealing"],
        ["--objective", "speed"],
        ["--mutation", "swap"],
    ] {
        let mut full = vec!["tune", "--device", "cpu"];
        full.extend(&args);
        let (code, _, err) = run_cli(&full);
        assert_eq!(code, 2, "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(
            err.starts_with("ibl-gpu: ") && err.contains("--help") && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
    let (code, _, err) = run_cli(&["landscape", "--grid", "1", "--device", "cpu"]);
    assert_eq!(code, 2, "{err}");
    let (code, _, err) = run_cli(&["reproduce", "--loop", "liu"]);
    assert_eq!(code, 2, "{err}");
}

#[test]
fn landscape_finds_and_draws_the_grid_minimum() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("land");
    let v = json(&[
        "landscape",
        "--grid",
        "12",
        "--device",
        "cpu",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(v["grid"]["points"], 12 * 12 * 12);
    let (jg, jm) = (
        v["grid_minimum"]["j"].as_f64().unwrap(),
        v["minimum"]["j"].as_f64().unwrap(),
    );
    assert!(jm <= jg, "refinement made it worse: {jm} > {jg}");
    assert!((v["j_paper_gains"].as_f64().unwrap() - 12.5101).abs() < 5e-5);
    for plane in ["kp_kd", "kp_ki", "kd_ki"] {
        let csv = std::fs::read_to_string(out.join(format!("slice_{plane}.csv"))).unwrap();
        assert_eq!(csv.lines().count(), 145, "{plane}");
        assert_eq!(
            &std::fs::read(out.join(format!("slice_{plane}.png"))).unwrap()[1..4],
            b"PNG"
        );
    }
    assert!(out.join("minimum.json").exists());
}

#[test]
fn reproduce_reports_every_reading() {
    let v = json(&[
        "reproduce",
        "--pop",
        "256",
        "--generations",
        "20",
        "--large-seeds",
        "1",
        "--paper-seeds",
        "3",
        "--device",
        "cpu",
        "--json",
        "--quiet",
    ]);
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 6);
    for c in cases {
        let (jp, jb) = (
            c["j_paper"].as_f64().unwrap(),
            c["best"]["j"].as_f64().unwrap(),
        );
        assert!(jb.is_finite() && c["paper_ga"]["runs"] == 3, "{c}");
        // The local search from the paper's gains never ends above where it started.
        assert!(c["paper_local"]["j"].as_f64().unwrap() <= jp);
        if c["delay_mode"] == "exact" && c["loop_order"] == "textbook" {
            assert!((jp - 12.5101).abs() < 5e-5);
        }
    }
    assert!(!v["verdict"].as_array().unwrap().is_empty());
}

/// On a machine without a desktop session (no XDG_RUNTIME_DIR) probing the Vulkan adapters
/// prints nothing: Mesa's device-select layer used to make libwayland print
/// "error: XDG_RUNTIME_DIR is invalid or not set in the environment." on every probe.
#[test]
fn headless_adapter_probe_is_quiet() {
    if super::util::gpu().is_none() {
        return;
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
        .args([
            "tune",
            "--pop",
            "64",
            "--generations",
            "2",
            "--device",
            "gpu",
            "--quiet",
        ])
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("NODEVICE_SELECT")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains("XDG_RUNTIME_DIR"), "{err}");
}

#[test]
fn bench_reports_each_size() {
    let v = json(&[
        "bench",
        "--sizes",
        "30,64",
        "--generations",
        "5",
        "--repeat",
        "1",
        "--device",
        "cpu",
        "--json",
    ]);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(
        (rows[0]["ga"].as_str(), rows[1]["ga"].as_str()),
        (Some("paper"), Some("modern"))
    );
    for r in rows {
        assert!(
            r["best_j"].as_f64().unwrap().is_finite()
                && r["evaluations_per_s"].as_f64().unwrap() > 0.0
        );
        assert_eq!(r["device"], "cpu");
    }
}

/// `bench` with a robustness limit runs every size plain and under the limit on the same
/// evaluator, and the constrained row states its median wall time over the plain row's, the
/// time its margins took and whether its winner meets the limit in f64.
#[test]
fn bench_under_a_limit_sets_the_constrained_run_beside_the_plain_one() {
    let v = json(&[
        "bench",
        "--sizes",
        "256",
        "--generations",
        "10",
        "--repeat",
        "3",
        "--device",
        "cpu",
        "--ms-max",
        "1.4",
        "--json",
    ]);
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    let (plain, limited) = (&rows[0], &rows[1]);
    assert!(plain.get("constraints").is_none() && plain.get("wall_ratio").is_none());
    assert_eq!(limited["constraints"], "Ms <= 1.4");
    assert_eq!(limited["feasible"], true);
    assert_eq!(limited["pop"], 256);
    let f = |r: &Value, k: &str| r[k].as_f64().unwrap();
    assert_eq!(
        f(limited, "wall_ratio"),
        f(limited, "wall_median_s") / f(plain, "wall_median_s")
    );
    let m = f(limited, "margin_s");
    assert!(m > 0.0 && m < f(limited, "evaluate_s"), "{limited}");
    // A bad limit is refused before anything runs.
    let (code, out, err) = run_cli(&["bench", "--device", "cpu", "--ms-max", "1"]);
    assert_eq!(code, 2, "{out}");
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}
