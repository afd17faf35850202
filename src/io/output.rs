//! Output files appear whole or not at all, and a command's files appear as a set.
//!
//! - A single file is written to a temporary file beside it (a random name, created with
//!   `O_EXCL | O_NOFOLLOW`, so a planted symlink can neither be followed nor clobbered) and
//!   renamed over the target. An overwritten file keeps its permission bits; a new one gets what
//!   the umask allows.
//! - [`Outputs`] plans every path a command will write before the work starts (the folder exists
//!   or can be created, a file is not a folder, a plot's extension is known), locks each output
//!   folder against a second writer, and publishes at the end: an output folder's files are
//!   written into a staging folder beside it, which then replaces the folder in one step
//!   (`rename`, or `renameat2(RENAME_EXCHANGE)` over an existing one). An interrupted run leaves
//!   the previous complete set or the new complete set, never a mix.
//! - Temporaries are named `.NAME.ibl-tmp-PID-RANDOM`. SIGINT, SIGTERM and SIGHUP remove the live
//!   ones before the process exits; after a SIGKILL the next run that plans the same target
//!   removes those whose process is gone.
//! - `IBL_GPU_FAULT_WRITE_STEP=N` kills the process (SIGKILL, no clean-up) at the N-th step of a
//!   write phase, so tests can stop a run at every instant deterministically.

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};

use crate::error::{Error, Result};

/// The marker file a published output folder carries; a folder without it that is not empty
/// belongs to someone else and is never replaced.
pub const MARKER: &str = ".ibl-gpu-output";

const TMP_TAG: &str = ".ibl-tmp-";

fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

fn shown(path: &Path) -> String {
    path.display().to_string()
}

fn name_of(path: &Path) -> Result<OsString> {
    path.file_name()
        .map(|n| n.to_os_string())
        .ok_or_else(|| Error::input(shown(path), "is not a file name"))
}

// ---------------------------------------------------------------------------------------------
// Temporaries: registered while they exist, removed on a terminating signal.

static LIVE: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn live() -> std::sync::MutexGuard<'static, Vec<PathBuf>> {
    static HANDLER: OnceLock<()> = OnceLock::new();
    HANDLER.get_or_init(install_signal_cleanup);
    LIVE.lock().unwrap_or_else(|e| e.into_inner())
}

fn remove_path(p: &Path) {
    match std::fs::symlink_metadata(p) {
        Ok(m) if m.is_dir() => {
            let _ = std::fs::remove_dir_all(p);
        }
        Ok(_) => {
            let _ = std::fs::remove_file(p);
        }
        Err(_) => {}
    }
}

#[cfg(unix)]
fn install_signal_cleanup() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(sig) = signals.forever().next() {
            let paths = LIVE.lock().unwrap_or_else(|e| e.into_inner()).clone();
            for p in paths {
                remove_path(&p);
            }
            std::process::exit(128 + sig);
        }
    });
}

#[cfg(not(unix))]
fn install_signal_cleanup() {}

fn register(p: &Path) {
    live().push(p.to_path_buf());
}

fn unregister(p: &Path) {
    live().retain(|q| q != p);
}

fn tmp_name(target: &Path) -> Result<PathBuf> {
    let name = name_of(target)?;
    let mut s = OsString::from(".");
    s.push(name);
    s.push(format!(
        "{TMP_TAG}{}-{:016x}",
        std::process::id(),
        rand::random::<u64>()
    ));
    Ok(parent_of(target).join(s))
}

/// Removes `.NAME.ibl-tmp-PID-*` beside `target` whose writer process no longer exists.
fn remove_stale(target: &Path) {
    let Ok(name) = name_of(target) else { return };
    let prefix = format!(".{}{TMP_TAG}", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent_of(target)) else {
        return;
    };
    for e in entries.flatten() {
        let n = e.file_name();
        let n = n.to_string_lossy();
        let Some(rest) = n.strip_prefix(&prefix) else {
            continue;
        };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if !process_alive(pid) {
            remove_path(&e.path());
        }
    }
}

