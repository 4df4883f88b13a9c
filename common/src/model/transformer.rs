//! `torch.nn.Transformer` in tch: post-norm encoder and decoder layers with ReLU feed-forward,
//! final encoder and decoder LayerNorms, and key-padding masks, with variable names equal to
//! PyTorch's `state_dict` keys (`encoder.layers.0.self_attn.in_proj_weight`, ...), so that a
//! checkpoint of ours loads into `torch.nn.Transformer` and the parity test can hold us to it.
//!
//! Layout is batch-first (`[batch, tokens, d_model]`), as `batch_first=True` in PyTorch.

use tch::nn;
use tch::{Kind, Tensor};

use super::precision::{linear, linear_with, to};

/// LayerNorm epsilon of `torch.nn.Transformer`.
const LAYER_NORM_EPS: f64 = 1e-5;

/// Sizes of a Transformer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransformerDims {
    /// Width of every token (`d_model`).
    pub d_model: i64,
    /// Attention heads; must divide `d_model`.
    pub heads: i64,
    /// Width of the feed-forward layer (`dim_feedforward`).
    pub feedforward: i64,
    /// Encoder layers.
    pub encoder_layers: usize,
    /// Decoder layers.
    pub decoder_layers: usize,
    /// Dropout of attention weights, residual branches and feed-forward (`dropout`).
    pub dropout: f64,
}

/// `torch.nn.MultiheadAttention` with packed input projection (`in_proj_weight`, `in_proj_bias`).
#[derive(Debug)]
pub struct MultiheadAttention {
    in_proj_weight: Tensor,
    in_proj_bias: Tensor,
    out_proj: nn::Linear,
    d_model: i64,
    heads: i64,
    dropout: f64,
}

impl MultiheadAttention {
    /// Creates the variables under `p` with PyTorch's initialisation (Xavier-uniform packed
    /// projection, zero biases).
    pub fn new(p: nn::Path, d_model: i64, heads: i64, dropout: f64) -> Self {
        let bound = (6.0 / (d_model + 3 * d_model) as f64).sqrt();
        let in_proj_weight =
            p.var("in_proj_weight", &[3 * d_model, d_model], nn::Init::Uniform { lo: -bound, up: bound });
        let in_proj_bias = p.zeros("in_proj_bias", &[3 * d_model]);
        let config = nn::LinearConfig { bias: true, ..Default::default() };
        let out_proj = nn::linear(&p / "out_proj", d_model, d_model, config);
        tch::no_grad(|| {
            let _ = out_proj.bs.as_ref().map(|b| b.shallow_clone().zero_());
        });
        MultiheadAttention { in_proj_weight, in_proj_bias, out_proj, d_model, heads, dropout }
    }

    /// The packed input projection `(in_proj_weight [3D, D], in_proj_bias [3D])`.
    pub fn in_proj(&self) -> (&Tensor, &Tensor) {
        (&self.in_proj_weight, &self.in_proj_bias)
    }

