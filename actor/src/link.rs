//! Where an actor's rollouts go and where its weights come from: the [`Link`] that the actor loop
//! ([`crate::worker::Actor`]) talks to, so that the loop is the same over Zenoh and in one process.
//!
//! [`ZenohLink`] is the actor process's end of the wire: rollouts and heartbeats published with `Block`,
//! the latest weights by query at start and every newer broadcast after, the learner's pause flag (of the
//! epoch whose weights the actor runs). Weights reach the actor only through a [`Loader`]: the link hands
//! each candidate to it and counts the actor's version as advanced only when it loaded.
//! [`SerialLink`] is the in-process channel of the learner's serial mode (`omt-learner train --serial`):
//! it carries the same encoded wire messages, only through a channel instead of Zenoh. A serial actor's
//! rollouts are encoded and validated as they are before a Zenoh publication (and decoded by the
//! learner's admission gate), and its weights pass the same [`WeightGate`] as a broadcast.

use std::future::IntoFuture;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{Context, Result};
use omt_common::config::Config;
use omt_common::wire::{Codec, Kind, Rollout, Stats, Weights};

use crate::net::{
    open_session_receiving, Backoff, FlowSignal, Loader, MessagePublisher, WeightGate, WeightSource,
};

/// An actor's transport: rollouts out, weights in, and the learner's pause flag.
pub trait Link {
    /// Waits for the first weights that load through `load`; `None` when `stop` was set first.
    fn first_weights(&mut self, stop: &AtomicBool, load: &mut Loader<'_>) -> Result<Option<Weights>>;
    /// Loads, without waiting, the newest weights that arrived, succeed the running ones and load through
    /// `load`; returns them.
    fn newer_weights(&mut self, load: &mut Loader<'_>) -> Option<Weights>;
    /// Whether the learner whose weights the actor runs asks its actors to pause now.
    fn paused(&self) -> bool;
    /// Encodes and sends `rollout`; its size in bytes, or `None` when it was lost (logged).
    fn send_rollout(&mut self, rollout: &Rollout, stop: &AtomicBool) -> Option<usize>;
    /// Sends a heartbeat; a failure is only logged (the next one follows).
    fn send_stats(&mut self, stats: &Stats);
    /// Weight payloads refused so far (invalid, fenced off, too far ahead, or not loadable).
    fn weights_rejected(&self) -> u64;
    /// Closes the link at the end of the actor.
    fn close(self)
    where
        Self: Sized;
}

/// The actor process's Zenoh session with its publishers, weight source and flow signal, and the small
/// Tokio runtime they live on (the actor loop itself is synchronous: each operation is one `block_on`).
pub struct ZenohLink {
    rt: tokio::runtime::Runtime,
    session: zenoh::Session,
    source: WeightSource,
    publisher: MessagePublisher,
    stats_pub: MessagePublisher,
    flow: FlowSignal,
    backoff: Backoff,
}

impl ZenohLink {
    /// Opens the session of actor `actor` on `rt` as `config.zenoh` says, and declares everything the actor
    /// uses (the weights subscriber before any query, so no version is missed).
    pub fn open(rt: tokio::runtime::Runtime, config: &Config, codec: Codec, actor: u32) -> Result<ZenohLink> {
        // Weights are the largest message an actor receives.
        let receive = codec.limits().max_bytes(Kind::Weights).max(codec.limits().max_bytes(Kind::Stats))
            + omt_common::wire::TRANSPORT_MARGIN;
        let session = rt.block_on(open_session_receiving(&config.zenoh, receive))?;
        let source = rt.block_on(WeightSource::declare(&session, codec.clone()))?;
        let publisher = rt.block_on(MessagePublisher::rollouts(&session, codec.clone(), actor))?;
        let stats_pub = rt.block_on(MessagePublisher::stats(&session, codec.clone(), actor))?;
        let flow = rt.block_on(FlowSignal::declare(&session, codec))?;
        let backoff = Backoff {
            init: Duration::from_millis(config.actor.weights_retry_init_ms),
            max: Duration::from_millis(config.actor.weights_retry_max_ms),
            query_timeout: Duration::from_millis(config.actor.weights_query_timeout_ms),
        };
        Ok(ZenohLink { rt, session, source, publisher, stats_pub, flow, backoff })
    }
}

impl Link for ZenohLink {
    fn first_weights(&mut self, stop: &AtomicBool, load: &mut Loader<'_>) -> Result<Option<Weights>> {
        loop {
            if stop.load(Ordering::SeqCst) {
                return Ok(None);
            }
            // Short rounds, so that a signal while no learner answers still ends the actor promptly.
            match self.rt.block_on(self.source.fetch_latest(self.backoff, Duration::from_secs(3), load)) {
                Ok(w) => {
                    self.flow.follow(w.epoch);
                    return Ok(Some(w));
                }
                Err(e) => tracing::warn!("{e}; still trying"),
            }
        }
    }

    fn newer_weights(&mut self, load: &mut Loader<'_>) -> Option<Weights> {
        let w = self.source.try_newer(load)?;
        self.flow.follow(w.epoch);
        Some(w)
    }

    fn paused(&self) -> bool {
        self.flow.paused()
    }

    /// Retries a failed publication a few times: a learner that restarts leaves the session briefly
    /// without a route.
    fn send_rollout(&mut self, rollout: &Rollout, stop: &AtomicBool) -> Option<usize> {
        let mut wait = Duration::from_millis(100);
        for attempt in 1..=5 {
            match self.rt.block_on(self.publisher.send_rollout(rollout)) {
                Ok(bytes) => return Some(bytes),
                Err(e) => {
                    tracing::warn!("publishing a rollout (attempt {attempt} of 5): {e}");
                    if stop.load(Ordering::SeqCst) {
                        return None;
                    }
                    std::thread::sleep(wait);
                    wait *= 2;
                }
            }
        }
        None
    }

    fn send_stats(&mut self, stats: &Stats) {
        if let Err(e) = self.rt.block_on(self.stats_pub.send_stats(stats)) {
            tracing::warn!("publishing stats: {e}");
        }
    }

    fn weights_rejected(&self) -> u64 {
        self.source.rejected()
    }

    fn close(self) {
        let ZenohLink { rt, session, source, publisher, stats_pub, flow, .. } = self;
        drop(publisher);
        drop(stats_pub);
        drop(flow);
        drop(source);
        if let Err(e) = rt.block_on(session.close().into_future()) {
            tracing::debug!("closing the session: {e}");
        }
    }
}

/// The newest encoded weights the learner handed to a serial actor (older ones are replaced, as a
/// subscriber's ring drops them).
type WeightSlot = Arc<Mutex<Option<Vec<u8>>>>;

fn take(slot: &WeightSlot) -> Option<Vec<u8>> {
    // A panic elsewhere leaves the bytes whole.
    slot.lock().unwrap_or_else(|p| p.into_inner()).take()
}

/// The actor's end of serial mode's in-process channel (see the module docs); made by [`serial_pair`].
pub struct SerialLink {
    codec: Codec,
    rollouts: mpsc::Sender<Vec<u8>>,
    weights: WeightSlot,
    gate: WeightGate,
}

/// The learner's end of serial mode's channel: encoded rollouts in, encoded weights out.
pub struct SerialPeer {
    rollouts: mpsc::Receiver<Vec<u8>>,
    weights: WeightSlot,
}

/// A connected pair of serial-mode ends for `codec`'s run.
pub fn serial_pair(codec: Codec) -> (SerialLink, SerialPeer) {
    let (tx, rx) = mpsc::channel();
    let weights = WeightSlot::default();
    let gate = WeightGate::new(codec.clone());
    (SerialLink { codec, rollouts: tx, weights: weights.clone(), gate }, SerialPeer { rollouts: rx, weights })
}

impl SerialPeer {
    /// Hands an encoded weights message to the actor, replacing one it has not taken yet.
    pub fn put_weights(&self, payload: Vec<u8>) {
        *self.weights.lock().unwrap_or_else(|p| p.into_inner()) = Some(payload);
    }

    /// The next encoded rollout the actor sent, without waiting.
    pub fn try_recv(&self) -> Option<Vec<u8>> {
        self.rollouts.try_recv().ok()
    }
}

impl Link for SerialLink {
    fn first_weights(&mut self, _stop: &AtomicBool, load: &mut Loader<'_>) -> Result<Option<Weights>> {
        // The learner publishes its first version before it starts the actor.
        take(&self.weights).and_then(|p| self.gate.accept(&p, load)).map(Some).context(
            "serial mode: no valid weights from the learner before the actor started (a bug in the serial driver)",
        )
    }

    fn newer_weights(&mut self, load: &mut Loader<'_>) -> Option<Weights> {
        take(&self.weights).and_then(|p| self.gate.accept(&p, load))
    }

    fn paused(&self) -> bool {
        // The learner and the actor step in turn: a backlog cannot build up.
        false
    }

    fn send_rollout(&mut self, rollout: &Rollout, _stop: &AtomicBool) -> Option<usize> {
        let bytes = match self.codec.encode(rollout) {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!("encoding a rollout: {e}");
                return None;
            }
        };
        let len = bytes.len();
        self.rollouts.send(bytes).ok().map(|()| len)
    }

    fn send_stats(&mut self, _stats: &Stats) {
        // Nobody listens in one process: the learner reads the actor's counts from its rollouts.
    }

    fn weights_rejected(&self) -> u64 {
        self.gate.rejected()
    }

    fn close(self) {}
}
