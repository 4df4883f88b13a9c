//! The wire over real Zenoh sessions on loopback, in one process: the learner's weight queryable answers
//! a late joiner, a multi-megabyte `Block` publication arrives intact, a garbage payload on a rollout key
//! is rejected and counted while a valid rollout is accepted, an actor outlives a learner restart, and
//! the learner's publisher thread sends the newest of versions handed over faster than it can send, a
//! forged weights message freezes no actor, and actors obey only the pause of the learner
//! epoch whose weights they run. Every await sits under a timeout, so a lost message fails the test instead of hanging it.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::future::IntoFuture;
use std::time::Duration;

use omt_actor::net::{Backoff, FlowSignal, MessagePublisher, WeightSource};
use omt_common::config::ZenohConfig;
use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::wire::{
    keys, Codec, Floats, Limits, ModelFit, NamedTensor, Rollout, Sender, Stats, Steps, StoredPrecision,
    Target, Weights, WeightsError,
};
use omt_learner::train::accounting::{Counters, Verdict};
use omt_learner::train::broadcast::{BackgroundPublisher, Broadcaster};
use omt_learner::train::net::RolloutInbox;
use omt_tests::process::{free_port, within};

const RUN: &str = "wire-zenoh-test";

fn zenoh_config(port: u16) -> ZenohConfig {
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut z = ZenohConfig { connect_timeout_ms: 2000, ..ZenohConfig::default() };
    z.learner.listen = vec![endpoint.clone()];
    z.actor.connect = vec![endpoint];
    z
}

fn codec() -> Codec {
    Codec::new(RUN, Limits::default()).unwrap()
}

fn weights(epoch: u64, version: u64, elements: usize) -> Weights {
    let data = (0..elements).map(|i| (i % 1000) as f32 * 1e-3 + version as f32).collect();
    Weights {
        epoch,
        version,
        tensors: vec![NamedTensor { name: "w".into(), shape: vec![elements as u32], data }],
    }
}

fn rollout() -> Rollout {
    Rollout {
        actor: 0,
        process: 0,
        seq: 0,
        env: 0,
        policy_epoch: 1,
        policy_version: 1,
        feature_dim: 4,
        context: 0,
        features: Floats::from_f32(&[0.5; 8], StoredPrecision::F16),
        grids: Floats::from_f32(&[0.0; 2 * GRID_CELLS], StoredPrecision::F16),
        starts_episode: true,
        steps: Steps {
            actions: vec![2],
            behaviour_logp: vec![-2.2],
            rewards: vec![-0.01],
            terminated: vec![false],
            truncated: vec![false],
        },
        target: Target { object: 14, word: vec![0.1; WORD_DIM] },
        recurrent: None,
        dropout_keys: None,
        episode: None,
    }
}

/// A loader for tests without a model: every weights message "loads".
fn take(_: &Weights) -> Result<(), WeightsError> {
    Ok(())
}

