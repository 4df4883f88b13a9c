//! The local actors of `omt-learner train --local-actors N` are supervised and never
//! outlive their learner. A kill -9 of the actor child is answered by a restart (`actor_restarts == 1`
//! in `summary.json`) whose rollouts are trained on again; a kill -9 of the learner takes its local actor
//! with it within a few seconds (the children ask the kernel for SIGKILL when their parent dies), where
//! it used to run on for ever and meet a second copy of itself after `--resume`. A learner without
//! live actors says so and stops; one whose TLS actor is stopped (SIGSTOP) still exits on SIGTERM
//! within 30 s, with `summary.json` written.

use omt_tests::process::{
    alive, children_named, cmdline, free_port, lines, signal, spawn, summary, tiny_config, wait_exit,
    wait_until, Children, Strays,
};

const RUN: &str = "ci-supervision";

/// Rollouts accepted so far, from the last whole line of `updates.jsonl`.
fn accepted(updates: &std::path::Path) -> u64 {
    lines(updates).last().and_then(|l| l["counters"]["accepted"].as_u64()).unwrap_or(0)
}

#[test]
fn local_actors_are_restarted_and_die_with_their_learner() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = tiny_config(tmp.path(), &rooms, RUN, "");
    let run_dir = tmp.path().join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (config_s, run_s) = (config.display().to_string(), run_dir.display().to_string());
    let args =
        ["train", "--config", &config_s, "--run-dir", &run_s, "--listen", &endpoint, "--local-actors", "1"];
    let updates = run_dir.join("updates.jsonl");
    let mut kids = Children::default();
    let mut strays = Strays::default();

    // A supervised actor killed with SIGKILL is restarted, and its successor's rollouts are trained on.
    let mut first_args = args.to_vec();
    first_args.extend(["--max-seconds", "150"]);
    kids.push("learner", spawn("omt-learner", &first_args, &tmp.path().join("learner1.log")));
    let learner = kids.get("learner").id();
    let actor = wait_until(60, "the local actor started", || children_named(learner, "omt-actor").pop());
    strays.0.push(actor);
    wait_until(60, "rollouts of the local actor trained on", || (accepted(&updates) > 0).then_some(()));
    signal(actor, "KILL");
    let restarted = wait_until(30, "the killed actor restarted", || {
        children_named(learner, "omt-actor").into_iter().find(|&p| p != actor)
    });
    strays.0.push(restarted);
    // The kernel names a new program (its comm, which children_named reads) before it lays out the
    // program's arguments, so right after the exec the command line can still read empty.
    let cmdline = wait_until(10, "the restarted actor's command line", || {
        let args = cmdline(restarted);
        (!args.is_empty()).then(|| args.join(" "))
    });
    assert!(cmdline.contains("--incarnation 1"), "the restart is not a new incarnation: {cmdline}");
    let before = accepted(&updates);
    wait_until(60, "rollouts of the restarted actor trained on", || {
        (accepted(&updates) >= before + 4).then_some(())
    });
    signal(learner, "TERM");
    let status = kids.wait_exit("learner", 30, "learner exit after SIGTERM");
    assert!(status.success(), "learner failed after SIGTERM: {status}");
    let s = summary(&run_dir);
    assert_eq!(s["actor_restarts"].as_u64(), Some(1), "{s}");
    assert!(!alive(restarted), "the learner's normal end left its actor {restarted} running");

    // A learner killed with SIGKILL takes its local actor with it.
    let mut second_args = args.to_vec();
    second_args.extend(["--resume", "--max-seconds", "150"]);
    kids.push("learner", spawn("omt-learner", &second_args, &tmp.path().join("learner2.log")));
    let learner = kids.get("learner").id();
    let actor = wait_until(60, "the resumed learner's actor", || children_named(learner, "omt-actor").pop());
    strays.0.push(actor);
    let before = accepted(&updates);
    wait_until(60, "rollouts of the resumed run's actor", || (accepted(&updates) > before).then_some(()));
    signal(learner, "KILL");
    wait_exit(kids.get("learner"), 10, "learner exit after SIGKILL");
    wait_until(5, "the local actor of a learner killed with SIGKILL gone", || (!alive(actor)).then_some(()));
}

