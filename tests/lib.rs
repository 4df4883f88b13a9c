//! Helpers for omt's integration tests: locate the real binaries that `cargo build` produced, and build
//! the tiny rooms the tests train and evaluate on; [`process`] starts, finds and signals processes for
//! the fault tests.

use std::path::PathBuf;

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
pub fn build_tiny_rooms(out: &std::path::Path, scenes: &str) {
    build_tiny_rooms_with(out, scenes, &[]);
}

/// [`build_tiny_rooms`] with more `omt-sim build` options, for example `--visibility-distance 1.0`.
pub fn build_tiny_rooms_with(out: &std::path::Path, scenes: &str, extra: &[&str]) {
    let output = std::process::Command::new(bin("omt-sim"))
        .args(["build", "--scenes", scenes, "--width", "96", "--height", "72", "--input-size", "64x48"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .stdin(std::process::Stdio::null())
        .output()
        .expect("run omt-sim build");
    assert!(output.status.success(), "omt-sim build failed:\n{}", String::from_utf8_lossy(&output.stderr));
}
