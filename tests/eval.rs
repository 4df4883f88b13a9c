//! `omt-learner eval` and `omt-learner figure` as a user runs them: on two tiny evaluation rooms built by
//! the real `omt-sim build`, with a checkpoint of a freshly initialised omt-4 written in the learner's
//! checkpoint format (an untrained network acts as well as a trained one for what is checked here).
//!
//! Checked: the same seed gives identical episodes whether run in one process or two, with 1 or 4
//! environments per model call; the summary agrees with the episode lines; `--model random` needs no
//! checkpoint; bad inputs fail with the input named and the fix; both figures write PNGs of the size
//! they report.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use omt_common::config::{Config, Preset};
use omt_learner::train::checkpoint::{self, Checkpoint, Meta};
use serde_json::Value;

const ROOMS: &str = "FloorPlan22,FloorPlan422";

struct Fixture {
    _tmp: tempfile::TempDir,
    dir: PathBuf,
    rooms: PathBuf,
    ckpt: PathBuf,
}

fn fixture() -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_owned();
    let rooms = dir.join("rooms");
    omt_tests::build_tiny_rooms(&rooms, ROOMS);
    let mut config = Config::preset(Preset::Quick);
    config.env.dataset_dir = rooms.clone();
    let meta = omt_sim::dataset::read_meta(&omt_sim::dataset::room_path(&rooms, "FloorPlan22")).unwrap();
    tch::manual_seed(3);
    let model = omt_sim::relations::build_model(
        &config.model,
        meta.key.feature_dim as i64,
        tch::Device::Cpu,
        meta.key.scene_seed,
    )
    .unwrap();
    let mut tensors: Vec<(String, tch::Tensor)> =
        model.var_store().variables().into_iter().map(|(n, t)| (n, t.detach().copy())).collect();
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let ckpt = Checkpoint {
        meta: Meta {
            format: checkpoint::FORMAT_VERSION,
            frames: 1000,
            updates: 10,
            weights_version: 10,
            epoch: 1,
            lr: 7e-4,
            counters: Default::default(),
            config_toml: config.to_toml(),
            metrics: None,
            checksum: 0,
        },
        model: tensors,
        optimizer: Vec::new(),
    };
    let run = dir.join("run");
    let ckpt = checkpoint::write(&run, &ckpt).unwrap();
    Fixture { _tmp: tmp, dir, rooms, ckpt }
}

fn learner(args: &[&str]) -> Output {
    let mut cmd = Command::new(omt_tests::bin("omt-learner"));
    cmd.args(args).env("RUST_LOG", "warn");
    omt_tests::process::output_within(&mut cmd, 600, &format!("omt-learner {args:?}"))
}