/// A learner that hears from no actor warns after `learner.no_actor_warn_s` and, after
/// `learner.no_actor_exit_s`, stops through its normal exit with a failure: a final checkpoint and
/// `summary.json` saying why, so that a scheduler sees a run whose actors are all gone.
#[test]
fn a_learner_without_live_actors_warns_then_exits_with_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = tmp.path().join("config.toml");
    std::fs::write(
        &config,
        format!(
            "preset = \"quick\"\n[run]\nid = \"ci-no-actors\"\ndir = {:?}\n[env]\ndataset_dir = {:?}\nrooms = [\"FloorPlan401\"]\n\
             [learner]\nno_actor_warn_s = 1\nno_actor_exit_s = 3\n",
            tmp.path().join("runs").display().to_string(),
            rooms.display().to_string()
        ),
    )
    .unwrap();
    let run_dir = tmp.path().join("run");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let (config_s, run_s) = (config.display().to_string(), run_dir.display().to_string());
    let log = tmp.path().join("learner.log");
    let args =
        ["train", "--config", &config_s, "--run-dir", &run_s, "--listen", &endpoint, "--max-seconds", "120"];
    let mut kids = Children::default();
    kids.push("learner", spawn("omt-learner", &args, &log));
    let status = kids.wait_exit("learner", 60, "the learner's exit for want of actors");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!status.success(), "a learner without actors must fail: {text}");
    assert!(text.contains("no live actor for") && text.contains("--wait-for-actors"), "{text}");
    let s = summary(&run_dir);
    assert_eq!(s["stop_reason"], "no_actors", "{s}");
    assert_eq!(s["silence"]["warnings"].as_u64(), Some(1), "{s}");
    assert!(s["silence"]["longest_s"].as_f64().unwrap() >= 3.0, "{s}");
    assert!(s["checkpoint"].is_string(), "no final checkpoint: {s}");
}

/// A learner whose only actor is stopped (SIGSTOP, `scontrol suspend`: the actor's kernel still
/// acknowledges, but nobody reads its TLS link, so the learner's writes of weights never drain) still
/// exits after SIGTERM, within 30 s, with its final checkpoint and `summary.json`: every close of the
/// link (the session's, and the patched TLS link's drop) has a deadline.
#[test]
fn a_learner_exits_on_sigterm_while_its_tls_actor_is_stopped() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let run = "ci-stopped-peer";
    let config = tiny_config(tmp.path(), &rooms, run, "");
    let certs = tmp.path().join("certs");
    let made = omt_tests::process::output_within(
        std::process::Command::new("bash")
            .arg(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/cluster/make-certs.sh"))
            .args(["--out", certs.to_str().unwrap(), "--learner-host", "127.0.0.1", "--actors", "1"])
            .args(["--run", run]),
        120,
        "make-certs.sh",
    );
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let run_dir = tmp.path().join("run");
    let endpoint = format!("tls/127.0.0.1:{}", free_port());
    let file = |f: &str| certs.join(f).display().to_string();
    let (config_s, run_s) = (config.display().to_string(), run_dir.display().to_string());
    let (learner_file, actor_file) =
        (file("learner/learner-zenoh.json5"), file("actor-0/actor-0-zenoh.json5"));
    let learner_args = [
        "train",
        "--config",
        &config_s,
        "--run-dir",
        &run_s,
        "--listen",
        &endpoint,
        "--zenoh-config",
        &learner_file,
        "--max-seconds",
        "400",
    ];
    let actor_args =
        ["--config", &config_s, "--actor-id", "0", "--connect", &endpoint, "--zenoh-config", &actor_file];
    let mut kids = Children::default();
    kids.push("learner", spawn("omt-learner", &learner_args, &tmp.path().join("learner.log")));
    kids.push("actor", spawn("omt-actor", &actor_args, &tmp.path().join("actor.log")));
    let updates = run_dir.join("updates.jsonl");
    wait_until(240, "rollouts of the TLS actor trained on", || (accepted(&updates) > 0).then_some(()));
    signal(kids.get("actor").id(), "STOP");
    // Weights versions (about 10 MB every 100 ms) fill the stopped actor's socket within a moment; the
    // learner is stopped before Zenoh's 10 s lease declares the actor gone.
    std::thread::sleep(std::time::Duration::from_secs(4));
    let term = std::time::Instant::now();
    signal(kids.get("learner").id(), "TERM");
    let status = kids.wait_exit("learner", 30, "the learner's exit after SIGTERM beside a stopped TLS actor");
    let text = std::fs::read_to_string(tmp.path().join("learner.log")).unwrap();
    assert!(status.success(), "the learner failed: {status}\n{text}");
    eprintln!("learner exited {:.1} s after SIGTERM with its actor stopped", term.elapsed().as_secs_f64());
    let s = summary(&run_dir);
    assert!(s["checkpoint"].is_string(), "no final checkpoint: {s}");
    // The guard kills the stopped actor (SIGKILL ends a stopped process too).
}
