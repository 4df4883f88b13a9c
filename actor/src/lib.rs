//! omt-actor.

pub mod cli;
