//! docs/cluster.md's sbatch script on a real, throwaway one-node Slurm: munge, slurmctld and
//! slurmd started from a scratch folder (their config, key, sockets, spool and logs there, ports
//! other than the defaults), stopped by PID afterwards. Skips, saying so, where Slurm is not
//! installed (.ci/run installs it) or the test is not root (slurmd runs jobs as root here).

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn which(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin".into(), "/usr/bin".into(), "/sbin".into()])
        .map(|d| d.join(name))
        .find(|p| p.is_file())
}

/// A port nobody listens on now (bound, then released).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_for(what: &str, timeout: Duration, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The daemons, stopped by PID when dropped.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
    pid_files: Vec<PathBuf>,
}

impl Drop for Cluster {
    fn drop(&mut self) {
        for f in self.pid_files.iter().rev() {
            if let Some(pid) = std::fs::read_to_string(f)
                .ok()
                .and_then(|s| s.trim().parse::<i32>().ok())
            {
                // SAFETY: plain signals to the daemons this test started.
                unsafe { libc::kill(pid, libc::SIGTERM) };
                // Gone, or a zombie where nothing reaps orphans (as in some containers).
                let alive = || {
                    std::fs::read_to_string(format!("/proc/{pid}/stat"))
                        .ok()
                        .and_then(|s| s.rsplit(')').next().map(|r| r.trim().to_string()))
                        .is_some_and(|r| !r.starts_with('Z'))
                };
                let gone = (0..100).any(|_| {
                    std::thread::sleep(Duration::from_millis(50));
                    !alive()
                });
                if !gone {
                    unsafe { libc::kill(pid, libc::SIGKILL) };
                }
            }
        }
    }
}

impl Cluster {
    fn start() -> Option<Cluster> {
        let tools = [
            "munged",
            "slurmctld",
            "slurmd",
            "sbatch",
            "sinfo",
            "scontrol",
        ];
        if let Some(missing) = tools.iter().find(|t| which(t).is_none()) {
            eprintln!(
                "slurm test skipped: {missing} is not installed (apt-get install slurmctld slurmd munge slurm-client)"
            );
            return None;
        }
        // SAFETY: a plain query.
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("slurm test skipped: slurmd needs root to run jobs");
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for sub in ["state", "spool"] {
            std::fs::create_dir(d.join(sub)).unwrap();
        }
        let key = d.join("munge.key");
        let bytes: Vec<u8> = (0..1024u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        std::fs::write(&key, bytes).unwrap();
        std::fs::set_permissions(&key, std::os::unix::fs::PermissionsExt::from_mode(0o400))
            .unwrap();
        let host = String::from_utf8(Command::new("hostname").arg("-s").output().unwrap().stdout)
            .unwrap()
            .trim()
            .to_string();
        // More CPUs than the machine has (config_overrides lets slurmd accept it), so that the
        // script's --cpus-per-task=2 tasks run side by side.
        let cpus = 8;
        let p = |name: &str| d.join(name).display().to_string();
        let conf = d.join("slurm.conf");
        std::fs::write(
            &conf,
            format!(
                "ClusterName=ibltest\nSlurmctldHost={host}\nSlurmctldPort={}\nSlurmdPort={}\n\
                 SlurmUser=root\nSlurmdUser=root\nAuthType=auth/munge\nAuthInfo=socket={}\n\
                 CredType=cred/munge\nStateSaveLocation={}\nSlurmdSpoolDir={}\n\
                 SlurmctldPidFile={}\nSlurmdPidFile={}\nSlurmctldLogFile={}\nSlurmdLogFile={}\n\
                 ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\n\
                 SelectType=select/cons_tres\nSelectTypeParameters=CR_CPU\nReturnToService=2\n\
                 SchedulerParameters=batch_sched_delay=0,sched_min_interval=0\n\
                 MpiDefault=none\nJobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\nSlurmdParameters=config_overrides\n\
                 NodeName={host} CPUs={cpus} State=UNKNOWN\n\
                 PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP OverSubscribe=YES\n",
                free_port(),
                free_port(),
                p("munge.sock"),
                p("state"),
                p("spool"),
                p("slurmctld.pid"),
                p("slurmd.pid"),
                p("slurmctld.log"),
                p("slurmd.log"),
            ),
        )
        .unwrap();
        let mut cluster = Cluster {
            conf: conf.clone(),
            pid_files: Vec::new(),
            dir,
        };
        let d = cluster.dir.path().to_path_buf();
        let daemon = |c: &mut Command, pid: PathBuf, cluster: &mut Cluster| {
            let st = c
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status()
                .unwrap();
            assert!(st.success(), "{c:?} failed");
            wait_for(&pid.display().to_string(), Duration::from_secs(20), || {
                pid.exists()
            });
            cluster.pid_files.push(pid);
        };
        daemon(
            Command::new(which("munged").unwrap()).args([
                "--force",
                &format!("--key-file={}", key.display()),
                &format!("--socket={}", d.join("munge.sock").display()),
                &format!("--pid-file={}", d.join("munged.pid").display()),
                &format!("--log-file={}", d.join("munged.log").display()),
                &format!("--seed-file={}", d.join("munged.seed").display()),
            ]),
            d.join("munged.pid"),
            &mut cluster,
        );
        for (exe, pid) in [("slurmctld", "slurmctld.pid"), ("slurmd", "slurmd.pid")] {
            daemon(
                Command::new(which(exe).unwrap())
                    .arg("-f")
                    .arg(&conf)
                    .env("SLURM_CONF", &conf),
                d.join(pid),
                &mut cluster,
            );
        }
        let sinfo = which("sinfo").unwrap();
        let t0 = Instant::now();
        wait_for("the node to be idle", Duration::from_secs(60), || {
            Command::new(&sinfo)
                .args(["-h", "-o", "%T"])
                .env("SLURM_CONF", &conf)
                .output()
                .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "idle")
        });
        eprintln!("slurm up, node idle after {:?}", t0.elapsed());
        Some(cluster)
    }

