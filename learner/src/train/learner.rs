//! The learner's loop, [`Learner`]: started over Zenoh ([`Learner::start`]) or around serial mode's
//! in-process link ([`Learner::start_serial`]) from a [`Setup`], stepped one batch at a time
//! ([`Learner::step`]; the type's docs list what one step does, in order), and ended with a final
//! checkpoint and the run's [`Summary`] ([`Learner::finish`]). Its state stays private to this file:
//! the loop is the one place that moves it.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use omt_actor::link::{serial_pair, SerialLink};
use omt_common::config::Config;
#[cfg(test)]
use omt_common::model::Model;
use omt_common::objects::OBJECT_NAMES;
use omt_common::wire::{Rollout, Weights};

use crate::train::accounting::Counters;
use crate::train::args::TrainArgs;
use crate::train::batcher::build;
#[cfg(test)]
use crate::train::batcher::Batch;
use crate::train::broadcast::publish_interval;
use crate::train::checkpoint::{self, Checkpoint, Meta};
use crate::train::link::{lock, Link, Queued, SerialEnd, Shared, ZenohLink};
use crate::train::liveness::Watch;
use crate::train::metrics::{EpisodeLine, Lines, UpdateLine};
use crate::train::replay::Recorder;
use crate::train::run::Run;
use crate::train::schedule::learning_rate;
use crate::train::setup::{setup, Setup};
use crate::train::summary::{log_summary, Accounting, LoopTimes, StopReason, Summary};
use crate::train::tb::{TbWriter, TB_DIR};
use crate::train::trainee::{Progress, Trainee};
use crate::train::update::{update, UpdateError, UpdateStats};
use crate::train::val;

/// What one [`Learner::step`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    /// One update on a batch of rollouts.
    Trained,
    /// No rollout to train on (an idle learner republishes its weights now and then).
    Idle,
    /// An update on a batch was skipped: its loss or gradient norm was not finite (counted as
    /// `skipped_nonfinite`; nothing applied, frames and updates unchanged).
    Skipped,
    /// The loop is over: call [`Learner::finish`].
    Stopped(StopReason),
}

/// A test's look at every batch, with the model it is about to update.
#[cfg(test)]
pub(crate) type Probe = Box<dyn FnMut(&Model, &Batch)>;

/// The learner's loop, one [`Learner::step`] at a time.
///
/// One step, in order: the stop checks (signal, frame budget, `--max-seconds`); supervising local actors;
/// a heartbeat when one is due; taking a batch (up to `batch_max_rollouts` queued rollouts, newest
/// first, after dropping those that aged past the lag limit in the queue; waiting briefly when none is
/// queued); recording it (`--record-rollouts`); then, for a non-empty batch: the episode lines, the
/// learning rate at the current frames, the update (batch tensors, forward, backward, RMSprop), frames
/// and updates advanced, a new weights version published when the interval has passed, the update line
/// and progress, a checkpoint every `checkpoint_every_updates`. An empty batch only republishes the
/// weights now and then.
pub struct Learner {
    run: Run,
    net: Trainee,
    at: Progress,
    link: Link,
    shared: Arc<Shared>,
    stop: Arc<AtomicBool>,
    recorder: Option<Recorder>,
    update_lines: Lines,
    episode_lines: Lines,
    /// The same metrics as TensorBoard event files in `tb/` (`tensorboard --logdir runs`).
    tb: TbWriter,
    bar: ProgressBar,
    clocks: Clocks,
    times: LoopTimes,
    /// Actors that sent rollouts, and when last (the weight traffic budget counts those of the last 5 s).
    seen: HashMap<u32, Instant>,
    /// Bytes of one weights version.
    weight_bytes: usize,
    /// Updates skipped in a row for a non-finite loss or gradient norm.
    nonfinite_in_row: u64,
    /// Why the loop stopped, once it has.
    stopped: Option<StopReason>,
    /// What failed, when the loop stopped for a failure.
    failure: Option<String>,
    /// The last checkpoint written.
    last_checkpoint: Option<PathBuf>,
    /// The watch on the actors' signs of life (over Zenoh), and whether its exit deadline passed.
    watch: Option<(Watch, bool)>,
    /// Evaluation during training (`eval.every_frames` > 0).
    val: Option<val::ValSchedule>,
    /// Sees every batch before its update (tests).
    #[cfg(test)]
    pub(crate) probe: Option<Probe>,
}

