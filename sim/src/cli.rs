//! The `omt-sim` command line.

use anyhow::Result;
use clap::{Parser, Subcommand};

/// omt's indoor simulator: rooms, views, maps and per-room datasets.
#[derive(Parser, Debug)]
#[command(name = "omt-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the object vocabulary and the paper's targets per room type.
    Objects,
}

/// Parses the command line and runs the chosen subcommand.
pub fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Objects => {
            for ty in omt_common::objects::RoomType::ALL {
                println!("{}: {}", ty.name(), ty.targets().join(", "));
            }
            Ok(())
        }
    }
}