    /// Attention of `query [B, Lq, D]` over `source` (see [`Source`]). `pad [B, 1, 1, Lk]` is an
    /// additive mask (0 or -inf). Returns the output and, if asked, the attention weights averaged
    /// over heads `[B, Lq, Lk]`.
    pub fn forward(
        &self,
        query: &Tensor,
        source: Source,
        pad: Option<&Tensor>,
        train: bool,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let d = self.d_model;
        let (b, lq) = (query.size()[0], query.size()[1]);
        let head_dim = d / self.heads;
        if matches!(source, Source::Query) && lq == 1 && !need_weights {
            // One token attends to itself with weight softmax([x]) = 1 exactly, so the output is
            // its value projection: Q and K are not needed. Dropout of that weight, per head, is
            // kept.
            let v = linear_with(
                query,
                &self.in_proj_weight.narrow(0, 2 * d, d),
                Some(&self.in_proj_bias.narrow(0, 2 * d, d)),
            );
            let v = if train && self.dropout > 0.0 {
                let keep =
                    dropout(&Tensor::ones([b, 1, self.heads, 1], (v.kind(), v.device())), self.dropout, true);
                (v.view([b, 1, self.heads, head_dim]) * keep).view([b, 1, d])
            } else {
                v
            };
            return (linear(&self.out_proj, &v), None);
        }
        let (q, k, v, lk) = match source {
            Source::Query | Source::Packed(_) => {
                let qkv = match source {
                    Source::Packed(qkv) => qkv.shallow_clone(),
                    _ => linear_with(query, &self.in_proj_weight, Some(&self.in_proj_bias)),
                };
                let parts = qkv.chunk(3, -1);
                (parts[0].shallow_clone(), parts[1].shallow_clone(), parts[2].shallow_clone(), lq)
            }
            Source::Memory(memory) => {
                let q = linear_with(
                    query,
                    &self.in_proj_weight.narrow(0, 0, d),
                    Some(&self.in_proj_bias.narrow(0, 0, d)),
                );
                let kv = linear_with(
                    memory,
                    &self.in_proj_weight.narrow(0, d, 2 * d),
                    Some(&self.in_proj_bias.narrow(0, d, 2 * d)),
                );
                let parts = kv.chunk(2, -1);
                (q, parts[0].shallow_clone(), parts[1].shallow_clone(), memory.size()[1])
            }
        };
        let split = |x: Tensor, l: i64| x.view([b, l, self.heads, head_dim]).transpose(1, 2);
        let (q, k, v) = (split(q, lq), split(k, lk), split(v, lk));
        // The explicit softmax for the weights, and for bf16 with gradients: libtorch's fused kernel
        // in bf16 is slower than f32 in its backward on this CPU and draws its dropout in bf16
        // (measured 48 vs 13 ms for 96 windows of 32 slots, 1 thread); acting in bf16 keeps it.
        let explicit = need_weights || (q.kind() != Kind::Float && q.requires_grad());
        let kind = q.kind();
        let (out, averaged) = if explicit {
            // The two attention products in f32: their shapes ([B, heads, L, 60] with B and L
            // changing from batch to batch) are too small for bf16 to gain, and oneDNN compiles a
            // bf16 kernel for every new shape (`precision::linear_with`); MKL's f32 has no such cost.
            let (q, k, v) = (to(&q, Kind::Float), to(&k, Kind::Float), to(&v, Kind::Float));
            let scores = (q * (1.0 / (head_dim as f64).sqrt())).matmul(&k.transpose(-2, -1));
            let scores = match pad {
                Some(pad) => scores + pad,
                None => scores,
            };
            // The softmax in f32 whatever the kind of the scores (a no-op cast in f32).
            let weights = scores.softmax(-1, Kind::Float);
            let averaged = need_weights.then(|| weights.mean_dim(1, false, Kind::Float));
            (to(&dropout(&weights, self.dropout, train).matmul(&v), kind), averaged)
        } else {
            // libtorch's fused kernel: the same softmax(q k^T / sqrt(d_head) + pad) v, with dropout
            // on the weights, in one call instead of six.
            let p = if train { self.dropout } else { 0.0 };
            (Tensor::scaled_dot_product_attention(&q, &k, &v, pad, p, false, None, false), None)
        };
        let out = out.transpose(1, 2).reshape([b, lq, d]);
        (linear(&self.out_proj, &out), averaged)
    }
}

/// What a [`MultiheadAttention`] attends over.
#[derive(Clone, Copy, Debug)]
pub enum Source<'a> {
    /// The query itself (self-attention).
    Query,
    /// The query itself, with its packed projection `[B, L, 3D]` (bias included) already
    /// computed.
    Packed(&'a Tensor),
    /// Another sequence `[B, Lk, D]` (decoder source attention).
    Memory(&'a Tensor),
}

/// `torch.nn.TransformerEncoderLayer` (post-norm, ReLU).
#[derive(Debug)]
pub struct EncoderLayer {
    self_attn: MultiheadAttention,
    linear1: nn::Linear,
    linear2: nn::Linear,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    dropout: f64,
}

/// `torch.nn.TransformerDecoderLayer` (post-norm, ReLU).
#[derive(Debug)]
pub struct DecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    linear1: nn::Linear,
    linear2: nn::Linear,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    norm3: nn::LayerNorm,
    dropout: f64,
}

/// Inverted dropout as `torch.nn.functional.dropout`: zero each value with probability `p` and
/// scale the rest by 1 / (1 - p). A uniform draw compared with `p` is about twice as fast on the
/// CPU as libtorch's Bernoulli sampling, and dropout is a quarter of a training step here. The
/// draw is f32 whatever the kind of `x` (libtorch draws bf16 several times slower).
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Tensor {
    if !train || p == 0.0 {
        return x.shallow_clone();
    }
    x * Tensor::rand(x.size(), (Kind::Float, x.device())).ge(p) * (1.0 / (1.0 - p))
}

fn layer_norm(p: nn::Path, d: i64) -> nn::LayerNorm {
    let config = nn::LayerNormConfig { eps: LAYER_NORM_EPS, ..Default::default() };
    nn::layer_norm(p, vec![d], config)
}

fn feed_forward(x: &Tensor, linear1: &nn::Linear, linear2: &nn::Linear, p: f64, train: bool) -> Tensor {
    linear(linear2, &dropout(&linear(linear1, x).relu(), p, train))
}

fn norm(layer: &nn::LayerNorm, x: &Tensor) -> Tensor {
    super::precision::layer_norm(layer, x, LAYER_NORM_EPS)
}

impl EncoderLayer {
    fn new(p: nn::Path, dims: &TransformerDims) -> Self {
        let (d, ff) = (dims.d_model, dims.feedforward);
        EncoderLayer {
            self_attn: MultiheadAttention::new(&p / "self_attn", d, dims.heads, dims.dropout),
            linear1: nn::linear(&p / "linear1", d, ff, Default::default()),
            linear2: nn::linear(&p / "linear2", ff, d, Default::default()),
            norm1: layer_norm(&p / "norm1", d),
            norm2: layer_norm(&p / "norm2", d),
            dropout: dims.dropout,
        }
    }

