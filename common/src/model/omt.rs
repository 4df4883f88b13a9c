//! The Object Memory Transformer (paper Sec. III-B) and its five ablations of Table II, as one
//! network whose parts are switched by an [`OmtLayout`].
//!
//! A step is embedded once ("content" embedding, independent of the slot it sits in), so the actor
//! can cache it and the learner can gather windows from it; the slot-dependent part (temporal
//! encoding) is applied to a whole window by [`Omt::forward_window`]. With the Transformer core a
//! window may hold only its newest `w < T` slots when the older ones are empty (an episode younger
//! than T): empty slots get exactly zero attention, so leaving them out changes nothing but the
//! cost.
//!
//! Its forward passes for [`Model::act`](super::Model::act) (through a cache of slot embeddings, one
//! new step embedded per call) and [`Model::learn_forward`](super::Model::learn_forward) (every step a
//! window reads embedded once, the windows gathered from them) sit here beside its layers.

use tch::nn;
use tch::{Device, Kind, Tensor};

use super::inputs::{bools, ints, ActInputs, LearnInputs, Pass};
use super::parts::{
    concat, exponential_time, sinusoidal_encoding, Head, OmtGridEncoder, SceneEncoder, OMT_GRID_OUT,
};
use super::precision::{like, linear, linear_with, to};
use super::transformer::{Masks, Transformer, TransformerDims};
use super::window::Widths;
use super::{ActOptions, ModelConfig, ModelError, ModelKind};
use crate::dims::shape::WORD_DIM;
use crate::osm::ObjectSceneMemory;

/// Width of f_v's output.
const SCENE_OUT: i64 = 512;

/// How slots learn when they were seen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Temporal {
    /// Sinusoidal encoding of the slot index added to the slot embedding (OMT).
    Sinusoidal,
    /// `exp(-slot/100)` concatenated to f_m's input (SMT; "w/o Temporal Encoding").
    Exponential,
}

/// What reads the memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CoreKind {
    /// 1 + 1 layer `torch.nn.Transformer`, target word vector as the decoder query.
    Transformer,
    /// Two FC layers + ReLU over the flattened (empty slots zeroed) memory and the target word
    /// vector ("w/o Transformer").
    Mlp,
}

/// Which parts an OMT variant has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct OmtLayout {
    /// Scene features are stored in (and embedded into) the memory.
    pub scene_in_memory: bool,
    /// Grids are stored in the memory.
    pub grid_in_memory: bool,
    /// The current scene joins at the controller head instead.
    pub scene_at_head: bool,
    /// The current grid joins at the controller head instead.
    pub grid_at_head: bool,
    /// Temporal encoding.
    pub temporal: Temporal,
    /// Memory core.
    pub core: CoreKind,
}

impl OmtLayout {
    /// The layout of an OMT kind, `None` for the other networks.
    pub fn of(kind: ModelKind) -> Option<OmtLayout> {
        let full = OmtLayout {
            scene_in_memory: true,
            grid_in_memory: true,
            scene_at_head: false,
            grid_at_head: false,
            temporal: Temporal::Sinusoidal,
            core: CoreKind::Transformer,
        };
        Some(match kind {
            ModelKind::Omt => full,
            ModelKind::OmtNoObjectMemory => OmtLayout { grid_in_memory: false, grid_at_head: true, ..full },
            ModelKind::OmtNoSceneMemory => OmtLayout { scene_in_memory: false, scene_at_head: true, ..full },
            ModelKind::OmtNoScene => OmtLayout { scene_in_memory: false, ..full },
            ModelKind::OmtNoTemporalEncoding => OmtLayout { temporal: Temporal::Exponential, ..full },
            ModelKind::OmtNoTransformer => OmtLayout { core: CoreKind::Mlp, ..full },
            _ => return None,
        })
    }
}

#[derive(Debug)]
enum Core {
    Transformer(Box<Transformer>),
    Mlp { fc1: nn::Linear, fc2: nn::Linear },
}

