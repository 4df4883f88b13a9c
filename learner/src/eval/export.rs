//! `omt-learner export`: a checkpoint's network as a plain PyTorch `state_dict` in safetensors, for
//! the `omt_torch` Python package (`python/`) and anyone who loads weights with
//! `safetensors.torch.load_file`.
//!
//! A checkpoint is the learner's resume file: model tensors under `model/<name>`, the RMSprop state
//! under `optim/...` and one JSON metadata entry `omt` (run position and the whole TOML config). An
//! export keeps only the model, under its PyTorch names, with the metadata a loader needs to build
//! the module first: `omt.kind`, `omt.config` (the `[model]` section as JSON), `omt.feature_dim`,
//! and the provenance `omt.version`, `omt.updates`, `omt.frames`, `omt.source`.
//!
//! The export goes through the network itself: the checkpoint's tensors are copied into a model
//! built from its config (every name and shape checked), and the model writes the file, so an export
//! always loads back into `Model::load_weights` and into `omt_torch.load`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::dims::WORD_DIM;
use omt_common::model::sp::SceneGraph;
use omt_common::model::{Model, ModelConfig, ModelKind};
use omt_common::objects::NUM_OBJECTS;
use tch::Tensor;

use crate::eval::policy;

/// What to export (`omt-learner export`'s command line).
#[derive(Clone, Debug, clap::Args)]
pub struct ExportArgs {
    /// A checkpoint file, or a run folder (its newest checkpoint).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Scene-feature size, needed only for omt-no-scene when the run's dataset is not readable here
    /// (checked against the weights otherwise).
    #[arg(long)]
    pub feature_dim: Option<usize>,
}

/// What an export wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ExportReport {
    /// The file written.
    pub out: PathBuf,
    /// The checkpoint read.
    pub checkpoint: PathBuf,
    /// The network kind.
    pub kind: ModelKind,
    /// Scene-feature size F.
    pub feature_dim: usize,
    /// Tensors in the file.
    pub tensors: usize,
    /// Values in those tensors.
    pub values: usize,
    /// Updates of the run at the checkpoint.
    pub updates: u64,
    /// Frames of the run at the checkpoint.
    pub frames: u64,
}

/// Exports the network of `args.checkpoint` to `args.out`.
pub fn export(args: &ExportArgs) -> Result<ExportReport> {
    let ckpt = policy::read_checkpoint(&args.checkpoint)?;
    let model_config = &ckpt.config.model;
    if model_config.kind == ModelKind::Random {
        bail!(
            "checkpoint {} is of kind random, which has no weights: there is nothing to export (in Python, \
             omt_torch.build({{\"kind\": \"random\"}}, feature_dim) gives the same uniform policy)",
            ckpt.path.display()
        );
    }
    let feature_dim = resolve_feature_dim(&ckpt.config, &ckpt.tensors, args.feature_dim, &ckpt.path)?;
    // Any graph will do for sp: its adjacency and node vectors are tensors of the checkpoint.
    let n = NUM_OBJECTS;
    let graph = SceneGraph { adjacency: vec![0.0; n * n], node_vectors: vec![0.0; n * WORD_DIM] };
    let mut model = Model::with_graph(model_config, feature_dim as i64, tch::Device::Cpu, &graph)
        .with_context(|| format!("building the {} network of {}", model_config.kind, ckpt.path.display()))?;
    policy::restore(&mut model, &ckpt.tensors, &ckpt.path)?;
    let source =
        ckpt.path.file_name().map_or_else(|| ckpt.path.display().to_string(), |f| f.to_string_lossy().into());
    let extra = HashMap::from([
        ("omt.version".to_string(), ckpt.weights_version.to_string()),
        ("omt.updates".to_string(), ckpt.updates.to_string()),
        ("omt.frames".to_string(), ckpt.frames.to_string()),
        ("omt.source".to_string(), source),
    ]);
    let bytes = model.export_weights_with(extra).context("writing the weights as safetensors")?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, &bytes).with_context(|| format!("writing {}", args.out.display()))?;
    Ok(ExportReport {
        out: args.out.clone(),
        checkpoint: ckpt.path.clone(),
        kind: model_config.kind,
        feature_dim,
        tensors: ckpt.tensors.len(),
        values: ckpt.tensors.iter().map(|(_, t)| t.numel()).sum(),
        updates: ckpt.updates,
        frames: ckpt.frames,
    })
}

