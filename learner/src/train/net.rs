//! The learner's end of the Zenoh transport: opening its session from the typed config, the inbox
//! that receives every actor's rollout payloads, and the actors' heartbeats.
//!
//! The session config is the actors' (`omt_actor::net::session_config`, from
//! `omt_common::config::ZenohConfig::session_config`), so every process opens its session the same
//! way; what is left here is one `zenoh::open` call. Payloads are handed on as raw bytes:
//! decoding, validation and counting happen in [`crate::train::accounting`], in one place.

use std::sync::{Arc, Mutex};

use omt_common::config::{Role, ZenohConfig};
use omt_common::wire::{keys, Codec, Sender, Stats};
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

use crate::train::accounting::{ActorReports, ActorTotals};
use crate::train::identity::Origin;
use crate::train::liveness::Heard;

/// A Zenoh operation of the learner failed.
#[derive(Debug, thiserror::Error)]
#[error(
    "zenoh: {what}: {detail} (fix: check the `zenoh` section of the config: endpoints, ports in use, mode)"
)]
pub struct NetError {
    /// What the learner was doing.
    pub what: String,
    /// Zenoh's message.
    pub detail: String,
}

/// Maps a Zenoh error to a [`NetError`] that says what was being done.
pub fn net_err(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let what = what.into();
    move |e| NetError { what, detail: e.to_string() }
}

/// The Zenoh config of `role`'s session, reassembling messages of at most `max_receive_bytes`: the one
/// the actors build ([`omt_actor::net::session_config`]: the role's `config_file` with omt's settings
/// merged on, checked by Zenoh), its failure as the learner's [`NetError`].
pub fn session_config(
    z: &ZenohConfig,
    role: Role,
    max_receive_bytes: u64,
) -> Result<zenoh::Config, NetError> {
    omt_actor::net::session_config(z, role, max_receive_bytes).map_err(from_actor)
}

/// An error of the actors' Zenoh code (which the learner shares) as the learner's [`NetError`].
fn from_actor(e: omt_actor::net::NetError) -> NetError {
    match e {
        omt_actor::net::NetError::Zenoh { what, detail } => NetError { what, detail },
        other => NetError { what: "building the Zenoh config".into(), detail: other.to_string() },
    }
}

/// Opens the learner's session: its listen endpoints, multicast scouting as configured, the large
/// receive buffer, what its Zenoh config file adds (TLS, access control); messages up to
/// `zenoh.max_message_bytes` are reassembled.
pub async fn open_session(z: &ZenohConfig) -> Result<Session, NetError> {
    open_session_receiving(z, z.max_message_bytes).await
}

/// [`open_session`] reassembling messages of at most `max_receive_bytes` (the run's largest rollouts,
/// `Limits::max_bytes`): a larger payload is dropped by Zenoh before it is buffered whole.
pub async fn open_session_receiving(z: &ZenohConfig, max_receive_bytes: u64) -> Result<Session, NetError> {
    let config = session_config(z, Role::Learner, max_receive_bytes)?;
    zenoh::open(config).await.map_err(net_err("opening the learner session"))
}

/// Refuses a learner that would listen on a non-loopback address without TLS client certificates, or
/// warns under `insecure` (`--insecure`): the check every listening omt process makes
/// ([`omt_actor::exposure::check_listen_security`]).
pub fn check_listen_security(z: &ZenohConfig, insecure: bool) -> Result<(), NetError> {
    omt_actor::exposure::check_listen_security(z, Role::Learner, insecure).map_err(from_actor)
}

/// A received sample's payload and the actor id its key names.
fn received(s: &Sample) -> (Origin, Vec<u8>) {
    (Origin::Key(keys::actor_of(s.key_expr().as_str())), s.payload().to_bytes().into_owned())
}

/// Receives the rollout payloads of every actor of a run (`omt/<run>/rollout/*`).
pub struct RolloutInbox {
    sub: Subscriber<FifoChannelHandler<Sample>>,
}