fn ok(args: &[&str]) -> String {
    let out = learner(args);
    assert!(out.status.success(), "omt-learner {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn fails(args: &[&str], wanted: &[&str]) {
    let out = learner(args);
    assert!(!out.status.success(), "omt-learner {args:?} should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    for w in wanted {
        assert!(err.contains(w), "omt-learner {args:?}: the error lacks {w:?}:\n{err}");
    }
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    assert!(bytes.len() > 1000, "{} is nearly empty", path.display());
    (be(16), be(20))
}

#[test]
fn eval_is_deterministic_over_workers_and_batch_and_reports_what_it_ran() {
    let f = fixture();
    let (ckpt, rooms) = (s(&f.ckpt), s(&f.rooms));
    let out = |name: &str| s(&f.dir.join(name));
    let base = ["eval", "--checkpoint", &ckpt, "--dataset", &rooms, "--scenes", ROOMS, "--episodes", "3"];
    let runs = [
        ("one", vec!["--envs", "4"]),
        ("two", vec!["--envs", "4", "--workers", "2"]),
        ("single", vec!["--envs", "1"]),
    ];
    for (name, extra) in &runs {
        let mut args: Vec<&str> = base.to_vec();
        args.extend(extra.iter().copied());
        let o = out(name);
        args.extend(["--out", &o]);
        let stdout = ok(&args);
        assert!(stdout.contains("| **all** |"), "the markdown table is printed:\n{stdout}");
    }
    let read = |name: &str| std::fs::read_to_string(f.dir.join(name).join("episodes.jsonl")).unwrap();
    let one = read("one");
    assert_eq!(one, read("two"), "--workers 2 changed the episodes");
    assert_eq!(one, read("single"), "--envs 1 changed the episodes");

    let lines: Vec<Value> = one.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(f.dir.join("one").join("summary.json")).unwrap())
            .unwrap();
    let tasks = summary["tasks"].as_u64().unwrap() as usize;
    assert!(tasks >= 2, "both rooms have targets: {summary}");
    assert_eq!(lines.len(), tasks * 3);
    assert_eq!(summary["all"]["overall"]["episodes"].as_u64(), Some(lines.len() as u64));
    let successes = lines.iter().filter(|l| l["success"].as_bool().unwrap()).count();
    let sr = summary["all"]["overall"]["sr"].as_f64().unwrap();
    assert!((sr - 100.0 * successes as f64 / lines.len() as f64).abs() < 1e-9, "{sr} vs {successes}");
    let long = lines.iter().filter(|l| l["d_star"].as_u64().unwrap() >= 5).count();
    assert_eq!(summary["long"]["overall"]["episodes"].as_u64(), Some(long as u64));
    for l in &lines {
        let (d, len) = (l["d_star"].as_u64().unwrap(), l["length"].as_u64().unwrap());
        let actions = l["actions"].as_array().unwrap();
        assert!(d > 0, "a start with d* = 0: {l}");
        assert!(len as usize == actions.len() && len <= 300, "{l}");
        let done = actions.last().and_then(Value::as_u64) == Some(8);
        assert!(done || len == 300, "an episode ends with Done or at the cap: {l}");
        assert_eq!(l["moves"].as_u64().unwrap(), len - u64::from(done));
    }
    let md = std::fs::read_to_string(f.dir.join("one").join("summary.md")).unwrap();
    assert!(md.contains("kitchen") && md.contains("bathroom"), "{md}");

    // Another seed gives other episodes; random needs no checkpoint.
    let other = out("seed1");
    let mut args: Vec<&str> = base.to_vec();
    args.extend(["--seed", "1", "--out", &other]);
    ok(&args);
    assert_ne!(one, read("seed1"));
    let random = out("random");
    ok(&[
        "eval",
        "--model",
        "random",
        "--dataset",
        &rooms,
        "--scenes",
        ROOMS,
        "--episodes",
        "4",
        "--out",
        &random,
    ]);
    let rs: Value =
        serde_json::from_str(&std::fs::read_to_string(f.dir.join("random").join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(rs["model"], "random");
}

#[test]
fn bad_inputs_name_the_input_and_the_fix() {
    let f = fixture();
    let (ckpt, rooms) = (s(&f.ckpt), s(&f.rooms));
    let missing = s(&f.dir.join("nope.safetensors"));
    fails(
        &["eval", "--checkpoint", &missing, "--dataset", &rooms, "--scenes", ROOMS],
        &["nope.safetensors", "fix"],
    );
    let bad = f.dir.join("bad.safetensors");
    std::fs::write(&bad, b"this is not a checkpoint, only some text long enough to parse").unwrap();
    fails(
        &["eval", "--checkpoint", &s(&bad), "--dataset", &rooms, "--scenes", ROOMS],
        &["bad.safetensors", "fix"],
    );
    fails(
        &["eval", "--checkpoint", &ckpt, "--dataset", &rooms],
        &["omt-sim build --scenes eval", "FloorPlan"],
    );
    fails(
        &["eval", "--checkpoint", &ckpt, "--dataset", &rooms, "--scenes", "FloorPlan999"],
        &["FloorPlan999"],
    );
    fails(
        &["eval", "--checkpoint", &ckpt, "--dataset", &rooms, "--scenes", ROOMS, "--episodes", "0"],
        &["--episodes 0"],
    );
    fails(&["eval", "--model", "transformer9000", "--dataset", &rooms], &["transformer9000", "random"]);
    // The device is checked before any work, and said at start.
    fails(
        &["eval", "--model", "random", "--dataset", &rooms, "--scenes", ROOMS, "--device", "gpu"],
        &["'gpu' for '--device", "\"gpu\"", "\"auto\""],
    );
    if !tch::Cuda::is_available() {
        fails(
            &["eval", "--model", "random", "--dataset", &rooms, "--scenes", ROOMS, "--device", "cuda"],
            &["--device cuda", "\"cuda\" was asked for", "fix"],
        );
    }
    let out = s(&f.dir.join("auto-eval"));
    let mut auto = Command::new(omt_tests::bin("omt-learner"));
    auto.args(["eval", "--model", "random", "--dataset", &rooms])
        .args(["--scenes", "FloorPlan422", "--episodes", "1"])
        .args(["--device", "auto", "--workers", "2", "--out", &out])
        .env("RUST_LOG", "info");
    let o = omt_tests::process::output_within(&mut auto, 600, "omt-learner eval --device auto");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let want = if tch::Cuda::is_available() { "eval: device cuda:0 (" } else { "eval: device cpu (" };
    assert!(err.contains(want) && err.contains("libtorch_cuda"), "{err}");
    // The rooms were built at 1.5 m; a run at 1.0 m would disagree with their d*.
    let near = f.dir.join("near.toml");
    std::fs::write(&near, "[env]\nvisibility_distance = 1.0\n").unwrap();
    fails(
        &["eval", "--model", "random", "--config", &s(&near), "--dataset", &rooms, "--scenes", ROOMS],
        &["FloorPlan22", "visibility distance 1.5 m", "is 1 m", "omt-sim build --visibility-distance 1"],
    );
    // Rooms built at 1.0 m carry it in their key and evaluate under that config.
    let near_rooms = f.dir.join("near-rooms");
    omt_tests::build_tiny_rooms_with(&near_rooms, "FloorPlan422", &["--visibility-distance", "1.0"]);
    let meta =
        omt_sim::dataset::read_meta(&omt_sim::dataset::room_path(&near_rooms, "FloorPlan422")).unwrap();
    assert_eq!(meta.key.visibility_distance, 1.0);
    let out = s(&f.dir.join("near-eval"));
    let near_args = ["--model", "random", "--config", &s(&near), "--dataset", &s(&near_rooms)];
    ok(&[&["eval"][..], &near_args, &["--scenes", "FloorPlan422", "--episodes", "2", "--out", &out]]
        .concat());
    fails(
        &["eval", "--model", "random", "--dataset", &s(&near_rooms), "--scenes", "FloorPlan422"],
        &["FloorPlan422", "visibility distance 1 m", "is 1.5 m", "set env.visibility_distance = 1"],
    );
    fails(
        &[
            "figure",
            "attention",
            "--method",
            "random",
            "--dataset",
            &rooms,
            "--scene",
            "FloorPlan22",
            "--target",
            "Toaster",
        ],
        &["no Transformer attention"],
    );
    fails(
        &random_trajectory(&rooms, &["--scene", "FloorPlan22", "--target", "Sink"]),
        &["Sink", "pick one of"],
    );
}

#[test]
fn figures_write_pngs_of_the_reported_size() {
    let f = fixture();
    let (ckpt, rooms) = (s(&f.ckpt), s(&f.rooms));
    let traj = f.dir.join("traj.png");
    let method = format!("OMT-4={ckpt}");
    let stdout = ok(&[
        "figure",
        "trajectory",
        "--method",
        &method,
        "--method",
        "random",
        "--dataset",
        &rooms,
        "--scene",
        "FloorPlan22",
        "--target",
        "Toaster",
        "--out",
        &s(&traj),
    ]);
    let report: Value = serde_json::from_str(stdout.trim()).unwrap();
    let (w, h) = png_size(&traj);
    assert_eq!((w as u64, h as u64), (report["width"].as_u64().unwrap(), report["height"].as_u64().unwrap()));
    assert!(w >= 400 && h >= 300, "{w}x{h}");
    let eps = report["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!(eps[0][0], "OMT-4");
    assert_eq!(eps[0][1]["start"], eps[1][1]["start"], "every method starts where the others do");

    let att = f.dir.join("att.png");
    let stdout = ok(&[
        "figure",
        "attention",
        "--method",
        &ckpt,
        "--dataset",
        &rooms,
        "--scene",
        "FloorPlan422",
        "--target",
        "Sink",
        "--out",
        &s(&att),
    ]);
    let report: Value = serde_json::from_str(stdout.trim()).unwrap();
    let steps = report["episodes"][0][1]["length"].as_u64().unwrap() as usize;
    let (_, _, ew, eh) = omt_learner::eval::figures::attention_layout(steps, 4);
    assert_eq!(png_size(&att), (ew as u32, eh as u32), "the quick preset's omt has 4 slots");
    let values: Value =
        serde_json::from_str(&std::fs::read_to_string(att.with_extension("json")).unwrap()).unwrap();
    let rows = values["attention"].as_array().unwrap();
    assert_eq!(rows.len(), steps);
    for (step, row) in rows.iter().enumerate() {
        let row: Vec<f64> = row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-4, "step {step}: attention sums to 1: {row:?}");
        assert!(
            row.iter().skip(step + 1).all(|&v| v == 0.0),
            "step {step}: empty slots get no weight: {row:?}"
        );
    }
}

/// `--pick-from` chooses the episode by its stated rule (the median-length success with d* >= the
/// minimum; ties by index) and replays exactly that evaluation episode: same room, target, start, length
/// and actions, under the evaluation's seed read from its summary.json.
#[test]
fn a_figure_picks_its_episode_by_the_rule_and_replays_it() {
    let f = fixture();
    let rooms = s(&f.rooms);
    let out = f.dir.join("pick-eval");
    // A seed other than the figure's default, so that taking it from summary.json is what makes it replay.
    ok(&["eval", "--model", "random", "--dataset", &rooms, "--scenes", "FloorPlan22", "--episodes", "4"]
        .iter()
        .copied()
        .chain(["--seed", "7", "--out", &s(&out)])
        .collect::<Vec<_>>());
    let file = out.join("episodes.jsonl");
    // The rule reads `success`: mark every episode a success, so the choice does not hang on a random
    // agent's luck (the replay is checked on whatever the episode did).
    let lines: Vec<Value> = std::fs::read_to_string(&file)
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: Value = serde_json::from_str(l).unwrap();
            v["success"] = Value::Bool(true);
            v
        })
        .collect();
    std::fs::write(&file, lines.iter().map(|v| format!("{v}\n")).collect::<String>()).unwrap();
    let min_d = 3;
    let mut candidates: Vec<&Value> =
        lines.iter().filter(|v| v["d_star"].as_u64().unwrap() >= min_d).collect();
    assert!(!candidates.is_empty(), "no start of d* >= {min_d} in {lines:?}");
    candidates.sort_by_key(|v| (v["length"].as_u64().unwrap(), v["index"].as_u64().unwrap()));
    let want = candidates[(candidates.len() - 1) / 2];

    let png = f.dir.join("picked.png");
    let min_d_s = min_d.to_string();
    let (file_s, png_s) = (s(&file), s(&png));
    let stdout =
        ok(&random_trajectory(&rooms, &["--pick-from", &file_s, "--min-d-star", &min_d_s, "--out", &png_s]));
    let report: Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(report["picked"]["index"], want["index"], "{report}");
    assert_eq!(report["picked"]["candidates"].as_u64(), Some(candidates.len() as u64));
    let played = &report["episodes"][0][1];
    for field in ["scene", "target", "start", "length", "actions"] {
        assert_eq!(
            played[field], want[field],
            "{field}: the figure's episode is not the evaluation's: {report}"
        );
    }
    // Nothing qualifies: the error names the file and the fix.
    fails(
        &random_trajectory(&rooms, &["--pick-from", &file_s, "--min-d-star", "1000"]),
        &["episodes.jsonl", "1000", "--min-d-star"],
    );
    // --pick-from sets the room itself.
    fails(
        &["figure", "trajectory", "--method", "random", "--pick-from", &s(&file), "--scene", "FloorPlan22"],
        &["--scene"],
    );
}

/// `omt-learner figure trajectory --method random --dataset ROOMS` with `extra` options.
fn random_trajectory<'a>(rooms: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut args = vec!["figure", "trajectory", "--method", "random", "--dataset", rooms];
    args.extend_from_slice(extra);
    args
}
