//! Bad input and faults through the real binary: every refusal is exit code 2 and one line on
//! stderr, no panic, nothing written where the outputs go; a run killed at any step of its write
//! phase leaves the previous or the new set of outputs, never a mix; a second writer of the same
//! folder is refused; planted symlinks are never written through. Property tests hold the CSV,
//! TOML settings and plant readers to "never panic, errors are one line".

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use proptest::prelude::*;

use ibl_gpu::io::config::{Settings, load_plant};
use ibl_gpu::io::output::MARKER;
use ibl_gpu::io::table::{self, Format};

/// The binary with a fixed memory budget (so the size refusals do not depend on the machine)
/// and no GPU probing noise; `(exit code or None when killed, stdout, stderr)`.
fn run_env(args: &[String], env: &[(&str, &str)]) -> (Option<i32>, String, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"));
    c.args(args)
        .env("IBL_GPU_MEMORY_LIMIT", "4GiB")
        .env("NODEVICE_SELECT", "1");
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// Every file below `dir` (recursively), hidden ones included.
fn files_below(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if std::fs::symlink_metadata(&p).is_ok_and(|m| m.is_dir()) {
            out.extend(files_below(&p));
        }
        out.push(p);
    }
    out
}

fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Input files the cases name as `IN/...`.
fn inputs(dir: &Path) {
    let w = |name: &str, bytes: &[u8]| std::fs::write(dir.join(name), bytes).unwrap();
    w("afile", b"x");
    std::fs::create_dir(dir.join("foreign")).unwrap();
    w("foreign/notes.txt", b"keep");
    // A gain beyond f32: every f32 cost would be infinite.
    w(
        "k1e308.toml",
        b"[plant]\ntype = \"tf\"\nnum = [1e308]\nden = [7.733, 7.23, 1]\ndelay = 0.15\n",
    );
    w("garbage.json", b"{not json");
    w(
        "negative_delay.json",
        br#"{"type": "tf", "num": [1], "den": [1, 1], "delay": -1}"#,
    );
    let nested = format!("a = {}{}\n", "[".repeat(100_000), "]".repeat(100_000));
    w("nested.toml", nested.as_bytes());
    w("nul.toml", b"[simulation]\nts = 0.1\x00\n");
    w("unknown_key.toml", b"[simulation]\nspeed = 3\n");
    w("badtype.toml", b"[simulation]\nts = \"fast\"\n");
    w("weights_bad.toml", b"[objective.weights]\nw2 = \"x\"\n");
    w("letters.csv", b"t,x\na,b\nc,d\n");
    w("empty.csv", b"");
    let mut good = String::from("t,u,y\n");
    let mut constant = good.clone();
    let mut nan = good.clone();
    for k in 0..300 {
        let t = k as f64 * 0.01;
        let u = if k >= 20 { 1.0 } else { 0.0 };
        let y = if k < 20 {
            0.0
        } else {
            2.0 * (1.0 - (-(t - 0.2) / 0.3f64).exp())
        };
        good.push_str(&format!(
            "{t:.2},{u},{:.6}\n",
            y + 1e-3 * (1.7 * k as f64).sin()
        ));
        constant.push_str(&format!("{t:.2},{u},3.0\n"));
        let yn = if k == 50 {
            "nan".into()
        } else {
            format!("{y}")
        };
        nan.push_str(&format!("{t:.2},{u},{yn}\n"));
    }
    w("good.csv", good.as_bytes());
    w("constant.csv", constant.as_bytes());
    w("nan.csv", nan.as_bytes());
    let mut x = 0x9e37_79b9_7f4a_7c15u64;
    let noise: Vec<u8> = (0..4000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 56) as u8
        })
        .collect();
    w("binary.csv", &noise);
}

