//! The metrics lines of a run folder: [`UpdateLine`] (`updates.jsonl`, one per update) and
//! [`EpisodeLine`] (`episodes.jsonl`, one per finished episode), and the [`Lines`] writer.
//!
//! The field names are the files' format (`docs/training.md`, `omt-learner plot`); a rename is a format
//! change. Each line goes out through a `serde_json::Value`, so its keys are sorted at every level, as the
//! files have always been written.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use crate::train::accounting::Counters;
use crate::train::LoopTimes;

/// One line of `updates.jsonl`: what one update did, and the learner's state after it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct UpdateLine {
    /// Updates of the run so far, this one included.
    pub update: u64,
    /// Frames of the run so far (real environment steps trained on).
    pub frames: u64,
    /// Seconds since this invocation started.
    pub elapsed_s: f64,
    /// Frames per second of this invocation.
    pub fps: f64,
    /// Learning rate of this update.
    pub lr: f64,
    /// Policy loss (`null` under `--consume-only`, and for models without trainable weights).
    pub policy_loss: Option<f64>,
    /// Value loss, coefficient included.
    pub value_loss: Option<f64>,
    /// Policy entropy.
    pub entropy: Option<f64>,
    /// Global gradient norm before clipping.
    pub grad_norm: Option<f64>,
    /// Learning-health metrics of the batch (`null` when nothing was trained).
    pub health: Option<crate::train::update::Health>,
    /// Rollouts in the update.
    pub rollouts: usize,
    /// Environment steps in the update.
    pub steps: usize,
    /// Mean versions between the rollouts' weights and the learner's.
    pub policy_lag_mean: f64,
    /// Largest such lag.
    pub policy_lag_max: u64,
    /// Newest weight version the update's rollouts were acted with.
    pub actor_version_max: u64,
    /// Weight version after the update (advanced when it was published).
    pub weights_version: u64,
    /// Accepted rollouts waiting in the queue.
    pub queued: usize,
    /// Rollouts dropped from the queue so far because they aged past the policy-lag limit there.
    pub dropped_in_queue: u64,
    /// The accounting counters.
    pub counters: Counters,
    /// Where the update loop's time went so far.
    pub loop_s: LoopTimes,
    /// Actors that sent rollouts in the last 5 s.
    pub actors_active: usize,
    /// The current time between two weight publications.
    pub publish_interval_ms: u64,
}

/// One line of `episodes.jsonl`: an episode that a trained rollout ended.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    /// Frames of the run when the episode was trained on.
    pub frames: u64,
    /// The actor that ran it.
    pub actor: u32,
    /// Its environment index in that actor.
    pub env: u32,
    /// The room.
    pub scene: String,
    /// The target object's name (`?` for an id outside the vocabulary).
    pub target: String,
    /// Sum of rewards.
    #[serde(rename = "return")]
    pub episode_return: f32,
    /// Steps taken.
    pub length: u32,
    /// Whether the agent chose Done with the target visible.
    pub success: bool,
    /// Success weighted by path length.
    pub spl: f32,
    /// Weight version that acted the episode's last rollout.
    pub policy_version: u64,
}

/// JSON-lines writer: each line goes out whole in one write, so a reader sees whole lines only, and a
/// failed write (a full disk) is cut back off the file, so the next line starts on a line of its own.
/// [`Lines::position`] is the end of the last whole line, which checkpoints record so that a resumed
/// run truncates the file there ([`Lines::resume`]).
pub struct Lines {
    file: File,
    path: PathBuf,
    /// Bytes of whole lines in the file.
    position: u64,
}