const BACKOFF: Backoff = Backoff {
    init: Duration::from_millis(50),
    max: Duration::from_millis(500),
    query_timeout: Duration::from_secs(2),
};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_joiner_big_weights_and_garbage_rollouts() {
    let z = zenoh_config(free_port());
    let learner = within(10, "learner open", omt_learner::train::net::open_session(&z)).await.unwrap();
    let broadcaster = within(10, "broadcaster", Broadcaster::declare(&learner, codec())).await.unwrap();
    let inbox = within(10, "inbox", RolloutInbox::declare(&learner, RUN, 16)).await.unwrap();
    // Published before any actor exists: only the queryable can hand it over.
    within(10, "publish v1", broadcaster.publish(&weights(1, 1, 10))).await.unwrap();

    let actor = within(10, "actor open", omt_actor::net::open_session(&z)).await.unwrap();
    let mut source = within(10, "weight source", WeightSource::declare(&actor, codec())).await.unwrap();
    let first =
        within(20, "late-joiner query", source.fetch_latest(BACKOFF, Duration::from_secs(15), &mut take))
            .await
            .unwrap();
    assert_eq!(first, weights(1, 1, 10));

    // 4 Mi floats = 16 MiB in one Block publication.
    let big = weights(1, 2, 4 << 20);
    let sent = within(30, "publish v2", broadcaster.publish(&big)).await.unwrap();
    assert!(sent > 16 << 20);
    let got = within(30, "receive v2", source.next_newer(&mut take)).await.expect("subscriber closed");
    assert!(got == big, "the 16 MiB weights arrived altered");
    assert_eq!(source.version(), Some(2));

    // A garbage payload and a valid rollout on the rollout key: one rejected, one accepted, both counted.
    within(10, "garbage put", actor.put(keys::rollout(RUN, 0), b"definitely not a rollout".to_vec()))
        .await
        .unwrap();
    let publisher =
        within(10, "rollout publisher", MessagePublisher::rollouts(&actor, codec(), 0)).await.unwrap();
    within(10, "send rollout", publisher.send_rollout(&rollout())).await.unwrap();
    let mut counters = Counters::default();
    let fit = ModelFit { feature_dim: 4, context: 0, recurrent: None };
    let mut accepted = None;
    for _ in 0..2 {
        let (_, payload) = within(10, "rollout payload", inbox.recv()).await.expect("inbox closed");
        if let Verdict::Accepted(r) = counters.admit(&codec(), &payload, (1, 2), 20, &fit) {
            accepted = Some(r);
        }
    }
    assert_eq!(accepted.as_deref(), Some(&rollout()));
    assert_eq!((counters.received, counters.accepted, counters.rejected["bad_magic"]), (2, 1, 1));
    assert!(counters.balanced());

    within(10, "actor close", actor.close()).await.unwrap();
    within(10, "learner close", learner.close()).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actor_survives_a_learner_restart() {
    let z = zenoh_config(free_port());
    let learner = within(10, "learner open", omt_learner::train::net::open_session(&z)).await.unwrap();
    let broadcaster = within(10, "broadcaster", Broadcaster::declare(&learner, codec())).await.unwrap();
    within(10, "publish v1", broadcaster.publish(&weights(1, 1, 10))).await.unwrap();
    let actor = within(10, "actor open", omt_actor::net::open_session(&z)).await.unwrap();
    let mut source = within(10, "weight source", WeightSource::declare(&actor, codec())).await.unwrap();
    within(20, "first query", source.fetch_latest(BACKOFF, Duration::from_secs(15), &mut take))
        .await
        .unwrap();

    drop(broadcaster);
    within(10, "learner close", learner.close()).await.unwrap();

    // A new learner on the same endpoint (as after a crash and `--resume`), in a new epoch, whose
    // version is below what the first one published: the actor's session reconnects on its own and the
    // weight source takes the new epoch's weights by query.
    let learner = within(10, "learner reopen", omt_learner::train::net::open_session(&z)).await.unwrap();
    let broadcaster = within(10, "broadcaster again", Broadcaster::declare(&learner, codec())).await.unwrap();
    within(10, "publish epoch 2 v1", broadcaster.publish(&weights(2, 1, 10))).await.unwrap();
    let w =
        within(30, "query after restart", source.fetch_latest(BACKOFF, Duration::from_secs(25), &mut take))
            .await
            .unwrap();
    assert_eq!((w.epoch, w.version), (2, 1));
    assert_eq!(source.current(), Some((2, 1)));

    within(10, "actor close", actor.close()).await.unwrap();
    within(10, "learner close", learner.close()).await.unwrap();
}

#[test]
fn the_publisher_thread_sends_the_newest_version_and_counts_the_rest() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let z = zenoh_config(free_port());
    let learner = rt.block_on(within(10, "learner open", omt_learner::train::net::open_session(&z))).unwrap();
    let broadcaster =
        rt.block_on(within(10, "broadcaster", Broadcaster::declare(&learner, codec()))).unwrap();
    let actor = rt.block_on(within(10, "actor open", omt_actor::net::open_session(&z))).unwrap();
    let mut source =
        rt.block_on(within(10, "weight source", WeightSource::declare(&actor, codec()))).unwrap();
    let sent = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let publisher = {
        let sent = sent.clone();
        BackgroundPublisher::start(broadcaster, rt.handle().clone(), move |v, _| sent.lock().unwrap().push(v))
            .unwrap()
    };
    // Ten 4 MiB versions handed over at once: the thread is still sending the first when the others
    // arrive, so some are superseded; the last one always goes out, and every one is counted once.
    let versions: Vec<Weights> = (1..=10).map(|v| weights(1, v, 1 << 20)).collect();
    for w in versions {
        publisher.offer(w);
    }
    assert!(publisher.flush(Duration::from_secs(30)), "the publisher thread did not finish");
    let stats = publisher.stats();
    assert_eq!(stats.published + stats.superseded, 10, "{stats:?}");
    assert!(stats.superseded > 0 && stats.failed == 0, "{stats:?}");
    let versions = sent.lock().unwrap().clone();
    assert_eq!(versions.last(), Some(&10));
    assert!(versions.windows(2).all(|w| w[0] < w[1]), "sent out of order: {versions:?}");
    let newest = rt.block_on(within(20, "newest version", async {
        loop {
            let w = source.next_newer(&mut take).await.expect("subscriber closed");
            if w.version == 10 {
                return w;
            }
        }
    }));
    assert!(newest == weights(1, 10, 1 << 20), "version 10 arrived altered");
    drop(publisher);
    rt.block_on(within(10, "actor close", actor.close())).unwrap();
    rt.block_on(within(10, "learner close", learner.close())).unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_forged_weights_message_does_not_freeze_the_actor() {
    // A 100-byte message with version u64::MAX and a wrong shape on the run's weights key, put
    // beside the broadcaster, used to lock every actor on its old weights for the rest of the run. (It is
    // put on the learner's session: the actor's only neighbour, which does not route between two of its
    // clients in this configuration.)
    let z = zenoh_config(free_port());
    let learner = within(10, "learner open", omt_learner::train::net::open_session(&z)).await.unwrap();
    let broadcaster = within(10, "broadcaster", Broadcaster::declare(&learner, codec())).await.unwrap();
    let model = tch::nn::VarStore::new(tch::Device::Cpu);
    let _layer = tch::nn::linear(model.root() / "w", 3, 2, Default::default());
    let honest = |version| Weights::from_var_store(5, version, &model).unwrap();
    within(10, "publish v1", broadcaster.publish(&honest(1))).await.unwrap();

    let actor = within(10, "actor open", omt_actor::net::open_session(&z)).await.unwrap();
    let mut source = within(10, "weight source", WeightSource::declare(&actor, codec())).await.unwrap();
    let mut actor_model = tch::nn::VarStore::new(tch::Device::Cpu);
    let _actor_layer = tch::nn::linear(actor_model.root() / "w", 3, 2, Default::default());
    let mut load = |w: &Weights| w.load_into(&mut actor_model);
    let first = within(20, "first query", source.fetch_latest(BACKOFF, Duration::from_secs(15), &mut load))
        .await
        .unwrap();
    assert_eq!((first.epoch, first.version), (5, 1));

    let mut forged = honest(u64::MAX);
    forged.tensors[0].shape = vec![1, 2];
    let forged = codec().encode(&forged).unwrap();
    // Repeated until the actor's source has seen (and refused) it: a put is not acknowledged.
    within(10, "the forgery arriving", async {
        while source.rejected() == 0 {
            learner.put(keys::weights(RUN), forged.clone()).await.unwrap();
            tokio::time::sleep(Duration::from_millis(50)).await;
            assert!(source.try_newer(&mut load).is_none(), "the forgery loaded");
        }
    })
    .await;
    assert_eq!(source.current(), Some((5, 1)));
    within(10, "publish v2", broadcaster.publish(&honest(2))).await.unwrap();
    let got = within(20, "honest v2 after the forgery", source.next_newer(&mut load)).await.unwrap();
    assert_eq!((got.epoch, got.version), (5, 2), "the forgery froze the actor");
    assert_eq!(source.current(), Some((5, 2)));

    drop(broadcaster);
    for s in [actor, learner] {
        within(10, "close", s.close()).await.unwrap();
    }
}

/// Puts `payload` on `publisher` until `arrived` says the receiver saw one.
async fn put_until(publisher: &zenoh::pubsub::Publisher<'_>, payload: Vec<u8>, arrived: impl Fn() -> bool) {
    while !arrived() {
        publisher.put(payload.clone()).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_obey_only_the_pause_of_the_epoch_they_run() {
    // Two learners on one run id (a zombie after a partition): only the heartbeats of the learner whose
    // weights the actor runs may pause it.
    let z = zenoh_config(free_port());
    let learner = within(10, "learner open", omt_learner::train::net::open_session(&z)).await.unwrap();
    let actor = within(10, "actor open", omt_actor::net::open_session(&z)).await.unwrap();
    let flow = within(10, "flow signal", FlowSignal::declare(&actor, codec())).await.unwrap();
    flow.follow(6);
    let beats = within(10, "stats publisher", learner.declare_publisher(keys::heartbeat(RUN)).into_future())
        .await
        .unwrap();
    let pause = |epoch| {
        codec()
            .encode(&Stats {
                sender: Sender::Learner,
                epoch,
                policy_version: 0,
                frames: 0,
                episodes: 0,
                rollouts: 0,
                lost: 0,
                process: epoch,
                uptime_s: 1.0,
                backlog: 100,
                pause: true,
            })
            .unwrap()
    };
    // The zombie (epoch 5) asks for a pause: ignored, and counted as ignored.
    within(10, "a heartbeat of epoch 5 arriving", put_until(&beats, pause(5), || flow.ignored() > 0)).await;
    assert!(!flow.paused(), "a pause of another epoch stalled the actor");
    // The learner the actor follows asks for one: obeyed.
    within(10, "the pause of epoch 6 obeyed", put_until(&beats, pause(6), || flow.paused())).await;
    drop(beats);
    for s in [actor, learner] {
        within(10, "close", s.close()).await.unwrap();
    }
}
