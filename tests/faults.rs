//! Issue 13's fault-injection run: one learner on loopback with a supervised local actor and a
//! standalone actor, and in that one run every fault the issue lists, each really injected:
//!
//! 1. kill -9 of the local actor: restarted by the learner's supervisor;
//! 2. kill -9 of the learner: its local actor goes with it, the standalone one keeps running;
//! 3. a full disk for the metrics (the resumed run's `updates.jsonl` is `/dev/full`: every write fails with
//!    ENOSPC);
//! 4. `--resume`: the run continues from the last checkpoint (frames, updates), the standalone actor
//!    follows the new learner epoch;
//! 5. 2,000 hostile payloads from a second Zenoh session on the rollout key (garbage, truncated and
//!    bit-flipped copies of a real rollout, another protocol version, another feature size, extreme
//!    values), forged weights (a wrong shape at a higher epoch, a version far ahead) and forged pause
//!    heartbeats of another epoch, sent straight to the standalone actor.
//!
//! Pass: the resumed run ends on SIGTERM with a final checkpoint of finite weights, every payload is in
//! exactly one counter (`summary.json`'s accounting balances, every invalid payload is counted by its
//! reason), the metrics failures are counted, and the standalone actor runs the newest epoch and keeps
//! acting (neither frozen by the forged weights nor paused by the forged heartbeats). Every wait is under
//! a timeout; every process is killed if the test fails.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::future::IntoFuture;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use omt_common::config::{ZenohConfig, ZenohMode};
use omt_common::wire::{
    keys, Codec, Floats, Limits, NamedTensor, Rollout, Sender, Stats, StoredPrecision, Weights,
};
use omt_tests::process::{
    alive, children_named, free_port, signal, spawn, summary, tiny_config, wait_until, Children, Strays,
};
use zenoh::qos::CongestionControl;

const RUN: &str = "ci-faults";

/// What the hostile session saw: the newest heartbeat of the learner and of actor 1, and one real
/// rollout payload of actor 1.
#[derive(Default)]
struct Seen {
    learner: Option<Stats>,
    actor: Option<Stats>,
    rollout: Option<Vec<u8>>,
}

fn codec() -> Codec {
    Codec::new(RUN, Limits::default()).unwrap()
}

/// The rejection counter `label` of a summary's counters.
fn rejected(s: &serde_json::Value, label: &str) -> u64 {
    s["counters"]["rejected"][label].as_u64().unwrap_or_else(|| panic!("no rejection label {label}"))
}

/// The payloads of the hostile burst, with how many of each must be counted by reason.
fn hostile_payloads(real: &[u8]) -> (Vec<Vec<u8>>, Vec<(&'static str, u64)>) {
    let codec = codec();
    let mut out = Vec::new();
    let mut draw = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        draw ^= draw << 13;
        draw ^= draw >> 7;
        draw ^= draw << 17;
        draw
    };
    for i in 0..500 {
        out.push((0..(i % 97 + 1)).map(|_| next() as u8).collect());
    }
    for _ in 0..400 {
        let cut = 4 + (next() as usize) % (real.len() - 8);
        out.push(real[..cut].to_vec());
    }
    for _ in 0..500 {
        let mut flipped = real.to_vec();
        let at = 6 + (next() as usize) % (real.len() - 6);
        flipped[at] ^= 1 << (next() % 8);
        out.push(flipped);
    }
    let mut other_version = real.to_vec();
    other_version[4] ^= 0xFF;
    let rollout: Rollout = codec.decode(real).unwrap();
    let f = rollout.feature_dim as usize;
    let frames = rollout.features.len() / f;
    let wider = Rollout {
        feature_dim: f as u32 + 1,
        features: Floats::from_f32(&vec![0.5; frames * (f + 1)], StoredPrecision::F16),
        ..rollout.clone()
    };
    let wider = codec.encode(&wider).unwrap();
    // The codec refuses to encode extreme values: encode features of 0.5 in f32, then overwrite their
    // bytes with 3e38 (the features are the only block of frames x F f32 values of 0.5).
    let mut extreme =
        codec.encode(&Rollout { features: Floats::F32(vec![0.5; frames * f]), ..rollout }).unwrap();
    let half: Vec<u8> = std::iter::repeat_n(0.5f32.to_le_bytes(), frames * f).flatten().collect();
    let at = extreme.windows(half.len()).position(|w| w == half.as_slice()).expect("the features' bytes");
    for value in extreme[at..at + half.len()].chunks_exact_mut(4) {
        value.copy_from_slice(&3.0e38f32.to_le_bytes());
    }
    for _ in 0..200 {
        out.push(other_version.clone());
        out.push(wider.clone());
        out.push(extreme.clone());
    }
    let expected = vec![
        ("bad_magic", 500),
        ("truncated", 400),
        ("wrong_version", 200),
        ("model_mismatch", 200),
        ("extreme_value", 200),
    ];
    (out, expected)
}

fn forged_pause() -> Vec<u8> {
    let stats = Stats {
        sender: Sender::Learner,
        epoch: 777,
        policy_version: 0,
        frames: 0,
        episodes: 0,
        rollouts: 0,
        uptime_s: 1.0,
        backlog: 1000,
        pause: true,
    };
    codec().encode(&stats).unwrap()
}

