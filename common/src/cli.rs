//! Start-up shared by the omt binaries: one tracing initialisation and one way to report failure.
//!
//! Each `main.rs` is `omt_common::cli::main(run)`: tracing is filtered by `RUST_LOG` (default
//! `info`), and an error is printed with its whole cause chain before a non-zero exit.

use anyhow::Context;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Initialises tracing once for this process; `RUST_LOG` filters it (default `info`).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A second initialisation (for example a test calling `run` twice) keeps the first subscriber.
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// Arenas glibc's malloc may make in an omt process unless `MALLOC_ARENA_MAX` says otherwise.
pub const MALLOC_ARENAS: i32 = 2;

/// Caps glibc's malloc arenas at [`MALLOC_ARENAS`] (glibc's default is 8 per core), unless the
/// `MALLOC_ARENA_MAX` environment variable is set (then glibc takes that). With the default, the learner's
/// resident memory grew in steps with every actor session that came and went (freed buffers stranded in
/// other threads' arenas): +34 MiB over 35 actor restarts against +0.9 MiB with 2 arenas
/// (`bash deploy/rss_restarts.sh`, docs/reliability.md). Call before any thread starts.
pub fn limit_malloc_arenas() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only sets a malloc parameter; no other thread exists yet.
        if unsafe { libc::mallopt(libc::M_ARENA_MAX, MALLOC_ARENAS) } != 1 {
            eprintln!("warning: mallopt(M_ARENA_MAX, {MALLOC_ARENAS}) failed; glibc's default arenas apply");
        }
    }
}

/// Runs a binary's `run` and maps its result to an exit code, printing `error: a: b: c` on failure.
pub fn main(run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    limit_malloc_arenas();
    init_tracing();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}

/// Writes `text` to standard output and flushes it. A closed pipe (the reader, such as `head` or a
/// parent script, went away) is not a failure: the results it would have shown are already written to
/// their files, so the text is dropped quietly instead of panicking as `println!` does.
pub fn out(text: impl std::fmt::Display) -> anyhow::Result<()> {
    use std::io::Write;
    let mut stdout = std::io::stdout().lock();
    match write!(stdout, "{text}").and_then(|()| stdout.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e).context("writing to standard output"),
        _ => Ok(()),
    }
}

/// A Tokio runtime with one worker thread: the actor's Zenoh session and the signal handlers need no
/// more, and the CPU stays with libtorch.
pub fn small_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("starting the Tokio runtime")
}

/// A flag that a task of `rt` sets on SIGINT or SIGTERM, so that a process's loop can stop cleanly
/// (final checkpoint, summary) instead of dying mid-write.
pub fn stop_flag(rt: &tokio::runtime::Runtime) -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let _guard = rt.enter();
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .context("installing the SIGTERM handler")?;
    rt.spawn(async move {
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
        flag.store(true, Ordering::SeqCst);
    });
    Ok(stop)
}
