//! Process helpers for the fault tests: start the real binaries with their log in a file, find a
//! process's children by name in `/proc`, send signals, wait under a timeout, and read the run folder's
//! JSON files. Every child is killed when its [`Children`] guard drops, so a failed assertion leaves no
//! process behind.

use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Kills the children it holds when dropped (a failed assertion must not leave processes behind).
#[derive(Default)]
pub struct Children(pub Vec<(&'static str, Child)>);

impl Children {
    /// The child named `name`.
    pub fn get(&mut self, name: &str) -> &mut Child {
        &mut self.0.iter_mut().find(|(n, _)| *n == name).expect("child by name").1
    }

    /// Removes the child named `name` from the guard and returns it.
    pub fn take(&mut self, name: &str) -> Child {
        let i = self.0.iter().position(|(n, _)| *n == name).expect("child by name");
        self.0.remove(i).1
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

/// A free TCP port on the loopback interface.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Polls `check` every 100 ms until it gives a value; panics with `what` after `secs` seconds.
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

/// Waits for `child` to exit, at most `secs` seconds.
pub fn wait_exit(child: &mut Child, secs: u64, what: &str) -> ExitStatus {
    wait_until(secs, what, || child.try_wait().unwrap())
}

/// Sends `signal` (for example "TERM", "KILL") to process `pid`.
pub fn signal(pid: u32, signal: &str) {
    let ok = Command::new("kill").args([format!("-{signal}"), pid.to_string()]).status().unwrap().success();
    assert!(ok, "kill -{signal} {pid} failed");
}

/// Starts the built binary `bin` with `args`, its stderr (the log, at info) into `log`.
pub fn spawn(bin: &str, args: &[&str], log: &Path) -> Child {
    let log = std::fs::File::create(log).unwrap();
    Command::new(crate::bin(bin))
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

/// The whole JSON lines of a JSONL file (a line being written may be incomplete: it is left out).
pub fn lines(path: &Path) -> Vec<Value> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

/// The run's `summary.json`.
pub fn summary(run_dir: &Path) -> Value {
    let text =
        std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json written at the end");
    serde_json::from_str(&text).unwrap()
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
    .unwrap();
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
                let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
            }
        }
    }
}
