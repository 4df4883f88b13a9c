//! The learner's capacity on a real rollout stream: `omt-learner train --record-rollouts FILE` writes
//! the batches its update loop trains on (their rollout payloads as they arrived, batch by batch), and
//! `omt-learner replay` runs the same batches through the loop's work (padded batch, update) as fast as
//! it can, with no actor, transport or publication beside it. End-to-end frames/s over replay frames/s
//! is the share of the learner's capacity a run reaches (`deploy/bench_e2e.sh`).
//!
//! File format: the magic `OMTREC02`, the run id (u32 length, then UTF-8), then one record per batch:
//! a u32 rollout count, then per rollout a u32 length and the wire payload (protocol-checked again when
//! read). All integers little-endian.

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::ModelKind;
use omt_common::wire::{Codec, Rollout};

use crate::train::batcher::build;
use crate::train::rmsprop::RmsProp;
use crate::train::update::{trainable, update};
use crate::train::{learner_model, lstm_shape};

const MAGIC: &[u8; 8] = b"OMTREC02";

/// Appends batches of rollout payloads to a recording, up to a byte budget.
pub struct Recorder {
    path: PathBuf,
    out: BufWriter<File>,
    left: u64,
    batches: u64,
    rollouts: u64,
}

impl Recorder {
    /// Creates (truncates) `path` for run `run_id`, keeping at most `max_bytes` of payloads.
    pub fn create(path: &Path, run_id: &str, max_bytes: u64) -> Result<Recorder> {
        let file = File::create(path).with_context(|| {
            format!("creating the rollout recording {} (fix: pass a writable path)", path.display())
        })?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(MAGIC)?;
        out.write_all(&(run_id.len() as u32).to_le_bytes())?;
        out.write_all(run_id.as_bytes())?;
        Ok(Recorder { path: path.to_owned(), out, left: max_bytes, batches: 0, rollouts: 0 })
    }

    /// Writes one batch; false once the budget is spent (nothing more is written).
    pub fn record_batch(&mut self, payloads: &[&[u8]]) -> bool {
        let need = 4 + payloads.iter().map(|p| p.len() as u64 + 4).sum::<u64>();
        if need > self.left {
            self.left = 0;
            return false;
        }
        let mut written = self.out.write_all(&(payloads.len() as u32).to_le_bytes());
        for p in payloads {
            written = written
                .and_then(|()| self.out.write_all(&(p.len() as u32).to_le_bytes()))
                .and_then(|()| self.out.write_all(p));
        }
        match written {
            Ok(()) => {
                self.left -= need;
                self.batches += 1;
                self.rollouts += payloads.len() as u64;
                true
            }
            Err(e) => {
                tracing::warn!("recording rollouts into {}: {e}; recording stops", self.path.display());
                self.left = 0;
                false
            }
        }
    }

    /// Flushes what is buffered; returns the batches and rollouts written.
    pub fn finish(mut self) -> Result<(u64, u64)> {
        self.out.flush().with_context(|| format!("writing {}", self.path.display()))?;
        Ok((self.batches, self.rollouts))
    }
}

/// Reads a recording: its run id and its batches of payloads. A batch cut short at the end (the
/// recording process was killed mid-write) is left out with a warning; any other damage is an error
/// naming the file.
pub fn read_recording(path: &Path) -> Result<(String, Vec<Vec<Vec<u8>>>)> {
    let fix = "(fix: record again with `omt-learner train --record-rollouts FILE`)";
    let file = File::open(path)
        .with_context(|| format!("opening the rollout recording {} {fix}", path.display()))?;
    let mut r = BufReader::new(file);
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic)
        .ok()
        .filter(|()| &magic == MAGIC)
        .with_context(|| format!("{} is not an omt rollout recording (format 2) {fix}", path.display()))?;
    let u32_at = |r: &mut BufReader<File>| {
        let mut word = [0u8; 4];
        r.read_exact(&mut word).map(|()| u32::from_le_bytes(word) as usize)
    };
    let n = u32_at(&mut r).with_context(|| format!("{}: truncated header {fix}", path.display()))?;
    if n > 256 {
        bail!("{}: a run id of {n} bytes: not an omt rollout recording {fix}", path.display());
    }
    let mut run = vec![0u8; n];
    r.read_exact(&mut run).with_context(|| format!("{}: truncated header {fix}", path.display()))?;
    let run = String::from_utf8(run)
        .with_context(|| format!("{}: the run id is not UTF-8 {fix}", path.display()))?;
    let cut = |whole: usize| {
        tracing::warn!("{}: the last batch is cut short; using the {whole} whole ones", path.display());
    };
    let mut batches = Vec::new();
    'batches: loop {
        let count = match u32_at(&mut r) {
            Ok(c) => c,
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        if count == 0 || count > 1 << 16 {
            let at = batches.len();
            bail!("{}: batch {at} claims {count} rollouts: the file is damaged {fix}", path.display());
        }
        let mut batch = Vec::with_capacity(count);
        for _ in 0..count {
            let Ok(len) = u32_at(&mut r) else {
                cut(batches.len());
                break 'batches;
            };
            if len > 1 << 30 {
                let at = batches.len();
                bail!(
                    "{}: a rollout of {len} bytes in batch {at}: the file is damaged {fix}",
                    path.display()
                );
            }
            let mut p = vec![0u8; len];
            if r.read_exact(&mut p).is_err() {
                cut(batches.len());
                break 'batches;
            }
            batch.push(p);
        }
        batches.push(batch);
    }
    Ok((run, batches))
}

