//! Process helpers of the integration tests: start the real binaries with their log in a file, run
//! commands and wait for children under deadlines, find a process's children by name in `/proc`, read
//! a process's memory, threads and open file descriptors there, send signals, and read the run folder's
//! JSON files.
//!
//! Every wait on a child process goes through [`output_within`], [`status_within`], [`wait_exit`] or
//! [`wait_until`], each with a deadline after which the child is killed and the test fails naming what
//! it waited for; a [`Children`] guard kills what it holds when a test fails half-way, and [`Strays`]
//! the grandchildren it found. So a hung binary fails its test instead of hanging CI.

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Child processes by name, killed when the guard drops (a failed assertion must not leave processes
/// behind).
#[derive(Debug, Default)]
pub struct Children(pub Vec<(&'static str, Child)>);

impl Children {
    /// Adds `child` under `name`.
    pub fn push(&mut self, name: &'static str, child: Child) {
        self.0.push((name, child));
    }

    /// The child named `name`.
    pub fn get(&mut self, name: &str) -> &mut Child {
        &mut self.0.iter_mut().find(|(n, _)| *n == name).expect("child by name").1
    }

    /// Removes the child named `name` from the guard and returns it.
    pub fn take(&mut self, name: &str) -> Child {
        let i = self.0.iter().position(|(n, _)| *n == name).expect("child by name");
        self.0.remove(i).1
    }

    /// Waits for the child named `name` to exit (at most `secs` seconds) and removes it from the guard.
    pub fn wait_exit(&mut self, name: &str, secs: u64, what: &str) -> ExitStatus {
        // Out of the guard first: wait_exit kills it itself when the deadline passes.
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

/// `child`'s exit status, waited for at most `secs` seconds; `None` (the child killed) after that. For
/// waits whose deadline is not a failure (cleanup in `Drop`); [`wait_exit`] fails the test instead.
pub fn exit_within(child: &mut Child, secs: u64) -> Option<ExitStatus> {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Ok(Some(status)) = child.try_wait() {
            return Some(status);
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            return None;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Waits for `child` to exit, at most `secs` seconds (then kills it and fails the test, naming `what`).
pub fn wait_exit(child: &mut Child, secs: u64, what: &str) -> ExitStatus {
    exit_within(child, secs)
        .unwrap_or_else(|| panic!("timed out after {secs} s: {what} (the process was killed)"))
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

/// Sends `signal` (for example "TERM", "KILL") to process `pid` (through `kill`, itself under a
/// deadline).
pub fn signal(pid: u32, signal: &str) {
    let mut kill = Command::new("kill");
    kill.args([format!("-{signal}"), pid.to_string()]);
    let ok = status_within(&mut kill, 10, "kill").success();
    assert!(ok, "kill -{signal} {pid} failed");
}

/// Sends SIGTERM to `child`.
pub fn sigterm(child: &Child) {
    signal(child.id(), "TERM");
}

/// Awaits `fut` for at most `secs` seconds; fails the test naming `what` after that.
pub async fn within<T>(secs: u64, what: &str, fut: impl std::future::IntoFuture<Output = T>) -> T {
    match tokio::time::timeout(Duration::from_secs(secs), fut).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {secs} s: {what}"),
    }
}

/// Starts the built binary `bin` with `args`, its stderr (the log, at info) into `log`.
pub fn spawn(bin: &str, args: &[&str], log: &Path) -> Child {
    spawn_exe(&crate::bin(bin), args, log)
}

/// [`spawn`] of the executable at `exe`.
pub fn spawn_exe(exe: &Path, args: &[&str], log: &Path) -> Child {
    let bin = exe.display();
    let log = std::fs::File::create(log).expect("creating the log file");
    Command::new(exe)
        .args(args)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap_or_else(|e| panic!("starting {bin}: {e}"))
}

/// `(pid, parent pid, state, command name)` of process `pid` from `/proc/<pid>/stat`, when it exists.
fn stat(pid: u32) -> Option<(u32, u32, char, String)> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let (head, rest) = text.rsplit_once(')')?;
    let comm = head.split_once('(')?.1.to_owned();
    let mut fields = rest.split_whitespace();
    let state = fields.next()?.chars().next()?;
    let ppid = fields.next()?.parse().ok()?;
    Some((pid, ppid, state, comm))
}

/// Whether process `pid` is running (a zombie, dead but not yet reaped, is not).
pub fn alive(pid: u32) -> bool {
    stat(pid).is_some_and(|(_, _, state, _)| state != 'Z' && state != 'X')
}

/// The running children of `parent` whose command name is `name` (at most 15 characters, as the
/// kernel keeps it).
pub fn children_named(parent: u32, name: &str) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else { return Vec::new() };
    let mut pids: Vec<u32> = dir
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter_map(stat)
        .filter(|(_, ppid, state, comm)| *ppid == parent && *state != 'Z' && comm == name)
        .map(|(pid, ..)| pid)
        .collect();
    pids.sort();
    pids
}

/// The arguments process `pid` was started with (empty once it is gone).
pub fn cmdline(pid: u32) -> Vec<String> {
    let bytes = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
    bytes
        .split(|&b| b == 0)
        .filter(|a| !a.is_empty())
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect()
}

/// The kernel's figures of one process at one moment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Usage {
    /// Resident memory (`VmRSS` of `/proc/<pid>/status`), KiB.
    pub rss_kib: u64,
    /// Threads (`Threads` of the same file).
    pub threads: u64,
    /// Open file descriptors (entries of `/proc/<pid>/fd`).
    pub fds: u64,
}

/// [`Usage`] of process `pid`, while it runs.
pub fn usage(pid: u32) -> Option<Usage> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        let line = status.lines().find(|l| l.starts_with(name))?;
        line[name.len()..].split_whitespace().next()?.parse::<u64>().ok()
    };
    let (rss_kib, threads) = (field("VmRSS:")?, field("Threads:")?);
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some(Usage { rss_kib, threads, fds })
}

/// The whole JSON lines of a JSONL file (a line being written may be incomplete: it is left out).
pub fn lines(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

/// The run's `summary.json`.
pub fn summary(run_dir: &Path) -> Value {
    let text =
        std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json written at the end");
    serde_json::from_str(&text).expect("summary.json is JSON")
}

/// A config file for a tiny run in `dir` on the rooms in `rooms` (`FloorPlan401`), run id `run`, with
/// `extra` TOML appended (it may add fields to the tables opened last: `[zenoh]`).
pub fn tiny_config(dir: &Path, rooms: &Path, run: &str, extra: &str) -> std::path::PathBuf {
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        format!(
            "preset = \"quick\"\n[model]\nkind = \"omt\"\nmemory = 4\n[run]\nid = \"{run}\"\ndir = {:?}\n\
             [env]\ndataset_dir = {:?}\nrooms = [\"FloorPlan401\"]\n\
             [learner]\ncheckpoint_every_updates = 5\npublish_interval_ms = 100\n[actor]\nenvs = 2\nnice = 0\n\
             [zenoh]\nconnect_timeout_ms = 2000\n{extra}",
            dir.join("runs").display().to_string(),
            rooms.display().to_string()
        ),
    )
    .expect("writing the tiny config");
    config
}

/// Processes this test did not start itself (grandchildren found with [`children_named`]), killed with
/// SIGKILL when dropped if still running: an orphan a failing test found must not outlive it.
#[derive(Default)]
pub struct Strays(pub Vec<u32>);

impl Drop for Strays {
    fn drop(&mut self) {
        for &pid in &self.0 {
            if alive(pid) {
                // Only pids this test saw as children of its own learner.
                if let Ok(mut kill) = Command::new("kill").args(["-KILL", &pid.to_string()]).spawn() {
                    let _ = exit_within(&mut kill, 10);
                }
            }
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

    #[test]
    fn the_usage_and_arguments_of_this_process_are_read() {
        let me = std::process::id();
        let u = usage(me).unwrap();
        // stdin, stdout and stderr at least; a Rust test runs on more than one thread.
        assert!(u.rss_kib > 0 && u.fds >= 3 && u.threads >= 1, "{u:?}");
        assert!(cmdline(me)[0].contains("omt_tests"), "{:?}", cmdline(me));
        assert_eq!(usage(u32::MAX), None);
    }
}
