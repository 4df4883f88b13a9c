//! The learner's counters, and the one gate every received rollout passes: decode, validate (sizes,
//! finite values within the wire's bounds), check that it fits the model, check the policy lag. Each
//! payload ends in exactly one counter, so nothing is dropped silently:
//! `received = accepted + sum(rejected) + dropped_stale + dropped_future`, and after the gate
//! `accepted = trained + skipped_rollouts + dropped_in_queue + dropped_overflow + abandoned + queued`
//! ([`Counters::identity`], stated in `summary.json`). The counters also hold the
//! update loop's failure counts (`skipped_nonfinite`, `checkpoints_refused`), so that `summary.json`,
//! every `updates.jsonl` line and every checkpoint carry them.

use std::collections::BTreeMap;
use std::sync::Mutex;

use omt_common::wire::{Codec, ModelFit, Reason, Rollout, Sender, Stats};
use serde::{Deserialize, Serialize};

use crate::train::identity::{Origin, Replays};

/// Running totals of the learner; saved in checkpoints and written to the metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    /// Rollout payloads received on the rollout keys.
    pub received: u64,
    /// Rollouts that passed every check and went into an update.
    pub accepted: u64,
    /// Invalid payloads, by [`Reason::label`] (every label present, zeros included).
    pub rejected: BTreeMap<String, u64>,
    /// Valid rollouts from weights more than `max_policy_lag` versions old, or of another learner epoch.
    pub dropped_stale: u64,
    /// Valid rollouts claiming a weight version the learner has not published (a learner restarted
    /// without `--resume` under the same run id).
    pub dropped_future: u64,
    /// Real environment steps in accepted rollouts.
    pub frames: u64,
    /// Episodes reported in accepted rollouts.
    pub episodes: u64,
    /// Updates applied.
    pub updates: u64,
    /// Weight versions published.
    pub weights_published: u64,
    /// Updates skipped because their loss or gradient norm was not finite (nothing applied); a run of
    /// `learner.max_nonfinite_updates` in a row stops the run.
    #[serde(default)]
    pub skipped_nonfinite: u64,
    /// Checkpoints not written because a model or optimizer tensor was not finite (the previous
    /// checkpoint stays the latest).
    #[serde(default)]
    pub checkpoints_refused: u64,
    /// Checkpoints that failed to be written (an I/O error: a full disk); the previous one stays the
    /// latest and the run goes on (a failed final checkpoint makes `train` exit with an error).
    #[serde(default)]
    pub checkpoints_failed: u64,
    /// Metrics lines (`updates.jsonl`, `episodes.jsonl`, TensorBoard events) that failed to be written
    /// (an I/O error: a full disk); the run goes on without them.
    #[serde(default)]
    pub metrics_write_errors: u64,
    /// Accepted rollouts that went into an applied update (or were consumed under `--consume-only`).
    #[serde(default)]
    pub trained: u64,
    /// Accepted rollouts of updates skipped for a non-finite loss or gradient norm.
    #[serde(default)]
    pub skipped_rollouts: u64,
    /// Accepted rollouts that aged past `a3c.max_policy_lag` while queued (the actors outpace the
    /// learner), dropped there.
    #[serde(default)]
    pub dropped_in_queue: u64,
    /// Accepted rollouts dropped, oldest first, because the queue was at `learner.max_queue_rollouts`.
    #[serde(default)]
    pub dropped_overflow: u64,
    /// Accepted rollouts still queued when an invocation ended (or died after the checkpoint it was
    /// resumed from), never trained on.
    #[serde(default)]
    pub abandoned: u64,
    /// Accepted rollouts queued when these counters were taken.
    #[serde(default)]
    pub queued: u64,
}

impl Default for Counters {
    fn default() -> Self {
        Counters {
            received: 0,
            accepted: 0,
            rejected: Reason::ALL.iter().map(|r| (r.label().to_owned(), 0)).collect(),
            dropped_stale: 0,
            dropped_future: 0,
            frames: 0,
            episodes: 0,
            updates: 0,
            weights_published: 0,
            skipped_nonfinite: 0,
            checkpoints_refused: 0,
            checkpoints_failed: 0,
            metrics_write_errors: 0,
            trained: 0,
            skipped_rollouts: 0,
            dropped_in_queue: 0,
            dropped_overflow: 0,
            abandoned: 0,
            queued: 0,
        }
    }
}

