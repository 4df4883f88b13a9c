//! Cuts one environment's stream of steps into wire [`Rollout`]s.
//!
//! A rollout closes after `max_t` steps, when its episode ends (as in the reference A3C), or when the
//! acting weights change (so each rollout has one behaviour policy version, which the policy-lag check
//! and V-trace rely on). Each rollout carries the memory prefix its first step needs: the up to
//! `context` (= the model's `context_len`, T - 1 for OMT) earlier frames of the same episode, so the
//! learner rebuilds every memory window without any state per actor.

use std::collections::VecDeque;

use omt_common::wire::{EpisodeSummary, Floats, RecurrentState, Rollout, Steps, StoredPrecision, Target};

/// One observation: scene feature `[F]` and object context grid `[256]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Scene feature.
    pub feature: Vec<f32>,
    /// Object context grid, row-major `[y][x]`.
    pub grid: Vec<f32>,
}

/// What happened in one step, as the builder needs it.
#[derive(Clone, Debug)]
pub struct StepRecord {
    /// Action index taken.
    pub action: u8,
    /// Its log-probability under the acting weights.
    pub behaviour_logp: f32,
    /// Reward received.
    pub reward: f32,
    /// Done chosen: the episode ended for good.
    pub terminated: bool,
    /// Step cap reached.
    pub truncated: bool,
    /// Epoch of the weights that chose the action.
    pub policy_epoch: u64,
    /// Version of the weights that chose the action.
    pub policy_version: u64,
    /// Recurrent state before this step (recurrent models only; used when the step opens a rollout).
    pub recurrent_before: Option<RecurrentState>,
    /// The dropout key the step acted with (`Observations::dropout_keys`), if it had one.
    pub dropout_key: Option<u32>,
    /// The episode's summary, when this step ends it.
    pub episode: Option<EpisodeSummary>,
    /// The observation after the step.
    pub next: Frame,
}

/// Builds the rollouts of one environment.
pub struct RolloutBuilder {
    actor: u32,
    env: u32,
    max_t: usize,
    context: usize,
    precision: StoredPrecision,
    /// Frames of the current episode before the open rollout's first step (at most `context`).
    history: VecDeque<Frame>,
    /// Whether `history` reaches back to the episode's first frame.
    history_from_start: bool,
    /// Frames acted on in the open rollout.
    frames: Vec<Frame>,
    /// The frame the next step acts on.
    current: Option<Frame>,
    target: Option<Target>,
    steps: Steps,
    policy: (u64, u64),
    recurrent: Option<RecurrentState>,
    /// The open rollout's steps' dropout keys.
    keys: Vec<Option<u32>>,
}

impl RolloutBuilder {
    /// A builder for environment `env` of actor `actor`: rollouts of at most `max_t` steps, memory prefixes
    /// of at most `context` frames, observations in `precision`.
    pub fn new(
        actor: u32,
        env: u32,
        max_t: usize,
        context: usize,
        precision: StoredPrecision,
    ) -> RolloutBuilder {
        RolloutBuilder {
            actor,
            env,
            max_t: max_t.max(1),
            context,
            precision,
            history: VecDeque::new(),
            history_from_start: true,
            frames: Vec::new(),
            current: None,
            target: None,
            steps: Steps::default(),
            policy: (0, 0),
            recurrent: None,
            keys: Vec::new(),
        }
    }

    /// Starts an episode with its target and first observation; an open rollout of a previous episode
    /// (cut short by a reset without an end step) is dropped.
    pub fn begin_episode(&mut self, target: Target, first: Frame) {
        self.history.clear();
        self.history_from_start = true;
        self.frames.clear();
        self.steps = Steps::default();
        self.recurrent = None;
        self.keys.clear();
        self.target = Some(target);
        self.current = Some(first);
    }

    /// Records one step; returns the rollouts it closes (none, one, or two when a weight change cut the
    /// open rollout before this step). Steps before [`RolloutBuilder::begin_episode`] are ignored.
    pub fn step(&mut self, record: StepRecord) -> Vec<Rollout> {
        let mut out = Vec::new();
        if self.current.is_none() || self.target.is_none() {
            return out;
        }
        if !self.steps.is_empty() && (record.policy_epoch, record.policy_version) != self.policy {
            if let Some(r) = self.close() {
                out.push(r);
            }
        }
        if self.steps.is_empty() {
            self.policy = (record.policy_epoch, record.policy_version);
            self.recurrent = record.recurrent_before.clone();
        }
        let Some(acted) = self.current.replace(record.next) else { return out };
        self.frames.push(acted);
        self.steps.actions.push(record.action);
        self.steps.behaviour_logp.push(record.behaviour_logp);
        self.steps.rewards.push(record.reward);
        self.steps.terminated.push(record.terminated);
        self.steps.truncated.push(record.truncated);
        self.keys.push(record.dropout_key);
        let ends = record.terminated || record.truncated;
        if ends || self.steps.len() >= self.max_t {
            let episode = if ends { record.episode } else { None };
            if let Some(mut r) = self.close() {
                r.episode = episode;
                out.push(r);
            }
            if ends {
                // The next step needs `begin_episode` with the new episode's target and first frame.
                self.current = None;
                self.target = None;
            }
        }
        out
    }

