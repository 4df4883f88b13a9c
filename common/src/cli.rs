//! Start-up shared by the omt binaries: one tracing initialisation and one way to report failure.
//!
//! Each `main.rs` is `omt_common::cli::main(run)`: tracing is filtered by `RUST_LOG` (default
//! `info`), and an error is printed with its whole cause chain before a non-zero exit. The one
//! progress bar style of the long-running commands ([`terminal_bar`]) lives here too, so that training
//! and evaluation draw it without depending on each other.

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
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

/// Lets glibc keep up to `OMT_MALLOC_KEEP_MB` megabytes (default `default_mb`) of freed heap memory for
/// reuse, and serve blocks up to 32 MiB (glibc's largest mmap threshold) from the heap instead of
/// mappings of their own. omt's processes free and allocate the same large buffers again and again: an
/// actor decodes every weight version (about 10 MB for OMT, five times a second), `omt-sim build`'s
/// encoder allocates activations of up to 22 MB per layer for every batch; with glibc's thresholds each
/// free handed the pages back and each allocation faulted them in and zeroed them again (a
/// consume-only quick actor: 6,300 page faults per weight version against 1,200,
/// docs/experiments/actor-weights.md; a room build: a fifth of its CPU time in page faults,
/// docs/experiments/room-build.md). The periodic trim ([`trim_malloc_periodically`]) still returns
/// what stays free. 0 keeps glibc's own thresholds.
pub fn keep_freed_heap(default_mb: usize) {
    let (mb, warning) = keep_megabytes(std::env::var("OMT_MALLOC_KEEP_MB").ok().as_deref(), default_mb);
    if let Some(w) = warning {
        eprintln!("warning: {w}");
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if mb > 0 {
        let bytes = i32::try_from(mb.saturating_mul(1 << 20)).unwrap_or(i32::MAX);
        // SAFETY: mallopt only sets malloc parameters; glibc serialises it with allocation.
        let ok = unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, bytes.min(32 << 20)) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, bytes) == 1
        };
        if !ok {
            eprintln!(
                "warning: mallopt(M_MMAP_THRESHOLD / M_TRIM_THRESHOLD) failed; glibc's thresholds apply"
            );
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = mb;
}

/// The megabytes `OMT_MALLOC_KEEP_MB` gives (`None`: unset, then `default_mb`), and the warning a bad
/// value earns.
fn keep_megabytes(value: Option<&str>, default_mb: usize) -> (usize, Option<String>) {
    match value.map(|v| (v, v.trim().parse::<usize>())) {
        None => (default_mb, None),
        Some((_, Ok(mb))) => (mb, None),
        Some((v, _)) => (
            default_mb,
            Some(format!(
                "OMT_MALLOC_KEEP_MB={v:?} is not a whole number of megabytes (fix: 0 or more, 0 = glibc's thresholds); using {default_mb}"
            )),
        ),
    }
}

/// Seconds between two returns of free heap memory to the system ([`trim_malloc_periodically`]) unless
/// `OMT_MALLOC_TRIM_S` says otherwise (0 = never).
pub const MALLOC_TRIM_S: f64 = 10.0;

/// Starts a thread that calls glibc's `malloc_trim(0)` every `OMT_MALLOC_TRIM_S` seconds (default
/// [`MALLOC_TRIM_S`]; 0 turns it off): free pages anywhere in malloc's heaps go back to the system.
/// Without it, memory a burst freed (a backlog of rollouts, an actor session's buffers) stays
/// resident wherever it sits between live blocks, and the learner's RSS wandered by 20-40 MiB and
/// stepped up at actor restarts in the hour's soak beside other work (docs/reliability.md). A trim
/// takes a few milliseconds; the pages it returns are faulted in again only if they are used.
pub fn trim_malloc_periodically() {
    let (every, warning) = trim_interval(std::env::var("OMT_MALLOC_TRIM_S").ok().as_deref());
    if let Some(w) = warning {
        eprintln!("warning: {w}");
    }
    if every > 0.0 {
        if let Err(e) = spawn_malloc_trim(every) {
            eprintln!("warning: no malloc-trim thread ({e}); freed heap memory stays resident");
        }
    }
}

