//! The actor's loop: K offline environments stepped together through the local model, every step fed to
//! a [`RolloutBuilder`] per environment, every closed rollout sent to the learner over a [`Link`].
//!
//! [`Actor`] is the loop (`start`, `step`, `report`); [`run`] is the `omt-actor` process around it: the
//! config, niceness and libtorch threads, and a [`ZenohLink`] on a small Tokio runtime (libtorch and the
//! table-lookup environments are CPU work on the calling thread; each Zenoh operation is one
//! `block_on`). Weights: the latest by query at start (a late joiner never waits for the next
//! broadcast), then every newer broadcast, polled between steps; the acting version advances only when
//! the weights loaded into the model (`net::WeightGate`). A learner restart is survived because the
//! session reconnects on its own and the weight gate takes any version of a higher learner epoch; a
//! failed publication is logged and retried, never fatal. SIGINT and SIGTERM end the loop after the
//! current step. The environments are seeded only once the first weights are in: their seed
//! ([`env_seed`]) takes the learner's epoch and the actor's incarnation, so that neither a resumed
//! learner's actors nor a restarted actor replay the episodes of the run's start. The learner's serial mode drives the same [`Actor`] over a
//! [`crate::link::SerialLink`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use omt_common::action::{Action, NUM_ACTIONS};
use omt_common::config::{Config, Role};
use omt_common::hash::splitmix64;
use omt_common::model::{
    dropout_key, ActOptions, ActorState, Model, ModelKind, ObservationBatch, Observations,
};
use omt_common::wire::{
    check_run_id, Codec, EpisodeSummary, Limits, RecurrentState, RunSizes, Sender, Stats, Target, Weights,
    WeightsError,
};
use omt_sim::dataset::{same_build, training_key, Dataset};
use omt_sim::offline::VecEnv;
use omt_sim::task::TaskConfig;
use tch::{Device, Kind, Tensor};

use crate::link::{Link, ZenohLink};
use crate::rollout::{Frame, RolloutBuilder, StepRecord};

/// What one actor process runs (`omt-actor`'s command line).
#[derive(Clone, Debug, clap::Args)]
pub struct ActorArgs {
    /// The run's config file (the same one the learner reads).
    #[arg(long)]
    pub config: PathBuf,
    /// This actor's id: its rollout key `omt/<run>/rollout/<id>` and part of its environment seed.
    #[arg(long, default_value_t = 0)]
    pub actor_id: u32,
    /// Run id (the learner logs it; by default its run folder's name); default: `run.id` of the config.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Zenoh endpoint of the learner, for example tcp/10.0.0.1:7447 (repeatable); default:
    /// `zenoh.actor.connect` of the config.
    #[arg(long)]
    pub connect: Vec<String>,
    /// Stop after this many environment steps (all environments together); default: run until SIGINT or
    /// SIGTERM.
    #[arg(long)]
    pub max_steps: Option<u64>,
    /// How many times this actor id was started before under the same learner (`omt-learner train
    /// --local-actors` passes its restarts); part of the environment seed (`env_seed`).
    #[arg(long, default_value_t = 0)]
    pub incarnation: u32,
    /// A Zenoh config file (JSON5: TLS certificates, tuning) under omt's settings; default:
    /// `zenoh.actor.config_file` (`zenoh.host_router.config_file` with --host-router).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Listen without TLS client certificates where others can reach the listener (a peer actor's
    /// non-loopback `zenoh.actor.listen`, any host router listener), with a warning; refused otherwise.
    #[arg(long)]
    pub insecure: bool,
    /// Simulate this actor without its model, at most this many rollouts per second: uniform random
    /// actions instead of the policy's, weights received and checked but not loaded, everything else
    /// (environments, rollouts, heartbeats, pauses) as a real actor does. One machine stands in for many
    /// actors this way (docs/cluster.md, "Scale").
    #[arg(long, value_name = "ROLLOUTS_PER_S", allow_negative_numbers = true)]
    pub simulate_rate: Option<f64>,
    /// With --simulate-rate: simulated actors in this process, ids --actor-id, --actor-id + 1, ..., each
    /// with its own Zenoh session (so the learner and the network see that many actors).
    #[arg(long, default_value_t = 1, requires = "simulate_rate")]
    pub simulate_actors: u32,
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

/// Copies `w` into `model` (nothing when they do not fit) and tells the model its weights changed; a
/// simulated actor (`simulated`) takes the weights the gate checked without loading them.
fn load(model: &mut Model, simulated: bool, w: &Weights) -> Result<(), WeightsError> {
    if simulated {
        return Ok(());
    }
    w.load_into(model.var_store_mut())?;
    model.weights_changed();
    Ok(())
}

/// Samples one action per row of `logits` `[K, 9]`; returns the actions and their log-probabilities.
///
/// A NaN or infinite logit is an error naming the environment, never a panic (libtorch's
/// `multinomial` aborts on such probabilities). It is not skipped: the weights an actor runs passed the
/// wire's checks, so a non-finite output means broken inputs (a dataset feature) or diverged weights,
/// which the actor cannot repair and which the learner, running the same model on the same rollout,
/// would only skip as a non-finite update. The actor stops with the error; a supervised local actor is
/// restarted and fetches the learner's current weights afresh.
fn sample(logits: &Tensor) -> Result<(Vec<u8>, Vec<f32>)> {
    let rows =
        Vec::<f32>::try_from(logits.to_kind(Kind::Float).flatten(0, -1)).context("reading the logits")?;
    let width = logits.size().last().copied().unwrap_or(1).max(1) as usize;
    if let Some(i) = rows.iter().position(|x| !x.is_finite()) {
        bail!(
            "the policy's logits of environment {} are not finite ({} at action {}): the acting weights \
             diverged or an observation is broken (fix: check the learner's skipped_nonfinite counter and \
             the dataset; a restarted actor fetches the learner's current weights)",
            i / width,
            rows[i],
            i % width
        );
    }
    let logp = logits.f_log_softmax(-1, Kind::Float).context("log-softmax of the logits")?;
    let picked = logp.f_exp()?.f_multinomial(1, true).context("sampling the actions")?;
    let taken = logp.f_gather(1, &picked, false)?.squeeze_dim(1);
    let actions = Vec::<i64>::try_from(picked.squeeze_dim(1)).context("reading sampled actions")?;
    let logps = Vec::<f32>::try_from(taken).context("reading log-probabilities")?;
    Ok((actions.into_iter().map(|a| a as u8).collect(), logps))
}

/// What an actor has done so far, for its heartbeat and its closing log line.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ActorCounts {
    /// Environment steps, all K environments together.
    pub steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Rollouts sent.
    pub published: u64,
    /// Rollouts lost (their publication failed).
    pub lost: u64,
    /// Bytes of the rollouts sent.
    pub bytes_out: u64,
    /// Time spent sending rollouts (encoding included).
    pub publish_time: Duration,
    /// Time spent waiting on the learner's flow control.
    pub paused_time: Duration,
}

