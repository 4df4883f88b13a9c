//! The actor process's main loop: K offline environments stepped together through the local model,
//! every step fed to a [`RolloutBuilder`] per environment, every closed rollout published to the learner.
//!
//! The loop is synchronous on the calling thread (libtorch and the table-lookup environments are CPU
//! work); the Zenoh session lives on a small Tokio runtime beside it, and each publication is one
//! `block_on`. Weights: the latest by query at start (a late joiner never waits for the next broadcast),
//! then every newer broadcast, polled between steps. A learner restart is survived because the session
//! reconnects on its own and [`WeightSource`] takes any version of a new learner epoch; a failed
//! publication is logged and retried, never fatal. SIGINT and SIGTERM end the loop after the current
//! step.

use std::future::IntoFuture;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use omt_common::action::{Action, NUM_ACTIONS};
use omt_common::config::Config;
use omt_common::model::{ActOptions, ActorState, ModelKind, Observations};
use omt_common::wire::{
    check_run_id, Codec, EpisodeSummary, RecurrentState, Rollout, Sender, Stats, Target, GRID_CELLS, WORD_DIM,
};
use omt_sim::offline::{Dataset, VecEnv};
use omt_sim::task::TaskConfig;
use tch::{Device, Kind, Tensor};

use crate::net::{open_session, Backoff, FlowSignal, MessagePublisher, WeightSource};
use crate::rollout::{Frame, RolloutBuilder, StepRecord};

/// What one actor process runs.
#[derive(Clone, Debug)]
pub struct ActorArgs {
    /// The run's config file (the learner's).
    pub config: PathBuf,
    /// This actor's id (rollout key `omt/<run>/rollout/<id>`, and part of its environment seed).
    pub actor_id: u32,
    /// Run id; `None` takes `run.id` of the config.
    pub run_id: Option<String>,
    /// Endpoints to connect to instead of `zenoh.actor.connect`.
    pub connect: Vec<String>,
    /// Stop after this many environment steps (all K environments together); `None` runs until a signal.
    pub max_steps: Option<u64>,
}

/// Training room names of `config` (all 80 training rooms when `env.rooms` is empty).
pub fn room_names(config: &Config) -> Vec<String> {
    config.room_numbers().into_iter().map(|n| format!("FloorPlan{n}")).collect()
}

/// The current observation of every environment.
fn frames(envs: &VecEnv, feature_dim: usize) -> Vec<Frame> {
    (0..envs.len())
        .map(|i| {
            let env = envs.env(i);
            let mut feature = vec![0f32; feature_dim];
            env.feature_into(&mut feature);
            Frame { feature, grid: env.grid().iter().flatten().copied().collect() }
        })
        .collect()
}

fn target_of(envs: &VecEnv, i: usize) -> Target {
    let env = envs.env(i);
    Target { object: env.target(), word: env.target_vector().to_vec() }
}

/// Per-environment recurrent state `[2, layers, hidden]` (h then c) of baseline-lstm, before a step.
fn recurrent_states(state: &ActorState) -> Result<Vec<Option<RecurrentState>>> {
    let k = state.envs();
    let Some((h, c)) = state.lstm_state() else { return Ok(vec![None; k]) };
    let (layers, hidden) = (h.size()[0], h.size()[2]);
    (0..k)
        .map(|i| {
            let both = Tensor::stack(&[h.select(1, i as i64), c.select(1, i as i64)], 0).contiguous();
            let data = Vec::<f32>::try_from(both.flatten(0, -1)).context("reading the LSTM state")?;
            Ok(Some(RecurrentState { shape: vec![2, layers as u32, hidden as u32], data }))
        })
        .collect()
}

/// Samples one action per row of `logits` `[K, 9]`; returns the actions and their log-probabilities.
fn sample(logits: &Tensor) -> Result<(Vec<u8>, Vec<f32>)> {
    let logp = logits.log_softmax(-1, Kind::Float);
    let picked = logp.exp().multinomial(1, true);
    let taken = logp.gather(1, &picked, false).squeeze_dim(1);
    let actions = Vec::<i64>::try_from(picked.squeeze_dim(1)).context("reading sampled actions")?;
    let logps = Vec::<f32>::try_from(taken).context("reading log-probabilities")?;
    Ok((actions.into_iter().map(|a| a as u8).collect(), logps))
}