/// The trim interval `OMT_MALLOC_TRIM_S` gives (`None`: unset), and the warning a bad value earns.
fn trim_interval(value: Option<&str>) -> (f64, Option<String>) {
    match value.map(|v| (v, v.trim().parse::<f64>())) {
        None => (MALLOC_TRIM_S, None),
        Some((_, Ok(s))) if s.is_finite() && s >= 0.0 => (s, None),
        Some((v, _)) => (
            MALLOC_TRIM_S,
            Some(format!(
                "OMT_MALLOC_TRIM_S={v:?} is not a number of seconds (fix: 0 or more, 0 = off); using {MALLOC_TRIM_S}"
            )),
        ),
    }
}

/// The `malloc-trim` thread: `malloc_trim(0)` every `every` seconds (glibc only; elsewhere nothing).
fn spawn_malloc_trim(every: f64) -> std::io::Result<()> {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    std::thread::Builder::new().name("malloc-trim".into()).spawn(move || loop {
        std::thread::sleep(std::time::Duration::from_secs_f64(every));
        // SAFETY: malloc_trim only returns free memory to the system; glibc makes it thread-safe.
        unsafe { libc::malloc_trim(0) };
    })?;
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    let _ = every;
    Ok(())
}

/// Runs a binary's `run` and maps its result to an exit code, printing `error: a: b: c` on failure.
pub fn main(run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    limit_malloc_arenas();
    trim_malloc_periodically();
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

/// Lowers this process's scheduling priority to `nice` (0 leaves it; `what` names the setting in the
/// log). A failure only warns: the process works at any priority.
pub fn set_niceness(nice: i32, what: &str) {
    if nice == 0 {
        return;
    }
    // SAFETY: setpriority(2) with PRIO_PROCESS and who = 0 changes only this process's niceness; it
    // reads no memory of ours.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS as _, 0, nice) };
    if rc == 0 {
        tracing::debug!("niceness {nice} ({what})");
    } else {
        tracing::warn!("setting niceness {nice} ({what}): {}", std::io::Error::last_os_error());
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

/// A progress bar drawn with `template` when stderr is a terminal, else a hidden one (the caller then
/// logs a line now and then): the one bar style of `omt-learner train`, `eval` and `oracle`.
pub fn terminal_bar(len: u64, template: &str) -> ProgressBar {
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len);
    bar.set_style(ProgressStyle::with_template(template).unwrap_or_else(|_| ProgressStyle::default_bar()));
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kept_megabytes_read_a_whole_number_and_name_a_bad_value() {
        assert_eq!(keep_megabytes(None, 256), (256, None));
        assert_eq!(keep_megabytes(Some("0"), 256), (0, None));
        assert_eq!(keep_megabytes(Some(" 64 "), 256), (64, None));
        for bad in ["-1", "1.5", "lots"] {
            let (mb, warning) = keep_megabytes(Some(bad), 256);
            assert_eq!(mb, 256, "{bad}");
            let w = warning.expect("a bad value is named");
            assert!(w.contains("OMT_MALLOC_KEEP_MB") && w.contains("fix:"), "{w}");
        }
    }

    #[test]
    fn the_trim_interval_reads_seconds_and_names_a_bad_value() {
        assert_eq!(trim_interval(None), (MALLOC_TRIM_S, None));
        assert_eq!(trim_interval(Some("0")), (0.0, None));
        assert_eq!(trim_interval(Some(" 2.5 ")), (2.5, None));
        for bad in ["-1", "ten", "inf", ""] {
            let (every, warning) = trim_interval(Some(bad));
            assert_eq!(every, MALLOC_TRIM_S, "{bad:?}");
            assert!(warning.is_some_and(|w| w.contains("OMT_MALLOC_TRIM_S") && w.contains("fix")), "{bad:?}");
        }
    }

    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn the_trim_thread_runs_under_its_name() {
        let threads = || -> Vec<String> {
            std::fs::read_dir("/proc/self/task")
                .map(|d| {
                    d.flatten().filter_map(|t| std::fs::read_to_string(t.path().join("comm")).ok()).collect()
                })
                .unwrap_or_default()
        };
        let before = threads().iter().filter(|c| c.trim() == "malloc-trim").count();
        spawn_malloc_trim(0.01).expect("a thread starts");
        std::thread::sleep(std::time::Duration::from_millis(50));
        let after = threads().iter().filter(|c| c.trim() == "malloc-trim").count();
        assert_eq!(after, before + 1);
    }
}
