//! omt-common: what every omt process agrees on.
//!
//! The sim produces [`action`]/[`objects`] types, the actor and the learner exchange them over the
//! wire, and both run the same models on the same Object-Scene Memory. Nothing here knows about
//! processes or the simulated world (see `docs/architecture.md`).

pub mod action;
pub mod cli;
pub mod config;
pub mod device;
pub mod dims;
pub mod hash;
pub mod model;
pub mod objects;
pub mod osm;
pub mod testing;
pub mod wire;
pub mod wordvec;
