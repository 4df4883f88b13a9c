//! The one typed configuration of a training run, shared by the learner and its actors.
//!
//! Every field has a `///` doc and a default; the defaults are the paper's numbers or, where the paper
//! is silent, the reference code's (`docs/paper.md` lists them with their sources). A TOML file names a [`Preset`] to start
//! from (`paper` when absent) and overrides any field; unknown fields are errors, so a typo never passes
//! silently. `config/default.toml` is this module's defaults written out with comments (a test keeps
//! them equal). The resolved config is saved beside the run's outputs (`to_toml`).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::device::DeviceChoice;
use crate::dims::GRID_CELLS;
use crate::model::{self, ModelConfig};
use crate::objects::{split_of, Split};
use crate::wire::{
    bounds, check_run_id, rollout_bytes, Limits, StoredPrecision, FOREIGN_CONTEXT, FOREIGN_RECURRENT,
};

/// A named set of defaults that a config file starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// The paper's run: 80 training rooms, 25M frames.
    #[default]
    Paper,
    /// One room per type and a small frame budget, to see learning within minutes on a small machine.
    Quick,
    /// The quick preset's learning settings on all 80 training rooms, with a budget of about 90
    /// minutes per method on 2 cores (resumable): the budget of the small-machine Table I.
    Medium,
}

impl Preset {
    /// The preset's name as written in files and run folders.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Quick => "quick",
            Preset::Medium => "medium",
        }
    }
}

/// The whole configuration of a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Which preset the other values start from: "paper", "quick" or "medium".
    pub preset: Preset,
    /// The network and its sizes (`[model]`, see `omt_common::model::ModelConfig`).
    pub model: ModelConfig,
    /// Run naming and output folder.
    pub run: RunConfig,
    /// Environments: rooms, episode caps, rewards.
    pub env: EnvConfig,
    /// The A3C / V-trace loss.
    pub a3c: A3cConfig,
    /// RMSprop and its learning-rate schedule.
    pub optim: OptimConfig,
    /// The learner process.
    pub learner: LearnerConfig,
    /// The actor processes.
    pub actor: ActorConfig,
    /// Zenoh sessions and wire limits.
    pub zenoh: ZenohConfig,
    /// Evaluation during training on the val rooms (`[eval]`; off unless `every_frames` > 0).
    pub eval: ValConfig,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            preset: Preset::Paper,
            model: ModelConfig::default(),
            run: RunConfig::default(),
            env: EnvConfig::default(),
            a3c: A3cConfig::default(),
            optim: OptimConfig::default(),
            learner: LearnerConfig::default(),
            actor: ActorConfig::default(),
            zenoh: ZenohConfig::default(),
            eval: ValConfig::default(),
        }
    }
}

/// Run naming and output folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Folder under which each run gets its own `{preset}__{model}__{seed}__{time}` folder.
    pub dir: PathBuf,
    /// Random seed of the learner's model initialisation and of the actors' environments.
    pub seed: u64,
    /// Run id used in the Zenoh keys (`omt/<id>/...`); empty means the run folder's name. Every process
    /// of one run must use the same id.
    pub id: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { dir: "runs".into(), seed: 0, id: String::new() }
    }
}

/// Environments: rooms, episode caps, rewards.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Folder of the per-room dataset files that `omt-sim` builds.
    pub dataset_dir: PathBuf,
    /// Training rooms, for example `["FloorPlan1", "FloorPlan201"]`; empty means all 80 training rooms
    /// (1-20 of each type, the OMT code's split).
    pub rooms: Vec<String>,
    /// Step cap of a training episode (reference code: 200).
    pub train_episode_cap: u32,
    /// Step cap of an evaluation episode (paper and code: 300).
    pub eval_episode_cap: u32,
    /// Reward of a Done while the target is visible (paper eq. 6: +5). It also ends evaluation
    /// episodes' returns.
    pub success_reward: f32,
    /// Reward of a step that is neither a success nor a new largest target box (paper eq. 6: -0.01).
    pub step_reward: f32,
    /// An object counts as visible when it has a box and is at most this many metres away (AI2-THOR's
    /// `visibilityDistance`, the paper's 1.5 m). Part of every room's dataset key: the goal states and
    /// d* of a room are computed with it at build time, so it must equal the rooms' value (`omt-sim
    /// build --visibility-distance` makes rooms with another; a mismatch is an error at start).
    pub visibility_distance: f32,
    /// Clip each reward to [-1, 1] before the loss, as the reference code does (so success counts +1,
    /// not the paper's +5, and a scaled S_bbox above 1 counts 1). The paper's results were trained this
    /// way.
    pub clip_rewards: bool,
    /// Factor on the S_bbox reward of training episodes (1 = the paper's eq. 6, the target box's share of
    /// the image).
    pub bbox_reward_scale: f32,
    /// Reward of a Done that is not a success (it ends the episode). The paper's eq. 6 gives it the step
    /// reward, -0.01, so a wrong Done costs a poor policy almost nothing against walking on; a larger
    /// penalty makes giving up early cost what it should (docs/experiments/what-makes-it-learn.md).
    pub failed_done_reward: f32,
    /// Reward per action of progress towards the target in training episodes: each move adds
    /// `progress_reward x (d(s) - d(s'))`, d = the fewest actions to a state where the target is
    /// visible (Habitat's ObjectNav distance reward, in actions). 0 = the paper's eq. 6.
    pub progress_reward: f32,
    /// How the object context grid marks each box: `"centre"` (the paper, Druon et al. 2020: its
    /// similarity at the cell of the box centre) or `"extent"` (over every cell the box covers, so the
    /// grid also shows how large, and so how near, each object is). Computed from the rooms' boxes at
    /// every step, so any dataset serves both.
    pub object_grid: ObjectGrid,
}

/// How the object context grid marks a box (`env.object_grid`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectGrid {
    /// The box's similarity at the cell of its centre only (the paper).
    #[default]
    Centre,
    /// The box's similarity over every cell it covers.
    Extent,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            dataset_dir: "data/rooms".into(),
            rooms: Vec::new(),
            train_episode_cap: 200,
            eval_episode_cap: 300,
            success_reward: 5.0,
            step_reward: -0.01,
            visibility_distance: 1.5,
            clip_rewards: true,
            bbox_reward_scale: 1.0,
            failed_done_reward: -0.01,
            progress_reward: 0.0,
            object_grid: ObjectGrid::Centre,
        }
    }
}

/// The A3C / V-trace loss.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct A3cConfig {
    /// Steps per rollout (reference: 5).
    pub max_t: usize,
    /// Discount (reference: 0.7).
    pub gamma: f64,
    /// Value loss coefficient: loss += value_coef * sum (V - R)^2 (reference: 0.25).
    pub value_coef: f64,
    /// Entropy bonus coefficient (reference: 0.01).
    pub entropy_coef: f64,
    /// Clip of the global gradient norm (reference: 40).
    pub grad_clip: f64,
    /// Total real environment steps of the run; the learning rate reaches 0 here (paper: 25M; omt counts
    /// real steps, the reference code counted updates x max_t).
    pub total_frames: u64,
    /// Rollouts produced by weights more than this many versions old are dropped (and counted).
    pub max_policy_lag: u64,
    /// Correct for policy lag with V-trace (IMPALA); off means the reference's plain n-step A3C.
    pub vtrace: bool,
    /// V-trace clip of the importance weight rho (IMPALA: 1).
    pub vtrace_rho_clip: f64,
    /// V-trace clip of the trace coefficient c (IMPALA: 1).
    pub vtrace_c_clip: f64,
    /// How an update combines the summed losses of its rollouts: `sum` (IMPALA and TorchBeast sum over
    /// batch and time; a batch of B rollouts then steps like B of the reference's one-rollout A3C
    /// updates) or `mean` (B times smaller steps).
    pub batch_loss: BatchLoss,
    /// Normalise the policy-gradient advantages of each update to mean 0 and standard deviation 1 over
    /// its real steps (PPO implementations, Sample Factory). Off = the reference.
    pub advantage_norm: bool,
    /// PPO-style clipped surrogate (Sample Factory's APPO): each batch is trained on this many epochs,
    /// the ratio to the behaviour policy clipped to 1 +- `ppo_clip`, advantages fixed from the first
    /// pass. 0 = the reference's plain A3C policy gradient, one step per batch.
    pub ppo_epochs: usize,
    /// PPO's ratio clip epsilon (Schulman 2017: 0.2).
    pub ppo_clip: f64,
}

