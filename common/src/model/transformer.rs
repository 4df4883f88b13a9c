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
    /// additive mask (0 or -inf). `masks` draws the dropout of the attention weights (site `site`).
    /// Returns the output and, if asked, the attention weights averaged over heads `[B, Lq, Lk]`.
    pub fn forward(
        &self,
        query: &Tensor,
        source: Source,
        pad: Option<&Tensor>,
        masks: Masks,
        site: i64,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (b, lq) = (query.size()[0], query.size()[1]);
        if matches!(source, Source::Query) && lq == 1 && !need_weights {
            return (linear(&self.out_proj, &self.lone_token_value(query, masks, site)), None);
        }
        let (q, k, v, lk) = self.project(query, source);
        let head_dim = self.d_model / self.heads;
        let split = |x: Tensor, l: i64| x.view([b, l, self.heads, head_dim]).transpose(1, 2);
        let (q, k, v) = (split(q, lq), split(k, lk), split(v, lk));
        let (out, averaged) = self.attend(&q, &k, &v, pad, masks, site, need_weights);
        let out = out.transpose(1, 2).reshape([b, lq, self.d_model]);
        (linear(&self.out_proj, &out), averaged)
    }

    /// Self-attention of one token: it attends to itself with weight softmax([x]) = 1 exactly, so the
    /// output (before `out_proj`) is its value projection: Q and K are not needed. Dropout of that
    /// weight, per head, is kept (the element (h, 0, 0) of the weights, as [`Masks::Keyed`] numbers it).
    fn lone_token_value(&self, query: &Tensor, masks: Masks, site: i64) -> Tensor {
        let d = self.d_model;
        let b = query.size()[0];
        let v = linear_with(
            query,
            &self.in_proj_weight.narrow(0, 2 * d, d),
            Some(&self.in_proj_bias.narrow(0, 2 * d, d)),
        );
        if !(masks.is_on() && self.dropout > 0.0) {
            return v;
        }
        let ones = Tensor::ones([b, self.heads, 1, 1], (v.kind(), v.device()));
        let keep = dropout(&ones, self.dropout, masks, site, &attention_index(self.heads, 1, 1, v.device()));
        (v.view([b, 1, self.heads, d / self.heads]) * keep.view([b, 1, self.heads, 1])).view([b, 1, d])
    }

    /// The projections `(q [B, Lq, D], k [B, Lk, D], v [B, Lk, D], Lk)` of `query` over `source`.
    fn project(&self, query: &Tensor, source: Source) -> (Tensor, Tensor, Tensor, i64) {
        let d = self.d_model;
        match source {
            Source::Query | Source::Packed(_) => {
                let qkv = match source {
                    Source::Packed(qkv) => qkv.shallow_clone(),
                    _ => linear_with(query, &self.in_proj_weight, Some(&self.in_proj_bias)),
                };
                let parts = qkv.chunk(3, -1);
                let lq = query.size()[1];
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
        }
    }

    /// softmax(q k^T / sqrt(d_head) + pad) v over heads `q, k, v [B, heads, L, d_head]`, with dropout
    /// drawn as `masks` says on the weights; and the weights averaged over heads if `need_weights`.
    #[allow(clippy::too_many_arguments)]
    fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        pad: Option<&Tensor>,
        masks: Masks,
        site: i64,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        // The explicit softmax for the weights, and for bf16 with gradients: libtorch's fused kernel
        // in bf16 is slower than f32 in its backward on this CPU and draws its dropout in bf16
        // (measured 48 vs 13 ms for 96 windows of 32 slots, 1 thread); acting in bf16 keeps it. Keyed
        // masks need the weights too: the fused kernel draws its own.
        let keyed = matches!(masks, Masks::Keyed(_)) && self.dropout > 0.0;
        let explicit = need_weights || keyed || (q.kind() != Kind::Float && q.requires_grad());
        if !explicit {
            // libtorch's fused kernel: the same result, with dropout on the weights, in one call
            // instead of six.
            let p = if masks.is_on() { self.dropout } else { 0.0 };
            return (Tensor::scaled_dot_product_attention(q, k, v, pad, p, false, None, false), None);
        }
        let kind = q.kind();
        // The two attention products in f32: their shapes ([B, heads, L, 60] with B and L changing
        // from batch to batch) are too small for bf16 to gain, and oneDNN compiles a bf16 kernel for
        // every new shape (`precision::linear_with`); MKL's f32 has no such cost.
        let (q, k, v) = (to(q, Kind::Float), to(k, Kind::Float), to(v, Kind::Float));
        let head_dim = q.size()[3];
        let scores = (q * (1.0 / (head_dim as f64).sqrt())).matmul(&k.transpose(-2, -1));
        let scores = match pad {
            Some(pad) => scores + pad,
            None => scores,
        };
        // The softmax in f32 whatever the kind of the scores (a no-op cast in f32).
        let weights = scores.softmax(-1, Kind::Float);
        let averaged = need_weights.then(|| weights.mean_dim(1, false, Kind::Float));
        let (lq, lk) = (weights.size()[2], weights.size()[3]);
        let index = attention_index(self.heads, lq, lk, weights.device());
        (to(&dropout(&weights, self.dropout, masks, site, &index).matmul(&v), kind), averaged)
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

/// How a forward pass draws its dropout masks.
#[derive(Clone, Copy, Debug)]
pub enum Masks<'a> {
    /// No dropout (evaluation, or a deterministic policy).
    Off,
    /// Fresh masks from libtorch's generator.
    Drawn,
    /// Masks that are a function of each row's key (`[B]` int64, values below 2^32), the dropout
    /// site and the element's place in its window (slot, feature; head, query slot, key slot), not of
    /// the batch or the window width around it: the actor's pass and the learner's recomputation of the
    /// same step with the same key drop the same values.
    Keyed(&'a Tensor),
}

impl<'a> Masks<'a> {
    /// Keyed by `keys` when there are keys (they are only made with dropout on), else drawn when `on`,
    /// else off.
    pub fn of(keys: Option<&'a Tensor>, on: bool) -> Masks<'a> {
        match (keys, on) {
            (Some(keys), _) => Masks::Keyed(keys),
            (None, true) => Masks::Drawn,
            (None, false) => Masks::Off,
        }
    }

    /// Whether values are dropped at all.
    pub fn is_on(&self) -> bool {
        !matches!(self, Masks::Off)
    }
}

/// Slots per side of the attention weights' element numbering of [`Masks::Keyed`] masks: windows up to
/// this many slots get distinct masks per (head, query, key).
pub const KEYED_SLOTS: i64 = 4096;

const M32: i64 = 0xFFFF_FFFF;
/// An odd 32-bit constant (the golden ratio's) spreading element numbers and sites over 32 bits.
const SPREAD: i64 = 0x9E37_79B1;

/// A 32-bit integer hash (two multiply-xorshift rounds and a final xorshift) of values below 2^32 held in int64: every
/// product stays below 2^59, so nothing overflows.
fn mix32(x: &Tensor) -> Tensor {
    let round = |x: &Tensor| {
        (x.bitwise_xor_tensor(&x.bitwise_right_shift_tensor_scalar(16)) * 0x045D_9F3B).bitwise_and(M32)
    };
    let x = round(&round(x));
    x.bitwise_xor_tensor(&x.bitwise_right_shift_tensor_scalar(16))
}

/// Keep-mask `[B, ...]` of `shape` from `keys [B]`, the dropout `site` and each element's number
/// `index` (int64, broadcastable to `shape[1..]`): U(0, 1) from 24 bits of a hash of the
/// three, compared with `p`.
fn keyed_uniform(keys: &Tensor, site: i64, index: &Tensor, shape: &[i64]) -> Tensor {
    let mut row_shape = vec![shape[0]];
    row_shape.extend(std::iter::repeat_n(1, shape.len() - 1));
    let row = mix32(&keys.bitwise_xor((site * SPREAD) & M32)).view(row_shape.as_slice());
    // Numbers past 2^31 wrap (aliasing only beyond any window this code is used with).
    let element = (index.bitwise_and(0x7FFF_FFFF) * SPREAD).bitwise_and(M32);
    let h = mix32(&element.bitwise_xor_tensor(&row));
    h.bitwise_right_shift_tensor_scalar(8).to_kind(Kind::Float) * (1.0 / (1u64 << 24) as f64)
}

/// Element numbers of attention weights `[B, heads, lq, lk]` for [`Masks::Keyed`]: (h * S + q) * S + k
/// with S = [`KEYED_SLOTS`].
fn attention_index(heads: i64, lq: i64, lk: i64, device: tch::Device) -> Tensor {
    let opts = (Kind::Int64, device);
    (Tensor::arange(heads, opts).view([heads, 1, 1]) * KEYED_SLOTS
        + Tensor::arange(lq, opts).view([1, lq, 1]))
        * KEYED_SLOTS
        + Tensor::arange(lk, opts).view([1, 1, lk])
}

/// Element numbers of token rows `[B, L, W]` for [`Masks::Keyed`]: slot * W + column.
fn token_index(l: i64, w: i64, device: tch::Device) -> Tensor {
    let opts = (Kind::Int64, device);
    Tensor::arange(l, opts).view([l, 1]) * w + Tensor::arange(w, opts).view([1, w])
}

/// Inverted dropout as `torch.nn.functional.dropout`: zero each value with probability `p` and
/// scale the rest by 1 / (1 - p), the mask drawn as `masks` says (`site` and `index`, the elements'
/// numbers, serve [`Masks::Keyed`]). A uniform draw compared with `p` is about twice as fast on the
/// CPU as libtorch's Bernoulli sampling, and dropout is a quarter of a training step here. The
/// draw is f32 whatever the kind of `x` (libtorch draws bf16 several times slower).
pub fn dropout(x: &Tensor, p: f64, masks: Masks, site: i64, index: &Tensor) -> Tensor {
    let u = match masks {
        _ if p == 0.0 => return x.shallow_clone(),
        Masks::Off => return x.shallow_clone(),
        Masks::Drawn => Tensor::rand(x.size(), (Kind::Float, x.device())),
        Masks::Keyed(keys) => keyed_uniform(keys, site, index, &x.size()),
    };
    x * u.ge(p) * (1.0 / (1.0 - p))
}

/// [`dropout`] of token rows `[B, L, W]`.
fn dropout_tokens(x: &Tensor, p: f64, masks: Masks, site: i64) -> Tensor {
    if !masks.is_on() || p == 0.0 {
        return x.shallow_clone();
    }
    let size = x.size();
    dropout(x, p, masks, site, &token_index(size[1], size[2], x.device()))
}

fn layer_norm(p: nn::Path, d: i64) -> nn::LayerNorm {
    let config = nn::LayerNormConfig { eps: LAYER_NORM_EPS, ..Default::default() };
    nn::layer_norm(p, vec![d], config)
}

fn feed_forward(
    x: &Tensor,
    linear1: &nn::Linear,
    linear2: &nn::Linear,
    p: f64,
    masks: Masks,
    site: i64,
) -> Tensor {
    linear(linear2, &dropout_tokens(&linear(linear1, x).relu(), p, masks, site))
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

    /// Sites `site..site + 4` of [`Masks::Keyed`] masks: attention weights, its residual, the
    /// feed-forward layer, its residual.
    fn forward(
        &self,
        x: &Tensor,
        qkv: Option<&Tensor>,
        pad: Option<&Tensor>,
        masks: Masks,
        site: i64,
    ) -> Tensor {
        let source = qkv.map_or(Source::Query, Source::Packed);
        let (a, _) = self.self_attn.forward(x, source, pad, masks, site, false);
        let x = norm(&self.norm1, &(x + dropout_tokens(&a, self.dropout, masks, site + 1)));
        let f = feed_forward(&x, &self.linear1, &self.linear2, self.dropout, masks, site + 2);
        norm(&self.norm2, &(&x + dropout_tokens(&f, self.dropout, masks, site + 3)))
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

    /// Sites `site..site + 6` of [`Masks::Keyed`] masks: self-attention weights, its residual,
    /// source-attention weights, its residual, the feed-forward layer, its residual.
    fn forward(
        &self,
        x: &Tensor,
        memory: &Tensor,
        memory_pad: Option<&Tensor>,
        masks: Masks,
        site: i64,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (a, _) = self.self_attn.forward(x, Source::Query, None, masks, site, false);
        let x = norm(&self.norm1, &(x + dropout_tokens(&a, self.dropout, masks, site + 1)));
        let (c, weights) = self.multihead_attn.forward(
            &x,
            Source::Memory(memory),
            memory_pad,
            masks,
            site + 2,
            need_weights,
        );
        let x = norm(&self.norm2, &(&x + dropout_tokens(&c, self.dropout, masks, site + 3)));
        let f = feed_forward(&x, &self.linear1, &self.linear2, self.dropout, masks, site + 4);
        (norm(&self.norm3, &(&x + dropout_tokens(&f, self.dropout, masks, site + 5))), weights)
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
    /// packed projection of `src` (bias included), computed by the caller from cached parts. `masks` draws
    /// the dropout of every layer (site 8 i + 0..4 in encoder layer i, 8 (E + j) + 0..6 in decoder
    /// layer j, E the encoder layers).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        src: &Tensor,
        first_qkv: Option<&Tensor>,
        src_pad: &Tensor,
        tgt: &Tensor,
        masks: Masks,
        need_weights: bool,
    ) -> (Tensor, Option<Tensor>) {
        let (b, t) = (src_pad.size()[0], src_pad.size()[1]);
        let additive = Tensor::zeros([b, 1, 1, t], (src.kind(), src.device()))
            .masked_fill(&src_pad.view([b, 1, 1, t]), f64::NEG_INFINITY);
        let mut memory = src.shallow_clone();
        for (i, layer) in self.encoder.iter().enumerate() {
            let qkv = if i == 0 { first_qkv } else { None };
            memory = layer.forward(&memory, qkv, Some(&additive), masks, 8 * i as i64);
        }
        let memory = norm(&self.encoder_norm, &memory);
        let mut x = tgt.shallow_clone();
        let mut weights = None;
        let e = self.encoder.len();
        for (j, layer) in self.decoder.iter().enumerate() {
            let (y, w) = layer.forward(&x, &memory, Some(&additive), masks, 8 * (e + j) as i64, need_weights);
            x = y;
            weights = w;
        }
        (norm(&self.decoder_norm, &x), weights)
    }
}
