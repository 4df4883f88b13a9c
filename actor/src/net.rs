//! The actor's end of the Zenoh transport: its session, the rollout and stats publishers, and the
//! [`WeightSource`] that gets the current weights at start and every newer version afterwards (a newer
//! version of the same learner epoch, or any version of a new epoch, i.e. a restarted learner).
//!
//! Start-up order matters: the weights subscriber is declared before the first query, so a version
//! published while the query is in flight still arrives; the query (`omt/<run>/weights/latest`) is
//! retried with exponential backoff, so an actor started before the learner, or one whose learner
//! restarted, simply waits for it. The session's connect endpoints are retried by Zenoh in the background
//! (`exit_on_failure: false`), which is what lets an actor outlive a learner restart.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use omt_common::config::{Role, ZenohConfig};
use omt_common::wire::{keys, Codec, Message, Rollout, Sender, Stats, Weights, WireError};
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::Session;

/// A Zenoh operation of the actor failed.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// Zenoh refused.
    #[error("zenoh: {what}: {detail} (fix: check the `zenoh` section of the config: endpoints, mode)")]
    Zenoh {
        /// What the actor was doing.
        what: String,
        /// Zenoh's message.
        detail: String,
    },
    /// No valid weights arrived in time.
    #[error("no weights from the learner on {key} within {waited:?} (fix: start omt-learner with the same run id, and check that zenoh.actor.connect reaches zenoh.learner.listen)")]
    NoWeights {
        /// The queried key.
        key: String,
        /// How long the actor tried.
        waited: Duration,
    },
    /// A message of ours failed validation (a bug in the actor).
    #[error("encoding a message: {0}")]
    Encode(#[from] WireError),
}

fn net_err(what: impl Into<String>) -> impl FnOnce(zenoh::Error) -> NetError {
    let what = what.into();
    move |e| NetError::Zenoh { what, detail: e.to_string() }
}

/// Opens the actor's session: its connect endpoints (retried in the background), multicast scouting as
/// configured, the large receive buffer for weights.
pub async fn open_session(z: &ZenohConfig) -> Result<Session, NetError> {
    let json = z.session_json(Role::Actor);
    let config = zenoh::Config::from_json5(&json).map_err(net_err(format!("session config {json}")))?;
    zenoh::open(config).await.map_err(net_err("opening the actor session"))
}

/// Publishes one kind of message on one key, with `Block` so that nothing is dropped under congestion
/// (the learner's inbox applies back-pressure instead).
pub struct MessagePublisher {
    publisher: Publisher<'static>,
    codec: Codec,
}

impl MessagePublisher {
    /// A publisher of this actor's rollouts (`omt/<run>/rollout/<actor>`).
    pub async fn rollouts(session: &Session, codec: Codec, actor: u32) -> Result<MessagePublisher, NetError> {
        MessagePublisher::declare(session, codec.clone(), keys::rollout(codec.run(), actor)).await
    }

    /// A publisher of stats heartbeats (`omt/<run>/stats`).
    pub async fn stats(session: &Session, codec: Codec) -> Result<MessagePublisher, NetError> {
        MessagePublisher::declare(session, codec.clone(), keys::stats(codec.run())).await
    }

    async fn declare(session: &Session, codec: Codec, key: String) -> Result<MessagePublisher, NetError> {
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(net_err(format!("declaring the publisher of {key}")))?;
        Ok(MessagePublisher { publisher, codec })
    }

    /// Validates, encodes and publishes `msg`; returns its size in bytes.
    pub async fn send<M: Message>(&self, msg: &M) -> Result<usize, NetError> {
        let bytes = self.codec.encode(msg)?;
        let len = bytes.len();
        self.publisher
            .put(bytes)
            .await
            .map_err(net_err(format!("publishing on {}", self.publisher.key_expr())))?;
        Ok(len)
    }

    /// Publishes a rollout.
    pub async fn send_rollout(&self, rollout: &Rollout) -> Result<usize, NetError> {
        self.send(rollout).await
    }

    /// Publishes a heartbeat.
    pub async fn send_stats(&self, stats: &Stats) -> Result<usize, NetError> {
        self.send(stats).await
    }
}

/// Retry policy of the start-up weights query.
#[derive(Clone, Copy, Debug)]
pub struct Backoff {
    /// First wait between two queries (doubles each time).
    pub init: Duration,
    /// Longest wait between two queries.
    pub max: Duration,
    /// Time one query may take.
    pub query_timeout: Duration,
}

/// The check every weights payload passes before an actor loads it, whatever carried it: decode and
/// validate, then take it only when it supersedes the weights handed out last (a newer version of the
/// same learner epoch, or any version of a new epoch).
#[derive(Clone, Debug)]
pub struct WeightGate {
    codec: Codec,
    current: Option<(u64, u64)>,
    rejected: u64,
}

impl WeightGate {
    /// A gate for `codec`'s run that has handed out nothing yet.
    pub fn new(codec: Codec) -> WeightGate {
        WeightGate { codec, current: None, rejected: 0 }
    }

    /// `(epoch, version)` of the weights handed out last.
    pub fn current(&self) -> Option<(u64, u64)> {
        self.current
    }

