//! The parts every network is assembled from (paper Sec. III-B and the baselines of Druon 2020):
//! the scene encoder f_v, the two grid encoders (OMT's f_o and the baseline's), the temporal
//! encodings, and the actor-critic head. A variant swaps a part instead of copying a network.

use tch::nn;
use tch::{Kind, Tensor};

use super::precision::{conv2d, like, linear, linear_with, to};
use crate::action::NUM_ACTIONS;
use crate::dims::shape::GRID_SIDE;

/// f_v: `Linear(F -> out) + ReLU` on a scene feature.
#[derive(Debug)]
pub struct SceneEncoder {
    fc: nn::Linear,
}

impl SceneEncoder {
    /// Variables `<p>.weight`, `<p>.bias`.
    pub fn new(p: nn::Path, feature_dim: i64, out: i64) -> Self {
        SceneEncoder { fc: nn::linear(p, feature_dim, out, Default::default()) }
    }

    /// `[N, F] -> [N, out]`.
    pub fn forward(&self, features: &Tensor) -> Tensor {
        linear(&self.fc, features).relu()
    }

    /// `[N, k] -> [N, out]` for an input of which only the first `k <= F` columns are given and
    /// the rest are zeros: exactly [`SceneEncoder::forward`] of the zero-extended input, at the
    /// cost of `k` columns (`k = F` is the same operation as `forward`).
    pub fn forward_leading(&self, leading: &Tensor) -> Tensor {
        let k = leading.size()[1];
        linear_with(leading, &self.fc.ws.narrow(1, 0, k), self.fc.bs.as_ref()).relu()
    }
}

/// OMT's f_o: `Conv(1->8, 3x3) -> Conv(8->16, 5x5) -> ReLU -> MaxPool 2`, 400 values.
#[derive(Debug)]
pub struct OmtGridEncoder {
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
}

/// Batches of at least this many grids run [`OmtGridEncoder`]'s convolutions composed.
const COMPOSE_FROM: i64 = 32;

/// Output width of [`OmtGridEncoder`]: 16 channels of 5 x 5.
pub const OMT_GRID_OUT: i64 = 400;

impl OmtGridEncoder {
    /// Variables `<p>.conv1.*`, `<p>.conv2.*`.
    pub fn new(p: nn::Path) -> Self {
        OmtGridEncoder {
            conv1: nn::conv2d(&p / "conv1", 1, 8, 3, Default::default()),
            conv2: nn::conv2d(&p / "conv2", 8, 16, 5, Default::default()),
        }
    }

    /// `[N, 16, 16] -> [N, 400]`.
    ///
    /// The two convolutions have no activation between them, so they are one 7 x 7 convolution
    /// `1 -> 16` whose kernel is the composition of both (`conv1` and `conv2` stay the variables, so
    /// the names and the gradients are those of the reference): a quarter of the arithmetic, and a
    /// third of the time of a learner batch. Composing costs more than it saves for a few grids
    /// (an actor's step), so small batches run the two convolutions. They run in f32 whatever the
    /// kind of `grids`, which the output comes in: with one input channel bf16 has nothing to gain
    /// (a learner batch measured 13.3 ms in bf16 against 10.9 in f32, forward and backward).
    pub fn forward(&self, grids: &Tensor) -> Tensor {
        let n = grids.size()[0];
        let x = to(grids, Kind::Float).view([n, 1, GRID_SIDE, GRID_SIDE]);
        let y = if n >= COMPOSE_FROM {
            let (kernel, bias) = self.composed();
            x.conv2d(&like(&kernel, &x), Some(&like(&bias, &x)), [1, 1], [0, 0], [1, 1], 1)
        } else {
            conv2d(&self.conv2, &conv2d(&self.conv1, &x))
        };
        to(&y.relu().max_pool2d_default(2).view([n, OMT_GRID_OUT]), grids.kind())
    }

    /// Kernel `[16, 1, 7, 7]` and bias `[16]` of `conv2(conv1(x))`, all convolutions valid:
    /// `K[o] = sum_c W2[o, c] (full conv) W1[c]`, `b[o] = b2[o] + sum_c b1[c] sum_ij W2[o, c, i, j]`.
    fn composed(&self) -> (Tensor, Tensor) {
        let w2 = &self.conv2.ws;
        let kernel = w2.conv_transpose2d(&self.conv1.ws, None::<Tensor>, [1, 1], [0, 0], [0, 0], 1, [1, 1]);
        let b1 = self
            .conv1
            .bs
            .as_ref()
            .map_or_else(|| Tensor::zeros([8], (w2.kind(), w2.device())), |b| b.shallow_clone());
        let through = w2.sum_dim_intlist([2, 3].as_slice(), false, w2.kind()).matmul(&b1);
        let bias = match &self.conv2.bs {
            Some(b2) => b2 + through,
            None => through,
        };
        (kernel, bias)
    }
}

/// The baseline's grid encoder: `Conv(1->8,3x3) ReLU MaxPool2 -> Conv(8->16,5x5) ReLU MaxPool2`,
/// 16 values.
#[derive(Debug)]
pub struct BaselineGridEncoder {
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
}

/// Output width of [`BaselineGridEncoder`].
pub const BASELINE_GRID_OUT: i64 = 16;

impl BaselineGridEncoder {
    /// Variables `<p>.conv1.*`, `<p>.conv2.*`.
    pub fn new(p: nn::Path) -> Self {
        BaselineGridEncoder {
            conv1: nn::conv2d(&p / "conv1", 1, 8, 3, Default::default()),
            conv2: nn::conv2d(&p / "conv2", 8, 16, 5, Default::default()),
        }
    }

