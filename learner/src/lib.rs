//! omt-learner: receives rollouts, applies A3C/V-trace updates with RMSprop, broadcasts the weights,
//! writes checkpoints.
//!
//! The modules follow the data flow: [`net`] (the rollout inbox) -> [`accounting`] (decode, validate,
//! count) -> [`a3c`] (returns, V-trace, loss) -> [`rmsprop`] with [`schedule`] -> [`broadcast`] (weights
//! out) and [`checkpoint`] (state to disk).

pub mod a3c;
pub mod accounting;
pub mod broadcast;
pub mod checkpoint;
pub mod cli;
pub mod net;
pub mod rmsprop;
pub mod schedule;