#[cfg(target_os = "linux")]
fn process_alive(pid: u32) -> bool {
    pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists()
}

#[cfg(all(unix, not(target_os = "linux")))]
fn process_alive(pid: u32) -> bool {
    // SAFETY: kill with signal 0 only checks for the process.
    pid == std::process::id()
        || unsafe { libc::kill(pid as libc::pid_t, 0) } == 0
        || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

#[cfg(not(unix))]
fn process_alive(_pid: u32) -> bool {
    true
}

// ---------------------------------------------------------------------------------------------
// Fault injection.

static STEP: AtomicU64 = AtomicU64::new(0);

/// One step of a write phase. With `IBL_GPU_FAULT_WRITE_STEP=N` the N-th step kills the process
/// as SIGKILL would: nothing is cleaned up.
fn step() {
    let n = STEP.fetch_add(1, Ordering::SeqCst) + 1;
    if let Some(at) = std::env::var("IBL_GPU_FAULT_WRITE_STEP")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        && n == at
    {
        #[cfg(unix)]
        // SAFETY: sends SIGKILL to this process.
        unsafe {
            libc::kill(libc::getpid(), libc::SIGKILL);
        }
        std::process::abort();
    }
}

// ---------------------------------------------------------------------------------------------
// Single files.

#[cfg(unix)]
fn existing_mode(path: &Path) -> Option<u32> {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path)
        .ok()
        .filter(|m| m.is_file())
        .map(|m| m.permissions().mode() & 0o7777)
}

/// Creates a new file at `tmp` exclusively, never through a symlink; its mode is `keep` if
/// given, else 0666 less the umask.
fn create_exclusive(tmp: &Path, keep: Option<u32>) -> std::io::Result<File> {
    let mut o = OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o666).custom_flags(libc::O_NOFOLLOW);
    }
    let f = o.open(tmp)?;
    #[cfg(unix)]
    if let Some(mode) = keep {
        use std::os::unix::fs::PermissionsExt;
        f.set_permissions(std::fs::Permissions::from_mode(mode))?;
    }
    #[cfg(not(unix))]
    let _ = keep;
    Ok(f)
}

/// Writes `bytes` to a fresh temporary beside `target` (registered for clean-up); returns it.
fn stage_file(target: &Path, bytes: &[u8], keep: Option<u32>) -> Result<PathBuf> {
    let tmp = tmp_name(target)?;
    register(&tmp);
    let res = create_exclusive(&tmp, keep).and_then(|mut f| {
        f.write_all(bytes)?;
        f.sync_all()
    });
    if let Err(e) = res {
        remove_path(&tmp);
        unregister(&tmp);
        return Err(Error::input(shown(target), format!("cannot write: {e}")));
    }
    Ok(tmp)
}

fn keep_mode(target: &Path) -> Option<u32> {
    #[cfg(unix)]
    {
        existing_mode(target)
    }
    #[cfg(not(unix))]
    {
        let _ = target;
        None
    }
}

fn check_file_target(path: &Path) -> Result<()> {
    let dir = parent_of(path);
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => {
            return Err(Error::input(
                shown(path),
                format!("cannot write: {} is not a folder", shown(dir)),
            ));
        }
        Err(_) => {
            return Err(Error::input(
                shown(path),
                format!("cannot write: the folder {} does not exist", shown(dir)),
            ));
        }
    }
    name_of(path)?;
    if std::fs::symlink_metadata(path).is_ok_and(|m| m.is_dir()) {
        return Err(Error::input(shown(path), "is a folder, not a file"));
    }
    Ok(())
}

/// Writes `path` whole or not at all; on any error the target is left as it was.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    check_file_target(path)?;
    remove_stale(path);
    let tmp = stage_file(path, bytes, keep_mode(path))?;
    let r = std::fs::rename(&tmp, path);
    if r.is_err() {
        remove_path(&tmp);
    }
    unregister(&tmp);
    r.map_err(|e| Error::input(shown(path), format!("cannot write: {e}")))
}

