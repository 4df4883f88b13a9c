//! The number format a network computes in ([`Precision`]: `learner.precision`, `actor.precision`,
//! and the scene encoder's `precision` in omt-sim), and the layer calls that follow it.
//!
//! A network computes in the kind of its activations: the layer helpers here ([`linear`],
//! [`conv2d`], [`layer_norm`]) cast a layer's variables to the kind of their input, in the autograd
//! graph, and pass them through unchanged when the kinds agree (so f32 stays exactly what it was).
//! The variables themselves stay f32: in bf16 they are the master weights, the casts' backward
//! turns each gradient back to f32 on them, and the optimizer and its state never see bf16. Only
//! the matrix-heavy parts compute in bf16 (the encoders, the memory core, the Transformer's
//! projections and feed-forward); the LayerNorms and the attention softmax take bf16 in and out but
//! accumulate in f32 inside libtorch's kernels, and the grid encoders (one input channel) and the
//! actor-critic head run in f32, so logits, values and the loss are f32 (see `docs/models.md` for
//! the measured error).
//!
//! CPU autocast is not reachable from tch 0.27 (`tch::autocast` drives only the CUDA autocast
//! state), and casting around every matrix product, as autocast does, spends much of the gain on
//! casts: on a PyTorch replica of the OMT-32 update, bf16 activations measured 1.9x the f32 speed,
//! CPU autocast 1.6x and casts around each linear layer 1.4x (`docs/models.md`).

use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Kind, Tensor};

/// The number format a network computes in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// 32-bit floats: the reference's numbers.
    #[default]
    F32,
    /// bfloat16 matrix products (accumulated in f32): several times faster on CPUs with AMX or
    /// AVX512-BF16, slower elsewhere. What it costs in accuracy is measured per network:
    /// `docs/models.md` (navigation models), `docs/encoder.md` (scene encoders).
    Bf16,
}

impl Precision {
    /// The name used in configs and metadata.
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// The libtorch kind of the computation.
    pub fn kind(self) -> Kind {
        match self {
            Precision::F32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        }
    }
}

/// `t` in the kind of `x`: an alias when it already is, else a cast that gradients flow through.
pub fn like(t: &Tensor, x: &Tensor) -> Tensor {
    to(t, x.kind())
}

/// `t` in `kind`: an alias when it already is, else a cast that gradients flow through.
pub fn to(t: &Tensor, kind: Kind) -> Tensor {
    if t.kind() == kind {
        t.shallow_clone()
    } else {
        t.to_kind(kind)
    }
}

/// `nn::Linear::forward` in the kind of `x`.
pub fn linear(layer: &nn::Linear, x: &Tensor) -> Tensor {
    linear_with(x, &layer.ws, layer.bs.as_ref())
}

/// `x W^T + b` in the kind of `x` (`w` and `b` cast to it). In bf16 the rows of the product (every
/// dimension of `x` but the last, flattened) are padded with zero rows up to [`bucket_rows`] and
/// cut back after it: oneDNN compiles a bf16 matrix-product kernel for every new shape, and a
/// learner's batches have a different number of rows in nearly every call (the filled-slot
/// windows), so without the buckets a fifth of a real OMT-32 update went into compiling kernels
/// (`docs/experiments/speed.md`). Each row's result is the same with or
/// without the padding rows; f32 (MKL, no per-shape kernels) is never padded.
pub fn linear_with(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    let (w, b) = (like(w, x), b.map(|b| like(b, x)));
    if x.kind() != Kind::BFloat16 {
        return x.linear(&w, b.as_ref());
    }
    let size = x.size();
    let cols = size.last().copied().unwrap_or(1).max(1);
    let rows = x.numel() as i64 / cols;
    let padded = bucket_rows(rows);
    if padded == rows || size.len() < 2 {
        return x.linear(&w, b.as_ref());
    }
    let y = x
        .reshape([rows, cols])
        .constant_pad_nd([0, 0, 0, padded - rows])
        .linear(&w, b.as_ref())
        .narrow(0, 0, rows);
    let mut out = size;
    if let Some(last) = out.last_mut() {
        *last = y.size()[1];
    }
    y.reshape(out)
}

