//! TensorBoard event files: a run folder's `updates.jsonl` and `episodes.jsonl`,
//! converted by the real `omt-learner tensorboard` and written line by line through the training
//! loop's hook (`TbWriter::update_line` / `episode_line`), read back by TensorBoard's own reader
//! (`EventAccumulator`, in the venv that `deploy/setup.sh` makes): every scalar is there, under its
//! CleanRL name, at step = frames, with its value (as f32, the format's precision).

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

use omt_learner::train::accounting::Counters;
use omt_learner::train::tb::{self, TbWriter};
use omt_learner::train::update::Health;
use omt_tests::bin;
use omt_tests::process::output_within;
use serde_json::{json, Value};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(p.exists(), "{} is missing: run deploy/setup.sh first (it installs tensorboard)", p.display());
    p
}

/// Replaces every number under `v` with a distinct one, so a value read back under the wrong tag
/// shows.
fn vary(v: &mut Value, next: &mut f64) {
    match v {
        Value::Number(_) => {
            *next += 1.0;
            *v = json!(*next * 0.37 - 5.0);
        }
        Value::Object(map) => map.values_mut().for_each(|x| vary(x, next)),
        Value::Array(items) => items.iter_mut().for_each(|x| vary(x, next)),
        _ => {}
    }
}

