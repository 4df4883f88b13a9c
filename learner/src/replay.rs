//! The learner's capacity on a real rollout stream: `omt-learner train --record-rollouts FILE` writes
//! every accepted rollout payload as it arrived, and `omt-learner replay` runs the update loop's work
//! (batch of up to `learner.batch_max_rollouts` in arrival order, padded batch, update) on those
//! rollouts as fast as it can, with no actor, transport or publication beside it. End-to-end frames/s
//! over replay frames/s is the share of the learner's capacity a run reaches (`deploy/bench_e2e.sh`).
//!
//! File format: the magic `OMTREC01`, the run id (u32 little-endian length, then UTF-8), then records of
//! a u32 little-endian length and the wire payload (protocol-checked again when read).

use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::ModelKind;
use omt_common::wire::{Codec, Rollout};

use crate::batcher::build;
use crate::rmsprop::RmsProp;
use crate::update::{trainable, update};

const MAGIC: &[u8; 8] = b"OMTREC01";

/// Appends accepted rollout payloads to a recording, up to a byte budget.
pub struct Recorder {
    path: PathBuf,
    out: BufWriter<File>,
    left: u64,
    /// Records written.
    pub records: u64,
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
        Ok(Recorder { path: path.to_owned(), out, left: max_bytes, records: 0 })
    }

    /// Writes one payload; false once the budget is spent (nothing more is written).
    pub fn record(&mut self, payload: &[u8]) -> bool {
        let need = payload.len() as u64 + 4;
        if need > self.left {
            self.left = 0;
            return false;
        }
        let written = self
            .out
            .write_all(&(payload.len() as u32).to_le_bytes())
            .and_then(|()| self.out.write_all(payload));
        match written {
            Ok(()) => {
                self.left -= need;
                self.records += 1;
                true
            }
            Err(e) => {
                tracing::warn!("recording rollouts into {}: {e}; recording stops", self.path.display());
                self.left = 0;
                false
            }
        }
    }

    /// Flushes what is buffered.
    pub fn finish(mut self) -> Result<u64> {
        self.out.flush().with_context(|| format!("writing {}", self.path.display()))?;
        Ok(self.records)
    }
}

/// Reads a recording: its run id and its payloads. A record cut short at the end (the recording process
/// was killed mid-write) is left out with a warning; any other damage is an error naming the file.
pub fn read_recording(path: &Path) -> Result<(String, Vec<Vec<u8>>)> {
    let fix = "(fix: record again with `omt-learner train --record-rollouts FILE`)";
    let file = File::open(path)
        .with_context(|| format!("opening the rollout recording {} {fix}", path.display()))?;
    let mut r = BufReader::new(file);
    let mut magic = [0u8; 8];
    r.read_exact(&mut magic)
        .ok()
        .filter(|()| &magic == MAGIC)
        .with_context(|| format!("{} is not an omt rollout recording {fix}", path.display()))?;
    let mut len = [0u8; 4];
    r.read_exact(&mut len).with_context(|| format!("{}: truncated header {fix}", path.display()))?;
    let n = u32::from_le_bytes(len) as usize;
    if n > 256 {
        bail!("{}: a run id of {n} bytes: not an omt rollout recording {fix}", path.display());
    }
    let mut run = vec![0u8; n];
    r.read_exact(&mut run).with_context(|| format!("{}: truncated header {fix}", path.display()))?;
    let run = String::from_utf8(run)
        .with_context(|| format!("{}: the run id is not UTF-8 {fix}", path.display()))?;
    let mut payloads = Vec::new();
    loop {
        match r.read_exact(&mut len) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => break,
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        }
        let n = u32::from_le_bytes(len) as usize;
        if n > 1 << 30 {
            bail!(
                "{}: record {} claims {n} bytes: the file is damaged {fix}",
                path.display(),
                payloads.len()
            );
        }
        let mut p = vec![0u8; n];
        if r.read_exact(&mut p).is_err() {
            tracing::warn!(
                "{}: the last record is cut short; using the {} whole ones",
                path.display(),
                payloads.len()
            );
            break;
        }
        payloads.push(p);
    }
    Ok((run, payloads))
}

/// What `omt-learner replay` measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReplayReport {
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

