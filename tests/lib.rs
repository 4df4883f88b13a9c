//! Helpers for omt's integration tests: locate the real binaries that `cargo build` produced.

use std::path::PathBuf;

/// Path of the built binary `name` (for example `omt-sim`) in the same target profile folder as this
/// test executable. The test command builds the binaries first (`deploy/test.sh`).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test-exe> -> target/<profile>/<name>
    let dir = exe.parent().and_then(|d| d.parent()).expect("target profile folder");
    let path = dir.join(name);
    assert!(path.exists(), "{} not built: run `cargo build --release --bins` first", path.display());
    path
}
