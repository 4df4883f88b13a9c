//! Helpers for omt's integration tests: locate the real binaries that `cargo build` produced, build the
//! tiny rooms the tests train and evaluate on; [`process`] runs, waits for and signals processes, every
//! wait under a deadline, and reads their memory and file descriptors; [`hostile`] is the hostile Zenoh
//! session and the payloads it forges, shared by `faults.rs` and the soak (`soak.rs`).
//!
//! Each test file is its own test binary (`[[test]]` entries in `Cargo.toml`), and each holds few tests:
//! the tests start real learners and actors that train and measure (queue lengths, weight versions,
//! frames), and cargo runs the test binaries one after another while the tests of one binary share it
//! as threads. On a 2-core machine two trainings side by side would starve each other and make the
//! measured tests flaky, so the tests that train must not be threads of one binary.

use std::path::{Path, PathBuf};
use std::process::Command;

pub mod hostile;
pub mod process;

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

/// Builds `scenes` (comma-separated room names) with the real `omt-sim build` into `out` at the tiny size
/// the integration tests use (96x72 views, 64x48 encoder input); panics with omt-sim's stderr on failure.
pub fn build_tiny_rooms(out: &Path, scenes: &str) {
    build_tiny_rooms_with(out, scenes, &[]);
}

/// [`build_tiny_rooms`] with more `omt-sim build` options, for example `--visibility-distance 1.0`.
pub fn build_tiny_rooms_with(out: &Path, scenes: &str, extra: &[&str]) {
    let mut cmd = Command::new(bin("omt-sim"));
    cmd.args(["build", "--scenes", scenes, "--width", "96", "--height", "72", "--input-size", "64x48"])
        .args(extra)
        .arg("--out")
        .arg(out);
    let output = process::output_within(&mut cmd, 600, "omt-sim build");
    assert!(output.status.success(), "omt-sim build failed:\n{}", String::from_utf8_lossy(&output.stderr));
}
