//! TensorBoard event files for a run: the scalars of `updates.jsonl` and `episodes.jsonl` under
//! CleanRL's names (`charts/...`, `losses/...`), step = frames, in `<run>/tb/`, so that
//! `tensorboard --logdir runs` shows every run beside the PNG curves of `omt-learner plot`.
//!
//! The format is small enough to write here rather than pull in a protobuf toolchain: a file is a
//! sequence of records (`u64` length, masked CRC32C of the length, the bytes, masked CRC32C of the
//! bytes, all little-endian), each record one protobuf `Event` (`wall_time` = 1, `step` = 2,
//! `file_version` = 3, `summary` = 5) whose `Summary` holds `Value`s of `tag` = 1 and
//! `simple_value` = 2. The first event names the format (`brain.Event:2`), which also tells
//! TensorBoard's reader not to drop points whose step goes back (a resumed run).
//!
//! Two ways in: [`TbWriter::update_line`] / [`TbWriter::episode_line`] take the very JSON lines the
//! training loop writes (one call each beside the JSONL write), and [`convert_run`] (`omt-learner
//! tensorboard RUN`) turns any run folder's JSONL into an event file after the fact.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use omt_common::action::Action;
use serde_json::Value;

/// The sub-folder of a run that holds its event files.
pub const TB_DIR: &str = "tb";

/// A live writer pushes its buffer to disk at least this often, so TensorBoard sees a running run.
const FLUSH_EVERY: Duration = Duration::from_secs(2);

/// Errors of the event-file writer; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum TbError {
    /// The file system refused.
    #[error("TensorBoard event file {path}: {source} (fix: check that the run folder is writable and the disk not full)")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

// ---- CRC32C (Castagnoli), as TFRecord frames use it ---------------------------------------------

const CRC32C_TABLE: [u32; 256] = {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0x82F6_3B78 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
};

/// CRC32C of `data`.
pub fn crc32c(data: &[u8]) -> u32 {
    !data.iter().fold(!0u32, |c, &b| CRC32C_TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8))
}

/// The masked CRC of TFRecord frames: rotated right by 15 bits plus a constant, so that a CRC of
/// data that itself holds CRCs is not degenerate.
pub fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// One TFRecord frame around `data`.
fn record(data: &[u8]) -> Vec<u8> {
    let len = (data.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(data.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(data);
    out.extend_from_slice(&masked_crc(data).to_le_bytes());
    out
}

// ---- the protobuf messages (tensorflow/core/util/event.proto, summary.proto) -------------------

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Field `field` of wire type 2 (length-delimited).
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, u64::from(field << 3 | 2));
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// `Event { wall_time, step, file_version | summary }` with `summary` = `(tag, simple_value)`s.
fn event(wall_time: f64, step: u64, file_version: Option<&str>, scalars: &[(String, f64)]) -> Vec<u8> {
    let mut out = Vec::new();
    out.push(1 << 3 | 1); // wall_time: double
    out.extend_from_slice(&wall_time.to_le_bytes());
    out.push(2 << 3); // step: int64 (varint)
    varint(&mut out, step);
    if let Some(v) = file_version {
        bytes_field(&mut out, 3, v.as_bytes());
    }
    if !scalars.is_empty() {
        let mut summary = Vec::new();
        for (tag, value) in scalars {
            let mut v = Vec::new();
            bytes_field(&mut v, 1, tag.as_bytes());
            v.push(2 << 3 | 5); // simple_value: float (fixed32)
            v.extend_from_slice(&(*value as f32).to_le_bytes());
            bytes_field(&mut summary, 1, &v);
        }
        bytes_field(&mut out, 5, &summary);
    }
    out
}

fn now_secs() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().replace(['/', ' '], "_"))
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

/// One TensorBoard event file, appended to as scalars come.
#[derive(Debug)]
pub struct TbWriter {
    path: PathBuf,
    file: BufWriter<File>,
    last_flush: Instant,
}

impl TbWriter {
    /// Creates folder `dir` if needed and a new event file in it
    /// (`events.out.tfevents.<unix secs>.<host>.<pid>.<n>`), which starts with the format event.
    pub fn create(dir: &Path) -> Result<TbWriter, TbError> {
        static SEQUENCE: AtomicU64 = AtomicU64::new(0);
        let io = |path: &Path| {
            let path = path.to_owned();
            move |source| TbError::Io { path, source }
        };
        std::fs::create_dir_all(dir).map_err(io(dir))?;
        let name = format!(
            "events.out.tfevents.{}.{}.{}.{}",
            now_secs() as u64,
            host_name(),
            std::process::id(),
            SEQUENCE.fetch_add(1, Ordering::Relaxed)
        );
        let path = dir.join(name);
        let file = File::create(&path).map_err(io(&path))?;
        let mut w = TbWriter { path, file: BufWriter::new(file), last_flush: Instant::now() };
        w.write(&event(now_secs(), 0, Some("brain.Event:2"), &[]))?;
        w.flush()?;
        Ok(w)
    }