impl Learner {
    /// Starts the learner process of `args` over Zenoh: the run folder, the model (resumed on
    /// `--resume`), the session with its inbox task and weights publisher, the first weights version
    /// published, and the `--local-actors`.
    pub fn start(args: &TrainArgs) -> Result<Learner> {
        let s = setup(args)?;
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .context("starting the Tokio runtime")?;
        let stop = omt_common::cli::stop_flag(&rt)?;
        let recording = s.recorder.is_some();
        let link = ZenohLink::open(rt, &s.run.config, s.codec.clone(), s.shared.clone(), recording)?;
        let mut learner = Learner::assemble(s, Link::Zenoh(Box::new(link)), stop)?;
        learner.publish()?;
        // The first version is out (and served to queries) before any local actor starts.
        learner.link.flush_first()?;
        tracing::info!(
            "learner listening on {:?}, run id {}, epoch {}, weights version {}",
            learner.run.config.zenoh.learner.listen,
            learner.run.id,
            learner.run.epoch,
            learner.at.version
        );
        learner.start_local_actors()?;
        learner.clocks = Clocks::new(&learner.run.config);
        let l = &learner.run.config.learner;
        learner.watch =
            Some((Watch::new(l.no_actor_warn_s, l.no_actor_exit_s, learner.run.args.wait_for_actors), false));
        Ok(learner)
    }

    /// Starts the learner of `args` in serial mode: as [`Learner::start`], but its rollouts come from and
    /// its weights go to the returned in-process link, for the one actor of [`crate::train::serial`]. `stop`
    /// ends the loop like a signal.
    pub fn start_serial(args: &TrainArgs, stop: Arc<AtomicBool>) -> Result<(Learner, SerialLink)> {
        if args.local_actors > 0 {
            bail!("--serial runs its one actor in this process (fix: drop --local-actors)");
        }
        if !args.listen.is_empty() {
            bail!("--serial opens no Zenoh session (fix: drop --listen)");
        }
        let s = setup(args)?;
        let (actor_end, peer) = serial_pair(s.codec.clone());
        let end =
            SerialEnd::new(s.codec.clone(), peer, s.run.config.a3c.max_policy_lag, s.recorder.is_some());
        let mut learner = Learner::assemble(s, Link::Serial(end), stop)?;
        learner.publish()?;
        tracing::info!(
            "serial mode: one actor in this process, run id {}, epoch {}, weights version {}",
            learner.run.id,
            learner.run.epoch,
            learner.at.version
        );
        learner.clocks = Clocks::new(&learner.run.config);
        Ok((learner, actor_end))
    }

