//! `omt-learner oracle` as a user runs it, on two tiny rooms built by the real `omt-sim build`, beside
//! `omt-learner eval --model random` on the same rooms and seed.
//!
//! Checked: the oracle acts on exactly eval's starts; its SR is at least Random's and its SPL in
//! (0, 100]; every greedy episode ends with Done and collects V*(start) in the real environment; with
//! the paper's default rewards the immediate-Done share is printed and written; a bad input names the
//! fix. Every run sits under a deadline and is killed when it passes.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use omt_common::config::{Config, Preset};
use serde_json::Value;

const ROOMS: &str = "FloorPlan22,FloorPlan422";

/// Runs `omt-learner args` with a deadline; returns (success, stdout, stderr).
fn learner(args: &[&str], secs: u64) -> (bool, String, String) {
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.args(args).env("RUST_LOG", "warn");
    let out = omt_tests::process::output_within(&mut cmd, secs, &format!("omt-learner {args:?}"));
    let text = |b: Vec<u8>| String::from_utf8(b).expect("UTF-8 output");
    (out.status.success(), text(out.stdout), text(out.stderr))
}

fn ok(args: &[&str]) -> String {
    let (success, stdout, stderr) = learner(args, 300);
    assert!(success, "omt-learner {args:?} failed:\n{stderr}");
    stdout
}

fn json(path: PathBuf) -> Value {
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap_or_else(|e| panic!("{path:?}: {e}"))
}

fn lines(path: PathBuf) -> Vec<Value> {
    std::fs::read_to_string(path).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn the_oracle_acts_on_evals_starts_and_beats_random() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let rooms = dir.join("rooms");
    omt_tests::build_tiny_rooms(&rooms, ROOMS);
    let write = |name: &str, mut config: Config| {
        config.env.dataset_dir = rooms.clone();
        let path = dir.join(name);
        std::fs::write(&path, config.to_toml()).unwrap();
        s(&path)
    };
    let paper = write("paper.toml", Config::default());
    let quick = write("quick.toml", Config::preset(Preset::Quick));
    let out = |name: &str| s(&dir.join(name));

    let (o, r, q) = (out("oracle"), out("random"), out("oracle-quick"));
    let stdout = ok(&["oracle", "--config", &paper, "--scenes", ROOMS, "--episodes", "6", "--out", &o]);
    for want in
        ["| **all** |", "immediate Done", "| **kitchen** |", "| **bathroom** |", "gamma 0.7", "clipped"]
    {
        assert!(stdout.contains(want), "the printed report lacks {want:?}:\n{stdout}");
    }
    assert_eq!(std::fs::read_to_string(dir.join("oracle/summary.md")).unwrap(), stdout);
    ok(&[
        "eval",
        "--model",
        "random",
        "--dataset",
        &s(&rooms),
        "--scenes",
        ROOMS,
        "--episodes",
        "6",
        "--out",
        &r,
    ]);

    let (os, rs) = (json(dir.join("oracle/summary.json")), json(dir.join("random/summary.json")));
    let (oe, re) = (lines(dir.join("oracle/episodes.jsonl")), lines(dir.join("random/episodes.jsonl")));
    assert_eq!(os["tasks"], rs["tasks"]);
    assert_eq!(oe.len(), re.len());
    for (a, b) in oe.iter().zip(&re) {
        for key in ["index", "scene", "target", "rank", "start", "d_star"] {
            assert_eq!(a[key], b[key], "the oracle's episode differs from eval's in {key}: {a} vs {b}");
        }
    }
    let sr = |v: &Value| v["all"]["overall"]["sr"].as_f64().unwrap();
    let spl = os["all"]["overall"]["spl"].as_f64().unwrap();
    assert!(sr(&os) >= sr(&rs), "oracle SR {} < random SR {}", sr(&os), sr(&rs));
    assert!(spl > 0.0 && spl <= 100.0 + 1e-9, "oracle SPL {spl}");
    assert!(spl <= sr(&os) + 1e-9, "SPL never exceeds SR: {os}");
    assert_eq!(os["rewards"]["success_reward"].as_f64(), Some(1.0), "clipped success: {os}");
    assert_eq!(os["capped"].as_u64(), Some(0), "the optimum never wanders to the cap");
    assert!(os["max_value_gap"].as_f64().unwrap() < 1e-9, "{os}");
    let done = &os["immediate_done"][0];
    assert_eq!(done["group"], "all");
    assert_eq!(done["starts"].as_u64(), Some(oe.len() as u64));
    let share = done["done_preferred"].as_f64().unwrap();
    assert!((0.0..=100.0).contains(&share), "{done}");
    let late = done["late_give_up"].as_f64().unwrap();
    assert!(
        (sr(&os) + share + late - 100.0).abs() < 1e-6,
        "SR, immediate Done and late give-up make 100 %: {os}"
    );
    let preferred = oe.iter().filter(|e| e["done_preferred"].as_bool().unwrap()).count();
    assert!((share - 100.0 * preferred as f64 / oe.len() as f64).abs() < 1e-9, "{share} vs {preferred}");
    for e in &oe {
        let actions = e["actions"].as_array().unwrap();
        assert_eq!(actions.last().and_then(Value::as_u64), Some(8), "every episode ends with Done: {e}");
        let (v, g) = (e["value"].as_f64().unwrap(), e["discounted_return"].as_f64().unwrap());
        assert!((v - g).abs() < 1e-9, "the environment paid {g}, the oracle promised {v}: {e}");
        if e["success"].as_bool().unwrap() {
            assert!(e["moves"].as_u64().unwrap() >= e["d_star"].as_u64().unwrap(), "{e}");
        }
    }

    // The quick preset's S_bbox x5 and progress reward are another reward: solved for it, on the same
    // starts, and every step the environment paid equals the model's (the oracle checks it bit for bit).
    ok(&["oracle", "--config", &quick, "--scenes", ROOMS, "--episodes", "6", "--out", &q]);
    let qs = json(dir.join("oracle-quick/summary.json"));
    assert_eq!(qs["rewards"]["bbox_reward_scale"].as_f64(), Some(5.0));
    assert!((qs["rewards"]["progress_reward"].as_f64().unwrap() - 0.1).abs() < 1e-6, "{qs}");
    assert!(qs["max_value_gap"].as_f64().unwrap() < 1e-9, "{qs}");
    assert!(sr(&qs) >= sr(&rs), "{qs}");

    let (success, _, stderr) =
        learner(&["oracle", "--config", &paper, "--scenes", ROOMS, "--episodes", "0"], 60);
    assert!(!success && stderr.contains("--episodes 0"), "{stderr}");
    let (success, _, stderr) = learner(&["oracle", "--config", &paper, "--scenes", "FloorPlan23"], 60);
    assert!(!success && stderr.contains("omt-sim build --scenes"), "{stderr}");
}
