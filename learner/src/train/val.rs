//! Evaluation during training: every `eval.every_frames` frames the run measures its current weights on
//! the val rooms, so that a user watches held-out success while it trains and keeps the checkpoint that
//! did best there (`docs/evaluation.md`, "Evaluation during training").
//!
//! The learner only takes a snapshot: after the first update at or past each multiple k of
//! `every_frames` it writes its state as `val/snapshot-<k>.safetensors` (a checkpoint, atomically,
//! refused when not finite). One child `omt-learner eval --nice <eval.nice>` at a time evaluates the
//! oldest snapshot on the val rooms with `eval.episodes` seeded episodes per (room, target), the same
//! episodes every time, writing into `val/eval-<k>/` and logging to `val/eval-<k>.log`; the loop polls
//! it without waiting. A finished evaluation appends one [`ValLine`] to `val.jsonl` (SR and SPL, or the
//! error of a failed one), writes `val/sr` and `val/spl` to the run's TensorBoard file, and either
//! renames its snapshot to `best.safetensors` (the best SR so far, SPL breaking ties) or deletes it. A
//! failed evaluation is logged and counted and never stops training; it is not retried.
//!
//! The files are the schedule's state, so a resumed run continues it: an evaluation with a line in
//! `val.jsonl` is done (never repeated), a snapshot without one was pending or running at the stop and
//! is evaluated after the resume, and the next evaluation is the one after the highest done or pending.
//! When the run reaches its frame budget the learner waits for the evaluations still to do; any other
//! stop (a signal, `--max-seconds`, `--max-frames`) kills the running child and leaves its snapshot for
//! the resume.

use std::collections::{BTreeSet, VecDeque};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use omt_common::config::{Config, ValConfig};
use omt_common::objects::{split_of, Split};
use serde::{Deserialize, Serialize};

use crate::eval::EvalSummary;
use crate::train::checkpoint::{self, Checkpoint};
use crate::train::metrics::Lines;
use crate::train::tb::TbWriter;

/// The run folder's file of evaluation results, one [`ValLine`] each.
pub const VAL_JSONL: &str = "val.jsonl";
/// The run folder's best-by-val checkpoint.
pub const BEST: &str = "best.safetensors";
/// The run folder's folder of snapshots, evaluation outputs and logs.
pub const VAL_DIR: &str = "val";

/// One evaluation's line in `val.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValLine {
    /// Which evaluation: the k of its `k x every_frames`.
    pub eval: u64,
    /// `k x every_frames`, the frames at which it was due.
    pub due_frames: u64,
    /// Frames of the evaluated weights (the first update at or past `due_frames`).
    pub frames: u64,
    /// Updates of the evaluated weights.
    pub updates: u64,
    /// Success rate in percent over all episodes (`None` for a failed evaluation).
    pub sr: Option<f64>,
    /// SPL in percent.
    pub spl: Option<f64>,
    /// SR of the episodes with d* >= 5.
    pub long_sr: Option<f64>,
    /// SPL of the episodes with d* >= 5.
    pub long_spl: Option<f64>,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Rooms evaluated (val rooms only).
    pub rooms: Vec<String>,
    /// Seed of the episodes.
    pub seed: u64,
    /// Wall time of the evaluating process, seconds.
    pub elapsed_s: f64,
    /// Unix time at which it finished.
    pub time: u64,
    /// Whether these weights became `best.safetensors`.
    pub best: bool,
    /// Why it failed, for a failed evaluation.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// What the evaluations of a run came to, for `summary.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ValTotals {
    /// Evaluations finished with a result (this invocation and the ones before).
    pub done: u64,
    /// Evaluations that failed (logged, counted, not retried).
    pub failed: u64,
    /// Snapshots left to evaluate after a resume (pending or running at the stop).
    pub pending: u64,
    /// The best SR so far (percent) and the frames of its weights.
    pub best_sr: Option<f64>,
    /// Frames of the best weights.
    pub best_frames: Option<u64>,
}