    fn assemble(s: Setup, link: Link, stop: Arc<AtomicBool>) -> Result<Learner> {
        let Setup { run, net, at, shared, recorder, .. } = s;
        let (updates_path, episodes_path) = (run.dir.join("updates.jsonl"), run.dir.join("episodes.jsonl"));
        let (update_lines, episode_lines) = if run.args.resume {
            // Lines written after the checkpoint (before a kill) would appear twice, a torn one break plot.
            let m = at.metrics_at;
            (
                Lines::resume(&updates_path, m.map(|m| m.updates_jsonl))?,
                Lines::resume(&episodes_path, m.map(|m| m.episodes_jsonl))?,
            )
        } else {
            (Lines::open(&updates_path)?, Lines::open(&episodes_path)?)
        };
        let tb = TbWriter::create(&run.dir.join(TB_DIR))?;
        let bar = omt_common::cli::terminal_bar(
            at.end_frames,
            "{elapsed_precise} [{wide_bar}] {pos}/{len} frames {per_sec} ETA {eta} {msg}",
        );
        bar.set_position(at.frames);
        // The weight traffic budget: the size of one version.
        let weight_bytes: usize = net.model.var_store().variables().values().map(|t| t.numel() * 4).sum();
        // Benchmarks divide the bytes a link carried per version by it (deploy/scale_netns.sh).
        tracing::info!("weights: {weight_bytes} bytes of f32 values per version");
        // Weights that never change (--consume-only) are not worth evaluating.
        let val = if run.args.consume_only {
            None
        } else {
            let exe = std::env::current_exe()
                .context("locating omt-learner for the evaluations during training")?;
            val::ValSchedule::open(&run.dir, &run.config, run.args.resume, exe)?
        };
        Ok(Learner {
            clocks: Clocks::new(&run.config),
            run,
            net,
            at,
            link,
            shared,
            stop,
            recorder,
            update_lines,
            episode_lines,
            tb,
            bar,
            times: LoopTimes::default(),
            seen: HashMap::new(),
            weight_bytes,
            nonfinite_in_row: 0,
            stopped: None,
            failure: None,
            last_checkpoint: None,
            watch: None,
            val,
            #[cfg(test)]
            probe: None,
        })
    }

    fn start_local_actors(&mut self) -> Result<()> {
        let (n, threads) = (self.run.args.local_actors, self.run.config.actor.threads.max(1));
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        if n * threads > cores {
            tracing::warn!(
                "{n} local actors of {threads} thread(s) each oversubscribe this machine's {cores} cores beside the learner: \
                 they crowd each other and the learner (docs/training.md). For more environments raise \
                 actor.envs instead"
            );
        }
        if n > 0 {
            let config = self.run.args.config.display().to_string();
            let command = vec!["--config".to_owned(), config, "--run-id".into(), self.run.id.clone()];
            self.link.spawn_actors(n, command, &self.run.config.zenoh.learner.listen)?;
        }
        Ok(())
    }

    /// The resolved config of the run (`run.id` filled in).
    pub fn config(&self) -> &Config {
        &self.run.config
    }

    /// The run folder.
    pub fn run_dir(&self) -> &Path {
        &self.run.dir
    }

    /// `(frames, updates, weights version)` of the run so far.
    pub fn progress(&self) -> (u64, u64, u64) {
        (self.at.frames, self.at.updates, self.at.version)
    }

    /// Counts the time since the loop's last lap as waiting for rollouts: serial mode calls it after the
    /// actor's turn, which is what the learner waits for there.
    pub fn waited(&mut self) {
        self.times.wait += lap(&mut self.clocks.mark);
    }

    /// Copies the weights out as version `at.version` and hands them to the actors.
    fn publish(&mut self) -> Result<()> {
        let w = Weights::from_var_store(self.run.epoch, self.at.version, self.net.model.var_store())?;
        self.shared.version.store(self.at.version, Ordering::SeqCst);
        self.link.offer(&self.shared, w)
    }

    fn heartbeat(&mut self) {
        self.clocks.last_stats = Instant::now();
        self.link.heartbeat(&self.shared);
    }

    /// Why the next [`Learner::step`] will stop the loop, if it will.
    pub fn stop_reason(&self) -> Option<StopReason> {
        if self.stop.load(Ordering::SeqCst) {
            return Some(StopReason::Signal);
        }
        if self.at.frames >= self.at.end_frames {
            return Some(StopReason::Frames);
        }
        if self.run.args.max_seconds.is_some_and(|s| self.clocks.started.elapsed().as_secs_f64() >= s) {
            return Some(StopReason::Seconds);
        }
        if self.nonfinite_in_row >= self.run.config.learner.max_nonfinite_updates {
            return Some(StopReason::NonFinite);
        }
        if self.link.check_alive().is_err() {
            return Some(StopReason::LinkFailed);
        }
        if self.watch.as_ref().is_some_and(|(_, past)| *past) {
            return Some(StopReason::NoActors);
        }
        None
    }

