//! Where the learner's rollouts come from and where its weights go: the [`Link`] the update loop
//! ([`crate::train::Learner`]) talks to, and the [`Shared`] queue of admitted rollouts between them.
//!
//! Over Zenoh ([`ZenohLink`]) a Tokio task drains the rollout inbox all the time, because Zenoh closes
//! a `Block` sender's link after about 5 s of waiting: it admits each payload ([`Counters::admit`]:
//! decode, validate, model fit, policy-lag check) and queues the accepted rollouts; weights go out on the
//! [`BackgroundPublisher`]'s thread; heartbeats carry the flow-control flag. In serial mode
//! ([`Link::Serial`], `omt-learner train --serial`) the encoded rollouts of the one in-process actor are
//! admitted by the same [`Shared::admit`] when the loop collects them, and each weights version is
//! encoded and handed to the actor as a broadcast would be.

use std::collections::VecDeque;
use std::future::IntoFuture;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use omt_actor::link::SerialPeer;
use omt_common::config::Config;
use omt_common::wire::{keys, Codec, Kind, ModelFit, Rollout, Sender, Stats, Weights};
use zenoh::pubsub::Publisher;
use zenoh::qos::{CongestionControl, Priority};

use crate::train::accounting::{judge, ActorTotals, Counters, Verdict};
use crate::train::broadcast::{BackgroundPublisher, Broadcaster, PublisherStats};
use crate::train::flow::FlowControl;
use crate::train::identity::{Origin, Replays};
use crate::train::liveness::Heard;
use crate::train::net::{open_session_receiving, ActorStatsInbox, RolloutInbox};
use crate::train::supervisor::Actors;

/// The longest the learner waits for its Zenoh session to close at the end of a run.
const SESSION_CLOSE: Duration = Duration::from_secs(10);

/// Locks `m`; a panic elsewhere leaves the data as it was, so the counters stay usable.
pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// An accepted rollout, with its payload when the run records its batches.
pub(crate) type Queued = (Rollout, Option<Vec<u8>>);

/// State shared by the inbox task and the update loop.
pub(crate) struct Shared {
    pub(crate) counters: Mutex<Counters>,
    /// Accepted rollouts, oldest first.
    pub(crate) queue: Mutex<VecDeque<Queued>>,
    pub(crate) ready: Condvar,
    pub(crate) version: AtomicU64,
    /// Frames consumed, for heartbeats sent from the inbox task.
    pub(crate) frames: AtomicU64,
    pub(crate) flow: FlowControl,
    /// This learner incarnation: rollouts of other epochs are stale, heartbeats carry it.
    epoch: u64,
    /// What a rollout must be to fit the model being trained.
    fit: ModelFit,
    /// Most rollouts queued (`learner.max_queue_rollouts`); past it the oldest is dropped.
    max_queue: usize,
    started: Instant,
    /// When an actor was last heard from (a rollout payload or a heartbeat).
    pub(crate) heard: Arc<Heard>,
    /// The sequence numbers seen, to reject replays.
    replays: Mutex<Replays>,
}

impl Shared {
    /// The state of learner `epoch` at `version` with `frames` and `counters`, its queue empty, admitting
    /// rollouts that `fit` its model.
    pub(crate) fn new(
        counters: Counters,
        (epoch, version): (u64, u64),
        frames: u64,
        (max_backlog, max_queue): (usize, usize),
        fit: ModelFit,
    ) -> Shared {
        Shared {
            counters: Mutex::new(counters),
            queue: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            version: AtomicU64::new(version),
            frames: AtomicU64::new(frames),
            flow: FlowControl::new(max_backlog),
            epoch,
            fit,
            max_queue: max_queue.max(1),
            started: Instant::now(),
            heard: Arc::new(Heard::default()),
            replays: Mutex::new(Replays::default()),
        }
    }

    /// The counters now, with the queue's length (taken under the same locks as the queue changes, so
    /// the end-to-end identity holds in every snapshot).
    pub(crate) fn snapshot(&self) -> Counters {
        let c = lock(&self.counters);
        let mut out = c.clone();
        out.queued = lock(&self.queue).len() as u64;
        out
    }