/// Writes `path` through `fill`; on any error the target is left as it was.
pub fn write_atomic(path: &Path, fill: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    let mut buf = Vec::new();
    fill(&mut buf)?;
    write_bytes(path, &buf)
}

pub fn write_string(path: &Path, text: &str) -> Result<()> {
    write_bytes(path, text.as_bytes())
}

/// Columns as CSV with a header; each number in its shortest form that reads back to the same
/// f64.
pub fn csv_bytes(header: &[&str], columns: &[&[f64]]) -> Result<Vec<u8>> {
    let rows = columns.first().map_or(0, |c| c.len());
    let mut wr = csv::Writer::from_writer(Vec::new());
    wr.write_record(header).map_err(csv_err)?;
    for i in 0..rows {
        wr.write_record(columns.iter().map(|c| c[i].to_string()))
            .map_err(csv_err)?;
    }
    wr.into_inner()
        .map_err(|e| Error::Io(std::io::Error::other(e.to_string())))
}

/// Writes columns as CSV with a header.
pub fn write_csv(path: &Path, header: &[&str], columns: &[&[f64]]) -> Result<()> {
    write_bytes(path, &csv_bytes(header, columns)?)
}

fn csv_err(e: csv::Error) -> Error {
    Error::Io(std::io::Error::other(e))
}

// ---------------------------------------------------------------------------------------------
// Sets of outputs.

/// A lock on an output target: `.NAME.ibl-gpu.lock` beside it, held while the process plans and
/// publishes, removed when released.
struct Lock {
    path: PathBuf,
    file: File,
}

impl Lock {
    fn take(target: &Path) -> Result<Lock> {
        let mut s = OsString::from(".");
        s.push(name_of(target)?);
        s.push(".ibl-gpu.lock");
        let path = parent_of(target).join(s);
        // The signal handler is in place before the lock file exists, so that a terminating
        // signal after its registration below removes it.
        drop(live());
        let mut o = OpenOptions::new();
        o.read(true).write(true).create(true).truncate(false);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            o.custom_flags(libc::O_NOFOLLOW);
        }
        let file = o
            .open(&path)
            .map_err(|e| Error::input(shown(target), format!("cannot lock: {e}")))?;
        match file.try_lock() {
            Ok(()) => {
                // A terminating signal removes it with the temporaries.
                register(&path);
                Ok(Lock { path, file })
            }
            Err(std::fs::TryLockError::WouldBlock) => Err(Error::input(
                shown(target),
                "another ibl-gpu run is writing here; wait for it or choose another --out",
            )),
            Err(std::fs::TryLockError::Error(e)) => {
                Err(Error::input(shown(target), format!("cannot lock: {e}")))
            }
        }
    }
}

impl Drop for Lock {
    fn drop(&mut self) {
        // Unlinked while still held: a second run that opened the old file fails its try_lock,
        // one that opens after the unlink creates a fresh lock; neither can mix outputs.
        let _ = std::fs::remove_file(&self.path);
        unregister(&self.path);
        let _ = self.file.unlock();
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    File,
    Plot,
}

/// Every file a command writes, planned before its work starts and published as a set.
///
/// ```
/// # fn main() -> ibl_gpu::Result<()> {
/// use ibl_gpu::io::output::Outputs;
/// let dir = tempfile::tempdir()?;
/// let run = dir.path().join("run");
/// let mut out = Outputs::new();
/// out.folder(&run)?; // checked and locked now, before any work
/// // ... the work ...
/// out.put(&run.join("a.csv"), b"x\n1\n".to_vec())?;
/// out.put(&run.join("b.json"), b"{}".to_vec())?;
/// out.publish()?; // both files appear at once
/// assert!(run.join("a.csv").is_file() && run.join("b.json").is_file());
/// # Ok(())
/// # }
/// ```
#[derive(Default)]
pub struct Outputs {
    files: BTreeMap<PathBuf, Kind>,
    folders: Vec<PathBuf>,
    contents: BTreeMap<PathBuf, Vec<u8>>,
    locks: Vec<Lock>,
    /// Folders planning created for an output folder's parent, deepest first; removed again
    /// (when still empty) unless the set is published.
    created: Vec<PathBuf>,
    published: bool,
}

impl Drop for Outputs {
    fn drop(&mut self) {
        // The locks live in those folders: release them first.
        self.locks.clear();
        if !self.published {
            for d in &self.created {
                let _ = std::fs::remove_dir(d);
            }
        }
    }
}

impl Outputs {
    pub fn new() -> Self {
        Self::default()
    }