    /// Submits `script spec out` as `--array=ARRAY` from `cwd` and waits for every task;
    /// whether all completed. (Polled here: `sbatch --wait` polls only every 10 s.)
    fn sbatch(&self, cwd: &Path, array: &str, script: &Path, spec: &str, out: &str) -> bool {
        let t0 = Instant::now();
        let o = Command::new(which("sbatch").unwrap())
            .args(["--parsable", &format!("--array={array}")])
            .arg(script)
            .args([spec, out])
            .current_dir(cwd)
            .env("SLURM_CONF", &self.conf)
            .env("IBL_GPU", env!("CARGO_BIN_EXE_ibl-gpu"))
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "sbatch: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let id = String::from_utf8_lossy(&o.stdout).trim().to_string();
        let states = || -> Vec<String> {
            let o = Command::new(which("scontrol").unwrap())
                .args(["-o", "show", "job", &id])
                .env("SLURM_CONF", &self.conf)
                .output()
                .unwrap();
            String::from_utf8_lossy(&o.stdout)
                .lines()
                .filter_map(|l| {
                    l.split_whitespace()
                        .find_map(|f| f.strip_prefix("JobState="))
                        .map(str::to_string)
                })
                .collect()
        };
        let done = |s: &str| !matches!(s, "PENDING" | "RUNNING" | "CONFIGURING" | "COMPLETING");
        let mut last = Vec::new();
        wait_for(&format!("array job {id}"), Duration::from_secs(120), || {
            last = states();
            !last.is_empty() && last.iter().all(|s| done(s))
        });
        eprintln!("sbatch --array={array}: {:?} {last:?}", t0.elapsed());
        last.iter().all(|s| s == "COMPLETED")
    }
}

/// The shipped sbatch script, which docs/cluster.md prints verbatim (the bash block after its
/// marker).
fn documented_script() -> String {
    let root = env!("CARGO_MANIFEST_DIR");
    let doc = std::fs::read_to_string(format!("{root}/docs/cluster.md")).unwrap();
    let at = doc
        .find("<!-- sbatch -->")
        .expect("docs/cluster.md marks its sbatch script");
    let rest = &doc[at..];
    let start = rest.find("```bash\n").unwrap() + "```bash\n".len();
    let end = rest[start..].find("```").unwrap();
    let shipped = std::fs::read_to_string(format!("{root}/examples/cohort/sweep.sbatch")).unwrap();
    assert_eq!(
        rest[start..start + end],
        shipped,
        "docs/cluster.md prints the shipped script"
    );
    shipped
}

#[test]
fn slurm_arrays_with_a_minimum_and_a_step_merge_like_the_whole_run() {
    let Some(cluster) = Cluster::start() else {
        return;
    };
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    std::fs::create_dir(w.join("knees")).unwrap();
    for (name, k) in [("a.toml", 21.635), ("b.toml", 18.0)] {
        std::fs::write(
            w.join("knees").join(name),
            format!("type = \"P2D\"\nKp = {k}\nTp1 = 6.0\nTp2 = 1.3\nTd = 0.15\n"),
        )
        .unwrap();
    }
    std::fs::write(
        w.join("spec.toml"),
        "command = \"tune\"\n[base.ga]\npop = 16\ngenerations = 4\n\
         [[axis]]\nkey = \"controller.u_max\"\nvalues = [5.0, 10.0, 20.0]\n\
         [[axis]]\nkey = \"plant\"\nfiles = \"knees/*.toml\"\n",
    )
    .unwrap();
    let script = w.join("sweep.sbatch");
    std::fs::write(&script, documented_script()).unwrap();

    let bin = env!("CARGO_BIN_EXE_ibl-gpu");
    let run = |args: &[&str]| {
        let o = Command::new(bin)
            .args(args)
            .current_dir(w)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    run(&["sweep", "spec.toml", "--out", "whole", "-q"]);
    run(&["sweep", "merge", "whole", "--out", "whole.jsonl"]);

    // --array=1-3: three shards numbered from 1, into one shared folder.
    assert!(cluster.sbatch(w, "1-3", &script, "spec.toml", "shared"));
    run(&["sweep", "merge", "shared", "--out", "shared.jsonl"]);
    let whole = std::fs::read(w.join("whole.jsonl")).unwrap();
    assert_eq!(std::fs::read(w.join("shared.jsonl")).unwrap(), whole);

    // --array=0-4:2 into the same folder: three shards again (ids 0, 2, 4), each finding its
    // cases done, so no record is rewritten.
    let mtimes = || -> Vec<_> {
        (0..6)
            .map(|n| {
                std::fs::metadata(w.join(format!("shared/case-{n:06}.json")))
                    .unwrap()
                    .modified()
                    .unwrap()
            })
            .collect()
    };
    let before = mtimes();
    assert!(cluster.sbatch(w, "0-4:2", &script, "spec.toml", "shared"));
    assert_eq!(mtimes(), before);
    // And into a fresh folder, where the step's shards compute every case once.
    assert!(cluster.sbatch(w, "0-4:2", &script, "spec.toml", "stepped"));
    run(&["sweep", "merge", "stepped", "--out", "stepped.jsonl"]);
    assert_eq!(std::fs::read(w.join("stepped.jsonl")).unwrap(), whole);
}
