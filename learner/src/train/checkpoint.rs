//! Checkpoints: the model, the RMSprop square averages and the run's position, in one safetensors file
//! written atomically, so that `--resume` continues where a run stopped.
//!
//! One file per checkpoint, `ckpt-<updates>.safetensors` in the run's `checkpoints/` folder: model
//! tensors under `model/<name>`, optimizer buffers under `optim/square_avg/<name>`, and the JSON
//! [`Meta`] (frames, updates, weight version, learning rate, counters, resolved config) in the
//! safetensors header metadata, with an FNV-1a checksum of the tensor bytes. A write goes to a temporary
//! file in the same folder, is fsynced, then renamed over the final name, and the folder is fsynced:
//! a crash at any point leaves either the new checkpoint or none, never a partial one, and the previous
//! checkpoints untouched.
//!
//! A checkpoint holds finite tensors only: [`write`] refuses a model or optimizer state with a NaN or
//! an infinity ([`CheckpointError::NonFinite`]), and [`read`] refuses one too, so a diverged state can
//! neither replace a good checkpoint nor be resumed from. [`prune`] never deletes the newest checkpoint
//! that reads back whole, even when that means keeping more than asked.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use omt_common::model::weights::{copy_named, FitError};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::train::accounting::Counters;

/// Version of the checkpoint layout; bump it when [`Meta`] or the tensor naming changes.
pub const FORMAT_VERSION: u32 = 1;

const META_KEY: &str = "omt";
const MODEL_PREFIX: &str = "model/";
const OPTIM_PREFIX: &str = "optim/square_avg/";

/// Where the learner stands, saved beside the tensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// [`FORMAT_VERSION`] of the writer.
    pub format: u32,
    /// Real environment steps consumed so far (the learning-rate schedule's position).
    pub frames: u64,
    /// Updates applied so far.
    pub updates: u64,
    /// Last weight version published.
    pub weights_version: u64,
    /// Epoch of the learner incarnation that wrote it; a resumed learner takes a higher one, so that its
    /// actors follow it and not the old one (epochs only move up). 0 in checkpoints of older builds.
    #[serde(default)]
    pub epoch: u64,
    /// Learning rate of the next update.
    pub lr: f64,
    /// The learner's counters.
    pub counters: Counters,
    /// The resolved config of the run, as TOML.
    pub config_toml: String,
    /// Where `updates.jsonl` and `episodes.jsonl` ended when it was written: a resumed run truncates
    /// them there, so that no line is written twice. `None` in checkpoints of older builds.
    #[serde(default)]
    pub metrics: Option<MetricsAt>,
    /// FNV-1a 64 of the tensor bytes, in file order (filled in by [`write`]).
    pub checksum: u64,
}

/// Lengths in bytes of a run's metrics files (whole lines only).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct MetricsAt {
    /// Of `updates.jsonl`.
    pub updates_jsonl: u64,
    /// Of `episodes.jsonl`.
    pub episodes_jsonl: u64,
}

/// A checkpoint in memory: the meta and the named tensors (CPU, f32).
pub struct Checkpoint {
    /// Position of the run.
    pub meta: Meta,
    /// Model variables by name.
    pub model: Vec<(String, Tensor)>,
    /// RMSprop square averages by parameter name.
    pub optimizer: Vec<(String, Tensor)>,
}

/// Errors writing or reading a checkpoint; each names the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file system refused.
    #[error(
        "checkpoint {path}: {source} (fix: check that the run folder is writable and the disk not full)"
    )]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is damaged or not an omt checkpoint.
    #[error("checkpoint {path} is unreadable: {detail} (fix: delete it to resume from the previous checkpoint, or start a new run)")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// A tensor holds a NaN or an infinity: the state diverged, and is not written (or not resumed).
    #[error("checkpoint {path}: tensor {name} holds {value} (fix: the run diverged or trained on poisoned input; resume from an earlier checkpoint, with a lower optim.lr if it repeats)")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// The tensor.
        name: String,
        /// Its first non-finite value.
        value: f32,
    },
    /// A tensor could not be converted.
    #[error("checkpoint {path}: tensor {name}: {source}")]
    Tensor {
        /// The file.
        path: PathBuf,
        /// The tensor.
        name: String,
        /// The tch error.
        source: tch::TchError,
    },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_owned(), source }
}