/// Runs each case (`IN/` and `OUT/` stand for the input and output folders) and checks the
/// contract; `needle` must appear in the message (case-insensitive).
fn check_cases(cases: &[(&str, &str)]) {
    let tmp = tempfile::tempdir().unwrap();
    let (inp, out) = (tmp.path().join("in"), tmp.path().join("out"));
    std::fs::create_dir_all(&inp).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    inputs(&inp);
    let before: Vec<(PathBuf, Vec<u8>)> = files_below(&inp)
        .into_iter()
        .filter(|p| p.is_file())
        .map(|p| {
            let b = std::fs::read(&p).unwrap();
            (p, b)
        })
        .collect();
    let (i, o) = (format!("{}/", inp.display()), format!("{}", out.display()));
    for (line, needle) in cases {
        let args: Vec<String> = line
            .split_whitespace()
            .map(|a| a.replace("IN/", &i).replace("OUT", &o))
            .collect();
        let (code, stdout, err) = run_env(&args, &[]);
        assert_eq!(code, Some(2), "{line}: {err}");
        assert!(!err.contains("panicked"), "{line}: {err}");
        assert_eq!(err.lines().count(), 1, "{line}: not one line: {err}");
        assert!(err.starts_with("ibl-gpu: "), "{line}: {err}");
        assert!(err.len() < 400, "{line}: a long message: {err}");
        assert!(
            err.to_lowercase().contains(&needle.to_lowercase()),
            "{line}: '{needle}' not in {err}"
        );
        assert!(stdout.is_empty(), "{line}: {stdout}");
        assert!(
            !err.contains(".ibl-tmp-"),
            "{line}: an internal name: {err}"
        );
        let left = files_below(&out);
        assert!(left.is_empty(), "{line}: left {left:?}");
    }
    // No case changed an input, the foreign folder and the file named as --out included.
    for (p, b) in &before {
        assert_eq!(&std::fs::read(p).unwrap(), b, "{} changed", p.display());
    }
    assert_eq!(names(&inp.join("foreign")), vec!["notes.txt".to_string()]);
}

#[test]
fn bad_numbers_enums_and_files_of_simulate_are_one_line() {
    check_cases(&[
        ("simulate --kp nan", "kp"),
        ("simulate --kp -1", "kp"),
        ("simulate --kd inf", "kd"),
        ("simulate --ts 0", "ts"),
        ("simulate --ts -0.1", "ts"),
        ("simulate --horizon 0", "horizon"),
        ("simulate --horizon 99999999999", "horizon"),
        ("simulate --delay-mode sideways", "sideways"),
        ("simulate --loop backwards", "backwards"),
        ("simulate --u-min 5 --u-max 1", "u-min"),
        ("simulate --step nan", "step"),
        ("simulate --w1 -1", "w1"),
        ("simulate --filter-tf -1", "filter"),
        ("simulate --anti-windup maybe", "maybe"),
        ("simulate --derivative sideways", "sideways"),
        ("simulate --back-calc-gain -2", "back-calculation"),
        (
            "simulate --damper-max -1 --actuator mr-damper",
            "damper-max",
        ),
        ("simulate --drive IN/missing.csv", "missing.csv"),
        ("simulate --drive IN/letters.csv", "not a number"),
        ("simulate --plant IN/missing.json", "missing.json"),
        ("simulate --plant IN/garbage.json", "garbage.json"),
        ("simulate --plant IN/negative_delay.json", "delay"),
        ("simulate --config IN/missing.toml", "missing.toml"),
        // A parser echoing a 200 kB line is cut; a NUL byte is escaped.
        ("simulate --config IN/nested.toml", "nested.toml"),
        ("simulate --config IN/nul.toml", "\\u{0}"),
        ("simulate --config IN/unknown_key.toml", "unknown field"),
        ("simulate --config IN/badtype.toml", "expected f64"),
        ("simulate --config IN/weights_bad.toml", "w2"),
        // Outputs as a set: a bad plot path leaves no CSV.
        ("simulate --out OUT/o.csv --plot OUT/p.bmp", ".svg or .png"),
        (
            "simulate --out OUT/o.csv --plot OUT/missing/p.svg",
            "does not exist",
        ),
        ("simulate --out OUT/missing/o.csv", "does not exist"),
        ("simulate --out OUT", "is a folder"),
        ("simulate --plot OUT/p", ".svg or .png"),
        ("simulate --ti 0 --kp 1", "ti"),
        ("simulate --td -1 --kp 1", "td"),
        ("simulate --kd 1 --td 1 --kp 1", "cannot be used with"),
        ("simulate --bogus", "--bogus"),
        ("simulate --kp", "a value is required"),
        ("margins --plot OUT/m.jpeg", ".svg or .png"),
        ("margins --kp nan", "kp"),
        ("margins --domain weird", "weird"),
        ("devices --bogus", "--bogus"),
        ("frobnicate", "frobnicate"),
    ]);
}

