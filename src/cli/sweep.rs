//! `ibl-gpu sweep`: runs a spec's cases (each as its own `ibl-gpu` process, one record file a
//! case, resumable, sharded for a cluster scheduler) and `ibl-gpu sweep merge` joins the records.
//! docs/cluster.md describes the spec, the records and the schedulers' scripts.

use std::io::IsTerminal;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::Command as Process;
use std::time::Instant;

use anyhow::{Context as _, Result, bail};
use clap::{Args, CommandFactory, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{Map, Value};

use ibl_gpu::io::output::{write_bytes, write_string};
use ibl_gpu::sweep::cases::{Case, path_text};
use ibl_gpu::sweep::merge::{self, Merged};
use ibl_gpu::sweep::record::{self, Record, Status, axes_json, isa_name, scrub_paths};
use ibl_gpu::sweep::{Shard, Spec, SweepCommand, sweep_fingerprint};

#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    action: Option<SweepAction>,
    /// Sweep spec (TOML): command, [base] configuration, [[axis]] key and values or files
    #[arg(value_name = "SPEC", required = true)]
    spec: Option<PathBuf>,
    /// Output folder: one record file per case (shards may share it)
    #[arg(long, value_name = "DIR", required_unless_present = "list")]
    out: Option<PathBuf>,
    /// Run the cases congruent to I mod N (I/N, 0 <= I < N), or take I and N from a Slurm job
    /// array or a Kubernetes Indexed Job (auto) [default: every case]
    #[arg(long, value_name = "I/N|auto")]
    shard: Option<String>,
    /// The shard count for `--shard auto` under a Kubernetes Indexed Job (its completions)
    /// [default: IBL_GPU_SHARDS]
    #[arg(long, value_name = "N")]
    shards: Option<usize>,
    /// Print the cases, one a line (number and axis values), and run nothing
    #[arg(long)]
    list: bool,
    /// Evaluator of every case; the CPU kernel by default, so that a case gives the same result
    /// on every node with the same instruction set
    #[arg(long, value_enum, default_value_t = SweepDevice::Cpu)]
    device: SweepDevice,
    /// No line per case and no bar (errors are still printed)
    #[arg(short, long)]
    quiet: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SweepDevice {
    Cpu,
    Gpu,
    Auto,
}

impl SweepDevice {
    fn name(self) -> &'static str {
        match self {
            SweepDevice::Cpu => "cpu",
            SweepDevice::Gpu => "gpu",
            SweepDevice::Auto => "auto",
        }
    }
}

#[derive(Debug, Subcommand)]
enum SweepAction {
    /// Join the case records of one sweep into one file: a line per case, in case order, the
    /// same bytes however the cases were sharded
    Merge(MergeArgs),
}