/// What happened to one payload.
#[derive(Debug)]
pub enum Verdict {
    /// Valid and fresh: use it.
    Accepted(Box<Rollout>),
    /// Invalid, for this reason.
    Rejected(Reason),
    /// Valid but acted by weights `lag` versions old, beyond the limit.
    Stale {
        /// Versions between the rollout's and the current weights.
        lag: u64,
    },
    /// Valid but acted by weights of another learner epoch (published before a restart); counted as
    /// stale.
    OtherEpoch {
        /// The epoch the rollout claims.
        epoch: u64,
    },
    /// Valid but from a version newer than the learner's.
    Future {
        /// The version the rollout claims.
        version: u64,
    },
}

impl Counters {
    /// Total rejected payloads, all reasons together.
    pub fn rejected_total(&self) -> u64 {
        self.rejected.values().sum()
    }

    /// Adds a zero for every rejection label missing (counters of a checkpoint written by an older
    /// build), so that every label is present.
    pub fn with_every_label(mut self) -> Counters {
        for r in Reason::ALL {
            self.rejected.entry(r.label().to_owned()).or_insert(0);
        }
        self
    }

    /// Decodes `payload` with `codec`, checks that it fits the model `fit` and checks its lag against
    /// the learner's current weights `(epoch, current_version)`, counting the outcome.
    pub fn admit(
        &mut self,
        codec: &Codec,
        payload: &[u8],
        current: (u64, u64),
        max_policy_lag: u64,
        fit: &ModelFit,
    ) -> Verdict {
        let verdict = judge(codec, payload, current, max_policy_lag, fit, None);
        self.count(&verdict);
        verdict
    }

    /// Counts the outcome of one received payload ([`judge`] gave it, outside any lock).
    pub fn count(&mut self, verdict: &Verdict) {
        self.received += 1;
        match verdict {
            Verdict::Accepted(rollout) => {
                self.accepted += 1;
                self.frames += rollout.env_steps() as u64;
                self.episodes += u64::from(rollout.episode.is_some());
            }
            Verdict::Rejected(reason) => *self.rejected.entry(reason.label().to_owned()).or_insert(0) += 1,
            Verdict::Stale { .. } | Verdict::OtherEpoch { .. } => self.dropped_stale += 1,
            Verdict::Future { .. } => self.dropped_future += 1,
        }
    }

    /// Whether every received payload is in exactly one outcome counter of the gate.
    pub fn balanced(&self) -> bool {
        self.received == self.accepted + self.rejected_total() + self.dropped_stale + self.dropped_future
    }

    /// Accepted rollouts accounted for after the gate: trained, in skipped updates, dropped in the queue
    /// (lag or overflow), abandoned, or still queued.
    pub fn after_the_gate(&self) -> u64 {
        self.trained
            + self.skipped_rollouts
            + self.dropped_in_queue
            + self.dropped_overflow
            + self.abandoned
            + self.queued
    }

    /// Whether every received payload is in exactly one counter end to end: the gate's identity, and
    /// every accepted rollout after it ([`Counters::after_the_gate`]).
    pub fn balanced_end_to_end(&self) -> bool {
        self.balanced() && self.accepted == self.after_the_gate()
    }

    /// The end-to-end identity with these counters' numbers, for `summary.json` and the log.
    pub fn identity(&self) -> String {
        format!(
            "received {} = accepted {} + rejected {} + dropped_stale {} + dropped_future {}; accepted {} = trained {} \
             + skipped_rollouts {} + dropped_in_queue {} + dropped_overflow {} + abandoned {} + queued {}",
            self.received,
            self.accepted,
            self.rejected_total(),
            self.dropped_stale,
            self.dropped_future,
            self.accepted,
            self.trained,
            self.skipped_rollouts,
            self.dropped_in_queue,
            self.dropped_overflow,
            self.abandoned,
            self.queued
        )
    }

