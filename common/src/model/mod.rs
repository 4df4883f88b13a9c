//! Every network of the paper's Tables I and II behind one interface: [`ModelConfig`] picks the
//! network, [`Model::act`] runs a batch of environments one step (actor side, no gradient, cached
//! slot embeddings), [`Model::learn_forward`] recomputes a batch of rollouts with gradients
//! (learner side, each step embedded once), and [`Model::export_weights`] /
//! [`Model::load_weights`] move the weights as safetensors with PyTorch `state_dict` names.
//!
//! Inputs per step: a scene feature `[F]` (F from the dataset, never a constant), the object context
//! grid `[16, 16]` (row-major `[y][x]`) and the target word vector `[300]` (L2-normalised).
//!
//! This file holds the interface and its dispatch: the configs, the public input and output types, and
//! [`Model`], which checks its inputs and hands each network its share. Each network keeps its forward
//! passes beside its layers: `omt.rs` (OMT and its ablations: acting through the slot-embedding cache,
//! learning on gathered windows), `baseline.rs` (the baseline and baseline-lstm), `sp.rs` (the scene
//! prior). `inputs.rs` holds what the dispatch hands a network, `window.rs` the learner's memory
//! windows.

pub mod baseline;
pub mod batch;
pub mod init;
mod inputs;
pub mod omt;
pub mod parts;
pub mod precision;
pub mod sp;
pub mod transformer;
pub mod weights;
mod window;

use std::collections::HashMap;
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::action::NUM_ACTIONS;
use crate::dims::shape::{GRID_SIDE, WORD_DIM};
use crate::osm::{ObjectSceneMemory, OsmError};
use baseline::{Baseline, BaselineLstm};
pub use batch::{ObservationBatch, ObservationRow, ObservationTensors};
use inputs::{check, ints, ActInputs, LearnInputs, Pass};
use omt::{CoreKind, Omt, OmtLayout, SlotCache};
use precision::to;
pub use precision::Precision;
use sp::{SceneGraph, ScenePrior};

/// Errors of the models; each names the input at fault and the fix.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// An input tensor or value is wrong.
    #[error("model input {input}: {reason}")]
    Input {
        /// Which input.
        input: String,
        /// What is wrong and how to fix it.
        reason: String,
    },
    /// The config is not usable.
    #[error("model config: {0}")]
    Config(String),
    /// The memory rejected a step.
    #[error(transparent)]
    Memory(#[from] OsmError),
    /// Weights bytes are not safetensors.
    #[error("weights are not a readable safetensors file ({reason}); send or load the bytes that Model::export_weights wrote")]
    CorruptWeights {
        /// The parser's complaint.
        reason: String,
    },
    /// A variable of the model is missing from the weights.
    #[error("weights lack tensor {name}; they were saved by another network kind or feature size: build the model with the checkpoint's config (its metadata names it)")]
    MissingTensor {
        /// Variable name.
        name: String,
    },
    /// The weights hold a tensor the model does not have.
    #[error("weights hold tensor {name}, which this model does not have; build the model with the checkpoint's config (its metadata names it)")]
    UnexpectedTensor {
        /// Tensor name.
        name: String,
    },
    /// A tensor's shape differs from the variable's.
    #[error("weights tensor {name} has shape {found:?}, the model expects {expected:?}; build the model with the checkpoint's feature_dim and memory")]
    TensorShape {
        /// Variable name.
        name: String,
        /// The model's shape.
        expected: Vec<i64>,
        /// The file's shape.
        found: Vec<i64>,
    },
    /// A tensor holds a NaN or an infinity.
    #[error(
        "weights tensor {name} holds a NaN or infinite value; load weights of a run that did not diverge"
    )]
    NonFiniteTensor {
        /// Variable name.
        name: String,
    },
    /// A tensor is not f32.
    #[error("weights tensor {name} is {found}, expected F32; export with Model::export_weights")]
    TensorDtype {
        /// Variable name.
        name: String,
        /// The file's dtype.
        found: String,
    },
    /// Writing the weights failed.
    #[error("exporting weights: {reason}")]
    Export {
        /// What failed.
        reason: String,
    },
    /// A libtorch call failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Which network (Tables I and II of the paper).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelKind {
    /// Uniform over the 9 actions, no parameters.
    Random,
    /// Scene Prior (Yang 2018): GCN over an object-relation graph.
    Sp,
    /// Druon 2020: 4 stacked scene features and the grid, no memory.
    Baseline,
    /// One frame and the grid into 3 LSTM layers of 512.
    BaselineLstm,
    /// Object Memory Transformer with memory `memory`.
    Omt,
    /// Ablation: the grid bypasses the memory and joins at the controller.
    OmtNoObjectMemory,
    /// Ablation: the current scene bypasses the memory and joins at the controller.
    OmtNoSceneMemory,
    /// Ablation: grids only.
    OmtNoScene,
    /// Ablation: `exp(-t/100)` concatenated instead of the sinusoidal encoding (SMT).
    OmtNoTemporalEncoding,
    /// Ablation: two FC + ReLU instead of the Transformer.
    OmtNoTransformer,
}

impl ModelKind {
    /// Every kind, in the order of the paper's tables.
    pub const ALL: [ModelKind; 10] = [
        ModelKind::Random,
        ModelKind::Sp,
        ModelKind::Baseline,
        ModelKind::BaselineLstm,
        ModelKind::Omt,
        ModelKind::OmtNoObjectMemory,
        ModelKind::OmtNoSceneMemory,
        ModelKind::OmtNoScene,
        ModelKind::OmtNoTemporalEncoding,
        ModelKind::OmtNoTransformer,
    ];

