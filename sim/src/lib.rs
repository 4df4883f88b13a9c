//! omt-sim: an indoor simulator with AI2-THOR's task semantics.

pub mod cli;
pub mod encoder;