    /// The event file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, event: &[u8]) -> Result<(), TbError> {
        let path = &self.path;
        self.file.write_all(&record(event)).map_err(|source| TbError::Io { path: path.clone(), source })?;
        if self.last_flush.elapsed() >= FLUSH_EVERY {
            self.flush()?;
        }
        Ok(())
    }

    /// Scalar `tag` = `value` at `step`, stamped now.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<(), TbError> {
        self.scalars_at(step, now_secs(), &[(tag.to_owned(), value)])
    }

    /// Several scalars at one `step` in one event, stamped `wall_time` (seconds since 1970).
    pub fn scalars_at(
        &mut self,
        step: u64,
        wall_time: f64,
        scalars: &[(String, f64)],
    ) -> Result<(), TbError> {
        if scalars.is_empty() {
            return Ok(());
        }
        self.write(&event(wall_time, step, None, scalars))
    }

    /// Pushes what is buffered to the file (done by itself every 2 s, and when dropped).
    pub fn flush(&mut self) -> Result<(), TbError> {
        self.last_flush = Instant::now();
        let path = &self.path;
        self.file.flush().map_err(|source| TbError::Io { path: path.clone(), source })
    }

    /// The scalars of one `updates.jsonl` line (the JSON the training loop writes), stamped now.
    /// Lines without `frames` are ignored.
    pub fn update_line(&mut self, line: &Value) -> Result<(), TbError> {
        match update_scalars(line) {
            Some((step, scalars)) => self.scalars_at(step, now_secs(), &scalars),
            None => Ok(()),
        }
    }

    /// The scalars of one `val.jsonl` line ([`val_scalars`]); a failed evaluation's line is ignored.
    pub fn val_line(&mut self, line: &Value) -> Result<(), TbError> {
        match val_scalars(line) {
            Some((step, wall, scalars)) => self.scalars_at(step, wall, &scalars),
            None => Ok(()),
        }
    }

    /// The scalars of one `episodes.jsonl` line, stamped now. Lines without `frames` are ignored.
    pub fn episode_line(&mut self, line: &Value) -> Result<(), TbError> {
        match episode_scalars(line) {
            Some((step, scalars)) => self.scalars_at(step, now_secs(), &scalars),
            None => Ok(()),
        }
    }
}

// ---- JSONL lines to tags ------------------------------------------------------------------------

/// Every number (and boolean, as 0/1) under `v`, by `/`-joined path; `health.action_probs` is
/// indexed by action name, other arrays by position. Nulls and strings are skipped.
fn leaves(path: &str, v: &Value, out: &mut Vec<(String, f64)>) {
    let join = |key: &str| if path.is_empty() { key.to_owned() } else { format!("{path}/{key}") };
    match v {
        Value::Number(n) => out.extend(n.as_f64().map(|x| (path.to_owned(), x))),
        Value::Bool(b) => out.push((path.to_owned(), f64::from(u8::from(*b)))),
        Value::Object(map) => map.iter().for_each(|(k, x)| leaves(&join(k), x, out)),
        Value::Array(items) => {
            for (i, x) in items.iter().enumerate() {
                let key = match Action::from_index(i) {
                    Some(a) if path == "health/action_probs" => a.name().to_owned(),
                    _ => i.to_string(),
                };
                leaves(&join(&key), x, out);
            }
        }
        Value::Null | Value::String(_) => {}
    }
}

/// The TensorBoard tag of an `updates.jsonl` field path: CleanRL's name where CleanRL has the
/// quantity (`charts/SPS`, `charts/learning_rate`, `losses/explained_variance`, `losses/clipfrac`),
/// the loss terms and every learning-health metric under `losses/`, the rest under `charts/`
/// (`charts/counters/accepted`, `charts/loop_s/update`, `charts/policy_lag_mean`, ...).
pub fn update_tag(path: &str) -> String {
    match path {
        "fps" => "charts/SPS".into(),
        "lr" => "charts/learning_rate".into(),
        "update" => "charts/updates".into(),
        "health/clip_fraction" => "losses/clipfrac".into(),
        "policy_loss" | "value_loss" | "entropy" | "grad_norm" => format!("losses/{path}"),
        p => match p.strip_prefix("health/") {
            Some(h) => format!("losses/{h}"),
            None => format!("charts/{p}"),
        },
    }
}

