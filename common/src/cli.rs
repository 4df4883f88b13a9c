//! Start-up shared by the omt binaries: one tracing initialisation and one way to report failure.
//!
//! Each `main.rs` is `omt_common::cli::main(run)`: tracing is filtered by `RUST_LOG` (default
//! `info`), and an error is printed with its whole cause chain before a non-zero exit.

use std::process::ExitCode;

/// Initialises tracing once for this process; `RUST_LOG` filters it (default `info`).
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A second initialisation (for example a test calling `run` twice) keeps the first subscriber.
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}

/// Runs a binary's `run` and maps its result to an exit code, printing `error: a: b: c` on failure.
pub fn main(run: impl FnOnce() -> anyhow::Result<()>) -> ExitCode {
    init_tracing();
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
