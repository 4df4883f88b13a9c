//! The paper's two baselines of Table I (Druon et al. 2020, `word2vec_notarget`): "Baseline", four
//! stacked scene features and the grid with no memory, and "Baseline-LSTM", one frame and the grid
//! into three LSTM layers whose state is carried across steps and reset at episode end. The target
//! enters both only through the grid.
//!
//! Their forward passes for [`Model::act`](super::Model::act) and
//! [`Model::learn_forward`](super::Model::learn_forward) sit here beside their layers: the baseline
//! stacks the raw features of a memory window, baseline-lstm steps its state through the rollout.

use tch::nn;
use tch::{Kind, Tensor};

use super::inputs::{bools, check, ints, keep_mask, ActInputs, LearnInputs, Pass};
use super::parts::{BaselineGridEncoder, Head, SceneEncoder, BASELINE_GRID_OUT};
use super::precision::{like, linear, to};
use super::window::Widths;
use super::{ModelConfig, ModelError};
use crate::osm::ObjectSceneMemory;

/// Width of the scene encoder, the merge layer and the head.
const HIDDEN: i64 = 512;

/// Druon 2020: `Linear(stack x F -> 512) + ReLU` on the stacked features (newest first, missing
/// steps zeroed), grid encoder -> 16, merge `Linear(528 -> 512) + ReLU`, head 512.
#[derive(Debug)]
pub struct Baseline {
    history: i64,
    scene: SceneEncoder,
    grid: BaselineGridEncoder,
    merge: nn::Linear,
    pub(crate) head: Head,
}

impl Baseline {
    /// Variables `scene.*`, `grid.*`, `merge.*`, `head.*`, `policy.*`, `value.*` under `p`.
    pub fn new(p: &nn::Path, config: &ModelConfig, feature_dim: i64) -> Self {
        let history = config.baseline_history as i64;
        Baseline {
            history,
            scene: SceneEncoder::new(p / "scene", history * feature_dim, HIDDEN),
            grid: BaselineGridEncoder::new(p / "grid"),
            merge: nn::linear(p / "merge", HIDDEN + BASELINE_GRID_OUT, HIDDEN, Default::default()),
            head: Head::new(p, HIDDEN, HIDDEN),
        }
    }

    /// Steps stacked (4).
    pub fn history(&self) -> i64 {
        self.history
    }

    /// `stack [B, w, F]` (slot order, newest first, empty slots already zero; `w <= history`, the
    /// missing older slots count as empty) and the current `grids [B, 16, 16]` -> logits `[B, 9]`,
    /// value `[B]`. An empty slot multiplies its weights by zeros, so leaving it out is exact.
    pub fn forward(&self, stack: &Tensor, grids: &Tensor) -> (Tensor, Tensor) {
        let b = stack.size()[0];
        let v = self.scene.forward_leading(&stack.reshape([b, -1]));
        let o = self.grid.forward(grids);
        self.head.forward(&linear(&self.merge, &Tensor::cat(&[v, o], 1)).relu())
    }
}

/// Baseline-LSTM: scene `Linear(F -> 512) + ReLU`, grid encoder -> 16, merge `Linear(528 -> 512)
/// + ReLU`, `lstm` (3 layers of 512, PyTorch `nn.LSTM` names), head 512.
#[derive(Debug)]
pub struct BaselineLstm {
    scene: SceneEncoder,
    grid: BaselineGridEncoder,
    merge: nn::Linear,
    /// The LSTM's variables in libtorch's order (`weight_ih_l0`, `weight_hh_l0`, `bias_ih_l0`,
    /// `bias_hh_l0`, then the next layer), made by `nn::lstm`, which names them as PyTorch does.
    lstm: Vec<Tensor>,
    pub(crate) head: Head,
    layers: i64,
    hidden: i64,
}

impl BaselineLstm {
    /// Variables `scene.*`, `grid.*`, `merge.*`, `lstm.weight_ih_l0` ..., `head.*`, `policy.*`,
    /// `value.*` under `p`.
    pub fn new(p: &nn::Path, config: &ModelConfig, feature_dim: i64) -> Self {
        let (layers, hidden) = (config.lstm_layers as i64, config.lstm_hidden as i64);
        let rnn = nn::RNNConfig { num_layers: layers, batch_first: true, ..Default::default() };
        let path = p / "lstm";
        nn::lstm(&path, HIDDEN, hidden, rnn);
        let lstm = (0..layers)
            .flat_map(|l| ["weight_ih", "weight_hh", "bias_ih", "bias_hh"].map(|w| format!("{w}_l{l}")))
            .map(|name| {
                // nn::lstm has just made every one of these variables.
                path.get(&name).unwrap_or_else(|| unreachable!("nn::lstm makes lstm.{name}"))
            })
            .collect();
        BaselineLstm {
            scene: SceneEncoder::new(p / "scene", feature_dim, HIDDEN),
            grid: BaselineGridEncoder::new(p / "grid"),
            merge: nn::linear(p / "merge", HIDDEN + BASELINE_GRID_OUT, HIDDEN, Default::default()),
            lstm,
            head: Head::new(p, hidden, HIDDEN),
            layers,
            hidden,
        }
    }

    /// Shape of `h` and of `c` for `batch` sequences: `[layers, batch, hidden]`.
    pub fn state_shape(&self, batch: i64) -> [i64; 3] {
        [self.layers, batch, self.hidden]
    }

    /// The LSTM input of steps `features [N, F]`, `grids [N, 16, 16]` -> `[N, 512]`.
    pub fn embed(&self, features: &Tensor, grids: &Tensor) -> Tensor {
        let v = self.scene.forward(features);
        let o = self.grid.forward(grids);
        linear(&self.merge, &Tensor::cat(&[v, o], 1)).relu()
    }

