//! Turns validated wire rollouts into the tensors of one update: the model's `RolloutBatch` and the
//! per-step `[R, n]` tensors of the loss.
//!
//! The wire carries only the real prefix frames of an episode (`context` <= T - 1); the model wants
//! exactly `Model::context_len` of them, so a shorter prefix is left-padded with zeros and the episode
//! start is flagged at the first real frame (the model never lets a step see frames before its episode
//! start). A rollout whose prefix is short without starting its episode was made by an actor with a
//! smaller memory than the learner's model: that is a config mismatch, reported, not papered over.
//! Rollouts are shorter than `max_t` when their episode ended; a batch pads them at the end to its
//! longest rollout, with a step mask that keeps the padding out of the loss, so one batch is one model
//! call (a group per length cost up to `max_t` forward and backward passes per update). Padding at the end
//! changes nothing for the real steps: every network reads only a step's own and earlier frames.

use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::model::{dropout_key, RolloutBatch};
use omt_common::wire::Rollout;
use tch::{Device, Kind, Tensor};

use crate::train::a3c::step_flags;

/// A rollout does not fit the learner's model.
#[derive(Debug, thiserror::Error)]
pub enum BatchError {
    /// Scene features of another width.
    #[error("rollout of actor {actor} has scene features of {got} values, the model takes {want} (fix: run actors and the learner on datasets built with the same encoder)")]
    FeatureDim {
        /// The sender.
        actor: u32,
        /// Its F.
        got: usize,
        /// The model's F.
        want: usize,
    },
    /// A memory prefix shorter than the model's window although the episode began earlier.
    #[error("rollout of actor {actor} carries {got} context frames without its episode start, the model needs {want} (fix: give actors and the learner the same [model] memory)")]
    ShortContext {
        /// The sender.
        actor: u32,
        /// Prefix frames carried.
        got: usize,
        /// Prefix frames the model needs.
        want: usize,
    },
    /// Recurrent state missing or of another shape.
    #[error("rollout of actor {actor}: {detail} (fix: give actors and the learner the same [model] config)")]
    Recurrent {
        /// The sender.
        actor: u32,
        /// What is wrong.
        detail: String,
    },
    /// An empty batch.
    #[error("no rollouts to batch")]
    Empty,
}

/// R rollouts padded to n steps, ready for `Model::learn_forward` and the loss.
pub struct Batch {
    /// The model's input (S = context_len + n + 1 frames per rollout).
    pub input: RolloutBatch,
    /// Actions `[R, n]` i64.
    pub actions: Tensor,
    /// Behaviour log-probabilities `[R, n]`.
    pub behaviour_logp: Tensor,
    /// Rewards `[R, n]`, clipped to [-1, 1] when asked.
    pub rewards: Tensor,
    /// gamma, or 0 after termination, `[R, n]`.
    pub discounts: Tensor,
    /// 1 where the next step continues the episode, `[R, n]` (0 at each rollout's last real step).
    pub cont: Tensor,
    /// 1 on real steps, 0 on padding, `[R, n]`.
    pub mask: Tensor,
    /// Steps per row: the longest rollout's.
    pub steps: usize,
    /// Real steps in all rows.
    pub real_steps: usize,
    /// Rollouts.
    pub rollouts: usize,
}

/// Recurrent state convention on the wire: shape `[2, layers, hidden]`, h then c.
fn recurrent(rollouts: &[Rollout], shape: [i64; 3], device: Device) -> Result<(Tensor, Tensor), BatchError> {
    let [layers, _, hidden] = shape;
    let (mut hs, mut cs) = (Vec::new(), Vec::new());
    for r in rollouts {
        let want = vec![2, layers as u32, hidden as u32];
        let Some(state) = &r.recurrent else {
            return Err(BatchError::Recurrent { actor: r.actor, detail: "no recurrent state".into() });
        };
        if state.shape != want {
            return Err(BatchError::Recurrent {
                actor: r.actor,
                detail: format!("recurrent state of shape {:?}, expected {want:?}", state.shape),
            });
        }
        let t = Tensor::from_slice(&state.data).view([2, layers, 1, hidden]);
        hs.push(t.get(0));
        cs.push(t.get(1));
    }
    Ok((Tensor::cat(&hs, 1).to_device(device), Tensor::cat(&cs, 1).to_device(device)))
}