impl RolloutInbox {
    /// Subscribes to run `run`'s rollouts, buffering up to `capacity` payloads; when full, Zenoh holds
    /// further deliveries back rather than dropping them (actors publish with `Block`).
    pub async fn declare(session: &Session, run: &str, capacity: usize) -> Result<RolloutInbox, NetError> {
        let key = keys::rollouts(run);
        let sub = session
            .declare_subscriber(&key)
            .with(FifoChannel::new(capacity.max(1)))
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(RolloutInbox { sub })
    }

    /// The next payload, with the key it came on; `None` once the session is closed.
    pub async fn recv(&self) -> Option<(Origin, Vec<u8>)> {
        self.sub.recv_async().await.ok().map(|s| received(&s))
    }

    /// A payload that has already arrived, without waiting.
    pub fn try_recv(&self) -> Option<(Origin, Vec<u8>)> {
        self.sub.try_recv().ok().flatten().map(|s| received(&s))
    }
}

/// The actors' heartbeats (`omt/<run>/stats`), folded into [`ActorReports`] as they arrive; payloads
/// that do not decode as a heartbeat of this run are ignored (they are reports, not rollouts).
pub struct ActorStatsInbox {
    _sub: Subscriber<()>,
    reports: Arc<Mutex<ActorReports>>,
}

impl ActorStatsInbox {
    /// Subscribes to the heartbeats of `codec`'s run; each actor heartbeat is a sign of life in `heard`.
    pub async fn declare(
        session: &Session,
        codec: Codec,
        heard: Arc<Heard>,
    ) -> Result<ActorStatsInbox, NetError> {
        let key = keys::all_stats(codec.run());
        let reports = Arc::new(Mutex::new(ActorReports::default()));
        let shared = reports.clone();
        let sub = session
            .declare_subscriber(&key)
            .callback(move |sample: Sample| {
                if let Ok(stats) = codec.decode::<Stats>(&sample.payload().to_bytes()) {
                    if matches!(stats.sender, Sender::Actor(_)) {
                        heard.hear();
                    }
                    let key_actor = keys::actor_of(sample.key_expr().as_str());
                    shared.lock().unwrap_or_else(|p| p.into_inner()).record(key_actor, &stats);
                }
            })
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(ActorStatsInbox { _sub: sub, reports })
    }

    /// The actors' totals heard so far.
    pub fn totals(&self) -> ActorTotals {
        self.reports.lock().unwrap_or_else(|p| p.into_inner()).totals()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Zenoh's config rejects fields it does not know; the error names our file and Zenoh's key.
    #[test]
    fn unknown_zenoh_keys_fail_with_the_file_and_the_key() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner-zenoh.json5");
        std::fs::write(&path, "{ transport: { link: { tls: { root_ca_certificat: \"ca.pem\" } } } }")
            .unwrap();
        let mut z = ZenohConfig::default();
        z.learner.config_file = path;
        let e = session_config(&z, Role::Learner, z.max_message_bytes).unwrap_err().to_string();
        assert!(e.contains("learner-zenoh.json5") && e.contains("root_ca_certificat"), "{e}");
        std::fs::write(&z.learner.config_file, "{ acces_control: { enabled: true } }").unwrap();
        let e = session_config(&z, Role::Learner, z.max_message_bytes).unwrap_err().to_string();
        assert!(e.contains("learner-zenoh.json5") && e.contains("acces_control"), "{e}");
        // A known key with omt's settings merged on is a valid Zenoh config.
        std::fs::write(&z.learner.config_file, "{ transport: { link: { tx: { lease: 10000 } } } }").unwrap();
        let config = session_config(&z, Role::Learner, z.max_message_bytes).unwrap();
        assert_eq!(config.get_json("transport/link/tx/lease").unwrap(), "10000");
        assert_eq!(config.get_json("mode").unwrap(), "\"router\"");
    }
}
