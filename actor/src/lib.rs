//! omt-actor: runs environments with a local copy of the model and publishes rollouts.
//!
//! [`net`] is its end of the wire: the session, the rollout and stats publishers, and the weight source
//! (latest weights by query at start, newer versions by subscription).

pub mod cli;
pub mod net;
