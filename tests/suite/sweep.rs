//! Cohort sweeps: case numbering, shards from flags and from the schedulers' variables, resume,
//! failing cases, the merge's bytes, and bad specs, through the real binary.

use std::path::{Path, PathBuf};
use std::process::Command;

use ibl_gpu::sweep::cases::indices;
use ibl_gpu::sweep::{Shard, Spec};

/// Scheduler variables a test must not inherit from the machine it runs on.
const SCHEDULER_VARS: [&str; 6] = [
    "SLURM_ARRAY_TASK_ID",
    "SLURM_ARRAY_TASK_MIN",
    "SLURM_ARRAY_TASK_STEP",
    "SLURM_ARRAY_TASK_COUNT",
    "JOB_COMPLETION_INDEX",
    "IBL_GPU_SHARDS",
];

fn sweep(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"));
    c.arg("sweep").args(args);
    for v in SCHEDULER_VARS {
        c.env_remove(v);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A folder with a spec of 3 x 2 = 6 tune cases over two plant files; `extra` is appended to the
/// spec (more plant files or axes).
fn cohort(extra_plants: &[(&str, &str)]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let knees = dir.path().join("knees");
    std::fs::create_dir(&knees).unwrap();
    let plant = |k: f64| format!("type = \"P2D\"\nKp = {k}\nTp1 = 6.0\nTp2 = 1.3\nTd = 0.15\n");
    std::fs::write(knees.join("a.toml"), plant(21.635)).unwrap();
    std::fs::write(knees.join("b.toml"), plant(18.0)).unwrap();
    for (name, text) in extra_plants {
        std::fs::write(knees.join(name), text).unwrap();
    }
    let spec = dir.path().join("spec.toml");
    std::fs::write(
        &spec,
        "command = \"tune\"\n[base.ga]\npop = 16\ngenerations = 4\n\
         [[axis]]\nkey = \"controller.u_max\"\nvalues = [5.0, 10.0, 20.0]\n\
         [[axis]]\nkey = \"plant\"\nfiles = \"knees/*.toml\"\n",
    )
    .unwrap();
    (dir, spec)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn merged(dirs: &[&Path], out: &Path) -> Vec<u8> {
    let mut args = vec!["merge"];
    args.extend(dirs.iter().map(|d| s(d)));
    args.extend(["--out", s(out)]);
    let (code, _, err) = sweep(&args, &[]);
    assert_eq!(code, 0, "{err}");
    std::fs::read(out).unwrap()
}

#[test]
fn cases_are_numbered_with_the_last_axis_fastest() {
    // Nested loops in the spec's order: case = (i1 n2 + i2) n3 + i3.
    let lengths = [3, 2, 4];
    for n in 0..24 {
        let i = indices(&lengths, n);
        assert_eq!((i[0] * 2 + i[1]) * 4 + i[2], n);
    }
    let (_dir, spec) = cohort(&[]);
    let spec = Spec::load(&spec).unwrap();
    let cases = spec.cases().unwrap();
    assert_eq!(cases.len(), 6);
    assert_eq!(
        cases[3].label(),
        "controller.u_max=10.0 plant=knees/b.toml",
        "case 3 is u_max's second value with the second plant"
    );
    let (code, out, _) = sweep(&["--list", s(&_dir.path().join("spec.toml"))], &[]);
    assert_eq!(code, 0);
    assert_eq!(out.lines().count(), 6);
    assert!(out.lines().nth(5).unwrap().starts_with("5\t"));
}

#[test]
fn shard_index_from_slurm_and_kubernetes_variables() {
    let env = |pairs: &'static [(&'static str, &'static str)]| {
        move |k: &str| {
            pairs
                .iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    };
    // --array=1-3: ids 1, 2, 3, MIN 1, COUNT 3.
    let s = Shard::from_env(
        env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ]),
        None,
    )
    .unwrap();
    assert_eq!(s, Shard { index: 2, count: 3 });
    // --array=0-4:2: ids 0, 2, 4, STEP 2, COUNT 3.
    let s = Shard::from_env(
        env(&[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_MIN", "0"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ]),
        None,
    )
    .unwrap();
    assert_eq!(s, Shard { index: 2, count: 3 });
    let off_step = Shard::from_env(
        env(&[
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ]),
        None,
    );
    assert!(off_step.is_err());
    let k8s = Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "1")]), Some(4)).unwrap();
    assert_eq!(k8s, Shard { index: 1, count: 4 });
    assert!(Shard::from_env(env(&[("JOB_COMPLETION_INDEX", "1")]), None).is_err());
    assert!(Shard::from_env(env(&[]), None).is_err());
    assert!(Shard::parse("3/3").is_err());
    assert_eq!(Shard::parse("2/3").unwrap(), Shard { index: 2, count: 3 });
}

