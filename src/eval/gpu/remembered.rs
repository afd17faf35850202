//! What the last search for a hardware adapter found, remembered between runs.
//!
//! Why: on a machine without a GPU, enumerating the Vulkan (and GL) adapters takes 40-70 ms,
//! longer than a whole `tune --pop 4096` on the CPU kernel, and finds the same nothing every time.
//! So a search that finds no hardware adapter is written down with a fingerprint of everything
//! that decides its answer: the ibl-gpu version, the adapter name asked for, the wgpu and Vulkan
//! loader environment, the installed ICD manifests (names, sizes, modification times) and the GPU
//! device nodes. A later `--device auto` run whose fingerprint matches, within [`MAX_AGE`], goes
//! straight to the CPU kernel, and its device note says so. Installing a driver, plugging a GPU
//! or changing the environment changes the fingerprint and the next run searches again. A search
//! that finds a hardware adapter is never skipped (the device must be opened anyway) and clears
//! the record. The choice is still made before a run starts.
//!
//! `ibl-gpu devices` always searches and rewrites the record. `IBL_GPU_ADAPTER_CACHE=off` turns
//! remembering off. The record lives in `IBL_GPU_CACHE_DIR`, else `$XDG_CACHE_HOME/ibl-gpu`, else
//! `~/.cache/ibl-gpu`; a record that cannot be read or written is ignored (a read-only home
//! directory never fails a run). Only on Linux, where the fingerprint's files exist; elsewhere
//! every run searches.

use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// How long a record is trusted even when nothing in the fingerprint changed.
pub const MAX_AGE: Duration = Duration::from_secs(24 * 3600);

/// The record's file name inside the cache folder.
pub const FILE: &str = "adapters.json";

/// Environment variables that change which adapters wgpu and the Vulkan loader find.
const ENV: [&str; 16] = [
    "WGPU_BACKEND",
    "WGPU_ADAPTER_NAME",
    "WGPU_POWER_PREF",
    "VK_ICD_FILENAMES",
    "VK_DRIVER_FILES",
    "VK_ADD_DRIVER_FILES",
    "VK_LOADER_DRIVERS_SELECT",
    "VK_LOADER_DRIVERS_DISABLE",
    "NODEVICE_SELECT",
    "LD_LIBRARY_PATH",
    "XDG_DATA_DIRS",
    "XDG_CONFIG_DIRS",
    "DISPLAY",
    "WAYLAND_DISPLAY",
    "CUDA_VISIBLE_DEVICES",
    "NVIDIA_VISIBLE_DEVICES",
];

/// Where Vulkan ICD and EGL vendor manifests are installed (the loader's default search path).
const MANIFEST_DIRS: [&str; 8] = [
    "/etc/vulkan/icd.d",
    "/usr/share/vulkan/icd.d",
    "/usr/local/share/vulkan/icd.d",
    "/etc/xdg/vulkan/icd.d",
    "/etc/glvnd/egl_vendor.d",
    "/usr/share/glvnd/egl_vendor.d",
    "/usr/local/etc/vulkan/icd.d",
    "/opt/rocm/share/vulkan/icd.d",
];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Record {
    fingerprint: String,
    /// The search's own message: "no hardware GPU adapter (adapters seen: ...)".
    message: String,
    /// Seconds since the Unix epoch.
    searched_at: u64,
}

fn enabled() -> bool {
    cfg!(target_os = "linux")
        && !std::env::var("IBL_GPU_ADAPTER_CACHE")
            .is_ok_and(|v| matches!(v.to_ascii_lowercase().as_str(), "off" | "0" | "no"))
}

/// The record's path, if there is a cache folder.
pub fn path() -> Option<PathBuf> {
    let nonempty = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty());
    let dir = if let Some(d) = nonempty("IBL_GPU_CACHE_DIR") {
        PathBuf::from(d)
    } else if let Some(d) = nonempty("XDG_CACHE_HOME") {
        PathBuf::from(d).join("ibl-gpu")
    } else {
        PathBuf::from(nonempty("HOME")?)
            .join(".cache")
            .join("ibl-gpu")
    };
    Some(dir.join(FILE))
}

/// Everything that decides what a search for `name` finds, as one line per item.
fn fingerprint(name: Option<&str>) -> String {
    let mut f = vec![
        format!("version {}", crate::VERSION),
        format!("name {name:?}"),
    ];
    for k in ENV {
        f.push(format!("{k}={:?}", std::env::var_os(k)));
    }
    let mut dirs: Vec<PathBuf> = MANIFEST_DIRS.iter().map(PathBuf::from).collect();
    let data_home = std::env::var_os("XDG_DATA_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/share")));
    if let Some(d) = data_home {
        dirs.push(d.join("vulkan/icd.d"));
    }
    for d in dirs {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        let mut files: Vec<String> = entries
            .flatten()
            .map(|e| {
                let m = std::fs::metadata(e.path()).ok();
                let size = m.as_ref().map(|m| m.len());
                let mtime = m.and_then(|m| m.modified().ok()).and_then(since_epoch);
                format!("{} {size:?} {mtime:?}", e.path().display())
            })
            .collect();
        files.sort();
        f.extend(files);
    }
    let mut nodes: Vec<String> = ["/dev", "/dev/dri"]
        .iter()
        .filter_map(|d| std::fs::read_dir(d).ok())
        .flat_map(|r| r.flatten())
        .map(|e| e.path().display().to_string())
        .filter(|p| p.starts_with("/dev/dri/") || p.starts_with("/dev/nvidia") || p == "/dev/kfd")
        .collect();
    nodes.sort();
    f.extend(nodes);
    f.join("\n")
}

fn since_epoch(t: SystemTime) -> Option<u64> {
    t.duration_since(UNIX_EPOCH).ok().map(|d| d.as_secs())
}

fn now() -> u64 {
    since_epoch(SystemTime::now()).unwrap_or(0)
}

/// The message of a remembered search for `name` that found no hardware adapter, with its age,
/// if one matches this machine as it is now.
pub fn absence(name: Option<&str>) -> Option<String> {
    if !enabled() {
        return None;
    }
    let text = std::fs::read(path()?).ok()?;
    let r: Record = serde_json::from_slice(&text).ok()?;
    let age = now().checked_sub(r.searched_at)?;
    if age > MAX_AGE.as_secs() || r.fingerprint != fingerprint(name) {
        return None;
    }
    Some(format!(
        "{}; remembered from a search {} ago, `ibl-gpu devices` searches again",
        r.message,
        humantime::format_duration(Duration::from_secs(age))
    ))
}

/// Writes down that a search for `name` found no hardware adapter (`message` says what it saw).
pub fn remember_absence(name: Option<&str>, message: &str) {
    if !enabled() {
        return;
    }
    let Some(p) = path() else { return };
    let r = Record {
        fingerprint: fingerprint(name),
        message: message.to_string(),
        searched_at: now(),
    };
    let (Some(dir), Ok(bytes)) = (p.parent(), serde_json::to_vec_pretty(&r)) else {
        return;
    };
    if std::fs::create_dir_all(dir).is_ok() {
        let _ = crate::io::output::write_bytes(&p, &bytes);
    }
}

/// Clears the record: a hardware adapter was found.
pub fn forget() {
    if let Some(p) = path().filter(|_| enabled()) {
        let _ = std::fs::remove_file(p);
    }
}
