//! omt-actor: runs environments with a local copy of the model and publishes rollouts.
//!
//! [`worker`] is the actor's loop ([`worker::Actor`]: start, step, report) and the `omt-actor` process
//! around it; [`rollout`] cuts each environment's steps into wire rollouts with their memory prefix;
//! [`link`] is where the rollouts go and the weights come from (Zenoh, or the learner's serial mode in one
//! process); [`net`] is the actor's end of the Zenoh wire: the session, the rollout and stats publishers,
//! and the weight source (latest weights by query at start, newer versions by subscription);
//! [`router`] is `omt-actor --host-router`, the per-host Zenoh router of an actor host; [`exposure`]
//! refuses a listener (of any omt process) that others could reach without a client certificate.
//! [`testing`] builds the tiny room the actor loop's unit tests (and the learner's) run on.

pub mod cli;
pub mod exposure;
pub mod link;
pub mod net;
pub mod rollout;
pub mod router;
pub mod testing;
pub mod worker;
