//! `omt-learner train`: the learner process end to end, joining the pieces of this crate.
//!
//! [`Learner`] is the loop (`start`, `step`, `finish`; the type's docs list what one step does, in
//! order); [`train`] runs it to the end. Rollouts arrive and weights leave through a `Link`
//! (`link.rs`): over Zenoh a Tokio task drains the rollout inbox all the time (Zenoh closes a
//! `Block` sender's link after about 5 s of waiting) and admits each payload into a queue, while the
//! calling thread runs the loop: take up to `batch_max_rollouts` queued rollouts, update at the linearly
//! decayed learning rate (a function of frames, the real environment steps consumed), publish new weights
//! every `publish_interval_ms`, write the metrics, checkpoint every `checkpoint_every_updates` updates.
//! `--serial` runs the same loop with one in-process actor instead ([`crate::train::serial`]).
//!
//! The run folder holds `config.toml` (the resolved config), `updates.jsonl` (one line per update),
//! `episodes.jsonl` (one line per finished episode; both [`crate::train::metrics`]), the checkpoints and, at
//! the end, `summary.json`; with `eval.every_frames` also `val.jsonl`, `val/` and `best.safetensors`, the
//! evaluations during training on the val rooms ([`crate::train::val`]). SIGINT and SIGTERM end the loop
//! after the current update with a final checkpoint, as does reaching the frame or time budget, or
//! `learner.max_nonfinite_updates` updates in a row whose loss or gradient norm was not finite (each skipped,
//! nothing applied; the run then exits with an error after its final checkpoint and summary).
//! `--local-actors N` spawns and supervises N `omt-actor` processes (`supervisor.rs`).
//!
//! The files by job: `args.rs` (the command line, [`TrainArgs`]), `run.rs` (the run folder, its lock,
//! the resolved config and the resume check), `trainee.rs` (the network and optimizer, built or resumed),
//! `setup.rs` (what a learner starts from before its transport), `learner.rs` (the loop), `summary.rs`
//! ([`Summary`] and its parts). The loop's parts are the other modules below, in data-flow order in
//! docs/architecture.md.

pub mod a3c;
pub mod accounting;
mod args;
pub mod batcher;
pub mod broadcast;
pub mod checkpoint;
pub mod flow;
pub mod identity;
mod learner;
mod link;
pub mod liveness;
pub mod lock;
pub mod metrics;
pub mod net;
pub mod replay;
pub mod rmsprop;
mod run;
pub mod schedule;
pub mod serial;
mod setup;
mod summary;
mod supervisor;
pub mod tb;
mod trainee;
pub mod update;
pub mod val;

use anyhow::Result;

pub use args::TrainArgs;
pub use learner::{Learner, Step};
pub(crate) use run::config_changes;
pub(crate) use summary::failed_run_is_an_error;
pub use summary::{Accounting, LoopTimes, StopReason, Summary};
pub(crate) use trainee::{learner_model, lstm_shape};

/// Runs `omt-learner train`: the Zenoh learner, or serial mode with `--serial`.
pub fn train(args: &TrainArgs) -> Result<Summary> {
    if args.serial {
        return crate::train::serial::train(args);
    }
    let mut learner = Learner::start(args)?;
    while !matches!(learner.step()?, Step::Stopped(_)) {}
    failed_run_is_an_error(learner.finish()?)
}