/// The evaluation due after an update that reached `frames`, when the last one triggered was `last`:
/// `Some(k)` for the highest multiple `k x every` at or below `frames` above `last`; never with `every`
/// 0 (off). The config keeps `every` at least one update's frames, so no multiple is passed over.
pub fn due(every: u64, last: u64, frames: u64) -> Option<u64> {
    if every == 0 {
        return None;
    }
    let k = frames / every;
    (k > last).then_some(k)
}

/// A snapshot waiting for its evaluation.
#[derive(Clone, Debug)]
struct Pending {
    k: u64,
    snapshot: PathBuf,
    frames: u64,
    updates: u64,
}

/// The evaluation in progress.
struct Running {
    pending: Pending,
    child: Child,
    out: PathBuf,
    log: PathBuf,
    started: Instant,
}

/// The schedule of one run's evaluations during training (see the module docs).
pub struct ValSchedule {
    config: ValConfig,
    /// The val rooms, checked.
    rooms: Vec<String>,
    dataset_dir: PathBuf,
    run_dir: PathBuf,
    exe: PathBuf,
    lines: Option<Lines>,
    /// The highest evaluation triggered (done, pending or running).
    last: u64,
    queue: VecDeque<Pending>,
    running: Option<Running>,
    /// SR and SPL of `best.safetensors`.
    best: Option<(f64, f64)>,
    totals: ValTotals,
}

fn snapshot_name(k: u64) -> String {
    format!("snapshot-{k:06}.safetensors")
}

fn snapshot_k(name: &str) -> Option<u64> {
    name.strip_prefix("snapshot-")?.strip_suffix(".safetensors")?.parse().ok()
}

fn unix_secs() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// Whether `(sr, spl)` beats `best`: a higher SR, or the same SR and a higher SPL.
fn better(sr: f64, spl: f64, best: Option<(f64, f64)>) -> bool {
    best.is_none_or(|(b_sr, b_spl)| sr > b_sr || (sr == b_sr && spl > b_spl))
}

/// The lines of `val.jsonl` in `run_dir` (a torn last line, from a kill, is left out).
pub fn read_lines(run_dir: &Path) -> Result<Vec<ValLine>> {
    let path = run_dir.join(VAL_JSONL);
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let complete = text.rfind('\n').map_or("", |i| &text[..i]);
    complete
        .lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).with_context(|| {
                format!(
                    "{} line {}: not an evaluation line (fix: restore the file, or move it away to start the run's evaluations afresh)",
                    path.display(),
                    i + 1
                )
            })
        })
        .collect()
}

impl ValSchedule {
    /// The schedule of the run in `run_dir` under `config`, `None` when `eval.every_frames` is 0. It
    /// refuses rooms outside the val split, naming the room and the fix; rooms not built in
    /// `env.dataset_dir` only warn (with the build command): training goes on, and each evaluation fails
    /// with the same message until they are built. A resumed run (`resume`) continues from the run
    /// folder's `val.jsonl` and snapshots; `exe` is the `omt-learner` that evaluates.
    pub fn open(run_dir: &Path, config: &Config, resume: bool, exe: PathBuf) -> Result<Option<ValSchedule>> {
        let c = &config.eval;
        if c.every_frames == 0 {
            return Ok(None);
        }
        let rooms = c.val_rooms().map_err(|e| anyhow::anyhow!("{e}"))?;
        if let Err(e) = crate::eval::check_rooms_built(&config.env.dataset_dir, &rooms) {
            tracing::warn!("eval.rooms: {e:#}; until they are built every evaluation during training fails");
        }
        let mut s = ValSchedule {
            config: c.clone(),
            rooms,
            dataset_dir: config.env.dataset_dir.clone(),
            run_dir: run_dir.to_owned(),
            exe,
            lines: None,
            last: 0,
            queue: VecDeque::new(),
            running: None,
            best: None,
            totals: ValTotals::default(),
        };
        if resume {
            s.resume_state()?;
        }
        let path = run_dir.join(VAL_JSONL);
        s.lines = Some(if resume { Lines::resume(&path, None)? } else { Lines::open(&path)? });
        tracing::info!(
            "evaluation during training: every {} frames on {} val rooms, {} episodes per (room, target), seed {}, nice {}{}",
            c.every_frames,
            s.rooms.len(),
            c.episodes,
            c.seed,
            c.nice,
            if s.queue.is_empty() { String::new() } else { format!("; {} pending from before the resume", s.queue.len()) }
        );
        Ok(Some(s))
    }

