//! Evaluation during training as a user runs it: `omt-learner train --serial` on a tiny training room
//! with `eval.every_frames` set, its evaluations done by real child `omt-learner eval` processes on a
//! tiny val room, both built by the real `omt-sim build`.
//!
//! Checked: which frame counts trigger an evaluation (one per multiple of `every_frames`, at the first
//! update at or past it); that a stop leaves the evaluation it just triggered pending and the resumed
//! run evaluates it on the stopped run's snapshot, none repeated and none lost; that `val.jsonl`,
//! TensorBoard (live and rebuilt), `summary.json`, `curves.png` and `best.safetensors` (the line with the best SR) agree;
//! that an evaluation never reads an eval room (the dataset folder holds none, and a config naming one
//! is refused with the room and the fix); and that failing evaluations are recorded and counted while
//! the training finishes.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

use omt_common::objects::{split_of, Split};
use omt_tests::process::{lines, output_within, summary, tiny_config};
use serde_json::Value;

const EVERY: u64 = 100;
const TOTAL: u64 = 500;

fn train(config: &Path, run_dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.args(["train", "--serial", "--config"]).arg(config).arg("--run-dir").arg(run_dir).args(extra);
    output_within(&mut cmd, 300, "omt-learner train --serial")
}

fn snapshots(run_dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(run_dir.join("val"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with("snapshot-"))
                .collect()
        })
        .unwrap_or_default();
    names.sort();
    names
}

fn evals(v: &[Value]) -> Vec<u64> {
    v.iter().map(|l| l["eval"].as_u64().unwrap()).collect()
}

