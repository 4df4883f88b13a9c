//! What a finished `omt-learner train` reports: the [`Summary`] written to `summary.json` and its parts
//! (why the loop stopped, where its time went, the accounting identity), the closing log lines, and
//! the rule that turns a run stopped by a failure into an error. Scripts and `omt-learner tables` read
//! these types back, so they live apart from the loop that fills them.

use std::path::PathBuf;

use anyhow::{bail, Result};

use crate::train::accounting::{ActorTotals, Counters};
use crate::train::broadcast::PublisherStats;
use crate::train::liveness::Silence;
use crate::train::val;

/// What a finished `train` reports (also written to `summary.json`).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// The run id of the Zenoh keys.
    pub run_id: String,
    /// This learner incarnation's epoch.
    pub epoch: u64,
    /// Frames of the run when this invocation started (non-zero after `--resume`).
    pub start_frames: u64,
    /// Frames of the run at the end.
    pub frames: u64,
    /// Updates of the run when this invocation started.
    pub start_updates: u64,
    /// Updates of the run at the end.
    pub updates: u64,
    /// Last weight version published.
    pub weights_version: u64,
    /// Wall time of this invocation, seconds.
    pub elapsed_s: f64,
    /// Frames per second of this invocation.
    pub fps: f64,
    /// Updates per second of this invocation.
    pub updates_per_s: f64,
    /// Accepted rollouts dropped from the queue because they aged past the policy-lag limit there (the
    /// run's, as `counters.dropped_in_queue`).
    pub dropped_in_queue: u64,
    /// Local actor restarts after a crash.
    pub actor_restarts: u64,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// The accounting counters of this invocation's inbox (plus the resumed run's).
    pub counters: Counters,
    /// The evaluations during training (`eval.every_frames`), when on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val: Option<val::ValTotals>,
    /// Where the update loop's time went.
    #[serde(default)]
    pub loop_s: LoopTimes,
    /// Seconds the publisher thread spent encoding and sending weights (beside the loop).
    #[serde(default)]
    pub publish_thread_s: f64,
    /// Weight versions replaced by a newer one before the publisher thread sent them.
    #[serde(default)]
    pub weights_superseded: u64,
    /// Why the loop ended.
    #[serde(default)]
    pub stop_reason: Option<StopReason>,
    /// What failed, when the run ended for a failure (`link_failed`).
    #[serde(default)]
    pub failure: Option<String>,
    /// The end-to-end accounting identity of the counters, and whether it holds.
    #[serde(default)]
    pub accounting: Accounting,
    /// The sending side: what the actors' heartbeats said they published and lost (over Zenoh; zeros in
    /// serial mode, whose one actor logs its own).
    #[serde(default)]
    pub actors: ActorTotals,
    /// The times without a live actor (over Zenoh; `None` in serial mode, whose actor is in-process).
    #[serde(default)]
    pub silence: Option<Silence>,
}

/// Every received payload in exactly one counter, end to end ([`Counters::identity`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Accounting {
    /// Whether both equalities of the identity hold.
    pub balanced: bool,
    /// The identity with the run's numbers: `received = accepted + rejected + dropped_stale +
    /// dropped_future; accepted = trained + skipped_rollouts + dropped_in_queue + dropped_overflow +
    /// abandoned + queued`.
    pub identity: String,
}

/// Where the update loop's wall time went, in seconds since this invocation started: waiting for
/// rollouts, building the padded batch, the update (forward, backward, RMSprop), handing weights to the
/// publisher (the copy out of the model), writing metrics lines, checkpoints, and the rest (heartbeats,
/// actor supervision).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopTimes {
    /// Waiting for rollouts (an empty queue).
    pub wait: f64,
    /// Building the padded batch tensors.
    pub build: f64,
    /// Forward, backward and the RMSprop step.
    pub update: f64,
    /// Copying the weights out of the model for the publisher thread.
    pub publish: f64,
    /// Metrics lines (updates.jsonl, episodes.jsonl) and the progress bar.
    pub write: f64,
    /// Checkpoints.
    pub checkpoint: f64,
    /// Heartbeats, actor supervision.
    pub other: f64,
}