#[derive(Debug, Args)]
struct MergeArgs {
    /// Folders holding case records (case-NNNNNN.json)
    #[arg(value_name = "DIR", required = true)]
    dirs: Vec<PathBuf>,
    /// Merged file: .jsonl (one JSON record a line) or .csv (the scalars of each result)
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

/// Flags the sweep sets itself, which a spec's `args` may not.
const RESERVED: [&str; 7] = ["config", "plant", "json", "device", "quiet", "out", "help"];

pub fn run(a: SweepArgs) -> Result<()> {
    match a.action {
        Some(SweepAction::Merge(m)) => run_merge(m),
        None => run_spec(a),
    }
}

fn run_merge(m: MergeArgs) -> Result<()> {
    let csv = merge::is_csv(&m.out)?;
    if m.out.is_dir() {
        bail!(
            "{}: is a folder; the merge writes one file",
            m.out.display()
        );
    }
    let merged = merge::collect(&m.dirs)?;
    let bytes = if csv {
        merge::csv(&merged)?
    } else {
        merge::jsonl(&merged)
    };
    write_bytes(&m.out, &bytes)?;
    eprintln!(
        "merged {} of {} cases into {}{}",
        merged.records.len(),
        merged.cases,
        m.out.display(),
        gaps(&merged)
    );
    if !merged.missing.is_empty() || !merged.failed.is_empty() {
        bail!(
            "the merge is incomplete: {} case(s) missing, {} failed",
            merged.missing.len(),
            merged.failed.len()
        );
    }
    Ok(())
}

/// "; missing: 3, 7; failed: 2", or nothing.
fn gaps(m: &Merged) -> String {
    let list = |v: &[usize]| {
        let shown: Vec<String> = v.iter().take(20).map(usize::to_string).collect();
        let more = if v.len() > 20 { ", ..." } else { "" };
        format!("{}{more}", shown.join(", "))
    };
    let mut s = String::new();
    if !m.missing.is_empty() {
        s.push_str(&format!("; missing: {}", list(&m.missing)));
    }
    if !m.failed.is_empty() {
        s.push_str(&format!("; failed: {}", list(&m.failed)));
    }
    s
}

fn run_spec(a: SweepArgs) -> Result<()> {
    let spec_path = a.spec.context("give a sweep spec (see --help)")?;
    let spec = Spec::load(&spec_path)?;
    check_flags(&spec)?;
    let cases = spec.cases()?;
    if a.list {
        for c in &cases {
            println!("{}\t{}", c.number, c.label());
        }
        return Ok(());
    }
    let shard = match a.shard.as_deref() {
        None => {
            if a.shards.is_some() {
                bail!("--shards is for --shard auto");
            }
            Shard::WHOLE
        }
        Some("auto") => Shard::from_env(|k| std::env::var(k).ok(), a.shards)?,
        Some(s) => {
            if a.shards.is_some() {
                bail!("--shards is for --shard auto; --shard I/N names the count itself");
            }
            Shard::parse(s)?
        }
    };
    let out = a.out.context("give the output folder with --out DIR")?;
    if out.exists() && !out.is_dir() {
        bail!("{}: is not a folder", out.display());
    }
    let root = std::fs::canonicalize(&spec.root)
        .with_context(|| format!("{}: cannot resolve", spec.root.display()))?;
    let command = spec.command.name();
    let fingerprints = cases
        .iter()
        .map(|c| c.fingerprint(command, &root))
        .collect::<ibl_gpu::Result<Vec<u64>>>()?;
    let sweep = format!("{:016x}", sweep_fingerprint(command, &fingerprints));
    std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
    let out_abs = std::fs::canonicalize(&out)?;
    let exe = std::env::current_exe().context("cannot find the ibl-gpu executable")?;

    let mine: Vec<usize> = (0..cases.len()).filter(|&n| shard.contains(n)).collect();
    let bar = (!a.quiet && std::io::stderr().is_terminal()).then(|| {
        let b =
            ProgressBar::with_draw_target(Some(mine.len() as u64), ProgressDrawTarget::stderr());
        if let Ok(style) =
            ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} cases {msg}")
        {
            b.set_style(style.progress_chars("=> "));
        }
        b
    });
    let say = |line: String| match &bar {
        Some(b) => b.println(line),
        None if !a.quiet => eprintln!("{line}"),
        None => {}
    };
    let ctx = Runner {
        spec: &spec,
        exe: &exe,
        root: &root,
        out: &out_abs,
        sweep: &sweep,
        total: cases.len(),
        device: a.device,
    };
    let (mut failed, mut busy) = (0usize, 0usize);
    for &n in &mine {
        let case = &cases[n];
        let head = format!("case {n}/{} [{}]", cases.len(), case.label());
        match ctx.run_case(case, fingerprints[n])? {
            Outcome::Done(r) => say(format!("{head}: {}", summary(&r))),
            Outcome::Skipped => say(format!("{head}: done already")),
            Outcome::Busy => {
                busy += 1;
                say(format!("{head}: skipped, another process is running it"));
            }
            Outcome::Failed(r) => {
                failed += 1;
                say(format!(
                    "{head}: error: {}",
                    r.error.as_deref().unwrap_or("failed")
                ));
            }
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if failed > 0 || busy > 0 {
        bail!(
            "{failed} of {} case(s) of this shard failed{}; their records hold the errors",
            mine.len(),
            if busy > 0 {
                format!(", {busy} held by another process")
            } else {
                String::new()
            }
        );
    }
    Ok(())
}

/// Refuses `args` flags the command does not have (or that the sweep sets), before anything runs.
fn check_flags(spec: &Spec) -> Result<()> {
    let app = super::Cli::command();
    let sub = app
        .find_subcommand(spec.command.name())
        .context("the sweep's command is not an ibl-gpu command")?;
    let mut names: Vec<String> = spec
        .base
        .get("args")
        .and_then(|v| v.as_table())
        .map(|t| t.keys().cloned().collect())
        .unwrap_or_default();
    names.extend(
        spec.axes
            .iter()
            .filter_map(|a| a.key.strip_prefix("args.").map(str::to_string)),
    );
    for n in names {
        if RESERVED.contains(&n.as_str()) {
            bail!("spec: flag '{n}' is set by the sweep itself");
        }
        if !sub
            .get_arguments()
            .any(|arg| arg.get_long() == Some(n.as_str()))
        {
            bail!(
                "spec: unknown flag '{n}' for {} (see ibl-gpu {} --help)",
                spec.command.name(),
                spec.command.name()
            );
        }
    }
    Ok(())
}

struct Runner<'a> {
    spec: &'a Spec,
    exe: &'a Path,
    root: &'a Path,
    out: &'a Path,
    sweep: &'a str,
    total: usize,
    device: SweepDevice,
}

enum Outcome {
    Done(Record),
    Skipped,
    Busy,
    Failed(Record),
}

impl Runner<'_> {
    fn run_case(&self, case: &Case, fingerprint: u64) -> Result<Outcome> {
        let n = case.number;
        let Some(_lock) = CaseLock::try_acquire(&self.out.join(format!(".case-{n:06}.lock")))?
        else {
            return Ok(Outcome::Busy);
        };
        let path = self.out.join(record::file_name(n));
        let fp = format!("{fingerprint:016x}");
        // A record present, complete (written whole by a rename) and of this very case is kept.
        if let Ok(Some(r)) = Record::read(&path)
            && r.status == Status::Ok
            && r.fingerprint == fp
            && r.sweep == self.sweep
        {
            return Ok(Outcome::Skipped);
        }
        let command = self.spec.command;
        let mut argv: Vec<String> = vec![command.name().to_string()];
        let config = self.out.join(format!(".case-{n:06}.config.toml"));
        if command.takes_config() {
            write_string(&config, &case.config_text())?;
            argv.push("--config".into());
            argv.push(config.to_string_lossy().into_owned());
        }
        argv.push("--json".into());
        if command != SweepCommand::Identify {
            argv.push("-q".into());
            argv.push("--device".into());
            argv.push(self.device.name().into());
        }
        argv.extend(case.flags()?);
        if let Some(file) = &case.file {
            if command == SweepCommand::Identify {
                argv.push(path_text(file));
            } else {
                argv.push("--plant".into());
                argv.push(path_text(file));
            }
        }
        let t0 = Instant::now();
        let output = Process::new(self.exe)
            .args(&argv)
            .current_dir(self.root)
            .output()
            .context("cannot start ibl-gpu for a case")?;
        let wall = t0.elapsed().as_secs_f64();
        let _ = std::fs::remove_file(&config);
        let scrub = |s: &str| {
            scrub_paths(
                s,
                &[
                    (self.out.to_path_buf(), "<out>"),
                    (self.root.to_path_buf(), "."),
                ],
            )
        };
        let shown_argv: Vec<String> = std::iter::once("ibl-gpu".to_string())
            .chain(argv.iter().map(|a| scrub(a)))
            .collect();
        let mut run = Map::new();
        run.insert("wall_s".into(), Value::from(wall));
        run.insert("command_line".into(), Value::from(shown_argv));
        let mut rec = Record {
            case: n,
            cases: self.total,
            sweep: self.sweep.to_string(),
            fingerprint: fp,
            command: command.name().to_string(),
            axes: axes_json(case),
            device: self.device.name().to_string(),
            isa: isa_name().to_string(),
            status: Status::Error,
            result: None,
            error: None,
            run: None,
        };
        let report: Option<Value> = output
            .status
            .success()
            .then(|| serde_json::from_slice(&output.stdout).ok())
            .flatten();
        let outcome = match report {
            Some(report) => {
                let (result, details) = record::split_report(report);
                if let Some(kind) = details
                    .get("device")
                    .and_then(|d| d.get("kind"))
                    .and_then(Value::as_str)
                {
                    rec.device = kind.to_string();
                }
                run.extend(details);
                rec.status = Status::Ok;
                rec.result = Some(result);
                rec.run = Some(Value::Object(run));
                write_bytes(&path, rec.to_file_text().as_bytes())?;
                Outcome::Done(rec)
            }
            None => {
                let stderr = String::from_utf8_lossy(&output.stderr);
                let line = stderr
                    .lines()
                    .rev()
                    .map(str::trim)
                    .find(|l| !l.is_empty())
                    .unwrap_or("the case's process failed without a message");
                let line = line.strip_prefix("ibl-gpu: ").unwrap_or(line);
                let line = if output.status.success() {
                    "the case's report is not JSON".to_string()
                } else {
                    line.to_string()
                };
                rec.error = Some(scrub(&line));
                rec.run = Some(Value::Object(run));
                write_bytes(&path, rec.to_file_text().as_bytes())?;
                Outcome::Failed(rec)
            }
        };
        Ok(outcome)
    }
}

