//! The `omt-learner` command line.

use anyhow::Result;
use clap::Parser;

/// omt's learner process.
#[derive(Parser, Debug)]
#[command(name = "omt-learner", version, about)]
struct Cli {}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    let _cli = Cli::parse();
    tracing::info!("omt-learner: nothing to run yet");
    Ok(())
}