#[test]
fn bad_sizes_and_ga_settings_of_the_tuning_commands_are_one_line() {
    check_cases(&[
        ("tune --pop 1", "at least 2"),
        ("tune --pop 0", "at least 2"),
        // Refused before anything is allocated or any device is opened or announced.
        ("tune --pop 4294967295", "4294967295 individuals need"),
        ("tune --pop 500000000", "more than the 4.0 GiB available"),
        ("tune --pop 500000000 --device gpu", "500000000 individuals"),
        ("tune --pop 99999999999999999999", "--pop"),
        ("tune --pop -5", "unexpected argument"),
        ("tune --generations 0", "generations"),
        ("tune --pc 2", "pc"),
        // Negative numbers reach the domain check (not "unexpected argument '-0'").
        ("tune --pm -0.1", "invalid pm"),
        ("tune --alpha -1", "invalid alpha"),
        ("tune --sigma -0.5", "invalid sigma"),
        ("tune --pm 1.5", "pm"),
        ("tune --ga nope", "nope"),
        ("tune --tournament 0", "tournament"),
        ("tune --elite 100000 --pop 64", "elite"),
        ("tune --sigma 0", "sigma"),
        ("tune --time 5parsecs", "5parsecs"),
        ("tune --kp-range 3,1", "inverted"),
        ("tune --rescore 0", "rescore"),
        ("tune --preset nope", "nope"),
        ("tune --image bmp", "bmp"),
        ("tune --objective nope", "nope"),
        ("tune --device tpu", "tpu"),
        ("tune --stall x", "--stall"),
        ("tune --out IN/afile", "not a folder"),
        ("tune --out IN/foreign", "did not write"),
        ("tune --config IN/k1e308.toml --device cpu", "f32 range"),
        ("tune --config IN/k1e308.toml --device gpu", "f32 range"),
        // Planned (its parents created, the folder locked), then refused: nothing stays.
        (
            "tune --config IN/k1e308.toml --out OUT/deep/er/run",
            "f32 range",
        ),
        ("tune --plant IN/garbage.json --out OUT/run", "garbage.json"),
        ("tune --horizon 0 --out OUT/a/b/run", "horizon"),
        ("tune --pop 500000000 --out OUT/new/run", "available"),
        ("robust --plants 0", "plants"),
        ("robust --plants 4000000000", "4000000000 plants need"),
        ("robust --pop 400000000 --plants 64", "available"),
        ("robust --uncertainty K=abc", "abc"),
        ("robust --stat nope", "nope"),
        ("robust --cvar-alpha 1.5", "cvar-alpha"),
        ("robust --out OUT/r.json --plot OUT/r.gif", ".svg or .png"),
        ("robust --out OUT/missing/r.json", "does not exist"),
        ("robust --models IN/missing.json", "missing.json"),
        ("damper --actuator mr-damper", "--actuator"),
        ("damper --drive none", "--drive none"),
        ("damper --out IN/afile", "not a folder"),
        ("damper --pop 1", "at least 2"),
        ("landscape --grid 0", "grid"),
        ("landscape --grid 3000000", "grid points need"),
        ("landscape --grid 30000 --grid-csv --out OUT/l", "available"),
        ("landscape --grid-csv", "--out"),
        ("landscape --out IN/afile", "not a folder"),
        ("reproduce --pop 1", "at least 2"),
        ("bench --repeat 0", "repeat"),
        ("bench --plants 0", "plants"),
    ]);
}