    /// Counts the rollouts still queued as abandoned and empties the queue (the end of an invocation).
    pub(crate) fn abandon_queue(&self) {
        let mut c = lock(&self.counters);
        let mut q = lock(&self.queue);
        c.abandoned += q.len() as u64;
        q.clear();
    }

    /// The learner's heartbeat now, with the flow-control flag.
    fn heartbeat(&self) -> Stats {
        let (episodes, rollouts) = {
            let c = lock(&self.counters);
            (c.episodes, c.accepted)
        };
        Stats {
            sender: Sender::Learner,
            epoch: self.epoch,
            policy_version: self.version.load(Ordering::SeqCst),
            frames: self.frames.load(Ordering::SeqCst),
            episodes,
            rollouts,
            lost: 0,
            process: self.epoch,
            uptime_s: self.started.elapsed().as_secs_f64(),
            backlog: lock(&self.queue).len() as u64,
            pause: self.flow.paused(),
        }
    }

    /// Admits one payload, which came from `origin`, against the model and the current weights (counting the outcome) and queues it
    /// when accepted, keeping the payload when `recording`. True when the backlog changed the
    /// flow-control flag: the pause starts the moment the backlog reaches the limit, since waiting for
    /// the next periodic heartbeat would let the actors overshoot by an interval's rollouts.
    pub(crate) fn admit(
        &self,
        codec: &Codec,
        (origin, payload): (Origin, Vec<u8>),
        max_lag: u64,
        recording: bool,
    ) -> bool {
        self.heard.hear();
        let current = (self.epoch, self.version.load(Ordering::SeqCst));
        // Decoded outside the counters' lock: the loop reads them for every update line.
        let verdict = judge(codec, &payload, current, max_lag, &self.fit, Some((origin, &self.replays)));
        // Counters, then queue: the order every user of both locks takes (see `snapshot`).
        let mut c = lock(&self.counters);
        c.count(&verdict);
        let Verdict::Accepted(r) = verdict else { return false };
        let backlog = {
            let mut q = lock(&self.queue);
            q.push_back((*r, recording.then_some(payload)));
            // The hard cap: actors that ignore the pause cannot grow the queue past it.
            while q.len() > self.max_queue {
                q.pop_front();
                c.dropped_overflow += 1;
            }
            q.len()
        };
        drop(c);
        self.ready.notify_one();
        self.flow.observe(backlog).is_some()
    }
}

/// Publishes `stats`; a failure is only logged (heartbeats are periodic, the next one follows).
async fn send_heartbeat(publisher: &Publisher<'static>, codec: &Codec, stats: &Stats) {
    match codec.encode(stats) {
        Ok(bytes) => {
            if let Err(e) = publisher.put(bytes).await {
                tracing::debug!("publishing the learner heartbeat: {e}");
            }
        }
        Err(e) => tracing::warn!("encoding the learner heartbeat: {e}"),
    }
}

/// The learner process's Zenoh side: its session and runtime, the inbox task, the weights publisher
/// thread, the heartbeat publisher and the local actors it supervises.
pub(crate) struct ZenohLink {
    rt: tokio::runtime::Runtime,
    session: zenoh::Session,
    codec: Codec,
    stats_pub: Arc<Publisher<'static>>,
    actor_stats: ActorStatsInbox,
    drain: tokio::task::JoinHandle<()>,
    publisher: BackgroundPublisher,
    actors: Option<Actors>,
}