/// What one [`Actor::step`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stepped {
    /// Rollouts this step closed and sent.
    pub sent: usize,
    /// Rollouts this step closed that were lost.
    pub lost: usize,
    /// Episodes this step ended.
    pub episodes: usize,
}

/// What a finished actor reports ([`Actor::report`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActorReport {
    /// The counts at the end.
    pub counts: ActorCounts,
    /// `(epoch, version)` of the weights it acted with last.
    pub policy: (u64, u64),
    /// Weight payloads rejected.
    pub weights_rejected: u64,
    /// Wall time since the start, seconds.
    pub elapsed_s: f64,
}

/// One actor: K offline environments, the local model and its acting state, one [`RolloutBuilder`] per
/// environment, and the [`Link`] its rollouts leave by and its weights arrive by.
///
/// One [`Actor::step`], in order: wait while the learner asks for a pause; load newer weights if any
/// arrived; one batched model call on the K current observations; sample the K actions; step the K
/// environments; hand each environment's step to its builder and send every rollout it closes; begin
/// the next episode where one ended; send a heartbeat when one is due.
pub struct Actor<L: Link> {
    id: u32,
    link: L,
    stop: Arc<AtomicBool>,
    envs: VecEnv,
    feature_dim: usize,
    model: Model,
    state: ActorState,
    builders: Vec<RolloutBuilder>,
    /// The observation each environment acts on next.
    current: Vec<Frame>,
    /// Environments whose episode begins with the next step.
    starts: Vec<bool>,
    /// `(epoch, version)` of the acting weights.
    policy: (u64, u64),
    counts: ActorCounts,
    started: Instant,
    last_stats: Instant,
    stats_every: Duration,
    /// This process's random id in its heartbeats ([`Stats::process`]).
    process: u64,
    /// Whether steps carry dropout keys (`actor.share_dropout_masks`, with dropout in the model).
    share_masks: bool,
    /// The seed of the dropout keys (from the environment seed).
    key_seed: u64,
    /// Acting without the model: uniform random actions, weights checked but not loaded
    /// (`--simulate-rate`).
    simulated: bool,
}

/// The training rooms of a run, opened and checked, with what the model needs from them.
#[derive(Clone)]
struct Rooms {
    dataset: Arc<Dataset>,
    feature_dim: usize,
    /// The rooms' generation seed (the scene-graph relations depend on it).
    scene_seed: u64,
}

/// Opens the training rooms of `config` after the check the learner applies before it builds its
/// model (every room of the first one's build key), and checks their visibility distance.
fn open_rooms(config: &Config) -> Result<Rooms> {
    let rooms = config.room_names();
    let opening = || {
        format!(
            "opening rooms {rooms:?} in {} (fix: build them with `omt-sim build --scenes ...`)",
            config.env.dataset_dir.display()
        )
    };
    let key = training_key(&config.env.dataset_dir, &rooms).with_context(opening)?;
    let dataset = Arc::new(Dataset::open(&config.env.dataset_dir, &rooms, None).with_context(opening)?);
    if let Some(room) = dataset.rooms.iter().find(|r| !same_build(&key, &r.meta.key)) {
        bail!(
            "{} changed while it was opened (fix: do not rebuild rooms under a running actor)",
            room.path.display()
        );
    }
    dataset.check_visibility(config.env.visibility_distance)?;
    Ok(Rooms { feature_dim: dataset.feature_dim(), scene_seed: key.scene_seed, dataset })
}

/// The actor's model of `config` for `rooms`, on the CPU in `actor.precision`.
fn build_model(config: &Config, rooms: &Rooms) -> Result<Model> {
    let fd = rooms.feature_dim as i64;
    let mut model = omt_sim::relations::build_model(&config.model, fd, Device::Cpu, rooms.scene_seed)?;
    model.set_precision(config.actor.precision);
    Ok(model)
}

/// What an actor opens and builds before its link: the training rooms and the model (on the CPU, in
/// `actor.precision`). Its [`Prepared::limits`] are the run's wire limits, derived as the learner derives
/// them.
pub struct Prepared {
    rooms: Rooms,
    model: Model,
    simulated: bool,
}

impl Prepared {
    /// Opens the training rooms of `config` and builds its model.
    pub fn new(config: &Config) -> Result<Prepared> {
        let rooms = open_rooms(config)?;
        // Actors act on the CPU by design (small batches, many processes): no GPU warning here.
        omt_common::device::log_device("actor", Device::Cpu, false);
        let model = build_model(config, &rooms)?;
        Ok(Prepared { rooms, model, simulated: false })
    }

    /// Another model on the same rooms (the next simulated actor of one process).
    pub fn again(&self, config: &Config) -> Result<Prepared> {
        let rooms = self.rooms.clone();
        let model = build_model(config, &rooms)?;
        Ok(Prepared { rooms, model, simulated: self.simulated })
    }