#[test]
fn bad_records_and_tracking_inputs_are_one_line() {
    check_cases(&[
        ("track --horizon 10", "--horizon"),
        ("track --step 2", "--step"),
        ("track --objective iae", "--objective"),
        ("track --out OUT/t.csv --plot OUT/t.bmp", ".svg or .png"),
        (
            "track --out OUT/t.csv --plot OUT/nope/t.svg",
            "does not exist",
        ),
        ("track --out OUT", "is a folder"),
        ("track --strides 0", "strides"),
        ("track --reference IN/missing.csv", "missing.csv"),
        ("track --reference IN/letters.csv", "not a number"),
        ("identify IN/missing.csv", "missing.csv"),
        ("identify IN/empty.csv", "empty"),
        ("identify IN/constant.csv", "constant"),
        ("identify IN/nan.csv", "not a finite number"),
        ("identify IN/binary.csv", "not a text table"),
        ("identify IN/good.csv --models P9D", "P9D"),
        ("identify IN/good.csv --candidates 0", "candidates"),
        ("identify IN/good.csv --split 2", "split"),
        ("identify IN/good.csv --plot OUT/f.pdf", ".svg or .png"),
        (
            "identify IN/good.csv --out OUT/missing/m.json",
            "does not exist",
        ),
        ("identify IN/good.csv --out IN/afile", "is a file"),
        ("identify IN/good.csv --time-col nope", "nope"),
        (
            "identify IN/good.csv --out OUT/m --plot OUT/m.gif",
            ".svg or .png",
        ),
        ("identify IN/good.csv --out IN/foreign", "did not write"),
    ]);
}

/// `(history.csv, population.csv, seed in report.json)` of a published tune set.
fn tune_set(dir: &Path) -> (Vec<u8>, Vec<u8>, u64) {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    (
        std::fs::read(dir.join("history.csv")).unwrap(),
        std::fs::read(dir.join("population.csv")).unwrap(),
        v["seed"].as_u64().unwrap(),
    )
}

fn tune_args(seed: u64, out: &Path) -> Vec<String> {
    tune_args_for(seed, 3, out)
}

fn tune_args_for(seed: u64, generations: u64, out: &Path) -> Vec<String> {
    let mut a = strings(&[
        "tune", "--device", "cpu", "--pop", "16", "--quiet", "--seed",
    ]);
    a.push(seed.to_string());
    a.push("--generations".into());
    a.push(generations.to_string());
    a.push("--out".into());
    a.push(out.display().to_string());
    a
}

const TUNE_FILES: [&str; 8] = [
    "convergence.svg",
    "gains.toml",
    "history.csv",
    "population.csv",
    "report.json",
    "rescored.csv",
    "step.csv",
    "step.svg",
];

fn tune_names() -> Vec<String> {
    let mut v: Vec<String> = TUNE_FILES.iter().map(|s| s.to_string()).collect();
    v.push(MARKER.to_string());
    v.sort();
    v
}

