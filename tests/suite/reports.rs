//! Results that flow: reports as configuration and gains (`--config REPORT`, `--gains REPORT`),
//! gains files, overlays of several gain sets, figure labels, and bad input, all through the
//! real binary.

use std::path::Path;

use serde_json::Value;

use super::util::run_cli;

fn json_of(args: &[&str]) -> Value {
    let (code, out, err) = run_cli(args);
    assert_eq!(code, 0, "{args:?}: {err}");
    serde_json::from_str(&out).unwrap_or_else(|e| panic!("{args:?}: {e}: {out}"))
}

fn simulate_cost(args: &[&str]) -> f64 {
    let mut a = vec!["simulate", "--json"];
    a.extend_from_slice(args);
    json_of(&a)["cost"].as_f64().unwrap()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// |a - b| / |b|.
fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn a_tune_report_reruns_its_winner_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t");
    // Settings away from the defaults, so that reading them back is what gives the same J.
    let (code, _, err) = run_cli(&[
        "tune",
        "--pop",
        "64",
        "--generations",
        "6",
        "--device",
        "cpu",
        "--quiet",
        "--filter-tf",
        "0.05",
        "--u-max",
        "8",
        "--w3",
        "3",
        "--derivative",
        "measurement",
        "--out",
        p(&out),
    ]);
    assert_eq!(code, 0, "{err}");
    let report_path = out.join("report.json");
    let report: Value =
        serde_json::from_str(&std::fs::read_to_string(&report_path).unwrap()).unwrap();
    assert_eq!(report["schema_version"], 2);
    assert!(report["command_line"].as_array().unwrap().len() > 3);
    let j = report["best"]["j"].as_f64().unwrap();
    let r = p(&report_path);
    let j_report = simulate_cost(&["--config", r, "--gains", r]);
    assert!(rel(j_report, j) < 1e-12, "{j_report} vs {j}");
    // gains.toml holds the same gains, bit for bit.
    let gains_toml = out.join("gains.toml");
    let text = std::fs::read_to_string(&gains_toml).unwrap();
    let t: toml::Table = toml::from_str(&text).unwrap();
    for k in ["kp", "kd", "ki"] {
        assert_eq!(
            t[k].as_float().unwrap().to_bits(),
            report["best"][k].as_f64().unwrap().to_bits(),
            "{k}"
        );
    }
    let j_toml = simulate_cost(&["--config", r, "--gains", p(&gains_toml)]);
    assert_eq!(j_toml.to_bits(), j_report.to_bits());
    // Without the report's settings the same gains give another J (the settings were read).
    let j_default = simulate_cost(&["--gains", r]);
    assert!(rel(j_default, j) > 1e-6, "{j_default} vs {j}");
    // Flags win over the file: --kp replaces the file's kp.
    let v = json_of(&[
        "simulate", "--json", "--config", r, "--gains", r, "--kp", "0.5",
    ]);
    assert_eq!(v["gains"]["kp"].as_f64(), Some(0.5));
    assert_eq!(v["gains"]["kd"], report["best"]["kd"]);
    // A tune from the report's configuration reruns the same GA: the same winner.
    let again = json_of(&[
        "tune", "--config", r, "--json", "--device", "cpu", "--quiet",
    ]);
    assert_eq!(again["best"], report["best"]);
}