fn fnv1a(hash: u64, bytes: &[u8]) -> u64 {
    bytes.iter().fold(hash, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// The file name of the checkpoint after `updates` updates.
pub fn file_name(updates: u64) -> String {
    format!("ckpt-{updates:012}.safetensors")
}

fn updates_of(name: &str) -> Option<u64> {
    name.strip_prefix("ckpt-")?.strip_suffix(".safetensors")?.parse().ok()
}

fn tensor_bytes(path: &Path, name: &str, t: &Tensor) -> Result<(Vec<usize>, Vec<u8>), CheckpointError> {
    let t = t.detach().to_device(tch::Device::Cpu).to_kind(tch::Kind::Float).contiguous();
    let shape = t.size().iter().map(|&d| d as usize).collect();
    let values = Vec::<f32>::try_from(t.flatten(0, -1)).map_err(|source| CheckpointError::Tensor {
        path: path.to_owned(),
        name: name.to_owned(),
        source,
    })?;
    Ok((shape, values.iter().flat_map(|v| v.to_le_bytes()).collect()))
}

/// Checks that the little-endian f32 `bytes` of tensor `name` are all finite.
fn check_finite(path: &Path, name: &str, bytes: &[u8]) -> Result<(), CheckpointError> {
    let value =
        bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).find(|v| !v.is_finite());
    match value {
        Some(value) => {
            Err(CheckpointError::NonFinite { path: path.to_owned(), name: name.to_owned(), value })
        }
        None => Ok(()),
    }
}

/// Writes `ckpt` into folder `dir` (created if needed) as [`file_name`]`(meta.updates)`, atomically;
/// returns the file's path.
pub fn write(dir: &Path, ckpt: &Checkpoint) -> Result<PathBuf, CheckpointError> {
    write_named(dir, &file_name(ckpt.meta.updates), ckpt)
}

/// [`write`] under file name `name` in `dir` (evaluation snapshots; [`list`] and [`prune`] see only
/// [`file_name`]s).
pub fn write_named(dir: &Path, name: &str, ckpt: &Checkpoint) -> Result<PathBuf, CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let path = dir.join(name);
    let mut named: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (prefix, list) in [(MODEL_PREFIX, &ckpt.model), (OPTIM_PREFIX, &ckpt.optimizer)] {
        for (name, t) in list {
            let key = format!("{prefix}{name}");
            let (shape, bytes) = tensor_bytes(&path, &key, t)?;
            check_finite(&path, &key, &bytes)?;
            named.push((key, shape, bytes));
        }
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let mut meta = ckpt.meta.clone();
    meta.format = FORMAT_VERSION;
    meta.checksum = named.iter().fold(FNV_OFFSET, |h, (_, _, b)| fnv1a(h, b));
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.clone(), detail };
    let views = named
        .iter()
        .map(|(k, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (k.clone(), v))
                .map_err(|e| corrupt(format!("{e:?}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let meta_json = serde_json::to_string(&meta).map_err(|e| corrupt(e.to_string()))?;
    let metadata = Some(HashMap::from([(META_KEY.to_owned(), meta_json)]));
    let bytes = safetensors::tensor::serialize(views, &metadata).map_err(|e| corrupt(format!("{e:?}")))?;

    let tmp = dir.join(format!(".{name}.tmp"));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        f.write_all(&bytes).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, &path).map_err(io_err(&path))
    })();
    if written.is_err() {
        // A full disk (or any failed step) must not leave a partial file behind to fill it further.
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    // The rename is durable only once the folder itself is synced.
    std::fs::File::open(dir).and_then(|d| d.sync_all()).map_err(io_err(dir))?;
    Ok(path)
}

/// Reads and verifies the checkpoint at `path`.
pub fn read(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let corrupt = |detail: String| CheckpointError::Corrupt { path: path.to_owned(), detail };
    let (_, header) =
        SafeTensors::read_metadata(&bytes).map_err(|e| corrupt(format!("bad header: {e:?}")))?;
    let meta_json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| corrupt("no omt metadata: not an omt checkpoint".into()))?;
    let meta: Meta = serde_json::from_str(meta_json).map_err(|e| corrupt(format!("bad metadata: {e}")))?;
    if meta.format != FORMAT_VERSION {
        return Err(corrupt(format!("format {} written, this build reads {FORMAT_VERSION}", meta.format)));
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(format!("bad tensors: {e:?}")))?;
    let mut tensors = st.tensors();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let checksum = tensors.iter().fold(FNV_OFFSET, |h, (_, v)| fnv1a(h, v.data()));
    if checksum != meta.checksum {
        return Err(corrupt(format!(
            "checksum {checksum:#x}, {:#x} written: the tensor bytes are damaged",
            meta.checksum
        )));
    }
    let mut model = Vec::new();
    let mut optimizer = Vec::new();
    for (name, view) in tensors {
        if view.dtype() != Dtype::F32 {
            return Err(corrupt(format!("tensor {name} is {:?}, expected F32", view.dtype())));
        }
        check_finite(path, &name, view.data())?;
        let values: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::from_slice(&values).reshape(&shape);
        if let Some(n) = name.strip_prefix(MODEL_PREFIX) {
            model.push((n.to_owned(), t));
        } else if let Some(n) = name.strip_prefix(OPTIM_PREFIX) {
            optimizer.push((n.to_owned(), t));
        } else {
            return Err(corrupt(format!("unexpected tensor {name}")));
        }
    }
    Ok(Checkpoint { meta, model, optimizer })
}

impl Checkpoint {
    /// A checkpoint of the variables of `vs` and the state of `opt` at position `meta` (tensors are
    /// copied, so training may go on while it is written).
    pub fn capture(vs: &tch::nn::VarStore, opt: &crate::train::rmsprop::RmsProp, meta: Meta) -> Checkpoint {
        let copy = |(n, t): (String, Tensor)| (n, t.detach().copy());
        let mut model: Vec<(String, Tensor)> = vs.variables().into_iter().map(copy).collect();
        model.sort_by(|a, b| a.0.cmp(&b.0));
        let optimizer = opt.state().into_iter().map(copy).collect();
        Checkpoint { meta, model, optimizer }
    }

    /// Copies the model tensors into the variables of `vs` ([`copy_named`]: names and shapes must match
    /// exactly, values be finite, nothing is written unless all fit) and the square averages into `opt`
    /// (`path` names the checkpoint in the error).
    pub fn restore(
        &self,
        path: &Path,
        vs: &mut tch::nn::VarStore,
        opt: &mut crate::train::rmsprop::RmsProp,
    ) -> Result<(), CheckpointError> {
        let mismatch = |detail: String| CheckpointError::Corrupt {
            path: path.to_owned(),
            detail: format!("{detail}; it was written for another [model] config"),
        };
        copy_named(vs, &self.model).map_err(|e| match e {
            FitError::Tensor { name, source } => {
                CheckpointError::Tensor { path: path.to_owned(), name, source }
            }
            e => mismatch(e.to_string()),
        })?;
        opt.load_state(&self.optimizer).map_err(|e| mismatch(e.0))
    }
}

/// The newest checkpoint in `dir` (by update count), or `None` when there is none (or no folder).
pub fn latest(dir: &Path) -> Result<Option<PathBuf>, CheckpointError> {
    Ok(list(dir)?.pop())
}

/// The newest checkpoint in `dir` that [`read`]s back (whole, verified, finite), with its path; a
/// damaged newer one is skipped with a warning naming it, so a resume continues from the previous good
/// state instead of failing on every restart (a scheduler's restart loop). `None` when `dir` holds no
/// checkpoint; the newest one's error when none reads back.
pub fn latest_good(dir: &Path) -> Result<Option<(PathBuf, Checkpoint)>, CheckpointError> {
    let mut first_error = None;
    for path in list(dir)?.into_iter().rev() {
        match read(&path) {
            Ok(ckpt) => {
                if let Some(e) = &first_error {
                    tracing::warn!("resuming from the previous good checkpoint {}: {e}", path.display());
                }
                return Ok(Some((path, ckpt)));
            }
            Err(e) => {
                tracing::warn!("skipping a damaged checkpoint: {e}");
                first_error.get_or_insert(e);
            }
        }
    }
    first_error.map_or(Ok(None), Err)
}

/// Every checkpoint file in `dir`, oldest first. Temporary files of interrupted writes are ignored.
pub fn list(dir: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(dir)(e)),
    };
    let mut found = Vec::new();
    for entry in entries {
        let entry = entry.map_err(io_err(dir))?;
        if let Some(n) = entry.file_name().to_str().and_then(updates_of) {
            found.push((n, entry.path()));
        }
    }
    found.sort();
    Ok(found.into_iter().map(|(_, p)| p).collect())
}