    /// Reads what the run folder says was done and what is pending.
    fn resume_state(&mut self) -> Result<()> {
        let lines = read_lines(&self.run_dir)?;
        let done: BTreeSet<u64> = lines.iter().map(|l| l.eval).collect();
        for l in &lines {
            match (l.sr, l.spl) {
                (Some(sr), Some(spl)) if l.error.is_none() => {
                    self.totals.done += 1;
                    if better(sr, spl, self.best) {
                        self.best = Some((sr, spl));
                        self.totals.best_sr = Some(sr);
                        self.totals.best_frames = Some(l.frames);
                    }
                }
                _ => self.totals.failed += 1,
            }
        }
        self.last = done.iter().copied().max().unwrap_or(0);
        let dir = self.run_dir.join(VAL_DIR);
        let mut snapshots: Vec<(u64, PathBuf)> = match std::fs::read_dir(&dir) {
            Ok(entries) => entries
                .filter_map(|e| e.ok())
                .filter_map(|e| Some((snapshot_k(e.file_name().to_str()?)?, e.path())))
                .collect(),
            Err(_) => Vec::new(),
        };
        snapshots.sort();
        for (k, path) in snapshots {
            if done.contains(&k) {
                // Its line was written, the stop came before the snapshot was removed.
                let _ = std::fs::remove_file(&path);
                continue;
            }
            self.last = self.last.max(k);
            match checkpoint::read(&path) {
                Ok(c) => self.queue.push_back(Pending {
                    k,
                    snapshot: path,
                    frames: c.meta.frames,
                    updates: c.meta.updates,
                }),
                Err(e) => {
                    let due = k * self.config.every_frames;
                    let p = Pending { k, snapshot: path, frames: due, updates: 0 };
                    self.record_failure(&p, format!("the snapshot does not read back: {e}"));
                }
            }
        }
        self.totals.pending = self.queue.len() as u64;
        Ok(())
    }

    /// The evaluation due after an update that reached `frames`, if one is (then it counts as triggered:
    /// the caller writes its snapshot with [`ValSchedule::snapshot`]).
    pub fn due(&mut self, frames: u64) -> Option<u64> {
        let k = due(self.config.every_frames, self.last, frames)?;
        self.last = k;
        Some(k)
    }

    /// Writes `state` as evaluation `k`'s snapshot and queues it; a snapshot that cannot be written
    /// (not finite, a full disk) is a failed evaluation.
    pub fn snapshot(&mut self, k: u64, state: &Checkpoint) {
        let dir = self.run_dir.join(VAL_DIR);
        let (frames, updates) = (state.meta.frames, state.meta.updates);
        match checkpoint::write_named(&dir, &snapshot_name(k), state) {
            Ok(snapshot) => {
                tracing::info!(
                    "evaluation {k} due at {} frames: snapshot of {frames} frames",
                    k * self.config.every_frames
                );
                self.queue.push_back(Pending { k, snapshot, frames, updates });
                if self.queue.len() > 1 {
                    tracing::warn!(
                        "{} evaluations wait for the one running: each takes longer than eval.every_frames frames of training (fix: raise eval.every_frames or lower eval.episodes)",
                        self.queue.len()
                    );
                }
            }
            Err(e) => {
                let p = Pending { k, snapshot: dir.join(snapshot_name(k)), frames, updates };
                self.record_failure(&p, format!("writing the snapshot: {e}"));
            }
        }
    }