    /// Closes the open rollout (successor = the current frame) and moves its frames into the history.
    fn close(&mut self) -> Option<Rollout> {
        let target = self.target.clone()?;
        let successor = self.current.clone()?;
        if self.steps.is_empty() {
            return None;
        }
        let context = self.history.len();
        let all: Vec<&Frame> =
            self.history.iter().chain(&self.frames).chain(std::iter::once(&successor)).collect();
        let features: Vec<f32> = all.iter().flat_map(|f| f.feature.iter().copied()).collect();
        let grids: Vec<f32> = all.iter().flat_map(|f| f.grid.iter().copied()).collect();
        let rollout = Rollout {
            actor: self.actor,
            // Stamped by the worker as it publishes.
            process: 0,
            seq: 0,
            env: self.env,
            policy_epoch: self.policy.0,
            policy_version: self.policy.1,
            feature_dim: successor.feature.len() as u32,
            context: context as u32,
            starts_episode: self.history_from_start,
            features: Floats::from_f32(&features, self.precision),
            grids: Floats::from_f32(&grids, self.precision),
            steps: std::mem::take(&mut self.steps),
            target,
            recurrent: self.recurrent.take(),
            episode: None,
            // All the steps' keys, or none (a step without one drew fresh masks).
            dropout_keys: std::mem::take(&mut self.keys).into_iter().collect(),
        };
        for f in self.frames.drain(..) {
            self.history.push_back(f);
            if self.history.len() > self.context {
                self.history.pop_front();
                self.history_from_start = false;
            }
        }
        Some(rollout)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::dims::{GRID_CELLS, WORD_DIM};
    use omt_common::wire::{Codec, Limits};

    fn frame(i: usize) -> Frame {
        Frame { feature: vec![i as f32; 2], grid: vec![0.0; GRID_CELLS] }
    }

    fn target() -> Target {
        Target { object: 14, word: vec![0.1; WORD_DIM] }
    }

    fn record(i: usize, version: u64, end: bool) -> StepRecord {
        StepRecord {
            action: (i % 9) as u8,
            behaviour_logp: -2.0,
            reward: -0.01,
            terminated: end,
            truncated: false,
            policy_epoch: 1,
            policy_version: version,
            recurrent_before: None,
            dropout_key: Some(1000 + i as u32),
            episode: end.then(|| EpisodeSummary {
                scene: "FloorPlan1".into(),
                target: 14,
                episode_return: -0.12,
                length: (i + 1) as u32,
                success: false,
                spl: 0.0,
            }),
            next: frame(i + 1),
        }
    }

    fn first_features(r: &Rollout) -> Vec<f32> {
        r.features.to_f32().iter().step_by(2).copied().collect()
    }

    #[test]
    fn an_episode_becomes_rollouts_with_their_memory_prefix() {
        let codec = Codec::new("r", Limits::default()).unwrap();
        let mut b = RolloutBuilder::new(0, 1, 5, 3, StoredPrecision::F32);
        b.begin_episode(target(), frame(0));
        let mut out = Vec::new();
        for i in 0..12 {
            out.extend(b.step(record(i, 7, i == 11)));
        }
        assert_eq!(out.len(), 3);
        for r in &out {
            codec.encode(r).expect("every rollout is valid");
        }
        // Frames 0-4 acted, successor 5; then prefix 2-4, frames 5-9, successor 10; then prefix 7-9.
        assert_eq!((out[0].context, out[0].starts_episode), (0, true));
        assert_eq!(first_features(&out[0]), [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!((out[1].context, out[1].starts_episode), (3, false));
        assert_eq!(first_features(&out[1]), [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0]);
        assert_eq!(first_features(&out[2]), [7.0, 8.0, 9.0, 10.0, 11.0, 12.0]);
        assert_eq!(out[2].steps.len(), 2);
        assert!(out[2].ends_episode() && out[2].episode.is_some());
        // Each rollout carries its steps' dropout keys, in step order.
        assert_eq!(out[1].dropout_keys, Some((1005..1010).collect::<Vec<u32>>()));
        assert_eq!(out[2].dropout_keys, Some(vec![1010, 1011]));
        // After the end the builder waits for the next episode.
        assert!(b.step(record(12, 7, false)).is_empty());
        b.begin_episode(target(), frame(100));
        let r = b.step(record(100, 7, true));
        assert_eq!((r[0].context, r[0].starts_episode), (0, true));
    }

    #[test]
    fn a_weight_change_cuts_the_rollout() {
        let mut b = RolloutBuilder::new(0, 0, 5, 3, StoredPrecision::F16);
        b.begin_episode(target(), frame(0));
        let mut out = Vec::new();
        for i in 0..2 {
            out.extend(b.step(record(i, 1, false)));
        }
        out.extend(b.step(record(2, 2, false)));
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].policy_version, out[0].steps.len()), (1, 2));
        // The cut rollout's successor is the frame the new version acts on.
        assert_eq!(first_features(&out[0]), [0.0, 1.0, 2.0]);
        for i in 3..7 {
            out.extend(b.step(record(i, 2, false)));
        }
        assert_eq!(out.len(), 2);
        assert_eq!((out[1].policy_version, out[1].context, out[1].steps.len()), (2, 2, 5));
        // A step without a key (fresh masks) leaves its rollout without keys.
        let mut keyless = record(7, 2, false);
        keyless.dropout_key = None;
        b.step(keyless);
        let rest: Vec<Rollout> = (8..12).flat_map(|i| b.step(record(i, 2, false))).collect();
        assert_eq!(rest[0].dropout_keys, None);
        assert_eq!(out[1].features.precision(), StoredPrecision::F16);
    }
}
