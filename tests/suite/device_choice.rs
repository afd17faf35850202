//! `--device auto` on a machine without a hardware GPU: the search's answer is remembered
//! (`eval::gpu::remembered`), reused while the machine is unchanged, searched again when the
//! fingerprint changes, refreshed by `ibl-gpu devices`, and off with IBL_GPU_ADAPTER_CACHE=off.

use std::path::Path;
use std::process::Command;

/// `tune` on `--device auto`, tiny, with the record in `cache`: (device note, stderr).
fn auto_run(cache: &Path, env: &[(&str, &str)]) -> (serde_json::Value, String) {
    let mut c = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"));
    c.args([
        "tune",
        "--pop",
        "8",
        "--generations",
        "2",
        "--device",
        "auto",
        "--json",
    ])
    .env("IBL_GPU_CACHE_DIR", cache)
    .env_remove("IBL_GPU_ADAPTER_CACHE");
    for (k, v) in env {
        c.env(k, v);
    }
    let out = c.output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    (v["device"].clone(), err)
}

fn record(cache: &Path) -> Option<serde_json::Value> {
    let bytes = std::fs::read(cache.join("adapters.json")).ok()?;
    Some(serde_json::from_slice(&bytes).unwrap())
}

#[test]
fn a_search_that_found_no_hardware_adapter_is_remembered_until_the_machine_changes() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let (device, _) = auto_run(&cache, &[]);
    if device["kind"] == "gpu" {
        // A hardware GPU: every auto run searches, and nothing is remembered.
        assert!(record(&cache).is_none());
        return;
    }
    let note = device["note"].as_str().unwrap().to_string();
    assert!(note.starts_with("no hardware GPU adapter"), "{note}");
    assert!(!note.contains("remembered"), "{note}");
    let first = record(&cache).expect("the search's answer is written down");
    assert_eq!(first["message"], note.as_str());

    // The same machine: no search; the note says where the answer came from, and the result
    // of the run (the CPU kernel) is the same.
    let (again, stderr) = auto_run(&cache, &[]);
    assert_eq!(again["kind"], "cpu");
    let n = again["note"].as_str().unwrap();
    assert!(n.starts_with(&note) && n.contains("remembered"), "{n}");
    assert!(stderr.contains("remembered"), "{stderr}");

    // Something that changes which adapters are found: searched again, record rewritten.
    let (changed, _) = auto_run(&cache, &[("WGPU_POWER_PREF", "high")]);
    assert!(!changed["note"].as_str().unwrap().contains("remembered"));
    let second = record(&cache).unwrap();
    assert_ne!(second["fingerprint"], first["fingerprint"]);

    // A damaged record is ignored and replaced.
    std::fs::write(cache.join("adapters.json"), b"{ not json").unwrap();
    let (fixed, _) = auto_run(&cache, &[]);
    assert!(!fixed["note"].as_str().unwrap().contains("remembered"));
    assert_eq!(record(&cache).unwrap()["fingerprint"], first["fingerprint"]);

    // `devices` always searches and rewrites the record.
    std::fs::remove_file(cache.join("adapters.json")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_ibl-gpu"))
        .arg("devices")
        .env("IBL_GPU_CACHE_DIR", &cache)
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(record(&cache).is_some(), "devices rewrites the record");

    // Off: nothing read, nothing written.
    let off = dir.path().join("off");
    for _ in 0..2 {
        let (d, _) = auto_run(&off, &[("IBL_GPU_ADAPTER_CACHE", "off")]);
        assert!(!d["note"].as_str().unwrap().contains("remembered"));
    }
    assert!(!off.exists());
}