/// The dropout key of every output position (`n` steps and the bootstrap per rollout, row-major) when
/// some rollout carries its steps' keys: those keys at its steps; elsewhere (the bootstrap, padding, a
/// rollout without keys) keys of a hash of its actor, environment, version and position, as good as
/// fresh masks: only the actions taken need the actor's.
fn batch_keys(rollouts: &[Rollout], n: usize) -> Option<Vec<u32>> {
    if rollouts.iter().all(|r| r.dropout_keys.is_none()) {
        return None;
    }
    let mut keys = Vec::with_capacity(rollouts.len() * (n + 1));
    for r in rollouts {
        let seed = (u64::from(r.actor) << 32 | u64::from(r.env)) ^ r.policy_version.rotate_left(17);
        let own = r.dropout_keys.as_deref().unwrap_or(&[]);
        keys.extend((0..=n).map(|j| own.get(j).copied().unwrap_or_else(|| dropout_key(seed, j as u64))));
    }
    Some(keys)
}

/// Builds one [`Batch`], padding shorter rollouts to the longest. `context_len` and `feature_dim` are
/// the model's; `lstm_shape` is `Some([layers, _, hidden])` for recurrent models.
pub fn build(
    rollouts: &[Rollout],
    context_len: usize,
    feature_dim: usize,
    lstm_shape: Option<[i64; 3]>,
    gamma: f64,
    clip_rewards: bool,
    device: Device,
) -> Result<Batch, BatchError> {
    let n = rollouts.iter().map(|r| r.steps.len()).max().ok_or(BatchError::Empty)?;
    let s = context_len + n + 1;
    let r = rollouts.len();
    let mut frames = Frames::new(r, s, feature_dim);
    let mut steps = StepRows::default();
    let mut real_steps = 0;
    let mut lengths = Vec::with_capacity(r);
    for (i, ro) in rollouts.iter().enumerate() {
        if ro.feature_dim as usize != feature_dim {
            return Err(BatchError::FeatureDim {
                actor: ro.actor,
                got: ro.feature_dim as usize,
                want: feature_dim,
            });
        }
        let c = ro.context as usize;
        if c < context_len && !ro.starts_episode {
            return Err(BatchError::ShortContext { actor: ro.actor, got: c, want: context_len });
        }
        frames.write(i, ro, context_len);
        steps.push(ro, n, gamma, clip_rewards);
        real_steps += ro.steps.len();
        lengths.push(ro.steps.len());
    }
    let (ri, si, ni) = (r as i64, s as i64, n as i64);
    let dropout_keys = batch_keys(rollouts, n);
    let lstm_state = lstm_shape.map(|shape| recurrent(rollouts, shape, device)).transpose()?;
    let rn = |v: &[f32]| Tensor::from_slice(v).view([ri, ni]).to_device(device);
    Ok(Batch {
        input: RolloutBatch {
            features: Tensor::from_slice(&frames.features)
                .view([ri, si, feature_dim as i64])
                .to_device(device),
            grids: Tensor::from_slice(&frames.grids).view([ri, si, 16, 16]).to_device(device),
            targets: Tensor::from_slice(&frames.targets).view([ri, si, WORD_DIM as i64]).to_device(device),
            episode_start: frames.episode_start,
            context: context_len,
            lstm_state,
            lengths: Some(lengths),
            dropout_keys,
        },
        actions: Tensor::from_slice(&steps.actions).view([ri, ni]).to_kind(Kind::Int64).to_device(device),
        behaviour_logp: rn(&steps.logp),
        rewards: rn(&steps.rewards),
        discounts: rn(&steps.discounts),
        cont: rn(&steps.cont),
        mask: rn(&steps.mask),
        steps: n,
        real_steps,
        rollouts: r,
    })
}

/// The frames of a batch, `[R, S]` rows of features, grids and targets, and the episode starts.
struct Frames {
    /// Frames per rollout S: the context, the longest rollout's steps and the bootstrap frame.
    s: usize,
    feature_dim: usize,
    features: Vec<f32>,
    grids: Vec<f32>,
    targets: Vec<f32>,
    episode_start: Vec<bool>,
}

impl Frames {
    fn new(r: usize, s: usize, feature_dim: usize) -> Frames {
        Frames {
            s,
            feature_dim,
            features: vec![0f32; r * s * feature_dim],
            grids: vec![0f32; r * s * GRID_CELLS],
            targets: vec![0f32; r * s * WORD_DIM],
            episode_start: vec![false; r * s],
        }
    }