/// OMT or one of its ablations.
#[derive(Debug)]
pub struct Omt {
    layout: OmtLayout,
    memory: i64,
    f_v: Option<SceneEncoder>,
    f_o: Option<OmtGridEncoder>,
    f_m: nn::Linear,
    /// f_m input columns fed by the step itself (without the time feature).
    content_dim: i64,
    /// Sinusoidal encoding `[T, 300]` or exponential time `[T]`, per layout.
    time: Tensor,
    core: Core,
    pub(crate) head: Head,
    /// The cached embedding also holds the first encoder layer's projection of f_m's output (see
    /// [`Omt::embed`]).
    packed: bool,
}

impl Omt {
    /// Creates the variables under `p` (names as the PyTorch reference's `state_dict`).
    pub fn new(p: &nn::Path, config: &ModelConfig, layout: OmtLayout, feature_dim: i64) -> Self {
        let t = config.memory as i64;
        let needs_scene = layout.scene_in_memory || layout.scene_at_head;
        let needs_grid = layout.grid_in_memory || layout.grid_at_head;
        let f_v = needs_scene.then(|| SceneEncoder::new(p / "f_v", feature_dim, SCENE_OUT));
        let f_o = needs_grid.then(|| OmtGridEncoder::new(p / "f_o"));
        let content_dim =
            i64::from(layout.scene_in_memory) * SCENE_OUT + i64::from(layout.grid_in_memory) * OMT_GRID_OUT;
        let time_columns = i64::from(layout.temporal == Temporal::Exponential);
        let f_m = nn::linear(p / "f_m", content_dim + time_columns, WORD_DIM, Default::default());
        let device = p.device();
        let time = match layout.temporal {
            Temporal::Sinusoidal => {
                Tensor::from_slice(&sinusoidal_encoding(config.memory, WORD_DIM as usize)).view([t, WORD_DIM])
            }
            Temporal::Exponential => {
                Tensor::from_slice(&(0..config.memory).map(exponential_time).collect::<Vec<_>>())
            }
        }
        .to_device(device);
        let core = match layout.core {
            CoreKind::Transformer => {
                let dims = TransformerDims {
                    d_model: WORD_DIM,
                    heads: config.heads as i64,
                    feedforward: config.feedforward as i64,
                    encoder_layers: config.encoder_layers,
                    decoder_layers: config.decoder_layers,
                    dropout: config.dropout,
                };
                Core::Transformer(Box::new(Transformer::new(p / "transformer", &dims)))
            }
            CoreKind::Mlp => Core::Mlp {
                fc1: nn::linear(p / "core" / "fc1", t * WORD_DIM + WORD_DIM, WORD_DIM, Default::default()),
                fc2: nn::linear(p / "core" / "fc2", WORD_DIM, WORD_DIM, Default::default()),
            },
        };
        let head_in = WORD_DIM
            + i64::from(layout.grid_at_head) * OMT_GRID_OUT
            + i64::from(layout.scene_at_head) * SCENE_OUT;
        let head = Head::new(p, head_in, WORD_DIM);
        let packed = layout.core == CoreKind::Transformer && layout.temporal == Temporal::Sinusoidal;
        Omt { layout, memory: t, f_v, f_o, f_m, content_dim, time, core, head, packed }
    }

    /// The layout this network was built with.
    pub fn layout(&self) -> OmtLayout {
        self.layout
    }

    /// Memory length T.
    pub fn memory(&self) -> i64 {
        self.memory
    }

    /// Content embedding of steps `features [N, F]`, `grids [N, 16, 16]` -> `[N, embed_width]`:
    /// what the actor caches per slot and the learner gathers windows from; independent of the
    /// slot. With a Transformer and the sinusoidal encoding it is `[m, W_qkv m]`: since slot `s`
    /// enters the encoder as `m + pe_s`, its packed projection is `W_qkv m + (W_qkv pe_s + b)`, and
    /// the first half is a property of the step, computed once instead of once per window.
    pub fn embed(&self, features: &Tensor, grids: &Tensor) -> Tensor {
        let mut parts = Vec::with_capacity(2);
        if self.layout.scene_in_memory {
            parts.push(self.scene().forward(features));
        }
        if self.layout.grid_in_memory {
            parts.push(self.grid().forward(grids));
        }
        let x = concat(parts);
        match (self.layout.temporal, self.first_in_proj()) {
            (Temporal::Sinusoidal, Some((w, _))) if self.packed => {
                let m = linear(&self.f_m, &x).relu();
                let wm = m.matmul(&like(w, &m).tr());
                Tensor::cat(&[m, wm], 1)
            }
            (Temporal::Sinusoidal, _) => linear(&self.f_m, &x).relu(),
            // The time column is added per slot in `slot_inputs`; the ReLU waits for it.
            (Temporal::Exponential, _) => {
                linear_with(&x, &self.f_m.ws.narrow(1, 0, self.content_dim), self.f_m.bs.as_ref())
            }
        }
    }