    /// One iteration of the loop (see the type's docs).
    pub fn step(&mut self) -> Result<Step> {
        if let Some((watch, past)) = &mut self.watch {
            *past = watch.check(self.shared.heard.silent_for());
        }
        if let Some(why) = self.stop_reason() {
            match why {
                StopReason::Signal => tracing::info!("signal: stopping"),
                StopReason::Seconds => tracing::info!("--max-seconds reached"),
                StopReason::Frames => {}
                StopReason::NonFinite => tracing::error!(
                    "{} updates in a row had a non-finite loss or gradient norm: stopping with the last finite weights",
                    self.nonfinite_in_row
                ),
                StopReason::LinkFailed => {
                    let e = self.link.check_alive().err().unwrap_or_default();
                    tracing::error!("{e}: stopping with a final checkpoint");
                    self.failure = Some(e);
                }
                StopReason::NoActors => {
                    let e = self.watch.as_ref().map(|(w, _)| w.failure()).unwrap_or_default();
                    tracing::error!("{e}: stopping with a final checkpoint");
                    self.failure = Some(e);
                }
            }
            self.stopped = Some(why);
            return Ok(Step::Stopped(why));
        }
        if let Some(v) = &mut self.val {
            v.poll(&mut self.tb);
        }
        self.link.supervise();
        if self.clocks.last_stats.elapsed() >= self.clocks.stats_every {
            self.heartbeat();
        }
        self.times.other += lap(&mut self.clocks.mark);
        let (batch, flow_changed) = self.take_batch();
        self.times.wait += lap(&mut self.clocks.mark);
        if flow_changed {
            self.heartbeat();
        }
        self.record(&batch);
        let batch: Vec<Rollout> = batch.into_iter().map(|(r, _)| r).collect();
        if batch.is_empty() {
            self.republish_when_idle()?;
            self.times.publish += lap(&mut self.clocks.mark);
            return Ok(Step::Idle);
        }
        self.train_on(&batch)
    }

    /// The next batch and whether taking it changed the flow-control flag.
    fn take_batch(&mut self) -> (Vec<Queued>, bool) {
        self.link.collect(&self.shared);
        let shared = self.shared.clone();
        let patience = self.link.patience();
        {
            let q = lock(&shared.queue);
            if q.is_empty() && !patience.is_zero() {
                drop(shared.ready.wait_timeout(q, patience).unwrap_or_else(|p| p.into_inner()));
            }
        }
        // Counters, then queue (the order of `Shared::admit`), so that a snapshot of the counters always
        // balances: a rollout is in the queue or in exactly one counter.
        let mut c = lock(&shared.counters);
        let mut q = lock(&shared.queue);
        // Rollouts that aged past the lag limit while queued (the actors outpace the learner) are
        // dropped here and counted, so the queue stays bounded by what the lag limit allows.
        let (version, max_lag) = (self.at.version, self.run.config.a3c.max_policy_lag);
        let before = q.len();
        q.retain(|(r, _)| version.saturating_sub(r.policy_version) <= max_lag);
        c.dropped_in_queue += (before - q.len()) as u64;
        drop(c);
        // Newest first: when the actors outpace the learner, the freshest rollouts (least policy
        // lag, closest to the reference's on-policy A3C) are trained on and the oldest age out.
        let n = q.len().min(self.run.config.learner.batch_max_rollouts);
        let from = q.len() - n;
        let batch = q.drain(from..).collect();
        (batch, shared.flow.observe(q.len()).is_some())
    }

    /// Writes the batch's payloads to the `--record-rollouts` file (after `--record-after-s`).
    fn record(&mut self, batch: &[Queued]) {
        if let Some(rec) = &mut self.recorder {
            if !batch.is_empty()
                && self.clocks.started.elapsed().as_secs_f64() >= self.run.args.record_after_s
            {
                let payloads: Vec<&[u8]> = batch.iter().filter_map(|(_, p)| p.as_deref()).collect();
                rec.record_batch(&payloads);
            }
        }
    }

