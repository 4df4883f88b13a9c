//! Helpers for omt's integration tests: locate the real binaries that `cargo build` produced, build the
//! tiny rooms the tests train and evaluate on, and run child processes under deadlines.
//!
//! Every wait on a child process goes through [`output_within`], [`status_within`], [`wait_exit`] or
//! [`wait_until`], each with a deadline after which the child is killed and the test fails naming what
//! it waited for; a [`Children`] set kills what it holds when a test fails half-way. So a hung binary
//! fails its test instead of hanging CI.
//!
//! Each test file is its own test binary (`[[test]]` entries in `Cargo.toml`), and each holds few tests:
//! the tests start real learners and actors that train and measure (queue lengths, weight versions,
//! frames), and cargo runs the test binaries one after another while the tests of one binary share it
//! as threads. On a 2-core machine two trainings side by side would starve each other and make the
//! measured tests flaky, so the tests that train must not be threads of one binary.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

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
    let output = output_within(&mut cmd, 600, "omt-sim build");
    assert!(output.status.success(), "omt-sim build failed:\n{}", String::from_utf8_lossy(&output.stderr));
}

/// A free TCP port on the loopback interface (free when asked; the OS may hand it out again later).
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind a loopback port");
    listener.local_addr().expect("the bound port").port()
}

/// Calls `check` every 100 ms until it returns `Some`, and returns that; fails the test after `secs`
/// seconds, naming `what` it waited for.
pub fn wait_until<T>(secs: u64, what: &str, mut check: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(v) = check() {
            return v;
        }
        assert!(Instant::now() < deadline, "timed out after {secs} s: {what}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Waits for `child` to exit, at most `secs` seconds (then kills it and fails the test, naming `what`).
pub fn wait_exit(child: &mut Child, secs: u64, what: &str) -> ExitStatus {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(status) = child.try_wait().expect("poll a child process") {
            return status;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("timed out after {secs} s: {what} (the process was killed)");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Runs `cmd` to its end with stdin closed and its stdout and stderr captured, as
/// [`Command::output`] does, but for at most `secs` seconds (then kills it and fails the test).
pub fn output_within(cmd: &mut Command, secs: u64, what: &str) -> Output {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {what}: {e}"));
    // Both pipes are drained while the child runs, or a child that fills one would block forever.
    let drain = |pipe: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut bytes = Vec::new();
            if let Some(mut pipe) = pipe {
                let _ = pipe.read_to_end(&mut bytes);
            }
            bytes
        })
    };
    let stdout = drain(child.stdout.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let stderr = drain(child.stderr.take().map(|p| Box::new(p) as Box<dyn Read + Send>));
    let status = wait_exit(&mut child, secs, what);
    Output {
        status,
        stdout: stdout.join().expect("the stdout reader"),
        stderr: stderr.join().expect("the stderr reader"),
    }
}

/// Runs `cmd` to its end with stdin closed (stdout and stderr as `cmd` says), as [`Command::status`]
/// does, but for at most `secs` seconds (then kills it and fails the test).
pub fn status_within(cmd: &mut Command, secs: u64, what: &str) -> ExitStatus {
    let mut child = cmd.stdin(Stdio::null()).spawn().unwrap_or_else(|e| panic!("starting {what}: {e}"));
    wait_exit(&mut child, secs, what)
}

/// Sends SIGTERM to `child` (through `kill`, itself under a deadline).
pub fn sigterm(child: &Child) {
    let pid = child.id().to_string();
    let status = status_within(Command::new("kill").args(["-TERM", &pid]), 10, "kill -TERM");
    assert!(status.success(), "kill -TERM {pid} failed");
}

/// Awaits `fut` for at most `secs` seconds; fails the test naming `what` after that.
pub async fn within<T>(secs: u64, what: &str, fut: impl std::future::IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(Duration::from_secs(secs), fut).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {secs} s: {what}"),
    }
}

/// Child processes by name, killed when the set is dropped (a failed assertion must not leave
/// processes behind).
#[derive(Debug, Default)]
pub struct Children(Vec<(&'static str, Child)>);

impl Children {
    /// Adds `child` under `name`.
    pub fn push(&mut self, name: &'static str, child: Child) {
        self.0.push((name, child));
    }

    /// The child named `name`.
    pub fn get(&mut self, name: &str) -> &mut Child {
        &mut self.0.iter_mut().find(|(n, _)| *n == name).expect("child by name").1
    }

    /// Removes the child named `name` from the set (it is no longer killed on drop).
    pub fn take(&mut self, name: &str) -> Child {
        let i = self.0.iter().position(|(n, _)| *n == name).expect("child by name");
        self.0.remove(i).1
    }

    /// Waits for the child named `name` to exit (at most `secs` seconds) and removes it from the set.
    pub fn wait_exit(&mut self, name: &str, secs: u64, what: &str) -> ExitStatus {
        // Out of the set first: wait_exit kills it itself when the deadline passes.
        let mut child = self.take(name);
        wait_exit(&mut child, secs, what)
    }
}

impl Drop for Children {
    fn drop(&mut self) {
        for (_, child) in &mut self.0 {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_child_past_its_deadline_is_killed_and_fails_the_wait() {
        let waited =
            std::panic::catch_unwind(|| status_within(Command::new("sleep").arg("30"), 1, "sleep 30"));
        let message = *waited.unwrap_err().downcast::<String>().unwrap();
        assert!(message.contains("timed out after 1 s: sleep 30"), "{message}");
        let out = output_within(Command::new("sh").args(["-c", "echo out; echo err >&2"]), 10, "sh");
        assert!(out.status.success());
        assert_eq!((out.stdout.as_slice(), out.stderr.as_slice()), (&b"out\n"[..], &b"err\n"[..]));
    }
}