impl ZenohLink {
    /// Opens the session on `rt` and starts the inbox task, which admits every payload into `shared`.
    pub(crate) fn open(
        rt: tokio::runtime::Runtime,
        config: &Config,
        codec: Codec,
        shared: Arc<Shared>,
        recording: bool,
    ) -> Result<ZenohLink> {
        let run_id = codec.run().to_owned();
        // Rollouts are the largest message the learner receives.
        let receive = codec.limits().max_bytes(Kind::Rollout).max(codec.limits().max_bytes(Kind::Stats))
            + omt_common::wire::TRANSPORT_MARGIN;
        let session = rt.block_on(open_session_receiving(&config.zenoh, receive))?;
        let broadcaster = rt.block_on(Broadcaster::declare(&session, codec.clone()))?;
        let inbox = rt.block_on(RolloutInbox::declare(&session, &run_id, 1024))?;
        let actor_stats =
            rt.block_on(ActorStatsInbox::declare(&session, codec.clone(), shared.heard.clone()))?;
        let stats_key = keys::heartbeat(&run_id);
        // Heartbeats carry the pause: `Block` so that congestion cannot drop one, on a priority above the
        // weights' (Zenoh queues each priority apart) so that a multi-megabyte broadcast does not delay it.
        let stats_pub = Arc::new(
            rt.block_on(
                session
                    .declare_publisher(stats_key.clone())
                    .congestion_control(CongestionControl::Block)
                    .priority(Priority::InteractiveHigh)
                    .into_future(),
            )
            .map_err(|e| anyhow::anyhow!("declaring the publisher of {stats_key}: {e}"))?,
        );
        let drain = {
            let shared = shared.clone();
            let codec = codec.clone();
            let stats_pub = stats_pub.clone();
            let max_lag = config.a3c.max_policy_lag;
            rt.spawn(async move {
                while let Some(received) = inbox.recv().await {
                    if shared.admit(&codec, received, max_lag, recording) {
                        send_heartbeat(&stats_pub, &codec, &shared.heartbeat()).await;
                    }
                }
            })
        };
        // Encoding and sending run on the publisher's thread; the loop only copies the weights out.
        let publisher = BackgroundPublisher::start(broadcaster, rt.handle().clone(), move |_, _| {
            lock(&shared.counters).weights_published += 1;
        })
        .context("starting the weights publisher thread")?;
        Ok(ZenohLink { rt, session, codec, stats_pub, actor_stats, drain, publisher, actors: None })
    }
}

/// The serial-mode side: the learner's end of the in-process channel to its one actor.
pub(crate) struct SerialEnd {
    codec: Codec,
    peer: SerialPeer,
    stats: PublisherStats,
    max_lag: u64,
    recording: bool,
}

impl SerialEnd {
    /// The learner's end `peer` for `codec`'s run, admitting rollouts up to `max_lag` versions old.
    pub(crate) fn new(codec: Codec, peer: SerialPeer, max_lag: u64, recording: bool) -> SerialEnd {
        SerialEnd { codec, peer, stats: PublisherStats::default(), max_lag, recording }
    }
}

/// Where the learner's rollouts come from and its weights go (see the module docs).
pub(crate) enum Link {
    /// The learner process over Zenoh (boxed: its session, subscribers and runtime are far larger than
    /// the serial end).
    Zenoh(Box<ZenohLink>),
    /// One in-process actor (serial mode).
    Serial(SerialEnd),
}

impl Link {
    /// Hands weights `w` to the actors: the publisher thread sends them (and counts them once sent); in
    /// serial mode they are encoded and put where the actor looks for a newer broadcast.
    pub(crate) fn offer(&mut self, shared: &Shared, w: Weights) -> Result<()> {
        match self {
            Link::Zenoh(z) => z.publisher.offer(w),
            Link::Serial(s) => {
                let since = Instant::now();
                let bytes =
                    s.codec.encode(&w).with_context(|| format!("encoding weights version {}", w.version))?;
                s.stats.last_bytes = bytes.len();
                s.peer.put_weights(bytes);
                s.stats.published += 1;
                s.stats.busy += since.elapsed();
                lock(&shared.counters).weights_published += 1;
            }
        }
        Ok(())
    }

    /// Waits until the first version is out (and served to queries), so no local actor starts before it.
    pub(crate) fn flush_first(&self) -> Result<()> {
        if let Link::Zenoh(z) = self {
            if !z.publisher.flush(Duration::from_secs(30)) {
                bail!("publishing the first weights took over 30 s");
            }
        }
        Ok(())
    }

    /// Publishes the learner's heartbeat (serial mode has nobody to tell).
    pub(crate) fn heartbeat(&self, shared: &Shared) {
        if let Link::Zenoh(z) = self {
            z.rt.block_on(send_heartbeat(&z.stats_pub, &z.codec, &shared.heartbeat()));
        }
    }

    /// Whether the parts that run beside the loop are alive: over Zenoh the inbox task (without it no
    /// rollout is admitted any more) and the weights publisher thread (without it no actor gets new
    /// weights). The error says which one ended.
    pub(crate) fn check_alive(&self) -> Result<(), String> {
        if let Link::Zenoh(z) = self {
            if z.drain.is_finished() {
                return Err("the rollout inbox task ended: no rollout is received any more".into());
            }
            if !z.publisher.alive() {
                return Err("the weights publisher thread ended: no weights reach the actors any more".into());
            }
        }
        Ok(())
    }

