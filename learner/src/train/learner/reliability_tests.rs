//! regression tests of the learner loop: hostile or mismatched rollouts go through the real
//! gate of a serial-mode learner (the same `Shared::admit` as over Zenoh) and must be counted without
//! stopping the run; a batch that makes the update non-finite is skipped, and enough of them in a row end
//! the run through its normal exit (final checkpoint, `summary.json`).

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use bincode::Options;
use omt_actor::link::{Link as _, SerialLink};
use omt_actor::testing::{tiny_rooms, TINY_ROOM};
use omt_common::config::{Config, Preset};
use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::model::ModelKind;
use omt_common::wire::{
    Codec, Floats, Header, Kind, RecurrentState, Rollout, Steps, StoredPrecision, Target, MAGIC,
    PROTOCOL_VERSION,
};

use super::*;
use crate::train::failed_run_is_an_error;
use crate::train::identity::Origin;
use tch::Tensor;

/// A serial-mode learner on the tiny room (memory 4 unless `edit` says otherwise), with the actor end of
/// its in-process link, so that tests send it rollouts of their own.
fn learner(dir: &Path, edit: impl FnOnce(&mut Config)) -> (Learner, SerialLink) {
    Learner::start_serial(&serial_args(dir, edit), Arc::new(AtomicBool::new(false))).unwrap()
}

/// The arguments of [`learner`]: its config written into `dir`, the run folder `dir/run`.
fn serial_args(dir: &Path, edit: impl FnOnce(&mut Config)) -> TrainArgs {
    let mut config = Config::preset(Preset::Quick);
    config.env.dataset_dir = tiny_rooms();
    config.env.rooms = vec![TINY_ROOM.into()];
    config.model.memory = 4;
    config.run.dir = dir.join("runs");
    config.learner.publish_interval_ms = 0;
    config.learner.weights_mb_per_s = 0.0;
    edit(&mut config);
    let path = dir.join("config.toml");
    std::fs::write(&path, config.to_toml()).unwrap();
    TrainArgs {
        config: path,
        run_dir: Some(dir.join("run")),
        max_frames: Some(10_000),
        threads: 1,
        serial: true,
        ..TrainArgs::default()
    }
}

/// A wire-valid rollout of two steps (the episode goes on) for `learner`'s current weights, with `f`
/// feature values per frame and `context` prefix frames.
fn rollout(learner: &Learner, f: usize, context: usize, starts: bool) -> Rollout {
    let frames = context + 3;
    Rollout {
        actor: 5,
        process: 0,
        seq: 0,
        env: 0,
        policy_epoch: learner.run.epoch,
        policy_version: learner.at.version,
        feature_dim: f as u32,
        context: context as u32,
        starts_episode: starts,
        features: Floats::from_f32(&vec![0.25; frames * f], StoredPrecision::F32),
        grids: Floats::from_f32(&vec![0.5; frames * GRID_CELLS], StoredPrecision::F32),
        steps: Steps {
            actions: vec![1, 2],
            behaviour_logp: vec![-2.2, -2.1],
            rewards: vec![-0.01, 0.3],
            terminated: vec![false, false],
            truncated: vec![false, false],
        },
        target: Target { object: 14, word: vec![0.05; WORD_DIM] },
        recurrent: None,
        dropout_keys: None,
        episode: None,
    }
}

fn send(link: &mut SerialLink, r: &Rollout) {
    assert!(link.send_rollout(r, &AtomicBool::new(false)).is_some(), "a valid rollout must encode");
}

/// `r` encoded as a hostile peer would: a valid header, no validation of the body.
fn hostile(learner: &Learner, r: &Rollout) -> Vec<u8> {
    let header =
        Header { magic: MAGIC, protocol: PROTOCOL_VERSION, kind: Kind::Rollout, run: learner.run.id.clone() };
    bincode::DefaultOptions::new().with_fixint_encoding().serialize(&(&header, r)).unwrap()
}

