//! `omt-learner tables` end to end at a toy budget: two tiny rooms built by the real `omt-sim build`
//! (one to train on, one unseen to evaluate on), Random and OMT-4 trained by real learner and actor
//! processes, both tables written; a second invocation resumes (trains and evaluates nothing again) and
//! writes the same tables; `--report` then writes the tables, status and paired comparisons from the
//! evaluations alone.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;
use std::time::SystemTime;

use omt_common::config::{Config, Preset};

fn modified(p: &Path) -> SystemTime {
    std::fs::metadata(p).unwrap().modified().unwrap()
}

#[test]
fn tables_train_evaluate_and_resume() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan1,FloorPlan22");
    let mut config = Config::preset(Preset::Quick);
    config.env.dataset_dir = rooms;
    config.env.rooms = vec!["FloorPlan1".into()];
    config.run.dir = tmp.path().join("runs");
    let config_path = tmp.path().join("base.toml");
    std::fs::write(&config_path, config.to_toml()).unwrap();
    let out = tmp.path().join("tables");
    let invoke = |config: &Path, episodes: &str| {
        let mut tables = Command::new(omt_tests::bin("omt-learner"));
        tables
            .args(["tables", "--methods", "random,omt-4", "--frames", "150", "--episodes", episodes])
            .args(["--scenes", "FloorPlan22", "--local-actors", "1", "--eval-workers", "1"])
            .arg("--config")
            .arg(config)
            .arg("--out")
            .arg(&out)
            .env("RUST_LOG", "warn");
        // Two short trainings and three evaluations, on a loaded 2-core machine.
        omt_tests::process::output_within(&mut tables, 1200, "omt-learner tables")
    };
    let run_with = |config: &Path| {
        let o = invoke(config, "3");
        assert!(o.status.success(), "omt-learner tables failed:\n{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8(o.stdout).unwrap()
    };
    let run = || run_with(&config_path);
    let first = run();
    let summary = out.join("runs/omt-4__s0/summary.json");
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert!(s["frames"].as_u64().unwrap() >= 150, "{s}");
    let md = std::fs::read_to_string(out.join("tables.md")).unwrap();
    assert_eq!(first.trim(), md.trim());
    for want in
        ["| Random |", "| OMT - 4 hist. |", "71.13 | 26.66 |", "| OMT (full) | - | - |", "6.10 | 1.30 |"]
    {
        assert!(md.contains(want), "tables.md lacks {want:?}:\n{md}");
    }
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("tables.json")).unwrap()).unwrap();
    assert_eq!(rows.as_array().unwrap().len(), 3, "random, omt-4 and the oracle: {rows}");
    // Each evaluation ran 3 episodes per target of FloorPlan22, and the oracle the same episodes.
    let episodes = rows[1]["episodes"].as_u64().unwrap();
    assert!(episodes > 0 && episodes % 3 == 0, "{rows}");
    assert_eq!((rows[2]["method"].as_str(), rows[2]["episodes"].as_u64()), (Some("oracle"), Some(episodes)));
    // The oracle reaches every target; each method's SR is also read as its share of the oracle's.
    let oracle_sr = rows[2]["sr"][0].as_f64().unwrap();
    assert!(oracle_sr > 90.0, "{rows}");
    let omt_sr = rows[1]["sr"][0].as_f64().unwrap();
    let share = format!("| {:.1} |", 100.0 * omt_sr / oracle_sr);
    let omt_line = md.lines().find(|l| l.starts_with("| OMT - 4 hist. |")).unwrap();
    assert!(omt_line.contains(&share), "{share} not in {omt_line}");
    assert!(md.contains("| Oracle (full knowledge, these rewards and gamma) |"), "{md}");

    let (trained, evaluated) = (modified(&summary), modified(&out.join("evals/omt-4__s0/summary.json")));
    let oracle_at = modified(&out.join("evals/oracle/summary.json"));
    let second = run();
    assert_eq!(second, first, "a resumed harness must write the same tables");
    assert_eq!(modified(&summary), trained, "a finished run was trained again");
    assert_eq!(modified(&out.join("evals/omt-4__s0/summary.json")), evaluated, "an evaluation was repeated");
    assert_eq!(modified(&out.join("evals/oracle/summary.json")), oracle_at, "the oracle was solved again");

    // A config whose only change is one omt does not read (the Baseline's history) reuses everything.
    let unread = tmp.path().join("unread.toml");
    let mut c = config.clone();
    c.model.baseline_history = 2;
    std::fs::write(&unread, c.to_toml()).unwrap();
    // The tables (all but the first line, which names the config file) are the same.
    let tables = |md: &str| md.split_once('\n').map(|(_, t)| t.to_owned());
    assert_eq!(tables(&run_with(&unread)), tables(&first), "a change omt does not read changed its table");
    assert_eq!(modified(&summary), trained, "a change omt does not read trained it again");
    // A change omt reads, or another episode count, is refused: the table would mix two settings.
    let read = tmp.path().join("read.toml");
    c.model.dropout = 0.3;
    std::fs::write(&read, c.to_toml()).unwrap();
    for (config, episodes, want) in [
        (read.as_path(), "3", "model.dropout:"),
        (config_path.as_path(), "4", "3 episodes per (room, target), not --eval-seed 0 and --episodes 4"),
    ] {
        let o = invoke(config, episodes);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want) && err.contains("another --out"), "{err}");
    }
    assert_eq!(modified(&summary), trained, "a refused invocation touched the run");

    // The report reads what is there, trains and evaluates nothing, and says what is pending. A second
    // OMT-4 seed is the first one's evaluation copied, its episodes gzipped as a campaign commits them.
    let (s0, s1) = (out.join("evals/omt-4__s0"), out.join("evals/omt-4__s1"));
    std::fs::create_dir_all(&s1).unwrap();
    std::fs::copy(s0.join("summary.json"), s1.join("summary.json")).unwrap();
    let gz = Command::new("gzip").arg("-c").arg(s0.join("episodes.jsonl")).output().unwrap();
    std::fs::write(s1.join("episodes.jsonl.gz"), &gz.stdout).unwrap();
    // The first seed on a second world: its own section beside the main evaluation.
    let w1 = out.join("world1/evals/omt-4__s0");
    std::fs::create_dir_all(&w1).unwrap();
    std::fs::copy(s0.join("summary.json"), w1.join("summary.json")).unwrap();
    std::fs::create_dir_all(out.join("runs/baseline__s1")).unwrap();
    std::fs::write(out.join("runs/baseline__s1/updates.jsonl"), "{\"frames\": 77}\n").unwrap();
    let report = |seeds: &str| {
        let mut c = Command::new(omt_tests::bin("omt-learner"));
        c.args([
            "tables",
            "--report",
            "--methods",
            "random,baseline,omt-4",
            "--seeds",
            seeds,
            "--episodes",
            "3",
        ])
        .args(["--frames", "150", "--scenes", "FloorPlan22"])
        .arg("--config")
        .arg(&config_path)
        .arg("--out")
        .arg(&out)
        .env("RUST_LOG", "warn");
        omt_tests::process::output_within(&mut c, 120, "omt-learner tables --report")
    };
    let o = report("0,1");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(modified(&summary), trained, "the report trained");
    let readme = std::fs::read_to_string(out.join("README.md")).unwrap();
    for want in [
        "3 of 5 jobs done",
        "| random__s0 | done |",
        "| omt-4__s1 | done |",
        "| baseline__s0 | pending |",
        "| baseline__s1 | started | 77 |",
        "| OMT - 4 hist. | ",
        "(2 seeds)",
        "| Random | ",
        "(1 seed)*",
        "| Baseline | (not yet) |",
        "### A second world",
        "![Tables I and II: SR and SPL per method](tables.png)",
    ] {
        assert!(readme.contains(want), "README.md lacks {want:?}:\n{readme}");
    }
    let chart = std::fs::read(out.join("tables.png")).unwrap();
    assert_eq!(&chart[1..4], b"PNG", "tables.png is not a PNG");
    // Two identical seeds: no spread between them.
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("tables.json")).unwrap()).unwrap();
    let omt = json["rows"].as_array().unwrap().iter().find(|r| r["method"] == "omt-4").unwrap();
    assert_eq!(omt["sr"]["seeds"], 2, "{omt}");
    assert_eq!(omt["sr"]["se"].as_f64(), Some(0.0), "{omt}");
    assert!(json["oracle"][0].as_f64().unwrap() > 90.0, "{json}");
    let (main, world1) = (&json["world1"][0]["main"], &json["world1"][0]["world1"]);
    assert_eq!((json["world1"][0]["job"].as_str(), main), (Some("omt-4__s0"), world1), "{json}");
    // A truncated gzip names the file and the fix.
    std::fs::write(s1.join("episodes.jsonl.gz"), &gz.stdout[..gz.stdout.len() / 2]).unwrap();
    let o = report("0,1");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("episodes.jsonl.gz") && err.contains("copy it again"),
        "{err}"
    );
}