    /// Restarts local actors that exited.
    pub(crate) fn supervise(&mut self) {
        if let Some(a) = match self {
            Link::Zenoh(z) => z.actors.as_mut(),
            Link::Serial(_) => None,
        } {
            a.supervise();
        }
    }

    /// Starts `n` local `omt-actor` processes with `command` (their config and run id), connected to
    /// `listen`.
    pub(crate) fn spawn_actors(
        &mut self,
        n: usize,
        mut command: Vec<String>,
        listen: &[String],
    ) -> Result<()> {
        let Link::Zenoh(z) = self else { bail!("--local-actors needs the Zenoh transport (drop --serial)") };
        for e in listen {
            command.extend(["--connect".to_owned(), e.replace("0.0.0.0", "127.0.0.1")]);
        }
        z.actors = Some(Actors::start(n, command)?);
        Ok(())
    }

    /// Admits what arrived in serial mode (over Zenoh, the inbox task does it as payloads arrive).
    pub(crate) fn collect(&mut self, shared: &Shared) {
        if let Link::Serial(s) = self {
            while let Some(payload) = s.peer.try_recv() {
                // Nobody to pause: the actor and the learner step in turn.
                let _ = shared.admit(&s.codec, (Origin::InProcess, payload), s.max_lag, s.recording);
            }
        }
    }

    /// The codec rollouts are admitted and weights encoded with (tests send through the real gate).
    #[cfg(test)]
    pub(crate) fn codec(&self) -> &Codec {
        match self {
            Link::Zenoh(z) => &z.codec,
            Link::Serial(s) => &s.codec,
        }
    }

    /// How long the loop waits for a rollout when its queue is empty: none in serial mode, where nothing
    /// arrives while the learner waits.
    pub(crate) fn patience(&self) -> Duration {
        match self {
            Link::Zenoh(_) => Duration::from_millis(200),
            Link::Serial(_) => Duration::ZERO,
        }
    }

    /// Aborts the inbox task and waits until it is gone (tests of a silent death).
    #[cfg(test)]
    pub(crate) fn kill_inbox_for_test(&mut self) {
        if let Link::Zenoh(z) = self {
            z.drain.abort();
            let _ = z.rt.block_on(&mut z.drain);
        }
    }

    /// Ends the weights publisher thread and waits until it is gone (tests of a silent death).
    #[cfg(test)]
    pub(crate) fn kill_publisher_for_test(&mut self) {
        if let Link::Zenoh(z) = self {
            z.publisher.end_thread_for_test();
        }
    }

    /// Ends the link: kills local actors, stops the inbox, sends what the publisher still holds, closes
    /// the session. Returns the publisher's stats and the local actors' restarts.
    pub(crate) fn close(self) -> (PublisherStats, u64, ActorTotals) {
        match self {
            Link::Zenoh(z) => {
                let ZenohLink { rt, session, stats_pub, actor_stats, drain, publisher, mut actors, .. } = *z;
                let heard = actor_stats.totals();
                let restarts = actors.as_ref().map_or(0, |a| a.restarts);
                if let Some(a) = &mut actors {
                    a.kill_all();
                }
                drain.abort();
                let stats = publisher.stats();
                drop(publisher);
                drop(stats_pub);
                // Bounded: a peer that stopped reading (SIGSTOP, a suspended job) must not keep the
                // learner from writing its summary.
                // The timer is made inside the runtime (a Sleep needs its time driver).
                let closed = rt.block_on(async {
                    tokio::time::timeout(SESSION_CLOSE, session.close().into_future()).await
                });
                match closed {
                    Ok(Ok(())) => {}
                    Ok(Err(e)) => tracing::debug!("closing the session: {e}"),
                    Err(_) => {
                        tracing::warn!("closing the Zenoh session took over {SESSION_CLOSE:?}: left behind")
                    }
                }
                (stats, restarts, heard)
            }
            // The one in-process actor's totals are in its own closing report.
            Link::Serial(s) => (s.stats, 0, ActorTotals::default()),
        }
    }
}
