//! Size checks made before size-driven allocations (populations, horizons, ensembles, grids, file
//! reads), so that an absurd size is refused with one line instead of aborting the process or
//! waking the kernel's OOM killer.
//!
//! The budget is the memory the system reports available (`MemAvailable` on Linux), or 8 GiB where
//! it cannot be read; `IBL_GPU_MEMORY_LIMIT` (bytes, or with a unit: `512MiB`, `2GB`) sets it
//! explicitly for shared machines and tests.

use crate::error::{Error, Result};

/// Where the system's figure cannot be read.
const FALLBACK: u64 = 8 << 30;

/// Bytes a run may allocate.
pub fn budget() -> u64 {
    if let Ok(v) = std::env::var("IBL_GPU_MEMORY_LIMIT")
        && let Some(b) = parse_bytes(&v)
    {
        return b;
    }
    available().unwrap_or(FALLBACK)
}

#[cfg(target_os = "linux")]
fn available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    kib.checked_mul(1024)
}

#[cfg(not(target_os = "linux"))]
fn available() -> Option<u64> {
    None
}

/// `123`, `512MiB`, `2GB`, `1.5 GiB` as bytes.
pub fn parse_bytes(s: &str) -> Option<u64> {
    let s = s.trim();
    let split = s
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(s.len());
    let (num, unit) = s.split_at(split);
    let n: f64 = num.parse().ok()?;
    let mul = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "k" | "kb" => 1e3,
        "m" | "mb" => 1e6,
        "g" | "gb" => 1e9,
        "t" | "tb" => 1e12,
        "kib" => 1024.0,
        "mib" => 1024.0 * 1024.0,
        "gib" => 1024.0 * 1024.0 * 1024.0,
        "tib" => 1024.0 * 1024.0 * 1024.0 * 1024.0,
        _ => return None,
    };
    let b = n * mul;
    (b.is_finite() && b >= 0.0 && b < u64::MAX as f64).then_some(b as u64)
}

/// A byte count for people: `96.0 GiB`, `512 B`.
pub fn show_bytes(b: u64) -> String {
    const UNITS: [&str; 5] = ["B", "KiB", "MiB", "GiB", "TiB"];
    let mut v = b as f64;
    let mut i = 0;
    while v >= 1024.0 && i + 1 < UNITS.len() {
        v /= 1024.0;
        i += 1;
    }
    if i == 0 {
        format!("{b} B")
    } else {
        format!("{v:.1} {}", UNITS[i])
    }
}

/// Refuses `count` items of `each` bytes for `what` (named as the user gave it, e.g. `pop`)
/// when they would not fit the [`budget`].
pub fn check(what: &str, description: &str, count: u64, each: u64) -> Result<()> {
    check_within(what, description, count, each, budget())
}

/// [`check`] against an explicit budget (a GPU buffer limit, say).
pub fn check_within(
    what: &str,
    description: &str,
    count: u64,
    each: u64,
    limit: u64,
) -> Result<()> {
    match count.checked_mul(each) {
        Some(need) if need <= limit => Ok(()),
        need => Err(Error::invalid(
            what,
            format!(
                "{description} need {}, more than the {} available",
                need.map_or_else(|| "more than 16 EiB".to_string(), show_bytes),
                show_bytes(limit)
            ),
        )),
    }
}

/// Host bytes one individual of a GA run costs, every scenario aside: its genes twice (this
/// generation and the next, 3 x f32 each), its cost (f32), the selection's keys (3 x u64 in the
/// modern GA; the paper GA's slots, order, fitness, copies and remainders come to 48 bytes) and
/// the final ranking's index (usize), rounded up.
pub const BYTES_PER_INDIVIDUAL: u64 = 96;

/// Host bytes a landscape grid point costs: its f32 cost and the ranking's index, rounded up.
pub const BYTES_PER_GRID_POINT: u64 = 16;

/// Refuses a population of `pop` individuals evaluated on `scenarios` plants (an f32 cost per
/// plant and individual on top of [`BYTES_PER_INDIVIDUAL`]) that would not fit the [`budget`].
pub fn population(pop: usize, scenarios: usize) -> Result<()> {
    let each = (scenarios as u64)
        .checked_mul(4)
        .and_then(|b| b.checked_add(BYTES_PER_INDIVIDUAL))
        .unwrap_or(u64::MAX);
    let what = if scenarios > 1 {
        format!("{pop} individuals x {scenarios} plants")
    } else {
        format!("{pop} individuals")
    };
    check("pop", &what, pop as u64, each)
}

/// Refuses an `n` x `n` x `n` grid that would not fit the [`budget`] (or whose size overflows).
pub fn grid(n: usize) -> Result<()> {
    let n64 = n as u64;
    let points = n64.checked_mul(n64).and_then(|m| m.checked_mul(n64));
    let what = format!("{n}^3 grid points");
    match points {
        Some(p) => check("n", &what, p, BYTES_PER_GRID_POINT),
        None => check("n", &what, u64::MAX, BYTES_PER_GRID_POINT),
    }
}

/// Refuses a device buffer of `bytes` for `what` above the adapter's `limit` (its
/// `max_buffer_size` or `max_storage_buffer_binding_size`, named by `limit_name`).
pub fn device_buffer(what: &str, bytes: u64, limit: u64, limit_name: &str) -> Result<()> {
    if bytes <= limit {
        return Ok(());
    }
    Err(Error::Gpu(format!(
        "{what} need a {} buffer, more than the adapter's {limit_name} of {}",
        show_bytes(bytes),
        show_bytes(limit)
    )))
}

/// Host bytes one plant of an ensemble costs beside its per-sample vectors: its sampled
/// realisation (matrices of order up to 4 on the heap), the scenario and the kernel's parameter
/// block, rounded up.
pub const BYTES_PER_PLANT: u64 = 2048;

/// Refuses an ensemble of `plants` scenarios of `horizon` samples (each with up to three f64
/// per-sample vectors: reference, feedforward, drive) that would not fit the [`budget`].
pub fn ensemble(what: &str, plants: usize, horizon: usize) -> Result<()> {
    let each = (horizon as u64)
        .checked_mul(24)
        .and_then(|b| b.checked_add(BYTES_PER_PLANT))
        .unwrap_or(u64::MAX);
    check(what, &format!("{plants} plants"), plants as u64, each)
}