    /// The same, for an actor simulated without its model (`--simulate-rate`): it acts uniformly at
    /// random and never loads the weights it receives (the model only gives the wire's sizes).
    pub fn simulated(self) -> Prepared {
        Prepared { simulated: true, ..self }
    }

    /// The wire limits of `config`'s run for this model (`Limits::of_run`).
    pub fn limits(&self, config: &Config) -> Result<Limits> {
        Limits::of_run(&RunSizes::of_model(&self.model, config.a3c.max_t), config.zenoh.max_message_bytes)
            .map_err(|e| anyhow::anyhow!("the wire limits of run {}: {e}", config.run.id))
    }
}

/// The seed of the environments (and the sampling) of `incarnation` of actor `actor_id` in a run of
/// `run_seed`, under the learner of `epoch`: a resumed learner (a higher epoch) and a restarted actor (a
/// higher incarnation) begin new episodes instead of replaying those of the run's start.
pub fn env_seed(run_seed: u64, actor_id: u32, epoch: u64, incarnation: u32) -> u64 {
    splitmix64(
        splitmix64(splitmix64(splitmix64(run_seed) ^ u64::from(actor_id)) ^ epoch) ^ u64::from(incarnation),
    )
}

/// `actor.envs` environments over `rooms` with `seed`.
fn environments(config: &Config, rooms: &Rooms, seed: u64) -> Result<VecEnv> {
    // Rewards travel unclipped: the learner clips them when `env.clip_rewards` says so.
    let task = TaskConfig { clip_rewards: false, ..TaskConfig::of_env(&config.env) };
    let tasks = rooms.dataset.tasks();
    Ok(VecEnv::new(rooms.dataset.clone(), tasks, config.actor.envs, task, false, seed)?)
}

/// A random id of this actor start (std's per-process random hash keys, mixed with the clock so that
/// two starts in one process differ too).
fn process_id() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos()),
    );
    h.finish()
}

impl<L: Link> Actor<L> {
    /// Opens the environments and builds the model of actor `actor_id` of `config`'s run, waits on `link`
    /// for the first weights and begins every environment's first episode. `None` when `stop` was set
    /// before the first weights came. The first start of the id ([`Actor::start_incarnation`] 0).
    pub fn start(config: &Config, actor_id: u32, link: L, stop: Arc<AtomicBool>) -> Result<Option<Actor<L>>> {
        Actor::start_incarnation(config, actor_id, 0, link, stop)
    }

    /// [`Actor::start`] for the `incarnation`-th restart of actor `actor_id` under one learner (its
    /// supervisor counts them): the environments are seeded by [`env_seed`] of the run seed, the id, the
    /// epoch of the first weights and the incarnation, so no start replays an earlier one's episodes.
    pub fn start_incarnation(
        config: &Config,
        actor_id: u32,
        incarnation: u32,
        link: L,
        stop: Arc<AtomicBool>,
    ) -> Result<Option<Actor<L>>> {
        Actor::start_prepared(config, Prepared::new(config)?, actor_id, incarnation, link, stop)
    }

    /// [`Actor::start_incarnation`] on rooms and a model already opened and built (the process opens
    /// them before its link, whose wire limits follow the model).
    pub fn start_prepared(
        config: &Config,
        prepared: Prepared,
        actor_id: u32,
        incarnation: u32,
        mut link: L,
        stop: Arc<AtomicBool>,
    ) -> Result<Option<Actor<L>>> {
        let Prepared { rooms, mut model, simulated } = prepared;
        let k = config.actor.envs;
        let state = model.new_actor_state(k)?;
        tracing::info!(
            "actor {actor_id} of run {}: {k} envs over {} rooms, model {} in {}, waiting for weights",
            config.run.id,
            config.room_names().len(),
            config.model.kind,
            config.actor.precision.name()
        );
        let Some(weights) = link.first_weights(&stop, &mut |w| load(&mut model, simulated, w))? else {
            return Ok(None);
        };
        let policy = (weights.epoch, weights.version);
        tracing::info!("actor {actor_id}: weights epoch {} version {}", policy.0, policy.1);
        if config.model.kind == ModelKind::Random {
            tracing::info!(
                "model random: uniform actions, the weights only set the policy epoch and version"
            );
        }
        let seed = env_seed(config.run.seed, actor_id, weights.epoch, incarnation);
        tracing::info!("actor {actor_id}: incarnation {incarnation}, environment seed {seed:#018x}");
        tch::manual_seed(seed as i64);
        let envs = environments(config, &rooms, seed)?;
        let feature_dim = rooms.feature_dim;
        let precision = config.actor.observation_precision;
        let context = model.context_len();
        let builders = (0..k)
            .map(|i| RolloutBuilder::new(actor_id, i as u32, config.a3c.max_t, context, precision))
            .collect();
        let mut actor = Actor {
            id: actor_id,
            link,
            stop,
            current: frames(&envs, feature_dim),
            envs,
            feature_dim,
            model,
            state,
            builders,
            starts: vec![true; k],
            policy,
            counts: ActorCounts::default(),
            started: Instant::now(),
            last_stats: Instant::now(),
            stats_every: Duration::from_millis(config.actor.stats_interval_ms),
            process: process_id(),
            share_masks: config.actor.share_dropout_masks && config.model.dropout > 0.0,
            key_seed: splitmix64(seed ^ 0x6B65_7973),
            simulated,
        };
        for i in 0..k {
            let (target, first) = (target_of(&actor.envs, i), actor.current[i].clone());
            actor.builders[i].begin_episode(target, first);
        }
        Ok(Some(actor))
    }

