//! The actor's end of the Zenoh transport: its session, the rollout and stats publishers, and the
//! [`WeightSource`] that gets the current weights at start and every newer version afterwards (a newer
//! version of the same learner epoch, or any version of a higher epoch, i.e. a restarted learner).
//!
//! Every weights payload passes the [`WeightGate`]: it must decode and validate, succeed the running
//! weights (epochs only move up; within an epoch a version at most a bounded step ahead) and load into
//! the model; only then does the actor's version advance. A forged or corrupted message (a version of
//! `u64::MAX`, a wrong shape) is counted and changes nothing, and a learner of a lower epoch (an old one
//! still running after a partition) is fenced off. The learner's pause flag ([`FlowSignal`]) is obeyed
//! only from heartbeats of the epoch whose weights the actor runs.
//!
//! Start-up order matters: the weights subscriber is declared before the first query, so a version
//! published while the query is in flight still arrives; the query (`omt/<run>/weights/latest`) is
//! retried with exponential backoff, so an actor started before the learner, or one whose learner
//! restarted, simply waits for it. The session's connect endpoints are retried by Zenoh in the background
//! (`exit_on_failure: false`), which is what lets an actor outlive a learner restart.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use omt_common::config::{Role, ZenohConfig};
use omt_common::wire::{
    keys, Codec, Message, Rollout, Sender, Stats, Succession, Weights, WeightsError, WireError,
};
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
/// configured, the large receive buffer, what its Zenoh config file adds (TLS); messages up to
/// `zenoh.max_message_bytes` are reassembled.
pub async fn open_session(z: &ZenohConfig) -> Result<Session, NetError> {
    open_session_receiving(z, z.max_message_bytes).await
}

/// [`open_session`] reassembling messages of at most `max_receive_bytes` (the run's weights,
/// `Limits::max_bytes`): a larger payload is dropped by Zenoh before it is buffered whole.
pub async fn open_session_receiving(z: &ZenohConfig, max_receive_bytes: u64) -> Result<Session, NetError> {
    open_role_session(z, Role::Actor, max_receive_bytes).await
}

/// Opens a session of `role` (an actor, or the host router of `omt-actor --host-router`) reassembling
/// messages of at most `max_receive_bytes`: its `config_file` with omt's settings merged on, checked by
/// Zenoh (unknown keys are errors).
pub async fn open_role_session(
    z: &ZenohConfig,
    role: Role,
    max_receive_bytes: u64,
) -> Result<Session, NetError> {
    let config = session_config(z, role, max_receive_bytes)?;
    zenoh::open(config).await.map_err(net_err(format!("opening the {} session", role.name())))
}

