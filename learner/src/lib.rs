//! omt-learner.

pub mod cli;