/// Publishes `rollout`, retrying a failed publication a few times (a learner that restarts leaves the
/// session briefly without a route); returns its size in bytes when it went out.
fn publish(
    rt: &tokio::runtime::Runtime,
    publisher: &MessagePublisher,
    rollout: &Rollout,
    stop: &AtomicBool,
) -> Option<usize> {
    let mut wait = Duration::from_millis(100);
    for attempt in 1..=5 {
        match rt.block_on(publisher.send_rollout(rollout)) {
            Ok(bytes) => return Some(bytes),
            Err(e) => {
                tracing::warn!("publishing a rollout (attempt {attempt} of 5): {e}");
                if stop.load(Ordering::SeqCst) {
                    return None;
                }
                std::thread::sleep(wait);
                wait *= 2;
            }
        }
    }
    None
}

/// Lowers this process's scheduling priority to `nice` (`actor.nice`; 0 leaves it). A failure only warns:
/// the actor works at any priority.
fn set_niceness(nice: i32) {
    if nice == 0 {
        return;
    }
    // SAFETY: setpriority(2) with PRIO_PROCESS and who = 0 changes only this process's niceness; it
    // reads no memory of ours.
    let rc = unsafe { libc::setpriority(libc::PRIO_PROCESS as _, 0, nice) };
    if rc == 0 {
        tracing::debug!("actor niceness {nice}");
    } else {
        tracing::warn!("setting niceness {nice} (actor.nice): {}", std::io::Error::last_os_error());
    }
}