    /// Reaps a finished evaluation (its line, TensorBoard scalars, best checkpoint) and starts the next
    /// one; never blocks and never fails (failures are recorded).
    pub fn poll(&mut self, tb: &mut TbWriter) {
        if let Some(r) = &mut self.running {
            match r.child.try_wait() {
                Ok(None) => return,
                Ok(Some(status)) => {
                    if let Some(r) = self.running.take() {
                        self.reap(r, status, tb);
                    }
                }
                Err(e) => {
                    if let Some(mut r) = self.running.take() {
                        let _ = r.child.kill();
                        let _ = r.child.wait();
                        self.record_failure(&r.pending, format!("waiting for the evaluating process: {e}"));
                    }
                }
            }
        }
        while self.running.is_none() {
            let Some(p) = self.queue.pop_front() else { break };
            match self.start(&p) {
                Ok(r) => self.running = Some(r),
                Err(e) => self.record_failure(&p, format!("{e:#}")),
            }
        }
    }

    /// The `omt-learner eval` arguments of `p` into `out`.
    fn eval_args(&self, p: &Pending, out: &Path) -> Vec<std::ffi::OsString> {
        let c = &self.config;
        let mut v: Vec<std::ffi::OsString> =
            vec!["eval".into(), "--checkpoint".into(), p.snapshot.clone().into()];
        v.extend(["--label".into(), format!("val-{}", p.k).into()]);
        v.extend([
            "--dataset".into(),
            self.dataset_dir.clone().into(),
            "--scenes".into(),
            self.rooms.join(",").into(),
        ]);
        v.extend([
            "--episodes".into(),
            c.episodes.to_string().into(),
            "--seed".into(),
            c.seed.to_string().into(),
        ]);
        v.extend(["--envs".into(), c.envs.to_string().into(), "--workers".into(), "1".into()]);
        v.extend(["--device".into(), "cpu".into(), "--nice".into(), c.nice.to_string().into()]);
        v.extend(["--out".into(), out.to_owned().into()]);
        v
    }

    fn start(&self, p: &Pending) -> Result<Running> {
        let dir = self.run_dir.join(VAL_DIR);
        let out = dir.join(format!("eval-{:06}", p.k));
        let log = dir.join(format!("eval-{:06}.log", p.k));
        let file = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let err = file.try_clone().with_context(|| format!("opening {} twice", log.display()))?;
        let child = Command::new(&self.exe)
            .args(self.eval_args(p, &out))
            .stdin(Stdio::null())
            .stdout(file)
            .stderr(err)
            .spawn()
            .with_context(|| format!("starting {} eval", self.exe.display()))?;
        tracing::info!(
            "evaluation {} of {} frames started (pid {}, log {})",
            p.k,
            p.frames,
            child.id(),
            log.display()
        );
        Ok(Running { pending: p.clone(), child, out, log, started: Instant::now() })
    }

    fn reap(&mut self, r: Running, status: ExitStatus, tb: &mut TbWriter) {
        let result = self.result_of(&r, status);
        let summary = match result {
            Ok(s) => s,
            Err(e) => return self.record_failure(&r.pending, format!("{e:#}")),
        };
        let (sr, spl) = (summary.all.overall.sr.unwrap_or(0.0), summary.all.overall.spl.unwrap_or(0.0));
        let p = &r.pending;
        let best = better(sr, spl, self.best) && self.promote(&p.snapshot);
        if !best {
            let _ = std::fs::remove_file(&p.snapshot);
        }
        let line = ValLine {
            eval: p.k,
            due_frames: p.k * self.config.every_frames,
            frames: p.frames,
            updates: p.updates,
            sr: Some(sr),
            spl: Some(spl),
            long_sr: summary.long.overall.sr,
            long_spl: summary.long.overall.spl,
            episodes: summary.episodes,
            rooms: summary.scenes.clone(),
            seed: summary.seed,
            elapsed_s: summary.elapsed_s,
            time: unix_secs(),
            best,
            error: None,
        };
        if best {
            self.best = Some((sr, spl));
            self.totals.best_sr = Some(sr);
            self.totals.best_frames = Some(p.frames);
        }
        self.totals.done += 1;
        tracing::info!(
            "evaluation {} ({} frames) on {} val rooms: SR {sr:.1} %, SPL {spl:.1} % in {:.0} s{}",
            p.k,
            p.frames,
            line.rooms.len(),
            r.started.elapsed().as_secs_f64(),
            if best { " (best so far: best.safetensors)" } else { "" }
        );
        self.write_line(&line);
        let written = serde_json::to_value(&line)
            .map_err(|e| e.to_string())
            .and_then(|v| tb.val_line(&v).map_err(|e| e.to_string()));
        if let Err(e) = written {
            tracing::warn!("writing the evaluation's TensorBoard scalars: {e}");
        }
    }