    /// The config name (`omt-no-scene-memory`, ...).
    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Random => "random",
            ModelKind::Sp => "sp",
            ModelKind::Baseline => "baseline",
            ModelKind::BaselineLstm => "baseline-lstm",
            ModelKind::Omt => "omt",
            ModelKind::OmtNoObjectMemory => "omt-no-object-memory",
            ModelKind::OmtNoSceneMemory => "omt-no-scene-memory",
            ModelKind::OmtNoScene => "omt-no-scene",
            ModelKind::OmtNoTemporalEncoding => "omt-no-temporal-encoding",
            ModelKind::OmtNoTransformer => "omt-no-transformer",
        }
    }
}

impl fmt::Display for ModelKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for ModelKind {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ModelKind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<&str> = ModelKind::ALL.iter().map(|k| k.name()).collect();
            ModelError::Config(format!("unknown model kind {s:?}; use one of {}", names.join(", ")))
        })
    }
}

/// The network and its sizes. Defaults are the paper's (OMT-32).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// Which network.
    pub kind: ModelKind,
    /// Object-Scene Memory length T of omt and its ablations (paper: 4, 16 or 32).
    pub memory: usize,
    /// Transformer attention heads (must divide 300).
    pub heads: usize,
    /// Transformer feed-forward width.
    pub feedforward: usize,
    /// Transformer encoder layers.
    pub encoder_layers: usize,
    /// Transformer decoder layers.
    pub decoder_layers: usize,
    /// Transformer dropout.
    pub dropout: f64,
    /// Scene features stacked by `baseline`.
    pub baseline_history: usize,
    /// LSTM layers of `baseline-lstm`.
    pub lstm_layers: usize,
    /// LSTM width of `baseline-lstm`.
    pub lstm_hidden: usize,
    /// GCN hidden width of `sp`.
    pub gcn_hidden: usize,
    /// How fresh weights are drawn: "pytorch" (PyTorch's defaults, as the reference code starts) or
    /// "kaiming" (tch's constructors; omt before this switch). See [`init`].
    pub init: init::Init,
    /// Factor on the fresh policy layer's weights (its bias is zeroed when not 1); 0.01 gives a
    /// near-uniform first policy (CleanRL / Sample Factory). 1 = as drawn (the reference).
    pub policy_init_scale: f64,
    /// Factor on the fresh value layer's weights (its bias is zeroed when not 1); 0.01 starts the
    /// value estimates near 0. 1 = as drawn (the reference).
    pub value_init_scale: f64,
    /// Normalise every scene feature per dimension, (x - mean) / std, before the network, with the
    /// statistics of the training rooms' features (observation normalisation, as Sample Factory and
    /// CleanRL do with running statistics; omt's features are frozen and finite, so the exact ones
    /// are used). The statistics are model variables (`feature_norm.mean`, `feature_norm.std`, not
    /// trained), so checkpoints and broadcast weights carry them. Off = the reference.
    pub feature_norm: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            kind: ModelKind::Omt,
            memory: 32,
            heads: 5,
            feedforward: 300,
            encoder_layers: 1,
            decoder_layers: 1,
            dropout: 0.1,
            baseline_history: 4,
            lstm_layers: 3,
            lstm_hidden: 512,
            gcn_hidden: 256,
            init: init::Init::Pytorch,
            policy_init_scale: 1.0,
            value_init_scale: 1.0,
            feature_norm: false,
        }
    }
}

impl ModelConfig {
    /// The default config of `kind` (memory 32).
    pub fn of(kind: ModelKind) -> Self {
        ModelConfig { kind, ..Default::default() }
    }

    /// Earlier frames a step's memory window reaches back to ([`Model::context_len`] of this config's
    /// network): `memory - 1` for omt and its ablations, `baseline_history - 1` for baseline, 0 for
    /// the others. A rollout carries up to this many frames before its first step.
    pub fn context_len(&self) -> usize {
        if OmtLayout::of(self.kind).is_some() {
            self.memory.saturating_sub(1)
        } else if self.kind == ModelKind::Baseline {
            self.baseline_history.saturating_sub(1)
        } else {
            0
        }
    }

    /// This config with every field its kind does not read set to the default: two configs with the
    /// same `as_read` build the same variables and compute the same outputs (a Baseline ignores the
    /// Transformer's dropout, omt-no-transformer its heads). The tables harness compares a finished
    /// run's config with the one it would train now by this.
    pub fn as_read(&self) -> ModelConfig {
        let d = ModelConfig::default();
        let layout = OmtLayout::of(self.kind);
        let transformer = layout.is_some_and(|l| l.core == CoreKind::Transformer);
        let mut c = self.clone();
        if layout.is_none() {
            c.memory = d.memory;
        }
        if !transformer {
            (c.heads, c.feedforward, c.dropout) = (d.heads, d.feedforward, d.dropout);
            (c.encoder_layers, c.decoder_layers) = (d.encoder_layers, d.decoder_layers);
        }
        if self.kind != ModelKind::Baseline {
            c.baseline_history = d.baseline_history;
        }
        if self.kind != ModelKind::BaselineLstm {
            (c.lstm_layers, c.lstm_hidden) = (d.lstm_layers, d.lstm_hidden);
        }
        if self.kind != ModelKind::Sp {
            c.gcn_hidden = d.gcn_hidden;
        }
        c
    }

