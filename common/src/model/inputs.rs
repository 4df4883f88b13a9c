//! What the dispatch in `mod.rs` hands a network's forward pass: one step's observations for acting
//! ([`ActInputs`]), a rollout batch prepared for learning ([`LearnInputs`]), and what the pass reads of
//! the model around the network ([`Pass`]), with the small tensor functions they share. Each network's
//! file (`omt.rs`, `baseline.rs`) takes these, so that a network and its forward stay together.

use std::sync::Mutex;

use tch::{Device, Kind, Tensor};

use super::precision::to;
use super::window::{Widths, WindowPlan};
use super::{ModelError, Observations, RolloutBatch};
use crate::dims::shape::{GRID_SIDE, WORD_DIM};

/// One step's observations for [`Model::act`](super::Model::act), with the inputs in the computation's kind.
pub(super) struct ActInputs<'a> {
    pub(super) obs: &'a Observations<'a>,
    /// Environments K.
    pub(super) envs: i64,
    pub(super) features: &'a Tensor,
    pub(super) grids: &'a Tensor,
    pub(super) targets: &'a Tensor,
    pub(super) kind: Kind,
}

/// A rollout batch prepared for [`Model::learn_forward`](super::Model::learn_forward): its inputs in the
/// computation's kind and the output positions computed.
pub(super) struct LearnInputs<'a> {
    pub(super) batch: &'a RolloutBatch,
    /// Rollouts R, steps S (context included), context steps C, output positions per rollout S - C.
    pub(super) r: i64,
    pub(super) s: i64,
    pub(super) c: i64,
    pub(super) outputs: i64,
    pub(super) kind: Kind,
    pub(super) device: Device,
    /// Features `[R, S, F]` and grids `[R, S, 16, 16]`, in `kind`.
    pub(super) features: Tensor,
    pub(super) grids: Tensor,
    /// The same, one row per step: `[R * S, F]` and `[R * S, 16, 16]`.
    pub(super) flat_f: Tensor,
    pub(super) flat_g: Tensor,
    /// The positions computed (`None`: all R x (S - C)), and as an index tensor.
    pub(super) positions: Option<Vec<i64>>,
    pub(super) sel: Option<Tensor>,
}

impl LearnInputs<'_> {
    /// `t` of the output positions, `[R * (S - C), ...]`, cut to the computed ones.
    pub(super) fn pick(&self, t: Tensor) -> Tensor {
        match &self.sel {
            Some(sel) => t.index_select(0, sel),
            None => t,
        }
    }

    /// The features of the computed positions.
    pub(super) fn out_f(&self, feature_dim: i64) -> Tensor {
        let b = self.r * self.outputs;
        self.pick(self.features.narrow(1, self.c, self.outputs).reshape([b, feature_dim]))
    }

    /// The grids of the computed positions.
    pub(super) fn out_g(&self) -> Tensor {
        let b = self.r * self.outputs;
        self.pick(self.grids.narrow(1, self.c, self.outputs).reshape([b, GRID_SIDE, GRID_SIDE]))
    }

    /// The target word vectors of the computed positions, in the computation's kind.
    pub(super) fn out_t(&self) -> Tensor {
        let b = self.r * self.outputs;
        self.pick(to(&self.batch.targets.narrow(1, self.c, self.outputs), self.kind).reshape([b, WORD_DIM]))
    }
}

/// What a network's forward pass reads of the [`Model`](super::Model) around it: the weights version
/// an actor's slot cache is valid for, whether windows are trimmed
/// ([`Model::set_window_trimming`](super::Model::set_window_trimming)), the device, the feature size
/// F, the slots of a window, and where the widths of the windows computed are recorded
/// ([`Model::last_window_widths`](super::Model::last_window_widths)).
pub(super) struct Pass<'a> {
    pub(super) version: u64,
    pub(super) trim: bool,
    pub(super) device: Device,
    pub(super) feature_dim: i64,
    pub(super) window_len: usize,
    pub(super) widths: &'a Mutex<Vec<usize>>,
}

impl Pass<'_> {
    /// Records the slots per window of each group of windows this pass computed.
    pub(super) fn record_widths(&self, widths: Vec<usize>) {
        if let Ok(mut w) = self.widths.lock() {
            *w = widths;
        }
    }

    /// The windows of the computed positions of `inputs`, `t` slots long, cut as `widths` says.
    pub(super) fn window_plan(&self, inputs: &LearnInputs, t: usize, widths: Widths) -> WindowPlan {
        let all: Vec<i64>;
        let computed = match &inputs.positions {
            Some(p) => p.as_slice(),
            None => {
                all = (0..inputs.r * inputs.outputs).collect();
                &all
            }
        };
        let batch = inputs.batch;
        let plan =
            WindowPlan::new(&batch.episode_start, inputs.s as usize, batch.context, t, computed, widths);
        self.record_widths(plan.groups.iter().map(|g| g.width).collect());
        plan
    }
}

/// An error naming `input` unless `t` is f32 of shape `expected`.
pub(super) fn check(input: &str, t: &Tensor, expected: &[i64]) -> Result<(), ModelError> {
    if t.size() != expected {
        return Err(ModelError::Input {
            input: input.into(),
            reason: format!("has shape {:?}, expected {expected:?}", t.size()),
        });
    }
    if t.kind() != Kind::Float {
        return Err(ModelError::Input {
            input: input.into(),
            reason: format!("is {:?}, expected f32", t.kind()),
        });
    }
    Ok(())
}

/// `1.0` for environments that continue, `0.0` for those whose episode starts: `[K]`.
pub(super) fn keep_mask(starts: &[bool], device: Device) -> Tensor {
    let keep: Vec<f32> = starts.iter().map(|&s| if s { 0.0 } else { 1.0 }).collect();
    Tensor::from_slice(&keep).to_device(device)
}

/// `[values.len()]` int64 on `device`.
pub(super) fn ints(values: &[i64], device: Device) -> Tensor {
    Tensor::from_slice(values).to_device(device)
}

/// `[values.len()]` bool on `device`.
pub(super) fn bools(values: &[bool], device: Device) -> Tensor {
    Tensor::from_slice(values).to_device(device)
}
