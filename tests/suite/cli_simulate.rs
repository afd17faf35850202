//! `ibl-gpu simulate` through the real binary.

use super::util::run_cli;

#[test]
fn paper_gains_print_the_specified_j() {
    let (code, out, _) = run_cli(&[
        "simulate", "--kp", "0.6733", "--kd", "0.7145", "--ki", "0.0952",
    ]);
    assert_eq!(code, 0);
    let j: f64 = out
        .lines()
        .find_map(|l| l.strip_prefix("J = "))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no J line in {out}"));
    assert!((j - 12.5101).abs() < 5e-5, "J {j}");
    let (code, out, _) = run_cli(&["simulate", "--json"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!((v["cost"].as_f64().unwrap() - 12.5101).abs() < 5e-5);
    assert_eq!(v["discretisation"]["d"], 1);
    assert!(v["version"].is_string());
}

#[test]
fn writes_csv_and_plots() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("run.csv");
    let svg = dir.path().join("run.svg");
    let png = dir.path().join("run.png");
    let (code, _, err) = run_cli(&[
        "simulate",
        "--out",
        csv.to_str().unwrap(),
        "--plot",
        svg.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(text.lines().count(), 101);
    assert!(text.starts_with("t,r,y,u,e"));
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
    let (code, _, err) = run_cli(&["simulate", "--plot", png.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    // Nothing but the outputs is left behind (no temporary files).
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 3);
}

#[test]
fn config_file_and_flags() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("p.toml");
    std::fs::write(
        &cfg,
        "[simulation]\nts = 0.05\nhorizon = 200\n[plant]\ntype = \"P2D\"\nKp = 21.635\nTp1 = 5.925\nTp2 = 1.305\nTd = 0.15\n",
    )
    .unwrap();
    let (code, out, err) = run_cli(&["simulate", "--config", cfg.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["discretisation"]["d"], 3);
    assert_eq!(v["settings"]["simulation"]["horizon"], 200);
    // A flag overrides the file.
    let (_, out, _) = run_cli(&[
        "simulate",
        "--config",
        cfg.to_str().unwrap(),
        "--horizon",
        "50",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["settings"]["simulation"]["horizon"], 50);
    // A plant file in the wrapped form identify writes.
    let plant = dir.path().join("model.json");
    std::fs::write(
        &plant,
        r#"{"plant": {"type": "P1D", "Kp": 2.0, "Tp1": 1.0, "Td": 0.05}, "fit_percent": 99}"#,
    )
    .unwrap();
    let (code, out, err) = run_cli(&["simulate", "--plant", plant.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["settings"]["plant"]["type"], "P1D");
}

#[test]
fn bad_input_is_one_line_and_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let bad_toml = dir.path().join("bad.toml");
    std::fs::write(&bad_toml, "[simulation\nts = ").unwrap();
    let unknown = dir.path().join("unknown.toml");
    std::fs::write(&unknown, "[plant]\ntype = \"P9Z\"\nKp = 1.0\n").unwrap();
    let neg = dir.path().join("neg.json");
    std::fs::write(&neg, r#"{"type": "P1D", "Kp": 1.0, "Tp1": -2.0}"#).unwrap();
    let cases: Vec<Vec<&str>> = vec![
        vec!["simulate", "--kp", "nan"],
        vec!["simulate", "--kd", "inf"],
        vec!["simulate", "--ki", "-1"],
        vec!["simulate", "--ts", "0"],
        vec!["simulate", "--ts", "-0.1"],
        vec!["simulate", "--horizon", "0"],
        vec!["simulate", "--u-min", "5", "--u-max", "-5"],
        vec!["simulate", "--config", bad_toml.to_str().unwrap()],
        vec!["simulate", "--config", unknown.to_str().unwrap()],
        vec!["simulate", "--plant", neg.to_str().unwrap()],
        vec!["simulate", "--plant", "/nonexistent/model.json"],
        vec!["simulate", "--delay-mode", "sideways"],
        vec!["simulate", "--plot", "/tmp/x.jpeg"],
    ];
    for args in cases {
        let (code, out, err) = run_cli(&args);
        assert_eq!(code, 2, "{args:?}: stdout {out} stderr {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        if !args.contains(&"--delay-mode") {
            assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        }
    }
}

/// A type-1 plant (an integrator, G(0) infinite) under P control settles at the setpoint: the
/// closed-loop DC gain kp G(0) / (1 + kp G(0)) tends to 1. Step metrics must be numbers, and the
/// settled output of a long run equals the final value they are measured against.
#[test]
fn an_integrating_plant_without_integral_action_settles_at_the_setpoint() {
    let dir = tempfile::tempdir().unwrap();
    let plant = dir.path().join("integrator.json");
    // 2 / (s (s + 1)), no delay: with kp = 0.5 the loop is 1 / (s^2 + s + 1), well damped.
    std::fs::write(
        &plant,
        r#"{"type": "tf", "num": [2.0], "den": [1.0, 1.0, 0.0], "delay": 0.0}"#,
    )
    .unwrap();
    let (code, out, err) = run_cli(&[
        "simulate",
        "--plant",
        plant.to_str().unwrap(),
        "--kp",
        "0.5",
        "--kd",
        "0",
        "--ki",
        "0",
        "--ts",
        "0.01",
        "--horizon",
        "3000",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let info = &v["step_info"];
    let fv = info["final_value"]
        .as_f64()
        .or(info["steady_state_value"].as_f64());
    let fv = fv.unwrap_or_else(|| panic!("no final value in {info}"));
    assert!((fv - 1.0).abs() < 1e-12, "final value {fv}");
    assert!(info["rise_time"].as_f64().is_some(), "{info}");
    assert!(info["settling_time"].as_f64().is_some(), "{info}");
}