    /// Writes rollout `ro` into row `i`: the newest `context_len` of its prefix frames (zero frames
    /// in front when it has fewer), its steps' frames, its target on every frame.
    fn write(&mut self, i: usize, ro: &Rollout, context_len: usize) {
        let (s, fd) = (self.s, self.feature_dim);
        let c = ro.context as usize;
        let skip = c.saturating_sub(context_len);
        let pad = context_len.saturating_sub(c);
        let used = ro.expected_frames() - skip;
        let f = ro.features.to_f32();
        let g = ro.grids.to_f32();
        let row = i * s + pad;
        self.features[row * fd..(row + used) * fd].copy_from_slice(&f[skip * fd..]);
        self.grids[row * GRID_CELLS..(row + used) * GRID_CELLS].copy_from_slice(&g[skip * GRID_CELLS..]);
        for j in 0..s {
            self.targets[(i * s + j) * WORD_DIM..(i * s + j + 1) * WORD_DIM].copy_from_slice(&ro.target.word);
        }
        if ro.starts_episode && skip == 0 {
            self.episode_start[row] = true;
        }
    }
}

/// The per-step rows of a batch, `[R, N]` each, padded with zeros past each rollout's steps.
#[derive(Default)]
struct StepRows {
    actions: Vec<i64>,
    logp: Vec<f32>,
    rewards: Vec<f32>,
    discounts: Vec<f32>,
    cont: Vec<f32>,
    mask: Vec<f32>,
}