fn forged_weights(epoch: u64, version: u64) -> Vec<u8> {
    let t = NamedTensor { name: "forged".into(), shape: vec![3], data: vec![1.0, 2.0, 3.0] };
    codec().encode(&Weights { epoch, version, tensors: vec![t] }).unwrap()
}

/// The checkpoint files of `run`.
fn checkpoints(run: &Path) -> Vec<std::path::PathBuf> {
    omt_learner::train::checkpoint::list(run).unwrap()
}

#[test]
fn a_run_survives_kills_a_full_disk_and_hostile_payloads() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = tiny_config(tmp.path(), &rooms, RUN, "");
    let run = tmp.path().join("run");
    let (learner_ep, hostile_ep) =
        (format!("tcp/127.0.0.1:{}", free_port()), format!("tcp/127.0.0.1:{}", free_port()));
    let (config_s, run_s) = (config.display().to_string(), run.display().to_string());
    let learner_args = [
        "train",
        "--config",
        &config_s,
        "--run-dir",
        &run_s,
        "--listen",
        &learner_ep,
        "--local-actors",
        "1",
        "--max-seconds",
        "400",
    ];
    let mut kids = Children::default();
    let mut strays = Strays::default();

    // The hostile session: connected to the learner, listening for the standalone actor.
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let mut z = ZenohConfig { connect_timeout_ms: 1000, ..ZenohConfig::default() };
    z.actor.connect = vec![learner_ep.clone()];
    z.actor.listen = vec![hostile_ep.clone()];
    // A router like a host's: it routes between the learner and the standalone actor, which (a Zenoh
    // client) may be connected to either after the learner's restart.
    z.actor.mode = ZenohMode::Router;
    let session = rt.block_on(omt_actor::net::open_session(&z)).unwrap();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let (on_stats, on_rollout) = (seen.clone(), seen.clone());
    // The actors' heartbeats come on `stats`, the learner's on `heartbeat` (its own key, for access control).
    let on_beat = move |s: zenoh::sample::Sample| {
        let Ok(stats) = codec().decode::<Stats>(&s.payload().to_bytes()) else { return };
        let mut seen = on_stats.lock().unwrap();
        match stats.sender {
            Sender::Learner => seen.learner = Some(stats),
            Sender::Actor(1) => seen.actor = Some(stats),
            Sender::Actor(_) => {}
        }
    };
    let _stats_subs = [keys::stats(RUN), keys::heartbeat(RUN)].map(|key| {
        rt.block_on(session.declare_subscriber(key).callback(on_beat.clone()).into_future()).unwrap()
    });
    let _rollout_sub = rt
        .block_on(
            session
                .declare_subscriber(keys::rollouts(RUN))
                .callback(move |s: zenoh::sample::Sample| {
                    let bytes = s.payload().to_bytes().into_owned();
                    on_rollout.lock().unwrap().rollout.get_or_insert(bytes);
                })
                .into_future(),
        )
        .unwrap();
    let publisher = |key: String| {
        rt.block_on(session.declare_publisher(key).congestion_control(CongestionControl::Block).into_future())
            .unwrap()
    };
    let (rollouts_pub, weights_pub, stats_pub) =
        (publisher(keys::rollout(RUN, 66)), publisher(keys::weights(RUN)), publisher(keys::heartbeat(RUN)));
    let learner_beat = || seen.lock().unwrap().learner.clone();
    let actor_beat = || seen.lock().unwrap().actor.clone();

    // The learner with one local actor, and a standalone actor connected to it and to the hostile session.
    kids.0.push(("learner", spawn("omt-learner", &learner_args, &tmp.path().join("learner1.log"))));
    let standalone_args =
        ["--config", &config_s, "--actor-id", "1", "--connect", &learner_ep, "--connect", &hostile_ep];
    kids.0.push(("actor1", spawn("omt-actor", &standalone_args, &tmp.path().join("actor1.log"))));
    let learner = kids.get("learner").id();
    let local = wait_until(60, "the local actor started", || children_named(learner, "omt-actor").pop());
    strays.0.push(local);
    wait_until(90, "rollouts trained on and a real rollout captured", || {
        let trained = learner_beat().is_some_and(|b| b.rollouts > 0);
        (trained && seen.lock().unwrap().rollout.is_some() && !checkpoints(&run).is_empty()).then_some(())
    });
    let epoch1 = learner_beat().unwrap().epoch;

    // 1. kill -9 of the local actor: restarted.
    signal(local, "KILL");
    let restarted = wait_until(30, "the killed local actor restarted", || {
        children_named(learner, "omt-actor").into_iter().find(|&p| p != local)
    });
    strays.0.push(restarted);
    let log1 = || std::fs::read_to_string(tmp.path().join("learner1.log")).unwrap_or_default();
    wait_until(30, "the restart logged", || log1().contains("restarted (1 restarts so far)").then_some(()));

    // 2. kill -9 of the learner: its local actor goes with it, the standalone one stays.
    signal(learner, "KILL");
    kids.wait_exit("learner", 10, "learner exit after SIGKILL");
    wait_until(5, "the killed learner's local actor gone", || (!alive(restarted)).then_some(()));
    assert!(alive(kids.get("actor1").id()), "the standalone actor died with the learner");
    let last = checkpoints(&run).pop().expect("a checkpoint before the kill");
    let at_kill = omt_learner::train::checkpoint::read(&last).unwrap().meta;

    // 3. A full disk for the metrics of the resumed run.
    std::fs::remove_file(run.join("updates.jsonl")).unwrap();
    std::os::unix::fs::symlink("/dev/full", run.join("updates.jsonl")).unwrap();

    // 4. Resume: the standalone actor follows the new epoch.
    let mut resumed = learner_args.to_vec();
    resumed.push("--resume");
    kids.0.push(("learner", spawn("omt-learner", &resumed, &tmp.path().join("learner2.log"))));
    let learner = kids.get("learner").id();
    strays
        .0
        .push(wait_until(60, "the resumed learner's actor", || children_named(learner, "omt-actor").pop()));
    let epoch2 = wait_until(60, "a heartbeat of the resumed learner", || {
        learner_beat().map(|b| b.epoch).filter(|&e| e != epoch1)
    });
    wait_until(60, "the standalone actor on the new epoch", || {
        actor_beat().filter(|b| b.epoch == epoch2).map(|_| ())
    });

    // 5. The hostile burst, the forged weights and the forged pause.
    let real = seen.lock().unwrap().rollout.clone().unwrap();
    let (payloads, expected) = hostile_payloads(&real);
    assert_eq!(payloads.len(), 2000);
    rt.block_on(async {
        for p in &payloads {
            rollouts_pub.put(p.clone()).await.unwrap();
        }
        // Each several times, apart: between two of its steps the actor looks at the newest broadcast
        // first and at older ones only when it refuses it, so a forgery followed at once by an honest
        // version is never examined (nor counted).
        for _ in 0..4 {
            for (epoch, version) in [(u64::MAX, 0), (epoch2, u64::MAX), (epoch2, 1 << 40)] {
                weights_pub.put(forged_weights(epoch, version)).await.unwrap();
                tokio::time::sleep(Duration::from_millis(150)).await;
            }
        }
        for _ in 0..50 {
            stats_pub.put(forged_pause()).await.unwrap();
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    let (accepted, acted) = (learner_beat().unwrap().rollouts, actor_beat().unwrap().rollouts);
    wait_until(90, "rollouts accepted and the standalone actor acting after the burst", || {
        let on = learner_beat().is_some_and(|b| b.rollouts >= accepted + 10);
        let acting = actor_beat()
            .is_some_and(|b| b.rollouts >= acted + 4 && b.epoch == epoch2 && b.policy_version < 1 << 20);
        (on && acting).then_some(())
    });
    signal(learner, "TERM");
    let status = kids.wait_exit("learner", 60, "resumed learner exit after SIGTERM");
    assert!(status.success(), "the resumed learner failed: {status}");

    let s = summary(&run);
    assert_eq!(s["epoch"].as_u64(), Some(epoch2), "{s}");
    assert_eq!(
        (s["start_frames"].as_u64(), s["start_updates"].as_u64()),
        (Some(at_kill.frames), Some(at_kill.updates))
    );
    assert!(s["updates"].as_u64().unwrap() > at_kill.updates, "{s}");
    assert_eq!(s["accounting"]["balanced"], true, "a payload went uncounted: {s}");
    for (label, n) in expected {
        let before = at_kill.counters.rejected.get(label).copied().unwrap_or(0);
        assert!(rejected(&s, label) >= before + n, "{label}: fewer than {n} counted: {s}");
    }
    let c = &s["counters"];
    let received = c["received"].as_u64().unwrap() - at_kill.counters.received;
    assert!(received >= 2000, "only {received} payloads received after the resume: {s}");
    let trained = s["updates"].as_u64().unwrap() - at_kill.updates;
    assert!(c["metrics_write_errors"].as_u64().unwrap() >= trained, "metrics failures not counted: {s}");
    let ckpt = s["checkpoint"].as_str().expect("a final checkpoint");
    // `read` verifies the checksum and that every tensor is finite.
    let last = omt_learner::train::checkpoint::read(Path::new(ckpt)).unwrap();
    assert_eq!(last.meta.updates, s["updates"].as_u64().unwrap());

    signal(kids.get("actor1").id(), "TERM");
    let status = kids.wait_exit("actor1", 30, "standalone actor exit after SIGTERM");
    assert!(status.success(), "the standalone actor failed: {status}");
    let log = std::fs::read_to_string(tmp.path().join("actor1.log")).unwrap();
    let rejected_weights: u64 = log
        .split(" weight payloads rejected")
        .next()
        .and_then(|head| head.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no closing line in the actor's log:\n{log}"));
    assert!(rejected_weights >= 3, "the forged weights were not refused: {rejected_weights}");
    drop((rollouts_pub, weights_pub, stats_pub));
    rt.block_on(async {
        let _ = tokio::time::timeout(Duration::from_secs(5), session.close().into_future()).await;
    });
}
