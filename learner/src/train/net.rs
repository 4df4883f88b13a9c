//! The learner's end of the Zenoh transport: opening its session from the typed config, and the inbox
//! that receives every actor's rollout payloads.
//!
//! The session settings come from `omt_common::config::ZenohConfig::session_json`, so the actor and
//! the learner open sessions the same way without sharing code that knows Zenoh (omt-common has no
//! Zenoh dependency); what is left here is one `zenoh::open` call. Payloads are handed on as raw bytes:
//! decoding, validation and counting happen in [`crate::train::accounting`], in one place.

use omt_common::config::{Role, ZenohConfig};
use omt_common::wire::keys;
use zenoh::handlers::{FifoChannel, FifoChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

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

/// Opens the learner's session: its listen endpoints, multicast scouting as configured, the large
/// receive buffer; messages up to `zenoh.max_message_bytes` are reassembled.
pub async fn open_session(z: &ZenohConfig) -> Result<Session, NetError> {
    open_session_receiving(z, z.max_message_bytes).await
}

/// [`open_session`] reassembling messages of at most `max_receive_bytes` (the run's largest rollouts,
/// `Limits::max_bytes`): a larger payload is dropped by Zenoh before it is buffered whole.
pub async fn open_session_receiving(z: &ZenohConfig, max_receive_bytes: u64) -> Result<Session, NetError> {
    let json = z.session_json(Role::Learner, max_receive_bytes);
    let config = zenoh::Config::from_json5(&json).map_err(net_err(format!("session config {json}")))?;
    zenoh::open(config).await.map_err(net_err("opening the learner session"))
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

    /// The next payload; `None` once the session is closed.
    pub async fn recv(&self) -> Option<Vec<u8>> {
        self.sub.recv_async().await.ok().map(|s| s.payload().to_bytes().into_owned())
    }

    /// A payload that has already arrived, without waiting.
    pub fn try_recv(&self) -> Option<Vec<u8>> {
        self.sub.try_recv().ok().flatten().map(|s| s.payload().to_bytes().into_owned())
    }
}
