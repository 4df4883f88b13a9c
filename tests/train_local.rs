//! The user's "two-core CI with one actor": `omt-learner train` and one `omt-actor` as two real processes
//! over Zenoh on a free loopback port, on a tiny dataset built by the real `omt-sim build`.
//!
//! It checks what a cluster run relies on: the actor's weight version advances (its rollouts carry
//! versions above 0), rollouts are accepted, a checkpoint is written, a garbage payload on the rollout
//! key is rejected and counted, SIGTERM stops the learner with a checkpoint, and `--resume` continues
//! from it (frames and updates start where they stopped) while the same actor, never restarted, follows
//! the new learner epoch. Every wait is under a timeout; the children are killed if the test fails.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::future::IntoFuture;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use omt_common::config::ZenohConfig;
use omt_common::wire::keys;
use omt_tests::process::{free_port, lines, output_within, sigterm, spawn, summary, wait_until, Children};
use serde_json::Value;

const RUN: &str = "ci-train";

fn checkpoints(run_dir: &Path) -> Vec<PathBuf> {
    omt_learner::train::checkpoint::list(run_dir).unwrap()
}

/// Puts one garbage payload on an actor's rollout key from a separate Zenoh session.
fn put_garbage(endpoint: &str) {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        let mut z = ZenohConfig { connect_timeout_ms: 5000, ..ZenohConfig::default() };
        z.actor.connect = vec![endpoint.to_owned()];
        let session = tokio::time::timeout(Duration::from_secs(10), omt_actor::net::open_session(&z))
            .await
            .expect("garbage session open timed out")
            .unwrap();
        tokio::time::timeout(
            Duration::from_secs(10),
            session.put(keys::rollout(RUN, 99), b"garbage, not a rollout".to_vec()).into_future(),
        )
        .await
        .expect("garbage put timed out")
        .unwrap();
        // Give the put time to leave before the session closes.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let _ = tokio::time::timeout(Duration::from_secs(5), session.close().into_future()).await;
    });
}