    /// f32 values of the recurrent state a rollout carries (`[2, layers, hidden]` for baseline-lstm,
    /// none for the others).
    pub fn recurrent_elements(&self) -> usize {
        if self.kind == ModelKind::BaselineLstm {
            2usize.saturating_mul(self.lstm_layers).saturating_mul(self.lstm_hidden)
        } else {
            0
        }
    }

    /// Checks the sizes; the error names the field and the fix.
    pub fn validate(&self) -> Result<(), ModelError> {
        let positive = [
            ("memory", self.memory),
            ("heads", self.heads),
            ("feedforward", self.feedforward),
            ("baseline_history", self.baseline_history),
            ("lstm_layers", self.lstm_layers),
            ("lstm_hidden", self.lstm_hidden),
            ("gcn_hidden", self.gcn_hidden),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(ModelError::Config(format!("{name} is 0; it must be at least 1")));
        }
        if WORD_DIM as usize % self.heads != 0 {
            return Err(ModelError::Config(format!(
                "heads = {} does not divide d_model 300; use 5 (the paper), 3, 4, 6 or 10",
                self.heads
            )));
        }
        if !(self.policy_init_scale.is_finite() && self.policy_init_scale > 0.0) {
            return Err(ModelError::Config(format!(
                "policy_init_scale = {} must be a finite factor > 0 (1 = as drawn, 0.01 = near-uniform first policy)",
                self.policy_init_scale
            )));
        }
        if !(self.value_init_scale.is_finite() && self.value_init_scale > 0.0) {
            return Err(ModelError::Config(format!(
                "value_init_scale = {} must be a finite factor > 0 (1 = as drawn, 0.01 = first values near 0)",
                self.value_init_scale
            )));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(ModelError::Config(format!(
                "dropout = {} is outside [0, 1); the paper uses 0.1",
                self.dropout
            )));
        }
        Ok(())
    }
}

#[derive(Debug)]
enum Net {
    Random,
    Sp(ScenePrior),
    Baseline(Baseline),
    Lstm(BaselineLstm),
    Omt(Omt),
}

/// A network with its variables and the version of those weights.
#[derive(Debug)]
pub struct Model {
    vs: VarStore,
    net: Net,
    config: ModelConfig,
    feature_dim: i64,
    version: u64,
    /// Windows narrowed to their filled slots (see [`Model::set_window_trimming`]).
    trim: bool,
    /// Slots per window of each group of windows of the last windowed forward pass.
    widths: std::sync::Mutex<Vec<usize>>,
    /// `feature_norm.mean` and `feature_norm.std` `[F]` when `config.feature_norm`.
    feature_norm: Option<(Tensor, Tensor)>,
    /// The number format of [`Model::act`] and [`Model::learn_forward`].
    precision: Precision,
    /// bf16 acting: the network again over bf16 copies of the variables (see [`Model::act`]).
    shadow: std::sync::Mutex<Option<Shadow>>,
}

/// The network over bf16 copies of the model's variables (the head's kept f32), for acting in bf16
/// without casting every weight at every step; refreshed when the weights version changes.
#[derive(Debug)]
struct Shadow {
    version: u64,
    vs: VarStore,
    net: Net,
}

/// One step of observations for K environments.
#[derive(Debug)]
pub struct Observations<'a> {
    /// Scene features `[K, F]`.
    pub features: &'a Tensor,
    /// Object context grids `[K, 16, 16]`.
    pub grids: &'a Tensor,
    /// Target word vectors `[K, 300]`.
    pub targets: &'a Tensor,
    /// `true` for an environment whose episode begins with this step (its memory or LSTM state is
    /// cleared first).
    pub episode_start: &'a [bool],
    /// Each environment's dropout key for this step ([`dropout_key`]): with dropout on, the masks are
    /// then a function of the key ([`transformer::Masks::Keyed`]), so the learner, given the same keys
    /// ([`RolloutBatch::dropout_keys`]), recomputes the very policy that acted. `None`: fresh masks.
    pub dropout_keys: Option<&'a [u32]>,
}

/// The dropout key of step `step` of a rollout whose actor drew `seed` for it (SplitMix64 of both, its
/// upper 32 bits): what the actor passes in [`Observations::dropout_keys`] and the learner in
/// [`RolloutBatch::dropout_keys`].
pub fn dropout_key(seed: u64, step: u64) -> u32 {
    (crate::hash::splitmix64(seed ^ step.wrapping_mul(crate::hash::GOLDEN)) >> 32) as u32
}

/// Options of [`Model::act`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ActOptions {
    /// Keep dropout on while acting, as the reference code does (it never calls `eval()`). Off gives
    /// the deterministic policy the learner recomputes.
    pub dropout: bool,
    /// Also return the decoder's attention over memory slots (omt variants with a Transformer).
    pub attention: bool,
}

/// What [`Model::act`] returns.
#[derive(Debug)]
pub struct ActOutput {
    /// Policy logits `[K, 9]`.
    pub logits: Tensor,
    /// State values `[K]`.
    pub values: Tensor,
    /// Decoder source-attention weights over slots `[K, T]` (slot 0 = newest), averaged over heads,
    /// when asked and available.
    pub attention: Option<Tensor>,
}