    /// Plans a single file (e.g. `--out run.csv`): its folder must exist and it must not be a
    /// folder.
    pub fn file(&mut self, path: &Path) -> Result<()> {
        check_file_target(path)?;
        remove_stale(path);
        self.files.insert(path.to_path_buf(), Kind::File);
        Ok(())
    }

    /// Plans a figure: as [`Outputs::file`], and the extension must be one the plots render.
    pub fn plot(&mut self, path: &Path) -> Result<()> {
        crate::io::plot::format_of(path)?;
        check_file_target(path)?;
        remove_stale(path);
        self.files.insert(path.to_path_buf(), Kind::Plot);
        Ok(())
    }

    /// Plans an output folder (`--out DIR`), creating its parents, and locks it. An existing
    /// folder is replaced as a whole at publication, so it must be empty or one that ibl-gpu
    /// published (it holds [`MARKER`]).
    pub fn folder(&mut self, dir: &Path) -> Result<()> {
        let name = name_of(dir).map_err(|_| {
            Error::input(shown(dir), "is not a folder name (give e.g. results/run1)")
        })?;
        let _ = name;
        if let Ok(m) = std::fs::symlink_metadata(dir)
            && !m.is_dir()
        {
            return Err(Error::input(
                shown(dir),
                "is not a folder: --out takes a folder",
            ));
        }
        let parent = parent_of(dir);
        let missing: Vec<PathBuf> = parent
            .ancestors()
            .take_while(|a| !a.as_os_str().is_empty() && std::fs::symlink_metadata(a).is_err())
            .map(Path::to_path_buf)
            .collect();
        std::fs::create_dir_all(parent)
            .map_err(|e| Error::input(shown(dir), format!("cannot create: {e}")))?;
        self.created.extend(missing);
        let lock = Lock::take(dir)?;
        remove_stale(dir);
        if dir.is_dir() {
            let mut entries = std::fs::read_dir(dir)
                .map_err(|e| Error::input(shown(dir), format!("cannot read: {e}")))?;
            let empty = entries.next().is_none();
            if !empty && !dir.join(MARKER).is_file() {
                return Err(Error::input(
                    shown(dir),
                    format!(
                        "holds files ibl-gpu did not write (no {MARKER}); give a new or empty folder"
                    ),
                ));
            }
        }
        self.folders.push(dir.to_path_buf());
        self.locks.push(lock);
        Ok(())
    }

    /// Whether `path` is planned (as a file, or inside a planned folder).
    fn planned(&self, path: &Path) -> bool {
        self.files.contains_key(path) || self.folders.iter().any(|d| path.parent() == Some(d))
    }

    /// The content of a planned file; written at [`Outputs::publish`].
    pub fn put(&mut self, path: &Path, bytes: Vec<u8>) -> Result<()> {
        if !self.planned(path) {
            return Err(Error::invalid(
                "output",
                format!("{} was not planned before the run", shown(path)),
            ));
        }
        self.contents.insert(path.to_path_buf(), bytes);
        Ok(())
    }

    /// Renders `panels` into the planned figure `path`.
    pub fn put_plot(&mut self, path: &Path, panels: &[crate::io::plot::Panel]) -> Result<()> {
        let bytes = crate::io::plot::render_panels(path, panels)?;
        self.put(path, bytes)
    }

    /// CSV columns into the planned file `path`.
    pub fn put_csv(&mut self, path: &Path, header: &[&str], columns: &[&[f64]]) -> Result<()> {
        let bytes = csv_bytes(header, columns)?;
        self.put(path, bytes)
    }