/// Deletes all but the newest `keep` checkpoints in `dir`, except the newest good one (it [`read`]s
/// back: whole, verified, finite), which is never deleted: when the newest `keep` are all damaged, a
/// resume still has a state to continue from. Normally the newest is good and is the only one read.
pub fn prune(dir: &Path, keep: usize) -> Result<(), CheckpointError> {
    let all = list(dir)?;
    let good = all.iter().rposition(|p| match read(p) {
        Ok(_) => true,
        Err(e) => {
            tracing::warn!("{e}");
            false
        }
    });
    let excess = all.len().saturating_sub(keep);
    for (i, path) in all[..excess].iter().enumerate() {
        if Some(i) != good {
            std::fs::remove_file(path).map_err(io_err(path))?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    fn sample(updates: u64) -> Checkpoint {
        let model = vec![
            ("head.weight".to_string(), Tensor::arange(6, (Kind::Float, tch::Device::Cpu)).reshape([2, 3])),
            ("head.bias".to_string(), Tensor::from_slice(&[0.5f32, -0.5])),
        ];
        let optimizer = model.iter().map(|(n, t)| (n.clone(), t.square() * 0.01)).collect();
        let meta = Meta {
            format: FORMAT_VERSION,
            frames: 12_345 * updates,
            updates,
            weights_version: updates / 2,
            epoch: 17,
            lr: 6.5e-4,
            counters: Counters::default(),
            config_toml: "model = \"omt\"\n".into(),
            metrics: Some(MetricsAt { updates_jsonl: 40, episodes_jsonl: 7 }),
            checksum: 0,
        };
        Checkpoint { meta, model, optimizer }
    }

    fn same(a: &[(String, Tensor)], b: &[(String, Tensor)]) {
        let mut a: Vec<_> = a.iter().collect();
        let mut b: Vec<_> = b.iter().collect();
        a.sort_by(|x, y| x.0.cmp(&y.0));
        b.sort_by(|x, y| x.0.cmp(&y.0));
        assert_eq!(a.len(), b.len());
        for ((na, ta), (nb, tb)) in a.iter().zip(&b) {
            assert_eq!(na, nb);
            assert!(ta.equal(tb), "{na}");
        }
    }

    #[test]
    fn round_trip_keeps_everything() {
        let dir = tempfile::tempdir().unwrap();
        let ckpt = sample(10);
        let path = write(dir.path(), &ckpt).unwrap();
        assert_eq!(path.file_name().unwrap(), "ckpt-000000000010.safetensors");
        let back = read(&path).unwrap();
        assert_eq!(Meta { checksum: back.meta.checksum, ..ckpt.meta.clone() }, back.meta);
        same(&ckpt.model, &back.model);
        same(&ckpt.optimizer, &back.optimizer);
        assert_eq!(latest(dir.path()).unwrap(), Some(path));
    }

    #[test]
    fn damaged_files_are_named_with_the_fix() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), &sample(3)).unwrap();
        let good = std::fs::read(&path).unwrap();
        let check = |bytes: &[u8]| {
            std::fs::write(&path, bytes).unwrap();
            let e = read(&path).err().expect("damaged checkpoint must fail").to_string();
            assert!(e.contains(&path.display().to_string()) && e.contains("fix"), "{e}");
        };
        check(&good[..good.len() / 2]);
        check(&good[..5]);
        check(b"");
        let mut flipped = good.clone();
        let last = flipped.len() - 3;
        flipped[last] ^= 0x40;
        check(&flipped);
        check(b"not a checkpoint at all, just some text that is long enough");
    }

    /// A damaged newest checkpoint is skipped for the previous good one; only when none is good does
    /// the resume fail, with the newest one's error.
    #[test]
    fn a_damaged_newest_checkpoint_falls_back_to_the_previous_good_one() {
        let dir = tempfile::tempdir().unwrap();
        assert!(latest_good(dir.path()).unwrap().is_none());
        let first = write(dir.path(), &sample(1)).unwrap();
        let second = write(dir.path(), &sample(2)).unwrap();
        let bytes = std::fs::read(&second).unwrap();
        std::fs::write(&second, &bytes[..bytes.len() / 2]).unwrap();
        let (path, ckpt) = latest_good(dir.path()).unwrap().unwrap();
        assert_eq!((path, ckpt.meta.updates), (first.clone(), 1));
        std::fs::write(&first, b"damaged too").unwrap();
        let e = latest_good(dir.path()).err().expect("no good checkpoint").to_string();
        assert!(e.contains(&second.display().to_string()), "{e}");
    }

    #[test]
    fn an_interrupted_write_leaves_the_previous_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let first = write(dir.path(), &sample(1)).unwrap();
        // A crash during the next write leaves only its temporary file behind.
        std::fs::write(dir.path().join(format!(".{}.tmp", file_name(2))), b"partial").unwrap();
        assert_eq!(latest(dir.path()).unwrap(), Some(first.clone()));
        assert_eq!(read(&first).unwrap().meta.updates, 1);
        // The next complete write replaces the temporary file and becomes the latest.
        let second = write(dir.path(), &sample(2)).unwrap();
        assert_eq!(latest(dir.path()).unwrap(), Some(second));
        assert_eq!(list(dir.path()).unwrap().len(), 2);
    }

    /// A checkpoint write that failed (a full disk, here a rename onto a folder) left
    /// its temporary file behind; now it is removed, and the error names the file.
    #[test]
    fn a_failed_write_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join(file_name(3))).unwrap();
        let e = write(dir.path(), &sample(3)).expect_err("a rename onto a folder fails").to_string();
        assert!(e.contains(&file_name(3)), "{e}");
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "temporary files left: {left:?}");
    }

    #[test]
    fn a_model_and_its_optimizer_resume_exactly() {
        let make = |seed: i64| {
            tch::manual_seed(seed);
            let vs = tch::nn::VarStore::new(tch::Device::Cpu);
            let lin = tch::nn::linear(vs.root() / "l", 3, 2, Default::default());
            let opt = crate::train::rmsprop::RmsProp::new(vs.variables().into_iter().collect(), 0.99, 0.1);
            (vs, lin, opt)
        };
        let (vs, lin, mut opt) = make(1);
        let x = Tensor::ones([4, 3], (Kind::Float, tch::Device::Cpu));
        tch::nn::Module::forward(&lin, &x).sum(Kind::Float).backward();
        opt.step(0.01);
        let meta = sample(1).meta;
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), &Checkpoint::capture(&vs, &opt, meta)).unwrap();
        let (mut vs2, lin2, mut opt2) = make(2);
        read(&path).unwrap().restore(&path, &mut vs2, &mut opt2).unwrap();
        assert!(tch::nn::Module::forward(&lin, &x).equal(&tch::nn::Module::forward(&lin2, &x)));
        for ((n1, s1), (n2, s2)) in opt.state().iter().zip(opt2.state().iter()) {
            assert_eq!(n1, n2);
            assert!(s1.equal(s2), "{n1}");
        }
        // Another model shape is refused with the file's name.
        let vs3 = tch::nn::VarStore::new(tch::Device::Cpu);
        let _l = tch::nn::linear(vs3.root() / "l", 5, 2, Default::default());
        let mut vs3 = vs3;
        let mut opt3 = crate::train::rmsprop::RmsProp::new(vs3.variables().into_iter().collect(), 0.99, 0.1);
        let e = read(&path).unwrap().restore(&path, &mut vs3, &mut opt3).unwrap_err().to_string();
        assert!(e.contains(&path.display().to_string()) && e.contains("[model]"), "{e}");
    }

    #[test]
    fn non_finite_tensors_are_refused_and_nothing_is_left_behind() {
        // A NaN model must never replace a good checkpoint.
        let dir = tempfile::tempdir().unwrap();
        for (what, poison) in [("model", f32::NAN), ("optimizer", f32::INFINITY)] {
            let mut ckpt = sample(7);
            let list = if what == "model" { &mut ckpt.model } else { &mut ckpt.optimizer };
            list[1].1 = Tensor::from_slice(&[0.5f32, poison]);
            let e =
                write(dir.path(), &ckpt).expect_err("a non-finite checkpoint must be refused").to_string();
            assert!(e.contains("head.bias") && e.contains("fix"), "{e}");
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "no file, no temporary file");
    }

    #[test]
    fn pruning_keeps_the_newest_good_checkpoint() {
        // The two newest are damaged (a crash mid-disk, a bad sector): pruning to two must still keep the
        // newest readable, finite checkpoint, the only one a resume can continue from.
        let dir = tempfile::tempdir().unwrap();
        for u in [1, 2, 3, 4] {
            write(dir.path(), &sample(u)).unwrap();
        }
        for u in [3, 4] {
            let path = dir.path().join(file_name(u));
            let mut bytes = std::fs::read(&path).unwrap();
            let last = bytes.len() - 3;
            bytes[last] ^= 0x40;
            std::fs::write(&path, bytes).unwrap();
        }
        prune(dir.path(), 2).unwrap();
        let names: Vec<String> = list(dir.path())
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into())
            .collect();
        assert_eq!(names, [file_name(2), file_name(3), file_name(4)]);
    }

    #[test]
    fn prune_keeps_the_newest() {
        let dir = tempfile::tempdir().unwrap();
        for u in [5, 1, 20, 10] {
            write(dir.path(), &sample(u)).unwrap();
        }
        prune(dir.path(), 2).unwrap();
        let names: Vec<String> = list(dir.path())
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into())
            .collect();
        assert_eq!(names, [file_name(10), file_name(20)]);
        assert_eq!(latest(&dir.path().join("missing")).unwrap(), None);
    }
}
