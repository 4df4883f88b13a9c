//! The `omt-actor` command line.

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;

use crate::worker::{self, ActorArgs};

/// omt's actor process: K environments and a local model copy, publishing rollouts to the learner.
#[derive(Parser, Debug)]
#[command(name = "omt-actor", version, about)]
struct Cli {
    /// The run's config file (the same one the learner reads).
    #[arg(long)]
    config: PathBuf,
    /// This actor's id: its rollout key and part of its environment seed.
    #[arg(long, default_value_t = 0)]
    actor_id: u32,
    /// Run id (the learner logs it; by default its run folder's name); default: `run.id` of the config.
    #[arg(long)]
    run_id: Option<String>,
    /// Zenoh endpoint of the learner, for example tcp/10.0.0.1:7447 (repeatable); default:
    /// `zenoh.actor.connect` of the config.
    #[arg(long)]
    connect: Vec<String>,
    /// Stop after this many environment steps (all environments together); default: run until SIGINT or
    /// SIGTERM.
    #[arg(long)]
    max_steps: Option<u64>,
    /// How many times this actor id was started before under the same learner (`omt-learner train
    /// --local-actors` passes its restarts); part of the environment seed.
    #[arg(long, default_value_t = 0)]
    incarnation: u32,
}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    let cli = Cli::parse();
    worker::run(&ActorArgs {
        config: cli.config,
        actor_id: cli.actor_id,
        run_id: cli.run_id,
        connect: cli.connect,
        max_steps: cli.max_steps,
        incarnation: cli.incarnation,
    })
}