    /// The model the actor acts with (its weights version and number format).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Whether a stop was asked for (SIGINT, SIGTERM, or the serial driver).
    pub fn stopped(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// What the actor has done so far.
    pub fn counts(&self) -> ActorCounts {
        self.counts
    }

    /// `(epoch, version)` of the weights the actor acts with.
    pub fn policy(&self) -> (u64, u64) {
        self.policy
    }

    /// One step of all K environments (see the type's docs).
    pub fn step(&mut self) -> Result<Stepped> {
        self.wait_while_paused();
        self.load_newer_weights();
        let k = self.envs.len();
        let recurrent = recurrent_states(&self.state)?;
        let keys = self.dropout_keys();
        let (actions, logps) = self.act(keys.as_deref())?;
        let chosen: Vec<Action> = actions
            .iter()
            .map(|&a| Action::from_index(a as usize).unwrap_or(Action::ALL[NUM_ACTIONS - 1]))
            .collect();
        // The room of each environment before the step: a truncated episode's successor is read there.
        let rooms_before: Vec<_> = (0..k).map(|i| self.envs.env(i).room().cloned()).collect();
        let results = self.envs.step(&chosen)?;
        let after = frames(&self.envs, self.feature_dim);
        self.counts.steps += k as u64;
        let mut stepped = Stepped::default();
        for (i, r) in results.into_iter().enumerate() {
            let next = match (&r.ended, r.step.truncated, &rooms_before[i]) {
                // The environment is already reset: the successor's feature comes from the old room; its
                // grid needs the old target's similarities, which the environment no longer has, so the
                // last grid stands in (only the bootstrap value of a truncated step sees it).
                (Some(_), true, Some(room)) => {
                    let mut feature = vec![0f32; self.feature_dim];
                    room.feature_into(r.step.state, &mut feature);
                    Frame { feature, grid: self.current[i].grid.clone() }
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
                policy_epoch: self.policy.0,
                policy_version: self.policy.1,
                recurrent_before: recurrent[i].clone(),
                dropout_key: keys.as_ref().map(|k| k[i]),
                episode,
                next,
            };
            self.send(i, record, &mut stepped);
            self.starts[i] = r.ended.is_some();
            if r.ended.is_some() {
                self.counts.episodes += 1;
                stepped.episodes += 1;
                self.builders[i].begin_episode(target_of(&self.envs, i), after[i].clone());
            }
        }
        self.current = after;
        self.heartbeat_if_due();
        Ok(stepped)
    }

    fn wait_while_paused(&mut self) {
        if self.link.paused() {
            let since = Instant::now();
            while self.link.paused() && !self.stopped() {
                std::thread::sleep(Duration::from_millis(2));
            }
            self.counts.paused_time += since.elapsed();
        }
    }

    fn load_newer_weights(&mut self) {
        let (model, simulated) = (&mut self.model, self.simulated);
        if let Some(w) = self.link.newer_weights(&mut |w| load(model, simulated, w)) {
            self.policy = (w.epoch, w.version);
        }
    }

    /// This step's dropout key of every environment (`actor.share_dropout_masks`): a hash of the
    /// environments' seed, the environment and the step, shipped with the step so that the learner
    /// draws the masks the actor acted with.
    fn dropout_keys(&self) -> Option<Vec<u32>> {
        let k = self.envs.len() as u64;
        let step = self.counts.steps / k.max(1);
        self.share_masks.then(|| {
            (0..k).map(|i| dropout_key(self.key_seed ^ i.wrapping_mul(0xD6E8_FEB8_6659_FD93), step)).collect()
        })
    }

    /// One batched model call on the current observations with dropout on (its masks from `keys` when
    /// given); the sampled actions and their log-probabilities.
    fn act(&mut self, keys: Option<&[u32]>) -> Result<(Vec<u8>, Vec<f32>)> {
        if self.simulated {
            return Ok(self.uniform_actions());
        }
        let mut batch = ObservationBatch::new(self.envs.len(), self.feature_dim);
        for (i, frame) in self.current.iter().enumerate() {
            let row = batch.row(i).context("one frame per environment")?;
            row.fill(&frame.feature, &frame.grid, self.envs.env(i).target_vector(), self.starts[i])?;
        }
        let obs = batch.tensors(Device::Cpu);
        let out = self.model.act(
            &mut self.state,
            &Observations { dropout_keys: keys, ..obs.observations() },
            ActOptions { dropout: true, attention: false },
        )?;
        sample(&out.logits)
    }

    /// One uniformly random action per environment and its log-probability, drawn from the seed and the
    /// step (a simulated actor's policy: no model call).
    fn uniform_actions(&self) -> (Vec<u8>, Vec<f32>) {
        let k = self.envs.len() as u64;
        let step = self.counts.steps / k.max(1);
        let actions = (0..k)
            .map(|i| (splitmix64(self.key_seed ^ splitmix64(step ^ (i << 48))) % NUM_ACTIONS as u64) as u8)
            .collect();
        (actions, vec![-(NUM_ACTIONS as f32).ln(); k as usize])
    }

    /// Hands environment `i`'s step to its builder and sends every rollout it closes.
    fn send(&mut self, i: usize, record: StepRecord, stepped: &mut Stepped) {
        for mut rollout in self.builders[i].step(record) {
            // This process's id and its count of rollouts so far: the learner rejects replays by them.
            (rollout.process, rollout.seq) = (self.process, self.counts.published + self.counts.lost);
            let since = Instant::now();
            match self.link.send_rollout(&rollout, &self.stop) {
                Some(bytes) => {
                    self.counts.published += 1;
                    self.counts.bytes_out += bytes as u64;
                    stepped.sent += 1;
                }
                None => {
                    self.counts.lost += 1;
                    stepped.lost += 1;
                }
            }
            self.counts.publish_time += since.elapsed();
        }
    }

    fn heartbeat_if_due(&mut self) {
        if self.last_stats.elapsed() < self.stats_every {
            return;
        }
        self.heartbeat();
    }

    /// Sends the heartbeat with the running totals now.
    fn heartbeat(&mut self) {
        self.last_stats = Instant::now();
        let c = self.counts;
        let stats = Stats {
            sender: Sender::Actor(self.id),
            epoch: self.policy.0,
            policy_version: self.policy.1,
            frames: c.steps,
            episodes: c.episodes,
            rollouts: c.published,
            lost: c.lost,
            process: self.process,
            uptime_s: self.started.elapsed().as_secs_f64(),
            backlog: 0,
            pause: false,
        };
        self.link.send_stats(&stats);
        tracing::debug!(
            "actor {}: {} steps, {} episodes, {} rollouts, {} lost, version {}",
            self.id,
            c.steps,
            c.episodes,
            c.published,
            c.lost,
            self.policy.1
        );
    }

    /// Logs the closing line (where the time went) and closes the link.
    pub fn report(mut self) -> ActorReport {
        // The last totals, so that a learner still listening counts every rollout of this process.
        self.heartbeat();
        let secs = self.started.elapsed().as_secs_f64();
        let c = self.counts;
        let share = |d: Duration| 100.0 * d.as_secs_f64() / secs.max(1e-9);
        let report = ActorReport {
            counts: c,
            policy: self.policy,
            weights_rejected: self.link.weights_rejected(),
            elapsed_s: secs,
        };
        tracing::info!(
            "actor {}: stopping after {} steps ({:.0} steps/s), {} episodes, {} rollouts published, {} lost, weights version {}, {} weight payloads rejected; {:.0} bytes/step published, time publishing {:.1} %, paused by the learner {:.1} %",
            self.id,
            c.steps,
            c.steps as f64 / secs.max(1e-9),
            c.episodes,
            c.published,
            c.lost,
            self.policy.1,
            report.weights_rejected,
            c.bytes_out as f64 / c.steps.max(1) as f64,
            share(c.publish_time),
            share(c.paused_time),
        );
        self.link.close();
        report
    }
}

/// The config of `args` with its connect endpoints and run id applied, the run id checked.
fn load_config(args: &ActorArgs) -> Result<Config> {
    let mut config = Config::load(&args.config)?;
    if !args.connect.is_empty() {
        config.zenoh.actor.connect = args.connect.clone();
    }
    if let Some(file) = &args.zenoh_config {
        config.zenoh.actor.config_file = file.clone();
    }
    let run_id = args.run_id.clone().unwrap_or_else(|| config.run.id.clone());
    if run_id.is_empty() {
        bail!(
            "no run id: pass --run-id (the learner logs it, it is its run folder's name) or set run.id in {}",
            args.config.display()
        );
    }
    check_run_id(&run_id)?;
    config.run.id = run_id;
    Ok(config)
}

/// The rollout rate of a simulated actor (`--simulate-rate`): after `n` rollouts it waits until `n / rate`
/// seconds have passed since its first weights.
#[derive(Clone, Copy, Debug)]
struct Pace {
    rate: f64,
    since: Instant,
}

/// The highest `--simulate-rate`: far above what one machine publishes, low enough that `n / rate` stays
/// exact.
const MAX_SIMULATED_RATE: f64 = 1e6;

impl Pace {
    /// A pace of `rate` rollouts per second; an error naming `--simulate-rate` and the fix when it is not
    /// a positive finite number up to [`MAX_SIMULATED_RATE`].
    fn new(rate: f64) -> Result<Pace> {
        if !(rate.is_finite() && rate > 0.0 && rate <= MAX_SIMULATED_RATE) {
            bail!(
                "--simulate-rate {rate}: not a rate (fix: pass the rollouts per second each simulated actor \
                 publishes at most, a number above 0 and at most {MAX_SIMULATED_RATE}, for example 20)"
            );
        }
        Ok(Pace { rate, since: Instant::now() })
    }

    /// The same pace, counted from now.
    fn start(self) -> Pace {
        Pace { since: Instant::now(), ..self }
    }

    /// Waits until `sent` rollouts are due, or `stop` is set.
    fn wait(&self, sent: u64, stop: &AtomicBool) {
        let due = self.since + Duration::from_secs_f64(sent as f64 / self.rate);
        while !stop.load(Ordering::SeqCst) {
            let left = due.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return;
            }
            // Short naps, so that SIGTERM ends a slow simulated actor promptly.
            std::thread::sleep(left.min(Duration::from_millis(100)));
        }
    }
}

/// Runs one actor process until SIGINT/SIGTERM (or `max_steps`).
pub fn run(args: &ActorArgs) -> Result<()> {
    let config = load_config(args)?;
    crate::exposure::check_listen_security(&config.zenoh, Role::Actor, args.insecure)?;
    tch::set_num_threads(config.actor.threads as i32);
    omt_common::cli::set_niceness(config.actor.nice, "actor.nice");
    let rt = omt_common::cli::small_runtime()?;
    let stop = omt_common::cli::stop_flag(&rt)?;
    let pace = args.simulate_rate.map(Pace::new).transpose()?;
    let n = args.simulate_actors;
    if n == 0 || args.actor_id.checked_add(n - 1).is_none() {
        bail!(
            "--simulate-actors {n} from --actor-id {}: not a range of actor ids (fix: at least 1, and ids up \
             to {})",
            args.actor_id,
            u32::MAX
        );
    }
    let prepared = Prepared::new(&config)?;
    let Some(pace) = pace else {
        return run_actor(&config, args, prepared, args.actor_id, rt, stop, None);
    };
    tracing::info!(
        "simulated (no model): actors {}..={}, at most {} rollouts/s each",
        args.actor_id,
        args.actor_id + (n - 1),
        pace.rate
    );
    if n == 1 {
        return run_actor(&config, args, prepared.simulated(), args.actor_id, rt, stop, Some(pace));
    }
    run_simulated(&config, args, prepared, &stop, pace)
}

/// Runs `args.simulate_actors` simulated actors (ids from `args.actor_id`) in this process, one thread,
/// Zenoh session and runtime each, the first on `prepared`, the others on its rooms; a failure of one
/// stops them all and is the process's error.
fn run_simulated(
    config: &Config,
    args: &ActorArgs,
    prepared: Prepared,
    stop: &Arc<AtomicBool>,
    pace: Pace,
) -> Result<()> {
    let n = args.simulate_actors;
    let mut models = Vec::with_capacity(n as usize);
    for _ in 1..n {
        models.push(prepared.again(config)?.simulated());
    }
    models.push(prepared.simulated());
    // The caller's runtime keeps serving the signals.
    let outcomes: Vec<Result<()>> = std::thread::scope(|scope| {
        let threads: Vec<_> = (0..n)
            .map(|k| args.actor_id + k)
            .zip(models)
            .map(|(id, prepared)| {
                let stop = stop.clone();
                scope.spawn(move || {
                    let done = omt_common::cli::small_runtime().and_then(|link_rt| {
                        run_actor(config, args, prepared, id, link_rt, stop.clone(), Some(pace))
                    });
                    if done.is_err() {
                        // One failed simulated actor ends the process (non-zero), as a failed actor does.
                        stop.store(true, Ordering::SeqCst);
                    }
                    done.with_context(|| format!("simulated actor {id}"))
                })
            })
            .collect();
        let joined = |t: std::thread::ScopedJoinHandle<'_, Result<()>>| {
            t.join().unwrap_or_else(|_| Err(anyhow::anyhow!("a simulated actor panicked")))
        };
        threads.into_iter().map(joined).collect()
    });
    outcomes.into_iter().collect()
}

