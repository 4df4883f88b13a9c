//! Fixtures for unit tests of the actor loop, here and in the learner's serial mode: a tiny dataset built
//! in-process by `omt_sim::builder` (the room and sizes of `omt_tests::build_tiny_rooms`), so that these
//! tests need no built binary.

use std::path::PathBuf;
use std::sync::OnceLock;

use omt_sim::builder::{build, BuildOptions};
use omt_sim::encoder::EncoderConfig;
use omt_sim::render::RenderConfig;

/// The one room of [`tiny_rooms`].
pub const TINY_ROOM: &str = "FloorPlan401";

/// A folder holding [`TINY_ROOM`] at 96x72 views and a 64x48 encoder input (552 states, a few seconds to
/// build), under the system's temporary folder. Built once per process; a later process reuses it while
/// its build key is current (the builder checks it). Panics when the build fails: it is a fixture.
pub fn tiny_rooms() -> PathBuf {
    static ROOMS: OnceLock<PathBuf> = OnceLock::new();
    ROOMS
        .get_or_init(|| {
            let out = std::env::temp_dir().join("omt-unit-tiny-rooms");
            let opts = BuildOptions {
                out: out.clone(),
                render: RenderConfig { width: 96, height: 72, ..RenderConfig::default() },
                encoder: EncoderConfig { input_size: Some([64, 48]), ..EncoderConfig::default() },
                workers: 1,
                progress: false,
                ..BuildOptions::default()
            };
            if let Err(e) = build(&opts, &[TINY_ROOM.to_owned()]) {
                panic!("building the tiny test room into {}: {e}", out.display());
            }
            out
        })
        .clone()
}