    /// An idle learner republishes its weights: an actor that reconnected after this learner's first
    /// publication (a restart, a slow link) would otherwise act on another epoch forever, and its
    /// rollouts, all dropped, would never bring the update that publishes again.
    fn republish_when_idle(&mut self) -> Result<()> {
        if self.clocks.last_publish.elapsed() >= self.clocks.publish_every.max(Duration::from_secs(1)) {
            self.publish()?;
            self.clocks.last_publish = Instant::now();
        }
        Ok(())
    }

    /// The non-empty half of a step: metrics, update, publication, checkpoint.
    fn train_on(&mut self, batch: &[Rollout]) -> Result<Step> {
        let interval = self.note_actors(batch);
        let facts = BatchFacts::of(batch, self.at.version);
        self.write_episodes(batch)?;
        let c = &self.run.config;
        self.at.lr = learning_rate(c.optim.lr, self.at.frames, c.a3c.total_frames, c.optim.lr_decay);
        self.times.write += lap(&mut self.clocks.mark);
        let Learned::Applied(stats) = self.learn(batch)? else {
            lock(&self.shared.counters).skipped_rollouts += batch.len() as u64;
            return Ok(Step::Skipped);
        };
        self.at.frames += facts.steps as u64;
        self.shared.frames.store(self.at.frames, Ordering::SeqCst);
        self.at.updates += 1;
        {
            let mut c = lock(&self.shared.counters);
            c.updates = self.at.updates;
            c.trained += batch.len() as u64;
        }
        let counters = self.shared.snapshot();
        if self.clocks.last_publish.elapsed() >= interval {
            self.at.version += 1;
            self.publish()?;
            self.clocks.last_publish = Instant::now();
        }
        self.times.publish += lap(&mut self.clocks.mark);
        let line = self.update_line(&facts, stats.as_ref(), counters, interval);
        let written = self.update_lines.write(&line);
        self.metrics_written(written);
        let value = serde_json::to_value(&line)?;
        let written = self.tb.update_line(&value).map_err(anyhow::Error::from);
        self.metrics_written(written);
        self.show_progress(&line);
        self.times.write += lap(&mut self.clocks.mark);
        if self.at.updates % self.run.config.learner.checkpoint_every_updates == 0 {
            if let Ok(Some(path)) = self.checkpoint() {
                tracing::debug!("checkpoint {}", path.display());
            }
            self.times.checkpoint += lap(&mut self.clocks.mark);
        }
        if let Some(k) = self.val.as_mut().and_then(|v| v.due(self.at.frames)) {
            let state = self.state();
            if let Some(v) = &mut self.val {
                v.snapshot(k, &state);
            }
            self.times.checkpoint += lap(&mut self.clocks.mark);
        }
        Ok(Step::Trained)
    }

    /// Counts a failed metrics write (a full disk) and logs the first and every 1000th: the run goes on
    /// to its final checkpoint without those lines.
    fn metrics_written(&mut self, written: Result<()>) {
        if let Err(e) = written {
            let n = {
                let mut c = lock(&self.shared.counters);
                c.metrics_write_errors += 1;
                c.metrics_write_errors
            };
            if n == 1 || n % 1000 == 0 {
                tracing::error!("{e:#} ({n} metrics writes failed so far; the run goes on without them)");
            }
        }
    }

    /// Notes the batch's actors as active; returns the publication interval their number allows.
    fn note_actors(&mut self, batch: &[Rollout]) -> Duration {
        let now = Instant::now();
        for r in batch {
            self.seen.insert(r.actor, now);
        }
        self.seen.retain(|_, at| now.duration_since(*at) < Duration::from_secs(5));
        let budget = self.run.config.learner.weights_mb_per_s;
        publish_interval(self.clocks.publish_every, self.seen.len(), self.weight_bytes, budget)
    }

