//! The `ibl-gpu` command line. `main` only maps the outcome to an exit code: 0, or 2 with one
//! line on stderr.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    quiet_headless_vulkan();
    match cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ibl-gpu: {}", one_line(&e));
            ExitCode::from(2)
        }
    }
}

/// Mesa's Vulkan device-select layer asks Wayland for the display's GPU; without a session
/// (no XDG_RUNTIME_DIR, as on servers and CI) libwayland then prints "error: XDG_RUNTIME_DIR is
/// invalid or not set" on every adapter probe. With no display there is nothing for the layer to
/// choose by, so it is switched off (`ibl-gpu` ranks the adapters itself), unless the user set
/// NODEVICE_SELECT either way.
fn quiet_headless_vulkan() {
    let session =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
    if !session && std::env::var_os("NODEVICE_SELECT").is_none() {
        // SAFETY: the first thing `main` does, before any other thread exists.
        unsafe { std::env::set_var("NODEVICE_SELECT", "1") };
    }
}

fn one_line(e: &anyhow::Error) -> String {
    format!("{e:#}")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}
