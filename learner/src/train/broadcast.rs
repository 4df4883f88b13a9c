//! Weight broadcast: every new version goes out once on `omt/<run>/weights` with
//! `CongestionControl::Block` (multi-megabyte messages are lost under Zenoh's default `Drop`), and the
//! latest encoded version is kept for the queryable `omt/<run>/weights/latest`, which answers actors that
//! join late or reconnect, so none waits for the next broadcast.
//!
//! [`BackgroundPublisher`] runs a [`Broadcaster`] on its own thread: the update loop only copies the
//! weights out of the model and hands them over; encoding (~10 MB) and sending happen beside the next
//! update. A version handed over while the previous one is still being sent replaces any version still
//! waiting, so the thread always sends the newest and never queues.

use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use omt_common::wire::{keys, Codec, Weights};
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;
use zenoh::Session;

use crate::train::net::{net_err, NetError};

/// The latest encoded weights and their version.
type Latest = Arc<Mutex<Option<(u64, Arc<Vec<u8>>)>>>;

/// Publishes weight versions and serves the latest one.
pub struct Broadcaster {
    publisher: Publisher<'static>,
    latest: Latest,
    codec: Codec,
    server: tokio::task::JoinHandle<()>,
}

impl Broadcaster {
    /// Declares the publisher and the queryable of `codec`'s run. Must run inside a tokio runtime (the
    /// queryable is served by a task).
    pub async fn declare(session: &Session, codec: Codec) -> Result<Broadcaster, NetError> {
        let run = codec.run().to_owned();
        let key = keys::weights(&run);
        let publisher = session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(net_err(format!("declaring the publisher of {key}")))?;
        let latest_key = keys::weights_latest(&run);
        let queryable = session
            .declare_queryable(latest_key.clone())
            .await
            .map_err(net_err(format!("declaring the queryable {latest_key}")))?;
        let latest: Latest = Arc::new(Mutex::new(None));
        let served = latest.clone();
        let server = tokio::spawn(async move {
            while let Ok(query) = queryable.recv_async().await {
                // A poisoned lock only means a publisher thread panicked; the bytes inside are whole.
                let current = served.lock().unwrap_or_else(|p| p.into_inner()).clone();
                let sent = match current {
                    Some((_, bytes)) => query.reply(latest_key.clone(), bytes.as_slice()).await,
                    None => query.reply_err("no weights published yet").await,
                };
                if let Err(e) = sent {
                    tracing::warn!("answering a query for the latest weights: {e}");
                }
            }
        });
        Ok(Broadcaster { publisher, latest, codec, server })
    }

    /// Encodes `weights`, makes them the answer of the queryable, and publishes them (blocking under
    /// congestion rather than dropping). Returns the encoded size in bytes.
    pub async fn publish(&self, weights: &Weights) -> Result<usize, NetError> {
        let bytes = self.codec.encode(weights).map_err(|e| NetError {
            what: format!("encoding weights version {}", weights.version),
            detail: e.to_string(),
        })?;
        let len = bytes.len();
        let bytes = Arc::new(bytes);
        *self.latest.lock().unwrap_or_else(|p| p.into_inner()) = Some((weights.version, bytes.clone()));
        self.publisher
            .put(bytes.as_slice())
            .await
            .map_err(net_err(format!("publishing weights version {}", weights.version)))?;
        Ok(len)
    }

    /// Version the queryable currently serves.
    pub fn latest_version(&self) -> Option<u64> {
        self.latest.lock().unwrap_or_else(|p| p.into_inner()).as_ref().map(|(v, _)| *v)
    }
}

/// The time between two weight publications: at least `min`, and long enough that sending one version of
/// `bytes` to each of `actors` subscribers stays within `mb_per_s` megabytes per second (0: no budget).
/// Every subscriber receives every version, so the traffic grows with the actors; on one host it is CPU
/// the actors and the learner share.
pub fn publish_interval(min: Duration, actors: usize, bytes: usize, mb_per_s: f64) -> Duration {
    if mb_per_s <= 0.0 {
        return min;
    }
    let budget = Duration::from_secs_f64(actors.max(1) as f64 * bytes as f64 / (mb_per_s * 1e6));
    min.max(budget)
}

/// What the publishing thread has done so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PublisherStats {
    /// Versions sent.
    pub published: u64,
    /// Versions replaced by a newer one before they were sent.
    pub superseded: u64,
    /// Versions whose encoding or sending failed (each is logged).
    pub failed: u64,
    /// Time spent encoding and sending.
    pub busy: Duration,
    /// Bytes of the last version sent.
    pub last_bytes: usize,
}

#[derive(Default)]
struct Slot {
    pending: Option<Weights>,
    busy: bool,
    stop: bool,
    stats: PublisherStats,
}