    fn write_episodes(&mut self, batch: &[Rollout]) -> Result<()> {
        let mut results = Vec::new();
        for r in batch {
            if let Some(e) = &r.episode {
                let line = EpisodeLine {
                    frames: self.at.frames,
                    actor: r.actor,
                    env: r.env,
                    scene: e.scene.clone(),
                    target: OBJECT_NAMES.get(e.target as usize).copied().unwrap_or("?").to_owned(),
                    episode_return: e.episode_return,
                    length: e.length,
                    success: e.success,
                    spl: e.spl,
                    policy_version: r.policy_version,
                };
                results.push(self.episode_lines.write(&line));
                results
                    .push(self.tb.episode_line(&serde_json::to_value(&line)?).map_err(anyhow::Error::from));
            }
        }
        for written in results {
            self.metrics_written(written);
        }
        Ok(())
    }

    /// Builds the batch tensors and applies one update (none when the learner does not learn), or skips
    /// it for a non-finite loss or gradient norm (counted).
    fn learn(&mut self, batch: &[Rollout]) -> Result<Learned> {
        if !self.net.learns {
            return Ok(Learned::Applied(None));
        }
        let (n, c) = (&mut self.net, &self.run.config);
        let b = build(batch, n.context, n.feature_dim, n.lstm_shape, c.a3c.gamma, c.env.clip_rewards, n.dev)?;
        self.times.build += lap(&mut self.clocks.mark);
        #[cfg(test)]
        if let Some(probe) = &mut self.probe {
            probe(&n.model, &b);
        }
        let result = update(&mut n.model, &mut n.opt, std::slice::from_ref(&b), &c.a3c, self.at.lr);
        self.times.update += lap(&mut self.clocks.mark);
        match result {
            Ok(stats) => {
                self.nonfinite_in_row = 0;
                Ok(Learned::Applied(Some(stats)))
            }
            Err(e @ UpdateError::NonFinite { step, .. }) => {
                if step > 0 {
                    // The earlier, finite PPO epochs were applied.
                    n.model.weights_changed();
                }
                self.nonfinite_in_row += 1;
                lock(&self.shared.counters).skipped_nonfinite += 1;
                tracing::warn!(
                    "update {} ({} in a row, limit learner.max_nonfinite_updates = {}): {e}",
                    self.at.updates + 1,
                    self.nonfinite_in_row,
                    c.learner.max_nonfinite_updates
                );
                Ok(Learned::Skipped)
            }
            Err(e) => Err(e.into()),
        }
    }

    fn update_line(
        &self,
        facts: &BatchFacts,
        stats: Option<&UpdateStats>,
        counters: Counters,
        interval: Duration,
    ) -> UpdateLine {
        let secs = self.clocks.started.elapsed().as_secs_f64();
        UpdateLine {
            update: self.at.updates,
            frames: self.at.frames,
            elapsed_s: secs,
            fps: (self.at.frames - self.at.start_frames) as f64 / secs.max(1e-9),
            lr: self.at.lr,
            policy_loss: stats.map(|s| s.policy_loss),
            value_loss: stats.map(|s| s.value_loss),
            entropy: stats.map(|s| s.entropy),
            grad_norm: stats.map(|s| s.grad_norm),
            health: stats.map(|s| s.health.clone()),
            rollouts: facts.lags.len(),
            steps: facts.steps,
            policy_lag_mean: facts.lag_mean(),
            policy_lag_max: facts.lags.iter().copied().max().unwrap_or(0),
            actor_version_max: facts.actor_version_max,
            weights_version: self.at.version,
            queued: lock(&self.shared.queue).len(),
            dropped_in_queue: counters.dropped_in_queue,
            counters,
            loop_s: self.times,
            actors_active: self.seen.len(),
            publish_interval_ms: interval.as_millis() as u64,
        }
    }

