//! The `ibl-gpu` command line. `main` only maps the outcome to an exit code: 0, or 2 with one
//! line on stderr.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    quiet_headless_vulkan();
    default_sigpipe();
    main_thread_in_pool();
    match cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ibl-gpu: {}", one_line(&e));
            ExitCode::from(2)
        }
    }
}

/// The main thread joins rayon's global pool as its worker 0: a parallel call made on it (the
/// evaluator's, once a generation) then starts where it is instead of being handed to the pool
/// and waited for (a wake-up across threads each way, each call), and N threads use N cores
/// instead of N workers beside a sleeping main thread. Its queue is served only while it is in
/// a rayon call, so work that the main thread then blocks on belongs on a thread of its own
/// (std::thread), never rayon::spawn.
fn main_thread_in_pool() {
    // It fails only if the pool exists already, which then stays as it is.
    let _ = rayon::ThreadPoolBuilder::new()
        .use_current_thread()
        .build_global();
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

/// Rust ignores SIGPIPE, so a closed pipe (`ibl-gpu track --json | head`) would surface as a
/// write error or a panic in `println!`; the default action ends the process quietly, as a Unix
/// filter should.
fn default_sigpipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition before any output and before other threads.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// The longest error line printed; a longer message (a parser echoing a 200 kB line) is cut.
const MAX_LINE: usize = 300;

/// The error chain as one line: whitespace runs become one space, control bytes are escaped,
/// and the line is cut at [`MAX_LINE`] characters.
fn one_line(e: &anyhow::Error) -> String {
    let joined = format!("{e:#}")
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ");
    let mut out = String::new();
    for (n, c) in joined.chars().enumerate() {
        if n == MAX_LINE {
            out.push_str(" ...");
            break;
        }
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}
