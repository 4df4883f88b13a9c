//! The scale benches' simulated actors (`omt-actor --simulate-rate`, docs/cluster.md "Scale") against a
//! real consume-only learner on loopback: three simulated actor processes publish for a few seconds, and
//! the learner accepts their rollouts with nothing rejected (the body's actor id is the key's, every
//! sequence number fresh), hears each one's heartbeats, and balances its accounting; each actor ran the
//! learner's weights (received and checked), kept to its rate, and a bad rate is refused naming the flag
//! and the fix.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::process::Command;

use omt_tests::process::{lines, output_within, sigterm, spawn, summary, tiny_config, wait_until, Children};

const RATE: f64 = 10.0;
const ACTORS: u32 = 3;

#[test]
fn simulated_actors_feed_a_real_learner_at_their_rate() {
    let tmp = tempfile::tempdir().unwrap();
    let rooms = tmp.path().join("rooms");
    omt_tests::build_tiny_rooms(&rooms, "FloorPlan401");
    let config = tiny_config(tmp.path(), &rooms, "scale-test", "");
    let config_s = config.to_str().unwrap();

    for bad in ["0", "-3", "NaN", "inf", "1e9"] {
        let out = output_within(
            Command::new(omt_tests::bin("omt-actor")).args(["--config", config_s, "--simulate-rate", bad]),
            60,
            "omt-actor with a bad --simulate-rate",
        );
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "--simulate-rate {bad} was accepted");
        assert!(err.contains("--simulate-rate") && err.contains("fix:"), "--simulate-rate {bad}: {err}");
    }

    let run_dir = tmp.path().join("scale-test");
    let learner_log = tmp.path().join("learner.log");
    let mut children = Children::default();
    let run_dir_s = run_dir.to_str().unwrap();
    let args = [
        "train",
        "--config",
        config_s,
        "--run-dir",
        run_dir_s,
        "--consume-only",
        "--listen",
        "tcp/127.0.0.1:0",
        "--max-seconds",
        "300",
    ];
    let learner = spawn("omt-learner", &args, &learner_log);
    children.push("learner", learner);
    let endpoint = wait_until(120, "the learner's listen endpoint", || {
        let log = std::fs::read_to_string(&learner_log).unwrap_or_default();
        let at = log.find("listening on [\"")? + "listening on [\"".len();
        Some(log[at..].split('"').next()?.to_owned())
    });
    let rate = RATE.to_string();
    // Actor 0 alone in its process, actors 1 and 2 in one (`--simulate-actors 2`).
    let names = ["actor0", "actors1-2"];
    let logs: Vec<_> = names.iter().map(|n| tmp.path().join(format!("{n}.log"))).collect();
    for (i, log) in logs.iter().enumerate() {
        let mut args =
            vec!["--config", config_s, "--connect", endpoint.as_str(), "--simulate-rate", rate.as_str()];
        args.extend(if i == 0 { ["--actor-id", "0"] } else { ["--actor-id", "1"] });
        if i == 1 {
            args.extend(["--simulate-actors", "2"]);
        }
        children.push(names[i], spawn("omt-actor", &args, log));
    }
    // Every simulated actor heard at once, then a few seconds of traffic.
    wait_until(120, "rollouts of every simulated actor", || {
        let last = lines(&run_dir.join("updates.jsonl")).pop()?;
        (last["actors_active"].as_u64()? >= u64::from(ACTORS)).then_some(())
    });
    std::thread::sleep(std::time::Duration::from_secs(4));
    for name in names {
        sigterm(children.get(name));
        assert!(children.wait_exit(name, 60, "a simulated actor stopping on SIGTERM").success());
    }
    // The actors' last heartbeats, then the summary.
    std::thread::sleep(std::time::Duration::from_secs(2));
    sigterm(children.get("learner"));
    assert!(children.wait_exit("learner", 60, "the learner stopping on SIGTERM").success());

    let s = summary(&run_dir);
    let (c, a) = (&s["counters"], &s["actors"]);
    assert_eq!(c["rejected"].as_object().unwrap().values().filter_map(|v| v.as_u64()).sum::<u64>(), 0, "{c}");
    assert!(s["accounting"]["balanced"].as_bool().unwrap(), "{}", s["accounting"]);
    assert_eq!(a["processes"].as_u64(), Some(u64::from(ACTORS)), "{a}");
    let received = c["received"].as_u64().unwrap();
    // Loopback loses nothing: every rollout the actors reported reached the learner.
    assert_eq!(a["published"].as_u64(), Some(received), "{a} against {c}");
    assert!(received >= u64::from(ACTORS) * 4, "only {received} rollouts");
    let mut stopped = 0;
    for log in &logs {
        let text = std::fs::read_to_string(log).unwrap();
        assert!(text.contains("simulated (no model)"), "{text}");
        // Each actor's closing line: "... N steps (S steps/s), E episodes, P rollouts published, ...,
        // R weight payloads rejected; ...".
        for stopping in text.lines().filter(|l| l.contains("stopping after")) {
            stopped += 1;
            let number_before = |what: &str| -> f64 {
                let head = &stopping[..stopping.find(what).unwrap()];
                head.split_whitespace()
                    .last()
                    .unwrap()
                    .trim_matches(|c| c == '(' || c == ',')
                    .parse()
                    .unwrap()
            };
            let published = number_before(" rollouts published");
            assert_eq!(number_before(" weight payloads rejected"), 0.0, "{stopping}");
            // Paced from the first weights: at most RATE a second, plus the one step (2 environments)
            // that crosses the due time. The actor's own time (steps over its rounded steps/s, hence the
            // 10 %) bounds the paced time from above.
            let secs = number_before(" steps (") / number_before(" steps/s)").max(1.0);
            assert!(published >= 1.0, "{stopping}");
            assert!(
                published <= 1.1 * RATE * secs + 2.0,
                "{published} rollouts in {secs:.1} s at {RATE}/s: {stopping}"
            );
        }
    }
    assert_eq!(stopped, ACTORS, "one closing line per simulated actor");
}