/// An `updates.jsonl` line with every key the training loop writes (the learning-health object and
/// the counters from their own types), numbers all distinct; `learns = false` is a consume-only
/// update, whose loss fields are null.
fn update_line(update: u64, frames: u64, learns: bool, next: &mut f64) -> Value {
    let health = Health {
        action_probs: vec![0.0; 9],
        update_ratio: [("f_v", 0.0), ("f_m", 0.0), ("transformer", 0.0), ("head", 0.0)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect(),
        ..Health::default()
    };
    let stats = |x: Value| if learns { x } else { Value::Null };
    let mut line = json!({
        "elapsed_s": 0.0, "fps": 0.0, "lr": 0.0,
        "policy_loss": stats(json!(0.0)), "value_loss": stats(json!(0.0)),
        "entropy": stats(json!(0.0)), "grad_norm": stats(json!(0.0)),
        "health": stats(serde_json::to_value(&health).unwrap()),
        "rollouts": 0, "steps": 0, "policy_lag_mean": 0.0, "policy_lag_max": 0,
        "actor_version_max": 0, "weights_version": 0, "queued": 0, "dropped_in_queue": 0,
        "counters": serde_json::to_value(Counters::default()).unwrap(),
        "loop_s": { "wait": 0.0, "build": 0.0, "update": 0.0, "publish": 0.0, "write": 0.0,
                    "checkpoint": 0.0, "other": 0.0 },
        "actors_active": 0, "publish_interval_ms": 0,
    });
    vary(&mut line, next);
    line["update"] = json!(update);
    line["frames"] = json!(frames);
    line
}

fn episode_line(i: u64, frames: u64) -> Value {
    json!({
        "frames": frames, "actor": 1, "env": i % 4, "scene": "FloorPlan1", "target": "Toaster",
        "return": 0.5 * i as f64 - 1.0, "length": 3 + i, "success": i % 3 == 0,
        "spl": if i % 3 == 0 { 1.0 / (1 + i) as f64 } else { 0.0 }, "policy_version": i / 2,
    })
}

/// Points of each tag, values as the f32 the format stores.
type Points = BTreeMap<String, Vec<(u64, f32)>>;

fn add(points: &mut Points, parsed: Option<(u64, Vec<(String, f64)>)>) {
    let (step, scalars) = parsed.expect("a line with frames");
    for (tag, v) in scalars {
        points.entry(tag).or_default().push((step, v as f32));
    }
}

#[test]
fn tensorboard_reads_back_every_scalar_of_a_run() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("quick__omt__0__1");
    std::fs::create_dir_all(&run).unwrap();
    let mut next = 0.0;
    let updates: Vec<Value> = (1..=6u64).map(|u| update_line(u, 80 * u, u != 4, &mut next)).collect();
    let episodes: Vec<Value> = (0..10u64).map(|i| episode_line(i, 40 * i + 25)).collect();
    let jsonl = |lines: &[Value]| lines.iter().map(|l| format!("{l}\n")).collect::<String>();
    std::fs::write(run.join("updates.jsonl"), jsonl(&updates)).unwrap();
    std::fs::write(run.join("episodes.jsonl"), jsonl(&episodes)).unwrap();

    // After the fact, with the binary.
    let o = output_within(
        Command::new(bin("omt-learner")).arg("tensorboard").arg(&run),
        120,
        "omt-learner tensorboard",
    );
    assert!(o.status.success(), "omt-learner tensorboard: {}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.contains("6 update and 10 episode lines"), "{stdout}");
    // As the training loop will: one call beside each JSONL write.
    let live = dir.path().join("live");
    {
        let mut w = TbWriter::create(&live).unwrap();
        for u in &updates {
            w.update_line(u).unwrap();
        }
        for e in &episodes {
            w.episode_line(e).unwrap();
        }
    }

    let mut expected = Points::new();
    updates.iter().for_each(|l| add(&mut expected, tb::update_scalars(l)));
    episodes.iter().for_each(|l| add(&mut expected, tb::episode_scalars(l)));

    let converted = run.join(tb::TB_DIR);
    let mut read = Command::new(python());
    read.arg(repo().join("tests/tensorboard_read.py")).arg(&converted).arg(&live);
    let o = output_within(&mut read, 300, "tests/tensorboard_read.py");
    assert!(o.status.success(), "tensorboard_read.py: {}", String::from_utf8_lossy(&o.stderr));
    let read: BTreeMap<String, BTreeMap<String, Vec<(u64, f64)>>> =
        serde_json::from_slice(&o.stdout).unwrap();
    for folder in [&converted, &live] {
        // Python prints the f32 as a double; back to f32 it is exact.
        let got: Points = read[&folder.display().to_string()]
            .iter()
            .map(|(tag, points)| (tag.clone(), points.iter().map(|&(s, v)| (s, v as f32)).collect()))
            .collect();
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            expected.keys().collect::<Vec<_>>(),
            "{}",
            folder.display()
        );
        for (tag, points) in &expected {
            assert_eq!(&got[tag], points, "{tag} in {}", folder.display());
        }
    }

    // Every number of the lines is a scalar (frames is the step), and the names follow CleanRL.
    let mut leaves = BTreeSet::new();
    fn walk(path: String, v: &Value, out: &mut BTreeSet<String>) {
        match v {
            Value::Object(m) => m.iter().for_each(|(k, x)| walk(format!("{path}/{k}"), x, out)),
            Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| walk(format!("{path}/{i}"), x, out)),
            Value::Number(_) | Value::Bool(_) => {
                out.insert(path);
            }
            _ => {}
        }
    }
    updates.iter().for_each(|l| walk("u".into(), l, &mut leaves));
    leaves.remove("u/frames");
    let episode_fields = ["return", "length", "success", "spl"];
    assert_eq!(expected.len(), leaves.len() + episode_fields.len(), "one tag per number");
    for tag in [
        "charts/episodic_return",
        "charts/episodic_length",
        "charts/success",
        "charts/SPL",
        "charts/SPS",
        "charts/learning_rate",
        "charts/updates",
        "charts/policy_lag_mean",
        "charts/policy_lag_max",
        "charts/queued",
        "charts/counters/accepted",
        "charts/counters/frames",
        "charts/loop_s/update",
        "losses/policy_loss",
        "losses/value_loss",
        "losses/entropy",
        "losses/grad_norm",
        "losses/explained_variance",
        "losses/clipfrac",
        "losses/entropy_per_step",
        "losses/advantage_mean",
        "losses/advantage_std",
        "losses/grad_norm_clipped",
        "losses/behaviour_log_ratio",
        "losses/dead_head_units",
        "losses/action_probs/Done",
        "losses/action_probs/MoveAhead",
        "losses/update_ratio/transformer",
    ] {
        assert!(expected.contains_key(tag), "no {tag}");
    }
    // The consume-only update has no loss points; the others do, at their frames.
    let steps: Vec<u64> = expected["losses/value_loss"].iter().map(|p| p.0).collect();
    assert_eq!(steps, [80, 160, 240, 400, 480]);
    assert_eq!(expected["charts/success"].len(), 10);
}