/// How an update combines its rollouts' losses ([`A3cConfig::batch_loss`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BatchLoss {
    /// Sum over rollouts (IMPALA, TorchBeast; B reference updates at once).
    #[default]
    Sum,
    /// Mean over rollouts.
    Mean,
}

impl Default for A3cConfig {
    fn default() -> Self {
        A3cConfig {
            max_t: 5,
            gamma: 0.7,
            value_coef: 0.25,
            entropy_coef: 0.01,
            grad_clip: 40.0,
            total_frames: 25_000_000,
            max_policy_lag: 20,
            vtrace: false,
            vtrace_rho_clip: 1.0,
            vtrace_c_clip: 1.0,
            batch_loss: BatchLoss::Sum,
            advantage_norm: false,
            ppo_epochs: 0,
            ppo_clip: 0.2,
        }
    }
}

/// RMSprop and its learning-rate schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    /// Initial learning rate (reference: 7e-4).
    pub lr: f64,
    /// Decay the learning rate linearly to 0 at `a3c.total_frames`: lr * (1 - frames / total_frames).
    pub lr_decay: bool,
    /// RMSprop smoothing constant (reference: 0.99).
    pub alpha: f64,
    /// RMSprop epsilon, added to the root of the square average (reference: 0.1).
    pub eps: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig { lr: 7e-4, lr_decay: true, alpha: 0.99, eps: 0.1 }
    }
}

/// The learner process.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Most rollouts in one update; the learner takes what has arrived, from 1 up to this. The rollouts'
    /// summed losses are combined as `a3c.batch_loss` says; one rollout alone is the reference's update.
    pub batch_max_rollouts: usize,
    /// Least time between two weight publications, in milliseconds (each is one Block publication of the
    /// whole model).
    pub publish_interval_ms: u64,
    /// Budget of weight traffic, MB per second over all actors: with N actors active (sending rollouts in
    /// the last 5 s) the publications are at least N x (weights size) / budget apart, so many actors on
    /// one host do not spend their CPU receiving weights (`docs/training.md`). 0: no budget.
    pub weights_mb_per_s: f64,
    /// Write a checkpoint every this many updates (and on SIGINT/SIGTERM).
    pub checkpoint_every_updates: u64,
    /// Checkpoints kept in the run folder (older ones are deleted).
    pub keep_checkpoints: usize,
    /// "auto" (CUDA when present, else CPU), "cpu" or "cuda".
    pub device: DeviceChoice,
    /// Flow control: when this many accepted rollouts wait in the learner's queue, its heartbeat asks the
    /// actors to pause until half of them are trained on (`docs/protocol.md`); 0 turns it off.
    pub max_backlog_rollouts: usize,
    /// Hard cap on the learner's queue of accepted rollouts: past it the oldest is dropped (counted as
    /// `dropped_overflow`), so that memory stays bounded even when actors ignore the pause (old builds,
    /// hostile senders). At least `max_backlog_rollouts`.
    pub max_queue_rollouts: usize,
    /// Number format of the update's forward and backward: "f32" or "bf16" (bf16 matrix products on
    /// f32 master weights, whose gradients and RMSprop state stay f32; 1.8x faster for OMT-32's
    /// 16-rollout update on an AMX CPU, `docs/experiments/speed.md`). f32 by default: bf16 learns as
    /// well but is no faster end to end on short episodes, and f32 keeps the reference's numbers.
    pub precision: model::Precision,
    /// Interval of the learner's heartbeat (`omt/<run>/heartbeat`, which carries the flow-control flag), in
    /// milliseconds.
    pub heartbeat_interval_ms: u64,
    /// Updates skipped in a row because their loss or gradient norm was not finite after which the run
    /// stops (through its normal exit: final checkpoint of the last finite weights, `summary.json`): the
    /// run has diverged, or its input is poisoned. A skipped update changes nothing and is counted
    /// (`skipped_nonfinite`).
    pub max_nonfinite_updates: u64,
    /// Seconds without a live actor (no rollout and no actor heartbeat received) after which the learner
    /// warns in its log, once per silence (`docs/reliability.md`).
    pub no_actor_warn_s: u64,
    /// Seconds without a live actor after which the run stops through its normal exit with an error, so
    /// that a scheduler sees the failure; 0 (or `omt-learner train --wait-for-actors`): wait for ever.
    pub no_actor_exit_s: u64,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        LearnerConfig {
            batch_max_rollouts: 16,
            publish_interval_ms: 200,
            weights_mb_per_s: 100.0,
            checkpoint_every_updates: 1000,
            keep_checkpoints: 2,
            device: DeviceChoice::Auto,
            max_backlog_rollouts: 64,
            max_queue_rollouts: 256,
            heartbeat_interval_ms: 100,
            max_nonfinite_updates: 10,
            precision: model::Precision::F32,
            no_actor_warn_s: 300,
            no_actor_exit_s: 3600,
        }
    }
}

/// The actor processes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// CPU threads of one actor's tensor operations (libtorch intra-op threads).
    pub threads: usize,
    /// Environments K run by one actor, stepped together through one batched model call.
    pub envs: usize,
    /// StoredPrecision of observations in rollouts: "f32" (exact) or "f16" (half the bytes).
    pub observation_precision: StoredPrecision,
    /// Number format of the actor's model: "f32" or "bf16" (bf16 copies of the weights, made once per
    /// weights version; logits and values stay f32). Acting a few environments gains nothing from
    /// bf16 (`docs/models.md`), so f32 is the default.
    pub precision: model::Precision,
    /// Draw the Transformer's dropout masks while acting from a key per step that the rollout carries,
    /// so that the learner recomputes the very policy that acted (the reference's A3C backpropagates
    /// through the acting pass, so its masks agree). Off: the actor and the learner draw independent
    /// masks, which collapsed OMT-4 at the medium budget (docs/experiments/medium-table-1.md).
    pub share_dropout_masks: bool,
    /// First wait between two queries for the latest weights at start, in milliseconds (doubles up to
    /// `weights_retry_max_ms`).
    pub weights_retry_init_ms: u64,
    /// Longest wait between two such queries, in milliseconds.
    pub weights_retry_max_ms: u64,
    /// How long one query for the latest weights may take, in milliseconds.
    pub weights_query_timeout_ms: u64,
    /// Interval of the actor's stats heartbeat, in milliseconds.
    pub stats_interval_ms: u64,
    /// Scheduling niceness the actor process sets itself at start (0 to 19; 0 leaves it as started).
    /// Where actors and the learner share cores, the learner's update is the bottleneck and the actors
    /// have slack: a nice actor yields the CPU to it (docs/experiments/actor-priority.md).
    pub nice: i32,
}

impl Default for ActorConfig {
    fn default() -> Self {
        ActorConfig {
            threads: 1,
            envs: 1,
            observation_precision: StoredPrecision::F32,
            precision: model::Precision::F32,
            share_dropout_masks: true,
            weights_retry_init_ms: 100,
            weights_retry_max_ms: 2000,
            weights_query_timeout_ms: 5000,
            stats_interval_ms: 1000,
            nice: 19,
        }
    }
}

/// Evaluation during training: every `every_frames` frames the run evaluates its current weights on
/// the val rooms with the same seeded episodes each time, in a child `omt-learner eval` at low priority,
/// and keeps the best of them as `best.safetensors` (`docs/evaluation.md`, "Evaluation during training").
/// The paper selects nothing by validation; the val rooms (21 and 27-30 of each type) are the rooms
/// outside both its training and its evaluation split, so choosing a checkpoint on them leaves the eval
/// rooms unseen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ValConfig {
    /// Frames between two evaluations: one after the first update at or past each multiple of it. 0 =
    /// off (the paper preset).
    pub every_frames: u64,
    /// Rooms to evaluate on, val rooms only (21 and 27-30 of each type); empty means all 20.
    pub rooms: Vec<String>,
    /// Episodes per (room, target) of each evaluation (the paper's final protocol: 250).
    pub episodes: usize,
    /// Seed of the evaluation's starts and action sampling: the same episodes at every evaluation.
    pub seed: u64,
    /// Environments per model call of the evaluating process (results do not depend on it).
    pub envs: usize,
    /// Niceness of the evaluating process (0 to 19): it yields the CPU to the learner and the actors.
    pub nice: i32,
}