/// Replays `recording` through the update for `seconds` (cycling over it), with `threads` libtorch
/// threads and the model, optimizer and batch size of `config`.
pub fn replay(config_path: &Path, recording: &Path, seconds: f64, threads: usize) -> Result<ReplayReport> {
    let config = Config::load(config_path)?;
    let (run, payloads) = read_recording(recording)?;
    let codec = Codec::new(&run, config.zenoh.limits()).map_err(anyhow::Error::msg)?;
    let rollouts = payloads
        .iter()
        .enumerate()
        .map(|(i, p)| {
            codec
                .decode::<Rollout>(p)
                .map_err(|e| anyhow::anyhow!("{}: record {i}: {e}", recording.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    let Some(first) = rollouts.first() else {
        bail!("{} holds no rollouts (fix: record a run that received some)", recording.display());
    };
    if config.model.kind == ModelKind::Random {
        bail!("model random has nothing to update (fix: replay with the config of a trained kind)");
    }
    tch::set_num_threads(threads.max(1) as i32);
    let feature_dim = first.feature_dim as usize;
    let rooms = &config.env.rooms;
    let scene_seed = match rooms.first() {
        Some(room) => {
            let path = omt_sim::dataset::room_path(&config.env.dataset_dir, room);
            omt_sim::dataset::read_meta(&path).map(|m| m.key.scene_seed).unwrap_or(config.run.seed)
        }
        None => config.run.seed,
    };
    let device = tch::Device::cuda_if_available();
    tch::manual_seed(config.run.seed as i64);
    let mut model = omt_sim::relations::build_model(&config.model, feature_dim as i64, device, scene_seed)?;
    let mut opt = RmsProp::new(trainable(&model), config.optim.alpha, config.optim.eps);
    let lstm_shape = (config.model.kind == ModelKind::BaselineLstm).then_some([
        config.model.lstm_layers as i64,
        1,
        config.model.lstm_hidden as i64,
    ]);
    let per = config.learner.batch_max_rollouts.max(1);
    let ctx = model.context_len();
    let (mut updates, mut frames, mut padded, mut used) = (0u64, 0u64, 0u64, 0u64);
    let mut busy = 0.0;
    let mut at = 0;
    // The first batch warms libtorch up and is not counted.
    let mut warm = true;
    while busy < seconds {
        let end = (at + per).min(rollouts.len());
        let batch = &rollouts[at..end];
        at = if end == rollouts.len() { 0 } else { end };
        let started = Instant::now();
        let b =
            build(batch, ctx, feature_dim, lstm_shape, config.a3c.gamma, config.env.clip_rewards, device)?;
        update(&mut model, &mut opt, std::slice::from_ref(&b), &config.a3c, config.optim.lr)?;
        if warm {
            warm = false;
            continue;
        }
        busy += started.elapsed().as_secs_f64();
        updates += 1;
        frames += b.real_steps as u64;
        padded += (b.steps * b.rollouts) as u64;
        used += b.rollouts as u64;
    }
    Ok(ReplayReport {
        rollouts: rollouts.len(),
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
        let mut rec = Recorder::create(&path, "run-a", 30).unwrap();
        assert!(rec.record(b"0123456789"));
        assert!(rec.record(b"abc"));
        assert!(!rec.record(b"0123456789"), "over the budget");
        assert!(!rec.record(b"x"), "the budget is spent for good");
        assert_eq!(rec.finish().unwrap(), 2);
        let (run, payloads) = read_recording(&path).unwrap();
        assert_eq!(run, "run-a");
        assert_eq!(payloads, vec![b"0123456789".to_vec(), b"abc".to_vec()]);

        // A record cut short at the end is left out; the whole ones are kept.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 2]).unwrap();
        assert_eq!(read_recording(&path).unwrap().1, vec![b"0123456789".to_vec()]);

        std::fs::write(&path, b"not a recording").unwrap();
        let err = format!("{:#}", read_recording(&path).unwrap_err());
        assert!(err.contains("not an omt rollout recording") && err.contains("--record-rollouts"), "{err}");
        let err = format!("{:#}", read_recording(&dir.path().join("missing.rec")).unwrap_err());
        assert!(err.contains("missing.rec"), "{err}");
    }
}
