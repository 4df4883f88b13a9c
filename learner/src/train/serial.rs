//! Serial mode (`omt-learner train --serial`): one actor and the learner step in turn in this process,
//! without Zenoh, through the same code as a distributed run (Sample Factory's `--serial_mode`).
//!
//! The actor is `omt_actor::worker::Actor` itself: its environments, model, rollout builders, and the
//! encoding and validation of each wire `Rollout`; the bytes reach the learner's admission gate
//! (decode, validate, policy-lag check) and its queue, batcher, update, checkpoints and metrics, and
//! every weights version goes back encoded, through the same gate an actor applies to a broadcast. Only
//! the carrier differs: an in-process channel (`omt_actor::link::SerialLink`) instead of Zenoh. One
//! turn: the actor takes `a3c.max_t` steps, so that each of its environments closes a rollout (as in
//! synchronous A2C), then the learner takes one [`Learner::step`]; the actor's turn counts as the
//! learner's wait.
//! It makes both loops unit-testable and a learning problem debuggable in one process; it is slower
//! than separate processes, which overlap acting and learning.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{Context, Result};
use omt_actor::link::SerialLink;
use omt_actor::worker::{Actor, ActorReport};

use crate::train::{Learner, Step, Summary, TrainArgs};

/// The learner and its one in-process actor.
pub struct Serial {
    /// Actor steps per turn.
    turn: usize,
    /// The learner loop.
    pub learner: Learner,
    /// The actor loop, linked to the learner by the in-process channel.
    pub actor: Actor<SerialLink>,
}

impl Serial {
    /// Starts the learner of `args` in serial mode (its first weights published), then actor 0 on those
    /// weights. `stop` ends both like a signal.
    pub fn start(args: &TrainArgs, stop: Arc<AtomicBool>) -> Result<Serial> {
        let (learner, link) = Learner::start_serial(args, stop.clone())?;
        let actor = Actor::start(learner.config(), 0, link, stop)?
            .context("serial mode: stopped before the actor started")?;
        Ok(Serial { turn: learner.config().a3c.max_t.max(1), learner, actor })
    }

    /// One turn: `a3c.max_t` actor steps, then one learner step. When the learner is about to stop, the
    /// actor's turn is skipped (its rollouts would never be trained on).
    pub fn step(&mut self) -> Result<Step> {
        for _ in 0..self.turn {
            if self.actor.stopped() || self.learner.stop_reason().is_some() {
                break;
            }
            self.actor.step()?;
        }
        self.learner.waited();
        self.learner.step()
    }

    /// Ends both: the actor's closing report, then the learner's final checkpoint and summary.
    pub fn finish(self) -> Result<(Summary, ActorReport)> {
        let report = self.actor.report();
        Ok((self.learner.finish()?, report))
    }
}

/// Runs `omt-learner train --serial` until the frame or time budget, SIGINT or SIGTERM.
pub fn train(args: &TrainArgs) -> Result<Summary> {
    // Only the signal handlers run on this runtime.
    let rt = omt_common::cli::small_runtime()?;
    let stop = omt_common::cli::stop_flag(&rt)?;
    let mut serial = Serial::start(args, stop)?;
    while !matches!(serial.step()?, Step::Stopped(_)) {}
    crate::train::failed_run_is_an_error(serial.finish()?.0)
}

#[cfg(test)]
mod tests {
    use std::cell::RefCell;
    use std::path::Path;
    use std::rc::Rc;

    use omt_actor::testing::{tiny_rooms, TINY_ROOM};
    use omt_common::config::{Config, Preset};
    use omt_common::model::Precision;

    use super::*;
    use crate::train::a3c::taken_log_probs;
    use crate::train::metrics::{EpisodeLine, UpdateLine};

    /// A config file for the tiny room in `dir`: omt with memory 4, two environments, a weights version
    /// per update; `edit` changes it further.
    fn config_file(dir: &Path, edit: impl FnOnce(&mut Config)) -> std::path::PathBuf {
        let mut config = Config::preset(Preset::Quick);
        config.env.dataset_dir = tiny_rooms();
        config.env.rooms = vec![TINY_ROOM.into()];
        config.model.memory = 4;
        // Short episodes, so that a run of 150 frames ends several whatever the fresh policy's taste for
        // Done (tch's Kaiming draw of the quick preset rarely chooses it at first).
        config.env.train_episode_cap = 20;
        config.actor.envs = 2;
        config.run.dir = dir.join("runs");
        config.learner.checkpoint_every_updates = 5;
        config.learner.publish_interval_ms = 0;
        config.learner.weights_mb_per_s = 0.0;
        edit(&mut config);
        let path = dir.join("config.toml");
        std::fs::write(&path, config.to_toml()).unwrap();
        path
    }