impl Default for ValConfig {
    fn default() -> Self {
        ValConfig { every_frames: 0, rooms: Vec::new(), episodes: 10, seed: 0, envs: 16, nice: 19 }
    }
}

impl ValConfig {
    /// The rooms an evaluation runs on: `rooms`, or all 20 val rooms when it is empty.
    pub fn room_names(&self) -> Vec<String> {
        if self.rooms.is_empty() {
            return (1..=430)
                .filter(|&n| split_of(n) == Some(Split::Val))
                .map(|n| format!("FloorPlan{n}"))
                .collect();
        }
        self.rooms.clone()
    }

    /// The rooms of [`ValConfig::room_names`], refusing any outside the val split: an eval room would
    /// no longer be unseen at the final evaluation, a training room measures nothing held out. The
    /// error names the room and the fix.
    pub fn val_rooms(&self) -> Result<Vec<String>, String> {
        let names = self.room_names();
        match names.iter().find_map(|r| not_val(r).map(|fix| (r, fix))) {
            Some((room, fix)) => Err(format!("eval.rooms: {room}: {fix}")),
            None => Ok(names),
        }
    }

    fn check(&self, frames_per_update: u64) -> Result<(), Invalid> {
        if let Some((room, fix)) = self.rooms.iter().find_map(|r| not_val(r).map(|fix| (r, fix))) {
            return invalid("eval.rooms", room.clone(), fix);
        }
        if self.every_frames > 0 && self.every_frames < frames_per_update {
            return invalid(
                "eval.every_frames",
                self.every_frames.to_string(),
                format!(
                    "use 0 (off) or at least the frames of one update, learner.batch_max_rollouts x a3c.max_t = {frames_per_update}"
                ),
            );
        }
        if self.episodes == 0 || self.envs == 0 {
            return invalid(
                "eval.episodes",
                self.episodes.to_string(),
                "use at least 1 episode per (room, target) and eval.envs >= 1 (default: 10 and 16)",
            );
        }
        check_nice("eval.nice", self.nice)
    }
}

/// Why `room` may not be evaluated on during training (the fix), or `None` for a val room.
fn not_val(room: &str) -> Option<String> {
    match scene_number(room).map(split_of) {
        Some(Some(Split::Val)) => None,
        Some(Some(split)) => Some(format!(
            "{room} is {}: evaluate during training on val rooms only (21 and 27-30 of each type, for \
             example FloorPlan21 or FloorPlan427), or leave eval.rooms empty for all 20",
            if split == Split::Eval {
                "an evaluation room, which must stay unseen until the final evaluation"
            } else {
                "a training room"
            }
        )),
        _ => Some(format!("{room:?} names no room: name val rooms as FloorPlan<N>, for example FloorPlan21")),
    }
}

/// The Zenoh settings of one process role: its mode, its endpoints, and an optional Zenoh config file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohRole {
    /// Zenoh mode of this role's sessions: "router" (routes for others; the learner, so no separate
    /// zenohd is needed), "peer" or "client" (needs a router among `connect`).
    pub mode: ZenohMode,
    /// Zenoh endpoints to connect to, for example `tls/10.0.0.1:7447`.
    pub connect: Vec<String>,
    /// Zenoh endpoints to listen on, for example `tls/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// A Zenoh config file (JSON5, Zenoh's own format: TLS certificates, `access_control`, tuning) that
    /// omt's settings are merged onto; "" = none. A key omt sets itself (mode, endpoints, scouting,
    /// buffer and message sizes, connect retry) may appear in it only with omt's value, and a key Zenoh
    /// does not know fails at start (`docs/cluster.md`). Relative paths are from the working directory.
    pub config_file: PathBuf,
}

/// Zenoh sessions and wire limits.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohConfig {
    /// Before modes were per role: the mode of every omt session. Still read (it sets `learner.mode` and
    /// `actor.mode`) so that older config files load; never written.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mode: Option<ZenohMode>,
    /// The learner's sessions (a router that listens; actors connect to it).
    pub learner: ZenohRole,
    /// Each actor's session (a client of the learner, or of its host's router).
    pub actor: ZenohRole,
    /// The per-host router of `omt-actor --host-router`: one router per actor host that the host's actors
    /// connect to on loopback and that connects to the learner, so that the learner sends each weights
    /// version once per host instead of once per actor.
    pub host_router: ZenohRole,
    /// Multicast scouting: off by default, since it fails in many containers and CI.
    pub multicast_scouting: bool,
    /// How long `open` waits for the `connect` endpoints, in milliseconds; after it the session keeps
    /// retrying in the background (so an actor outlives a learner restart).
    pub connect_timeout_ms: u64,
    /// Zenoh receive buffer per link, in bytes (Zenoh's default 64 KiB is small for multi-MB weights).
    pub rx_buffer_size: u64,
    /// Largest omt message accepted, in bytes (also Zenoh's defragmentation limit).
    pub max_message_bytes: u64,
}

/// Port of the per-host router's loopback listener (the learner's is 7447).
pub const HOST_ROUTER_PORT: u16 = 7448;

impl Default for ZenohConfig {
    fn default() -> Self {
        let learner_endpoint = "tcp/127.0.0.1:7447".to_owned();
        ZenohConfig {
            mode: None,
            learner: ZenohRole {
                mode: ZenohMode::Router,
                connect: Vec::new(),
                listen: vec![learner_endpoint.clone()],
                config_file: PathBuf::new(),
            },
            actor: ZenohRole {
                mode: ZenohMode::Client,
                connect: vec![learner_endpoint.clone()],
                listen: Vec::new(),
                config_file: PathBuf::new(),
            },
            host_router: ZenohRole {
                mode: ZenohMode::Router,
                connect: vec![learner_endpoint],
                listen: vec![format!("tcp/127.0.0.1:{HOST_ROUTER_PORT}")],
                config_file: PathBuf::new(),
            },
            multicast_scouting: false,
            connect_timeout_ms: 10_000,
            rx_buffer_size: 16 << 20,
            max_message_bytes: 256 << 20,
        }
    }
}

/// The Zenoh mode of a session (`zenoh.<role>.mode`), written as Zenoh spells it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// Routes for others (the learner, so no separate zenohd is needed; a host's router).
    Router,
    /// Sessions talk to each other directly.
    #[default]
    Peer,
    /// Sessions talk through a Zenoh router, which must be among the `connect` endpoints.
    Client,
}

impl ZenohMode {
    /// The mode as Zenoh spells it.
    pub fn name(self) -> &'static str {
        match self {
            ZenohMode::Router => "router",
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
        }
    }
}

/// Which kind of omt process a Zenoh session is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// The learner: listens.
    Learner,
    /// An actor: connects.
    Actor,
    /// The per-host router of an actor host (`omt-actor --host-router`).
    HostRouter,
}

impl Role {
    /// The role's name in config paths (`zenoh.<name>`).
    pub fn name(self) -> &'static str {
        match self {
            Role::Learner => "learner",
            Role::Actor => "actor",
            Role::HostRouter => "host_router",
        }
    }
}

/// A Zenoh config file that cannot be merged with omt's settings; each variant names the file.
#[derive(Debug, Error)]
pub enum ZenohFileError {
    /// The file cannot be read.
    #[error("cannot read zenoh config file {path}: {source} (fix: check zenoh.<role>.config_file or --zenoh-config)")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not JSON5, or not an object.
    #[error(
        "zenoh config file {path}: {message} (fix: write Zenoh's JSON5 config format, an object at the top)"
    )]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the JSON5 parser reports, with the line.
        message: String,
    },
    /// The file sets a key that omt sets itself, to another value.
    #[error(
        "zenoh config file {path}: `{key}` = {file_value} conflicts with omt's {omt_value} (fix: {fix})"
    )]
    Conflict {
        /// The file.
        path: PathBuf,
        /// The Zenoh key, `/`-separated as in Zenoh's docs.
        key: String,
        /// The file's value.
        file_value: String,
        /// omt's value.
        omt_value: String,
        /// Where to set it instead.
        fix: String,
    },
}