#[test]
fn a_kill_at_any_write_step_leaves_the_old_or_the_new_set() {
    let tmp = tempfile::tempdir().unwrap();
    let (ref_old, ref_new) = (tmp.path().join("old"), tmp.path().join("new"));
    for (seed, dir) in [(1, &ref_old), (2, &ref_new)] {
        let (code, _, err) = run_env(&tune_args(seed, dir), &[]);
        assert_eq!(code, Some(0), "{err}");
    }
    let (old, new) = (tune_set(&ref_old), tune_set(&ref_new));
    assert_ne!(old.1, new.1, "the two seeds must give different sets");
    let area = tmp.path().join("area");
    std::fs::create_dir(&area).unwrap();
    let run = area.join("run");
    let (mut saw_old, mut saw_new, mut step) = (false, false, 1);
    loop {
        // The previous set, published by a clean run, which also clears what a kill left.
        let (code, _, err) = run_env(&tune_args(1, &run), &[]);
        assert_eq!(code, Some(0), "{err}");
        assert_eq!(names(&area), vec!["run".to_string()], "after step {step}");
        let at = step.to_string();
        let (code, _, err) = run_env(
            &tune_args(2, &run),
            &[("IBL_GPU_FAULT_WRITE_STEP", at.as_str())],
        );
        if code == Some(0) {
            // Past the last step: the run completed.
            assert_eq!(tune_set(&run), new);
            break;
        }
        assert_eq!(code, None, "step {step}: not killed: {err}");
        assert_eq!(names(&run), tune_names(), "step {step}: an incomplete set");
        let got = tune_set(&run);
        if got == old {
            saw_old = true;
        } else if got == new {
            saw_new = true;
        } else {
            panic!("step {step}: a mixed set");
        }
        step += 1;
        assert!(step < 64, "the write phase never ends");
    }
    // Staging (1), marker and 7 files (8), exchange, removal of the old set, done.
    assert!(step >= 11, "only {step} write steps");
    assert!(saw_old && saw_new, "old {saw_old}, new {saw_new}");
    let (code, _, err) = run_env(&tune_args(1, &run), &[]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(names(&area), vec!["run".to_string()]);
}

#[test]
fn timed_kills_leave_a_complete_set_and_the_next_run_cleans_up() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let reference = tempfile::tempdir().unwrap();
    let (code, _, err) = run_env(&tune_args(2, &reference.path().join("new")), &[]);
    assert_eq!(code, Some(0), "{err}");
    let new = tune_set(&reference.path().join("new"));
    let (code, _, err) = run_env(&tune_args(1, &run), &[]);
    assert_eq!(code, Some(0), "{err}");
    let old = tune_set(&run);
    for delay_ms in [0u64, 3, 8, 15, 30] {
        let mut child = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
            .args(tune_args(2, &run))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(delay_ms));
        let _ = child.kill();
        child.wait().unwrap();
        let got = tune_set(&run);
        assert_eq!(names(&run), tune_names(), "after {delay_ms} ms");
        assert!(got == old || got == new, "after {delay_ms} ms: a mixed set");
        let (code, _, err) = run_env(&tune_args(1, &run), &[]);
        assert_eq!(code, Some(0), "{err}");
        assert_eq!(names(tmp.path()), vec!["run".to_string()]);
    }
}

#[test]
fn a_second_writer_of_the_same_out_folder_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let lock = tmp.path().join(".run.ibl-gpu.lock");
    let mut long = tune_args_for(1, 100_000_000, &run);
    long.extend(strings(&["--time", "20s"]));
    let mut first = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
        .args(&long)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !lock.exists() {
        assert!(t0.elapsed() < Duration::from_secs(10), "no lock taken");
        std::thread::sleep(Duration::from_millis(5));
    }
    let (code, stdout, err) = run_env(&tune_args(2, &run), &[]);
    // SIGTERM: the signal handler removes the lock and any temporary.
    // SAFETY: signals the child this test started.
    unsafe {
        libc::kill(first.id() as libc::pid_t, libc::SIGTERM);
    }
    let status = first.wait().unwrap();
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("another ibl-gpu run is writing"), "{err}");
    assert!(stdout.is_empty());
    assert!(!status.success());
    assert!(names(tmp.path()).is_empty(), "{:?}", names(tmp.path()));
}