fn frames_of(line: &Value) -> Option<u64> {
    line.get("frames")?.as_u64()
}

/// Step (frames) and `(tag, value)`s of one `updates.jsonl` line; `None` without `frames`.
pub fn update_scalars(line: &Value) -> Option<(u64, Vec<(String, f64)>)> {
    let step = frames_of(line)?;
    let mut all = Vec::new();
    leaves("", line, &mut all);
    let scalars = all.into_iter().filter(|(p, _)| p != "frames").map(|(p, x)| (update_tag(&p), x)).collect();
    Some((step, scalars))
}

/// `episodes.jsonl` fields and their tags.
pub const EPISODE_TAGS: [(&str, &str); 4] = [
    ("return", "charts/episodic_return"),
    ("length", "charts/episodic_length"),
    ("success", "charts/success"),
    ("spl", "charts/SPL"),
];

/// Step (frames) and `(tag, value)`s of one `episodes.jsonl` line; `None` without `frames`.
pub fn episode_scalars(line: &Value) -> Option<(u64, Vec<(String, f64)>)> {
    let step = frames_of(line)?;
    let scalars = EPISODE_TAGS
        .iter()
        .filter_map(|&(key, tag)| {
            let x = match line.get(key)? {
                Value::Bool(b) => f64::from(u8::from(*b)),
                v => v.as_f64()?,
            };
            Some((tag.to_owned(), x))
        })
        .collect();
    Some((step, scalars))
}

/// Scalars at one step and wall time: `(step, seconds since 1970, (tag, value)s)`.
pub type StampedScalars = (u64, f64, Vec<(String, f64)>);

/// Step (the evaluated weights' frames), wall time (`time`) and `val/sr`, `val/spl` of one `val.jsonl`
/// line (evaluation during training); `None` for a failed evaluation's line, which has no rates.
pub fn val_scalars(line: &Value) -> Option<StampedScalars> {
    let step = frames_of(line)?;
    let (sr, spl) = (line.get("sr")?.as_f64()?, line.get("spl")?.as_f64()?);
    let wall = line.get("time").and_then(Value::as_f64).unwrap_or_else(now_secs);
    Some((step, wall, vec![("val/sr".to_owned(), sr), ("val/spl".to_owned(), spl)]))
}

// ---- a run folder's JSONL to an event file ------------------------------------------------------

/// What [`convert_run`] wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ConvertReport {
    /// The event file.
    pub file: PathBuf,
    /// Event files of an earlier conversion (or of the live writer) that it replaced.
    pub replaced: usize,
    /// `updates.jsonl` lines converted.
    pub updates: usize,
    /// `episodes.jsonl` lines converted.
    pub episodes: usize,
    /// `val.jsonl` lines converted (evaluations during training with a result).
    pub val: usize,
    /// Scalar values written.
    pub scalars: usize,
}

/// The JSON lines of `path` (none if the file does not exist); a torn last line (a run killed
/// mid-write) is ignored, any other unreadable line is an error.
fn json_lines(path: &Path) -> Result<Vec<Value>> {
    let file = match File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("opening {}", path.display())),
    };
    let mut out = Vec::new();
    let mut torn: Option<(usize, serde_json::Error)> = None;
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.with_context(|| format!("reading {}", path.display()))?;
        if let Some((at, e)) = torn.take() {
            anyhow::bail!("{} line {}: {e} (fix: the file is not omt metrics JSONL)", path.display(), at + 1);
        }
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(&line) {
            Ok(v) => out.push(v),
            Err(e) => torn = Some((i, e)),
        }
    }
    Ok(out)
}

/// Wall times of the update lines: the file's modification time minus the run's elapsed seconds at
/// the end, plus each line's `elapsed_s` (which restarts at 0 in each invocation of a resumed run, so
/// the invocations are laid end to end).
fn update_wall_times(lines: &[Value], modified: f64) -> Vec<f64> {
    let mut offset = 0.0;
    let mut last = 0.0;
    let mut run: Vec<f64> = Vec::with_capacity(lines.len());
    for line in lines {
        let e = line.get("elapsed_s").and_then(Value::as_f64).unwrap_or(last);
        if e < last {
            offset += last;
        }
        last = e;
        run.push(offset + e);
    }
    let start = modified - run.last().copied().unwrap_or(0.0);
    run.iter().map(|t| start + t).collect()
}