#[test]
fn learner_and_one_actor_train_checkpoint_and_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");

    let run_dir = tmp.path().join("run");
    let config = tmp.path().join("config.toml");
    std::fs::write(
        &config,
        format!(
            "preset = \"quick\"\n[model]\nkind = \"omt\"\nmemory = 4\n[run]\nid = \"{RUN}\"\ndir = {:?}\n\
             [env]\ndataset_dir = {:?}\nrooms = [\"FloorPlan401\"]\n\
             [learner]\ncheckpoint_every_updates = 5\npublish_interval_ms = 100\n[actor]\nenvs = 2\nnice = 19\n\
             [zenoh]\nconnect_timeout_ms = 2000\n",
            tmp.path().join("runs").display().to_string(),
            rooms.display().to_string()
        ),
    )
    .unwrap();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let config_s = config.display().to_string();
    let run_s = run_dir.display().to_string();
    let learner_args = ["train", "--config", &config_s, "--run-dir", &run_s, "--listen", &endpoint];

    let mut kids = Children::default();
    let recording = tmp.path().join("rollouts.rec");
    let recording_s = recording.display().to_string();
    let mut first: Vec<&str> = learner_args.to_vec();
    first.extend(["--max-seconds", "90", "--record-rollouts", &recording_s]);
    kids.push("learner", spawn("omt-learner", &first, &tmp.path().join("learner1.log")));
    kids.push(
        "actor",
        spawn(
            "omt-actor",
            &["--config", &config_s, "--actor-id", "0", "--connect", &endpoint],
            &tmp.path().join("actor.log"),
        ),
    );

    // The actor acts with newer weights than version 0, and a checkpoint exists.
    let updates = run_dir.join("updates.jsonl");
    wait_until(40, "rollouts acted by weights newer than version 0, and a checkpoint", || {
        let seen = lines(&updates).iter().any(|l| l["actor_version_max"].as_u64().unwrap_or(0) >= 1);
        (seen && !checkpoints(&run_dir).is_empty()).then_some(())
    });
    // The actor lowered its own priority to actor.nice (19 here): field 19 of /proc/PID/stat.
    let stat = std::fs::read_to_string(format!("/proc/{}/stat", kids.get("actor").id())).unwrap();
    let nice: i32 = stat.rsplit_once(')').unwrap().1.split_whitespace().nth(16).unwrap().parse().unwrap();
    assert_eq!(nice, 19, "actor niceness from {stat}");

    put_garbage(&endpoint);
    wait_until(20, "the garbage payload counted as rejected (bad_magic)", || {
        lines(&updates)
            .last()
            .filter(|l| l["counters"]["rejected"]["bad_magic"].as_u64().unwrap_or(0) >= 1)
            .map(|_| ())
    });

    sigterm(kids.get("learner"));
    let status = kids.wait_exit("learner", 30, "learner exit after SIGTERM");
    assert!(status.success(), "learner failed after SIGTERM: {status}");
    let s1 = summary(&run_dir);
    let (frames1, updates1) = (s1["frames"].as_u64().unwrap(), s1["updates"].as_u64().unwrap());
    let c = &s1["counters"];
    assert!(c["accepted"].as_u64().unwrap() > 0, "no rollout accepted: {s1}");
    assert!(c["rejected"]["bad_magic"].as_u64().unwrap() >= 1, "garbage not counted: {s1}");
    let received = c["received"].as_u64().unwrap();
    let accounted = c["accepted"].as_u64().unwrap()
        + c["rejected"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum::<u64>()
        + c["dropped_stale"].as_u64().unwrap()
        + c["dropped_future"].as_u64().unwrap();
    assert_eq!(received, accounted, "a payload went uncounted: {s1}");
    assert!(frames1 > 0 && updates1 > 0);
    let last = checkpoints(&run_dir).pop().expect("a final checkpoint");
    let meta = omt_learner::train::checkpoint::read(&last).unwrap().meta;
    assert_eq!(
        (meta.frames, meta.updates),
        (frames1, updates1),
        "the SIGTERM checkpoint is not the last state"
    );
    let lines1 = lines(&updates).len();

    // The recorded batches replay through the learner's update alone (the learner-capacity benchmark).
    let mut replay = Command::new(omt_tests::bin("omt-learner"));
    replay.args(["replay", "--config", &config_s, "--rollouts", &recording_s]);
    let out = output_within(&mut replay, 300, "omt-learner replay");
    assert!(out.status.success(), "replay failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    // Every batch trained is recorded: as many batches as updates, as many rollouts as they trained on.
    let trained: u64 = lines(&updates).iter().map(|l| l["rollouts"].as_u64().unwrap()).sum();
    assert_eq!(report["batches"].as_u64().unwrap(), updates1, "{report}");
    assert_eq!(report["rollouts"].as_u64().unwrap(), trained, "{report}");
    // One pass by default: each recorded batch is replayed once, the same real steps as trained.
    assert_eq!(report["updates"].as_u64().unwrap(), updates1, "{report}");
    assert_eq!(report["frames"].as_u64().unwrap(), frames1, "{report}");
    assert!(report["fps"].as_f64().unwrap() > 0.0, "{report}");

    // Resume on the same endpoint; the running actor follows the new learner epoch on its own.
    let mut second: Vec<&str> = learner_args.to_vec();
    second.extend(["--resume", "--max-frames", "200", "--max-seconds", "60"]);
    kids.push("learner", spawn("omt-learner", &second, &tmp.path().join("learner2.log")));
    let status = kids.wait_exit("learner", 70, "resumed learner reaching --max-frames");
    assert!(status.success(), "resumed learner failed: {status}");
    let s2 = summary(&run_dir);
    assert_eq!(s2["start_frames"].as_u64(), Some(frames1), "{s2}");
    assert_eq!(s2["start_updates"].as_u64(), Some(updates1), "{s2}");
    assert!(s2["frames"].as_u64().unwrap() >= frames1 + 200, "resume stopped early: {s2}");
    assert!(s2["updates"].as_u64().unwrap() > updates1, "{s2}");
    assert_ne!(s2["epoch"], s1["epoch"], "a resumed learner needs a new epoch");
    let after = lines(&updates);
    let resumed = &after[lines1];
    assert!(resumed["frames"].as_u64().unwrap() > frames1, "resumed frames restarted: {resumed}");
    assert_eq!(resumed["update"].as_u64(), Some(updates1 + 1));

    sigterm(kids.get("actor"));
    let status = kids.wait_exit("actor", 20, "actor exit after SIGTERM");
    assert!(status.success(), "actor failed after SIGTERM: {status}");
}