#[test]
fn planted_symlinks_are_never_written_through() {
    use std::os::unix::fs::symlink;
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let victim = d.join("victim.txt");
    std::fs::write(&victim, "secret").unwrap();
    let victim_dir = d.join("victim_dir");
    std::fs::create_dir(&victim_dir).unwrap();
    std::fs::write(victim_dir.join("f"), "keep").unwrap();
    let s = |p: &Path| p.display().to_string();

    // At the target name: the link is replaced by the new file, the victim untouched.
    let o = d.join("o.csv");
    symlink(&victim, &o).unwrap();
    // At names a dead writer's temporaries would have: removed as links, never followed.
    symlink(&victim, d.join(".o.csv.ibl-tmp-4000000000-00")).unwrap();
    symlink(&victim_dir, d.join(".run.ibl-tmp-4000000000-00")).unwrap();
    let (code, _, err) = run_env(&strings(&["simulate", "--out", &s(&o)]), &[]);
    assert_eq!(code, Some(0), "{err}");
    assert!(std::fs::symlink_metadata(&o).unwrap().is_file());
    assert!(
        std::fs::read_to_string(&o)
            .unwrap()
            .starts_with("t,r,y,u,e")
    );
    let (code, _, err) = run_env(&tune_args(1, &d.join("run")), &[]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "secret");
    assert_eq!(names(&victim_dir), vec!["f".to_string()]);
    assert!(!d.join(".o.csv.ibl-tmp-4000000000-00").exists());
    assert!(std::fs::symlink_metadata(d.join(".run.ibl-tmp-4000000000-00")).is_err());

    // At the lock's name: refused (O_NOFOLLOW), the victim untouched.
    symlink(&victim, d.join(".run2.ibl-gpu.lock")).unwrap();
    let (code, _, err) = run_env(&tune_args(1, &d.join("run2")), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("cannot lock"), "{err}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "secret");

    // An output folder that is a link to another folder: refused, never replaced.
    symlink(&victim_dir, d.join("run3")).unwrap();
    let (code, _, err) = run_env(&tune_args(1, &d.join("run3")), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("not a folder"), "{err}");
    assert_eq!(names(&victim_dir), vec!["f".to_string()]);
}

#[test]
fn a_plant_with_no_finite_cost_is_refused_after_the_run() {
    // 1/(s - 50) behind the 0.15 s delay: a pole times the delay of 7.5, beyond what any PID
    // stabilises (a proportional loop needs a L < 1), so every closed loop diverges and the f64
    // costs overflow.
    let tmp = tempfile::tempdir().unwrap();
    let plant = tmp.path().join("p.json");
    std::fs::write(
        &plant,
        r#"{"type": "tf", "num": [1], "den": [1, -50], "delay": 0.15}"#,
    )
    .unwrap();
    let out = tmp.path().join("run");
    let mut a = tune_args(1, &out);
    a.extend(strings(&["--plant", &plant.display().to_string()]));
    a.extend(strings(&["--horizon", "2000"]));
    let (code, stdout, err) = run_env(&a, &[]);
    assert_eq!(code, Some(2), "{stdout}{err}");
    assert!(!stdout.contains("best gains"), "{stdout}");
    let last = err.lines().last().unwrap_or_default();
    assert!(last.contains("non-finite"), "{err}");
    assert!(!out.exists());
}

// ---- property tests of the readers --------------------------------------------------------------

/// Text built from the pieces a careless or hostile file holds.
fn messy_text() -> impl Strategy<Value = String> {
    let piece = prop_oneof![
        Just(",".to_string()),
        Just(";".to_string()),
        Just("\t".to_string()),
        Just(" ".to_string()),
        Just("\n".to_string()),
        Just("\r\n".to_string()),
        Just("\"".to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-".to_string()),
        Just("1e400".to_string()),
        Just("sep=;".to_string()),
        Just("t,u,y".to_string()),
        Just("\u{0}".to_string()),
        Just("\u{feff}".to_string()),
        Just("é".to_string()),
        (-1e6f64..1e6).prop_map(|v| v.to_string()),
        (0u32..1000).prop_map(|v| v.to_string()),
        "[a-z]{1,4}",
        "[0-9]{1,3},[0-9]{1,3}",
    ];
    prop::collection::vec(piece, 0..80).prop_map(|v| v.concat())
}

/// A settings file's worth of keys (real ones and others) with values of any type.
fn messy_toml() -> impl Strategy<Value = String> {
    let key = prop_oneof![
        Just("[simulation]"),
        Just("[plant]"),
        Just("[controller]"),
        Just("[objective]"),
        Just("[objective.weights]"),
        Just("[ga]"),
        Just("[drive]"),
        Just("[bounds]"),
        Just("ts ="),
        Just("horizon ="),
        Just("delay_mode ="),
        Just("type ="),
        Just("num ="),
        Just("den ="),
        Just("delay ="),
        Just("u_min ="),
        Just("w1 ="),
        Just("w2 ="),
        Just("pop ="),
        Just("kind ="),
        Just("source ="),
        Just("kp ="),
    ];
    let value = prop_oneof![
        (-1e12f64..1e12).prop_map(|v| format!("{v:e}")),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("-inf".to_string()),
        Just("0".to_string()),
        Just("-1".to_string()),
        Just("18446744073709551615".to_string()),
        Just("\"tf\"".to_string()),
        Just("\"P2D\"".to_string()),
        Just("\"exact\"".to_string()),
        Just("[1, 2, 3]".to_string()),
        Just("[]".to_string()),
        Just("[1e308]".to_string()),
        Just("true".to_string()),
        Just("{ a = 1 }".to_string()),
        Just("\"\u{0}\"".to_string()),
        Just("[[[[".to_string()),
    ];
    prop::collection::vec((key, value), 0..24).prop_map(|kv| {
        kv.into_iter()
            .map(|(k, v)| {
                if k.starts_with('[') {
                    format!("{k}\n")
                } else {
                    format!("{k} {v}\n")
                }
            })
            .collect()
    })
}

/// A plant file: a type and any parameters, in JSON.
fn messy_plant() -> impl Strategy<Value = String> {
    let num = prop_oneof![
        (-1e6f64..1e6).prop_map(|v| format!("{v:e}")),
        Just("0".to_string()),
        Just("1e308".to_string()),
        Just("-1e-300".to_string()),
        Just("1e39".to_string()),
    ];
    let list = prop::collection::vec(num.clone(), 0..7).prop_map(|v| format!("[{}]", v.join(",")));
    let kind = prop_oneof![
        Just("tf"),
        Just("P1D"),
        Just("P2D"),
        Just("P2DU"),
        Just("P3D"),
        Just("P1DZ"),
        Just("P2DZ"),
        Just("nope"),
    ];
    let field = prop_oneof![
        Just("num"),
        Just("den"),
        Just("delay"),
        Just("Kp"),
        Just("Tp1"),
        Just("Tp2"),
        Just("Tp3"),
        Just("Tz"),
        Just("Tw"),
        Just("Zeta"),
        Just("Td"),
    ];
    (
        kind,
        prop::collection::vec((field, prop_oneof![num, list]), 0..8),
    )
        .prop_map(|(k, fs)| {
            let mut s = format!("{{\"type\": \"{k}\"");
            for (f, v) in fs {
                s.push_str(&format!(", \"{f}\": {v}"));
            }
            s.push('}');
            s
        })
}

fn one_line(msg: &str) -> bool {
    !msg.contains('\n') && !msg.contains('\r')
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(96))]

    #[test]
    fn the_table_reader_never_panics_and_errors_in_one_line(text in messy_text()) {
        for fmt in [Format::default(), Format { no_header: true, ..Format::default() }] {
            if let Err(e) = table::read_str(&text, "rec.csv", &fmt, &mut |l| Ok((0..l.width).collect())) {
                let m = e.to_string();
                prop_assert!(one_line(&m), "{m:?}");
                prop_assert!(m.starts_with("rec.csv"), "{m:?}");
            }
        }
    }

    #[test]
    fn the_settings_reader_never_panics_and_errors_in_one_line(text in messy_toml()) {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("problem.toml");
        std::fs::write(&path, &text).unwrap();
        match Settings::load(&path) {
            Err(e) => {
                let m = e.to_string();
                prop_assert!(one_line(&m), "{m:?}");
            }
            Ok(s) => {
                // What loads must also build (or refuse) its problem in one line.
                if let Err(e) = s.scenario() {
                    prop_assert!(one_line(&e.to_string()), "{e}");
                }
            }
        }
    }

    #[test]
    fn the_plant_reader_never_panics_and_errors_in_one_line(text in messy_plant()) {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("plant.json");
        std::fs::write(&path, &text).unwrap();
        match load_plant(&path) {
            Err(e) => prop_assert!(one_line(&e.to_string()), "{e}"),
            Ok(p) => {
                let s = Settings { plant: p, ..Settings::default() };
                match s.scenario() {
                    Err(e) => prop_assert!(one_line(&e.to_string()), "{e}"),
                    Ok(sc) => {
                        let _ = ibl_gpu::sim::sim64::cost(&sc, ibl_gpu::control::controller::Gains::PAPER);
                    }
                }
            }
        }
    }
}