    /// Weight payloads that failed validation (each is logged).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// The weights in `payload` when they are valid and supersede the current ones.
    pub fn accept(&mut self, payload: &[u8]) -> Option<Weights> {
        match self.codec.decode::<Weights>(payload) {
            Ok(w) if w.supersedes(self.current) => {
                self.current = Some((w.epoch, w.version));
                Some(w)
            }
            Ok(_) => None,
            Err(e) => {
                self.rejected += 1;
                tracing::warn!("ignoring weights: {e}");
                None
            }
        }
    }
}

/// The current weights of a run: the latest at start by query, then each newer broadcast version.
pub struct WeightSource {
    session: Session,
    sub: Subscriber<RingChannelHandler<Sample>>,
    codec: Codec,
    gate: WeightGate,
}

impl WeightSource {
    /// Subscribes to `codec`'s run's weight broadcasts (before any query, so no version is missed).
    pub async fn declare(session: &Session, codec: Codec) -> Result<WeightSource, NetError> {
        let key = keys::weights(codec.run());
        // Only the newest version matters: a ring of two drops older ones instead of queueing ~10 MB
        // messages behind a slow actor.
        let sub = session
            .declare_subscriber(key.clone())
            .with(RingChannel::new(2))
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(WeightSource { session: session.clone(), sub, gate: WeightGate::new(codec.clone()), codec })
    }

    /// Version of the weights handed out last.
    pub fn version(&self) -> Option<u64> {
        self.gate.current().map(|(_, v)| v)
    }

    /// `(epoch, version)` of the weights handed out last.
    pub fn current(&self) -> Option<(u64, u64)> {
        self.gate.current()
    }

    /// Weight payloads that failed validation (each is logged).
    pub fn rejected(&self) -> u64 {
        self.gate.rejected()
    }

    fn accept(&mut self, payload: &[u8]) -> Option<Weights> {
        self.gate.accept(payload)
    }

    /// Asks the learner's queryable for the latest weights, retrying with `backoff` for up to `give_up`.
    /// A broadcast that arrives meanwhile counts too. Returns the weights (newer than any handed out).
    pub async fn fetch_latest(&mut self, backoff: Backoff, give_up: Duration) -> Result<Weights, NetError> {
        let key = keys::weights_latest(self.codec.run());
        let start = tokio::time::Instant::now();
        let mut wait = backoff.init;
        loop {
            if let Some(w) = self.try_newer() {
                return Ok(w);
            }
            match self.session.get(key.clone()).timeout(backoff.query_timeout).await {
                Ok(replies) => {
                    while let Ok(reply) = replies.recv_async().await {
                        match reply.result() {
                            Ok(sample) => {
                                if let Some(w) = self.accept(&sample.payload().to_bytes()) {
                                    return Ok(w);
                                }
                            }
                            Err(e) => tracing::debug!("weights query answered: {:?}", e.payload().to_bytes()),
                        }
                    }
                }
                Err(e) => tracing::debug!("weights query on {key} failed: {e}"),
            }
            if start.elapsed() + wait > give_up {
                return Err(NetError::NoWeights { key, waited: start.elapsed() });
            }
            tokio::time::sleep(wait).await;
            wait = (wait * 2).min(backoff.max);
        }
    }

    /// The newest valid broadcast that has already arrived and is newer than the current version, without
    /// waiting; older or invalid payloads are skipped.
    pub fn try_newer(&mut self) -> Option<Weights> {
        let mut arrived = Vec::new();
        while let Ok(Some(sample)) = self.sub.try_recv() {
            arrived.push(sample);
        }
        // Newest first: each payload is ~10 MB to decode and check, and an older one is only needed when
        // the newer ones are invalid.
        arrived.iter().rev().find_map(|sample| self.accept(&sample.payload().to_bytes()))
    }

    /// Waits for the next broadcast newer than the current version.
    pub async fn next_newer(&mut self) -> Option<Weights> {
        loop {
            let sample = self.sub.recv_async().await.ok()?;
            if let Some(w) = self.accept(&sample.payload().to_bytes()) {
                return Some(w);
            }
        }
    }
}

/// How long a learner's pause request holds without a newer heartbeat: a learner that died while asking
/// for a pause must not stall its actors for ever.
pub const PAUSE_HOLDS_FOR: Duration = Duration::from_secs(1);

/// The learner's flow-control flag as its heartbeats on `omt/<run>/stats` carry it (`docs/protocol.md`).
pub struct FlowSignal {
    _sub: Subscriber<()>,
    latest: Arc<Mutex<Option<(bool, Instant)>>>,
}

impl FlowSignal {
    /// Subscribes to the run's heartbeats; actors' heartbeats and invalid payloads are ignored.
    pub async fn declare(session: &Session, codec: Codec) -> Result<FlowSignal, NetError> {
        let key = keys::stats(codec.run());
        let latest = Arc::new(Mutex::new(None));
        let slot = latest.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample: Sample| {
                if let Ok(stats) = codec.decode::<Stats>(&sample.payload().to_bytes()) {
                    if stats.sender == Sender::Learner {
                        *slot.lock().unwrap_or_else(|p| p.into_inner()) = Some((stats.pause, Instant::now()));
                    }
                }
            })
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(FlowSignal { _sub: sub, latest })
    }

    /// Whether the learner's latest heartbeat asks for a pause and is recent enough to hold.
    pub fn paused(&self) -> bool {
        let latest = *self.latest.lock().unwrap_or_else(|p| p.into_inner());
        latest.is_some_and(|(pause, at)| pause && at.elapsed() < PAUSE_HOLDS_FOR)
    }
}