    /// The counters a resumed run continues from: rollouts queued when the checkpoint was taken were lost
    /// with the learner that held them, so they count as abandoned.
    pub fn resumed(mut self) -> Counters {
        self.abandoned += self.queued;
        self.queued = 0;
        self.with_every_label()
    }
}

/// What the actors said they did, from their heartbeats on `omt/<run>/stats` (the latest totals of each
/// actor process, summed): the sending side of the accounting. Rollouts an actor failed to publish
/// (`lost`) never reach the learner's counters; `published` beyond `received` were in flight at the stop
/// or dropped by the transport (a message over a Zenoh router's size limit is dropped there without a
/// trace in omt's counters). Reports are as of each actor's last heartbeat the learner heard (every
/// `actor.stats_interval_ms`, and once more when an actor stops), and are not checked like rollouts: an
/// honest view of honest actors, not a gate.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorTotals {
    /// Actor processes heard from (each start of an actor id counts once).
    pub processes: u64,
    /// Rollouts the actors published.
    pub published: u64,
    /// Rollouts whose publication failed at the actor (logged there, never received).
    pub lost: u64,
    /// Environment steps the actors took.
    pub frames: u64,
    /// Heartbeats of further processes once [`MAX_ACTOR_PROCESSES`] were tracked (not summed: a flood of
    /// forged process ids must not grow the learner's memory).
    #[serde(default)]
    pub untracked: u64,
    /// Heartbeats whose sender named another actor than their key (not summed; `wrong_actor`).
    #[serde(default)]
    pub wrong_actor: u64,
}

/// Actor processes whose totals the learner keeps (far more than any run starts).
pub const MAX_ACTOR_PROCESSES: usize = 10_000;

/// The latest heartbeat totals of every actor process, by `(actor id, process id)` (their `processes`
/// and `untracked` stay 0: the map's size and the reports' own count hold them).
#[derive(Clone, Debug, Default)]
pub struct ActorReports {
    latest: BTreeMap<(u32, u64), ActorTotals>,
    untracked: u64,
    wrong_actor: u64,
}

impl ActorReports {
    /// Records `stats`, which arrived on the key of actor `key_actor` (`None`: a key that names no
    /// actor), when that actor sent it (learner heartbeats are not the actors' totals; a sender that
    /// is not the key's actor is counted as `wrong_actor` and not summed). Totals only grow within a
    /// process, so a late heartbeat overtaken by a newer one changes nothing.
    pub fn record(&mut self, key_actor: Option<u32>, stats: &Stats) {
        let Sender::Actor(id) = stats.sender else { return };
        if key_actor != Some(id) {
            self.wrong_actor += 1;
            return;
        }
        let key = (id, stats.process);
        if self.latest.len() >= MAX_ACTOR_PROCESSES && !self.latest.contains_key(&key) {
            self.untracked += 1;
            return;
        }
        let t = self.latest.entry(key).or_default();
        t.published = t.published.max(stats.rollouts);
        t.lost = t.lost.max(stats.lost);
        t.frames = t.frames.max(stats.frames);
    }

    /// The sums over every actor process heard from.
    pub fn totals(&self) -> ActorTotals {
        let start = ActorTotals {
            processes: self.latest.len() as u64,
            untracked: self.untracked,
            wrong_actor: self.wrong_actor,
            ..ActorTotals::default()
        };
        // Saturating: the totals are the senders' word, and a forged u64::MAX must not wrap the sum.
        self.latest.values().fold(start, |a, t| ActorTotals {
            published: a.published.saturating_add(t.published),
            lost: a.lost.saturating_add(t.lost),
            frames: a.frames.saturating_add(t.frames),
            ..a
        })
    }
}