fn summary_json(learner_dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(learner_dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn rollouts_that_do_not_fit_the_model_are_counted_and_training_goes_on() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    assert_eq!(learner.net.context, 3);
    // Another encoder (feature size), and a memory prefix shorter than the model's without the episode
    // start: neither fits, both must be rejected at the gate.
    send(&mut link, &rollout(&learner, f + 1, 3, false));
    send(&mut link, &rollout(&learner, f, 1, false));
    // An actor with memory 32 joining this memory-4 run: 31 prefix frames, of which the batcher keeps
    // the newest 3. It fits and is trained on, as a plain one is.
    send(&mut link, &rollout(&learner, f, 31, false));
    send(&mut link, &rollout(&learner, f, 3, false));
    assert_eq!(learner.step().unwrap(), Step::Trained);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!(c.rejected.get("model_mismatch").copied(), Some(2), "{c:?}");
    assert_eq!((c.received, c.accepted), (4, 2), "{c:?}");
    assert!(c.balanced(), "{c:?}");
    // The run goes on and ends normally.
    send(&mut link, &rollout(&learner, f, 0, true));
    assert_eq!(learner.step().unwrap(), Step::Trained);
    let run_dir = learner.run_dir().to_owned();
    let summary = learner.finish().unwrap();
    assert_eq!(summary.updates, 2);
    assert!(summary.checkpoint.is_some());
    assert_eq!(summary_json(&run_dir)["counters"]["rejected"]["model_mismatch"], 2);
}

#[test]
fn a_recurrent_model_rejects_rollouts_without_its_state() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |c| {
        c.model.kind = ModelKind::BaselineLstm;
        c.model.lstm_layers = 1;
        c.model.lstm_hidden = 8;
    });
    let f = learner.net.feature_dim;
    let context = learner.net.context;
    let with_state = |shape: Vec<u32>| {
        let mut r = rollout(&learner, f, context, true);
        let n = shape.iter().product::<u32>() as usize;
        r.recurrent = Some(RecurrentState { shape, data: vec![0.0; n] });
        r
    };
    send(&mut link, &rollout(&learner, f, context, true));
    send(&mut link, &with_state(vec![2, 1, 16]));
    send(&mut link, &with_state(vec![2, 1, 8]));
    assert_eq!(learner.step().unwrap(), Step::Trained);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!(c.rejected.get("model_mismatch").copied(), Some(2), "{c:?}");
    assert_eq!(c.accepted, 1, "{c:?}");
    learner.finish().unwrap();
}

#[test]
fn extreme_values_are_rejected_at_the_gate() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    let plain = rollout(&learner, f, 3, false);
    let edits: [fn(&mut Rollout); 5] = [
        |r| r.features = Floats::F32(vec![3.0e38; r.features.len()]),
        |r| r.grids = Floats::F32(vec![-1.0e30; r.grids.len()]),
        |r| r.target.word[7] = 2.0e20,
        |r| r.steps.rewards[1] = 3.4e38,
        |r| r.steps.behaviour_logp[0] = -1.0e30,
    ];
    // The same gate as the Zenoh inbox task's, with the run's codec.
    let codec = Codec::new(&learner.run.id, learner.run.config.zenoh.limits()).unwrap();
    for edit in edits {
        let mut r = plain.clone();
        edit(&mut r);
        learner.shared.admit(&codec, (Origin::InProcess, hostile(&learner, &r)), 20, false);
    }
    send(&mut link, &plain);
    assert_eq!(learner.step().unwrap(), Step::Trained);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!((c.received, c.accepted, c.rejected_total()), (6, 1, 5), "{c:?}");
    assert_eq!(c.rejected["extreme_value"], 5, "{c:?}");
    for (name, t) in learner.net.model.var_store().variables() {
        assert!(t.isfinite().all().int64_value(&[]) == 1, "{name} is not finite after the update");
    }
    learner.finish().unwrap();
}