#[derive(Debug)]
enum StateKind {
    Stateless,
    Memory { osm: ObjectSceneMemory, cache: Option<SlotCache> },
    Recurrent { h: Tensor, c: Tensor },
}

/// Per-environment acting state of K environments (memory and embedding cache, stacked features,
/// or LSTM state), made by [`Model::new_actor_state`].
#[derive(Debug)]
pub struct ActorState {
    envs: usize,
    kind: StateKind,
}

impl ActorState {
    /// Number of environments.
    pub fn envs(&self) -> usize {
        self.envs
    }

    /// The Object-Scene Memory, for networks that keep one (omt variants, baseline).
    pub fn memory(&self) -> Option<&ObjectSceneMemory> {
        match &self.kind {
            StateKind::Memory { osm, .. } => Some(osm),
            _ => None,
        }
    }

    /// Current LSTM state `(h, c)`, each `[layers, K, hidden]` (baseline-lstm): what a rollout ships
    /// as [`RolloutBatch::lstm_state`] before its first step.
    pub fn lstm_state(&self) -> Option<(Tensor, Tensor)> {
        match &self.kind {
            StateKind::Recurrent { h, c } => Some((h.copy(), c.copy())),
            _ => None,
        }
    }

    /// Clears environment `env` (its episode ended). Pushing a step with `episode_start` does the
    /// same.
    pub fn reset(&mut self, env: usize) -> Result<(), ModelError> {
        if env >= self.envs {
            return Err(OsmError::Env { env, envs: self.envs }.into());
        }
        match &mut self.kind {
            StateKind::Stateless => {}
            StateKind::Memory { osm, .. } => osm.reset(env)?,
            StateKind::Recurrent { h, c } => tch::no_grad(|| {
                let _ = h.select(1, env as i64).zero_();
                let _ = c.select(1, env as i64).zero_();
            }),
        }
        Ok(())
    }

    /// Drops the slot-embedding cache, so the next step re-embeds every slot. Needed only if the
    /// weights were changed behind the model's back; [`Model::load_weights`] and
    /// [`Model::weights_changed`] bump the version the cache is checked against.
    pub fn invalidate(&mut self) {
        if let StateKind::Memory { cache, .. } = &mut self.kind {
            *cache = None;
        }
    }
}

/// A batch of R rollouts for the learner, each a sequence of S = `context` + n + 1 steps:
/// `context` steps that only fill the memory, the n rollout steps, and the bootstrap step whose
/// value closes the n-step return.
///
/// Steps before an `episode_start` in the same sequence are never seen by steps after it, so a
/// rollout whose episode began less than `context` steps before it pads the front with any values
/// (zeros) and flags its episode's first step.
#[derive(Debug)]
pub struct RolloutBatch {
    /// Scene features `[R, S, F]`.
    pub features: Tensor,
    /// Grids `[R, S, 16, 16]`.
    pub grids: Tensor,
    /// Target word vectors `[R, S, 300]`.
    pub targets: Tensor,
    /// Episode-start flags, `R * S` row-major.
    pub episode_start: Vec<bool>,
    /// Leading context steps per sequence; must equal [`Model::context_len`].
    pub context: usize,
    /// baseline-lstm only: `(h, c)`, each `[layers, R, hidden]`, before the first step.
    pub lstm_state: Option<(Tensor, Tensor)>,
    /// Real steps of each row when rows are padded at the end to one length (`None`: every row is
    /// real). Output positions after a row's real steps and their successor frame are padding: the
    /// windowed networks (OMT, its ablations, the baseline, SP) skip them and return zeros there;
    /// baseline-lstm, which steps through every position anyway, computes them.
    pub lengths: Option<Vec<usize>>,
    /// The dropout key of every output position (`R * (S - C)`, row-major: the n steps, then the
    /// bootstrap step), as the actor acted with them ([`Observations::dropout_keys`]); with `train`
    /// the masks are then the actor's. `None`: fresh masks.
    pub dropout_keys: Option<Vec<u32>>,
}

/// What [`Model::learn_forward`] returns.
#[derive(Debug)]
pub struct LearnOutput {
    /// Policy logits of the n rollout steps `[R, n, 9]`.
    pub logits: Tensor,
    /// Values of the n rollout steps and the bootstrap step `[R, n + 1]` (the last column is the
    /// bootstrap value; detach it for an n-step return).
    pub values: Tensor,
}

impl Model {
    /// A freshly initialised network of `config` for scene features of `feature_dim` values.
    /// `sp` needs a graph: use [`Model::with_graph`].
    pub fn new(config: &ModelConfig, feature_dim: i64, device: Device) -> Result<Model, ModelError> {
        if config.kind == ModelKind::Sp {
            return Err(ModelError::Config(
                "sp needs an object-relation graph: build one with model::sp::SceneGraph::from_relations and call Model::with_graph".into(),
            ));
        }
        Model::build(config, feature_dim, device, None)
    }

    /// Like [`Model::new`], with the object-relation graph of `sp` (ignored by other kinds).
    pub fn with_graph(
        config: &ModelConfig,
        feature_dim: i64,
        device: Device,
        graph: &SceneGraph,
    ) -> Result<Model, ModelError> {
        Model::build(config, feature_dim, device, Some(graph))
    }