/// What happens to `payload`: decoded with `codec` (within the byte and size limits of the run),
/// checked to fit the model `fit`, and its lag checked against the learner's current weights
/// `(epoch, current_version)`. With `identity`, the key it arrived on and the replay memory, it must
/// also name the key's actor and carry a fresh sequence number ([`crate::train::identity`]). Counts
/// nothing and takes no counter lock, so the inbox decodes while the loop reads the counters;
/// [`Counters::count`] records the verdict.
pub fn judge(
    codec: &Codec,
    payload: &[u8],
    (epoch, current_version): (u64, u64),
    max_policy_lag: u64,
    fit: &ModelFit,
    identity: Option<(Origin, &Mutex<Replays>)>,
) -> Verdict {
    let reject = |e: omt_common::wire::WireError| {
        tracing::debug!("rejected rollout: {e}");
        Verdict::Rejected(e.reason)
    };
    let rollout = match codec.decode::<Rollout>(payload) {
        Ok(r) => r,
        Err(e) => return reject(e),
    };
    // Before the lag checks: a rollout that cannot fit is counted as what it is whatever its age.
    if let Err(e) = rollout.check_fit(fit) {
        return reject(e);
    }
    // Before the lag checks too: a replayed or misattributed rollout is that, however old.
    let checked = match identity {
        None | Some((Origin::InProcess, _)) => Ok(()),
        Some((Origin::Key(None), _)) => Err(Reason::WrongActor),
        Some((Origin::Key(Some(id)), replays)) => {
            replays.lock().unwrap_or_else(|p| p.into_inner()).check(id, &rollout)
        }
    };
    if let Err(reason) = checked {
        return Verdict::Rejected(reason);
    }
    if rollout.policy_epoch != epoch {
        return Verdict::OtherEpoch { epoch: rollout.policy_epoch };
    }
    if rollout.policy_version > current_version {
        return Verdict::Future { version: rollout.policy_version };
    }
    let lag = current_version - rollout.policy_version;
    if lag > max_policy_lag {
        return Verdict::Stale { lag };
    }
    Verdict::Accepted(Box::new(rollout))
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::dims::{GRID_CELLS, WORD_DIM};
    use omt_common::wire::{Floats, Limits, Steps, StoredPrecision, Target};

    fn rollout(version: u64) -> Rollout {
        Rollout {
            actor: 0,
            process: 0,
            seq: 0,
            env: 0,
            policy_epoch: 3,
            policy_version: version,
            feature_dim: 2,
            context: 0,
            features: Floats::from_f32(&[0.0; 4], StoredPrecision::F32),
            grids: Floats::from_f32(&[0.0; 2 * GRID_CELLS], StoredPrecision::F32),
            starts_episode: true,
            steps: Steps {
                actions: vec![1],
                behaviour_logp: vec![-2.0],
                rewards: vec![-0.01],
                terminated: vec![false],
                truncated: vec![false],
            },
            target: Target { object: 14, word: vec![0.0; WORD_DIM] },
            recurrent: None,
            dropout_keys: None,
            episode: None,
        }
    }

    const FIT: ModelFit = ModelFit { feature_dim: 2, context: 0, recurrent: None };

    #[test]
    fn every_payload_lands_in_one_counter() {
        let codec = Codec::new("r", Limits::default()).unwrap();
        let mut c = Counters::default();
        let mut wide = rollout(9);
        wide.feature_dim = 1;
        wide.features = Floats::from_f32(&[0.0; 2], StoredPrecision::F32);
        assert!(matches!(
            c.admit(&codec, &codec.encode(&wide).unwrap(), (3, 10), 5, &FIT),
            Verdict::Rejected(Reason::ModelMismatch)
        ));
        assert!(matches!(
            c.admit(&codec, &codec.encode(&rollout(8)).unwrap(), (3, 10), 5, &FIT),
            Verdict::Accepted(_)
        ));
        assert!(matches!(
            c.admit(&codec, &codec.encode(&rollout(2)).unwrap(), (3, 10), 5, &FIT),
            Verdict::Stale { lag: 8 }
        ));
        assert!(matches!(
            c.admit(&codec, &codec.encode(&rollout(11)).unwrap(), (3, 10), 5, &FIT),
            Verdict::Future { .. }
        ));
        assert!(matches!(c.admit(&codec, b"garbage", (3, 10), 5, &FIT), Verdict::Rejected(Reason::BadMagic)));
        let other = Codec::new("s", Limits::default()).unwrap();
        assert!(matches!(
            c.admit(&codec, &other.encode(&rollout(9)).unwrap(), (3, 10), 5, &FIT),
            Verdict::Rejected(Reason::WrongRun)
        ));
        let mut old = rollout(9);
        old.policy_epoch = 2;
        assert!(matches!(
            c.admit(&codec, &codec.encode(&old).unwrap(), (3, 10), 5, &FIT),
            Verdict::OtherEpoch { epoch: 2 }
        ));
        assert_eq!((c.received, c.accepted, c.dropped_stale, c.dropped_future, c.frames), (7, 1, 2, 1, 1));
        assert_eq!(
            (c.rejected["bad_magic"], c.rejected["wrong_run"], c.rejected["model_mismatch"]),
            (1, 1, 1)
        );
        assert_eq!(c.rejected_total(), 3);
        assert!(c.balanced());
        assert_eq!(c.rejected.len(), Reason::ALL.len());
        // Counters of an older checkpoint lack the newer labels: they come back as zeros.
        let mut old = Counters::default();
        old.rejected.remove("model_mismatch");
        assert_eq!(old.with_every_label(), Counters::default());
    }

    fn beat(sender: Sender, process: u64, rollouts: u64, lost: u64) -> Stats {
        Stats {
            sender,
            epoch: 1,
            policy_version: 1,
            frames: rollouts.saturating_mul(20),
            episodes: 0,
            rollouts,
            lost,
            process,
            uptime_s: 1.0,
            backlog: 0,
            pause: false,
        }
    }

    /// Each actor process counts once with its latest totals; a restart of an id (another process id)
    /// adds its own; a late heartbeat and the learner's own change nothing.
    #[test]
    fn actor_reports_sum_the_latest_totals_of_each_process() {
        let mut r = ActorReports::default();
        assert_eq!(r.totals(), ActorTotals::default());
        r.record(Some(0), &beat(Sender::Actor(0), 11, 5, 0));
        r.record(Some(0), &beat(Sender::Actor(0), 11, 9, 1));
        r.record(Some(0), &beat(Sender::Actor(0), 11, 7, 0)); // overtaken by the one above
        r.record(Some(0), &beat(Sender::Actor(0), 12, 4, 2)); // actor 0 restarted
        r.record(Some(1), &beat(Sender::Actor(1), 13, 6, 0));
        r.record(Some(0), &beat(Sender::Learner, 14, 1000, 0));
        assert_eq!(
            r.totals(),
            ActorTotals { processes: 3, published: 19, lost: 3, frames: 380, untracked: 0, wrong_actor: 0 }
        );
        // A flood of forged process ids is capped, counted, and changes no sum.
        for p in 0..MAX_ACTOR_PROCESSES as u64 + 5 {
            r.record(Some(9), &beat(Sender::Actor(9), 1000 + p, 0, 0));
        }
        let t = r.totals();
        assert_eq!((t.processes, t.published, t.untracked), (MAX_ACTOR_PROCESSES as u64, 19, 8));
        r.record(Some(0), &beat(Sender::Actor(0), 11, 10, 1)); // a tracked process still counts
        assert_eq!(r.totals().published, 20);
    }

    /// A heartbeat naming another actor than its key is counted, not summed; forged maxima saturate.
    #[test]
    fn heartbeats_are_bound_to_their_key_and_sums_saturate() {
        let mut r = ActorReports::default();
        r.record(Some(1), &beat(Sender::Actor(2), 5, 7, 0));
        r.record(None, &beat(Sender::Actor(2), 5, 7, 0));
        assert_eq!((r.totals().wrong_actor, r.totals().published), (2, 0));
        r.record(Some(1), &beat(Sender::Actor(1), 5, u64::MAX, u64::MAX));
        r.record(Some(2), &beat(Sender::Actor(2), 6, u64::MAX, 3));
        let t = r.totals();
        assert_eq!((t.published, t.lost, t.processes, t.wrong_actor), (u64::MAX, u64::MAX, 2, 2));
    }
}
