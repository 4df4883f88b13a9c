//! omt-actor: runs environments with a local copy of the model and publishes rollouts.
//!
//! [`rollout`] cuts each environment's steps into wire rollouts with their memory prefix; [`net`] is the
//! actor's end of the wire: the session, the rollout and stats publishers, and the weight source (latest
//! weights by query at start, newer versions by subscription).

pub mod cli;
pub mod net;
pub mod rollout;
pub mod worker;