/// Runs one actor until SIGINT/SIGTERM (or `max_steps`).
pub fn run(args: &ActorArgs) -> Result<()> {
    let mut config = Config::load(&args.config)?;
    if !args.connect.is_empty() {
        config.zenoh.actor.connect = args.connect.clone();
    }
    let run_id = args.run_id.clone().unwrap_or_else(|| config.run.id.clone());
    if run_id.is_empty() {
        bail!(
            "no run id: pass --run-id (the learner logs it, it is its run folder's name) or set run.id in {}",
            args.config.display()
        );
    }
    check_run_id(&run_id).map_err(anyhow::Error::msg)?;
    tch::set_num_threads(config.actor.threads as i32);
    set_niceness(config.actor.nice);

    let rooms = room_names(&config);
    let dataset = Arc::new(Dataset::open(&config.env.dataset_dir, &rooms, None).with_context(|| {
        format!(
            "opening rooms {rooms:?} in {} (fix: build them with `omt-sim build --scenes ...`)",
            config.env.dataset_dir.display()
        )
    })?);
    let feature_dim = dataset.feature_dim();
    let tasks = dataset.tasks();
    // Rewards travel unclipped: the learner clips them when `env.clip_rewards` says so.
    let task = TaskConfig {
        clip_rewards: false,
        max_steps_train: config.env.train_episode_cap,
        max_steps_eval: config.env.eval_episode_cap,
        bbox_reward_scale: config.env.bbox_reward_scale,
        failed_done_reward: config.env.failed_done_reward,
        ..TaskConfig::default()
    };
    let k = config.actor.envs;
    let seed = config.run.seed.wrapping_mul(1_000_003).wrapping_add(u64::from(args.actor_id));
    let mut envs = VecEnv::new(dataset.clone(), tasks, k, task, false, seed)?;
    tch::manual_seed(seed as i64);
    let scene_seed = dataset.rooms.first().map_or(0, |r| r.meta.key.scene_seed);
    let mut model =
        omt_sim::relations::build_model(&config.model, feature_dim as i64, Device::Cpu, scene_seed)?;
    let mut state = model.new_actor_state(k)?;

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .context("starting the Tokio runtime")?;
    let stop = omt_common::cli::stop_flag(&rt)?;
    let codec = Codec::new(&run_id, config.zenoh.limits()).map_err(anyhow::Error::msg)?;
    let session = rt.block_on(open_session(&config.zenoh))?;
    let mut source = rt.block_on(WeightSource::declare(&session, codec.clone()))?;
    let publisher = rt.block_on(MessagePublisher::rollouts(&session, codec.clone(), args.actor_id))?;
    let stats_pub = rt.block_on(MessagePublisher::stats(&session, codec.clone()))?;
    let flow = rt.block_on(FlowSignal::declare(&session, codec.clone()))?;
    let backoff = Backoff {
        init: Duration::from_millis(config.actor.weights_retry_init_ms),
        max: Duration::from_millis(config.actor.weights_retry_max_ms),
        query_timeout: Duration::from_millis(config.actor.weights_query_timeout_ms),
    };
    tracing::info!(
        "actor {} of run {run_id}: {k} envs over {} rooms, model {}, waiting for weights",
        args.actor_id,
        rooms.len(),
        config.model.kind
    );
    let weights = loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        // Short rounds, so that a signal while no learner answers still ends the actor promptly.
        match rt.block_on(source.fetch_latest(backoff, Duration::from_secs(3))) {
            Ok(w) => break w,
            Err(e) => tracing::warn!("{e}; still trying"),
        }
    };
    weights.load_into(model.var_store_mut())?;
    model.weights_changed();
    let mut policy = (weights.epoch, weights.version);
    tracing::info!("actor {}: weights epoch {} version {}", args.actor_id, policy.0, policy.1);
    if config.model.kind == ModelKind::Random {
        tracing::info!("model random: uniform actions, the weights only set the policy epoch and version");
    }

    let precision = config.actor.observation_precision;
    let mut builders: Vec<RolloutBuilder> = (0..k)
        .map(|i| {
            RolloutBuilder::new(args.actor_id, i as u32, config.a3c.max_t, model.context_len(), precision)
        })
        .collect();
    let mut current = frames(&envs, feature_dim);
    for (i, b) in builders.iter_mut().enumerate() {
        b.begin_episode(target_of(&envs, i), current[i].clone());
    }
    let mut starts = vec![true; k];
    let (mut steps, mut episodes, mut published, mut lost) = (0u64, 0u64, 0u64, 0u64);
    let started = Instant::now();
    // Where the time goes (the closing log line): publishing (encoding + Zenoh), and waiting on the
    // learner's flow control.
    let (mut publish_time, mut paused_time, mut bytes_out) = (Duration::ZERO, Duration::ZERO, 0u64);
    let mut last_stats = Instant::now();
    let stats_every = Duration::from_millis(config.actor.stats_interval_ms);

    while !stop.load(Ordering::SeqCst) && args.max_steps.is_none_or(|m| steps < m) {
        if flow.paused() {
            let since = Instant::now();
            while flow.paused() && !stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(2));
            }
            paused_time += since.elapsed();
        }
        if let Some(w) = source.try_newer() {
            match w.load_into(model.var_store_mut()) {
                Ok(()) => {
                    model.weights_changed();
                    policy = (w.epoch, w.version);
                }
                Err(e) => tracing::warn!("ignoring weights version {}: {e}", w.version),
            }
        }
        let features: Vec<f32> = current.iter().flat_map(|f| f.feature.iter().copied()).collect();
        let grids: Vec<f32> = current.iter().flat_map(|f| f.grid.iter().copied()).collect();
        let targets: Vec<f32> = (0..k).flat_map(|i| envs.env(i).target_vector().to_vec()).collect();
        let (features, grids, targets) = (
            Tensor::from_slice(&features).view([k as i64, feature_dim as i64]),
            Tensor::from_slice(&grids).view([k as i64, 16, 16]),
            Tensor::from_slice(&targets).view([k as i64, WORD_DIM as i64]),
        );
        debug_assert_eq!(GRID_CELLS, 256);
        let recurrent = recurrent_states(&state)?;
        let obs =
            Observations { features: &features, grids: &grids, targets: &targets, episode_start: &starts };
        let out = model.act(&mut state, &obs, ActOptions { dropout: true, attention: false })?;
        let (actions, logps) = sample(&out.logits)?;
        let chosen: Vec<Action> = actions
            .iter()
            .map(|&a| Action::from_index(a as usize).unwrap_or(Action::ALL[NUM_ACTIONS - 1]))
            .collect();
        // The room of each environment before the step: a truncated episode's successor is read there.
        let rooms_before: Vec<_> = (0..k).map(|i| envs.env(i).room().cloned()).collect();
        let results = envs.step(&chosen)?;
        let after = frames(&envs, feature_dim);
        steps += k as u64;
        for (i, r) in results.into_iter().enumerate() {
            let next = match (&r.ended, r.step.truncated, &rooms_before[i]) {
                // The environment is already reset: the successor's feature comes from the old room; its
                // grid needs the old target's similarities, which the environment no longer has, so the
                // last grid stands in (only the bootstrap value of a truncated step sees it).
                (Some(_), true, Some(room)) => {
                    let mut feature = vec![0f32; feature_dim];
                    room.feature_into(r.step.state, &mut feature);
                    Frame { feature, grid: current[i].grid.clone() }
                }
                _ => after[i].clone(),
            };
            let episode = r.ended.as_ref().map(|e| EpisodeSummary {
                scene: e.scene.clone(),
                target: e.target,
                episode_return: e.episode_return,
                length: e.length,
                success: e.success,
                spl: e.spl,
            });
            let record = StepRecord {
                action: actions[i],
                behaviour_logp: logps[i],
                reward: r.step.reward,
                terminated: r.step.terminated,
                truncated: r.step.truncated,
                policy_epoch: policy.0,
                policy_version: policy.1,
                recurrent_before: recurrent[i].clone(),
                episode,
                next,
            };
            for rollout in builders[i].step(record) {
                let since = Instant::now();
                match publish(&rt, &publisher, &rollout, &stop) {
                    Some(bytes) => {
                        published += 1;
                        bytes_out += bytes as u64;
                    }
                    None => lost += 1,
                }
                publish_time += since.elapsed();
            }
            starts[i] = r.ended.is_some();
            if r.ended.is_some() {
                episodes += 1;
                builders[i].begin_episode(target_of(&envs, i), after[i].clone());
            }
        }
        current = after;
        if last_stats.elapsed() >= stats_every {
            last_stats = Instant::now();
            let stats = Stats {
                sender: Sender::Actor(args.actor_id),
                policy_version: policy.1,
                frames: steps,
                episodes,
                rollouts: published,
                uptime_s: started.elapsed().as_secs_f64(),
                backlog: 0,
                pause: false,
            };
            if let Err(e) = rt.block_on(stats_pub.send_stats(&stats)) {
                tracing::warn!("publishing stats: {e}");
            }
            tracing::debug!(
                "actor {}: {steps} steps, {episodes} episodes, {published} rollouts, version {}",
                args.actor_id,
                policy.1
            );
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let share = |d: Duration| 100.0 * d.as_secs_f64() / secs.max(1e-9);
    tracing::info!(
        "actor {}: stopping after {steps} steps ({:.0} steps/s), {episodes} episodes, {published} rollouts published, {lost} lost, weights version {}, {} weight payloads rejected; {:.0} bytes/step published, time publishing {:.1} %, paused by the learner {:.1} %",
        args.actor_id,
        steps as f64 / secs.max(1e-9),
        policy.1,
        source.rejected(),
        bytes_out as f64 / steps.max(1) as f64,
        share(publish_time),
        share(paused_time),
    );
    drop(publisher);
    drop(stats_pub);
    drop(flow);
    drop(source);
    if let Err(e) = rt.block_on(session.close().into_future()) {
        tracing::debug!("closing the session: {e}");
    }
    Ok(())
}