#[test]
fn size_refusals_name_the_size_and_the_limit() {
    use ibl_gpu::limits;
    // 2^32 - 1 individuals of 96 bytes: 384 GiB (and 4 more bytes each per plant).
    let e = limits::check_within(
        "pop",
        "4294967295 individuals",
        u32::MAX as u64,
        limits::BYTES_PER_INDIVIDUAL,
        1 << 30,
    )
    .unwrap_err()
    .to_string();
    assert_eq!(
        e,
        "invalid pop: 4294967295 individuals need 384.0 GiB, more than the 1.0 GiB available"
    );
    // A product beyond u64 is refused, not wrapped.
    let e = limits::check_within("n", "grid", u64::MAX, 16, u64::MAX)
        .unwrap_err()
        .to_string();
    assert!(e.contains("more than 16 EiB"), "{e}");
    let e = limits::device_buffer("the reference samples", 3 << 30, 2 << 30, "max_buffer_size")
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "gpu: the reference samples need a 3.0 GiB buffer, more than the adapter's max_buffer_size of 2.0 GiB"
    );
    assert!(limits::device_buffer("x", 2 << 30, 2 << 30, "max_buffer_size").is_ok());
    assert!(limits::check_within("pop", "x", 1 << 20, 96, 96 << 20).is_ok());
}