    fn build(
        config: &ModelConfig,
        feature_dim: i64,
        device: Device,
        graph: Option<&SceneGraph>,
    ) -> Result<Model, ModelError> {
        config.validate()?;
        if feature_dim <= 0 {
            return Err(ModelError::Config(format!(
                "feature_dim = {feature_dim}; pass the dataset's scene-feature size (1280 or 2048)"
            )));
        }
        let vs = VarStore::new(device);
        let net = Model::net(&vs, config, feature_dim, graph)?;
        init::apply(&vs, config.init, config.policy_init_scale, config.value_init_scale);
        let feature_norm = config.feature_norm.then(|| {
            let norm = vs.root().sub("feature_norm");
            (norm.zeros_no_train("mean", &[feature_dim]), norm.ones_no_train("std", &[feature_dim]))
        });
        Ok(Model {
            vs,
            net,
            config: config.clone(),
            feature_dim,
            version: 0,
            trim: true,
            widths: std::sync::Mutex::new(Vec::new()),
            feature_norm,
            precision: Precision::F32,
            shadow: std::sync::Mutex::new(None),
        })
    }

    /// The network of `config` with its variables in `vs`.
    fn net(
        vs: &VarStore,
        config: &ModelConfig,
        feature_dim: i64,
        graph: Option<&SceneGraph>,
    ) -> Result<Net, ModelError> {
        let root = vs.root();
        Ok(match (config.kind, OmtLayout::of(config.kind)) {
            (_, Some(layout)) => Net::Omt(Omt::new(&root, config, layout, feature_dim)),
            (ModelKind::Random, _) => Net::Random,
            (ModelKind::Baseline, _) => Net::Baseline(Baseline::new(&root, config, feature_dim)),
            (ModelKind::BaselineLstm, _) => Net::Lstm(BaselineLstm::new(&root, config, feature_dim)),
            (ModelKind::Sp, _) => {
                let graph = graph
                    .ok_or_else(|| ModelError::Config("sp needs a graph; call Model::with_graph".into()))?;
                Net::Sp(ScenePrior::new(&root, config, feature_dim, graph))
            }
            (kind, None) => return Err(ModelError::Config(format!("no network for kind {kind}"))),
        })
    }

    /// The number format [`Model::act`] and [`Model::learn_forward`] compute in (f32 unless set).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Sets the number format of [`Model::act`] and [`Model::learn_forward`]
    /// (`actor.precision`, `learner.precision`). The variables stay f32 either way: in bf16 the
    /// learner's forward casts them in the autograd graph, so their gradients, the optimizer and its
    /// state stay f32, and the actor acts on bf16 copies made once per weights version (the head
    /// stays f32 in both). Logits, values and attention weights are f32 in both formats; see
    /// `docs/models.md` for how far bf16 ones are from f32 ones.
    pub fn set_precision(&mut self, precision: Precision) {
        self.precision = precision;
        if precision == Precision::F32 {
            if let Ok(mut shadow) = self.shadow.lock() {
                *shadow = None;
            }
        }
    }

    /// The controller head's hidden ReLU activations of the last forward pass, `[N, hidden]` (None for
    /// `random`, or before any forward): what the learner's dead-unit metric reads.
    pub fn head_hidden(&self) -> Option<Tensor> {
        match &self.net {
            Net::Random => None,
            Net::Sp(m) => m.head.last_hidden(),
            Net::Baseline(m) => m.head.last_hidden(),
            Net::Lstm(m) => m.head.last_hidden(),
            Net::Omt(m) => m.head.last_hidden(),
        }
    }

    /// The config the model was built from.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// Scene-feature size F.
    pub fn feature_dim(&self) -> i64 {
        self.feature_dim
    }

    /// The variables (for the optimizer: `nn::RMSprop::default().build(model.var_store(), lr)`).
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// Mutable variables (e.g. to freeze them).
    pub fn var_store_mut(&mut self) -> &mut VarStore {
        &mut self.vs
    }

    /// Version of the current weights; actor caches are valid for one version.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Marks the weights as changed (call after an optimizer step when the same model also acts),
    /// so caches re-embed their slots.
    pub fn weights_changed(&mut self) {
        self.version += 1;
    }

    /// Steps of context a rollout needs before its first step ([`RolloutBatch::context`]): T - 1
    /// for omt variants, 3 for baseline, 0 otherwise.
    pub fn context_len(&self) -> usize {
        self.config.context_len()
    }

    /// Memory slots of a window (T for omt variants, 4 for baseline, 0 otherwise).
    fn window_len(&self) -> usize {
        self.context_len() + usize::from(matches!(self.net, Net::Omt(_) | Net::Baseline(_)))
    }

    /// Turns window trimming on (the default) or off. On, the windowed networks compute only the
    /// filled slots of a memory window: [`Model::act`] reads the newest slots up to the fullest
    /// environment's filled length, and [`Model::learn_forward`] embeds only the steps some window
    /// reads and computes windows grouped by filled length, each group at its longest filled
    /// length (the baseline's stack at the batch's longest). The slots left out are empty, which
    /// the attention weighs exactly 0 and the baseline's and the MLP core's layers multiply by
    /// zeros, so the outputs are those of the full windows up to float rounding; omt-no-transformer
    /// keeps full windows (its MLP reads all T slots) and gains only the embeddings. Off computes
    /// every window at its full width and embeds every step: the cost before trimming, for
    /// benchmarks and the equality tests.
    pub fn set_window_trimming(&mut self, on: bool) {
        self.trim = on;
    }

    /// Whether windows are trimmed to their filled slots ([`Model::set_window_trimming`]).
    pub fn window_trimming(&self) -> bool {
        self.trim
    }