/// The line a finished case prints: its best gains and cost where the report has them.
fn summary(r: &Record) -> String {
    let Some(v) = &r.result else {
        return "ok".into();
    };
    let f = |x: Option<&Value>| x.and_then(Value::as_f64);
    let gains = |g: &Value| match (f(g.get("kp")), f(g.get("kd")), f(g.get("ki"))) {
        (Some(kp), Some(kd), Some(ki)) => format!("kp {kp:.4} kd {kd:.4} ki {ki:.4}"),
        _ => String::new(),
    };
    if let Some(b) = v.get("best") {
        return match f(b.get("j")) {
            Some(j) => format!("J {j:.6}, {}", gains(b)),
            None => gains(b),
        };
    }
    if let Some(g) = v.get("robust").and_then(|r| r.get("gains")) {
        return format!("robust {}", gains(g));
    }
    if let Some(w) = v.get("winner").and_then(Value::as_str) {
        return format!("winner {w}");
    }
    "ok".into()
}

/// An exclusive lock on one case (flock on a hidden file beside its record), so that two
/// processes never run the same case into one folder; released when dropped.
struct CaseLock {
    _file: std::fs::File,
    path: PathBuf,
}

impl CaseLock {
    /// The lock, or `None` when another process holds it.
    fn try_acquire(path: &Path) -> Result<Option<CaseLock>> {
        use std::os::unix::fs::MetadataExt;
        loop {
            let file = std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
                .open(path)
                .with_context(|| format!("{}: cannot open the case's lock", path.display()))?;
            // SAFETY: a valid open descriptor.
            let r = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
            if r != 0 {
                let e = std::io::Error::last_os_error();
                if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                    return Ok(None);
                }
                return Err(e).with_context(|| format!("{}: cannot lock", path.display()));
            }
            // The holder before us unlinks the file when it is done: a lock on a file that is
            // no longer at `path` locks nothing, so open the new one.
            let here = std::fs::symlink_metadata(path)
                .ok()
                .map(|m| (m.dev(), m.ino()));
            let held = file.metadata().ok().map(|m| (m.dev(), m.ino()));
            if here.is_some() && here == held {
                return Ok(Some(CaseLock {
                    _file: file,
                    path: path.to_path_buf(),
                }));
            }
        }
    }
}

impl Drop for CaseLock {
    fn drop(&mut self) {
        // Unlinked while still held (the descriptor closes after this): see `try_acquire`.
        let _ = std::fs::remove_file(&self.path);
    }
}