/// The row count a bf16 matrix product of `rows` rows is padded to: `rows` itself up to 8, then the
/// next multiple of 1/8 of its power of two (at most 8 sizes per octave, at most 12.5 % padding).
pub fn bucket_rows(rows: i64) -> i64 {
    if rows <= 8 {
        return rows;
    }
    let step = 1i64 << (63 - rows.leading_zeros() as i64 - 3);
    (rows + step - 1) / step * step
}

/// `nn::Conv2D::forward` (stride 1, no padding, as every convolution of the models) in the kind
/// of `x`.
pub fn conv2d(layer: &nn::Conv2D, x: &Tensor) -> Tensor {
    x.conv2d(&like(&layer.ws, x), layer.bs.as_ref().map(|b| like(b, x)).as_ref(), [1, 1], [0, 0], [1, 1], 1)
}

/// `nn::LayerNorm::forward` (epsilon `eps`) in the kind of `x`; its weight and bias stay f32
/// (libtorch's CPU kernel takes bf16 input with f32 parameters and normalises in f32).
pub fn layer_norm(layer: &nn::LayerNorm, x: &Tensor, eps: f64) -> Tensor {
    x.layer_norm(&layer.normalized_shape, layer.ws.as_ref(), layer.bs.as_ref(), eps, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f32_layers_are_the_plain_layers_and_bf16_ones_give_gradients_in_f32() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let l = nn::linear(vs.root() / "l", 8, 4, Default::default());
        let x = Tensor::rand([3, 8], (Kind::Float, tch::Device::Cpu));
        assert_eq!((linear(&l, &x) - nn::Module::forward(&l, &x)).abs().max().double_value(&[]), 0.0);
        let y = linear(&l, &x.to_kind(Kind::BFloat16));
        assert_eq!(y.kind(), Kind::BFloat16);
        y.to_kind(Kind::Float).sum(Kind::Float).backward();
        assert_eq!(l.ws.grad().kind(), Kind::Float);
        assert_eq!(l.ws.kind(), Kind::Float);
    }

    #[test]
    fn bf16_rows_are_padded_to_few_sizes_and_give_the_unpadded_rows() {
        assert_eq!((1..=8).map(bucket_rows).collect::<Vec<_>>(), (1..=8).collect::<Vec<_>>());
        assert_eq!([9, 16, 17, 18, 19, 100, 129, 2500].map(bucket_rows), [9, 16, 18, 18, 20, 104, 144, 2560]);
        let sizes: std::collections::BTreeSet<i64> = (1..=2560).map(bucket_rows).collect();
        assert!(sizes.len() <= 8 + 8 * 9, "{} sizes", sizes.len());
        for rows in 1..=2560 {
            let padded = bucket_rows(rows);
            assert!(padded >= rows && (padded - rows) * 8 <= rows, "{rows} -> {padded}");
        }
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let l = nn::linear(vs.root() / "l", 8, 4, Default::default());
        let x = Tensor::rand([3, 7, 8], (Kind::Float, tch::Device::Cpu)).to_kind(Kind::BFloat16);
        let padded = linear(&l, &x);
        let plain = x
            .linear(&l.ws.to_kind(Kind::BFloat16), l.bs.as_ref().map(|b| b.to_kind(Kind::BFloat16)).as_ref());
        assert_eq!(padded.size(), [3, 7, 4]);
        assert_eq!(padded.kind(), Kind::BFloat16);
        let diff = (padded.to_kind(Kind::Float) - plain.to_kind(Kind::Float)).abs().max().double_value(&[]);
        assert!(diff <= 1e-2, "padded rows changed the result by {diff}");
    }

    #[test]
    fn names_read_back() {
        for p in [Precision::F32, Precision::Bf16] {
            let text = serde_json::to_string(&p).unwrap();
            assert_eq!(text, format!("\"{}\"", p.name()));
            assert_eq!(serde_json::from_str::<Precision>(&text).unwrap(), p);
        }
    }
}