    /// The progress bar on a terminal, else a log line every 5 s.
    fn show_progress(&mut self, line: &UpdateLine) {
        let end = self.at.end_frames;
        self.bar.set_position(line.frames.min(end));
        self.bar.set_message(format!("v{} lag {:.1}", line.weights_version, line.policy_lag_mean));
        if self.bar.is_hidden() && self.clocks.last_log.elapsed() >= Duration::from_secs(5) {
            self.clocks.last_log = Instant::now();
            let left = end.saturating_sub(line.frames) as f64 / line.fps.max(1e-9);
            tracing::info!(
                "{}/{end} frames, {} updates, {:.0} frames/s, weights v{}, ETA {left:.0} s",
                line.frames,
                line.update,
                line.fps,
                line.weights_version
            );
        }
    }

    /// Writes a checkpoint of the current state and prunes old ones; returns its path, or `None` when
    /// it was refused for a non-finite tensor (counted and logged; the previous checkpoint stays the
    /// latest, and the run goes on: its non-finite guard stops it if it keeps diverging). An I/O error
    /// (a full disk) is counted as `checkpoints_failed` and returned; the write leaves no temporary
    /// file, the previous checkpoint stays the latest, and a periodic checkpoint's caller goes on.
    fn checkpoint(&mut self) -> Result<Option<PathBuf>> {
        let ckpt = self.state();
        match checkpoint::write(&self.run.dir, &ckpt) {
            Ok(path) => {
                if let Err(e) = checkpoint::prune(&self.run.dir, self.run.config.learner.keep_checkpoints) {
                    tracing::warn!("pruning old checkpoints: {e}");
                }
                self.last_checkpoint = Some(path.clone());
                Ok(Some(path))
            }
            Err(e @ checkpoint::CheckpointError::NonFinite { .. }) => {
                lock(&self.shared.counters).checkpoints_refused += 1;
                tracing::error!("{e}");
                Ok(None)
            }
            Err(e) => {
                lock(&self.shared.counters).checkpoints_failed += 1;
                tracing::error!(
                    "{e} (the previous checkpoint {:?} stays the latest; the run goes on)",
                    self.last_checkpoint
                );
                Err(e.into())
            }
        }
    }

    /// The learner's state now, as a checkpoint: the weights, the optimizer and where the run stands.
    fn state(&self) -> Checkpoint {
        let meta = Meta {
            format: checkpoint::FORMAT_VERSION,
            frames: self.at.frames,
            updates: self.at.updates,
            weights_version: self.at.version,
            epoch: self.run.epoch,
            lr: self.at.lr,
            counters: self.shared.snapshot(),
            config_toml: self.run.resolved.clone(),
            metrics: Some(checkpoint::MetricsAt {
                updates_jsonl: self.update_lines.position(),
                episodes_jsonl: self.episode_lines.position(),
            }),
            checksum: 0,
        };
        Checkpoint::capture(self.net.model.var_store(), &self.net.opt, meta)
    }

