//! The network a learner trains: built for the run's training rooms (their feature size, scene seed
//! and, with `model.feature_norm`, feature statistics) or restored with its optimizer from the run's
//! latest checkpoint on `--resume`, together with where the run stands ([`Progress`]). `omt-learner
//! replay` builds its network here too, so that a replayed stream meets the same model as the run.

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::{Model, ModelKind};
use omt_common::wire::ModelFit;
use tch::Device;

use crate::train::accounting::Counters;
use crate::train::checkpoint;
use crate::train::rmsprop::RmsProp;
use crate::train::run::{check_resumed_config, Run};
use crate::train::schedule::learning_rate;
use crate::train::update::trainable;

/// The network being trained, its optimizer, and what the batcher needs to feed it.
pub(crate) struct Trainee {
    pub(crate) model: Model,
    pub(crate) opt: RmsProp,
    pub(crate) feature_dim: usize,
    pub(crate) dev: Device,
    /// False under `--consume-only` and for models without trainable weights.
    pub(crate) learns: bool,
    pub(crate) context: usize,
    pub(crate) lstm_shape: Option<[i64; 3]>,
}

/// Where the run stands.
pub(crate) struct Progress {
    pub(crate) frames: u64,
    pub(crate) updates: u64,
    /// The last weight version published.
    pub(crate) version: u64,
    pub(crate) lr: f64,
    pub(crate) start_frames: u64,
    pub(crate) start_updates: u64,
    pub(crate) end_frames: u64,
    /// Where the metrics files ended at the checkpoint resumed from.
    pub(crate) metrics_at: Option<checkpoint::MetricsAt>,
}

/// The model and optimizer of `run`, restored from its latest checkpoint on `--resume`, with the progress
/// and counters they continue from and the epoch of the learner that wrote the checkpoint (0 without).
pub(crate) fn open_trainee(run: &Run) -> Result<(Trainee, Progress, Counters, u64)> {
    let config = &run.config;
    let (mut model, feature_dim, dev) = learner_model(config)?;
    let params = trainable(&model);
    let learns = !params.is_empty() && !run.args.consume_only;
    let mut opt = RmsProp::new(params, config.optim.alpha, config.optim.eps);
    let (mut frames, mut updates, mut version, mut counters) = (0u64, 0u64, 0u64, Counters::default());
    let mut resumed_epoch = 0;
    let mut metrics_at = None;
    if run.args.resume {
        let (path, ckpt) = checkpoint::latest_good(&run.dir)?.with_context(|| {
            format!("--resume: no checkpoint in {} (fix: start without --resume)", run.dir.display())
        })?;
        check_resumed_config(run, &ckpt.meta.config_toml)?;
        metrics_at = ckpt.meta.metrics;
        ckpt.restore(&path, model.var_store_mut(), &mut opt)?;
        model.weights_changed();
        frames = ckpt.meta.frames;
        updates = ckpt.meta.updates;
        version = ckpt.meta.weights_version;
        counters = ckpt.meta.counters.clone().resumed();
        resumed_epoch = ckpt.meta.epoch;
        tracing::info!("resumed from {}: {frames} frames, {updates} updates", path.display());
    }
    let end_frames =
        run.args.max_frames.map_or(config.a3c.total_frames, |m| (frames + m).min(config.a3c.total_frames));
    let lr = learning_rate(config.optim.lr, frames, config.a3c.total_frames, config.optim.lr_decay);
    let at = Progress {
        frames,
        updates,
        version,
        lr,
        start_frames: frames,
        start_updates: updates,
        end_frames,
        metrics_at,
    };
    let net = Trainee {
        context: model.context_len(),
        lstm_shape: lstm_shape(config),
        model,
        opt,
        feature_dim,
        dev,
        learns,
    };
    Ok((net, at, counters, resumed_epoch))
}

/// What a rollout must be to fit `net`'s model: its feature width, memory prefix and recurrent state.
pub(crate) fn model_fit(net: &Trainee) -> ModelFit {
    ModelFit {
        feature_dim: net.feature_dim,
        context: net.context,
        recurrent: net.lstm_shape.map(|[layers, _, hidden]| vec![2, layers as u32, hidden as u32]),
    }
}

/// The learner's network for `config`, on `learner.device`, seeded by `run.seed`, with the feature size
/// and scene seed of the first training room's dataset. Returns it with its feature size and device.
pub(crate) fn learner_model(config: &Config) -> Result<(Model, usize, Device)> {
    let rooms = config.room_names();
    // The check every actor applies too: every training room of the first one's build key.
    let key = omt_sim::dataset::training_key(&config.env.dataset_dir, &rooms).with_context(|| {
        format!(
            "reading the training rooms' headers in {} (fix: build the rooms with `omt-sim build --scenes ... --out {}`)",
            config.env.dataset_dir.display(),
            config.env.dataset_dir.display()
        )
    })?;
    let dev = config.learner.device.resolve().context("learner.device")?;
    omt_common::device::log_device("learner", dev, true);
    tch::manual_seed(config.run.seed as i64);
    let mut model =
        omt_sim::relations::build_model(&config.model, key.feature_dim as i64, dev, key.scene_seed)?;
    // The update's number format; the variables, their gradients and RMSprop's state stay f32.
    model.set_precision(config.learner.precision);
    if config.model.feature_norm {
        let (mean, std) = training_feature_statistics(config, &rooms, key.feature_dim)?;
        model.set_feature_norm(&mean, &std)?;
    }
    Ok((model, key.feature_dim, dev))
}

/// Per-dimension mean and standard deviation of the scene features of every state of the training
/// `rooms`, for `model.feature_norm` (a resumed run takes the checkpoint's instead).
fn training_feature_statistics(
    config: &Config,
    rooms: &[String],
    dim: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let mut rows: Vec<f32> = Vec::new();
    for room in rooms {
        let path = omt_sim::dataset::room_path(&config.env.dataset_dir, room);
        let data = omt_sim::dataset::RoomData::load(&path, None)
            .with_context(|| format!("reading {} for model.feature_norm", path.display()))?;
        if data.feature_dim() != dim {
            bail!(
                "{} has {}-d features, {} has {dim}-d (fix: build every room with the same encoder)",
                path.display(),
                data.feature_dim(),
                rooms[0]
            );
        }
        let start = rows.len();
        rows.resize(start + data.num_states() * dim, 0.0);
        for (i, out) in rows[start..].chunks_exact_mut(dim).enumerate() {
            data.feature_into(i, out);
        }
    }
    Ok(omt_common::model::feature_statistics(rows.chunks_exact(dim), dim))
}

/// The recurrent state shape `[layers, _, hidden]` the batcher wants, for baseline-lstm only.
pub(crate) fn lstm_shape(config: &Config) -> Option<[i64; 3]> {
    (config.model.kind == ModelKind::BaselineLstm).then_some([
        config.model.lstm_layers as i64,
        1,
        config.model.lstm_hidden as i64,
    ])
}