impl ZenohConfig {
    /// The settings of `role`.
    pub fn role(&self, role: Role) -> &ZenohRole {
        match role {
            Role::Learner => &self.learner,
            Role::Actor => &self.actor,
            Role::HostRouter => &self.host_router,
        }
    }

    /// The settings of `role`, to change.
    pub fn role_mut(&mut self, role: Role) -> &mut ZenohRole {
        match role {
            Role::Learner => &mut self.learner,
            Role::Actor => &mut self.actor,
            Role::HostRouter => &mut self.host_router,
        }
    }

    /// The Zenoh settings omt generates for `role` (without its config file), as JSON (valid JSON5) for
    /// `zenoh::Config::from_json5`, reassembling messages of at most `max_receive_bytes` (the largest
    /// message kind that side receives: rollouts for the learner, weights for an actor, both for a host
    /// router; within `max_message_bytes`). Kept as JSON so that omt-common needs no Zenoh dependency.
    pub fn session_json(&self, role: Role, max_receive_bytes: u64) -> String {
        self.generated(role, max_receive_bytes).to_string()
    }

    fn generated(&self, role: Role, max_receive_bytes: u64) -> serde_json::Value {
        let r = self.role(role);
        serde_json::json!({
            "mode": r.mode.name(),
            "connect": {
                "endpoints": r.connect,
                "timeout_ms": self.connect_timeout_ms,
                "exit_on_failure": false,
                "retry": { "period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2 },
            },
            "listen": { "endpoints": r.listen },
            "scouting": { "multicast": { "enabled": self.multicast_scouting } },
            "transport": { "link": { "rx": {
                "buffer_size": self.rx_buffer_size,
                "max_message_size": max_receive_bytes.min(self.max_message_bytes),
            } } },
        })
    }

    /// The whole Zenoh session configuration of `role`, as JSON: the role's `config_file` (if any) with
    /// omt's settings ([`ZenohConfig::session_json`]) merged onto it. omt's settings win because they
    /// are the ones the omt config describes, logs and saves with the run (and the wire limits derive
    /// from them); the file may repeat one only with the same value, any other value is an error
    /// naming the omt field to set instead. Keys Zenoh does not know are left for Zenoh to reject when
    /// the session config is built.
    pub fn session_config(&self, role: Role, max_receive_bytes: u64) -> Result<String, ZenohFileError> {
        let path = &self.role(role).config_file;
        let generated = self.generated(role, max_receive_bytes);
        if path.as_os_str().is_empty() {
            return Ok(generated.to_string());
        }
        let text = std::fs::read_to_string(path)
            .map_err(|source| ZenohFileError::Read { path: path.clone(), source })?;
        let mut file: serde_json::Value = json5::from_str(&text)
            .map_err(|e| ZenohFileError::Parse { path: path.clone(), message: e.to_string() })?;
        if !file.is_object() {
            return Err(ZenohFileError::Parse {
                path: path.clone(),
                message: "the top level is not an object".into(),
            });
        }
        merge_json(&mut file, &generated, "", &mut |key, file_value, omt_value| ZenohFileError::Conflict {
            path: path.clone(),
            key: key.to_owned(),
            file_value: file_value.to_string(),
            omt_value: omt_value.to_string(),
            fix: omt_field(role, key),
        })?;
        Ok(file.to_string())
    }

    /// The widest wire limits under these settings: every message kind up to `max_message_bytes`. A
    /// run's processes use [`Limits::of_run`], derived from its config and model; these serve where no
    /// model is at hand (reading a recording).
    pub fn limits(&self) -> Limits {
        let m = self.max_message_bytes;
        Limits {
            max_message_bytes: m,
            max_rollout_bytes: m,
            max_weights_bytes: m,
            max_stats_bytes: m,
            ..Limits::default()
        }
    }
}

/// Writes `over`'s leaves into `base` (objects merge key by key, anything else is one leaf); a leaf that
/// `base` already holds with another value is the error `conflict(key, base value, over value)`.
fn merge_json(
    base: &mut serde_json::Value,
    over: &serde_json::Value,
    prefix: &str,
    conflict: &mut dyn FnMut(&str, &serde_json::Value, &serde_json::Value) -> ZenohFileError,
) -> Result<(), ZenohFileError> {
    let (Some(base_map), Some(over_map)) = (base.as_object_mut(), over.as_object()) else {
        return Ok(());
    };
    for (k, v) in over_map {
        let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}/{k}") };
        match base_map.get_mut(k) {
            None => {
                base_map.insert(k.clone(), v.clone());
            }
            Some(b) if b.is_object() && v.is_object() => merge_json(b, v, &key, conflict)?,
            Some(b) if b == v => {}
            Some(b) => return Err(conflict(&key, b, v)),
        }
    }
    Ok(())
}

/// The omt config field (or command-line flag) behind generated Zenoh key `key` of `role`.
fn omt_field(role: Role, key: &str) -> String {
    let r = role.name();
    match key {
        "mode" => format!("set zenoh.{r}.mode in the omt config"),
        "connect/endpoints" => format!("set zenoh.{r}.connect in the omt config, or pass --connect"),
        "listen/endpoints" => format!("set zenoh.{r}.listen in the omt config, or pass --listen"),
        "connect/timeout_ms" => "set zenoh.connect_timeout_ms in the omt config".into(),
        "scouting/multicast/enabled" => "set zenoh.multicast_scouting in the omt config".into(),
        "transport/link/rx/buffer_size" => "set zenoh.rx_buffer_size in the omt config".into(),
        "transport/link/rx/max_message_size" => {
            "remove it from the file: omt sets it to the largest message this role receives, at most \
             zenoh.max_message_bytes of the omt config"
                .into()
        }
        _ => "remove it from the file: omt keeps connecting in the background so actors outlive a learner restart".into(),
    }
}

/// A config that cannot be used; each variant names the file and the fix.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read config file {path}: {source} (fix: check the path given to --config)")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML for [`Config`] (an unknown field, a wrong type).
    #[error(
        "config file {path}: {message}\n(fix: correct the field named above; config/default.toml lists every field with its meaning and default)"
    )]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the TOML parser reports, with the line and the field.
        message: String,
    },
    /// A field has a value outside its range.
    #[error("config {path}: `{field}` = {value}: {fix}")]
    Invalid {
        /// The file (or `<defaults>`).
        path: PathBuf,
        /// The field, as a dotted path.
        field: &'static str,
        /// The value found.
        value: String,
        /// What to write instead.
        fix: String,
    },
}

impl Config {
    /// The defaults of `preset`: the paper's values (the `Default`s), with config/quick.toml over them
    /// for `quick` and config/medium.toml over that for `medium`. The files are the presets' one source:
    /// each holds the values in which its preset differs from its base, with the reasons.
    pub fn preset(preset: Preset) -> Config {
        match preset {
            Preset::Paper => Config::default(),
            Preset::Quick => overlay(Config::default(), QUICK_FILE),
            Preset::Medium => overlay(Config::preset(Preset::Quick), MEDIUM_FILE),
        }
    }

    /// Parses TOML `text` (from `path`, used in errors): the preset it names, overridden by its fields,
    /// then [`Config::validate`].
    pub fn from_toml(text: &str, path: &Path) -> Result<Config, ConfigError> {
        let parse_err =
            |e: toml::de::Error| ConfigError::Parse { path: path.to_owned(), message: e.to_string() };
        // The first pass checks field names and types against the file itself, so the error points at the
        // file's line; it also reads which preset the file starts from.
        let first: Config = toml::from_str(text).map_err(parse_err)?;
        // Then the file's fields go over the preset's values table by table, so a partial table keeps the
        // preset's other fields (serde's defaults are per type: `[zenoh.actor]` would otherwise get an
        // empty role, not the actor's defaults).
        let mut base =
            toml::Table::try_from(Config::preset(first.preset)).map_err(|e| ConfigError::Parse {
                path: path.to_owned(),
                message: format!("cannot serialise preset {}: {e}", first.preset.name()),
            })?;
        let file: toml::Table = toml::from_str(text).map_err(parse_err)?;
        merge(&mut base, file);
        let mut config: Config = base.try_into().map_err(parse_err)?;
        // The one mode of older files is every omt session's, as it was.
        if let Some(mode) = config.zenoh.mode.take() {
            config.zenoh.learner.mode = mode;
            config.zenoh.actor.mode = mode;
        }
        config.validate(path)?;
        Ok(config)
    }

