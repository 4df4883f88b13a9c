//! A full disk must not end a run before its final checkpoint, nor leave partial
//! files behind. `omt-learner train --serial` runs under `RLIMIT_FSIZE` (a shell's `ulimit -f`, with
//! SIGXFSZ ignored so that a write past the limit fails with EFBIG, as on a full disk): every checkpoint
//! (megabytes) fails, the small files do not. The run must reach its frame budget, count every failed
//! checkpoint, leave no temporary file, write `summary.json`, and exit with an error that says the final
//! checkpoint was not written.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::process::Command;

use omt_tests::process::{lines, output_within, summary, tiny_config};

#[test]
fn a_full_disk_fails_the_checkpoints_but_not_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = tiny_config(tmp.path(), &rooms, "ci-disk-full", "");
    let run = tmp.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    let learner = omt_tests::bin("omt-learner");
    // bash counts `ulimit -f` in KiB: files up to 1 MiB, far below one checkpoint.
    let mut limited = Command::new("bash");
    limited
        .args(["-c", "trap '' XFSZ; ulimit -f 1024; exec \"$@\"", "limited"])
        .arg(&learner)
        .args(["train", "--serial", "--max-frames", "300", "--threads", "1", "--config"])
        .arg(&config)
        .arg("--run-dir")
        .arg(&run)
        .env("RUST_LOG", "info");
    let out = output_within(&mut limited, 300, "omt-learner train under ulimit -f");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a run without its final checkpoint must fail:\n{stderr}");
    assert!(stderr.contains("final checkpoint was not written"), "{stderr}");
    let left: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left behind: {left:?}");
    let s = summary(&run);
    assert!(s["frames"].as_u64().unwrap() >= 300, "the run stopped before its budget: {s}");
    assert_eq!(s["stop_reason"], "frames", "{s}");
    let updates = s["updates"].as_u64().unwrap();
    let failed = s["counters"]["checkpoints_failed"].as_u64().unwrap();
    // learner.checkpoint_every_updates = 5, and the final one.
    assert_eq!(failed, updates / 5 + 1, "{s}");
    assert!(s["checkpoint"].is_null(), "no checkpoint could be written: {s}");
    assert_eq!(lines(&run.join("updates.jsonl")).len() as u64, updates, "metrics lines were lost");
}
