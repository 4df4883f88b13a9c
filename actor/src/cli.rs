//! The `omt-actor` command line.

use anyhow::Result;
use clap::Parser;

use crate::router::{self, RouterArgs};
use crate::worker::{self, ActorArgs};

// Public (its fields stay private): tests/docs.rs parses every documented `omt-actor` command with it.
/// omt's actor process: K environments and a local model copy, publishing rollouts to the learner.
#[derive(Parser, Debug)]
#[command(name = "omt-actor", version, about)]
pub struct Cli {
    #[command(flatten)]
    actor: ActorArgs,
    /// Run this host's Zenoh router instead of an actor: it listens on `zenoh.host_router.listen`
    /// (loopback, TLS with the host's certificate) for the host's actors and connects to the learner (`--connect`, default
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
            config: cli.actor.config,
            connect: cli.actor.connect,
            listen: cli.listen,
            zenoh_config: cli.actor.zenoh_config,
            insecure: cli.actor.insecure,
        });
    }
    worker::run(&cli.actor)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    #[test]
    fn the_command_line_fills_actor_args() {
        Cli::command().debug_assert();
        let a = Cli::try_parse_from([
            "omt-actor",
            "--config",
            "c.toml",
            "--connect",
            "tcp/h:1",
            "--max-steps",
            "9",
        ])
        .unwrap()
        .actor;
        assert_eq!(
            (a.actor_id, a.run_id, a.connect, a.max_steps, a.zenoh_config),
            (0, None, vec!["tcp/h:1".into()], Some(9), None)
        );
    }

    #[test]
    fn listen_goes_with_the_host_router_only() {
        let c = Cli::try_parse_from([
            "omt-actor",
            "--config",
            "c.toml",
            "--host-router",
            "--listen",
            "tcp/127.0.0.1:1",
            "--zenoh-config",
            "z.json5",
        ])
        .unwrap();
        assert!(c.host_router);
        assert_eq!(
            (c.listen, c.actor.zenoh_config),
            (vec!["tcp/127.0.0.1:1".to_owned()], Some("z.json5".into()))
        );
        assert!(Cli::try_parse_from(["omt-actor", "--config", "c.toml", "--listen", "tcp/h:1"]).is_err());
    }
}