    /// Reads and parses the config file at `path`.
    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.to_owned(), source })?;
        Config::from_toml(&text, path)
    }

    /// The config as TOML, for the run folder; [`Config::from_toml`] reads it back to the same value.
    pub fn to_toml(&self) -> String {
        // Every field is a plain number, string, bool, list or table, all of which TOML holds.
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot write the config as TOML: {e}\n"))
    }

    /// The training rooms' scene numbers (all 80 training rooms when `env.rooms` is empty).
    pub fn room_numbers(&self) -> Vec<u32> {
        if self.env.rooms.is_empty() {
            return (1..=430).filter(|&n| split_of(n) == Some(Split::Train)).collect();
        }
        self.env.rooms.iter().filter_map(|r| scene_number(r)).collect()
    }

    /// The training rooms' names as the actors open them (`FloorPlan{n}` of [`Config::room_numbers`]).
    pub fn room_names(&self) -> Vec<String> {
        self.room_numbers().into_iter().map(|n| format!("FloorPlan{n}")).collect()
    }

    /// Checks every range; `path` names the file in the error.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        self.check_model_and_run()
            .and_then(|()| self.env.check())
            .and_then(|()| self.actor.check_nice())
            .and_then(|()| self.a3c.check())
            .and_then(|()| self.optim.check())
            .and_then(|()| self.learner.check())
            .and_then(|()| self.actor.check())
            .and_then(|()| self.zenoh.check())
            .and_then(|()| self.check_encodable())
            .and_then(|()| {
                let per_update = (self.learner.batch_max_rollouts * self.a3c.max_t) as u64;
                self.eval.check(per_update)
            })
            .map_err(|Invalid { field, value, fix }| ConfigError::Invalid {
                path: path.to_owned(),
                field,
                value,
                fix,
            })
    }

    fn check_model_and_run(&self) -> Result<(), Invalid> {
        if let Err(e) = self.model.validate() {
            return invalid("model", self.model.kind.name().to_owned(), e.to_string());
        }
        if !self.run.id.is_empty() {
            if let Err(e) = check_run_id(&self.run.id) {
                return invalid("run.id", format!("{:?}", self.run.id), e.to_string());
            }
        }
        Ok(())
    }

    /// Refuses a config whose largest rollout (with the widest scene features the wire carries) exceeds
    /// `zenoh.max_message_bytes`, naming the field that makes it so, its value and the fix. A run opens
    /// its real limits from its dataset and model ([`Limits::of_run`]); this check refuses at load a
    /// config that no dataset could run.
    fn check_encodable(&self) -> Result<(), Invalid> {
        let (m, max) = (&self.model, self.zenoh.max_message_bytes);
        let (f, names, t) =
            (Limits::default().max_feature_dim, Limits::default().max_name_len, self.a3c.max_t);
        let context = m.context_len().max(FOREIGN_CONTEXT);
        let worst = rollout_bytes(t, context, f, m.recurrent_elements().max(FOREIGN_RECURRENT), names);
        if worst <= max {
            return Ok(());
        }
        let per_frame = 4 * (f + GRID_CELLS) as u64;
        let why = |limit: String| {
            format!(
                "a rollout of this config takes up to {worst} bytes (with {f}-d scene features, the widest the wire \
                 carries), above zenoh.max_message_bytes = {max} (fix: use {limit}, or raise zenoh.max_message_bytes)"
            )
        };
        if m.recurrent_elements() > 0 {
            let rest = rollout_bytes(t, context, f, 0, names);
            let hidden = max.saturating_sub(rest) / (4 * 2 * m.lstm_layers.max(1) as u64);
            return invalid(
                "model.lstm_hidden",
                m.lstm_hidden.to_string(),
                why(format!("lstm_hidden <= {hidden}")),
            );
        }
        let frames = max.saturating_sub(rollout_bytes(t, 0, f, 0, names)) / per_frame;
        let (field, value) = if m.kind == model::ModelKind::Baseline {
            ("model.baseline_history", m.baseline_history)
        } else {
            ("model.memory", m.memory)
        };
        let name = field.trim_start_matches("model.");
        invalid(field, value.to_string(), why(format!("{name} <= {}", frames + 1)))
    }
}

/// A field's value outside its range and the fix: a [`ConfigError::Invalid`] without the file.
struct Invalid {
    field: &'static str,
    value: String,
    fix: String,
}

/// The [`Invalid`] error of `field` = `value`, to be fixed as `fix` says.
fn invalid(field: &'static str, value: String, fix: impl Into<String>) -> Result<(), Invalid> {
    Err(Invalid { field, value, fix: fix.into() })
}

impl EnvConfig {
    fn check(&self) -> Result<(), Invalid> {
        for room in &self.rooms {
            match scene_number(room).map(split_of) {
                Some(Some(Split::Train)) => {}
                Some(Some(_)) => {
                    return invalid(
                        "env.rooms",
                        room.clone(),
                        "train only on training rooms (1-20 of each type); evaluation rooms must stay unseen",
                    )
                }
                _ => {
                    return invalid(
                        "env.rooms",
                        room.clone(),
                        "name iTHOR rooms as FloorPlan<N>, for example FloorPlan1",
                    )
                }
            }
        }
        if self.train_episode_cap == 0 || self.eval_episode_cap == 0 {
            return invalid(
                "env.train_episode_cap",
                "0".into(),
                "use a positive step cap (reference: 200 and 300)",
            );
        }
        let success = self.success_reward;
        if !(success.is_finite() && success > 0.0) {
            return invalid(
                "env.success_reward",
                success.to_string(),
                "use a positive reward for a success (paper: 5; clip_rewards = true counts it as at most 1)",
            );
        }
        let step = self.step_reward;
        if !(step.is_finite() && (-1.0..=0.0).contains(&step)) {
            return invalid(
                "env.step_reward",
                step.to_string(),
                "use a cost per step in [-1, 0] (paper: -0.01)",
            );
        }
        let vis = self.visibility_distance;
        if !(vis.is_finite() && vis > 0.0 && vis <= 100.0) {
            return invalid(
            "env.visibility_distance",
            vis.to_string(),
            "use a distance in metres in (0, 100] (paper and AI2-THOR: 1.5), equal to the rooms' (omt-sim build --visibility-distance)",
        );
        }
        let failed = self.failed_done_reward;
        if !(failed.is_finite() && (-5.0..=0.0).contains(&failed)) {
            return invalid(
                "env.failed_done_reward",
                failed.to_string(),
                "use a penalty in [-5, 0] (paper: -0.01, the step reward)",
            );
        }
        let progress = self.progress_reward;
        if !(progress.is_finite() && (0.0..=1.0).contains(&progress)) {
            return invalid(
            "env.progress_reward",
            progress.to_string(),
            "use a reward per action of progress in [0, 1] (0 = the paper; 0.05 is a fifth of a clipped success over 4 actions)",
        );
        }
        let scale = self.bbox_reward_scale;
        if !(scale.is_finite() && (0.0..=bounds::MAX_ABS_REWARD).contains(&scale)) {
            return invalid(
                "env.bbox_reward_scale",
                scale.to_string(),
                "use a factor in [0, 1000], the rewards' bound on the wire (paper: 1)",
            );
        }
        Ok(())
    }
}