impl Lines {
    /// Opens `path` for appending (a resumed run continues its files).
    pub fn open(path: &Path) -> Result<Lines> {
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| {
            format!("opening {} (fix: check that the run folder is writable)", path.display())
        })?;
        let position = file.metadata().map(|m| m.len()).unwrap_or(0);
        Ok(Lines { file, path: path.to_owned(), position })
    }

    /// Opens `path` for a resumed run: truncated to `at` (the checkpoint's position) when it is longer,
    /// which drops the lines written after the checkpoint (the resumed run writes those updates again),
    /// or, without a position (a checkpoint of an older build), cut after its last whole line (a line
    /// torn by a kill would otherwise glue onto the next one). A file that cannot be cut only warns.
    pub fn resume(path: &Path, at: Option<u64>) -> Result<Lines> {
        let mut lines = Lines::open(path)?;
        let keep = match at {
            Some(at) => at.min(lines.position),
            None => std::fs::read(path).map_or(lines.position, |b| whole_lines(&b) as u64),
        };
        if keep < lines.position {
            match lines.file.set_len(keep) {
                Ok(()) => {
                    tracing::info!(
                        "{}: {} bytes after the checkpoint dropped (the resumed run writes them again)",
                        path.display(),
                        lines.position - keep
                    );
                    lines.position = keep;
                }
                Err(e) => tracing::warn!("{}: cannot truncate to the checkpoint: {e}", path.display()),
            }
        }
        Ok(lines)
    }

    /// Bytes of whole lines written so far (the file's length, unless a write failed).
    pub fn position(&self) -> u64 {
        self.position
    }

    /// Writes `line` as one JSON line. On an error the bytes that went out are cut off again.
    pub fn write<T: Serialize>(&mut self, line: &T) -> Result<()> {
        let value = serde_json::to_value(line).context("encoding a metrics line")?;
        let text = format!("{value}\n");
        match self.file.write_all(text.as_bytes()) {
            Ok(()) => {
                self.position += text.len() as u64;
                Ok(())
            }
            Err(e) => {
                // A partial line would glue onto the next one; the file may not allow it (a device).
                let _ = self.file.set_len(self.position);
                Err(e).with_context(|| format!("writing a metrics line to {}", self.path.display()))
            }
        }
    }
}

/// Bytes of `text` up to and including its last newline.
fn whole_lines(text: &[u8]) -> usize {
    text.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_keep_the_files_field_names_and_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.jsonl");
        let line = EpisodeLine {
            frames: 5,
            actor: 0,
            env: 1,
            scene: "FloorPlan401".into(),
            target: "ToiletPaper".into(),
            episode_return: -0.03,
            length: 3,
            success: false,
            spl: 0.0,
            policy_version: 2,
        };
        let mut lines = Lines::open(&path).unwrap();
        lines.write(&line).unwrap();
        lines.write(&line).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        // Sorted keys, and an f32 written as the f64 it widens to, as the json! literal wrote them.
        let want = r#"{"actor":0,"env":1,"frames":5,"length":3,"policy_version":2,"return":-0.029999999329447746,"scene":"FloorPlan401","spl":0.0,"success":false,"target":"ToiletPaper"}"#;
        assert_eq!(text.lines().collect::<Vec<_>>(), [want, want]);
        let back: EpisodeLine = serde_json::from_str(want).unwrap();
        assert_eq!(back, line);
    }

    #[test]
    fn a_resumed_file_is_cut_at_the_checkpoint_or_after_its_last_whole_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("updates.jsonl");
        let mut lines = Lines::open(&path).unwrap();
        lines.write(&serde_json::json!({"update": 1})).unwrap();
        let at = lines.position();
        lines.write(&serde_json::json!({"update": 2})).unwrap();
        drop(lines);
        std::fs::write(&path, std::fs::read_to_string(&path).unwrap() + "{\"upd").unwrap();
        let lines = Lines::resume(&path, None).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"update\":1}\n{\"update\":2}\n");
        assert_eq!(lines.position(), 26);
        drop(lines);
        let mut lines = Lines::resume(&path, Some(at)).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"update\":1}\n");
        lines.write(&serde_json::json!({"update": 2})).unwrap();
        assert_eq!(lines.position(), 26);
    }
}