    /// Writes every planned file that has content. Folders are staged whole and swapped in;
    /// loose files are all written to temporaries first and renamed only once every one exists,
    /// so a failed write changes nothing.
    pub fn publish(mut self) -> Result<()> {
        let contents = std::mem::take(&mut self.contents);
        let mut staged: Vec<(PathBuf, PathBuf)> = Vec::new();
        let fail = |staged: &[(PathBuf, PathBuf)], e: Error| {
            for (tmp, _) in staged {
                remove_path(tmp);
                unregister(tmp);
            }
            e
        };
        for dir in &self.folders {
            step();
            let stage = tmp_name(dir)?;
            register(&stage);
            staged.push((stage.clone(), dir.clone()));
            std::fs::create_dir(&stage).map_err(|e| {
                fail(
                    &staged,
                    Error::input(shown(dir), format!("cannot create: {e}")),
                )
            })?;
            let mut with_marker = vec![(
                dir.join(MARKER),
                format!("written by ibl-gpu {}\n", crate::VERSION).into_bytes(),
            )];
            for (p, b) in contents.iter().filter(|(p, _)| p.parent() == Some(dir)) {
                with_marker.push((p.clone(), b.clone()));
            }
            for (p, bytes) in &with_marker {
                step();
                let name = p.file_name().expect("planned inside a folder");
                let res = create_exclusive(&stage.join(name), keep_mode(p)).and_then(|mut f| {
                    f.write_all(bytes)?;
                    f.sync_all()
                });
                res.map_err(|e| {
                    fail(
                        &staged,
                        Error::input(shown(p), format!("cannot write: {e}")),
                    )
                })?;
            }
        }
        for (p, bytes) in contents.iter().filter(|(p, _)| self.files.contains_key(*p)) {
            step();
            let tmp = stage_file(p, bytes, keep_mode(p)).map_err(|e| fail(&staged, e))?;
            staged.push((tmp, p.clone()));
        }
        // Every content is staged; check the targets again so that what changed since planning
        // fails the whole set before its first rename.
        for (_, target) in &staged {
            if !self.folders.contains(target) {
                check_file_target(target).map_err(|e| fail(&staged, e))?;
            }
        }
        for (tmp, target) in &staged {
            step();
            if self.folders.contains(target) {
                swap_in(tmp, target).map_err(|e| fail(&staged, e))?;
            } else {
                std::fs::rename(tmp, target).map_err(|e| {
                    fail(
                        &staged,
                        Error::input(shown(target), format!("cannot write: {e}")),
                    )
                })?;
                unregister(tmp);
            }
        }
        for (tmp, target) in &staged {
            if self.folders.contains(target) {
                step();
                // After an exchange the staging name holds the previous set.
                remove_path(tmp);
                unregister(tmp);
            }
        }
        step();
        self.published = true;
        Ok(())
    }
}

/// Puts the staged folder `stage` at `dir` in one step; the previous folder, if any, is left at
/// `stage`.
fn swap_in(stage: &Path, dir: &Path) -> Result<()> {
    if !dir.exists() {
        return std::fs::rename(stage, dir)
            .map_err(|e| Error::input(shown(dir), format!("cannot write: {e}")));
    }
    exchange(stage, dir).map_err(|e| Error::input(shown(dir), format!("cannot write: {e}")))
}

#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let ca = CString::new(a.as_os_str().as_bytes())?;
    let cb = CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: two valid NUL-terminated paths; renameat2 does not keep them.
    let r = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Without an atomic exchange: the old folder moves aside, then the new one in. A kill between
/// the two renames leaves the old set under its temporary name, which the next run removes.
#[cfg(not(target_os = "linux"))]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    let aside = tmp_name(b).map_err(|e| std::io::Error::other(e.to_string()))?;
    std::fs::rename(b, &aside)?;
    std::fs::rename(a, b)?;
    std::fs::rename(&aside, a)
}