/// The scene-feature size the weights were trained for, read from the first layer that takes scene
/// features (`None` for `omt-no-scene`, whose weights never see them, and `random`).
pub fn feature_dim_of(config: &ModelConfig, tensors: &[(String, Tensor)]) -> Option<usize> {
    let columns = |name: &str| {
        tensors.iter().find(|(n, _)| n == name).and_then(|(_, t)| t.size().get(1).map(|&c| c as usize))
    };
    match config.kind {
        ModelKind::Random | ModelKind::OmtNoScene => None,
        ModelKind::Baseline => columns("scene.weight").map(|c| c / config.baseline_history.max(1)),
        ModelKind::BaselineLstm | ModelKind::Sp => columns("scene.weight"),
        ModelKind::Omt
        | ModelKind::OmtNoObjectMemory
        | ModelKind::OmtNoSceneMemory
        | ModelKind::OmtNoTemporalEncoding
        | ModelKind::OmtNoTransformer => columns("f_v.weight"),
    }
}

/// The feature size from the weights, else `given`, else the run's dataset (its first training room).
fn resolve_feature_dim(
    config: &Config,
    tensors: &[(String, Tensor)],
    given: Option<usize>,
    path: &Path,
) -> Result<usize> {
    match (feature_dim_of(&config.model, tensors), given) {
        (Some(found), Some(given)) if found != given => bail!(
            "--feature-dim {given} disagrees with checkpoint {}, whose weights take {found}-d scene features (fix: drop --feature-dim)",
            path.display()
        ),
        (Some(found), _) => Ok(found),
        (None, Some(given)) if given > 0 => Ok(given),
        (None, Some(_)) => bail!("--feature-dim must be at least 1"),
        (None, None) => {
            let room = config.room_names().into_iter().next();
            let meta = room
                .as_deref()
                .map(|r| omt_sim::dataset::room_path(&config.env.dataset_dir, r))
                .map(|p| omt_sim::dataset::read_meta(&p).with_context(|| format!("reading {}", p.display())));
            match meta {
                Some(Ok(meta)) => Ok(meta.key.feature_dim),
                Some(Err(e)) => Err(e).with_context(|| {
                    format!(
                        "the weights of {} ({}) do not show the scene-feature size, and the run's dataset is not readable here (fix: pass --feature-dim, 1280 for the default encoder, 2048 for ResNet-50)",
                        path.display(),
                        config.model.kind
                    )
                }),
                None => bail!(
                    "the weights of {} ({}) do not show the scene-feature size and the config names no room (fix: pass --feature-dim)",
                    path.display(),
                    config.model.kind
                ),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn feature_size_is_read_from_the_first_scene_layer() {
        let t = |cols: i64| Tensor::zeros([512, cols], (tch::Kind::Float, tch::Device::Cpu));
        let of = |kind, name: &str, cols| {
            feature_dim_of(&ModelConfig::of(kind), &[(name.to_string(), t(cols)), ("x".into(), t(3))])
        };
        assert_eq!(of(ModelKind::Omt, "f_v.weight", 1280), Some(1280));
        assert_eq!(of(ModelKind::OmtNoTransformer, "f_v.weight", 64), Some(64));
        assert_eq!(of(ModelKind::Baseline, "scene.weight", 4 * 2048), Some(2048));
        assert_eq!(of(ModelKind::BaselineLstm, "scene.weight", 16), Some(16));
        assert_eq!(of(ModelKind::Sp, "scene.weight", 16), Some(16));
        assert_eq!(of(ModelKind::OmtNoScene, "f_v.weight", 16), None);
        assert_eq!(of(ModelKind::Omt, "scene.weight", 16), None);
    }
}