#[test]
fn an_overwritten_output_keeps_its_mode_and_a_failed_set_keeps_the_old_file() {
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let o = tmp.path().join("o.csv");
    std::fs::write(&o, "old").unwrap();
    std::fs::set_permissions(&o, std::fs::Permissions::from_mode(0o600)).unwrap();
    let s = o.display().to_string();
    // A bad plot path beside it: refused before the run, the old file untouched.
    let bad = tmp.path().join("p.bmp").display().to_string();
    let (code, _, err) = run_env(&strings(&["simulate", "--out", &s, "--plot", &bad]), &[]);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(std::fs::read_to_string(&o).unwrap(), "old");
    let (code, _, err) = run_env(&strings(&["simulate", "--out", &s]), &[]);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        std::fs::read_to_string(&o)
            .unwrap()
            .starts_with("t,r,y,u,e")
    );
    let mode = std::fs::metadata(&o).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600);
    assert_eq!(names(tmp.path()), vec!["o.csv".to_string()]);
}

#[test]
fn identify_keeps_to_the_memory_budget() {
    let tmp = tempfile::tempdir().unwrap();
    inputs(tmp.path());
    let good = tmp.path().join("good.csv");
    let args = vec!["identify".to_string(), good.display().to_string()];
    // The file is a few kB; reading it is refused under a 1 kB budget and allowed under 4 GiB.
    let (code, _, err) = run_env(&args, &[("IBL_GPU_MEMORY_LIMIT", "1kB")]);
    assert_eq!(code, Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("1000 B available"), "{err}");
    let (code, _, err) = run_env(&args, &[]);
    assert_eq!(code, Some(0), "{err}");
}