    fn args(dir: &Path, config: std::path::PathBuf, frames: u64) -> TrainArgs {
        TrainArgs {
            config,
            run_dir: Some(dir.join("run")),
            max_frames: Some(frames),
            threads: 1,
            serial: true,
            ..TrainArgs::default()
        }
    }

    fn lines<T: serde::de::DeserializeOwned>(path: &Path) -> Vec<T> {
        let text = std::fs::read_to_string(path).unwrap();
        text.lines().map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}"))).collect()
    }

    #[test]
    fn serial_mode_trains_checkpoints_and_writes_its_metrics() {
        let dir = tempfile::tempdir().unwrap();
        let args = args(dir.path(), config_file(dir.path(), |_| {}), 150);
        let mut serial = Serial::start(&args, Arc::new(AtomicBool::new(false))).unwrap();
        let mut trained = 0;
        let stopped = loop {
            match serial.step().unwrap() {
                Step::Trained => trained += 1,
                Step::Idle | Step::Skipped => {}
                Step::Stopped(why) => break why,
            }
        };
        assert_eq!(stopped, crate::train::StopReason::Frames);
        let (summary, actor) = serial.finish().unwrap();
        assert!(summary.frames >= 150, "{summary:?}");
        assert_eq!(summary.updates, trained);
        // A version per update (no publication interval), and the actor acted with the newest but one
        // at most: it loads a version at its next step.
        assert_eq!(summary.weights_version, summary.updates);
        assert!(actor.policy.1 + 1 >= summary.weights_version, "{actor:?}");
        let c = &summary.counters;
        assert!(c.balanced() && c.accepted > 0, "{c:?}");
        assert_eq!(c.received, actor.counts.published, "every sent rollout went through admission");
        assert_eq!(c.weights_published, summary.weights_version + 1);

        let run = dir.path().join("run");
        let ckpt = summary.checkpoint.clone().expect("a final checkpoint");
        let meta = crate::train::checkpoint::read(&ckpt).unwrap().meta;
        assert_eq!((meta.frames, meta.updates), (summary.frames, summary.updates));
        assert!(
            crate::train::checkpoint::list(&run).unwrap().len() >= 2,
            "a periodic and the final checkpoint"
        );
        let written: Summary =
            serde_json::from_str(&std::fs::read_to_string(run.join("summary.json")).unwrap()).unwrap();
        assert_eq!((written.frames, written.updates), (summary.frames, summary.updates));

        let updates: Vec<UpdateLine> = lines(&run.join("updates.jsonl"));
        assert_eq!(updates.len() as u64, summary.updates);
        assert!(updates.windows(2).all(|w| w[1].update == w[0].update + 1 && w[1].frames > w[0].frames));
        let last = updates.last().unwrap();
        assert_eq!((last.frames, last.weights_version), (summary.frames, summary.weights_version));
        assert!(updates.iter().all(|u| u.policy_loss.is_some_and(f64::is_finite) && u.rollouts > 0));
        let episodes: Vec<EpisodeLine> = lines(&run.join("episodes.jsonl"));
        assert!(!episodes.is_empty() && episodes.len() as u64 <= c.episodes, "{} episodes", episodes.len());
        assert!(episodes
            .iter()
            .all(|e| e.scene == TINY_ROOM && e.length > 0 && e.policy_version <= last.update));
    }

    /// The largest |learner - behaviour| log-prob gap over the taken actions of every batch of a serial
    /// run of `frames` with no policy lag (a version per update: the learner's model at a batch is exactly
    /// the weights that acted it), the learner's forward in `train` mode.
    fn worst_log_prob_gap(edit: impl Fn(&mut Config), frames: u64, train: bool) -> f64 {
        let dir = tempfile::tempdir().unwrap();
        let config = config_file(dir.path(), |c| {
            c.a3c.max_policy_lag = 0;
            c.actor.envs = 4;
            edit(c);
        });
        let args = args(dir.path(), config, frames);
        let mut serial = Serial::start(&args, Arc::new(AtomicBool::new(false))).unwrap();
        let gaps: Rc<RefCell<Vec<(usize, f64)>>> = Rc::default();
        let seen = gaps.clone();
        serial.learner.probe = Some(Box::new(move |model, batch| {
            let out = model.learn_forward(&batch.input, train).unwrap();
            let logp = taken_log_probs(&out.logits, &batch.actions);
            let gap = ((logp - &batch.behaviour_logp).abs() * &batch.mask).max().double_value(&[]);
            seen.borrow_mut().push((batch.real_steps, gap));
        }));
        while !matches!(serial.step().unwrap(), Step::Stopped(_)) {}
        let (summary, _) = serial.finish().unwrap();
        let gaps = gaps.borrow();
        assert_eq!(gaps.len() as u64, summary.updates);
        assert!(summary.updates >= 5, "{summary:?}");
        let worst = gaps.iter().map(|g| g.1).fold(0.0, f64::max);
        let steps: usize = gaps.iter().map(|g| g.0).sum();
        println!(
            "{} updates, {steps} steps compared: largest |learner - behaviour| log-prob gap {worst:e}",
            gaps.len()
        );
        worst
    }

    #[test]
    fn the_learner_recomputes_the_behaviour_log_probs_of_the_actor() {
        // No dropout: rebuilding the memory windows right gives the actor's log-probs.
        let worst = worst_log_prob_gap(|c| c.model.dropout = 0.0, 400, false);
        assert!(worst <= 1e-4, "learner and actor log-probs differ by up to {worst}");
    }

    #[test]
    fn with_shared_dropout_masks_the_learner_recomputes_the_acting_policy() {
        // Dropout 0.3 while acting and learning: the rollouts' keys give the learner the actor's masks.
        let shared = worst_log_prob_gap(|c| c.model.dropout = 0.3, 300, true);
        assert!(shared <= 1e-4, "with the actor's masks, log-probs differ by up to {shared}");
        // Independent masks (the switch off) do not.
        let independent = worst_log_prob_gap(
            |c| {
                c.model.dropout = 0.3;
                c.actor.share_dropout_masks = false;
            },
            300,
            true,
        );
        assert!(independent > 1e-2, "independent masks differ by only {independent}");
    }

    #[test]
    fn serial_mode_learns_and_acts_in_bf16_when_configured() {
        // learner.precision and actor.precision reach the two models of serial mode. Without dropout
        // or lag the learner still recomputes the actor's log-probs, up to bf16 rounding (the two
        // round the same weights, over batches of other shapes).
        let dir = tempfile::tempdir().unwrap();
        let config = config_file(dir.path(), |c| {
            c.model.dropout = 0.0;
            c.a3c.max_policy_lag = 0;
            c.learner.precision = Precision::Bf16;
            c.actor.precision = Precision::Bf16;
        });
        let args = args(dir.path(), config, 100);
        let mut serial = Serial::start(&args, Arc::new(AtomicBool::new(false))).unwrap();
        assert_eq!(serial.actor.model().precision(), Precision::Bf16);
        let gaps: Rc<RefCell<Vec<(Precision, f64)>>> = Rc::default();
        let seen = gaps.clone();
        serial.learner.probe = Some(Box::new(move |model, batch| {
            let out = model.learn_forward(&batch.input, false).unwrap();
            let logp = taken_log_probs(&out.logits, &batch.actions);
            let gap = ((logp - &batch.behaviour_logp).abs() * &batch.mask).max().double_value(&[]);
            seen.borrow_mut().push((model.precision(), gap));
        }));
        while !matches!(serial.step().unwrap(), Step::Stopped(_)) {}
        let (summary, _) = serial.finish().unwrap();
        let gaps = gaps.borrow();
        assert!(summary.updates >= 3 && gaps.len() as u64 == summary.updates, "{summary:?}");
        assert!(gaps.iter().all(|g| g.0 == Precision::Bf16), "{gaps:?}");
        let worst = gaps.iter().map(|g| g.1).fold(0.0, f64::max);
        println!("bf16 actor and learner: largest log-prob gap {worst:e}");
        assert!(worst <= 0.1, "bf16 learner and actor log-probs differ by up to {worst}: {gaps:?}");
        let updates: Vec<UpdateLine> = lines(&dir.path().join("run").join("updates.jsonl"));
        assert!(updates.iter().all(|u| u.policy_loss.is_some_and(f64::is_finite)));
    }
}