#[test]
fn whole_sharded_slurm_and_kubernetes_runs_merge_to_the_same_bytes() {
    let (dir, spec) = cohort(&[]);
    let d = dir.path();
    let whole = d.join("whole");
    let (code, _, err) = sweep(&[s(&spec), "--out", s(&whole)], &[]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(err.lines().count(), 6, "a line per case: {err}");
    let reference = merged(&[&whole], &d.join("whole.jsonl"));
    assert_eq!(reference.iter().filter(|&&b| b == b'\n').count(), 6);
    let reference_csv = merged(&[&whole], &d.join("whole.csv"));

    // Three shards into three folders.
    let parts: Vec<PathBuf> = (0..3).map(|i| d.join(format!("part{i}"))).collect();
    for (i, p) in parts.iter().enumerate() {
        let shard = format!("{i}/3");
        let (code, _, err) = sweep(&[s(&spec), "--out", s(p), "--shard", &shard], &[]);
        assert_eq!(code, 0, "{err}");
        assert_eq!(
            err.lines().count(),
            2,
            "shard {i} runs cases {i} and {}",
            i + 3
        );
    }
    let refs: Vec<&Path> = parts.iter().map(PathBuf::as_path).collect();
    assert_eq!(merged(&refs, &d.join("parts.jsonl")), reference);
    assert_eq!(merged(&refs, &d.join("parts.csv")), reference_csv);

    // A Slurm array --array=1-3 into one shared folder, and --array=0-4:2 into another.
    let shared = d.join("slurm");
    for id in ["1", "2", "3"] {
        let env = [
            ("SLURM_ARRAY_TASK_ID", id),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        let (code, _, err) = sweep(&[s(&spec), "--out", s(&shared), "--shard", "auto"], &env);
        assert_eq!(code, 0, "{err}");
    }
    assert_eq!(merged(&[&shared], &d.join("slurm.jsonl")), reference);
    let stepped = d.join("slurm-step");
    for id in ["0", "2", "4"] {
        let env = [
            ("SLURM_ARRAY_TASK_ID", id),
            ("SLURM_ARRAY_TASK_STEP", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        let (code, _, err) = sweep(&[s(&spec), "--out", s(&stepped), "--shard", "auto"], &env);
        assert_eq!(code, 0, "{err}");
    }
    assert_eq!(merged(&[&stepped], &d.join("step.jsonl")), reference);

    // A Kubernetes Indexed Job with 3 completions.
    let k8s = d.join("k8s");
    for i in ["0", "1", "2"] {
        let env = [("JOB_COMPLETION_INDEX", i), ("IBL_GPU_SHARDS", "3")];
        let (code, _, err) = sweep(&[s(&spec), "--out", s(&k8s), "--shard", "auto"], &env);
        assert_eq!(code, 0, "{err}");
    }
    assert_eq!(merged(&[&k8s], &d.join("k8s.jsonl")), reference);
}

#[test]
fn a_resumed_shard_redoes_only_the_missing_case() {
    let (dir, spec) = cohort(&[]);
    let out = dir.path().join("out");
    let (code, _, err) = sweep(&[s(&spec), "--out", s(&out)], &[]);
    assert_eq!(code, 0, "{err}");
    let reference = merged(&[&out], &dir.path().join("a.jsonl"));
    let mtime = |n: usize| {
        std::fs::metadata(out.join(format!("case-{n:06}.json")))
            .unwrap()
            .modified()
            .unwrap()
    };
    let before: Vec<_> = (0..6).map(mtime).collect();
    std::thread::sleep(std::time::Duration::from_millis(20));
    std::fs::remove_file(out.join("case-000004.json")).unwrap();
    let (code, _, err) = sweep(&[s(&spec), "--out", s(&out)], &[]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(err.matches("done already").count(), 5, "{err}");
    for n in [0, 1, 2, 3, 5] {
        assert_eq!(mtime(n), before[n], "case {n} was not rewritten");
    }
    assert!(mtime(4) > before[4]);
    assert_eq!(merged(&[&out], &dir.path().join("b.jsonl")), reference);
    // No lock or configuration file is left behind.
    let hidden: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(hidden.is_empty(), "{hidden:?}");
}

#[test]
fn a_failing_case_is_recorded_and_the_others_run() {
    let (dir, spec) = cohort(&[("c.toml", "type = \"P2D\"\nKp = \"not a number\"\n")]);
    let out = dir.path().join("out");
    let (code, _, err) = sweep(&[s(&spec), "--out", s(&out)], &[]);
    assert_ne!(code, 0);
    assert_eq!(
        err.matches(": error: ").count(),
        3,
        "one bad plant on three u_max: {err}"
    );
    assert_eq!(err.lines().filter(|l| l.contains(": J ")).count(), 6);
    assert_eq!(
        err.lines().last().unwrap(),
        "ibl-gpu: 3 of 9 case(s) of this shard failed; their records hold the errors"
    );
    let jsonl = dir.path().join("m.jsonl");
    let (code, _, merr) = sweep(&["merge", s(&out), "--out", s(&jsonl)], &[]);
    assert_ne!(code, 0, "an incomplete merge is not a success");
    assert!(merr.contains("failed: 2, 5, 8"), "{merr}");
    let text = std::fs::read_to_string(&jsonl).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 9);
    let bad = &lines[2];
    assert_eq!(bad["status"], "error");
    let msg = bad["error"].as_str().unwrap();
    assert!(msg.starts_with("knees/c.toml"), "{msg}");
    assert!(
        !msg.contains(dir.path().to_str().unwrap()),
        "no machine path: {msg}"
    );
}

#[test]
fn bad_specs_are_refused_before_anything_is_written() {
    let (dir, spec) = cohort(&[]);
    let d = dir.path();
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let axis = "[[axis]]\nkey = \"controller.u_max\"\nvalues = [5.0]\n";
    let cases: Vec<(PathBuf, Vec<&str>, &str)> = vec![
        (
            write("cmd.toml", &format!("command = \"fly\"\n{axis}")),
            vec![],
            "fly",
        ),
        (
            write(
                "key.toml",
                "command = \"tune\"\n[[axis]]\nkey = \"controller.u_maks\"\nvalues = [5.0]\n",
            ),
            vec![],
            "u_maks",
        ),
        (
            write(
                "section.toml",
                "command = \"tune\"\n[[axis]]\nkey = \"gains.kp\"\nvalues = [5.0]\n",
            ),
            vec![],
            "gains.kp",
        ),
        (
            write(
                "empty.toml",
                "command = \"tune\"\n[[axis]]\nkey = \"controller.u_max\"\nvalues = []\n",
            ),
            vec![],
            "empty",
        ),
        (
            write(
                "glob.toml",
                "command = \"tune\"\n[[axis]]\nkey = \"plant\"\nfiles = \"none/*.toml\"\n",
            ),
            vec![],
            "matches no file",
        ),
        (
            write(
                "flag.toml",
                "command = \"tune\"\n[base.args]\nturbo = true\n",
            ),
            vec![],
            "turbo",
        ),
        (
            write(
                "value.toml",
                "command = \"tune\"\n[[axis]]\nkey = \"ga.pop\"\nvalues = [0]\n",
            ),
            vec![],
            "case 0",
        ),
        (spec.clone(), vec!["--shard", "3/3"], "3/3"),
        (spec.clone(), vec!["--shard", "auto"], "SLURM_ARRAY_TASK_ID"),
    ];
    for (i, (path, extra, needle)) in cases.iter().enumerate() {
        let out = d.join(format!("out{i}"));
        let mut args = vec![s(path), "--out", s(&out)];
        args.extend(extra.iter().copied());
        let (code, _, err) = sweep(&args, &[]);
        assert_eq!(code, 2, "case {i}: {err}");
        assert_eq!(err.lines().count(), 1, "case {i}: one line: {err}");
        assert!(err.contains(needle), "case {i}: '{needle}' in {err}");
        assert!(!out.exists(), "case {i}: nothing written");
    }
}
