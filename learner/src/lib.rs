//! omt-learner: receives rollouts, applies A3C/V-trace updates with RMSprop, broadcasts the weights,
//! writes checkpoints; and the tools run on those checkpoints afterwards.
//!
//! The crate has two rooms. [`train`] is the `omt-learner train` process ([`train::Learner`]); its
//! modules follow the data flow: [`train::net`] (the rollout inbox) -> [`train::accounting`] (decode,
//! validate, count) -> [`train::batcher`] (wire rollouts to tensors) -> [`train::update`]
//! ([`train::a3c`] returns, V-trace and loss, [`train::rmsprop`] at the [`train::schedule`]d rate) ->
//! [`train::broadcast`] (weights out) and [`train::checkpoint`] (state to disk). [`train::flow`] asks
//! actors to pause while the learner's queue is long; its metrics lines are in [`train::metrics`] and
//! [`train::tb`] (TensorBoard event files, written live by the learner and convertible afterwards by
//! `omt-learner tensorboard`); the private `link` is where its rollouts come from and its weights go,
//! `supervisor` restarts local actors; [`train::serial`] runs it with one actor in the same process;
//! [`train::replay`] measures the learner alone on a recorded rollout stream.
//!
//! [`eval`] holds the tools run on a run's checkpoints and metrics once written: [`eval`] itself
//! measures networks, [`eval::oracle`] computes the full-knowledge optimum they are read against,
//! [`eval::figures`], [`eval::tables`] and [`eval::plot`] draw the results, and [`eval::export`] turns
//! a checkpoint's network into a PyTorch `state_dict` (for the `omt_torch` package in `python/`).
//! [`cli`] is the command line of both. Every network here is built by `omt_sim::relations::build_model`,
//! as the actors' are, so that all processes get the same network for a config.

pub mod cli;
pub mod eval;
pub mod train;