#[test]
fn non_finite_updates_are_skipped_and_a_run_of_them_ends_the_run_normally() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, _link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    let before: Vec<(String, Tensor)> =
        learner.net.model.var_store().variables().into_iter().map(|(n, t)| (n, t.copy())).collect();
    // A diverging run (or input the gate let through) as the loop sees it: features so large that the
    // forward pass overflows. The rollouts go straight into the queue, behind the gate.
    let mut poison = rollout(&learner, f, 3, false);
    poison.features = Floats::F32(vec![1.0e38; poison.features.len()]);
    let mut stopped = None;
    for _ in 0..30 {
        lock(&learner.shared.queue).push_back((poison.clone(), None));
        match learner.step().unwrap() {
            Step::Stopped(why) => {
                stopped = Some(why);
                break;
            }
            Step::Trained | Step::Idle | Step::Skipped => {}
        }
    }
    assert_eq!(stopped, Some(StopReason::NonFinite), "the learner kept updating on non-finite losses");
    // Nothing was applied: the weights are those of the start, and finite.
    let now = learner.net.model.var_store().variables();
    for (name, t) in &before {
        assert!(t.equal(&now[name]), "{name} changed on a skipped update");
    }
    let run_dir = learner.run_dir().to_owned();
    let summary = learner.finish().unwrap();
    let ckpt = summary.checkpoint.clone().expect("the normal exit writes a final checkpoint");
    crate::train::checkpoint::read(&ckpt).unwrap();
    assert_eq!((summary.updates, summary.frames), (0, 0), "a skipped update is not an update");
    let written = summary_json(&run_dir);
    assert_eq!(written["counters"]["skipped_nonfinite"], 10, "{written}");
    assert_eq!(written["stop_reason"], "non_finite", "{written}");
    // `train` reports the stop as an error, after the checkpoint and the summary.
    let e = failed_run_is_an_error(summary).unwrap_err().to_string();
    assert!(e.contains("non-finite") && e.contains("summary.json"), "{e}");
}

/// The codec the learner's own gate decodes with (the link's).
fn gate_codec(learner: &Learner) -> Codec {
    learner.link.codec().clone()
}

/// One fixed wire cap of 128 prefix frames made every rollout of a config with
/// `model.memory` above 129 fail to encode; the limits now follow the run's config and model.
#[test]
fn a_memory_above_the_old_wire_cap_trains() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |c| c.model.memory = 200);
    let f = learner.net.feature_dim;
    assert_eq!(learner.net.context, 199);
    send(&mut link, &rollout(&learner, f, 199, false));
    assert_eq!(learner.step().unwrap(), Step::Trained);
    learner.finish().unwrap();
}

/// Rollouts of up to 512 steps passed while `a3c.max_t` is 5, so one long rollout
/// padded a whole batch to its length; now the gate rejects them (`too_long`, counted).
#[test]
fn rollouts_longer_than_max_t_are_rejected_and_counted() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    let max_t = learner.run.config.a3c.max_t;
    let mut long = rollout(&learner, f, 3, false);
    let n = 100;
    long.steps = Steps {
        actions: vec![1; n],
        behaviour_logp: vec![-2.0; n],
        rewards: vec![-0.01; n],
        terminated: vec![false; n],
        truncated: vec![false; n],
    };
    long.features = Floats::from_f32(&vec![0.25; (3 + n + 1) * f], StoredPrecision::F32);
    long.grids = Floats::from_f32(&vec![0.5; (3 + n + 1) * GRID_CELLS], StoredPrecision::F32);
    assert!(n > max_t);
    learner.shared.admit(&gate_codec(&learner), (Origin::InProcess, hostile(&learner, &long)), 20, false);
    send(&mut link, &rollout(&learner, f, 3, false));
    assert_eq!(learner.step().unwrap(), Step::Trained);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!((c.received, c.accepted, c.rejected["too_long"]), (2, 1, 1), "{c:?}");
    let run_dir = learner.run_dir().to_owned();
    learner.finish().unwrap();
    assert_eq!(summary_json(&run_dir)["counters"]["rejected"]["too_long"], 1);
}