    /// The summary of a finished evaluating process, checked to be of val rooms only.
    fn result_of(&self, r: &Running, status: ExitStatus) -> Result<EvalSummary> {
        if !status.success() {
            let how = status.signal().map_or_else(|| status.to_string(), |s| format!("killed by signal {s}"));
            bail!("the evaluating process failed ({how}); its log is {}", r.log.display());
        }
        let path = r.out.join("summary.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        let summary: EvalSummary =
            serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
        let unseen = summary.scenes.iter().find(|s| {
            let n = s.strip_prefix("FloorPlan").and_then(|n| n.parse().ok());
            n.and_then(split_of) != Some(Split::Val)
        });
        if let Some(room) = unseen {
            bail!("the evaluation ran on {room}, not a val room (a bug: eval.rooms holds val rooms only)");
        }
        Ok(summary)
    }

    /// Renames `snapshot` to the run's `best.safetensors` (atomically, the folder synced); false, with
    /// a warning, when that fails (the previous best stays).
    fn promote(&self, snapshot: &Path) -> bool {
        let best = self.run_dir.join(BEST);
        let moved = std::fs::rename(snapshot, &best)
            .and_then(|()| std::fs::File::open(&self.run_dir).and_then(|d| d.sync_all()));
        match moved {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!(
                    "keeping {} as {}: {e} (the previous best stays)",
                    snapshot.display(),
                    best.display()
                );
                false
            }
        }
    }

    fn record_failure(&mut self, p: &Pending, error: String) {
        let _ = std::fs::remove_file(&p.snapshot);
        self.totals.failed += 1;
        tracing::error!(
            "evaluation {} of {} frames failed ({} failed so far; training goes on): {error}",
            p.k,
            p.frames,
            self.totals.failed
        );
        let line = ValLine {
            eval: p.k,
            due_frames: p.k * self.config.every_frames,
            frames: p.frames,
            updates: p.updates,
            sr: None,
            spl: None,
            long_sr: None,
            long_spl: None,
            episodes: 0,
            rooms: self.rooms.clone(),
            seed: self.config.seed,
            elapsed_s: 0.0,
            time: unix_secs(),
            best: false,
            error: Some(error),
        };
        self.write_line(&line);
    }

    fn write_line(&mut self, line: &ValLine) {
        let written = match &mut self.lines {
            Some(lines) => lines.write(line),
            // Before the file is open (a failed snapshot found at resume): append directly.
            None => Lines::open(&self.run_dir.join(VAL_JSONL)).and_then(|mut l| l.write(line)),
        };
        if let Err(e) = written {
            tracing::error!("{e:#} (evaluation {} is not recorded; a resume evaluates it again)", line.eval);
        }
    }

