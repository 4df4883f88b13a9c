//! fault-injection run: one learner on loopback with a supervised local actor and a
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
//! a timeout; every process is killed if the test fails. The hostile session and its payloads are
//! `omt_tests::hostile`, which the soak (`tests/soak.rs`, `deploy/soak.sh`) applies at random times.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;

use omt_tests::hostile::{hostile_payloads, Hostile, Mix, XorShift};
use omt_tests::process::{
    alive, children_named, free_port, signal, spawn, summary, tiny_config, wait_until, Children, Strays,
};

const RUN: &str = "ci-faults";

/// The rejection counter `label` of a summary's counters.
fn rejected(s: &serde_json::Value, label: &str) -> u64 {
    s["counters"]["rejected"][label].as_u64().unwrap_or_else(|| panic!("no rejection label {label}"))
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
    let hostile = Hostile::open(RUN, &learner_ep, &hostile_ep);
    let learner_beat = || hostile.learner_beat();
    let actor_beat = || hostile.actor_beat(1);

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
        (trained && hostile.rollout().is_some() && !checkpoints(&run).is_empty()).then_some(())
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
    let real = hostile.rollout().unwrap();
    let (payloads, expected) = hostile_payloads(RUN, &real, &Mix::FAULTS, &mut XorShift::new(0));
    assert_eq!(payloads.len(), 2000);
    hostile.send_rollouts(&payloads);
    hostile.forge_weights(epoch2);
    hostile.forge_pauses(50);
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
    // The sending side, from the actors' heartbeats: the standalone actor and the resumed learner's
    // local one at least (forged learner heartbeats are not actors' totals).
    let a = &s["actors"];
    assert!(a["processes"].as_u64().unwrap_or(0) >= 2, "the actors' heartbeats were not summed: {s}");
    assert!(a["published"].as_u64().unwrap_or(0) > 0 && a["lost"].is_u64(), "{s}");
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
    hostile.close();
}