impl A3cConfig {
    fn check(&self) -> Result<(), Invalid> {
        let a = self;
        if !(1..=512).contains(&a.max_t) {
            return invalid(
                "a3c.max_t",
                a.max_t.to_string(),
                "use 1 to 512 steps per rollout (reference: 5)",
            );
        }
        if !(a.gamma > 0.0 && a.gamma <= 1.0) {
            return invalid("a3c.gamma", a.gamma.to_string(), "use a discount in (0, 1] (reference: 0.7)");
        }
        for (field, v) in [("a3c.value_coef", a.value_coef), ("a3c.entropy_coef", a.entropy_coef)] {
            if !(v.is_finite() && v >= 0.0) {
                return invalid(field, v.to_string(), "use a finite coefficient >= 0");
            }
        }
        for (field, v) in [
            ("a3c.grad_clip", a.grad_clip),
            ("a3c.vtrace_rho_clip", a.vtrace_rho_clip),
            ("a3c.vtrace_c_clip", a.vtrace_c_clip),
            ("a3c.ppo_clip", a.ppo_clip),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return invalid(field, v.to_string(), "use a finite value > 0");
            }
        }
        if a.ppo_epochs > 16 {
            return invalid(
                "a3c.ppo_epochs",
                a.ppo_epochs.to_string(),
                "use 0 (plain A3C) to 16 epochs per batch",
            );
        }
        if a.total_frames == 0 {
            return invalid("a3c.total_frames", "0".into(), "use a positive frame budget (paper: 25000000)");
        }
        Ok(())
    }
}

impl OptimConfig {
    fn check(&self) -> Result<(), Invalid> {
        let o = self;
        if !(o.lr.is_finite() && o.lr > 0.0) {
            return invalid("optim.lr", o.lr.to_string(), "use a learning rate > 0 (reference: 7e-4)");
        }
        if !(0.0..1.0).contains(&o.alpha) {
            return invalid(
                "optim.alpha",
                o.alpha.to_string(),
                "use a smoothing constant in [0, 1) (reference: 0.99)",
            );
        }
        if !(o.eps.is_finite() && o.eps > 0.0) {
            return invalid("optim.eps", o.eps.to_string(), "use an epsilon > 0 (reference: 0.1)");
        }
        Ok(())
    }
}

impl LearnerConfig {
    fn check(&self) -> Result<(), Invalid> {
        let l = self;
        if l.batch_max_rollouts == 0 {
            return invalid("learner.batch_max_rollouts", "0".into(), "use at least 1");
        }
        if l.max_queue_rollouts == 0 || l.max_queue_rollouts < l.max_backlog_rollouts {
            return invalid(
                "learner.max_queue_rollouts",
                l.max_queue_rollouts.to_string(),
                "use at least 1 and at least learner.max_backlog_rollouts (default: 256)",
            );
        }
        if l.checkpoint_every_updates == 0 {
            return invalid("learner.checkpoint_every_updates", "0".into(), "use at least 1");
        }
        if l.max_nonfinite_updates == 0 {
            return invalid("learner.max_nonfinite_updates", "0".into(), "use at least 1 (default: 10)");
        }
        if l.no_actor_warn_s == 0 || (l.no_actor_exit_s > 0 && l.no_actor_exit_s < l.no_actor_warn_s) {
            return invalid(
                "learner.no_actor_warn_s",
                format!("{} (no_actor_exit_s {})", l.no_actor_warn_s, l.no_actor_exit_s),
                "use at least 1, and at most learner.no_actor_exit_s unless that is 0 (defaults: 300, 3600)",
            );
        }
        if l.heartbeat_interval_ms == 0 {
            return invalid(
                "learner.heartbeat_interval_ms",
                "0".into(),
                "use a positive interval (default: 100)",
            );
        }
        if !(l.weights_mb_per_s.is_finite() && l.weights_mb_per_s >= 0.0) {
            return invalid(
                "learner.weights_mb_per_s",
                l.weights_mb_per_s.to_string(),
                "use a budget in MB/s >= 0 (0: none; default: 100)",
            );
        }
        if l.keep_checkpoints == 0 {
            return invalid("learner.keep_checkpoints", "0".into(), "keep at least 1 checkpoint");
        }
        Ok(())
    }
}

/// A niceness `field` = `nice` the process can set itself: 0 to 19.
fn check_nice(field: &'static str, nice: i32) -> Result<(), Invalid> {
    if !(0..=19).contains(&nice) {
        return invalid(
            field,
            nice.to_string(),
            "use 0 (unchanged) to 19 (yield the most); a negative niceness would need root",
        );
    }
    Ok(())
}

impl ActorConfig {
    fn check_nice(&self) -> Result<(), Invalid> {
        check_nice("actor.nice", self.nice)
    }

    fn check(&self) -> Result<(), Invalid> {
        let ac = self;
        if !(1..=256).contains(&ac.threads) {
            return invalid("actor.threads", ac.threads.to_string(), "use 1 to 256 threads");
        }
        if !(1..=1024).contains(&ac.envs) {
            return invalid("actor.envs", ac.envs.to_string(), "use 1 to 1024 environments per actor");
        }
        if ac.weights_retry_init_ms == 0 || ac.weights_retry_max_ms < ac.weights_retry_init_ms {
            return invalid(
                "actor.weights_retry_init_ms",
                ac.weights_retry_init_ms.to_string(),
                "use 0 < weights_retry_init_ms <= weights_retry_max_ms",
            );
        }
        if ac.weights_query_timeout_ms == 0 || ac.stats_interval_ms == 0 {
            return invalid("actor.weights_query_timeout_ms", "0".into(), "use positive intervals");
        }
        Ok(())
    }
}

impl ZenohConfig {
    fn check(&self) -> Result<(), Invalid> {
        let z = self;
        // A bad mode is already a parse error naming the value (`ZenohMode`).
        for role in [Role::Learner, Role::Actor, Role::HostRouter] {
            let r = z.role(role);
            if let Some(e) = r.connect.iter().chain(&r.listen).find(|e| !e.contains('/')) {
                return invalid(
                    connect_field(role),
                    format!("{e:?}"),
                    "write endpoints as <proto>/<address>, for example tls/10.0.0.1:7447 or tcp/127.0.0.1:7447",
                );
            }
            if r.mode == ZenohMode::Client && r.connect.is_empty() {
                return invalid(
                    connect_field(role),
                    "[]".into(),
                    "a client needs a router to connect to (the learner's endpoint, or its host's router)",
                );
            }
        }
        if z.actor.connect.is_empty() && !z.multicast_scouting {
            return invalid(
                "zenoh.actor.connect",
                "[]".into(),
                "give actors the learner's endpoint (or turn zenoh.multicast_scouting on)",
            );
        }
        if z.rx_buffer_size < 65_535 || z.max_message_bytes < 1 << 20 {
            return invalid(
                "zenoh.rx_buffer_size",
                z.rx_buffer_size.to_string(),
                "use rx_buffer_size >= 65535 and max_message_bytes >= 1 MiB",
            );
        }
        Ok(())
    }
}

/// The config path of `role`'s Zenoh endpoints (`connect`, and `listen` beside it).
fn connect_field(role: Role) -> &'static str {
    match role {
        Role::Learner => "zenoh.learner.connect",
        Role::Actor => "zenoh.actor.connect",
        Role::HostRouter => "zenoh.host_router.connect",
    }
}

/// `FloorPlan<N>` -> N.
fn scene_number(name: &str) -> Option<u32> {
    name.strip_prefix("FloorPlan")?.parse().ok()
}

/// The quick preset's file, compiled in (`Config::preset`).
const QUICK_FILE: &str = include_str!("../../config/quick.toml");
/// The medium preset's file, compiled in; it builds on the quick preset.
const MEDIUM_FILE: &str = include_str!("../../config/medium.toml");

/// `base` with the fields of a built-in preset file over it.
fn overlay(base: Config, file: &str) -> Config {
    // The files are compiled in and the file-equals-preset tests load them, so no step fails at run time.
    let mut table = toml::Table::try_from(base).expect("a Config serialises to a TOML table");
    merge(&mut table, toml::from_str(file).expect("the built-in preset files are TOML (tested)"));
    table.try_into().expect("the built-in preset files hold only Config fields (tested)")
}

