//! The `omt-learner` command line.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use crate::train::{train, TrainArgs};

/// omt's learner process.
#[derive(Parser, Debug)]
#[command(name = "omt-learner", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train: receive rollouts, update, broadcast weights, write metrics and checkpoints into a run folder.
    Train(TrainCli),
    /// Plot a run folder's learning curves (success, SPL, return, length, losses) to a PNG.
    Plot(PlotCli),
}

#[derive(clap::Args, Debug)]
struct PlotCli {
    /// The run folder (holds episodes.jsonl and updates.jsonl).
    run_dir: PathBuf,
    /// Output PNG (default: `<run_dir>/curves.png`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes per moving average.
    #[arg(long, default_value_t = 200)]
    window: usize,
}

#[derive(clap::Args, Debug)]
struct TrainCli {
    /// The run's config file (TOML; config/default.toml lists every field).
    #[arg(long)]
    config: PathBuf,
    /// Spawn and supervise this many `omt-actor` processes on this machine.
    #[arg(long, default_value_t = 0)]
    local_actors: usize,
    /// Continue from the latest checkpoint of --run-dir (default: the newest run of this preset, model
    /// and seed under run.dir).
    #[arg(long)]
    resume: bool,
    /// The run folder (default: a new `{preset}__{model}__{seed}__{unix time}` under run.dir).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Stop after this many frames (environment steps) in this invocation.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    max_seconds: Option<f64>,
    /// Zenoh listen endpoint instead of zenoh.learner.listen, for example tcp/0.0.0.0:7447 (repeatable);
    /// port 0 picks a free port.
    #[arg(long)]
    listen: Vec<String>,
    /// libtorch CPU threads of the learner (one is fastest on a small shared machine).
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    match Cli::parse().command {
        Cmd::Train(t) => {
            let summary = train(&TrainArgs {
                config: t.config,
                local_actors: t.local_actors,
                resume: t.resume,
                run_dir: t.run_dir,
                max_frames: t.max_frames,
                max_seconds: t.max_seconds,
                listen: t.listen,
                threads: t.threads,
            })?;
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
        Cmd::Plot(p) => {
            let out = p.out.unwrap_or_else(|| p.run_dir.join("curves.png"));
            crate::plot::plot(&p.run_dir, &out, p.window)?;
            println!("wrote {}", out.display());
            Ok(())
        }
    }
}