    /// Ends the run: a final checkpoint, the recording closed, the link closed (local actors killed, the
    /// last weights sent), `summary.json` written. When the final checkpoint could not be written (a
    /// full disk), the rest is done all the same and the error is returned last.
    pub fn finish(mut self) -> Result<Summary> {
        self.bar.finish_and_clear();
        let flushed = self.tb.flush().map_err(anyhow::Error::from);
        self.metrics_written(flushed);
        let elapsed_s = self.clocks.started.elapsed().as_secs_f64();
        let final_checkpoint = self.checkpoint();
        let last_checkpoint = self.last_checkpoint.clone();
        if let Some(rec) = self.recorder.take() {
            let (batches, rollouts) = rec.finish()?;
            let path = self.run.args.record_rollouts.as_deref().unwrap_or(Path::new("?"));
            tracing::info!("recorded {batches} batches ({rollouts} rollouts) into {}", path.display());
        }
        let silence = self.watch.as_ref().map(|(w, _)| w.report());
        let Learner { run, at, link, shared, times, stopped, failure, val, mut tb, stop, .. } = self;
        let (publisher, actor_restarts, actors) = link.close();
        // Nothing is admitted any more: what is still queued is never trained on.
        shared.abandon_queue();
        // With the actors gone, the evaluations still to do at the end of the budget have the CPU; after
        // any other stop they are left for the resume.
        let complete = stopped == Some(StopReason::Frames) && at.frames >= run.config.a3c.total_frames;
        let val = val.map(|v| v.finish(complete, &mut tb, &stop));
        if let Err(e) = tb.flush() {
            tracing::warn!("{e}");
        }
        let counters = shared.snapshot();
        let accounting =
            Accounting { balanced: counters.balanced_end_to_end(), identity: counters.identity() };
        if !accounting.balanced {
            tracing::error!("the accounting does not balance (a bug): {}", accounting.identity);
        }
        let summary = Summary {
            run_dir: run.dir.clone(),
            run_id: run.id,
            epoch: run.epoch,
            start_frames: at.start_frames,
            frames: at.frames,
            start_updates: at.start_updates,
            updates: at.updates,
            weights_version: at.version,
            elapsed_s,
            fps: (at.frames - at.start_frames) as f64 / elapsed_s.max(1e-9),
            updates_per_s: (at.updates - at.start_updates) as f64 / elapsed_s.max(1e-9),
            dropped_in_queue: counters.dropped_in_queue,
            actor_restarts,
            checkpoint: last_checkpoint,
            counters,
            val,
            loop_s: times,
            publish_thread_s: publisher.busy.as_secs_f64(),
            weights_superseded: publisher.superseded,
            stop_reason: stopped,
            failure,
            accounting,
            actors,
            silence,
        };
        let text = serde_json::to_string_pretty(&summary).context("writing the summary")?;
        // Atomic: a crash while writing leaves no torn summary for scripts to misread.
        let written = omt_sim::dataset::write_atomically(&run.dir.join("summary.json"), text.as_bytes())
            .with_context(|| format!("writing summary.json into {}", run.dir.display()));
        log_summary(&summary, &publisher);
        final_checkpoint.with_context(|| {
            format!(
                "the final checkpoint was not written; the last one is {:?} (fix: free space in {}, then resume)",
                summary.checkpoint,
                run.dir.display()
            )
        })?;
        written?;
        Ok(summary)
    }
}

/// The loop's clocks and intervals.
struct Clocks {
    started: Instant,
    last_publish: Instant,
    last_log: Instant,
    last_stats: Instant,
    /// Where the last [`lap`] ended.
    mark: Instant,
    publish_every: Duration,
    stats_every: Duration,
}

impl Clocks {
    fn new(config: &Config) -> Clocks {
        let now = Instant::now();
        Clocks {
            started: now,
            last_publish: now,
            last_log: now,
            last_stats: now,
            mark: now,
            publish_every: Duration::from_millis(config.learner.publish_interval_ms),
            stats_every: Duration::from_millis(config.learner.heartbeat_interval_ms),
        }
    }
}

/// What [`Learner`]'s `learn` did with a batch.
enum Learned {
    /// The update was applied (its stats; none when the learner does not learn).
    Applied(Option<UpdateStats>),
    /// Skipped for a non-finite loss or gradient norm: nothing applied.
    Skipped,
}

/// What a batch is, for its metrics line: the policy lag of each rollout, the newest acting version,
/// the real steps.
struct BatchFacts {
    lags: Vec<u64>,
    actor_version_max: u64,
    steps: usize,
}

impl BatchFacts {
    fn of(batch: &[Rollout], version: u64) -> BatchFacts {
        BatchFacts {
            lags: batch.iter().map(|r| version.saturating_sub(r.policy_version)).collect(),
            actor_version_max: batch.iter().map(|r| r.policy_version).max().unwrap_or(0),
            steps: batch.iter().map(|r| r.steps.len()).sum(),
        }
    }

    fn lag_mean(&self) -> f64 {
        self.lags.iter().sum::<u64>() as f64 / self.lags.len().max(1) as f64
    }
}

/// Seconds since `mark`, which moves to now.
fn lap(mark: &mut Instant) -> f64 {
    let now = Instant::now();
    let secs = now.duration_since(*mark).as_secs_f64();
    *mark = now;
    secs
}

#[cfg(test)]
mod reliability_tests;