/// The Zenoh config of `role`'s session (every omt process, the learner's too), reassembling messages
/// of at most `max_receive_bytes`: its `config_file` with omt's settings merged on
/// ([`ZenohConfig::session_config`]), checked by Zenoh, which rejects keys it does not know. A failure
/// is [`NetError::Zenoh`], naming the file (or the generated settings) that Zenoh refused.
pub fn session_config(
    z: &ZenohConfig,
    role: Role,
    max_receive_bytes: u64,
) -> Result<zenoh::Config, NetError> {
    let json = z
        .session_config(role, max_receive_bytes)
        .map_err(|e| NetError::Zenoh { what: "reading the Zenoh config".into(), detail: e.to_string() })?;
    let file = &z.role(role).config_file;
    let what = if file.as_os_str().is_empty() {
        format!("session config {json}")
    } else {
        format!("zenoh config file {} (merged with omt's settings)", file.display())
    };
    zenoh::Config::from_json5(&json).map_err(net_err(what))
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

    /// A publisher of this actor's stats heartbeats (`omt/<run>/stats/<actor>`).
    pub async fn stats(session: &Session, codec: Codec, actor: u32) -> Result<MessagePublisher, NetError> {
        MessagePublisher::declare(session, codec.clone(), keys::stats(codec.run(), actor)).await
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

/// Loads weights into the actor's model; the [`WeightGate`] advances only when it succeeds.
pub type Loader<'a> = dyn FnMut(&Weights) -> Result<(), WeightsError> + 'a;

/// Versions a weights message may be ahead of the running one within an epoch, beyond
/// [`MAX_VERSIONS_PER_S`] for every second since the running weights were loaded. The learner publishes
/// one version per interval (`learner.publish_interval_ms`, at most one per update), so an honest
/// version is never further ahead, however long an actor was cut off; a forged one (`u64::MAX`) is.
pub const MAX_VERSION_STEP: u64 = 1 << 20;

/// Versions per second the step allowance grows by (more than any learner publishes).
pub const MAX_VERSIONS_PER_S: u64 = 1000;

/// Weight payloads a [`WeightGate`] refused, by why.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct GateCounts {
    /// Failed to decode or validate.
    pub invalid: u64,
    /// Of a lower learner epoch than the running weights (fenced off).
    pub older_epoch: u64,
    /// More versions ahead than allowed ([`MAX_VERSION_STEP`]).
    pub too_far_ahead: u64,
    /// Valid, but did not load into the model (another shape or set of variables).
    pub load_failed: u64,
}

impl GateCounts {
    /// All refused payloads.
    pub fn total(&self) -> u64 {
        self.invalid + self.older_epoch + self.too_far_ahead + self.load_failed
    }
}

/// The check every weights payload passes before an actor acts with it, whatever carried it: decode and
/// validate, succeed the running weights ([`Weights::succession`]: a higher epoch, or a higher version
/// of the same epoch at most a bounded step ahead), then load through the caller's [`Loader`]. The
/// running `(epoch, version)` advances only after a successful load, so weights that do not fit change
/// nothing and the next honest version is taken as if they had never come.
#[derive(Clone, Debug)]
pub struct WeightGate {
    codec: Codec,
    current: Option<(u64, u64)>,
    loaded_at: Instant,
    counts: GateCounts,
    /// The lower epoch refused last: an old learner republishes every second, warned about once.
    fenced: Option<u64>,
}

impl WeightGate {
    /// A gate for `codec`'s run that has loaded nothing yet.
    pub fn new(codec: Codec) -> WeightGate {
        WeightGate {
            codec,
            current: None,
            loaded_at: Instant::now(),
            counts: GateCounts::default(),
            fenced: None,
        }
    }

    /// `(epoch, version)` of the weights loaded last.
    pub fn current(&self) -> Option<(u64, u64)> {
        self.current
    }

    /// Weight payloads refused so far (each is logged).
    pub fn rejected(&self) -> u64 {
        self.counts.total()
    }

    /// Weight payloads refused so far, by why.
    pub fn counts(&self) -> GateCounts {
        self.counts
    }

    /// Versions ahead of the running one a message may be at `now`.
    fn max_step(&self, now: Instant) -> u64 {
        let secs = now.saturating_duration_since(self.loaded_at).as_secs();
        MAX_VERSION_STEP.saturating_add(secs.saturating_mul(MAX_VERSIONS_PER_S))
    }

    /// The weights in `payload`, loaded by `load`, when they are valid, succeed the running ones and load;
    /// `None` otherwise (counted, except weights that are simply not newer).
    pub fn accept(&mut self, payload: &[u8], load: &mut Loader<'_>) -> Option<Weights> {
        self.accept_at(payload, load, Instant::now())
    }

    /// [`WeightGate::accept`] at time `now` (the version step allowance grows with the time since the
    /// last load).
    pub fn accept_at(&mut self, payload: &[u8], load: &mut Loader<'_>, now: Instant) -> Option<Weights> {
        let w = match self.codec.decode::<Weights>(payload) {
            Ok(w) => w,
            Err(e) => {
                self.counts.invalid += 1;
                tracing::warn!("ignoring weights: {e}");
                return None;
            }
        };
        match w.succession(self.current, self.max_step(now)) {
            Succession::Newer => {}
            Succession::NotNewer => return None,
            Succession::OlderEpoch => {
                self.counts.older_epoch += 1;
                if self.fenced.replace(w.epoch) == Some(w.epoch) {
                    return None;
                }
                tracing::warn!(
                    "ignoring weights epoch {} version {}: this actor runs epoch {:?}, epochs only move up \
                     (fix: stop the old learner of this run id)",
                    w.epoch,
                    w.version,
                    self.current.map(|c| c.0)
                );
                return None;
            }
            Succession::TooFarAhead => {
                self.counts.too_far_ahead += 1;
                tracing::warn!(
                    "ignoring weights version {} of epoch {}: more than {} versions ahead of {:?} \
                     (a forged or corrupted message; check what else publishes on this run's keys)",
                    w.version,
                    w.epoch,
                    self.max_step(now),
                    self.current
                );
                return None;
            }
        }
        if let Err(e) = load(&w) {
            self.counts.load_failed += 1;
            tracing::warn!("ignoring weights epoch {} version {}: {e}", w.epoch, w.version);
            return None;
        }
        self.current = Some((w.epoch, w.version));
        self.loaded_at = now;
        Some(w)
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

    /// Version of the weights loaded last.
    pub fn version(&self) -> Option<u64> {
        self.gate.current().map(|(_, v)| v)
    }

    /// `(epoch, version)` of the weights loaded last.
    pub fn current(&self) -> Option<(u64, u64)> {
        self.gate.current()
    }

    /// Weight payloads refused (each is logged).
    pub fn rejected(&self) -> u64 {
        self.gate.rejected()
    }

    fn accept(&mut self, payload: &[u8], load: &mut Loader<'_>) -> Option<Weights> {
        self.gate.accept(payload, load)
    }

    /// Asks the learner's queryable for the latest weights, retrying with `backoff` for up to `give_up`,
    /// until weights that succeed the running ones load through `load`. A broadcast that arrives
    /// meanwhile counts too. Returns the weights loaded.
    pub async fn fetch_latest(
        &mut self,
        backoff: Backoff,
        give_up: Duration,
        load: &mut Loader<'_>,
    ) -> Result<Weights, NetError> {
        let key = keys::weights_latest(self.codec.run());
        let start = tokio::time::Instant::now();
        let mut wait = backoff.init;
        loop {
            if let Some(w) = self.try_newer(load) {
                return Ok(w);
            }
            match self.session.get(key.clone()).timeout(backoff.query_timeout).await {
                Ok(replies) => {
                    while let Ok(reply) = replies.recv_async().await {
                        match reply.result() {
                            Ok(sample) => {
                                if let Some(w) = self.accept(&sample.payload().to_bytes(), load) {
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

    /// Loads the newest broadcast that has already arrived, succeeds the running weights and loads
    /// through `load`, without waiting; older, invalid or unloadable payloads are skipped.
    pub fn try_newer(&mut self, load: &mut Loader<'_>) -> Option<Weights> {
        let mut arrived = Vec::new();
        while let Ok(Some(sample)) = self.sub.try_recv() {
            arrived.push(sample);
        }
        // Newest first: each payload is ~10 MB to decode and check, and an older one is only needed when
        // the newer ones are refused.
        arrived.iter().rev().find_map(|sample| self.accept(&sample.payload().to_bytes(), load))
    }

    /// Waits for the next broadcast that succeeds the running weights and loads through `load`.
    pub async fn next_newer(&mut self, load: &mut Loader<'_>) -> Option<Weights> {
        loop {
            let sample = self.sub.recv_async().await.ok()?;
            if let Some(w) = self.accept(&sample.payload().to_bytes(), load) {
                return Some(w);
            }
        }
    }
}

/// How long a learner's pause request holds without a newer heartbeat: a learner that died while asking
/// for a pause must not stall its actors for ever.
pub const PAUSE_HOLDS_FOR: Duration = Duration::from_secs(1);

/// The learner's flow-control flag as its heartbeats on `omt/<run>/heartbeat` carry it (`docs/protocol.md`),
/// taken only from heartbeats of the epoch whose weights the actor runs ([`FlowSignal::follow`]): a second
/// learner on the run id cannot pause actors that do not run its weights.
pub struct FlowSignal {
    _sub: Subscriber<()>,
    state: Arc<FlowState>,
}

/// What the heartbeat callback and the actor share.
#[derive(Default)]
struct FlowState {
    /// The epoch whose heartbeats count (0: none yet).
    epoch: AtomicU64,
    /// Epoch and pause flag of the latest heartbeat of the followed epoch, and when it came.
    latest: Mutex<Option<(u64, bool, Instant)>>,
    /// Learner heartbeats of another epoch, ignored.
    ignored: AtomicU64,
}

impl FlowSignal {
    /// Subscribes to the learner's heartbeats; invalid payloads, anything not sent as the learner's, and
    /// learner heartbeats of another epoch than the followed one are ignored.
    pub async fn declare(session: &Session, codec: Codec) -> Result<FlowSignal, NetError> {
        let key = keys::heartbeat(codec.run());
        let state = Arc::new(FlowState::default());
        let shared = state.clone();
        let sub = session
            .declare_subscriber(key.clone())
            .callback(move |sample: Sample| {
                let Ok(stats) = codec.decode::<Stats>(&sample.payload().to_bytes()) else { return };
                if stats.sender != Sender::Learner {
                    return;
                }
                if stats.epoch == shared.epoch.load(Ordering::SeqCst) {
                    let beat = Some((stats.epoch, stats.pause, Instant::now()));
                    *shared.latest.lock().unwrap_or_else(|p| p.into_inner()) = beat;
                } else {
                    shared.ignored.fetch_add(1, Ordering::SeqCst);
                }
            })
            .await
            .map_err(net_err(format!("subscribing to {key}")))?;
        Ok(FlowSignal { _sub: sub, state })
    }

    /// Obeys from now on the heartbeats of learner `epoch` (the epoch of the weights just loaded) only.
    pub fn follow(&self, epoch: u64) {
        self.state.epoch.store(epoch, Ordering::SeqCst);
    }

    /// Learner heartbeats ignored so far because they were of another epoch.
    pub fn ignored(&self) -> u64 {
        self.state.ignored.load(Ordering::SeqCst)
    }

    /// Whether the followed learner's latest heartbeat asks for a pause and is recent enough to hold.
    pub fn paused(&self) -> bool {
        let latest = *self.state.latest.lock().unwrap_or_else(|p| p.into_inner());
        let epoch = self.state.epoch.load(Ordering::SeqCst);
        latest.is_some_and(|(e, pause, at)| e == epoch && pause && at.elapsed() < PAUSE_HOLDS_FOR)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::wire::{Limits, NamedTensor};

    fn payload(codec: &Codec, epoch: u64, version: u64) -> Vec<u8> {
        let t = NamedTensor { name: "w".into(), shape: vec![2], data: vec![0.5, -0.5] };
        codec.encode(&Weights { epoch, version, tensors: vec![t] }).unwrap()
    }

    #[test]
    fn the_gate_advances_only_on_a_load_and_bounds_the_version_step() {
        let codec = Codec::new("gate", Limits::default()).unwrap();
        let mut gate = WeightGate::new(codec.clone());
        let t0 = Instant::now();
        let fits = &mut |_: &Weights| -> Result<(), WeightsError> { Ok(()) };
        let accept = |gate: &mut WeightGate, e, v, at, load: &mut Loader<'_>| {
            gate.accept_at(&payload(&codec, e, v), load, at).map(|w| (w.epoch, w.version))
        };
        assert_eq!(accept(&mut gate, 9, 1, t0, fits), Some((9, 1)));
        // Weights that do not load leave the gate where it was, and are counted.
        let refuse = &mut |w: &Weights| {
            Err(WeightsError::Mismatch { version: w.version, detail: "another shape".into() })
        };
        assert_eq!(accept(&mut gate, 9, 2, t0, refuse), None);
        assert_eq!(gate.current(), Some((9, 1)));
        // A version far ahead is refused now; the allowance grows by MAX_VERSIONS_PER_S a second, so an
        // actor cut off for long still takes the learner's current version.
        let far = 1 + MAX_VERSION_STEP + 10;
        assert_eq!(accept(&mut gate, 9, far, t0, fits), None);
        assert_eq!(accept(&mut gate, 9, u64::MAX, t0 + Duration::from_secs(3600), fits), None);
        assert_eq!(accept(&mut gate, 9, far, t0 + Duration::from_secs(1), fits), Some((9, far)));
        // Not newer: ignored, not counted. A lower epoch: fenced off, counted. A higher one: taken.
        assert_eq!(accept(&mut gate, 9, 5, t0, fits), None);
        assert_eq!(accept(&mut gate, 8, 1 << 40, t0, fits), None);
        assert_eq!(accept(&mut gate, 10, 0, t0, fits), Some((10, 0)));
        assert_eq!(gate.accept(b"garbage", fits), None);
        let counts = gate.counts();
        assert_eq!(
            counts,
            GateCounts { invalid: 1, older_epoch: 1, too_far_ahead: 2, load_failed: 1 },
            "{counts:?}"
        );
        assert_eq!(gate.rejected(), 5);
    }
}