    /// Ends the schedule at the end of the run: with `complete` (the frame budget is reached) it waits
    /// for every evaluation still to do, until `stop` (a signal) is set; otherwise, or then, it kills
    /// the running one, whose snapshot stays for the resume with the others pending. Returns the totals.
    pub fn finish(mut self, complete: bool, tb: &mut TbWriter, stop: &AtomicBool) -> ValTotals {
        if complete {
            let left = self.queue.len() + usize::from(self.running.is_some());
            if left > 0 {
                tracing::info!("waiting for the last {left} evaluation(s) during training (Ctrl-C leaves them for --resume)");
            }
            loop {
                self.poll(tb);
                if (self.running.is_none() && self.queue.is_empty()) || stop.load(Ordering::SeqCst) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        self.stop_running();
        self.totals.pending = self.queue.len() as u64;
        std::mem::take(&mut self.totals)
    }

    /// Kills the running evaluation, if any; its snapshot stays for the resume.
    fn stop_running(&mut self) {
        if let Some(mut r) = self.running.take() {
            tracing::info!(
                "stopping evaluation {} of {} frames; {} stays for the resume",
                r.pending.k,
                r.pending.frames,
                r.pending.snapshot.display()
            );
            let _ = r.child.kill();
            let _ = r.child.wait();
            self.queue.push_front(r.pending);
        }
    }
}

impl Drop for ValSchedule {
    /// A learner that ends by an error leaves no evaluating process behind.
    fn drop(&mut self) {
        self.stop_running();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_evaluation_is_due_once_per_multiple_of_every_frames() {
        // Off.
        assert_eq!(due(0, 0, 1_000_000), None);
        // Updates of 80 frames: the first update at or past 250 triggers 1, the next ones nothing.
        let (mut last, mut fired) = (0, Vec::new());
        for frames in (80..=1040).step_by(80) {
            if let Some(k) = due(250, last, frames) {
                last = k;
                fired.push((k, frames));
            }
        }
        assert_eq!(fired, vec![(1, 320), (2, 560), (3, 800), (4, 1040)]);
        // Exactly at a multiple.
        assert_eq!(due(100, 0, 100), Some(1));
        assert_eq!(due(100, 1, 199), None);
        // A resumed run whose evaluation 3 is done or pending does not trigger it again.
        assert_eq!(due(100, 3, 350), None);
        assert_eq!(due(100, 3, 400), Some(4));
    }

    #[test]
    fn the_best_is_the_highest_sr_then_spl() {
        assert!(better(10.0, 5.0, None));
        assert!(better(11.0, 1.0, Some((10.0, 5.0))));
        assert!(better(10.0, 6.0, Some((10.0, 5.0))));
        assert!(!better(10.0, 5.0, Some((10.0, 5.0))), "a tie keeps the earlier");
        assert!(!better(9.0, 9.0, Some((10.0, 5.0))));
    }

    #[test]
    fn snapshot_names_read_back() {
        assert_eq!(snapshot_k(&snapshot_name(12)), Some(12));
        assert_eq!(snapshot_k("ckpt-000000000012.safetensors"), None);
        assert_eq!(snapshot_k(".snapshot-000012.safetensors.tmp"), None);
    }

    #[test]
    fn the_schedule_refuses_eval_rooms_naming_the_room_and_the_fix() {
        let mut config = Config::preset(omt_common::config::Preset::Quick);
        config.eval.every_frames = 1000;
        config.eval.rooms = vec!["FloorPlan21".into(), "FloorPlan424".into()];
        let tmp = tempfile::tempdir().unwrap();
        let e =
            ValSchedule::open(tmp.path(), &config, false, "omt-learner".into()).err().unwrap().to_string();
        assert!(
            e.contains("eval.rooms") && e.contains("FloorPlan424") && e.contains("val rooms only"),
            "{e}"
        );
        // The config refuses it at load too.
        let text = "preset = \"quick\"\n[eval]\nevery_frames = 1000\nrooms = [\"FloorPlan22\"]\n";
        let e = Config::from_toml(text, Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("m.toml") && e.contains("eval.rooms") && e.contains("FloorPlan22"), "{e}");
        assert!(e.contains("unseen") && e.contains("FloorPlan21"), "{e}");
        // The default rooms are the 20 val rooms, none of the eval split.
        config.eval.rooms.clear();
        let rooms = config.eval.val_rooms().unwrap();
        assert_eq!(rooms.len(), 20);
        assert!(rooms.iter().all(|r| split_of(r[9..].parse().unwrap()) == Some(Split::Val)), "{rooms:?}");
    }
}