/// One 256 MiB limit served rollouts, weights and heartbeats; a rollout payload is
/// now refused by its size alone (`too_large`) beyond what the run's largest rollout can take.
#[test]
fn a_rollout_payload_beyond_the_run_s_largest_rollout_is_too_large() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (learner, _link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    let mut big = rollout(&learner, f, 3, false);
    // 16 MB of features: far above any rollout of this run (memory 4, 5 steps), far below 256 MiB.
    big.features = Floats::from_f32(&vec![0.25; 4 << 20], StoredPrecision::F32);
    learner.shared.admit(&gate_codec(&learner), (Origin::InProcess, hostile(&learner, &big)), 20, false);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!((c.received, c.rejected["too_large"]), (1, 1), "{c:?}");
    learner.finish().unwrap();
}

/// A Zenoh learner on the tiny room listening on a free loopback port, without actors.
fn zenoh_learner(dir: &Path) -> Learner {
    let mut config = Config::preset(Preset::Quick);
    config.env.dataset_dir = tiny_rooms();
    config.env.rooms = vec![TINY_ROOM.into()];
    config.model.memory = 4;
    config.run.dir = dir.join("runs");
    config.run.id = "unit-silent-deaths".into();
    let path = dir.join("config.toml");
    std::fs::write(&path, config.to_toml()).unwrap();
    let args = TrainArgs {
        config: path,
        run_dir: Some(dir.join("run")),
        listen: vec!["tcp/127.0.0.1:0".into()],
        threads: 1,
        ..TrainArgs::default()
    };
    Learner::start(&args).unwrap()
}

/// When the task that drains the rollout inbox or the thread that publishes the
/// weights died, the loop went on for ever, idle (no rollout was admitted any more) or training on
/// weights no actor received. Now the next step sees it and the run ends through its normal exit with
/// an error; a step waits at most 200 ms for rollouts, so that is within about a second.
#[test]
fn a_dead_inbox_task_or_publisher_thread_ends_the_run() {
    tch::set_num_threads(1);
    for part in ["inbox", "publisher"] {
        let dir = tempfile::tempdir().unwrap();
        let mut learner = zenoh_learner(dir.path());
        assert_eq!(learner.step().unwrap(), Step::Idle, "{part}: a healthy learner waits for rollouts");
        match part {
            "inbox" => learner.link.kill_inbox_for_test(),
            _ => learner.link.kill_publisher_for_test(),
        }
        let step = learner.step().unwrap();
        assert_eq!(step, Step::Stopped(StopReason::LinkFailed), "{part}: the loop went on after it died");
        let run_dir = learner.run_dir().to_owned();
        let summary = learner.finish().unwrap();
        assert!(summary.checkpoint.is_some(), "{part}: no final checkpoint");
        assert_eq!(summary_json(&run_dir)["stop_reason"], "link_failed");
        let e = format!("{:#}", failed_run_is_an_error(summary).unwrap_err());
        assert!(e.contains(if part == "inbox" { "inbox" } else { "publisher" }), "{part}: {e}");
    }
}