impl LoopTimes {
    /// The parts by name, in the log's order.
    fn parts(&self) -> [(&'static str, f64); 7] {
        [
            ("update", self.update),
            ("build", self.build),
            ("wait", self.wait),
            ("publish", self.publish),
            ("write", self.write),
            ("checkpoint", self.checkpoint),
            ("other", self.other),
        ]
    }

    /// Total seconds accounted for.
    pub fn total(&self) -> f64 {
        self.parts().iter().map(|(_, v)| v).sum()
    }

    /// One line of shares, for the log: "update 81 %, wait 9 %, ...".
    pub fn shares(&self) -> String {
        let t = self.total().max(1e-9);
        self.parts().iter().map(|(k, v)| format!("{k} {:.1} %", 100.0 * v / t)).collect::<Vec<_>>().join(", ")
    }
}

/// Why [`Learner::step`](crate::train::Learner::step) ended the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// SIGINT or SIGTERM (or the caller's stop flag).
    Signal,
    /// The frame budget: `--max-frames`, or `a3c.total_frames`.
    Frames,
    /// `--max-seconds`.
    Seconds,
    /// `learner.max_nonfinite_updates` updates in a row were skipped for a non-finite loss or gradient
    /// norm: the run diverged or its input is poisoned. `train` returns an error after the final
    /// checkpoint (of the last finite weights) and the summary.
    NonFinite,
    /// A part that runs beside the loop ended (the rollout inbox task, the weights publisher thread):
    /// the run cannot go on. `train` returns an error after the final checkpoint and the summary.
    LinkFailed,
    /// No actor was heard from for `learner.no_actor_exit_s` (`crate::train::liveness`): every actor
    /// crashed or none was started. `train` returns an error after the final checkpoint and the summary.
    NoActors,
}

/// Logs the end of a run: where the loop's time went, what the actors sent, the totals.
pub(crate) fn log_summary(summary: &Summary, publisher: &PublisherStats) {
    tracing::info!(
        "update loop: {}; publisher thread busy {:.1} s ({} versions sent, {} superseded)",
        summary.loop_s.shares(),
        summary.publish_thread_s,
        publisher.published,
        summary.weights_superseded
    );
    let a = &summary.actors;
    if a.processes > 0 {
        tracing::info!(
            "actors (as of their last heartbeats): {} process(es) published {} rollouts, lost {} (received {})",
            a.processes,
            a.published,
            a.lost,
            summary.counters.received
        );
    }
    tracing::info!(
        "done: {} frames ({:.0} frames/s), {} updates ({:.1}/s), weights v{}, checkpoint {:?}",
        summary.frames,
        summary.fps,
        summary.updates,
        summary.updates_per_s,
        summary.weights_version,
        summary.checkpoint
    );
}

/// The summary of a finished run, or an error when it stopped for non-finite updates or a failed part
/// (after its final checkpoint and summary were written), so that scripts see a failed run.
pub(crate) fn failed_run_is_an_error(summary: Summary) -> Result<Summary> {
    if summary.stop_reason == Some(StopReason::LinkFailed) {
        bail!(
            "the run stopped because {}; the last state is in {:?} (fix: resume it with --resume; report the log)",
            summary.failure.as_deref().unwrap_or("a part of the learner ended"),
            summary.checkpoint
        );
    }
    if summary.stop_reason == Some(StopReason::NoActors) {
        bail!(
            "the run stopped because {}; the last state is in {:?} (fix: restart the actors and resume with              --resume, or pass --wait-for-actors)",
            summary.failure.as_deref().unwrap_or("no actor was heard from"),
            summary.checkpoint
        );
    }
    if summary.stop_reason == Some(StopReason::NonFinite) {
        bail!(
            "the run stopped after learner.max_nonfinite_updates updates in a row with a non-finite loss or \
             gradient norm ({} skipped in all); the last finite state is in {:?} and the counters in summary.json \
             (fix: resume with a lower optim.lr or a3c.grad_clip, or find what the actors send)",
            summary.counters.skipped_nonfinite,
            summary.checkpoint
        );
    }
    Ok(summary)
}
