//! The `omt-actor` command line.

use anyhow::Result;
use clap::Parser;

/// omt's actor process.
#[derive(Parser, Debug)]
#[command(name = "omt-actor", version, about)]
struct Cli {}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    let _cli = Cli::parse();
    tracing::info!("omt-actor: nothing to run yet");
    Ok(())
}