/// Overrides `base` with `over`, table by table (lists and values are replaced whole).
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (key, value) in over {
        match (base.get_mut(&key), value) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, value) => {
                base.insert(key, value);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo_file(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel)
    }

    #[test]
    fn default_file_is_exactly_the_defaults() {
        let config = Config::load(&repo_file("config/default.toml")).unwrap();
        assert_eq!(config, Config::default());
    }

    /// Every field has its documented line in default.toml (serde's defaults would hide a missing one).
    #[test]
    fn default_file_names_every_field() {
        fn keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
            for (k, v) in t {
                let name = format!("{prefix}{k}");
                match v {
                    toml::Value::Table(sub) => keys(sub, &format!("{name}."), out),
                    _ => out.push(name),
                }
            }
        }
        let text = std::fs::read_to_string(repo_file("config/default.toml")).unwrap();
        let (mut file, mut all) = (Vec::new(), Vec::new());
        keys(&toml::from_str(&text).unwrap(), "", &mut file);
        keys(&toml::Table::try_from(Config::default()).unwrap(), "", &mut all);
        file.sort();
        all.sort();
        assert_eq!(file, all);
    }

    #[test]
    fn quick_file_is_the_quick_preset() {
        let config = Config::load(&repo_file("config/quick.toml")).unwrap();
        assert_eq!(config, Config::preset(Preset::Quick));
        assert_eq!(config.room_numbers(), vec![1, 201, 301, 401]);
        assert_eq!(
            (config.a3c.gamma, config.optim.lr, config.env.object_grid, config.actor.nice),
            (0.9, 1e-4, ObjectGrid::Extent, 0),
            "the settings measured best (docs/experiments/object-grid.md)"
        );
    }

    /// Each value of a preset file is one in which the preset differs from its base, so a file never
    /// restates its base (and a reader sees only the choices, each with its reason).
    #[test]
    fn preset_files_hold_only_their_differences() {
        fn leaves(t: &toml::Table, prefix: &str, out: &mut Vec<(String, toml::Value)>) {
            for (k, v) in t {
                match v {
                    toml::Value::Table(sub) => leaves(sub, &format!("{prefix}{k}."), out),
                    _ => out.push((format!("{prefix}{k}"), v.clone())),
                }
            }
        }
        for (file, base) in [("config/quick.toml", Preset::Paper), ("config/medium.toml", Preset::Quick)] {
            let text = std::fs::read_to_string(repo_file(file)).unwrap();
            let mut values = Vec::new();
            leaves(&toml::from_str(&text).unwrap(), "", &mut values);
            let mut base_values = Vec::new();
            leaves(&toml::Table::try_from(Config::preset(base)).unwrap(), "", &mut base_values);
            for (key, value) in values {
                let old = base_values.iter().find(|(k, _)| *k == key).map(|(_, v)| v);
                assert_ne!(old, Some(&value), "{file}: {key} restates the {} preset's value", base.name());
            }
        }
    }

    #[test]
    fn medium_file_is_the_medium_preset() {
        let config = Config::load(&repo_file("config/medium.toml")).unwrap();
        assert_eq!(config, Config::preset(Preset::Medium));
        assert_eq!(config.room_numbers().len(), 80, "all training rooms");
        let quick = Config::preset(Preset::Quick);
        assert_eq!((&config.model, &config.optim), (&quick.model, &quick.optim));
        assert_eq!(config.model.dropout, 0.0, "no dropout (docs/experiments/medium-table-1.md)");
        assert_eq!(
            (config.a3c.gamma, config.env.progress_reward, config.env.object_grid),
            (quick.a3c.gamma, quick.env.progress_reward, quick.env.object_grid),
            "the quick preset's learning settings"
        );
        config.validate(Path::new("<medium>")).unwrap();
    }

    #[test]
    fn defaults_are_the_reference_values() {
        let c = Config::default();
        assert_eq!((c.a3c.gamma, c.a3c.max_t, c.a3c.value_coef, c.a3c.entropy_coef), (0.7, 5, 0.25, 0.01));
        assert_eq!((c.a3c.grad_clip, c.a3c.total_frames), (40.0, 25_000_000));
        assert_eq!((c.optim.lr, c.optim.alpha, c.optim.eps), (7e-4, 0.99, 0.1));
        assert_eq!((c.env.train_episode_cap, c.env.eval_episode_cap), (200, 300));
        assert_eq!((c.env.success_reward, c.env.step_reward, c.env.visibility_distance), (5.0, -0.01, 1.5));
        assert_eq!(c.room_numbers().len(), 80);
        c.validate(Path::new("<defaults>")).unwrap();
        Config::preset(Preset::Quick).validate(Path::new("<quick>")).unwrap();
    }

    #[test]
    fn a_file_overrides_its_preset_field_by_field() {
        let text = "preset = \"quick\"\n[a3c]\ngamma = 0.9\n";
        let c = Config::from_toml(text, Path::new("x.toml")).unwrap();
        assert_eq!(c.a3c.gamma, 0.9);
        assert_eq!(c.a3c.total_frames, Config::preset(Preset::Quick).a3c.total_frames);
        assert_eq!(c.env.rooms.len(), 4);
    }

    #[test]
    fn resolved_config_reads_back() {
        for p in [Preset::Paper, Preset::Quick, Preset::Medium] {
            let c = Config::preset(p);
            assert_eq!(Config::from_toml(&c.to_toml(), Path::new("resolved.toml")).unwrap(), c);
        }
    }

    #[test]
    fn errors_name_the_file_the_field_and_the_fix() {
        let e = Config::from_toml("[a3c]\ngama = 0.9\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("gama") && e.contains("fix"), "{e}");
        let e = Config::from_toml("[a3c]\ngamma = \"high\"\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("gamma"), "{e}");
        let e = Config::from_toml("[a3c]\ngamma = 1.5\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("a3c.gamma") && e.contains("(0, 1]"), "{e}");
        let e =
            Config::from_toml("[model]\nkind = \"omt2\"\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("omt2") && e.contains("baseline-lstm"), "{e}");
        let e = Config::from_toml("[model]\nheads = 7\n", Path::new("my.toml")).unwrap_err().to_string();
        assert!(e.contains("my.toml") && e.contains("heads"), "{e}");
        let e = Config::from_toml("[env]\nrooms = [\"FloorPlan22\"]\n", Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("FloorPlan22") && e.contains("unseen"), "{e}");
        let e = Config::from_toml("preset = \"fast\"\n", Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("fast") && e.contains("m.toml"), "{e}");
        let e = Config::from_toml("[learner]\nweights_mb_per_s = -1\n", Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("learner.weights_mb_per_s") && e.contains("MB/s"), "{e}");
        for (text, field) in [
            ("success_reward = 0.0", "env.success_reward"),
            ("step_reward = 0.5", "env.step_reward"),
            ("step_reward = nan", "env.step_reward"),
            ("visibility_distance = 0.0", "env.visibility_distance"),
            ("visibility_distance = inf", "env.visibility_distance"),
        ] {
            let e =
                Config::from_toml(&format!("[env]\n{text}\n"), Path::new("m.toml")).unwrap_err().to_string();
            assert!(e.contains("m.toml") && e.contains(field) && e.contains("paper"), "{e}");
        }
        let c = Config::from_toml(
            "[env]\nsuccess_reward = 10.0\nstep_reward = -0.05\nvisibility_distance = 1.0\n",
            Path::new("m.toml"),
        )
        .unwrap();
        assert_eq!((c.env.success_reward, c.env.step_reward, c.env.visibility_distance), (10.0, -0.05, 1.0));
        let e = Config::from_toml("[actor]\nnice = -5\n", Path::new("m.toml")).unwrap_err().to_string();
        assert!(e.contains("actor.nice") && e.contains("root"), "{e}");
        for section in ["learner", "actor"] {
            let text = format!("[{section}]\nprecision = \"fp16\"\n");
            let e = Config::from_toml(&text, Path::new("m.toml")).unwrap_err().to_string();
            assert!(e.contains("m.toml") && e.contains("precision") && e.contains("bf16"), "{e}");
        }
        let c = Config::from_toml("[learner]\nprecision = \"bf16\"\n", Path::new("m.toml")).unwrap();
        assert_eq!((c.learner.precision, c.actor.precision), (model::Precision::Bf16, model::Precision::F32));
        for (text, value) in
            [("[learner]\ndevice = \"gpu\"\n", "gpu"), ("[zenoh]\nmode = \"bogus\"\n", "bogus")]
        {
            let e = Config::from_toml(text, Path::new("m.toml")).unwrap_err().to_string();
            assert!(e.contains("m.toml") && e.contains(value) && e.contains("expected"), "{e}");
        }
        let c = Config::from_toml(
            "[learner]\ndevice = \"cuda\"\n[zenoh.actor]\nmode = \"client\"\n",
            Path::new("m.toml"),
        )
        .unwrap();
        assert_eq!((c.learner.device, c.zenoh.actor.mode), (DeviceChoice::Cuda, ZenohMode::Client));
        let session: serde_json::Value =
            serde_json::from_str(&c.zenoh.session_json(Role::Actor, 8 << 20)).unwrap();
        assert_eq!(session["mode"], "client", "Zenoh's spelling");
        let e = Config::load(Path::new("/nonexistent/omt.toml")).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/omt.toml") && e.contains("--config"), "{e}");
    }

    /// A fixed wire cap on a rollout's memory prefix would make every rollout of a large `model.memory`
    /// fail to encode (retried, then silently lost); the limits follow the config, and a config whose
    /// rollouts cannot fit in `zenoh.max_message_bytes` even so is refused at load, naming the field.
    #[test]
    fn a_config_whose_rollouts_cannot_be_encoded_is_refused_at_load() {
        let c = Config::from_toml("[model]\nmemory = 200\n", Path::new("m.toml")).unwrap();
        assert_eq!(c.model.memory, 200);
        for (text, field) in [
            ("[model]\nmemory = 100000\n", "model.memory"),
            ("[model]\nkind = \"baseline\"\nbaseline_history = 100000\n", "model.baseline_history"),
            ("[model]\nkind = \"baseline-lstm\"\nlstm_hidden = 100000000\n", "model.lstm_hidden"),
        ] {
            let e =
                Config::from_toml(text, Path::new("m.toml")).err().unwrap_or_else(|| panic!("{text} loaded"));
            let e = e.to_string();
            assert!(
                e.contains("m.toml") && e.contains(field) && e.contains("zenoh.max_message_bytes"),
                "{e}"
            );
        }
    }

    #[test]
    fn session_json_has_the_endpoints_modes_and_no_multicast() {
        let z = ZenohConfig::default();
        let v: serde_json::Value = serde_json::from_str(&z.session_json(Role::Actor, 5 << 20)).unwrap();
        assert_eq!(v["connect"]["endpoints"][0], "tcp/127.0.0.1:7447");
        assert_eq!(v["mode"], "client");
        assert_eq!(v["scouting"]["multicast"]["enabled"], false);
        assert_eq!(v["transport"]["link"]["rx"]["buffer_size"], 16 << 20);
        assert_eq!(v["transport"]["link"]["rx"]["max_message_size"], 5 << 20);
        let v: serde_json::Value = serde_json::from_str(&z.session_json(Role::Learner, 1 << 40)).unwrap();
        assert_eq!(v["transport"]["link"]["rx"]["max_message_size"], z.max_message_bytes);
        assert_eq!(
            (&v["listen"]["endpoints"][0], &v["mode"]),
            (&"tcp/127.0.0.1:7447".into(), &"router".into())
        );
        let v: serde_json::Value = serde_json::from_str(&z.session_json(Role::HostRouter, 5 << 20)).unwrap();
        assert_eq!(v["listen"]["endpoints"][0], "tcp/127.0.0.1:7448");
        assert_eq!(
            z.session_config(Role::Actor, 5 << 20).unwrap(),
            z.session_json(Role::Actor, 5 << 20),
            "no file: omt's alone"
        );
    }

    fn with_file(role: Role, text: &str) -> (tempfile::TempDir, ZenohConfig) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("zenoh.json5");
        std::fs::write(&path, text).unwrap();
        let mut z = ZenohConfig::default();
        z.role_mut(role).config_file = path;
        (dir, z)
    }

    #[test]
    fn a_zenoh_file_is_merged_under_omts_settings() {
        // JSON5: comments, unquoted keys, trailing commas.
        let text = r#"{
            // TLS and access control come from the file
            transport: { link: { tls: { root_ca_certificate: "ca.pem", enable_mtls: true },
                                 rx: { buffer_size: 16777216 } } },
            access_control: { enabled: true, default_permission: "deny" },
            mode: "router",
        }"#;
        let (_dir, z) = with_file(Role::Learner, text);
        let v: serde_json::Value =
            serde_json::from_str(&z.session_config(Role::Learner, 5 << 20).unwrap()).unwrap();
        assert_eq!(v["transport"]["link"]["tls"]["root_ca_certificate"], "ca.pem");
        assert_eq!(v["access_control"]["default_permission"], "deny");
        // omt's keys beside the file's in the same objects, and a repeated equal value is fine.
        assert_eq!(v["transport"]["link"]["rx"]["max_message_size"], 5 << 20);
        assert_eq!(v["transport"]["link"]["rx"]["buffer_size"], 16 << 20);
        assert_eq!(v["listen"]["endpoints"][0], "tcp/127.0.0.1:7447");
        assert_eq!(v["mode"], "router");
        // Another role does not read the learner's file.
        assert_eq!(z.session_config(Role::Actor, 5 << 20).unwrap(), z.session_json(Role::Actor, 5 << 20));
    }

    #[test]
    fn zenoh_file_errors_name_the_file_the_key_and_the_fix() {
        let (_dir, z) = with_file(Role::Actor, r#"{ connect: { endpoints: ["tcp/10.0.0.9:7447"] } }"#);
        let e = z.session_config(Role::Actor, 5 << 20).unwrap_err().to_string();
        assert!(
            e.contains("zenoh.json5") && e.contains("connect/endpoints") && e.contains("zenoh.actor.connect"),
            "{e}"
        );
        let (_dir, z) = with_file(Role::HostRouter, r#"{ mode: "peer" }"#);
        let e = z.session_config(Role::HostRouter, 5 << 20).unwrap_err().to_string();
        assert!(e.contains("`mode`") && e.contains("zenoh.host_router.mode"), "{e}");
        let (_dir, z) =
            with_file(Role::Learner, "{ transport: { link: { rx: { max_message_size: 1024 } } } }");
        let e = z.session_config(Role::Learner, 5 << 20).unwrap_err().to_string();
        assert!(
            e.contains("transport/link/rx/max_message_size") && e.contains("zenoh.max_message_bytes"),
            "{e}"
        );
        let (_dir, z) = with_file(Role::Learner, "{ connect: { exit_on_failure: true } }");
        let e = z.session_config(Role::Learner, 5 << 20).unwrap_err().to_string();
        assert!(e.contains("connect/exit_on_failure") && e.contains("remove it"), "{e}");
        let (_dir, z) = with_file(Role::Learner, "{ mode: \"router\", \n  listen: [oops }");
        let e = z.session_config(Role::Learner, 5 << 20).unwrap_err().to_string();
        assert!(e.contains("zenoh.json5") && e.contains("JSON5"), "{e}");
        let (_dir, z) = with_file(Role::Learner, "[1, 2]");
        let e = z.session_config(Role::Learner, 5 << 20).unwrap_err().to_string();
        assert!(e.contains("not an object"), "{e}");
        let mut z = ZenohConfig::default();
        z.learner.config_file = "/nonexistent/zenoh.json5".into();
        let e = z.session_config(Role::Learner, 5 << 20).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/zenoh.json5") && e.contains("--zenoh-config"), "{e}");
    }

    #[test]
    fn modes_are_per_role_and_an_old_single_mode_still_loads() {
        let c = Config::from_toml("[zenoh]\nmode = \"peer\"\n", Path::new("old.toml")).unwrap();
        assert_eq!((c.zenoh.learner.mode, c.zenoh.actor.mode), (ZenohMode::Peer, ZenohMode::Peer));
        assert_eq!(c.zenoh.mode, None);
        assert_eq!(
            Config::from_toml(&c.to_toml(), Path::new("resolved.toml")).unwrap(),
            c,
            "written per role"
        );
        let e = Config::from_toml("[zenoh.actor]\nmode = \"server\"\n", Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("m.toml") && e.contains("server") && e.contains("router"), "{e}");
        let e =
            Config::from_toml("[zenoh.host_router]\nconnect = []\nmode = \"client\"\n", Path::new("m.toml"))
                .unwrap_err()
                .to_string();
        assert!(e.contains("zenoh.host_router.connect") && e.contains("client needs a router"), "{e}");
        let e = Config::from_toml("[zenoh.learner]\nlisten = [\"0.0.0.0:7447\"]\n", Path::new("m.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("zenoh.learner") && e.contains("<proto>/<address>"), "{e}");
    }
}