/// What `omt-learner replay` measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReplayReport {
    /// Batches in the recording.
    pub batches: usize,
    /// Rollouts in the recording.
    pub rollouts: usize,
    /// Updates run.
    pub updates: u64,
    /// Real steps trained on.
    pub frames: u64,
    /// Seconds of updates (batching included).
    pub seconds: f64,
    /// Real steps per second: the learner's capacity on this stream.
    pub fps: f64,
    /// Mean rollouts per update.
    pub rollouts_per_update: f64,
    /// Real steps over padded steps of the batches.
    pub real_fraction: f64,
}

/// Replays `recording` through the update: every batch once in recorded order, or for `seconds` of
/// updates (cycling over it) when given, with `threads` libtorch
/// threads and the model, optimizer and batch size of `config`.
pub fn replay(
    config_path: &Path,
    recording: &Path,
    seconds: Option<f64>,
    threads: usize,
) -> Result<ReplayReport> {
    let config = Config::load(config_path)?;
    let (run, recorded) = read_recording(recording)?;
    let codec = Codec::new(&run, config.zenoh.limits())?;
    let decode = |(i, p): (usize, &Vec<u8>)| {
        codec.decode::<Rollout>(p).map_err(|e| anyhow::anyhow!("{}: batch {i}: {e}", recording.display()))
    };
    let batches = recorded
        .iter()
        .enumerate()
        .map(|(i, b)| b.iter().map(|p| decode((i, p))).collect::<Result<Vec<_>>>())
        .collect::<Result<Vec<_>>>()?;
    drop(recorded);
    if batches.is_empty() {
        bail!(
            "{} holds no batches (fix: record a run that trained, with --record-after-s below its length)",
            recording.display()
        );
    }
    if config.model.kind == ModelKind::Random {
        bail!("model random has nothing to update (fix: replay with the config of a trained kind)");
    }
    tch::set_num_threads(threads.max(1) as i32);
    // The model exactly as `train` builds it; a recording of other features fails in `build` by name.
    let (mut model, feature_dim, device) = learner_model(&config)?;
    let mut opt = RmsProp::new(trainable(&model), config.optim.alpha, config.optim.eps);
    let lstm_shape = lstm_shape(&config);
    let ctx = model.context_len();
    let (mut updates, mut frames, mut padded, mut used) = (0u64, 0u64, 0u64, 0u64);
    let mut busy = 0.0;
    let mut run = |batch: &[Rollout]| -> Result<(f64, crate::train::batcher::Batch)> {
        let started = Instant::now();
        let b =
            build(batch, ctx, feature_dim, lstm_shape, config.a3c.gamma, config.env.clip_rewards, device)?;
        update(&mut model, &mut opt, std::slice::from_ref(&b), &config.a3c, config.optim.lr)?;
        Ok((started.elapsed().as_secs_f64(), b))
    };
    // The first batch once more before the clock starts: it warms libtorch up.
    run(&batches[0])?;
    let count = if seconds.is_some() { usize::MAX } else { batches.len() };
    let mut i = 0;
    while i < count && seconds.is_none_or(|s| busy < s) {
        let (secs, b) = run(&batches[i % batches.len()])?;
        i += 1;
        busy += secs;
        updates += 1;
        frames += b.real_steps as u64;
        padded += (b.steps * b.rollouts) as u64;
        used += b.rollouts as u64;
    }
    Ok(ReplayReport {
        batches: batches.len(),
        rollouts: batches.iter().map(Vec::len).sum(),
        updates,
        frames,
        seconds: busy,
        fps: frames as f64 / busy.max(1e-9),
        rollouts_per_update: used as f64 / updates.max(1) as f64,
        real_fraction: frames as f64 / padded.max(1) as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recordings_round_trip_stop_at_the_budget_and_name_damage() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.rec");
        let mut rec = Recorder::create(&path, "run-a", 40).unwrap();
        assert!(rec.record_batch(&[b"0123456789", b"ab"]));
        assert!(rec.record_batch(&[b"abc"]));
        assert!(!rec.record_batch(&[b"0123456789"]), "over the budget");
        assert!(!rec.record_batch(&[b"x"]), "the budget is spent for good");
        assert_eq!(rec.finish().unwrap(), (2, 3));
        let (run, batches) = read_recording(&path).unwrap();
        assert_eq!(run, "run-a");
        assert_eq!(batches, vec![vec![b"0123456789".to_vec(), b"ab".to_vec()], vec![b"abc".to_vec()]]);

        // A batch cut short at the end is left out; the whole ones are kept.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 2]).unwrap();
        assert_eq!(read_recording(&path).unwrap().1.len(), 1);

        std::fs::write(&path, b"not a recording").unwrap();
        let err = format!("{:#}", read_recording(&path).unwrap_err());
        assert!(err.contains("not an omt rollout recording") && err.contains("--record-rollouts"), "{err}");
        // A batch of 0 rollouts right after the header: damage, named.
        let mut damaged = bytes[..8 + 4 + 5].to_vec();
        damaged.extend_from_slice(&0u32.to_le_bytes());
        std::fs::write(&path, &damaged).unwrap();
        let err = format!("{:#}", read_recording(&path).unwrap_err());
        assert!(err.contains("damaged") && err.contains("batch 0"), "{err}");
        let err = format!("{:#}", read_recording(&dir.path().join("missing.rec")).unwrap_err());
        assert!(err.contains("missing.rec"), "{err}");
    }
}