/// Runs actor `id` on `prepared` over a Zenoh link on `rt` until `stop` (or `args.max_steps`), paced by
/// `pace` when simulated.
fn run_actor(
    config: &Config,
    args: &ActorArgs,
    prepared: Prepared,
    id: u32,
    rt: tokio::runtime::Runtime,
    stop: Arc<AtomicBool>,
    pace: Option<Pace>,
) -> Result<()> {
    let codec = Codec::new(&config.run.id, prepared.limits(config)?)?;
    let link = ZenohLink::open(rt, config, codec, id)?;
    let Some(mut actor) = Actor::start_prepared(config, prepared, id, args.incarnation, link, stop)? else {
        return Ok(());
    };
    let pace = pace.map(Pace::start);
    while !actor.stopped() && args.max_steps.is_none_or(|m| actor.counts().steps < m) {
        actor.step()?;
        if let Some(pace) = &pace {
            let c = actor.counts();
            pace.wait(c.published + c.lost, &actor.stop);
        }
    }
    actor.report();
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::{serial_pair, SerialLink, SerialPeer};
    use crate::testing::{tiny_rooms, TINY_ROOM};
    use omt_common::config::Preset;
    use omt_common::dims::{GRID_CELLS, WORD_DIM};
    use omt_common::wire::{Rollout, Weights};

    const EPOCH: u64 = 7;

    fn config() -> Config {
        let mut config = Config::preset(Preset::Quick);
        config.env.dataset_dir = tiny_rooms();
        config.env.rooms = vec![TINY_ROOM.into()];
        config.model.memory = 4;
        config.actor.envs = 2;
        config.run.id = "unit-actor".into();
        config
    }

    /// Weights `version` of a model as the learner builds it for `config`.
    fn weights(config: &Config, version: u64) -> Weights {
        let rooms = config.room_names();
        let dataset = Dataset::open(&config.env.dataset_dir, &rooms, None).unwrap();
        let scene_seed = dataset.rooms[0].meta.key.scene_seed;
        let model = omt_sim::relations::build_model(
            &config.model,
            dataset.feature_dim() as i64,
            Device::Cpu,
            scene_seed,
        )
        .unwrap();
        Weights::from_var_store(EPOCH, version, model.var_store()).unwrap()
    }

    fn received(codec: &Codec, peer: &SerialPeer) -> Vec<Rollout> {
        std::iter::from_fn(|| peer.try_recv()).map(|p| codec.decode::<Rollout>(&p).unwrap()).collect()
    }

    /// Sampling used a panicking `multinomial`, so a NaN or infinite logit (a model
    /// that overflowed) brought the actor down with a libtorch panic instead of an error naming it.
    #[test]
    fn non_finite_logits_are_an_error_not_a_panic() {
        let fine = Tensor::from_slice(&[0.0f32; 18]).view([2, 9]);
        let (actions, logps) = sample(&fine).unwrap();
        assert_eq!(actions.len(), 2);
        assert!(logps.iter().all(|l| (l - (1.0f32 / 9.0).ln()).abs() < 1e-5), "{logps:?}");
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let mut values = [0.0f32; 18];
            values[12] = bad;
            let logits = Tensor::from_slice(&values).view([2, 9]);
            let e = std::panic::catch_unwind(|| sample(&logits))
                .unwrap_or_else(|_| panic!("sampling logits with {bad} panicked"));
            let e = format!("{:#}", e.err().unwrap_or_else(|| panic!("logits with {bad} were sampled")));
            assert!(e.contains("environment 1") && e.contains("not finite"), "{e}");
        }
    }

    /// The learner builds its model from the build key of the first training room;
    /// the actor opened the rooms without comparing their keys, so a room built with another scene
    /// seed (or camera, or encoder of the same width) was acted on by a model made for other data.
    #[test]
    fn rooms_of_another_build_key_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let file = |scene: &str| omt_sim::dataset::room_path(dir.path(), scene);
        std::fs::copy(omt_sim::dataset::room_path(&tiny_rooms(), TINY_ROOM), file(TINY_ROOM)).unwrap();
        let other = "FloorPlan402";
        let opts = omt_sim::builder::BuildOptions {
            out: dir.path().to_owned(),
            scene_seed: 7,
            render: omt_sim::render::RenderConfig { width: 96, height: 72, ..Default::default() },
            encoder: omt_sim::encoder::EncoderConfig { input_size: Some([64, 48]), ..Default::default() },
            workers: 1,
            progress: false,
            ..omt_sim::builder::BuildOptions::default()
        };
        omt_sim::builder::build(&opts, &[other.to_owned()]).unwrap();
        let mut config = config();
        config.env.dataset_dir = dir.path().to_owned();
        config.env.rooms = vec![TINY_ROOM.into(), other.into()];
        let e = format!("{:#}", open_rooms(&config).err().expect("rooms of two build keys were opened"));
        assert!(e.contains(other) && e.contains("seed 7 vs 0") && e.contains(TINY_ROOM), "{e}");
        // One room alone is its own key.
        config.env.rooms = vec![other.into()];
        open_rooms(&config).unwrap();
    }

    /// The task's numbers come from `[env]`, and rooms of another visibility distance
    /// are refused with the fix.
    #[test]
    fn environments_take_the_task_numbers_of_the_config() {
        let mut config = config();
        config.env.success_reward = 7.0;
        config.env.step_reward = -0.02;
        let envs = environments(&config, &open_rooms(&config).unwrap(), 0).unwrap();
        let task = envs.env(0).task();
        assert_eq!((task.success_reward, task.step_reward, task.visibility_distance), (7.0, -0.02, 1.5));
        assert!(!task.clip_rewards, "rewards travel unclipped");
        config.env.visibility_distance = 1.0;
        let e = format!("{:#}", open_rooms(&config).err().expect("a visibility mismatch is refused"));
        assert!(e.contains("visibility distance 1.5 m") && e.contains("--visibility-distance 1"), "{e}");
    }

    #[test]
    fn the_actor_loop_sends_valid_rollouts_and_follows_new_weights() {
        tch::set_num_threads(1);
        let config = config();
        let codec = Codec::new(&config.run.id, config.zenoh.limits()).unwrap();
        let (link, peer) = serial_pair(codec.clone());
        peer.put_weights(codec.encode(&weights(&config, 0)).unwrap());
        let stop = Arc::new(AtomicBool::new(false));
        let mut actor = Actor::start(&config, 3, link, stop).unwrap().expect("weights were there");
        assert_eq!(actor.policy(), (EPOCH, 0));

        let mut sent = 0;
        for _ in 0..12 {
            sent += actor.step().unwrap().sent;
        }
        let first = received(&codec, &peer);
        assert_eq!(first.len(), sent);
        // Two environments, five steps per rollout at most: twelve steps close at least two each.
        assert!(first.len() >= 4, "{} rollouts", first.len());
        let f = first[0].feature_dim as usize;
        let context_len = config.model.memory - 1;
        for r in &first {
            assert_eq!((r.actor, r.policy_epoch, r.policy_version), (3, EPOCH, 0));
            assert!(r.env < 2);
            let n = r.steps.len();
            assert!((1..=config.a3c.max_t).contains(&n), "{n} steps");
            assert!(r.context as usize <= context_len);
            // The memory prefix, the acted frames and the successor.
            let frames = r.context as usize + n + 1;
            assert_eq!(r.features.to_f32().len(), frames * f);
            assert_eq!(r.grids.to_f32().len(), frames * GRID_CELLS);
            assert_eq!(r.target.word.len(), WORD_DIM);
            assert!(r.steps.actions.iter().all(|&a| (a as usize) < NUM_ACTIONS));
            assert!(r.steps.behaviour_logp.iter().all(|&l| l.is_finite() && l <= 0.0));
            // A rollout shorter than max_t ended its episode (no weight change has cut one yet).
            assert!(n == config.a3c.max_t || r.ends_episode(), "{r:?}");
            assert_eq!(r.episode.is_some(), r.ends_episode());
        }
        let episodes = first.iter().filter(|r| r.episode.is_some()).count() as u64;
        assert_eq!(actor.counts().episodes, episodes);
        assert_eq!(actor.counts().steps, 24);

        // A payload that fails validation is counted and changes nothing; version 1 is picked up at the
        // next step and cuts the open rollouts.
        peer.put_weights(b"not weights".to_vec());
        actor.step().unwrap();
        assert_eq!(actor.policy(), (EPOCH, 0));
        peer.put_weights(codec.encode(&weights(&config, 1)).unwrap());
        for _ in 0..6 {
            actor.step().unwrap();
        }
        assert_eq!(actor.policy(), (EPOCH, 1));
        let later = received(&codec, &peer);
        assert!(later.iter().any(|r| r.policy_version == 1), "no rollout of version 1");
        for env in 0..2 {
            let versions: Vec<u64> =
                later.iter().filter(|r| r.env == env).map(|r| r.policy_version).collect();
            assert!(versions.windows(2).all(|w| w[0] <= w[1]), "env {env}: {versions:?}");
        }
        let report = actor.report();
        assert_eq!(report.weights_rejected, 1);
        assert_eq!(report.counts.published as usize, first.len() + later.len());
        assert_eq!(report.counts.steps, 2 * (12 + 1 + 6));
        assert_eq!(report.policy, (EPOCH, 1));
    }

    /// The codec of `config`'s run and a serial link whose learner end has handed over weights version 0.
    fn serial_with_first_weights(config: &Config) -> (Codec, SerialLink, SerialPeer) {
        tch::set_num_threads(1);
        let codec = Codec::new(&config.run.id, config.zenoh.limits()).unwrap();
        let (link, peer) = serial_pair(codec.clone());
        peer.put_weights(codec.encode(&weights(config, 0)).unwrap());
        (codec, link, peer)
    }

    #[test]
    fn a_simulated_actor_sends_valid_rollouts_of_uniform_actions() {
        let config = config();
        let (codec, link, peer) = serial_with_first_weights(&config);
        let prepared = Prepared::new(&config).unwrap().simulated();
        let stop = Arc::new(AtomicBool::new(false));
        let mut actor = Actor::start_prepared(&config, prepared, 5, 0, link, stop).unwrap().unwrap();
        for _ in 0..12 {
            actor.step().unwrap();
        }
        peer.put_weights(codec.encode(&weights(&config, 1)).unwrap());
        actor.step().unwrap();
        assert_eq!(actor.policy(), (EPOCH, 1), "a simulated actor follows the weights it receives");
        let sent = received(&codec, &peer);
        assert!(sent.len() >= 4, "{} rollouts", sent.len());
        let uniform = -(NUM_ACTIONS as f32).ln();
        let mut actions = std::collections::BTreeSet::new();
        for r in &sent {
            assert_eq!(r.actor, 5);
            assert!(r.steps.behaviour_logp.iter().all(|&l| l == uniform), "{:?}", r.steps.behaviour_logp);
            actions.extend(r.steps.actions.iter().copied());
        }
        assert!(actions.len() >= 3, "uniform actions vary: {actions:?}");
        let seqs: Vec<u64> = sent.iter().map(|r| r.seq).collect();
        assert_eq!(seqs, (0..sent.len() as u64).collect::<Vec<_>>(), "fresh sequence numbers");
    }

    #[test]
    fn a_simulated_rate_must_be_a_rate() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 2e6] {
            let e = format!("{:#}", Pace::new(bad).err().unwrap_or_else(|| panic!("{bad} accepted")));
            assert!(e.contains("--simulate-rate") && e.contains("fix:"), "{e}");
        }
        let pace = Pace::new(1000.0).unwrap().start();
        let stop = AtomicBool::new(false);
        pace.wait(0, &stop);
        // A stop ends the wait for a rollout due far ahead.
        stop.store(true, Ordering::SeqCst);
        pace.wait(1_000_000, &stop);
    }

    /// The (room, start state, target) each environment of `incarnation` of actor `id` begins with when
    /// its first weights are of learner `epoch`.
    fn first_episodes(config: &Config, id: u32, epoch: u64, incarnation: u32) -> Vec<(String, usize, u16)> {
        let codec = Codec::new(&config.run.id, config.zenoh.limits()).unwrap();
        let (link, peer) = serial_pair(codec.clone());
        peer.put_weights(codec.encode(&weights_of(config, epoch, 0)).unwrap());
        let stop = Arc::new(AtomicBool::new(false));
        let actor = Actor::start_incarnation(config, id, incarnation, link, stop)
            .unwrap()
            .expect("weights were there");
        (0..actor.envs.len())
            .map(|i| {
                let env = actor.envs.env(i);
                (env.room().map(|r| r.meta.scene.clone()).unwrap_or_default(), env.state(), env.target())
            })
            .collect()
    }

    /// The environments were seeded by the run seed and the actor id only, so a
    /// resumed learner's actors (and a restarted actor) replayed the episodes of the run's start. The
    /// learner's epoch (a resumed learner raises it) now enters the seed.
    #[test]
    fn a_new_learner_epoch_gives_new_episodes() {
        tch::set_num_threads(1);
        let mut config = config();
        config.actor.envs = 4;
        let first = first_episodes(&config, 3, EPOCH, 0);
        assert_eq!(first_episodes(&config, 3, EPOCH, 0), first, "one epoch, one seed: the same episodes");
        assert_ne!(first_episodes(&config, 3, EPOCH + 1, 0), first, "a resumed learner replays the episodes");
        assert_ne!(first_episodes(&config, 3, EPOCH, 1), first, "a restarted actor replays the episodes");
        assert_ne!(first_episodes(&config, 4, EPOCH, 0), first, "two actors share their episodes");
    }

    /// Weights `version` of `epoch` with the tensors of `config`'s model.
    fn weights_of(config: &Config, epoch: u64, version: u64) -> Weights {
        Weights { epoch, version, ..weights(config, 0) }
    }

    #[test]
    fn forged_or_fenced_weights_never_freeze_the_actor() {
        // One forged message (version u64::MAX, a wrong shape) used to lock every actor on its
        // old weights for the rest of the run, and weights of an older learner epoch were taken too.
        tch::set_num_threads(1);
        let config = config();
        let codec = Codec::new(&config.run.id, config.zenoh.limits()).unwrap();
        let (link, peer) = serial_pair(codec.clone());
        peer.put_weights(codec.encode(&weights(&config, 0)).unwrap());
        let stop = Arc::new(AtomicBool::new(false));
        let mut actor = Actor::start(&config, 3, link, stop).unwrap().expect("weights were there");
        assert_eq!(actor.policy(), (EPOCH, 0));
        let offer = |actor: &mut Actor<SerialLink>, w: &Weights| {
            peer.put_weights(codec.encode(w).unwrap());
            actor.step().unwrap();
            actor.policy()
        };

        let mut forged = weights_of(&config, EPOCH, u64::MAX);
        forged.tensors[0].shape.push(1);
        assert_eq!(offer(&mut actor, &forged), (EPOCH, 0), "a wrong shape must not load");
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH, 1)), (EPOCH, 1), "frozen by a forgery");
        // A loadable forgery far ahead (a replayed broadcast with a new version) is refused too.
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH, u64::MAX)), (EPOCH, 1));
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH, 2)), (EPOCH, 2));
        // Epochs only move up: an older learner (a zombie after a partition) is fenced off.
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH - 1, 50)), (EPOCH, 2));
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH + 1, 0)), (EPOCH + 1, 0));
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH, 3)), (EPOCH + 1, 0));
        assert_eq!(offer(&mut actor, &weights_of(&config, EPOCH + 1, 1)), (EPOCH + 1, 1));
        let report = actor.report();
        assert_eq!(report.policy, (EPOCH + 1, 1));
        assert_eq!(report.weights_rejected, 4, "every refused payload is counted");
    }
}
