//! The network an evaluation acts with: a trained checkpoint, rebuilt from the `[model]` section of the
//! run's saved config with the dataset's feature size, or a freshly initialised network of a kind
//! (`random` needs no weights at all).
//!
//! Only the model variables are restored (the optimizer state of the checkpoint is not needed to act),
//! by name, and every name and shape must match, so a checkpoint of another network or feature size is
//! refused with the reason instead of acting with half-loaded weights.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::weights::copy_named;
use omt_common::model::{Model, ModelKind};
use tch::Device;

use crate::train::checkpoint;

/// Where an evaluated network comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicySource {
    /// A checkpoint file, or a run folder (its newest checkpoint).
    Checkpoint(PathBuf),
    /// A freshly initialised network of this kind (seeded); `random` is the paper's Random row.
    Fresh(ModelKind),
}

impl PolicySource {
    /// Parses `random` (or another model kind) as [`PolicySource::Fresh`], anything else as a path.
    pub fn parse(text: &str) -> PolicySource {
        match ModelKind::from_str(text) {
            Ok(kind) => PolicySource::Fresh(kind),
            Err(_) => PolicySource::Checkpoint(PathBuf::from(text)),
        }
    }

    /// A short name for tables and legends: the model kind, or the run folder's name.
    pub fn default_label(&self) -> String {
        match self {
            PolicySource::Fresh(kind) => kind.name().to_owned(),
            PolicySource::Checkpoint(p) => {
                let dir = if p.is_dir() { Some(p.as_path()) } else { p.parent() };
                dir.and_then(|d| d.file_name())
                    .map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into())
            }
        }
    }
}

/// A checkpoint read from disk, not yet turned into a network.
pub struct LoadedCheckpoint {
    /// The checkpoint file (a run folder resolved to its newest checkpoint).
    pub path: PathBuf,
    /// The run's resolved config, as saved in the checkpoint.
    pub config: Config,
    /// Model variables by name.
    pub tensors: Vec<(String, tch::Tensor)>,
    /// Updates of the run when it was written.
    pub updates: u64,
    /// Frames of the run when it was written.
    pub frames: u64,
    /// The weight version the run had published when it was written.
    pub weights_version: u64,
}

/// Reads the checkpoint `path` (a file, or a run folder whose newest checkpoint is taken).
pub fn read_checkpoint(path: &Path) -> Result<LoadedCheckpoint> {
    let file = if path.is_dir() {
        checkpoint::latest(path)?.with_context(|| {
            format!(
                "no checkpoint in {} (fix: pass a ckpt-*.safetensors file or a run folder of `omt-learner train` that has written one)",
                path.display()
            )
        })?
    } else if path.exists() {
        path.to_owned()
    } else {
        bail!(
            "checkpoint {} does not exist (fix: pass a ckpt-*.safetensors file or a run folder, or --model random)",
            path.display()
        );
    };
    let ckpt = checkpoint::read(&file).with_context(|| {
        format!(
            "evaluating {} (fix: pass a checkpoint that `omt-learner train` wrote, or its run folder)",
            file.display()
        )
    })?;
    let config = Config::from_toml(&ckpt.meta.config_toml, &file)
        .with_context(|| format!("the config saved in checkpoint {}", file.display()))?;
    Ok(LoadedCheckpoint {
        path: file,
        config,
        tensors: ckpt.model,
        updates: ckpt.meta.updates,
        frames: ckpt.meta.frames,
        weights_version: ckpt.meta.weights_version,
    })
}

/// Copies `tensors` into the variables of `model` ([`copy_named`]: every name and shape must match,
/// every value be finite).
pub fn restore(model: &mut Model, tensors: &[(String, tch::Tensor)], path: &Path) -> Result<()> {
    copy_named(model.var_store(), tensors).map_err(|e| {
        anyhow::anyhow!(
            "checkpoint {}: {e} (the checkpoint was written for another network or feature size; this {} expects {}-d scene features: evaluate on rooms built with the training run's encoder)",
            path.display(),
            model.config().kind,
            model.feature_dim()
        )
    })?;
    model.weights_changed();
    Ok(())
}

/// Builds the network of `config.model` for `feature_dim`-d features (sp with the relation graph of the
/// rooms generated with `scene_seed`), on `device`.
pub fn build(config: &Config, feature_dim: usize, scene_seed: u64, device: Device) -> Result<Model> {
    omt_sim::relations::build_model(&config.model, feature_dim as i64, device, scene_seed)
        .with_context(|| format!("building the {} network", config.model.kind))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sources_parse_kinds_and_paths() {
        assert_eq!(PolicySource::parse("random"), PolicySource::Fresh(ModelKind::Random));
        assert_eq!(PolicySource::parse("omt"), PolicySource::Fresh(ModelKind::Omt));
        assert_eq!(
            PolicySource::parse("runs/x/ckpt.safetensors"),
            PolicySource::Checkpoint("runs/x/ckpt.safetensors".into())
        );
        assert_eq!(
            PolicySource::Checkpoint("runs/quick__omt__0/ckpt-1.safetensors".into()).default_label(),
            "quick__omt__0"
        );
    }

    #[test]
    fn restore_refuses_a_network_of_another_feature_size() {
        let cfg = Config {
            model: omt_common::model::ModelConfig { memory: 4, ..Default::default() },
            ..Config::default()
        };
        let a = build(&cfg, 32, 0, Device::Cpu).unwrap();
        let mut b = build(&cfg, 48, 0, Device::Cpu).unwrap();
        let tensors: Vec<(String, tch::Tensor)> = a.var_store().variables().into_iter().collect();
        let e = restore(&mut b, &tensors, Path::new("x.safetensors")).unwrap_err().to_string();
        assert!(e.contains("x.safetensors") && e.contains("48-d"), "{e}");
        let mut c = build(&cfg, 32, 0, Device::Cpu).unwrap();
        restore(&mut c, &tensors, Path::new("x.safetensors")).unwrap();
        for (name, t) in a.var_store().variables() {
            assert!(t.equal(&c.var_store().variables()[&name]), "{name}");
        }
    }
}
