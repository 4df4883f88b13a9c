//! omt-learner: receives rollouts, applies A3C/V-trace updates with RMSprop, broadcasts the weights,
//! writes checkpoints.
//!
//! The modules follow the data flow: [`net`] (the rollout inbox) -> [`accounting`] (decode, validate,
//! count) -> [`batcher`] (wire rollouts to tensors) -> [`update`] ([`a3c`] returns, V-trace and loss,
//! [`rmsprop`] at the [`schedule`]d rate) -> [`broadcast`] (weights out) and [`checkpoint`] (state to
//! disk). [`flow`] asks actors to pause while the learner's queue is long; [`replay`] measures the learner
//! alone on a recorded rollout stream. [`train`] joins them into the `omt-learner train` process
//! ([`train::Learner`], its metrics lines in [`metrics`]; the private `link` is where its rollouts come
//! from and its weights go, `supervisor` restarts local actors); [`serial`] runs it with one actor in the
//! same process. [`eval`] measures networks; [`oracle`] computes the full-knowledge optimum they are read
//! against. [`tb`] writes the metrics as TensorBoard event files, and [`export`] turns a checkpoint's
//! network into a PyTorch `state_dict` (for the `omt_torch` package in `python/`).

pub mod a3c;
pub mod accounting;
pub mod batcher;
pub mod broadcast;
pub mod checkpoint;
pub mod cli;
pub mod eval;
pub mod export;
pub mod figures;
pub mod flow;
mod link;
pub mod metrics;
pub mod net;
pub mod oracle;
pub mod plot;
pub mod replay;
pub mod rmsprop;
pub mod schedule;
pub mod serial;
mod supervisor;
pub mod tables;
pub mod tb;
pub mod train;
pub mod update;
