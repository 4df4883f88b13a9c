//! The paper's two baselines of Table I (Druon et al. 2020, `word2vec_notarget`): "Baseline", four
//! stacked scene features and the grid with no memory, and "Baseline-LSTM", one frame and the grid
//! into three LSTM layers whose state is carried across steps and reset at episode end. The target
//! enters both only through the grid.

use tch::nn;
use tch::Tensor;

use super::parts::{BaselineGridEncoder, Head, SceneEncoder, BASELINE_GRID_OUT};
use super::precision::{like, linear};
use super::ModelConfig;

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