    /// `[N, 16, 16] -> [N, 16]`, in f32 whatever the kind of `grids`, which the output comes in
    /// (as [`OmtGridEncoder::forward`]).
    pub fn forward(&self, grids: &Tensor) -> Tensor {
        let n = grids.size()[0];
        let x = to(grids, Kind::Float).view([n, 1, GRID_SIDE, GRID_SIDE]);
        let x = conv2d(&self.conv1, &x).relu().max_pool2d_default(2);
        let y = conv2d(&self.conv2, &x).relu().max_pool2d_default(2).view([n, BASELINE_GRID_OUT]);
        to(&y, grids.kind())
    }
}

/// Sinusoidal temporal encoding (Vaswani 2017) of slots `0..slots`, `[slots, d]`:
/// `pe[s, 2i] = sin(s / 10000^(2i/d))`, `pe[s, 2i+1] = cos(s / 10000^(2i/d))`.
pub fn sinusoidal_encoding(slots: usize, d: usize) -> Vec<f32> {
    let mut pe = vec![0f32; slots * d];
    for s in 0..slots {
        for i in 0..d {
            let pair = (i / 2 * 2) as f64;
            let angle = s as f64 / 10000f64.powf(pair / d as f64);
            pe[s * d + i] = if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    pe
}

/// SMT's exponential time feature of slot `s` (s steps ago): `exp(-s / 100)`.
pub fn exponential_time(s: usize) -> f32 {
    (-(s as f64) / 100.0).exp() as f32
}

/// The parts side by side along dimension 1 (no copy for a single part).
pub fn concat(parts: Vec<Tensor>) -> Tensor {
    match <[Tensor; 1]>::try_from(parts) {
        Ok([x]) => x,
        Err(parts) => Tensor::cat(&parts, 1),
    }
}

/// Actor-critic head: `Linear(in -> hidden) + ReLU`, then `policy Linear(hidden -> 9)` and
/// `value Linear(hidden -> 1)`.
#[derive(Debug)]
pub struct Head {
    hidden: nn::Linear,
    policy: nn::Linear,
    value: nn::Linear,
    /// The hidden ReLU activations `[N, hidden]` of the last forward (detached), for the learner's
    /// dead-unit metric; a reference to a tensor the forward made anyway, so it costs no copy.
    last_hidden: std::sync::Mutex<Option<Tensor>>,
}

impl Head {
    /// Variables `<p>/head.*`, `<p>/policy.*`, `<p>/value.*` (directly under `p`).
    pub fn new(p: &nn::Path, input: i64, hidden: i64) -> Self {
        Head {
            hidden: nn::linear(p / "head", input, hidden, Default::default()),
            policy: nn::linear(p / "policy", hidden, NUM_ACTIONS as i64, Default::default()),
            value: nn::linear(p / "value", hidden, 1, Default::default()),
            last_hidden: std::sync::Mutex::new(None),
        }
    }

    /// `[N, in] -> (logits [N, 9], value [N])`, in f32 whatever the kind of `x`: the head is a
    /// small part of the work, and the logits and values it gives feed the softmax and the loss.
    pub fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let h = linear(&self.hidden, &to(x, Kind::Float)).relu();
        if let Ok(mut last) = self.last_hidden.lock() {
            *last = Some(h.detach());
        }
        (linear(&self.policy, &h), linear(&self.value, &h).squeeze_dim(-1))
    }

    /// The hidden activations of the last forward, `[N, hidden]` (None before the first).
    pub fn last_hidden(&self) -> Option<Tensor> {
        self.last_hidden.lock().ok().and_then(|h| h.as_ref().map(Tensor::shallow_clone))
    }
}

#[cfg(test)]
mod tests {
    use tch::nn::Module;

    use super::*;

    #[test]
    fn sinusoidal_encoding_has_the_vaswani_values() {
        let pe = sinusoidal_encoding(3, 300);
        assert_eq!(pe[0], 0.0);
        assert_eq!(pe[1], 1.0);
        assert!((pe[300] - 1f32.sin()).abs() < 1e-7);
        assert!((pe[301] - 1f32.cos()).abs() < 1e-7);
        let expected = (2.0 / 10000f64.powf(2.0 / 300.0)).cos() as f32;
        assert!((pe[2 * 300 + 3] - expected).abs() < 1e-7);
    }

    #[test]
    fn exponential_time_decays_from_one() {
        assert_eq!(exponential_time(0), 1.0);
        assert!((exponential_time(100) - (-1f32).exp()).abs() < 1e-7);
        assert!(exponential_time(31) < exponential_time(30));
    }

    #[test]
    fn composed_grid_convolution_equals_the_two_convolutions() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let f_o = OmtGridEncoder::new(vs.root() / "f_o");
        let n = COMPOSE_FROM + 3;
        let g = Tensor::rand([n, 16, 16], (tch::Kind::Float, tch::Device::Cpu));
        let x = g.view([n, 1, 16, 16]);
        let direct = f_o.conv2.forward(&f_o.conv1.forward(&x)).relu().max_pool2d_default(2).view([n, 400]);
        let d = (f_o.forward(&g) - &direct).abs().max().double_value(&[]);
        // Equal up to float rounding (another summation order).
        let scale = direct.abs().max().double_value(&[]);
        assert!(d < 1e-6 * scale.max(1.0) * 4.0 && scale > 0.1, "{d:e} of {scale}");
    }

    #[test]
    fn grid_encoders_give_their_widths() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let g = Tensor::rand([3, 16, 16], (tch::Kind::Float, tch::Device::Cpu));
        assert_eq!(OmtGridEncoder::new(vs.root() / "a").forward(&g).size(), vec![3, 400]);
        assert_eq!(BaselineGridEncoder::new(vs.root() / "b").forward(&g).size(), vec![3, 16]);
    }
}