#[test]
fn evaluations_follow_the_schedule_across_a_resume_and_failures_never_stop_training() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    // One training room and one val room; no eval room exists for anything to read.
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401,FloorPlan421");
    let extra = format!(
        "\n[a3c]\ntotal_frames = {TOTAL}\n[eval]\nevery_frames = {EVERY}\nrooms = [\"FloorPlan421\"]\nepisodes = 2\n"
    );
    let config = tiny_config(tmp.path(), &rooms, "val-during", &extra);
    let run_dir = tmp.path().join("run");

    // Run 1 stops at 200 frames: the update that reaches 200 also triggers evaluation 2, so that one is
    // pending at the stop, never started; evaluation 1 is done or was running (then it is pending too).
    let out = train(&config, &run_dir, &["--max-frames", "200"]);
    assert!(out.status.success(), "run 1 failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let s1 = summary(&run_dir);
    let frames1 = s1["frames"].as_u64().unwrap();
    assert!((200..280).contains(&frames1), "{s1}");
    let done1 = evals(&lines(&run_dir.join("val.jsonl")));
    let pending1 = snapshots(&run_dir);
    assert!(pending1.contains(&"snapshot-000002.safetensors".to_owned()), "{pending1:?}");
    assert!(!done1.contains(&2), "evaluation 2 was never started: {done1:?}");
    assert_eq!(
        done1.len() + pending1.len(),
        2,
        "each triggered evaluation is done or pending: {done1:?} {pending1:?}"
    );
    assert_eq!(s1["val"]["pending"].as_u64().unwrap() as usize, pending1.len(), "{s1}");

    // Run 2 resumes to the end of the budget and waits for the evaluations still to do.
    let out = train(&config, &run_dir, &["--resume"]);
    assert!(out.status.success(), "run 2 failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let s2 = summary(&run_dir);
    let frames2 = s2["frames"].as_u64().unwrap();
    assert!(frames2 >= TOTAL, "{s2}");
    let val = lines(&run_dir.join("val.jsonl"));
    let mut ks = evals(&val);
    ks.sort();
    assert_eq!(
        ks,
        (1..=frames2 / EVERY).collect::<Vec<_>>(),
        "one evaluation per multiple, none repeated or lost"
    );
    for l in &val {
        assert!(l.get("error").is_none(), "{l}");
        let (k, frames) = (l["eval"].as_u64().unwrap(), l["frames"].as_u64().unwrap());
        assert_eq!(l["due_frames"].as_u64().unwrap(), k * EVERY, "{l}");
        // The first update at or past k x EVERY (an update is at most 16 x 5 frames here).
        assert!((k * EVERY..k * EVERY + 80).contains(&frames), "{l}");
        assert_eq!(l["episodes"].as_u64().unwrap(), 2 * 4, "2 episodes x the bathroom's 4 targets: {l}");
        for room in l["rooms"].as_array().unwrap() {
            let n: u32 = room.as_str().unwrap().trim_start_matches("FloorPlan").parse().unwrap();
            assert_eq!(split_of(n), Some(Split::Val), "{l}");
        }
    }
    // Evaluation 2 ran on run 1's snapshot: weights from before the stop.
    let two = val.iter().find(|l| l["eval"] == 2).unwrap();
    assert!(two["frames"].as_u64().unwrap() <= frames1, "{two} after a stop at {frames1}");
    assert!(snapshots(&run_dir).is_empty(), "no snapshot left: {:?}", snapshots(&run_dir));
    assert_eq!(s2["val"]["done"].as_u64().unwrap() as usize, val.len(), "{s2}");
    assert_eq!((s2["val"]["failed"].as_u64(), s2["val"]["pending"].as_u64()), (Some(0), Some(0)), "{s2}");

    // best.safetensors holds the weights of the last line marked best, which has the highest SR.
    let sr = |l: &Value| l["sr"].as_f64().unwrap();
    let best_sr = val.iter().map(sr).fold(f64::MIN, f64::max);
    let marked: Vec<&Value> = val.iter().filter(|l| l["best"] == true).collect();
    let last_best = marked.iter().max_by_key(|l| l["eval"].as_u64()).unwrap();
    assert_eq!(sr(last_best), best_sr, "{val:?}");
    let best = omt_learner::train::checkpoint::read(&run_dir.join("best.safetensors")).unwrap();
    assert_eq!(best.meta.frames, last_best["frames"].as_u64().unwrap());
    assert_eq!(s2["val"]["best_sr"].as_f64(), Some(best_sr), "{s2}");

    // TensorBoard has the scalars; curves.png draws them.
    let tb: Vec<u8> = std::fs::read_dir(run_dir.join("tb"))
        .unwrap()
        .flat_map(|e| std::fs::read(e.unwrap().path()).unwrap())
        .collect();
    assert!(tb.windows(6).any(|w| w == b"val/sr") && tb.windows(7).any(|w| w == b"val/spl"));
    let png = tmp.path().join("curves.png");
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.arg("plot").arg(&run_dir).arg("--out").arg(&png);
    let out = output_within(&mut cmd, 60, "omt-learner plot");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::metadata(&png).unwrap().len() > 0);
    // `omt-learner tensorboard` rebuilds the event file with every evaluation in it.
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.arg("tensorboard").arg(&run_dir);
    let out = output_within(&mut cmd, 60, "omt-learner tensorboard");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && stdout.contains(&format!(", {} evaluations,", val.len())), "{stdout}");

    // Evaluations on a val room that is not built fail (recorded, counted); the training finishes.
    let failing = tmp.path().join("failing");
    std::fs::create_dir(&failing).unwrap();
    let extra = extra.replace("FloorPlan421", "FloorPlan427").replace(&format!("{TOTAL}"), "250");
    let config = tiny_config(&failing, &rooms, "val-failing", &extra);
    let run_dir = failing.join("run");
    let out = train(&config, &run_dir, &[]);
    assert!(
        out.status.success(),
        "a failing evaluation stopped the training:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&run_dir);
    let val = lines(&run_dir.join("val.jsonl"));
    assert_eq!(evals(&val), vec![1, 2], "{val:?}");
    for l in &val {
        let e = l["error"].as_str().unwrap();
        assert!(e.contains("eval-00000") && e.contains(".log"), "the error names the log: {e}");
        let log = std::fs::read_to_string(
            run_dir.join("val").join(format!("eval-{:06}.log", l["eval"].as_u64().unwrap())),
        )
        .unwrap();
        assert!(log.contains("FloorPlan427") && log.contains("omt-sim build"), "{log}");
    }
    assert_eq!((s["val"]["failed"].as_u64(), s["val"]["done"].as_u64()), (Some(2), Some(0)), "{s}");
    assert!(!run_dir.join("best.safetensors").exists());
}

#[test]
fn a_config_that_evaluates_on_an_eval_room_is_refused_naming_the_room_and_the_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let config = tiny_config(
        tmp.path(),
        &tmp.path().join("rooms"),
        "val-refused",
        "\n[eval]\nevery_frames = 1000\nrooms = [\"FloorPlan21\", \"FloorPlan323\"]\n",
    );
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.args(["train", "--serial", "--config"]).arg(&config);
    let out = output_within(&mut cmd, 60, "omt-learner train with an eval room");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("eval.rooms") && err.contains("FloorPlan323") && err.contains("unseen"), "{err}");
    assert!(err.contains("val rooms only") && err.contains("config.toml"), "{err}");
    assert!(!tmp.path().join("runs").exists(), "refused before any run folder: {err}");
}
