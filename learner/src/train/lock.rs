//! The run folder's lock: one learner at a time writes a run folder's checkpoints and metrics.
//!
//! Two learners on one folder (a second `--resume` while the first still runs, or a zombie beside its
//! successor) would interleave their metrics lines and prune each other's checkpoints. The learner holds
//! an exclusive `flock(2)` on `<run>/learner.lock` for as long as it runs; the kernel releases it when
//! the process ends, however it ends (a kill -9 leaves no stale lock to clean up). The file holds the
//! holder's pid, for the message a second learner gets.

use std::fs::File;
use std::io::{Read, Seek, Write};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

/// The lock file's name in a run folder.
pub const LOCK_FILE: &str = "learner.lock";

/// A held lock on a run folder; dropping it releases the lock.
#[derive(Debug)]
pub struct RunLock {
    _file: File,
    path: PathBuf,
}

impl RunLock {
    /// Takes the lock of run folder `dir` (which must exist), or fails at once naming the folder, the
    /// pid holding it and the fix.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        let path = dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening the run folder's lock {}", path.display()))?;
        // SAFETY: flock(2) on a descriptor this function owns; it touches no memory of ours.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let e = std::io::Error::last_os_error();
            if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                bail!(
                    "run folder {} is in use by another learner (pid {}, lock {}): two learners would \
                     interleave its metrics and prune each other's checkpoints (fix: stop that learner first, \
                     or give this one another --run-dir)",
                    dir.display(),
                    holder.trim(),
                    path.display()
                );
            }
            return Err(e).with_context(|| format!("locking {}", path.display()));
        }
        let pid = std::process::id().to_string();
        let wrote = file.set_len(0).and_then(|_| file.rewind()).and_then(|_| file.write_all(pid.as_bytes()));
        if let Err(e) = wrote {
            tracing::warn!("writing the pid into {}: {e}", path.display());
        }
        Ok(RunLock { _file: file, path })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_held_lock_refuses_a_second_holder_until_it_is_released() {
        let dir = tempfile::tempdir().unwrap();
        let first = RunLock::acquire(dir.path()).unwrap();
        assert_eq!(std::fs::read_to_string(first.path()).unwrap(), std::process::id().to_string());
        // flock is per open file description: a second open in this process is refused too.
        let e = format!("{:#}", RunLock::acquire(dir.path()).unwrap_err());
        assert!(
            e.contains("in use by another learner") && e.contains(&std::process::id().to_string()),
            "{e}"
        );
        drop(first);
        RunLock::acquire(dir.path()).unwrap();
    }
}