/// A metrics write error (a full disk) propagated with `?` and ended the run at once,
/// without its final checkpoint; now it is counted and the run goes on to its normal end.
#[test]
fn metrics_write_errors_do_not_end_the_run() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    // Every write to /dev/full fails with ENOSPC, as on a full disk.
    for file in ["updates.jsonl", "episodes.jsonl"] {
        std::os::unix::fs::symlink("/dev/full", run.join(file)).unwrap();
    }
    let (mut learner, mut link) = learner(dir.path(), |_| {});
    let f = learner.net.feature_dim;
    for _ in 0..3 {
        send(&mut link, &rollout(&learner, f, 3, false));
        assert_eq!(learner.step().unwrap(), Step::Trained);
    }
    let summary = learner.finish().unwrap();
    assert_eq!(summary.updates, 3);
    assert!(summary.checkpoint.as_ref().is_some_and(|c| c.exists()), "{summary:?}");
    assert!(summary.counters.metrics_write_errors >= 3, "{:?}", summary.counters);
    assert_eq!(summary_json(&run)["counters"]["metrics_write_errors"], summary.counters.metrics_write_errors);
}

/// The `update` numbers of `run`'s `updates.jsonl`; every line must parse (a torn line must be gone).
fn update_numbers(run: &Path) -> Vec<u64> {
    let text = std::fs::read_to_string(run.join("updates.jsonl")).unwrap();
    text.lines()
        .map(|l| {
            let v: serde_json::Value =
                serde_json::from_str(l).unwrap_or_else(|e| panic!("a bad line in updates.jsonl: {e}: {l}"));
            v["update"].as_u64().unwrap()
        })
        .collect()
}

/// After kill -9 and `--resume`, the lines written after the last checkpoint appeared
/// twice (the resumed run writes those updates again), and a line torn by the kill broke `plot`. The
/// resumed learner truncates both files to the checkpoint's position.
#[test]
fn a_resume_after_a_kill_neither_duplicates_nor_tears_metrics_lines() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let edit = |c: &mut Config| c.learner.checkpoint_every_updates = 5;
    let run = dir.path().join("run");
    {
        let (mut learner, mut link) = learner(dir.path(), edit);
        let f = learner.net.feature_dim;
        for _ in 0..7 {
            send(&mut link, &rollout(&learner, f, 3, false));
            assert_eq!(learner.step().unwrap(), Step::Trained);
        }
        // Killed with SIGKILL: no final checkpoint, and a line half written.
        drop((learner, link));
    }
    let mut file = std::fs::OpenOptions::new().append(true).open(run.join("updates.jsonl")).unwrap();
    std::io::Write::write_all(&mut file, b"{\"update\":8,\"fra").unwrap();
    drop(file);
    let args = TrainArgs { resume: true, ..serial_args(dir.path(), edit) };
    let (mut learner, mut link) = Learner::start_serial(&args, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(learner.progress().1, 5, "resumed from the checkpoint of update 5");
    assert_eq!(update_numbers(&run), (1..=5).collect::<Vec<_>>(), "lines after the checkpoint were kept");
    let f = learner.net.feature_dim;
    for _ in 0..2 {
        send(&mut link, &rollout(&learner, f, 3, false));
        assert_eq!(learner.step().unwrap(), Step::Trained);
    }
    learner.finish().unwrap();
    assert_eq!(update_numbers(&run), (1..=7).collect::<Vec<_>>());
}

/// Nothing kept a second learner off a run folder in use (both wrote its checkpoints
/// and metrics); now the folder is locked while a learner runs, and the second is refused naming it.
#[test]
fn a_second_learner_on_a_run_folder_in_use_is_refused() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (first, _link) = learner(dir.path(), |_| {});
    let args = serial_args(dir.path(), |_| {});
    let e = Learner::start_serial(&args, Arc::new(AtomicBool::new(false)))
        .err()
        .expect("a second learner started");
    let e = format!("{e:#}");
    let run = dir.path().join("run").display().to_string();
    assert!(e.contains(&run) && e.contains("another learner") && e.contains("--run-dir"), "{e}");
    first.finish().unwrap();
    // Once the first has ended (or died: the kernel drops its lock), the folder can be resumed.
    let args = TrainArgs { resume: true, ..args };
    let (again, _link) = Learner::start_serial(&args, Arc::new(AtomicBool::new(false))).unwrap();
    again.finish().unwrap();
}

