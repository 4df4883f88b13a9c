//! The `omt-actor` command line.

use std::path::PathBuf;

use anyhow::Result;
use clap::Parser;

use crate::router::{self, RouterArgs};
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
    /// A Zenoh config file (JSON5: TLS certificates, tuning) under omt's settings; default:
    /// `zenoh.actor.config_file` (`zenoh.host_router.config_file` with --host-router).
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Run this host's Zenoh router instead of an actor: it listens on `zenoh.host_router.listen`
    /// (loopback) for the host's actors and connects to the learner (`--connect`, default
    /// `zenoh.host_router.connect`), so each weights version crosses the network once per host.
    #[arg(long)]
    host_router: bool,
    /// With --host-router: endpoint to listen on instead of `zenoh.host_router.listen` (repeatable).
    #[arg(long, requires = "host_router")]
    listen: Vec<String>,
}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    let cli = Cli::parse();
    if cli.host_router {
        return router::run(&RouterArgs {
            config: cli.config,
            connect: cli.connect,
            listen: cli.listen,
            zenoh_config: cli.zenoh_config,
        });
    }
    worker::run(&ActorArgs {
        config: cli.config,
        actor_id: cli.actor_id,
        run_id: cli.run_id,
        connect: cli.connect,
        max_steps: cli.max_steps,
        zenoh_config: cli.zenoh_config,
    })
}