type SharedSlot = Arc<(Mutex<Slot>, Condvar)>;

fn lock(slot: &Mutex<Slot>) -> std::sync::MutexGuard<'_, Slot> {
    slot.lock().unwrap_or_else(|p| p.into_inner())
}

/// A [`Broadcaster`] on its own thread (see the module docs).
pub struct BackgroundPublisher {
    slot: SharedSlot,
    thread: Option<JoinHandle<()>>,
}

impl BackgroundPublisher {
    /// Moves `broadcaster` onto a new thread that sends through `rt`. `on_published(version, bytes)` runs
    /// on that thread after each version has gone out.
    pub fn start(
        broadcaster: Broadcaster,
        rt: tokio::runtime::Handle,
        on_published: impl Fn(u64, usize) + Send + 'static,
    ) -> std::io::Result<BackgroundPublisher> {
        let slot: SharedSlot = Arc::default();
        let shared = slot.clone();
        let thread = std::thread::Builder::new().name("omt-weights".into()).spawn(move || loop {
            let weights = {
                let (m, cv) = &*shared;
                let mut s = lock(m);
                while s.pending.is_none() && !s.stop {
                    s = cv.wait(s).unwrap_or_else(|p| p.into_inner());
                }
                match s.pending.take() {
                    Some(w) => {
                        s.busy = true;
                        w
                    }
                    None => return,
                }
            };
            let since = Instant::now();
            let sent = rt.block_on(broadcaster.publish(&weights));
            let (m, cv) = &*shared;
            let mut s = lock(m);
            s.busy = false;
            s.stats.busy += since.elapsed();
            match sent {
                Ok(bytes) => {
                    s.stats.published += 1;
                    s.stats.last_bytes = bytes;
                    drop(s);
                    on_published(weights.version, bytes);
                }
                Err(e) => {
                    s.stats.failed += 1;
                    drop(s);
                    tracing::warn!("{e}");
                }
            }
            cv.notify_all();
        })?;
        Ok(BackgroundPublisher { slot, thread: Some(thread) })
    }

    /// Hands `weights` to the thread, replacing a version that is still waiting; returns at once.
    pub fn offer(&self, weights: Weights) {
        let (m, cv) = &*self.slot;
        let mut s = lock(m);
        if s.pending.replace(weights).is_some() {
            s.stats.superseded += 1;
        }
        cv.notify_all();
    }

    /// Whether the publishing thread still runs (it ends only when the publisher is dropped, unless it
    /// crashed).
    pub fn alive(&self) -> bool {
        self.thread.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Waits until nothing is waiting or being sent, for at most `timeout`; true if so (false at once
    /// when the thread is gone: nothing would ever be sent).
    pub fn flush(&self, timeout: Duration) -> bool {
        let (m, cv) = &*self.slot;
        let deadline = Instant::now() + timeout;
        let mut s = lock(m);
        while s.pending.is_some() || s.busy {
            if !self.alive() {
                return false;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            s = cv.wait_timeout(s, left).map(|(g, _)| g).unwrap_or_else(|p| p.into_inner().0);
        }
        true
    }

    /// Ends the thread as a crash would, leaving the publisher in place (tests of a silent death).
    #[cfg(test)]
    pub(crate) fn end_thread_for_test(&mut self) {
        let (m, cv) = &*self.slot;
        lock(m).stop = true;
        cv.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        lock(m).stop = false;
    }

    /// What the thread has done so far.
    pub fn stats(&self) -> PublisherStats {
        lock(&self.slot.0).stats
    }
}

impl Drop for BackgroundPublisher {
    /// Sends what is waiting (for up to 10 s), then ends the thread, which drops the broadcaster.
    fn drop(&mut self) {
        self.flush(Duration::from_secs(10));
        let (m, cv) = &*self.slot;
        lock(m).stop = true;
        cv.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Broadcaster {
    fn drop(&mut self) {
        self.server.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_publish_interval_keeps_weight_traffic_within_its_budget() {
        let min = Duration::from_millis(200);
        let ten_mb = 10_000_000;
        // One actor: 10 MB per version within 100 MB/s allows 100 ms, so the minimum holds.
        assert_eq!(publish_interval(min, 1, ten_mb, 100.0), min);
        assert_eq!(publish_interval(min, 0, ten_mb, 100.0), min, "no actor seen yet counts as one");
        // Four actors: 40 MB per version at 100 MB/s.
        assert_eq!(publish_interval(min, 4, ten_mb, 100.0), Duration::from_millis(400));
        assert_eq!(publish_interval(min, 64, ten_mb, 100.0), Duration::from_millis(6400));
        // No budget: the minimum only.
        assert_eq!(publish_interval(min, 64, ten_mb, 0.0), min);
    }
}
