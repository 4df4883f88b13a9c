//! `omt-actor --host-router`: the per-host Zenoh router of an actor host.
//!
//! Every actor of a host connects to this one router on loopback, and the router alone connects to the
//! learner (over TLS with the host's certificate on a cluster). Zenoh routers forward a publication
//! once per link that has a matching subscriber, so the learner sends each weights version once to the
//! host and the router copies it to the host's actors on loopback: a host of 16 actors costs the
//! network one copy instead of 16 (`docs/cluster.md`). Its listener is the host's local gateway to the
//! run, so it demands the host's certificate on loopback too ([`crate::exposure`]), and the access
//! control of its Zenoh config (`deploy/cluster/make-certs.sh --host`) lets only the host's own actors
//! act through it, with an actor's rights, and only the learner publish weights and the heartbeat. The process holds no omt state; it routes until
//! SIGINT or SIGTERM, and Zenoh reconnects it to the learner by itself after a cut.

use std::future::IntoFuture;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{Context, Result};
use omt_common::config::{Config, Role};

use crate::net::open_role_session;

/// What one host router runs.
#[derive(Clone, Debug)]
pub struct RouterArgs {
    /// The run's config file (its `zenoh` section).
    pub config: PathBuf,
    /// Endpoints of the learner instead of `zenoh.host_router.connect`.
    pub connect: Vec<String>,
    /// Loopback endpoints for the host's actors instead of `zenoh.host_router.listen`.
    pub listen: Vec<String>,
    /// A Zenoh config file instead of `zenoh.host_router.config_file`.
    pub zenoh_config: Option<PathBuf>,
    /// Listen without TLS client certificates (with a warning; refused otherwise).
    pub insecure: bool,
}

/// The config of `args` with its endpoints and Zenoh file applied.
fn load_config(args: &RouterArgs) -> Result<Config> {
    let mut config = Config::load(&args.config)?;
    let r = &mut config.zenoh.host_router;
    if !args.connect.is_empty() {
        r.connect = args.connect.clone();
    }
    if !args.listen.is_empty() {
        r.listen = args.listen.clone();
    }
    if let Some(file) = &args.zenoh_config {
        r.config_file = file.clone();
    }
    Ok(config)
}

/// Runs the host router until SIGINT or SIGTERM.
pub fn run(args: &RouterArgs) -> Result<()> {
    let config = load_config(args)?;
    crate::exposure::check_listen_security(&config.zenoh, Role::HostRouter, args.insecure)?;
    let rt = omt_common::cli::small_runtime()?;
    let stop = omt_common::cli::stop_flag(&rt)?;
    // The router forwards both rollouts and weights and reassembles each on the way, so it takes the
    // largest message any process of the run may send: it holds no model to derive the run's own limits.
    let z = &config.zenoh;
    let session = rt.block_on(open_role_session(z, Role::HostRouter, z.max_message_bytes))?;
    let r = &config.zenoh.host_router;
    tracing::info!(
        "host router {} ({}) listening on {:?} for this host's actors, connecting to {:?}",
        session.zid(),
        r.mode.name(),
        r.listen,
        r.connect
    );
    while !stop.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(200));
    }
    rt.block_on(session.close().into_future())
        .map_err(|e| anyhow::anyhow!("{e}"))
        .context("closing the host router")?;
    tracing::info!("host router stopped");
    Ok(())
}