    /// One step for a batch: `x [B, 512]` from [`Self::embed`], state `(h, c)` -> logits `[B, 9]`,
    /// value `[B]`, next state (the LSTM in the kind of `x`, its state cast to it).
    pub fn step(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> (Tensor, Tensor, (Tensor, Tensor)) {
        let weights: Vec<Tensor> = self.lstm.iter().map(|w| like(w, x)).collect();
        // As nn::LSTM's seq_init with its default config: biases, no dropout, one direction,
        // batch first.
        let (out, h, c) = x.unsqueeze(1).lstm(
            &[like(h, x), like(c, x)],
            &weights,
            true,
            self.layers,
            0.0,
            true,
            false,
            true,
        );
        let (logits, value) = self.head.forward(&out.squeeze_dim(1));
        (logits, value, (h, c))
    }
}

/// The forward passes of [`Model`](super::Model) for the baseline.
impl Baseline {
    /// [`Model::act`](super::Model::act) of the baseline: the new step pushed into the memory, the
    /// newest slots' raw features stacked (up to the fullest environment's filled length when
    /// trimming).
    pub(super) fn act(
        &self,
        pass: &Pass,
        osm: &mut ObjectSceneMemory,
        inputs: &ActInputs,
    ) -> Result<(Tensor, Tensor), ModelError> {
        let (obs, kind) = (inputs.obs, inputs.kind);
        osm.push(obs.features, obs.grids, obs.episode_start)?;
        let w = if pass.trim { osm.max_len() } else { osm.capacity() };
        pass.record_widths(vec![w]);
        let w = w as i64;
        let order = osm.slot_order().narrow(0, 0, w);
        let keep = osm.padding_mask().narrow(1, 0, w).logical_not().unsqueeze(-1).to_kind(kind);
        let stack = to(&osm.features_physical().index_select(1, &order), kind) * keep;
        Ok(self.forward(&stack, inputs.grids))
    }

    /// [`Model::learn_forward`](super::Model::learn_forward) of the baseline: each window's stacked raw
    /// features.
    pub(super) fn learn(&self, pass: &Pass, inputs: &LearnInputs) -> (Tensor, Tensor) {
        let (kind, device) = (inputs.kind, inputs.device);
        let plan =
            pass.window_plan(inputs, pass.window_len, if pass.trim { Widths::Longest } else { Widths::Full });
        let grids = inputs.out_g();
        let (mut logits, mut values) = (Vec::new(), Vec::new());
        for g in &plan.groups {
            let (n, w) = (g.members.len() as i64, g.width as i64);
            let keep = bools(&g.pad, device).view([n, w]).logical_not().unsqueeze(-1).to_kind(kind);
            let stack =
                inputs.flat_f.index_select(0, &ints(&g.flat, device)).view([n, w, pass.feature_dim]) * keep;
            let (l, v) = self.forward(&stack, &plan.members_of(g, &grids, device));
            logits.push(l);
            values.push(v);
        }
        (plan.in_order(logits, device), plan.in_order(values, device))
    }
}

/// The forward passes of [`Model`](super::Model) for baseline-lstm.
impl BaselineLstm {
    /// [`Model::act`](super::Model::act) of baseline-lstm: one step from the state `(h, c)`, cleared
    /// for the environments whose episode starts, which it replaces.
    pub(super) fn act(&self, h: &mut Tensor, c: &mut Tensor, inputs: &ActInputs) -> (Tensor, Tensor) {
        let keep = keep_mask(inputs.obs.episode_start, h.device()).view([1, inputs.envs, 1]);
        let x = self.embed(inputs.features, inputs.grids);
        let (logits, v, (h2, c2)) = self.step(&x, &(&*h * &keep), &(&*c * &keep));
        // The state is kept (and shipped in rollouts) in f32.
        *h = to(&h2, Kind::Float);
        *c = to(&c2, Kind::Float);
        (logits, v)
    }

    /// [`Model::learn_forward`](super::Model::learn_forward) of baseline-lstm: every step of every row in
    /// turn from the shipped state, cleared at episode starts.
    pub(super) fn learn(&self, inputs: &LearnInputs) -> Result<(Tensor, Tensor), ModelError> {
        let (batch, r, s, device) = (inputs.batch, inputs.r, inputs.s, inputs.device);
        let (h0, c0) = batch.lstm_state.as_ref().ok_or_else(|| ModelError::Input {
            input: "rollout lstm_state".into(),
            reason: "is missing; baseline-lstm rollouts ship (h, c) from ActorState::lstm_state before their first step".into(),
        })?;
        let shape = self.state_shape(r);
        check("rollout lstm_state h", h0, &shape)?;
        check("rollout lstm_state c", c0, &shape)?;
        let x = self.embed(&inputs.flat_f, &inputs.flat_g).view([r, s, -1]);
        let (mut h, mut cell) = (h0.to_device(device), c0.to_device(device));
        let (mut logits, mut values) = (Vec::new(), Vec::new());
        for j in 0..s as usize {
            let starts: Vec<bool> =
                (0..r as usize).map(|i| batch.episode_start[i * s as usize + j]).collect();
            if starts.iter().any(|&x| x) {
                let keep = keep_mask(&starts, device).view([1, r, 1]).to_kind(h.kind());
                h = h.multiply(&keep);
                cell = cell.multiply(&keep);
            }
            let (lg, v, (h2, c2)) = self.step(&x.select(1, j as i64), &h, &cell);
            (h, cell) = (h2, c2);
            logits.push(lg);
            values.push(v);
        }
        let b = r * inputs.outputs;
        Ok((Tensor::stack(&logits, 1).reshape([b, -1]), Tensor::stack(&values, 1).reshape([b])))
    }
}