impl StepRows {
    /// Appends the `n` step rows of rollout `ro` (rewards clipped to [-1, 1] with `clip_rewards`).
    fn push(&mut self, ro: &Rollout, n: usize, gamma: f64, clip_rewards: bool) {
        self.actions.extend(ro.steps.actions.iter().map(|&a| a as i64));
        self.logp.extend_from_slice(&ro.steps.behaviour_logp);
        self.rewards
            .extend(ro.steps.rewards.iter().map(|&x| if clip_rewards { x.clamp(-1.0, 1.0) } else { x }));
        let (d, k) = step_flags(&ro.steps.terminated, &ro.steps.truncated, gamma);
        self.discounts.extend(d);
        self.cont.extend(k);
        // Padding: zero discount and cont keep the return recursions from reading past the last real
        // step; the mask keeps the padded steps out of the loss.
        let len = ro.steps.len();
        self.mask.extend((0..n).map(|t| if t < len { 1f32 } else { 0.0 }));
        let fill = n - len;
        self.actions.extend(std::iter::repeat_n(0i64, fill));
        for v in [&mut self.logp, &mut self.rewards, &mut self.discounts, &mut self.cont] {
            v.extend(std::iter::repeat_n(0f32, fill));
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use omt_common::wire::{EpisodeSummary, Floats, Steps, StoredPrecision, Target};

    /// A rollout whose frame j has every feature equal to `base + j` (so positions can be read back).
    pub(crate) fn rollout(n: usize, context: usize, starts: bool, terminated: bool, base: f32) -> Rollout {
        let frames = context + n + 1;
        let f = 4;
        let features: Vec<f32> = (0..frames).flat_map(|j| vec![base + j as f32; f]).collect();
        let mut term = vec![false; n];
        term[n - 1] = terminated;
        Rollout {
            actor: 1,
            process: 0,
            seq: 0,
            env: 0,
            policy_epoch: 0,
            policy_version: 0,
            feature_dim: f as u32,
            context: context as u32,
            starts_episode: starts,
            features: Floats::from_f32(&features, StoredPrecision::F32),
            grids: Floats::from_f32(&vec![0.5; frames * GRID_CELLS], StoredPrecision::F32),
            steps: Steps {
                actions: (0..n as u8).collect(),
                behaviour_logp: vec![-2.0; n],
                rewards: vec![3.0; n],
                terminated: term,
                truncated: vec![false; n],
            },
            target: Target { object: 14, word: vec![0.05; WORD_DIM] },
            recurrent: None,
            dropout_keys: None,
            episode: terminated.then(|| EpisodeSummary {
                scene: "FloorPlan1".into(),
                target: 14,
                episode_return: 1.0,
                length: 9,
                success: false,
                spl: 0.0,
            }),
        }
    }

    #[test]
    fn short_prefixes_are_left_padded_and_flagged() {
        // Model context 3; rollout A has a full prefix, B began its episode one frame before step 0.
        let a = rollout(2, 3, false, false, 100.0);
        let b = rollout(2, 1, true, true, 200.0);
        let batch = build(&[a, b], 3, 4, None, 0.7, true, Device::Cpu).unwrap();
        let feats = &batch.input.features;
        assert_eq!(feats.size(), [2, 6, 4]);
        let col = |i: i64| Vec::<f32>::try_from(feats.get(i).select(1, 0)).unwrap();
        assert_eq!(col(0), [100.0, 101.0, 102.0, 103.0, 104.0, 105.0]);
        assert_eq!(col(1), [0.0, 0.0, 200.0, 201.0, 202.0, 203.0]);
        assert_eq!(
            batch.input.episode_start,
            [false, false, false, false, false, false, false, false, true, false, false, false]
        );
        // Rewards clipped, termination zeroes the last discount of B, cont is 0 at each last step.
        assert_eq!(Vec::<f32>::try_from(batch.rewards.flatten(0, -1)).unwrap(), [1.0; 4]);
        assert_eq!(Vec::<f32>::try_from(batch.discounts.flatten(0, -1)).unwrap(), [0.7, 0.7, 0.7, 0.0]);
        assert_eq!(Vec::<f32>::try_from(batch.cont.flatten(0, -1)).unwrap(), [1.0, 0.0, 1.0, 0.0]);
        assert_eq!(Vec::<i64>::try_from(batch.actions.flatten(0, -1)).unwrap(), [0, 1, 0, 1]);
    }

    #[test]
    fn longer_prefixes_keep_the_newest_frames() {
        let a = rollout(1, 5, true, false, 0.0);
        let batch = build(&[a], 2, 4, None, 0.7, false, Device::Cpu).unwrap();
        let col = Vec::<f32>::try_from(batch.input.features.get(0).select(1, 0)).unwrap();
        assert_eq!(col, [3.0, 4.0, 5.0, 6.0]);
        // The episode began before the kept frames, so no start flag.
        assert!(batch.input.episode_start.iter().all(|&s| !s));
        assert_eq!(Vec::<f32>::try_from(batch.rewards.flatten(0, -1)).unwrap(), [3.0]);
    }

    #[test]
    fn mismatches_are_reported() {
        let short = rollout(2, 1, false, false, 0.0);
        assert!(matches!(
            build(&[short], 3, 4, None, 0.7, true, Device::Cpu),
            Err(BatchError::ShortContext { got: 1, want: 3, .. })
        ));
        let a = rollout(2, 3, false, false, 0.0);
        let e = build(&[a], 3, 8, None, 0.7, true, Device::Cpu).err().unwrap();
        assert!(e.to_string().contains("same encoder"), "{e}");
        let a = rollout(2, 3, false, false, 0.0);
        assert!(matches!(
            build(&[a], 3, 4, Some([3, 1, 8]), 0.7, true, Device::Cpu),
            Err(BatchError::Recurrent { .. })
        ));
        assert!(matches!(build(&[], 3, 4, None, 0.7, true, Device::Cpu), Err(BatchError::Empty)));
    }

    #[test]
    fn shorter_rollouts_are_padded_at_the_end_and_masked() {
        // Context 1; A has 3 steps, B 1 step that terminates (its bootstrap frame follows it).
        let a = rollout(3, 1, false, false, 10.0);
        let b = rollout(1, 1, false, true, 20.0);
        let batch = build(&[a, b], 1, 4, None, 0.5, false, Device::Cpu).unwrap();
        assert_eq!((batch.steps, batch.real_steps, batch.rollouts), (3, 4, 2));
        let col = |i: i64| Vec::<f32>::try_from(batch.input.features.get(i).select(1, 0)).unwrap();
        assert_eq!(col(0), [10.0, 11.0, 12.0, 13.0, 14.0]);
        assert_eq!(col(1), [20.0, 21.0, 22.0, 0.0, 0.0]);
        let flat = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
        assert_eq!(flat(&batch.mask), [1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        assert_eq!(flat(&batch.rewards), [3.0, 3.0, 3.0, 3.0, 0.0, 0.0]);
        assert_eq!(flat(&batch.discounts), [0.5, 0.5, 0.5, 0.0, 0.0, 0.0]);
        assert_eq!(flat(&batch.cont), [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(Vec::<i64>::try_from(batch.actions.flatten(0, -1)).unwrap(), [0, 1, 2, 0, 0, 0]);
    }
}