    /// Width of [`Omt::embed`]'s rows.
    pub fn embed_width(&self) -> i64 {
        if self.packed {
            4 * WORD_DIM
        } else {
            WORD_DIM
        }
    }

    fn first_in_proj(&self) -> Option<(&Tensor, &Tensor)> {
        match &self.core {
            Core::Transformer(tr) => tr.first_in_proj(),
            Core::Mlp { .. } => None,
        }
    }

    /// `W_qkv pe_s + b` for every slot `[T, 900]` in `kind` (computed in f32), the slot part of
    /// the first encoder layer's projection (None when the embedding is not packed). Valid for the
    /// current weights only.
    pub fn time_qkv(&self, kind: Kind) -> Option<Tensor> {
        self.time_qkv_of(self.memory, kind)
    }

    /// [`Omt::time_qkv`] of the newest `slots` slots only, `[slots, 900]`.
    fn time_qkv_of(&self, slots: i64, kind: Kind) -> Option<Tensor> {
        let (w, b) = self.first_in_proj()?;
        let f32 = |t: &Tensor| to(t, Kind::Float);
        self.packed.then(|| to(&self.time.narrow(0, 0, slots).linear(&f32(w), Some(&f32(b))), kind))
    }

    fn scene(&self) -> &SceneEncoder {
        // A layout that reads scenes always builds f_v (see `new`).
        self.f_v.as_ref().unwrap_or_else(|| unreachable!("layout reads scenes but has no f_v"))
    }

    fn grid(&self) -> &OmtGridEncoder {
        // A layout that reads grids always builds f_o (see `new`).
        self.f_o.as_ref().unwrap_or_else(|| unreachable!("layout reads grids but has no f_o"))
    }

    /// Whether the core reads windows narrower than T: the Transformer does (a window holds the
    /// newest `w` slots, and the empty ones it leaves out would get exactly zero attention); the MLP
    /// core reads the flattened T slots and takes full windows.
    pub fn reads_narrow_windows(&self) -> bool {
        self.layout.core == CoreKind::Transformer
    }

    /// Slot inputs of the core from content embeddings of the newest `w` slots in slot order `[B,
    /// w, 300]` (`w <= T`): slot `s` keeps its encoding of `s` steps ago.
    fn slot_inputs(&self, window: &Tensor) -> Tensor {
        let w = window.size()[1];
        match self.layout.temporal {
            Temporal::Sinusoidal => window + like(&self.time.narrow(0, 0, w), window).unsqueeze(0),
            Temporal::Exponential => {
                let w_time = like(&self.f_m.ws.narrow(1, self.content_dim, 1), window).view([1, 1, WORD_DIM]);
                (window + like(&self.time.narrow(0, 0, w), window).view([1, w, 1]) * w_time).relu()
            }
        }
    }

    /// Logits `[B, 9]`, value `[B]` and (Transformer core, if asked) the decoder's attention over
    /// slots `[B, T]`: [`Omt::read_memory`] then [`Omt::controller`].
    #[allow(clippy::too_many_arguments)]
    pub fn forward_window(
        &self,
        window: &Tensor,
        time_qkv: Option<&Tensor>,
        pad: &Tensor,
        features: &Tensor,
        grids: &Tensor,
        targets: &Tensor,
        masks: Masks,
        need_weights: bool,
    ) -> (Tensor, Tensor, Option<Tensor>) {
        let (out, weights) = self.read_memory(window, time_qkv, pad, targets, masks, need_weights);
        let (logits, value) = self.controller(out, features, grids);
        (logits, value, weights)
    }