/// Converts `<run>/updates.jsonl`, `<run>/episodes.jsonl` and `<run>/val.jsonl` into one event file in `out`
/// (default `<run>/tb/`), replacing the event files already there: the JSONL is the whole history,
/// so the result is the same however often it is run. Run it on a finished (or stopped) run.
pub fn convert_run(run: &Path, out: Option<&Path>) -> Result<ConvertReport> {
    let updates_path = run.join("updates.jsonl");
    let episodes_path = run.join("episodes.jsonl");
    let updates = json_lines(&updates_path)?;
    let episodes = json_lines(&episodes_path)?;
    if updates.is_empty() && episodes.is_empty() {
        anyhow::bail!(
            "{} holds no updates.jsonl or episodes.jsonl lines (fix: pass a run folder of `omt-learner train`)",
            run.display()
        );
    }
    let dir = out.map_or_else(|| run.join(TB_DIR), Path::to_owned);
    let mut replaced = 0;
    if let Ok(entries) = std::fs::read_dir(&dir) {
        for entry in entries.flatten() {
            if entry.file_name().to_string_lossy().starts_with("events.out.tfevents.") {
                std::fs::remove_file(entry.path())
                    .with_context(|| format!("removing the old event file {}", entry.path().display()))?;
                replaced += 1;
            }
        }
    }
    let modified = std::fs::metadata(&updates_path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(UNIX_EPOCH).ok())
        .map_or_else(now_secs, |d| d.as_secs_f64());
    let walls = update_wall_times(&updates, modified);
    // An episode line is stamped with the first update at or after its frames.
    let marks: Vec<(u64, f64)> =
        updates.iter().zip(&walls).filter_map(|(l, &w)| Some((frames_of(l)?, w))).collect();
    let episode_wall = |frames: u64| {
        let i = marks.partition_point(|&(f, _)| f < frames);
        marks.get(i).or(marks.last()).map_or(modified, |&(_, w)| w)
    };
    let mut w = TbWriter::create(&dir)?;
    let mut report =
        ConvertReport { file: w.path().to_owned(), replaced, updates: 0, episodes: 0, val: 0, scalars: 0 };
    for (line, &wall) in updates.iter().zip(&walls) {
        if let Some((step, scalars)) = update_scalars(line) {
            w.scalars_at(step, wall, &scalars)?;
            report.updates += 1;
            report.scalars += scalars.len();
        }
    }
    for line in &episodes {
        if let Some((step, scalars)) = episode_scalars(line) {
            w.scalars_at(step, episode_wall(step), &scalars)?;
            report.episodes += 1;
            report.scalars += scalars.len();
        }
    }
    for line in &json_lines(&run.join(crate::train::val::VAL_JSONL))? {
        if let Some((step, wall, scalars)) = val_scalars(line) {
            w.scalars_at(step, wall, &scalars)?;
            report.val += 1;
            report.scalars += scalars.len();
        }
    }
    w.flush()?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// Reads the records back, checking both CRCs of each.
    fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len_bytes = &bytes[at..at + 8];
            let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
            let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(crc, masked_crc(len_bytes));
            let data = &bytes[at + 12..at + 12 + len];
            let crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(crc, masked_crc(data));
            out.push(data.to_vec());
            at += 16 + len;
        }
        out
    }

    #[test]
    fn crc32c_has_the_standard_check_value() {
        // The CRC-32C check value (RFC 3720, iSCSI) and its masked form.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
        assert_eq!(masked_crc(b""), 0xa282_ead8);
    }

    #[test]
    fn an_event_is_the_protobuf_tensorflow_writes() {
        // Event { wall_time: 1.5, step: 300, summary { value { tag: "a", simple_value: 2.0 } } }.
        let e = event(1.5, 300, None, &[("a".into(), 2.0)]);
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 0xac, 0x02]);
        want.extend_from_slice(&[0x2a, 0x0a, 0x0a, 0x08, 0x0a, 0x01, b'a', 0x15]);
        want.extend_from_slice(&2.0f32.to_le_bytes());
        assert_eq!(e, want);
    }

    #[test]
    fn a_writer_frames_every_event() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = TbWriter::create(&dir.path().join("tb")).unwrap();
        w.scalar("charts/x", 10, 0.25).unwrap();
        w.scalars_at(20, 3.0, &[("a".into(), 1.0), ("b".into(), -1.0)]).unwrap();
        w.flush().unwrap();
        let name = w.path().file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let recs = records(&std::fs::read(w.path()).unwrap());
        assert_eq!(recs.len(), 3);
        assert!(recs[0].windows(13).any(|x| x == b"brain.Event:2"));
        assert_eq!(recs[2], event(3.0, 20, None, &[("a".into(), 1.0), ("b".into(), -1.0)]));
    }

    #[test]
    fn update_lines_map_to_cleanrl_names() {
        let line = json!({
            "update": 3, "frames": 480, "fps": 100.5, "lr": 7e-4, "policy_loss": 0.5, "entropy": 2.1,
            "grad_norm": null, "queued": 2,
            "health": { "action_probs": [0.1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.7],
                        "clip_fraction": 0.0, "explained_variance": 0.3, "update_ratio": { "f_v": 1e-3 } },
            "counters": { "accepted": 7, "rejected": { "bad_shape": 1 } },
            "loop_s": { "update": 1.5 }, "note": "text",
        });
        let (step, scalars) = update_scalars(&line).unwrap();
        assert_eq!(step, 480);
        let get = |t: &str| scalars.iter().find(|(n, _)| n == t).map(|&(_, v)| v);
        assert_eq!(get("charts/updates"), Some(3.0));
        assert_eq!(get("charts/SPS"), Some(100.5));
        assert_eq!(get("charts/learning_rate"), Some(7e-4));
        assert_eq!(get("losses/policy_loss"), Some(0.5));
        assert_eq!(get("losses/entropy"), Some(2.1));
        assert_eq!(get("losses/action_probs/Done"), Some(0.7));
        assert_eq!(get("losses/action_probs/MoveAhead"), Some(0.1));
        assert_eq!(get("losses/clipfrac"), Some(0.0));
        assert_eq!(get("losses/explained_variance"), Some(0.3));
        assert_eq!(get("losses/update_ratio/f_v"), Some(1e-3));
        assert_eq!(get("charts/counters/accepted"), Some(7.0));
        assert_eq!(get("charts/counters/rejected/bad_shape"), Some(1.0));
        assert_eq!(get("charts/loop_s/update"), Some(1.5));
        assert_eq!(get("charts/queued"), Some(2.0));
        assert_eq!(get("losses/grad_norm"), None, "null values are skipped");
        assert_eq!(get("charts/frames"), None, "frames is the step");
        assert_eq!(scalars.len(), 6 + 12 + 2 + 1);
        assert!(update_scalars(&json!({ "update": 1 })).is_none());
    }

    #[test]
    fn episode_lines_map_to_cleanrl_names() {
        let line = json!({ "frames": 90, "return": 4.5, "length": 12, "success": true, "spl": 0.5,
                           "scene": "FloorPlan1", "target": "Toaster", "actor": 3 });
        let (step, scalars) = episode_scalars(&line).unwrap();
        assert_eq!(step, 90);
        let want: Vec<(String, f64)> = [
            ("charts/episodic_return", 4.5),
            ("charts/episodic_length", 12.0),
            ("charts/success", 1.0),
            ("charts/SPL", 0.5),
        ]
        .iter()
        .map(|&(t, v)| (t.to_owned(), v))
        .collect();
        assert_eq!(scalars, want);
    }

    #[test]
    fn resumed_runs_lay_their_invocations_end_to_end() {
        let lines: Vec<Value> = [1.0, 2.0, 0.5, 1.5].iter().map(|e| json!({ "elapsed_s": e })).collect();
        let walls = update_wall_times(&lines, 100.0);
        assert_eq!(walls, vec![97.5, 98.5, 99.0, 100.0]);
    }

    #[test]
    fn conversion_replaces_earlier_event_files() {
        let run = tempfile::tempdir().unwrap();
        let up = json!({ "update": 1, "frames": 5, "elapsed_s": 1.0, "fps": 5.0 });
        std::fs::write(run.path().join("updates.jsonl"), format!("{up}\n{up}\n{{\"torn")).unwrap();
        std::fs::write(run.path().join("episodes.jsonl"), "{\"frames\": 3, \"return\": 1.0}\n").unwrap();
        let first = convert_run(run.path(), None).unwrap();
        assert_eq!((first.updates, first.episodes, first.scalars, first.replaced), (2, 1, 7, 0));
        let second = convert_run(run.path(), None).unwrap();
        assert_eq!(second.replaced, 1);
        let files = std::fs::read_dir(run.path().join(TB_DIR)).unwrap().count();
        assert_eq!(files, 1);
        assert_eq!(records(&std::fs::read(&second.file).unwrap()).len(), 4);
        std::fs::write(run.path().join("updates.jsonl"), "nonsense\n{}\n").unwrap();
        let e = convert_run(run.path(), None).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("fix"), "{e}");
    }
}
