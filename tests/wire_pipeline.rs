//! The actor's and the learner's halves of the data flow joined over encoded bytes, without Zenoh: an
//! episode cut into rollouts by the actor's `RolloutBuilder`, encoded, admitted and counted by the
//! learner, batched for the real OMT model and used for updates; then the updated weights travel back as
//! a `Weights` message into a second model, which must compute exactly what the first computes.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use omt_actor::rollout::{Frame, RolloutBuilder, StepRecord};
use omt_common::config::A3cConfig;
use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::model::{Model, ModelConfig, ModelKind};
use omt_common::wire::{Codec, EpisodeSummary, Limits, ModelFit, Rollout, StoredPrecision, Target, Weights};
use omt_learner::train::accounting::{Counters, Verdict};
use omt_learner::train::batcher::build;
use omt_learner::train::rmsprop::RmsProp;
use omt_learner::train::update::{trainable, update};
use tch::Device;

const F: usize = 6;

fn frame(i: usize) -> Frame {
    let feature = (0..F).map(|k| ((i * 7 + k * 3) % 11) as f32 / 4.0).collect();
    let grid = (0..GRID_CELLS).map(|c| if c == (i * 17) % GRID_CELLS { 0.8 } else { 0.0 }).collect();
    Frame { feature, grid }
}

fn model(seed: i64) -> Model {
    tch::manual_seed(seed);
    let config = ModelConfig { kind: ModelKind::Omt, memory: 4, dropout: 0.0, ..ModelConfig::default() };
    Model::new(&config, F as i64, Device::Cpu).unwrap()
}

#[test]
fn rollouts_from_the_actor_train_the_learner_and_weights_come_back() {
    // One intra-op thread: faster than libtorch's spinning pool on a shared two-core CI machine.
    tch::set_num_threads(1);
    let codec = Codec::new("pipeline", Limits::default()).unwrap();
    let mut learner = model(1);

    // Actor side: one episode of 13 steps ending with Done, precision f16 as on a busy network.
    let mut builder = RolloutBuilder::new(0, 0, 5, learner.context_len(), StoredPrecision::F16);
    builder.begin_episode(Target { object: 14, word: vec![0.05; WORD_DIM] }, frame(0));
    let mut payloads = Vec::new();
    for i in 0..13 {
        let end = i == 12;
        let record = StepRecord {
            action: if end { 8 } else { (i % 3) as u8 },
            behaviour_logp: -(9f32.ln()),
            reward: if end { 5.0 } else { -0.01 },
            terminated: end,
            truncated: false,
            policy_epoch: 7,
            policy_version: 0,
            recurrent_before: None,
            dropout_key: Some(i as u32),
            episode: end.then(|| EpisodeSummary {
                scene: "FloorPlan1".into(),
                target: 14,
                episode_return: 4.88,
                length: 13,
                success: true,
                spl: 0.5,
            }),
            next: frame(i + 1),
        };
        for r in builder.step(record) {
            payloads.push(codec.encode(&r).unwrap());
        }
    }
    assert_eq!(payloads.len(), 3);

    // Learner side: admit, batch, update.
    let mut counters = Counters::default();
    let mut accepted: Vec<Rollout> = Vec::new();
    let fit = ModelFit { feature_dim: F, context: learner.context_len(), recurrent: None };
    for p in &payloads {
        match counters.admit(&codec, p, (7, 0), 20, &fit) {
            Verdict::Accepted(r) => accepted.push(*r),
            other => panic!("rollout not accepted: {other:?}"),
        }
    }
    assert_eq!((counters.accepted, counters.frames, counters.episodes), (3, 13, 1));
    // One padded batch, as the learner builds it (rollouts of 5 and fewer steps).
    let groups = vec![build(&accepted, learner.context_len(), F, None, 0.7, true, Device::Cpu).unwrap()];
    let mut opt = RmsProp::new(trainable(&learner), 0.99, 0.1);
    let a3c = A3cConfig::default();
    for _ in 0..2 {
        let stats = update(&mut learner, &mut opt, &groups, &a3c, 7e-4).unwrap();
        assert_eq!((stats.rollouts, stats.steps), (3, 13));
        assert!(stats.policy_loss.is_finite() && stats.value_loss.is_finite() && stats.grad_norm > 0.0);
    }

    // Weights back to an actor's model: same outputs on the same batch.
    let bytes = codec.encode(&Weights::from_var_store(7, 1, learner.var_store()).unwrap()).unwrap();
    let mut actor_model = model(2);
    codec.decode::<Weights>(&bytes).unwrap().load_into(actor_model.var_store_mut()).unwrap();
    actor_model.weights_changed();
    let a = learner.learn_forward(&groups[0].input, false).unwrap();
    let b = actor_model.learn_forward(&groups[0].input, false).unwrap();
    assert!(a.logits.equal(&b.logits) && a.values.equal(&b.values), "weights did not transfer exactly");
}
