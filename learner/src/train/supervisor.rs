//! Local actors of `omt-learner train --local-actors N`: N `omt-actor` processes on this machine,
//! each restarted with exponential backoff when it exits, all killed when the learner ends.
//!
//! They never outlive the learner, however it ends: each child asks the kernel for SIGKILL when its
//! parent dies (`prctl(PR_SET_PDEATHSIG)`, Linux), so a learner killed with SIGKILL or crashing takes its
//! actors with it instead of leaving them running for ever beside the actors of its `--resume`. Each
//! start of an actor id passes `--incarnation` (its restarts so far), which enters the actor's
//! environment seed, so a restarted actor does not replay its predecessor's episodes.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

/// Supervises local `omt-actor` children: restarts a crashed one with exponential backoff.
pub(crate) struct Actors {
    children: Vec<Option<Child>>,
    command: Vec<String>,
    exe: PathBuf,
    backoff: Vec<(Duration, Option<Instant>)>,
    started: Vec<Instant>,
    /// Starts of each actor id so far, minus one (its `--incarnation`).
    incarnations: Vec<u32>,
    /// Restarts after a crash so far.
    pub(crate) restarts: u64,
}

/// Makes the child of `cmd` receive SIGKILL when the thread that spawned it ends (on Linux, the
/// learner's loop thread, so in effect when the learner process dies). A learner that died between the
/// fork and the `prctl` has already left the child to another parent: then the child does not start.
#[cfg(target_os = "linux")]
fn die_with_parent(cmd: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id();
    // SAFETY: the closure runs in the forked child before exec and calls only prctl(2) and getppid(2),
    // which are async-signal-safe; it allocates nothing (the error is built from errno or a static).
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() as u32 != parent {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
}

/// Other systems have no parent-death signal: there the actors end with the learner only when it ends
/// normally ([`Actors::kill_all`]).
#[cfg(not(target_os = "linux"))]
fn die_with_parent(_cmd: &mut Command) {}

impl Actors {
    fn spawn_one(&self, id: usize) -> Result<Child> {
        let mut cmd = Command::new(&self.exe);
        cmd.args(&self.command)
            .args(["--actor-id", &id.to_string()])
            .args(["--incarnation", &self.incarnations[id].to_string()])
            .stdin(Stdio::null());
        die_with_parent(&mut cmd);
        cmd.spawn().with_context(|| {
            format!("starting {} (fix: build it with `cargo build --release --bins`)", self.exe.display())
        })
    }

    /// Starts actors `0..n` with `command` (each also gets `--actor-id`).
    pub(crate) fn start(n: usize, command: Vec<String>) -> Result<Actors> {
        let exe = std::env::current_exe().context("locating this executable")?.with_file_name("omt-actor");
        if !exe.exists() {
            bail!("--local-actors needs {} (fix: `cargo build --release --bins`)", exe.display());
        }
        let mut a = Actors {
            children: Vec::new(),
            command,
            exe,
            backoff: Vec::new(),
            started: Vec::new(),
            incarnations: vec![0; n],
            restarts: 0,
        };
        for id in 0..n {
            let child = a.spawn_one(id)?;
            a.children.push(Some(child));
            a.backoff.push((Duration::from_secs(1), None));
            a.started.push(Instant::now());
        }
        Ok(a)
    }

    /// Restarts actors that exited; call often.
    pub(crate) fn supervise(&mut self) {
        for id in 0..self.children.len() {
            if let Some(child) = &mut self.children[id] {
                if let Ok(Some(status)) = child.try_wait() {
                    // An actor that ran a while before it crashed starts over with a short wait.
                    let wait = if self.started[id].elapsed() > Duration::from_secs(60) {
                        Duration::from_secs(1)
                    } else {
                        self.backoff[id].0
                    };
                    tracing::warn!("local actor {id} exited ({status}); restarting in {wait:?}");
                    self.children[id] = None;
                    self.backoff[id] = (wait, Some(Instant::now() + wait));
                }
            } else if let (wait, Some(at)) = self.backoff[id] {
                if Instant::now() >= at {
                    self.incarnations[id] += 1;
                    match self.spawn_one(id) {
                        Ok(c) => {
                            self.restarts += 1;
                            tracing::info!("local actor {id} restarted ({} restarts so far)", self.restarts);
                            self.children[id] = Some(c);
                            self.started[id] = Instant::now();
                        }
                        Err(e) => tracing::warn!("restarting local actor {id}: {e:#}"),
                    }
                    self.backoff[id] = ((wait * 2).min(Duration::from_secs(60)), None);
                    if self.children[id].is_none() {
                        self.backoff[id].1 = Some(Instant::now() + self.backoff[id].0);
                    }
                }
            }
        }
    }

    /// Kills every actor and waits for it.
    pub(crate) fn kill_all(&mut self) {
        for child in self.children.iter_mut().flatten() {
            // Actors keep no state worth saving; a kill is enough.
            let _ = child.kill();
            let _ = child.wait();
        }
        self.children.clear();
    }
}

impl Drop for Actors {
    fn drop(&mut self) {
        self.kill_all();
    }
}