/// `--resume` overwrote `config.toml` and went on with whatever the config file said
/// now; a changed config (a learning rate) is refused unless `--allow-config-change` is given.
#[test]
fn a_resume_with_a_changed_config_is_refused_unless_allowed() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (first, _link) = learner(dir.path(), |_| {});
    first.finish().unwrap();
    let changed = TrainArgs { resume: true, ..serial_args(dir.path(), |c| c.optim.lr = 1e-3) };
    let e = Learner::start_serial(&changed, Arc::new(AtomicBool::new(false))).err().expect("resumed");
    let e = format!("{e:#}");
    assert!(e.contains("optim.lr") && e.contains("--allow-config-change"), "{e}");
    let run = dir.path().join("run");
    let kept = format!("lr = {}", Config::preset(Preset::Quick).optim.lr);
    assert!(std::fs::read_to_string(run.join("config.toml")).unwrap().contains(&kept), "{kept}");
    // The same config resumes; a changed one does when asked for, and becomes the run's config.
    let same = TrainArgs { resume: true, ..serial_args(dir.path(), |_| {}) };
    Learner::start_serial(&same, Arc::new(AtomicBool::new(false))).unwrap().0.finish().unwrap();
    // (`serial_args` rewrites the one config file: the changed one again.)
    let allowed = TrainArgs {
        resume: true,
        allow_config_change: true,
        ..serial_args(dir.path(), |c| c.optim.lr = 1e-3)
    };
    let (resumed, _link) = Learner::start_serial(&allowed, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(resumed.config().optim.lr, 1e-3);
    resumed.finish().unwrap();
    assert!(std::fs::read_to_string(run.join("config.toml")).unwrap().contains("lr = 0.001"));
}

/// The learner's queue had no bound of its own: actors that ignore the pause (an old
/// build, a hostile sender) grew it without limit. Past `learner.max_queue_rollouts` the oldest rollout
/// is dropped and counted (`dropped_overflow`).
#[test]
fn the_queue_has_a_hard_cap_that_drops_the_oldest() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (learner, _link) = learner(dir.path(), |_| {});
    let cap = learner.run.config.learner.max_queue_rollouts;
    assert_eq!(cap, 256, "the default");
    let f = learner.net.feature_dim;
    let codec = gate_codec(&learner);
    for env in 0..cap as u32 + 44 {
        let r = Rollout { env, ..rollout(&learner, f, 3, false) };
        learner.shared.admit(&codec, (Origin::InProcess, codec.encode(&r).unwrap()), 20, false);
    }
    let queue = lock(&learner.shared.queue);
    assert_eq!(queue.len(), cap, "the queue grew past its cap");
    assert_eq!(queue.front().map(|(r, _)| r.env), Some(44), "the oldest are dropped");
    drop(queue);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!((c.accepted, c.dropped_overflow), (cap as u64 + 44, 44), "{c:?}");
    learner.finish().unwrap();
}