    fn forward(&self, x: &Tensor, qkv: Option<&Tensor>, pad: Option<&Tensor>, train: bool) -> Tensor {
        let source = qkv.map_or(Source::Query, Source::Packed);
        let (a, _) = self.self_attn.forward(x, source, pad, train, false);
        let x = norm(&self.norm1, &(x + dropout(&a, self.dropout, train)));
        let f = feed_forward(&x, &self.linear1, &self.linear2, self.dropout, train);
        norm(&self.norm2, &(&x + dropout(&f, self.dropout, train)))
    }
}

impl DecoderLayer {
    fn new(p: nn::Path, dims: &TransformerDims) -> Self {
        let (d, ff) = (dims.d_model, dims.feedforward);
        DecoderLayer {
            self_attn: MultiheadAttention::new(&p / "self_attn", d, dims.heads, dims.dropout),
            multihead_attn: MultiheadAttention::new(&p / "multihead_attn", d, dims.heads, dims.dropout),
            linear1: nn::linear(&p / "linear1", d, ff, Default::default()),
            linear2: nn::linear(&p / "linear2", ff, d, Default::default()),
            norm1: layer_norm(&p / "norm1", d),
            norm2: layer_norm(&p / "norm2", d),
            norm3: layer_norm(&p / "norm3", d),
            dropout: dims.dropout,
        }
    }

    fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_pad: Option<&Tensor>,
        train: bool,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (a, _) = self.self_attn.forward(x, Source::Query, None, train, false);
        let x = norm(&self.norm1, &(x + dropout(&a, self.dropout, train)));
        let (c, weights) =
            self.multihead_attn.forward(&x, Source::Memory(memory), memory_pad, train, need_weights);
        let x = norm(&self.norm2, &(&x + dropout(&c, self.dropout, train)));
        let f = feed_forward(&x, &self.linear1, &self.linear2, self.dropout, train);
        (norm(&self.norm3, &(&x + dropout(&f, self.dropout, train))), weights)
    }
}

/// `torch.nn.Transformer` (encoder stack + norm, decoder stack + norm), batch-first.
#[derive(Debug)]
pub struct Transformer {
    encoder: Vec<EncoderLayer>,
    encoder_norm: nn::LayerNorm,
    decoder: Vec<DecoderLayer>,
    decoder_norm: nn::LayerNorm,
}

impl Transformer {
    /// Creates the variables under `p` (`p / "encoder" / "layers" / "0" / ...`).
    pub fn new(p: nn::Path, dims: &TransformerDims) -> Self {
        let enc = &p / "encoder";
        let dec = &p / "decoder";
        Transformer {
            encoder: (0..dims.encoder_layers)
                .map(|i| EncoderLayer::new(&enc / "layers" / i.to_string(), dims))
                .collect(),
            encoder_norm: layer_norm(&enc / "norm", dims.d_model),
            decoder: (0..dims.decoder_layers)
                .map(|i| DecoderLayer::new(&dec / "layers" / i.to_string(), dims))
                .collect(),
            decoder_norm: layer_norm(&dec / "norm", dims.d_model),
        }
    }

    /// The first encoder layer's packed input projection, if there is an encoder layer.
    pub fn first_in_proj(&self) -> Option<(&Tensor, &Tensor)> {
        self.encoder.first().map(|l| l.self_attn.in_proj())
    }

    /// `src [B, T, D]` with `src_pad [B, T]` (`true` = empty slot, used as both
    /// `src_key_padding_mask` and `memory_key_padding_mask`), `tgt [B, L, D]`. Returns the decoder
    /// output `[B, L, D]` and, if asked, the last decoder layer's source-attention weights averaged
    /// over heads `[B, L, T]`. `first_qkv [B, T, 3D]`, when given, is the first encoder layer's
    /// packed projection of `src` (bias included), computed by the caller from cached parts.
    pub fn forward(
        &self,
        src: &Tensor,
        first_qkv: Option<&Tensor>,
        src_pad: &Tensor,
        tgt: &Tensor,
        train: bool,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (b, t) = (src_pad.size()[0], src_pad.size()[1]);
        let additive = Tensor::zeros([b, 1, 1, t], (src.kind(), src.device()))
            .masked_fill(&src_pad.view([b, 1, 1, t]), f64::NEG_INFINITY);
        let mut memory = src.shallow_clone();
        for (i, layer) in self.encoder.iter().enumerate() {
            let qkv = if i == 0 { first_qkv } else { None };
            memory = layer.forward(&memory, qkv, Some(&additive), train);
        }
        let memory = norm(&self.encoder_norm, &memory);
        let mut x = tgt.shallow_clone();
        let mut weights = None;
        for layer in &self.decoder {
            let (y, w) = layer.forward(&x, &memory, Some(&additive), train, need_weights);
            x = y;
            weights = w;
        }
        (norm(&self.decoder_norm, &x), weights)
    }
}