#[test]
fn robust_and_damper_reports_give_each_arm_its_nominal_cost() {
    let dir = tempfile::tempdir().unwrap();
    let robust = dir.path().join("robust.json");
    let (code, out, err) = run_cli(&[
        "robust",
        "--pop",
        "32",
        "--generations",
        "4",
        "--plants",
        "4",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    std::fs::write(&robust, &out).unwrap();
    let v: Value = serde_json::from_str(&out).unwrap();
    let r = p(&robust);
    let arm = format!("{r}#nominal");
    let j = simulate_cost(&["--config", r, "--gains", &arm]);
    let want = v["nominal"]["nominal_cost"].as_f64().unwrap();
    assert!(rel(j, want) < 1e-12, "{j} vs {want}");
    // The default arm is the robust winner, with its recorded f64 cost on the nominal plant.
    let g = json_of(&["simulate", "--json", "--config", r, "--gains", r])["gains"].clone();
    assert_eq!(g, v["robust"]["gains"]);
    let j = simulate_cost(&["--config", r, "--gains", r]);
    let want = v["robust"]["nominal_cost"].as_f64().unwrap();
    assert!(rel(j, want) < 1e-12, "{j} vs {want}");

    let damper = dir.path().join("damper.json");
    let (code, out, err) = run_cli(&[
        "damper",
        "--pop",
        "32",
        "--generations",
        "4",
        "--experiment",
        "step",
        "--device",
        "cpu",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    std::fs::write(&damper, &out).unwrap();
    let v: Value = serde_json::from_str(&out).unwrap();
    let d = p(&damper);
    let step = &v["experiments"]["step"];
    let mr = simulate_cost(&["--config", d, "--gains", &format!("{d}#step-mr-damper")]);
    let want = step["mr_damper"]["cost"].as_f64().unwrap();
    assert!(rel(mr, want) < 1e-12, "mr damper {mr} vs {want}");
    // The default arm is the damper's, which the report's settings hold.
    assert_eq!(
        simulate_cost(&["--config", d, "--gains", d]).to_bits(),
        mr.to_bits()
    );
    let ideal = simulate_cost(&[
        "--config",
        d,
        "--gains",
        &format!("{d}#step-ideal"),
        "--actuator",
        "ideal",
    ]);
    let want = step["ideal"]["cost"].as_f64().unwrap();
    assert!(rel(ideal, want) < 1e-12, "ideal {ideal} vs {want}");
}

#[test]
fn a_hand_written_config_still_refuses_unknown_keys() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.json");
    std::fs::write(&cfg, r#"{"simulation": {"ts": 0.1}, "best": {"kp": 1}}"#).unwrap();
    let (code, _, err) = run_cli(&["simulate", "--config", p(&cfg)]);
    assert_eq!(code, 2);
    assert!(err.contains("unknown field"), "{err}");
    // In a report the configuration section is read as strictly.
    std::fs::write(
        &cfg,
        r#"{"command": "tune", "best": {"kp": 1, "kd": 0, "ki": 0}, "configuration": {"settings": {"simulation": {"tss": 0.1}}}}"#,
    )
    .unwrap();
    let (code, _, err) = run_cli(&["simulate", "--config", p(&cfg)]);
    assert_eq!(code, 2);
    assert!(err.contains("tss"), "{err}");
}

#[test]
fn small_gains_files_in_both_forms() {
    let dir = tempfile::tempdir().unwrap();
    let par = dir.path().join("par.toml");
    std::fs::write(&par, "kp = 0.6733\nkd = 0.7145\nki = 0.0952\n").unwrap();
    let ideal = dir.path().join("ideal.json");
    // Ti = kp/ki, Td = kd/kp of the paper's gains.
    let (kp, kd, ki) = (0.6733f64, 0.7145f64, 0.0952f64);
    std::fs::write(
        &ideal,
        format!(
            r#"{{"kp": {kp}, "ti": {:?}, "td": {:?}}}"#,
            kp / ki,
            kd / kp
        ),
    )
    .unwrap();
    let a = simulate_cost(&["--gains", p(&par)]);
    let b = simulate_cost(&["--gains", p(&ideal)]);
    // docs/model.md section 4: the paper's gains give J = 12.5101.
    assert!((a - 12.5101).abs() < 5e-5, "{a}");
    assert!(rel(b, a) < 1e-12, "{b} vs {a}");
}

#[test]
fn two_gain_sets_overlay_in_one_csv_table_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let a = dir.path().join("a.toml");
    let b = dir.path().join("b.toml");
    std::fs::write(&a, "kp = 0.6733\nkd = 0.7145\nki = 0.0952\n").unwrap();
    std::fs::write(&b, "kp = 1.2\nkd = 0.9\nki = 0.15\n").unwrap();
    let csv = dir.path().join("o.csv");
    let svg = dir.path().join("o.svg");
    let (code, out, err) = run_cli(&[
        "simulate",
        "--gains",
        p(&a),
        "--label",
        "paper",
        "--gains",
        p(&b),
        "--label",
        "faster",
        "--out",
        p(&csv),
        "--plot",
        p(&svg),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    assert_eq!(
        header,
        [
            "t", "r", "y_paper", "u_paper", "e_paper", "y_faster", "u_faster", "e_faster"
        ]
    );
    // The two y columns are the two runs.
    let row: Vec<f64> = text
        .lines()
        .nth(30)
        .unwrap()
        .split(',')
        .map(|x| x.parse().unwrap())
        .collect();
    assert_ne!(row[2], row[5]);
    // The table has a row per set, with its J; the paper's is 12.5101 (docs/model.md section 4).
    let paper_row = out.lines().find(|l| l.starts_with("paper ")).expect(&out);
    assert!(paper_row.contains("12.5101"), "{paper_row}");
    assert!(out.lines().any(|l| l.starts_with("faster ")), "{out}");
    let svg_text = std::fs::read_to_string(&svg).unwrap();
    for label in [
        "time / s",
        "knee angle / deg",
        "torque u / N m",
        "y, paper",
        "y, faster",
        "u, faster",
    ] {
        assert!(svg_text.contains(label), "no '{label}' in the figure");
    }

    let (code, table, err) = run_cli(&[
        "track",
        "--gains",
        p(&a),
        "--gains",
        p(&b),
        "--label",
        "paper",
        "--label",
        "faster",
        "--strides",
        "2",
        "--out",
        p(&csv),
        "--plot",
        p(&svg),
    ]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let header = text.lines().next().unwrap();
    assert!(
        header.contains("angle_paper") && header.contains("angle_faster"),
        "{header}"
    );
    let svg_text = std::fs::read_to_string(&svg).unwrap();
    assert!(svg_text.contains("knee flexion / deg") && svg_text.contains("faster"));
    // The table's margins row holds each set's phase margin, as its own run reports it.
    let row = table
        .lines()
        .find(|l| l.trim_start().starts_with("phase margin / deg"))
        .unwrap_or_else(|| panic!("no margins row in {table}"));
    let cells: Vec<&str> = row.split_whitespace().skip(4).collect();
    for (file, cell) in [&a, &b].iter().zip(&cells) {
        let (code, out, err) = run_cli(&["track", "--gains", p(file), "--strides", "2", "--json"]);
        assert_eq!(code, 0, "{err}");
        let v: Value = serde_json::from_str(&out).unwrap();
        let pm = v["margins"]["phase_margin_deg"].as_f64().unwrap();
        assert_eq!(*cell, format!("{pm:.1}"), "{row}");
    }
}

#[test]
fn single_run_figure_axes_carry_units_and_size() {
    let dir = tempfile::tempdir().unwrap();
    let svg = dir.path().join("s.svg");
    let (code, _, err) = run_cli(&["simulate", "--plot", p(&svg), "--plot-size", "640x480"]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(&svg).unwrap();
    for label in ["time / s", "knee angle / deg", "torque u / N m"] {
        assert!(text.contains(label), "no '{label}'");
    }
    assert!(text.contains("width=\"640\"") && text.contains("height=\"480\""));
}

#[test]
fn track_without_gains_says_which_and_where_better_tracking_comes_from() {
    let (code, out, err) = run_cli(&["track", "--strides", "2"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("the paper's gains"), "{out}");
    assert!(
        out.contains("--feedforward") && out.contains("tune --objective gait"),
        "{out}"
    );
}

/// One line on stderr, exit code 2, and `unwritten` not created.
fn refused(args: &[&str], unwritten: &Path, says: &str) {
    let (code, _, err) = run_cli(args);
    assert_eq!(code, 2, "{args:?}: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert!(err.contains(says), "{args:?}: '{err}' lacks '{says}'");
    assert!(
        !unwritten.exists(),
        "{args:?} wrote {}",
        unwritten.display()
    );
}

#[test]
fn bad_gains_and_export_input_is_one_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("never.csv");
    let missing = dir.path().join("missing.toml");
    std::fs::write(&missing, "kp = 1.0\nki = 0.1\n").unwrap();
    refused(
        &["simulate", "--gains", p(&missing), "--out", p(&csv)],
        &csv,
        "missing gain kd",
    );
    let nan = dir.path().join("nan.toml");
    std::fs::write(&nan, "kp = nan\nkd = 0.7\nki = 0.1\n").unwrap();
    refused(
        &["simulate", "--gains", p(&nan), "--out", p(&csv)],
        &csv,
        "not a finite number",
    );
    let inf = dir.path().join("inf.json");
    std::fs::write(&inf, r#"{"kp": 1e999, "kd": 0.7, "ki": 0.1}"#).unwrap();
    refused(
        &["track", "--gains", p(&inf), "--out", p(&csv)],
        &csv,
        "inf.json",
    );
    let no_best = dir.path().join("devices.json");
    std::fs::write(&no_best, r#"{"command": "devices", "adapters": []}"#).unwrap();
    refused(
        &[
            "margins",
            "--gains",
            p(&no_best),
            "--plot",
            p(&dir.path().join("m.svg")),
        ],
        &dir.path().join("m.svg"),
        "holds no best gains",
    );
    let out = dir.path().join("export");
    refused(
        &["export", "--format", "vhdl", "--out", p(&out)],
        &out,
        "unknown export format",
    );
    let file = dir.path().join("a_file");
    std::fs::write(&file, "keep").unwrap();
    let (code, _, err) = run_cli(&["export", "--out", p(&file)]);
    assert_eq!(code, 2, "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "{err}");
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep");
}