    /// The memory core's output `[B, 300]` and (Transformer core, if asked) the decoder's attention
    /// over slots `[B, T]` (zero past the window), from content embeddings of the newest `w` slots
    /// in slot order `window [B, w, embed_width]` (`w <= T`; slot 0 = newest), their padding mask
    /// `pad [B, w]` (true = empty) and the target word vectors `[B, 300]`. A window narrower than T
    /// gives what the full window gives when the slots it leaves out are empty, at the cost of `w`
    /// slots. `time_qkv` is [`Omt::time_qkv`] for the current weights (computed here when `None`).
    pub fn read_memory(
        &self,
        window: &Tensor,
        time_qkv: Option<&Tensor>,
        pad: &Tensor,
        targets: &Tensor,
        masks: Masks,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let w = window.size()[1];
        let (x, qkv) = if self.packed {
            let x = self.slot_inputs(&window.narrow(2, 0, WORD_DIM));
            let time_qkv = match time_qkv {
                Some(t) => Some(t.narrow(0, 0, w)),
                None => self.time_qkv_of(w, window.kind()),
            };
            (x, time_qkv.map(|t| window.narrow(2, WORD_DIM, 3 * WORD_DIM) + t.unsqueeze(0)))
        } else {
            (self.slot_inputs(window), None)
        };
        let b = x.size()[0];
        match &self.core {
            Core::Transformer(tr) => {
                let (out, weights) =
                    tr.forward(&x, qkv.as_ref(), pad, &targets.unsqueeze(1), masks, need_weights);
                // The slots past the window are empty: their attention weight is 0.
                let weights = weights.map(|a| a.squeeze_dim(1).constant_pad_nd([0, self.memory - w]));
                (out.squeeze_dim(1), weights)
            }
            Core::Mlp { fc1, fc2 } => {
                let keep = pad.logical_not().unsqueeze(-1).to_kind(x.kind());
                let x = x * keep;
                // Zero rows for the slots past a narrow window: what an empty slot gives here.
                let x = if w < self.memory { x.constant_pad_nd([0, 0, 0, self.memory - w]) } else { x };
                let flat = x.view([b, self.memory * WORD_DIM]);
                let targets = like(targets, &flat);
                let h = linear(fc1, &Tensor::cat(&[flat, targets], 1)).relu();
                (linear(fc2, &h).relu(), None)
            }
        }
    }

    /// Logits `[B, 9]` and value `[B]` from the memory core's output `out [B, 300]` and, for the
    /// parts that join at the head, the current step's raw `features [B, F]` and `grids [B, 16,
    /// 16]`.
    pub fn controller(&self, out: Tensor, features: &Tensor, grids: &Tensor) -> (Tensor, Tensor) {
        let mut parts = vec![out];
        if self.layout.grid_at_head {
            parts.push(self.grid().forward(grids));
        }
        if self.layout.scene_at_head {
            parts.push(self.scene().forward(features));
        }
        self.head.forward(&concat(parts))
    }
}

/// The forward passes of [`Model`](super::Model) for omt: acting on one step and learning on a batch.
impl Omt {
    /// [`Model::act`](super::Model::act) of omt: embeds the new step into the slot cache (all slots anew when
    /// the weights or the kind changed) and reads the memory window.
    pub(super) fn act(
        &self,
        pass: &Pass,
        osm: &mut ObjectSceneMemory,
        cache: &mut Option<SlotCache>,
        inputs: &ActInputs,
        options: ActOptions,
    ) -> Result<(Tensor, Tensor, Option<Tensor>), ModelError> {
        let (kind, k) = (inputs.kind, inputs.envs);
        let row = osm.push(inputs.obs.features, inputs.obs.grids, inputs.obs.episode_start)?;
        let t = osm.capacity() as i64;
        let slots = match cache.take() {
            Some(c) if c.version == pass.version && c.embeddings.kind() == kind => {
                c.embeddings
                    .narrow(1, row as i64, 1)
                    .copy_(&self.embed(inputs.features, inputs.grids).unsqueeze(1));
                c
            }
            // Row by row, with the batch shape of the cached path, so both give
            // bit-identical embeddings. Trimming embeds only the rows of filled
            // slots: a row past every environment's filled slots is overwritten (and
            // embedded) before any environment reads it again, so zeros stand in.
            _ => {
                let filled = if pass.trim { osm.max_len() } else { osm.capacity() };
                let read: Vec<i64> = (0..filled).map(|s| osm.physical(s) as i64).collect();
                let rows: Vec<Tensor> = (0..t)
                    .map(|row| {
                        if read.contains(&row) {
                            self.embed(
                                &to(&osm.features_physical().select(1, row), kind),
                                &to(&osm.grids_physical().select(1, row), kind),
                            )
                        } else {
                            Tensor::zeros([k, self.embed_width()], (kind, pass.device))
                        }
                    })
                    .collect();
                SlotCache {
                    version: pass.version,
                    embeddings: Tensor::stack(&rows, 1),
                    time_qkv: self.time_qkv(kind),
                }
            }
        };
        // The newest slots up to the fullest environment's filled length (all T for
        // the MLP core, or untrimmed).
        let w = if pass.trim && self.reads_narrow_windows() { osm.max_len() as i64 } else { t };
        pass.record_widths(vec![w as usize]);
        let window = slots.embeddings.index_select(1, &osm.slot_order().narrow(0, 0, w));
        let pad = osm.padding_mask().narrow(1, 0, w);
        let keys = match inputs.obs.dropout_keys {
            Some(keys) if options.dropout => Some(key_tensor(keys, k as usize, pass.device)?),
            _ => None,
        };
        let masks = Masks::of(keys.as_ref(), options.dropout);
        let out = self.forward_window(
            &window,
            slots.time_qkv.as_ref(),
            &pad,
            inputs.features,
            inputs.grids,
            inputs.targets,
            masks,
            options.attention,
        );
        *cache = Some(slots);
        Ok(out)
    }