    /// Slots per window of the last windowed forward pass ([`Model::act`] or
    /// [`Model::learn_forward`] of omt variants and baseline), one entry per group of windows
    /// computed together (empty before the first, and for the other networks): what trimming
    /// made of the full width T (or 4).
    pub fn last_window_widths(&self) -> Vec<usize> {
        self.widths.lock().map(|w| w.clone()).unwrap_or_default()
    }

    /// What the networks' forward passes read of this model ([`inputs::Pass`]).
    fn pass(&self) -> Pass<'_> {
        Pass {
            version: self.version,
            trim: self.trim,
            device: self.vs.device(),
            feature_dim: self.feature_dim,
            window_len: self.window_len(),
            widths: &self.widths,
        }
    }

    /// Fresh acting state for `envs` environments (all memories empty).
    pub fn new_actor_state(&self, envs: usize) -> Result<ActorState, ModelError> {
        if envs == 0 {
            return Err(OsmError::Empty { what: "envs" }.into());
        }
        let device = self.vs.device();
        let kind = match &self.net {
            Net::Random | Net::Sp(_) => StateKind::Stateless,
            Net::Omt(_) | Net::Baseline(_) => StateKind::Memory {
                osm: ObjectSceneMemory::new(envs, self.window_len(), self.feature_dim, device)?,
                cache: None,
            },
            Net::Lstm(l) => {
                let shape = l.state_shape(envs as i64);
                StateKind::Recurrent {
                    h: Tensor::zeros(shape, (Kind::Float, device)),
                    c: Tensor::zeros(shape, (Kind::Float, device)),
                }
            }
        };
        Ok(ActorState { envs, kind })
    }

    /// One step for K environments without gradient: stores `obs` in their memories (clearing those
    /// whose episode starts), and returns logits `[K, 9]` and values `[K]`. In bf16
    /// ([`Model::set_precision`]) it runs on bf16 copies of the weights, made again after each
    /// change of the weights version.
    pub fn act(
        &self,
        state: &mut ActorState,
        obs: &Observations,
        options: ActOptions,
    ) -> Result<ActOutput, ModelError> {
        let k = state.envs as i64;
        check("features", obs.features, &[k, self.feature_dim])?;
        check("grids", obs.grids, &[k, GRID_SIDE, GRID_SIDE])?;
        check("targets", obs.targets, &[k, WORD_DIM])?;
        if obs.episode_start.len() != state.envs {
            return Err(OsmError::Flags { envs: state.envs, found: obs.episode_start.len() }.into());
        }
        let normed = self.normalised(obs.features);
        let obs = &Observations { features: &normed, ..*obs };
        match self.precision {
            Precision::F32 => self.act_on(&self.net, Kind::Float, state, obs, options),
            Precision::Bf16 => {
                // A panic while the copies were refreshed leaves their version stale, so they are
                // refreshed again: the lock's poison carries no risk.
                let mut slot = self.shadow.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                let shadow = self.refreshed_shadow(&mut slot)?;
                self.act_on(&shadow.net, Kind::BFloat16, state, obs, options)
            }
        }
    }

    /// The bf16 copies of the current weights in `slot`, made or refreshed when stale.
    fn refreshed_shadow<'a>(&self, slot: &'a mut Option<Shadow>) -> Result<&'a Shadow, ModelError> {
        let shadow = match slot.take() {
            Some(s) => s,
            None => {
                let vs = VarStore::new(self.vs.device());
                // sp's graph is two of its variables: the copy below overwrites these zeros.
                let graph = SceneGraph {
                    adjacency: vec![0.0; crate::objects::NUM_OBJECTS * crate::objects::NUM_OBJECTS],
                    node_vectors: vec![0.0; crate::objects::NUM_OBJECTS * WORD_DIM as usize],
                };
                let net = tch::no_grad(|| Model::net(&vs, &self.config, self.feature_dim, Some(&graph)))?;
                for (name, mut v) in vs.variables() {
                    // The head computes in f32 (parts::Head); its three layers are its variables.
                    if !matches!(name.split('.').next(), Some("head" | "policy" | "value")) {
                        let bf16 = v.to_kind(Kind::BFloat16);
                        tch::no_grad(|| v.set_data(&bf16));
                    }
                }
                Shadow { version: self.version.wrapping_sub(1), vs, net }
            }
        };
        let shadow = if shadow.version == self.version {
            shadow
        } else {
            let master = self.vs.variables();
            tch::no_grad(|| {
                for (name, mut v) in shadow.vs.variables() {
                    let source = master.get(&name).ok_or(ModelError::MissingTensor { name })?;
                    v.f_copy_(source)?;
                }
                Ok::<(), ModelError>(())
            })?;
            Shadow { version: self.version, ..shadow }
        };
        Ok(slot.insert(shadow))
    }

    /// [`Model::act`] of `net` (this model's or its bf16 copy), computing in `kind`.
    fn act_on(
        &self,
        net: &Net,
        kind: Kind,
        state: &mut ActorState,
        obs: &Observations,
        options: ActOptions,
    ) -> Result<ActOutput, ModelError> {
        let k = state.envs as i64;
        let (features, grids, targets) = (to(obs.features, kind), to(obs.grids, kind), to(obs.targets, kind));
        let inputs = ActInputs { obs, envs: k, features: &features, grids: &grids, targets: &targets, kind };
        let pass = self.pass();
        tch::no_grad(|| {
            let (logits, values, attention) = match (net, &mut state.kind) {
                (Net::Random, _) => {
                    (self.uniform(k), Tensor::zeros([k], (Kind::Float, self.vs.device())), None)
                }
                (Net::Sp(sp), _) => {
                    let (l, v) = sp.forward(&features, &targets);
                    (l, v, None)
                }
                (Net::Baseline(b), StateKind::Memory { osm, .. }) => {
                    let (l, v) = b.act(&pass, osm, &inputs)?;
                    (l, v, None)
                }
                (Net::Lstm(l), StateKind::Recurrent { h, c }) => {
                    let (logits, v) = l.act(h, c, &inputs);
                    (logits, v, None)
                }
                (Net::Omt(m), StateKind::Memory { osm, cache }) => {
                    m.act(&pass, osm, cache, &inputs, options)?
                }
                _ => {
                    return Err(ModelError::Config(
                        "actor state was made by another model; use Model::new_actor_state".into(),
                    ))
                }
            };
            Ok(ActOutput { logits, values, attention })
        })
    }

    fn uniform(&self, b: i64) -> Tensor {
        Tensor::zeros([b, NUM_ACTIONS as i64], (Kind::Float, self.vs.device()))
    }

    /// Recomputes a batch of rollouts with gradients (`train` turns dropout on): each step that a
    /// memory window reads is embedded once and the windows, cut to their filled slots (see
    /// [`Model::set_window_trimming`]), are gathered from those embeddings.
    pub fn learn_forward(&self, batch: &RolloutBatch, train: bool) -> Result<LearnOutput, ModelError> {
        let (r, s) = self.check_rollout_batch(batch)?;
        let c = batch.context as i64;
        let outputs = s - c;
        let b = r * outputs;
        let device = self.vs.device();
        let positions = self.output_positions(batch, r, outputs)?;
        // The inputs in the kind of the computation (aliases in f32), the features normalised first.
        let kind = self.precision.kind();
        let (features, grids) = (to(&self.normalised(&batch.features), kind), to(&batch.grids, kind));
        let inputs = LearnInputs {
            batch,
            r,
            s,
            c,
            outputs,
            kind,
            device,
            flat_f: features.reshape([r * s, self.feature_dim]),
            flat_g: grids.reshape([r * s, GRID_SIDE, GRID_SIDE]),
            features,
            grids,
            sel: positions.as_ref().map(|p| ints(p, device)),
            positions,
        };
        let nb = inputs.sel.as_ref().map_or(b, |x| x.size()[0]);
        let (logits, values) = match &self.net {
            Net::Random => {
                let values = Tensor::zeros([nb], (Kind::Float, device));
                (self.uniform(nb), values)
            }
            Net::Sp(sp) => sp.forward(&inputs.out_f(self.feature_dim), &inputs.out_t()),
            Net::Baseline(base) => base.learn(&self.pass(), &inputs),
            Net::Omt(m) => m.learn(&self.pass(), &inputs, train)?,
            Net::Lstm(l) => l.learn(&inputs)?,
        };
        // Skipped positions get zeros (masked out of any loss by the caller's step mask).
        let (logits, values) = match &inputs.sel {
            Some(sel) => (
                Tensor::zeros([b, NUM_ACTIONS as i64], (logits.kind(), device)).index_copy(0, sel, &logits),
                Tensor::zeros([b], (values.kind(), device)).index_copy(0, sel, &values),
            ),
            None => (logits, values),
        };
        let logits = logits.view([r, outputs, NUM_ACTIONS as i64]).narrow(1, 0, outputs - 1);
        Ok(LearnOutput { logits, values: values.view([r, outputs]) })
    }

    /// Checks the shapes, context and flags of `batch` against this model; returns (R, S).
    fn check_rollout_batch(&self, batch: &RolloutBatch) -> Result<(i64, i64), ModelError> {
        let size = batch.features.size();
        if size.len() != 3 || size[2] != self.feature_dim {
            return Err(ModelError::Input {
                input: "rollout features".into(),
                reason: format!("has shape {size:?}, expected [R, S, {}]", self.feature_dim),
            });
        }
        let (r, s) = (size[0], size[1]);
        check("rollout features", &batch.features, &[r, s, self.feature_dim])?;
        check("rollout grids", &batch.grids, &[r, s, GRID_SIDE, GRID_SIDE])?;
        check("rollout targets", &batch.targets, &[r, s, WORD_DIM])?;
        if batch.context != self.context_len() {
            return Err(ModelError::Input {
                input: "rollout context".into(),
                reason: format!(
                    "is {}, this {} needs {} context steps (Model::context_len)",
                    batch.context,
                    self.config.kind,
                    self.context_len()
                ),
            });
        }
        let c = batch.context as i64;
        let outputs = s - c;
        if outputs < 2 {
            return Err(ModelError::Input {
                input: "rollout steps".into(),
                reason: format!("S = {s} leaves {outputs} steps after {c} context steps; a rollout needs at least one step and the bootstrap step"),
            });
        }
        if batch.episode_start.len() != (r * s) as usize {
            return Err(ModelError::Input {
                input: "rollout episode_start".into(),
                reason: format!("has {} flags, expected R * S = {}", batch.episode_start.len(), r * s),
            });
        }
        Ok((r, s))
    }

    /// The output positions to compute: `None` for all, or each row's real steps and their successor
    /// frame when `batch.lengths` leaves some out.
    fn output_positions(
        &self,
        batch: &RolloutBatch,
        r: i64,
        outputs: i64,
    ) -> Result<Option<Vec<i64>>, ModelError> {
        let Some(lengths) = &batch.lengths else { return Ok(None) };
        if lengths.len() != r as usize || lengths.iter().any(|&l| l == 0 || l as i64 >= outputs) {
            return Err(ModelError::Input {
                input: "rollout lengths".into(),
                reason: format!("are {lengths:?}; expected {r} values in 1..={} (one per row)", outputs - 1),
            });
        }
        let idx: Vec<i64> = lengths
            .iter()
            .enumerate()
            .flat_map(|(i, &l)| (0..=l as i64).map(move |j| i as i64 * outputs + j))
            .collect();
        // baseline-lstm steps through every position anyway: it computes them all.
        Ok(((idx.len() as i64) < r * outputs && !matches!(&self.net, Net::Lstm(_))).then_some(idx))
    }

    /// All variables as safetensors bytes (PyTorch `state_dict` names), with the config, the
    /// feature size and the version in the metadata.
    pub fn export_weights(&self) -> Result<Vec<u8>, ModelError> {
        self.export_weights_with(HashMap::new())
    }

    /// [`Model::export_weights`] with `extra` metadata entries beside the standard ones (an `extra`
    /// key replaces a standard key of the same name), for `omt-learner export`'s provenance.
    pub fn export_weights_with(&self, extra: HashMap<String, String>) -> Result<Vec<u8>, ModelError> {
        let mut meta = HashMap::new();
        meta.insert("omt.kind".to_string(), self.config.kind.name().to_string());
        meta.insert("omt.feature_dim".to_string(), self.feature_dim.to_string());
        meta.insert("omt.version".to_string(), self.version.to_string());
        let config =
            serde_json::to_string(&self.config).map_err(|e| ModelError::Export { reason: e.to_string() })?;
        meta.insert("omt.config".to_string(), config);
        meta.extend(extra);
        weights::export_safetensors(&self.vs, meta)
    }

    /// Loads weights written by [`Model::export_weights`] (or a PyTorch `state_dict` saved with
    /// `safetensors.torch.save_file`), validating every name and shape first, and bumps the
    /// version so actor caches re-embed.
    pub fn load_weights(&mut self, bytes: &[u8]) -> Result<(), ModelError> {
        weights::import_safetensors(&self.vs, bytes)?;
        self.version += 1;
        Ok(())
    }

    /// Installs the scene-feature statistics of `config.feature_norm` (per dimension, `[F]` each);
    /// standard deviations below [`FEATURE_STD_FLOOR`] are raised to it, so constant dimensions map
    /// to 0 rather than blow up. Bumps the version like a weights load.
    pub fn set_feature_norm(&mut self, mean: &[f32], std: &[f32]) -> Result<(), ModelError> {
        let Some((m, sd)) = &self.feature_norm else {
            return Err(ModelError::Config(
                "set_feature_norm on a model without model.feature_norm = true".into(),
            ));
        };
        let f = self.feature_dim as usize;
        if mean.len() != f || std.len() != f {
            return Err(ModelError::Input {
                input: "feature statistics".into(),
                reason: format!("have {} means and {} deviations, expected {f} each", mean.len(), std.len()),
            });
        }
        if mean.iter().chain(std).any(|v| !v.is_finite()) {
            return Err(ModelError::Input {
                input: "feature statistics".into(),
                reason: "contain a non-finite value; check the dataset's features".into(),
            });
        }
        let floored: Vec<f32> = std.iter().map(|&v| v.max(FEATURE_STD_FLOOR)).collect();
        tch::no_grad(|| {
            m.shallow_clone().copy_(&Tensor::from_slice(mean).to_device(m.device()));
            sd.shallow_clone().copy_(&Tensor::from_slice(&floored).to_device(sd.device()));
        });
        self.version += 1;
        Ok(())
    }

    /// The scene features as the network sees them: normalised with `feature_norm`'s statistics,
    /// or unchanged.
    fn normalised(&self, features: &Tensor) -> Tensor {
        match &self.feature_norm {
            Some((mean, std)) => (features - mean) / std,
            None => features.shallow_clone(),
        }
    }

    /// Whether the network has a Transformer core (and so attention weights to show).
    pub fn has_attention(&self) -> bool {
        matches!(&self.net, Net::Omt(m) if m.layout().core == CoreKind::Transformer)
    }
}

/// Least standard deviation of a scene-feature dimension under `model.feature_norm`.
pub const FEATURE_STD_FLOOR: f32 = 1e-2;

/// Per-dimension mean and (population) standard deviation of scene features given as rows of
/// `dim` values, accumulated in f64: the statistics [`Model::set_feature_norm`] takes.
pub fn feature_statistics<'a>(rows: impl IntoIterator<Item = &'a [f32]>, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let (mut n, mut sum, mut sq) = (0f64, vec![0f64; dim], vec![0f64; dim]);
    for row in rows {
        for ((s, q), &x) in sum.iter_mut().zip(&mut sq).zip(row) {
            *s += x as f64;
            *q += x as f64 * x as f64;
        }
        n += 1.0;
    }
    let n = n.max(1.0);
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let std = sq.iter().zip(&mean).map(|(q, m)| ((q / n - m * m).max(0.0)).sqrt() as f32).collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

#[cfg(test)]
mod tests;
