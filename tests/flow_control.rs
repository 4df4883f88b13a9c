//! Flow control end to end: `omt-learner train --local-actors 1` on a tiny room with a learner that trains
//! on one rollout per update (so one actor of 8 environments outpaces it many times over). With
//! `learner.max_backlog_rollouts` the learner's heartbeat pauses the actor and the queue stays near the
//! limit; with flow control off the same run's queue grows far past it. Both runs are checked, so the
//! first check could not pass by accident on a learner that keeps up.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::{Command, Stdio};

use omt_common::config::{Config, Preset};

/// Trains for a few seconds; returns the largest queue length the learner reported after its first second.
fn max_queue(dir: &Path, rooms: &Path, backlog_limit: usize) -> u64 {
    let mut config = Config::preset(Preset::Quick);
    config.env.dataset_dir = rooms.to_owned();
    config.env.rooms = vec!["FloorPlan401".into()];
    config.learner.batch_max_rollouts = 1;
    config.learner.max_backlog_rollouts = backlog_limit;
    config.actor.envs = 8;
    // The actor must outpace the learner whatever else runs on the machine: at the default niceness
    // of 19 a loaded CI machine starved it and the run without flow control never built a queue.
    config.actor.nice = 0;
    let name = format!("flow-{backlog_limit}");
    let config_path = dir.join(format!("{name}.toml"));
    std::fs::write(&config_path, config.to_toml()).unwrap();
    let run_dir = dir.join(&name);
    let mut train = Command::new(omt_tests::bin("omt-learner"));
    train
        // Up to 500 updates of one 5-step rollout, or 30 s: an idle machine stops at the frame budget
        // after a few seconds, a loaded one at the time limit with enough updates to judge.
        .args(["train", "--local-actors", "1", "--max-frames", "2500", "--max-seconds", "30"])
        .args(["--listen", "tcp/127.0.0.1:0"])
        .arg("--config")
        .arg(&config_path)
        .arg("--run-dir")
        .arg(&run_dir)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null());
    // At most 30 s of training, then the final checkpoint; the rest is start-up on a loaded machine.
    let status = omt_tests::process::status_within(&mut train, 240, "omt-learner train --max-seconds 30");
    assert!(status.success(), "omt-learner train failed");
    let text = std::fs::read_to_string(run_dir.join("updates.jsonl")).unwrap();
    let updates: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    assert!(updates.len() > 20, "too few updates to judge: {}", updates.len());
    updates
        .iter()
        .filter(|u| u["elapsed_s"].as_f64().unwrap() > 1.0)
        .map(|u| u["queued"].as_u64().unwrap())
        .max()
        .unwrap()
}

#[test]
fn a_long_queue_pauses_the_actors() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let paused = max_queue(tmp.path(), &rooms, 6);
    let free = max_queue(tmp.path(), &rooms, 0);
    eprintln!("largest queue: {paused} rollouts with flow control (limit 6), {free} without");
    // The pause lands within one actor step of the limit: at most the 8 rollouts of that step beyond it,
    // plus those in flight.
    assert!(paused <= 30, "with flow control the queue reached {paused} rollouts (limit 6)");
    assert!(free >= 60, "without flow control the queue only reached {free}: the check above proves nothing");
}