    /// [`Model::learn_forward`](super::Model::learn_forward) of omt: every step a window reads embedded once,
    /// the windows gathered from the embeddings.
    pub(super) fn learn(
        &self,
        pass: &Pass,
        inputs: &LearnInputs,
        train: bool,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let device = inputs.device;
        let keys = match &inputs.batch.dropout_keys {
            Some(keys) if train => {
                let b = (inputs.r * inputs.outputs) as usize;
                Some(inputs.pick(key_tensor(keys, b, device)?))
            }
            _ => None,
        };
        let widths = if pass.trim && self.reads_narrow_windows() { Widths::Buckets } else { Widths::Full };
        let plan = pass.window_plan(inputs, pass.window_len, widths);
        // Trimmed: only the steps some window reads are embedded.
        let compact = pass.trim && !plan.reads_every_step();
        let e = if compact {
            let rows = ints(&plan.rows, device);
            self.embed(&inputs.flat_f.index_select(0, &rows), &inputs.flat_g.index_select(0, &rows))
        } else {
            self.embed(&inputs.flat_f, &inputs.flat_g)
        };
        let targets = inputs.out_t();
        let outs: Vec<Tensor> = plan
            .groups
            .iter()
            .map(|g| {
                let (n, w) = (g.members.len() as i64, g.width as i64);
                let idx = ints(if compact { &g.compact } else { &g.flat }, device);
                let window = e.index_select(0, &idx).view([n, w, self.embed_width()]);
                let pad = bools(&g.pad, device).view([n, w]);
                let targets = plan.members_of(g, &targets, device);
                let group_keys = keys.as_ref().map(|k| plan.members_of(g, k, device));
                self.read_memory(&window, None, &pad, &targets, Masks::of(group_keys.as_ref(), train), false)
                    .0
            })
            .collect();
        Ok(self.controller(plan.in_order(outs, device), &inputs.out_f(pass.feature_dim), &inputs.out_g()))
    }
}

/// Slot embeddings `[K, T, width]` (physical order) and the slot part of the first projection, for
/// one weights version.
#[derive(Debug)]
pub(super) struct SlotCache {
    version: u64,
    embeddings: Tensor,
    time_qkv: Option<Tensor>,
}

/// Dropout keys as the int64 tensor `[n]` [`Masks::Keyed`] reads; an error unless there are
/// `n` of them.
fn key_tensor(keys: &[u32], n: usize, device: Device) -> Result<Tensor, ModelError> {
    if keys.len() != n {
        return Err(ModelError::Input {
            input: "dropout keys".into(),
            reason: format!(
                "are {} values, expected {n} (one per environment, or per output position)",
                keys.len()
            ),
        });
    }
    let keys: Vec<i64> = keys.iter().map(|&k| i64::from(k)).collect();
    Ok(Tensor::from_slice(&keys).to_device(device))
}
