//! The `omt-actor` command line.

use anyhow::Result;
use clap::Parser;

use crate::worker::{self, ActorArgs};

/// omt's actor process: K environments and a local model copy, publishing rollouts to the learner.
#[derive(Parser, Debug)]
#[command(name = "omt-actor", version, about)]
struct Cli {
    #[command(flatten)]
    actor: ActorArgs,
}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    worker::run(&Cli::parse().actor)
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
            (a.actor_id, a.run_id, a.connect, a.max_steps),
            (0, None, vec!["tcp/h:1".into()], Some(9))
        );
    }
}