/// The accounting covered the gate only. `summary.json` now states the end-to-end
/// identity, and it holds after garbage, stale rollouts, an overflowing queue, a lag drop in the queue
/// and rollouts left queued at the end.
#[test]
fn summary_json_states_the_end_to_end_accounting_identity() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, mut link) = learner(dir.path(), |c| {
        c.learner.max_queue_rollouts = 6;
        c.learner.max_backlog_rollouts = 4;
        c.learner.batch_max_rollouts = 2;
        c.a3c.max_policy_lag = 1;
    });
    let f = learner.net.feature_dim;
    let codec = gate_codec(&learner);
    learner.shared.admit(&codec, (Origin::InProcess, b"garbage".to_vec()), 20, false);
    let stale = Rollout { policy_epoch: learner.run.epoch + 5, ..rollout(&learner, f, 3, false) };
    learner.shared.admit(&codec, (Origin::InProcess, codec.encode(&stale).unwrap()), 20, false);
    for _ in 0..8 {
        send(&mut link, &rollout(&learner, f, 3, false));
    }
    // 8 sent into a queue of 6: 2 overflow; one update trains 2; its new version (lag 1) keeps the rest.
    assert_eq!(learner.step().unwrap(), Step::Trained);
    // Two more updates (each takes the newest 2 of the queue): the version moves on by 2, so the 3
    // rollouts of version 0 still queued age past the lag limit in the queue.
    for _ in 0..2 {
        send(&mut link, &rollout(&learner, f, 3, false));
        assert_eq!(learner.step().unwrap(), Step::Trained);
    }
    send(&mut link, &rollout(&learner, f, 3, false));
    learner.link.collect(&learner.shared);
    let run_dir = learner.run_dir().to_owned();
    learner.finish().unwrap();
    let s = summary_json(&run_dir);
    let a = &s["accounting"];
    assert_eq!(a["balanced"], true, "{s}");
    let c = &s["counters"];
    let n = |k: &str| c[k].as_u64().unwrap_or_else(|| panic!("no counter {k}: {s}"));
    assert_eq!((n("received"), n("accepted"), n("dropped_stale")), (13, 11, 1), "{s}");
    assert_eq!((n("trained"), n("dropped_overflow"), n("abandoned")), (5, 2, 1), "{s}");
    assert_eq!(n("dropped_in_queue"), 3, "{s}");
    let identity = a["identity"].as_str().unwrap();
    assert!(identity.contains("received 13 = accepted 11 + rejected 1"), "{identity}");
}

/// One certificate may put only on its own actors' keys, but the body names an actor too, and the
/// weight traffic budget counts the actors active. 1,000 bodies with forged ids on actor 5's key are
/// all rejected (`wrong_actor`): nothing is queued, so the actors counted, and with them the
/// publication interval, stay what actor 5 alone makes them. A replayed rollout (its process's
/// sequence number again) is rejected (`replayed`); the next number is accepted.
#[test]
fn forged_actor_ids_and_replays_are_rejected_and_counted() {
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (mut learner, _link) = learner(dir.path(), |c| c.learner.weights_mb_per_s = 100.0);
    let f = learner.net.feature_dim;
    let codec = gate_codec(&learner);
    let on_key = |id: u32, r: &Rollout| (Origin::Key(Some(id)), codec.encode(r).unwrap());
    let honest = Rollout { process: 77, seq: 0, ..rollout(&learner, f, 3, false) };
    learner.shared.admit(&codec, on_key(5, &honest), 20, false);
    let interval = learner.note_actors(std::slice::from_ref(&honest));
    for (i, forged) in (1000..2000u32).enumerate() {
        let r = Rollout { actor: forged, seq: i as u64 + 1, ..honest.clone() };
        learner.shared.admit(&codec, on_key(5, &r), 20, false);
    }
    // A key that names no actor, and a replay of the honest rollout.
    learner.shared.admit(&codec, (Origin::Key(None), codec.encode(&honest).unwrap()), 20, false);
    learner.shared.admit(&codec, on_key(5, &honest), 20, false);
    let next = Rollout { seq: 1, ..honest.clone() };
    learner.shared.admit(&codec, on_key(5, &next), 20, false);
    let batch: Vec<Rollout> = lock(&learner.shared.queue).iter().map(|(r, _)| r.clone()).collect();
    assert_eq!(batch.iter().map(|r| (r.actor, r.seq)).collect::<Vec<_>>(), [(5, 0), (5, 1)]);
    assert_eq!(learner.note_actors(&batch), interval, "forged ids changed the publication interval");
    assert_eq!(learner.seen.len(), 1);
    let c = lock(&learner.shared.counters).clone();
    assert_eq!((c.rejected["wrong_actor"], c.rejected["replayed"], c.accepted), (1001, 1, 2), "{c:?}");
    assert!(c.balanced());
    learner.finish().unwrap();
}
