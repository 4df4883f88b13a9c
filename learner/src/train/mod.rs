//! `omt-learner train`: the learner process end to end, joining the pieces of this crate.
//!
//! [`Learner`] is the loop (`start`, `step`, `finish`; the type's docs list what one step does, in
//! order); [`train`] runs it to the end. Rollouts arrive and weights leave through a `Link`
//! (`link.rs`): over Zenoh a Tokio task drains the rollout inbox all the time (Zenoh closes a
//! `Block` sender's link after about 5 s of waiting) and admits each payload into a queue, while the
//! calling thread runs the loop: take up to `batch_max_rollouts` queued rollouts, update at the linearly
//! decayed learning rate (a function of frames, the real environment steps consumed), publish new weights
//! every `publish_interval_ms`, write the metrics, checkpoint every `checkpoint_every_updates` updates.
//! `--serial` runs the same loop with one in-process actor instead ([`crate::train::serial`]).
//!
//! The run folder holds `config.toml` (the resolved config), `updates.jsonl` (one line per update),
//! `episodes.jsonl` (one line per finished episode; both [`crate::train::metrics`]), the checkpoints and, at the
//! end, `summary.json`; with `eval.every_frames` also `val.jsonl`, `val/` and `best.safetensors`, the
//! evaluations during training on the val rooms ([`crate::train::val`]). SIGINT and SIGTERM end the loop after the current update with a final checkpoint,
//! as does reaching the frame or time budget, or `learner.max_nonfinite_updates` updates in a row whose
//! loss or gradient norm was not finite (each skipped, nothing applied; the run then exits with an error
//! after its final checkpoint and summary). `--local-actors N` spawns and supervises N `omt-actor`
//! processes (`supervisor.rs`).

pub mod a3c;
pub mod accounting;
pub mod batcher;
pub mod broadcast;
pub mod checkpoint;
pub mod flow;
pub mod identity;
mod link;
pub mod liveness;
pub mod lock;
pub mod metrics;
pub mod net;
pub mod replay;
pub mod rmsprop;
pub mod schedule;
pub mod serial;
mod supervisor;
pub mod tb;
pub mod update;
pub mod val;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use omt_actor::link::{serial_pair, SerialLink};
use omt_common::config::Config;
use omt_common::model::{Model, ModelKind};
use omt_common::objects::OBJECT_NAMES;
use omt_common::wire::{check_run_id, Codec, Limits, ModelFit, Rollout, RunSizes, Weights};
use tch::Device;

use crate::train::accounting::{ActorTotals, Counters};
use crate::train::batcher::build;
#[cfg(test)]
use crate::train::batcher::Batch;
use crate::train::broadcast::{publish_interval, PublisherStats};
use crate::train::checkpoint::{Checkpoint, Meta};
use crate::train::link::{lock, Link, Queued, SerialEnd, Shared, ZenohLink};
use crate::train::liveness::{Silence, Watch};
use crate::train::metrics::{EpisodeLine, Lines, UpdateLine};
use crate::train::replay::Recorder;
use crate::train::rmsprop::RmsProp;
use crate::train::schedule::learning_rate;
use crate::train::update::{trainable, update, UpdateError, UpdateStats};

/// What `omt-learner train` was asked to do (its command line).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct TrainArgs {
    /// The run's config file (TOML; config/default.toml lists every field).
    #[arg(long)]
    pub config: PathBuf,
    /// Spawn and supervise this many `omt-actor` processes on this machine.
    #[arg(long, default_value_t = 0)]
    pub local_actors: usize,
    /// Continue from the latest checkpoint of --run-dir (default: the newest run of this preset, model
    /// and seed under run.dir).
    #[arg(long)]
    pub resume: bool,
    /// With --resume: go on with a config that differs from the one the run was trained with (refused
    /// otherwise; the differences are logged and the run's config.toml replaced).
    #[arg(long)]
    pub allow_config_change: bool,
    /// The run folder (default: a new `{preset}__{model}__{seed}__{unix time}` under run.dir).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Stop after this many frames (environment steps) in this invocation (the run's a3c.total_frames
    /// still bounds).
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub max_seconds: Option<f64>,
    /// Zenoh listen endpoint instead of zenoh.learner.listen, for example tcp/0.0.0.0:7447 (repeatable);
    /// port 0 picks a free port.
    #[arg(long)]
    pub listen: Vec<String>,
    /// A Zenoh config file (JSON5: TLS certificates, access control) under omt's settings instead of
    /// `zenoh.learner.config_file` (docs/cluster.md).
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// Wait for actors for ever: no error after `learner.no_actor_exit_s` without a live actor (the
    /// warning after `learner.no_actor_warn_s` stays).
    #[arg(long)]
    pub wait_for_actors: bool,
    /// Listen on a non-loopback address without TLS client certificates (anyone who reaches the port
    /// can then publish rollouts and weights and read the model); refused without this flag.
    #[arg(long)]
    pub insecure: bool,
    /// libtorch CPU threads of the learner (one is fastest on a small shared machine).
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Benchmarking: accept and count rollouts without updating (the weights never change), to measure
    /// what the actors and the transport deliver alone.
    #[arg(long)]
    pub consume_only: bool,
    /// Benchmarking: write the batches the learner trains on (their rollout payloads, in order) to this
    /// file, for `omt-learner replay`.
    #[arg(long)]
    pub record_rollouts: Option<PathBuf>,
    /// Stop recording after this many MB.
    #[arg(long, default_value_t = 256)]
    pub record_max_mb: u64,
    /// Record only batches trained at least this many seconds after the start (a benchmark's steady
    /// state).
    #[arg(long, default_value_t = 0.0)]
    pub record_after_s: f64,
    /// Serial mode, for tests and debugging: one actor and the learner step in turn in this process,
    /// without Zenoh (the same code paths, `train::serial`; slower than separate processes).
    #[arg(long)]
    pub serial: bool,
}

/// What a finished `train` reports (also written to `summary.json`).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// The run folder.
    pub run_dir: PathBuf,
    /// The run id of the Zenoh keys.
    pub run_id: String,
    /// This learner incarnation's epoch.
    pub epoch: u64,
    /// Frames of the run when this invocation started (non-zero after `--resume`).
    pub start_frames: u64,
    /// Frames of the run at the end.
    pub frames: u64,
    /// Updates of the run when this invocation started.
    pub start_updates: u64,
    /// Updates of the run at the end.
    pub updates: u64,
    /// Last weight version published.
    pub weights_version: u64,
    /// Wall time of this invocation, seconds.
    pub elapsed_s: f64,
    /// Frames per second of this invocation.
    pub fps: f64,
    /// Updates per second of this invocation.
    pub updates_per_s: f64,
    /// Accepted rollouts dropped from the queue because they aged past the policy-lag limit there (the
    /// run's, as `counters.dropped_in_queue`).
    pub dropped_in_queue: u64,
    /// Local actor restarts after a crash.
    pub actor_restarts: u64,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// The accounting counters of this invocation's inbox (plus the resumed run's).
    pub counters: Counters,
    /// The evaluations during training (`eval.every_frames`), when on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val: Option<val::ValTotals>,
    /// Where the update loop's time went.
    #[serde(default)]
    pub loop_s: LoopTimes,
    /// Seconds the publisher thread spent encoding and sending weights (beside the loop).
    #[serde(default)]
    pub publish_thread_s: f64,
    /// Weight versions replaced by a newer one before the publisher thread sent them.
    #[serde(default)]
    pub weights_superseded: u64,
    /// Why the loop ended.
    #[serde(default)]
    pub stop_reason: Option<StopReason>,
    /// What failed, when the run ended for a failure (`link_failed`).
    #[serde(default)]
    pub failure: Option<String>,
    /// The end-to-end accounting identity of the counters, and whether it holds.
    #[serde(default)]
    pub accounting: Accounting,
    /// The sending side: what the actors' heartbeats said they published and lost (over Zenoh; zeros in
    /// serial mode, whose one actor logs its own).
    #[serde(default)]
    pub actors: ActorTotals,
    /// The times without a live actor (over Zenoh; `None` in serial mode, whose actor is in-process).
    #[serde(default)]
    pub silence: Option<Silence>,
}

/// Every received payload in exactly one counter, end to end ([`Counters::identity`]).
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Accounting {
    /// Whether both equalities of the identity hold.
    pub balanced: bool,
    /// The identity with the run's numbers: `received = accepted + rejected + dropped_stale +
    /// dropped_future; accepted = trained + skipped_rollouts + dropped_in_queue + dropped_overflow +
    /// abandoned + queued`.
    pub identity: String,
}

/// Where the update loop's wall time went, in seconds since this invocation started: waiting for
/// rollouts, building the padded batch, the update (forward, backward, RMSprop), handing weights to the
/// publisher (the copy out of the model), writing metrics lines, checkpoints, and the rest (heartbeats,
/// actor supervision).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoopTimes {
    /// Waiting for rollouts (an empty queue).
    pub wait: f64,
    /// Building the padded batch tensors.
    pub build: f64,
    /// Forward, backward and the RMSprop step.
    pub update: f64,
    /// Copying the weights out of the model for the publisher thread.
    pub publish: f64,
    /// Metrics lines (updates.jsonl, episodes.jsonl) and the progress bar.
    pub write: f64,
    /// Checkpoints.
    pub checkpoint: f64,
    /// Heartbeats, actor supervision.
    pub other: f64,
}

impl LoopTimes {
    /// The parts by name, in the log's order.
    fn parts(&self) -> [(&'static str, f64); 7] {
        [
            ("update", self.update),
            ("build", self.build),
            ("wait", self.wait),
            ("publish", self.publish),
            ("write", self.write),
            ("checkpoint", self.checkpoint),
            ("other", self.other),
        ]
    }

    /// Total seconds accounted for.
    pub fn total(&self) -> f64 {
        self.parts().iter().map(|(_, v)| v).sum()
    }

    /// One line of shares, for the log: "update 81 %, wait 9 %, ...".
    pub fn shares(&self) -> String {
        let t = self.total().max(1e-9);
        self.parts().iter().map(|(k, v)| format!("{k} {:.1} %", 100.0 * v / t)).collect::<Vec<_>>().join(", ")
    }
}

/// Seconds since `mark`, which moves to now.
fn lap(mark: &mut Instant) -> f64 {
    let now = Instant::now();
    let secs = now.duration_since(*mark).as_secs_f64();
    *mark = now;
    secs
}

fn unix_secs() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs())
}

/// Replaces a `:0` port by a free one on the same host (the OS picks it, then the listener releases it).
fn resolve_port(endpoint: &str) -> Result<String> {
    let Some((proto, hostport)) = endpoint.split_once('/') else { return Ok(endpoint.to_owned()) };
    if !["tcp", "tls"].contains(&proto) {
        return Ok(endpoint.to_owned());
    }
    let Some(host) = hostport.strip_suffix(":0") else { return Ok(endpoint.to_owned()) };
    let listener = std::net::TcpListener::bind(format!("{host}:0"))
        .with_context(|| format!("finding a free port for listen endpoint {endpoint}"))?;
    let port = listener.local_addr().context("reading the free port")?.port();
    Ok(format!("{proto}/{host}:{port}"))
}

/// The run folder: the given one, the newest of this preset, model and seed under `run.dir` on
/// `--resume`, or a new one.
fn run_folder(config: &Config, args: &TrainArgs) -> Result<PathBuf> {
    if let Some(dir) = &args.run_dir {
        return Ok(dir.clone());
    }
    let prefix = format!("{}__{}__{}__", config.preset.name(), config.model.kind.name(), config.run.seed);
    if args.resume {
        let mut found: Vec<PathBuf> = std::fs::read_dir(&config.run.dir)
            .with_context(|| format!("--resume: reading run folder {}", config.run.dir.display()))?
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        found.sort();
        return found.pop().with_context(|| {
            format!("--resume: no run {prefix}* under {} (fix: pass --run-dir)", config.run.dir.display())
        });
    }
    Ok(config.run.dir.join(format!("{prefix}{}", unix_secs())))
}

/// The learner's network for `config`, on `learner.device`, seeded by `run.seed`, with the feature size
/// and scene seed of the first training room's dataset. Returns it with its feature size and device.
pub(crate) fn learner_model(config: &Config) -> Result<(Model, usize, Device)> {
    let rooms = config.room_names();
    // The check every actor applies too: every training room of the first one's build key.
    let key = omt_sim::dataset::training_key(&config.env.dataset_dir, &rooms).with_context(|| {
        format!(
            "reading the training rooms' headers in {} (fix: build the rooms with `omt-sim build --scenes ... --out {}`)",
            config.env.dataset_dir.display(),
            config.env.dataset_dir.display()
        )
    })?;
    let dev = config.learner.device.resolve().context("learner.device")?;
    omt_common::device::log_device("learner", dev, true);
    tch::manual_seed(config.run.seed as i64);
    let mut model =
        omt_sim::relations::build_model(&config.model, key.feature_dim as i64, dev, key.scene_seed)?;
    // The update's number format; the variables, their gradients and RMSprop's state stay f32.
    model.set_precision(config.learner.precision);
    if config.model.feature_norm {
        let (mean, std) = training_feature_statistics(config, &rooms, key.feature_dim)?;
        model.set_feature_norm(&mean, &std)?;
    }
    Ok((model, key.feature_dim, dev))
}

/// Per-dimension mean and standard deviation of the scene features of every state of the training
/// `rooms`, for `model.feature_norm` (a resumed run takes the checkpoint's instead).
fn training_feature_statistics(
    config: &Config,
    rooms: &[String],
    dim: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let mut rows: Vec<f32> = Vec::new();
    for room in rooms {
        let path = omt_sim::dataset::room_path(&config.env.dataset_dir, room);
        let data = omt_sim::dataset::RoomData::load(&path, None)
            .with_context(|| format!("reading {} for model.feature_norm", path.display()))?;
        if data.feature_dim() != dim {
            bail!(
                "{} has {}-d features, {} has {dim}-d (fix: build every room with the same encoder)",
                path.display(),
                data.feature_dim(),
                rooms[0]
            );
        }
        let start = rows.len();
        rows.resize(start + data.num_states() * dim, 0.0);
        for (i, out) in rows[start..].chunks_exact_mut(dim).enumerate() {
            data.feature_into(i, out);
        }
    }
    Ok(omt_common::model::feature_statistics(rows.chunks_exact(dim), dim))
}

/// The recurrent state shape `[layers, _, hidden]` the batcher wants, for baseline-lstm only.
pub(crate) fn lstm_shape(config: &Config) -> Option<[i64; 3]> {
    (config.model.kind == ModelKind::BaselineLstm).then_some([
        config.model.lstm_layers as i64,
        1,
        config.model.lstm_hidden as i64,
    ])
}

/// Why [`Learner::step`] ended the loop.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// SIGINT or SIGTERM (or the caller's stop flag).
    Signal,
    /// The frame budget: `--max-frames`, or `a3c.total_frames`.
    Frames,
    /// `--max-seconds`.
    Seconds,
    /// `learner.max_nonfinite_updates` updates in a row were skipped for a non-finite loss or gradient
    /// norm: the run diverged or its input is poisoned. `train` returns an error after the final
    /// checkpoint (of the last finite weights) and the summary.
    NonFinite,
    /// A part that runs beside the loop ended (the rollout inbox task, the weights publisher thread):
    /// the run cannot go on. `train` returns an error after the final checkpoint and the summary.
    LinkFailed,
    /// No actor was heard from for `learner.no_actor_exit_s` (`crate::train::liveness`): every actor
    /// crashed or none was started. `train` returns an error after the final checkpoint and the summary.
    NoActors,
}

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

/// The run a learner works in: what it was asked, its config, folder and identity.
struct Run {
    args: TrainArgs,
    config: Config,
    dir: PathBuf,
    id: String,
    /// The resolved config as `config.toml` holds it (and every checkpoint).
    resolved: String,
    /// This learner incarnation.
    epoch: u64,
    /// The run folder's lock, held while the learner runs.
    _lock: lock::RunLock,
}

/// The network being trained, its optimizer, and what the batcher needs to feed it.
struct Trainee {
    model: Model,
    opt: RmsProp,
    feature_dim: usize,
    dev: Device,
    /// False under `--consume-only` and for models without trainable weights.
    learns: bool,
    context: usize,
    lstm_shape: Option<[i64; 3]>,
}

/// Where the run stands.
struct Progress {
    frames: u64,
    updates: u64,
    /// The last weight version published.
    version: u64,
    lr: f64,
    start_frames: u64,
    start_updates: u64,
    end_frames: u64,
    /// Where the metrics files ended at the checkpoint resumed from.
    metrics_at: Option<checkpoint::MetricsAt>,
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

/// Everything a learner starts from before its transport: the run, the model (resumed on `--resume`),
/// the shared queue, the recorder, the codec of the run.
struct Setup {
    run: Run,
    net: Trainee,
    at: Progress,
    shared: Arc<Shared>,
    recorder: Option<Recorder>,
    codec: Codec,
}

/// Loads the config of `args` and prepares the run folder: `--listen` and free ports (Zenoh only), the run
/// id, the resolved config written out.
fn open_run(args: &TrainArgs) -> Result<Run> {
    let mut config = Config::load(&args.config)?;
    if !args.serial {
        if !args.listen.is_empty() {
            config.zenoh.learner.listen = args.listen.clone();
        }
        config.zenoh.learner.listen =
            config.zenoh.learner.listen.iter().map(|e| resolve_port(e)).collect::<Result<_>>()?;
        if let Some(file) = &args.zenoh_config {
            config.zenoh.learner.config_file = file.clone();
        }
        net::check_listen_security(&config.zenoh, args.insecure)?;
    }
    let dir = run_folder(&config, args)?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating run folder {}", dir.display()))?;
    let lock = lock::RunLock::acquire(&dir)?;
    if config.run.id.is_empty() {
        config.run.id = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    }
    check_run_id(&config.run.id).map_err(|e| anyhow::anyhow!("{e} (fix: set run.id in the config)"))?;
    let id = config.run.id.clone();
    tch::set_num_threads(args.threads.max(1) as i32);
    let resolved = config.to_toml();
    tracing::info!("run {id} in {}; resolved config:\n{resolved}", dir.display());
    // A resumed run's config is written once it was compared with its checkpoint's (`open_trainee`).
    if !args.resume {
        write_config(&dir, &resolved)?;
    }
    // One incarnation of the learner; nanoseconds so that a quick restart still gets a new one.
    let epoch = SystemTime::now().duration_since(UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64);
    Ok(Run { args: args.clone(), config, dir, id, resolved, epoch, _lock: lock })
}

/// Writes the run's `config.toml` atomically (a crash leaves the old one or the new one, never half).
fn write_config(dir: &Path, resolved: &str) -> Result<()> {
    omt_sim::dataset::write_atomically(&dir.join("config.toml"), resolved.as_bytes())
        .with_context(|| format!("writing the resolved config into {}", dir.display()))
}

/// The fields of the resolved config `new` that differ from the run's config `old` (both TOML, as
/// [`Config::to_toml`] writes them), as `field: old -> new`, leaving out `[zenoh]` (endpoints and ports
/// may change from one invocation to the next).
pub(crate) fn config_changes(old: &str, new: &str) -> Result<Vec<String>> {
    fn flatten(t: &toml::Table, prefix: &str, out: &mut std::collections::BTreeMap<String, toml::Value>) {
        for (k, v) in t {
            let name = format!("{prefix}{k}");
            match v {
                toml::Value::Table(sub) => flatten(sub, &format!("{name}."), out),
                v => {
                    out.insert(name, v.clone());
                }
            }
        }
    }
    // Through `Config` first, so that a field added since the checkpoint was written (absent there) is
    // compared at its default, not reported as a change.
    let old = Config::from_toml(old, Path::new("the checkpoint's config"))
        .map_or_else(|_| old.to_owned(), |c| c.to_toml());
    let old: toml::Table = toml::from_str(&old).context("reading the config the run was trained with")?;
    let new: toml::Table = toml::from_str(new).context("reading the resolved config")?;
    let (mut a, mut b) = Default::default();
    flatten(&old, "", &mut a);
    flatten(&new, "", &mut b);
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    let show = |v: Option<&toml::Value>| v.map_or("(none)".to_owned(), |v| v.to_string());
    Ok(keys
        .into_iter()
        .filter(|k| !k.starts_with("zenoh."))
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| format!("{k}: {} -> {}", show(a.get(k)), show(b.get(k))))
        .collect())
}

/// Refuses to resume `run` with a config that differs from `trained_with` (the checkpoint's, else the
/// run folder's `config.toml`) unless `--allow-config-change`; then writes the run's `config.toml`.
fn check_resumed_config(run: &Run, trained_with: &str) -> Result<()> {
    let old = if trained_with.is_empty() {
        std::fs::read_to_string(run.dir.join("config.toml")).unwrap_or_default()
    } else {
        trained_with.to_owned()
    };
    if !old.is_empty() {
        let changes = config_changes(&old, &run.resolved)?;
        if !changes.is_empty() && !run.args.allow_config_change {
            bail!(
                "--resume: the config differs from the one run {} was trained with: {} (fix: resume with the run's \
                 own config, {}, or pass --allow-config-change to go on with this one)",
                run.dir.display(),
                changes.join(", "),
                run.dir.join("config.toml").display()
            );
        }
        if !changes.is_empty() {
            tracing::warn!("--allow-config-change: the resumed run goes on with {}", changes.join(", "));
        }
    }
    write_config(&run.dir, &run.resolved)
}

/// The model and optimizer of `run`, restored from its latest checkpoint on `--resume`, with the progress
/// and counters they continue from and the epoch of the learner that wrote the checkpoint (0 without).
fn open_trainee(run: &Run) -> Result<(Trainee, Progress, Counters, u64)> {
    let config = &run.config;
    let (mut model, feature_dim, dev) = learner_model(config)?;
    let params = trainable(&model);
    let learns = !params.is_empty() && !run.args.consume_only;
    let mut opt = RmsProp::new(params, config.optim.alpha, config.optim.eps);
    let (mut frames, mut updates, mut version, mut counters) = (0u64, 0u64, 0u64, Counters::default());
    let mut resumed_epoch = 0;
    let mut metrics_at = None;
    if run.args.resume {
        let (path, ckpt) = checkpoint::latest_good(&run.dir)?.with_context(|| {
            format!("--resume: no checkpoint in {} (fix: start without --resume)", run.dir.display())
        })?;
        check_resumed_config(run, &ckpt.meta.config_toml)?;
        metrics_at = ckpt.meta.metrics;
        ckpt.restore(&path, model.var_store_mut(), &mut opt)?;
        model.weights_changed();
        frames = ckpt.meta.frames;
        updates = ckpt.meta.updates;
        version = ckpt.meta.weights_version;
        counters = ckpt.meta.counters.clone().resumed();
        resumed_epoch = ckpt.meta.epoch;
        tracing::info!("resumed from {}: {frames} frames, {updates} updates", path.display());
    }
    let end_frames =
        run.args.max_frames.map_or(config.a3c.total_frames, |m| (frames + m).min(config.a3c.total_frames));
    let lr = learning_rate(config.optim.lr, frames, config.a3c.total_frames, config.optim.lr_decay);
    let at = Progress {
        frames,
        updates,
        version,
        lr,
        start_frames: frames,
        start_updates: updates,
        end_frames,
        metrics_at,
    };
    let net = Trainee {
        context: model.context_len(),
        lstm_shape: lstm_shape(config),
        model,
        opt,
        feature_dim,
        dev,
        learns,
    };
    Ok((net, at, counters, resumed_epoch))
}

/// What a rollout must be to fit `net`'s model: its feature width, memory prefix and recurrent state.
fn model_fit(net: &Trainee) -> ModelFit {
    ModelFit {
        feature_dim: net.feature_dim,
        context: net.context,
        recurrent: net.lstm_shape.map(|[layers, _, hidden]| vec![2, layers as u32, hidden as u32]),
    }
}

fn setup(args: &TrainArgs) -> Result<Setup> {
    let mut run = open_run(args)?;
    let (net, at, counters, resumed_epoch) = open_trainee(&run)?;
    // Epochs only move up (actors fence lower ones off): above the resumed learner's even when this
    // host's clock is behind the one that wrote the checkpoint. The actors' environment seed takes the
    // epoch, so serial mode, which has no wire to fence, counts its epochs instead of reading the clock:
    // a serial run of one seed sees the same episodes every time, and a resumed one new episodes.
    run.epoch = if args.serial {
        resumed_epoch.saturating_add(1)
    } else {
        run.epoch.max(resumed_epoch.saturating_add(1))
    };
    // The wire limits of this run: rollouts of its max_t, prefixes, features and recurrent state, and
    // weights of its model, each kind with its own byte limit.
    let sizes = RunSizes::of_model(&net.model, run.config.a3c.max_t);
    let limits = Limits::of_run(&sizes, run.config.zenoh.max_message_bytes)
        .map_err(|e| anyhow::anyhow!("the wire limits of run {}: {e}", run.id))?;
    let codec = Codec::new(&run.id, limits)?;
    let queue = (run.config.learner.max_backlog_rollouts, run.config.learner.max_queue_rollouts);
    let shared = Arc::new(Shared::new(counters, (run.epoch, at.version), at.frames, queue, model_fit(&net)));
    let recorder = args
        .record_rollouts
        .as_deref()
        .map(|p| Recorder::create(p, &run.id, args.record_max_mb.saturating_mul(1 << 20)))
        .transpose()?;
    Ok(Setup { run, net, at, shared, recorder, codec })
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
    tb: crate::train::tb::TbWriter,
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
        let tb = crate::train::tb::TbWriter::create(&run.dir.join(crate::train::tb::TB_DIR))?;
        let bar = crate::eval::terminal_bar(
            at.end_frames,
            "{elapsed_precise} [{wide_bar}] {pos}/{len} frames {per_sec} ETA {eta} {msg}",
        );
        bar.set_position(at.frames);
        // The weight traffic budget: the size of one version.
        let weight_bytes = net.model.var_store().variables().values().map(|t| t.numel() * 4).sum();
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

fn log_summary(summary: &Summary, publisher: &PublisherStats) {
    tracing::info!(
        "update loop: {}; publisher thread busy {:.1} s ({} versions sent, {} superseded)",
        summary.loop_s.shares(),
        summary.publish_thread_s,
        publisher.published,
        summary.weights_superseded
    );
    let a = &summary.actors;
    if a.processes > 0 {
        tracing::info!(
            "actors (as of their last heartbeats): {} process(es) published {} rollouts, lost {} (received {})",
            a.processes,
            a.published,
            a.lost,
            summary.counters.received
        );
    }
    tracing::info!(
        "done: {} frames ({:.0} frames/s), {} updates ({:.1}/s), weights v{}, checkpoint {:?}",
        summary.frames,
        summary.fps,
        summary.updates,
        summary.updates_per_s,
        summary.weights_version,
        summary.checkpoint
    );
}

/// Runs `omt-learner train`: the Zenoh learner, or serial mode with `--serial`.
pub fn train(args: &TrainArgs) -> Result<Summary> {
    if args.serial {
        return crate::train::serial::train(args);
    }
    let mut learner = Learner::start(args)?;
    while !matches!(learner.step()?, Step::Stopped(_)) {}
    failed_run_is_an_error(learner.finish()?)
}

/// The summary of a finished run, or an error when it stopped for non-finite updates or a failed part
/// (after its final checkpoint and summary were written), so that scripts see a failed run.
pub(crate) fn failed_run_is_an_error(summary: Summary) -> Result<Summary> {
    if summary.stop_reason == Some(StopReason::LinkFailed) {
        bail!(
            "the run stopped because {}; the last state is in {:?} (fix: resume it with --resume; report the log)",
            summary.failure.as_deref().unwrap_or("a part of the learner ended"),
            summary.checkpoint
        );
    }
    if summary.stop_reason == Some(StopReason::NoActors) {
        bail!(
            "the run stopped because {}; the last state is in {:?} (fix: restart the actors and resume with              --resume, or pass --wait-for-actors)",
            summary.failure.as_deref().unwrap_or("no actor was heard from"),
            summary.checkpoint
        );
    }
    if summary.stop_reason == Some(StopReason::NonFinite) {
        bail!(
            "the run stopped after learner.max_nonfinite_updates updates in a row with a non-finite loss or \
             gradient norm ({} skipped in all); the last finite state is in {:?} and the counters in summary.json \
             (fix: resume with a lower optim.lr or a3c.grad_clip, or find what the actors send)",
            summary.counters.skipped_nonfinite,
            summary.checkpoint
        );
    }
    Ok(summary)
}

#[cfg(test)]
mod reliability_tests;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn port_zero_becomes_a_free_port_and_others_stay() {
        let e = resolve_port("tcp/127.0.0.1:0").unwrap();
        let port: u16 = e.strip_prefix("tcp/127.0.0.1:").unwrap().parse().unwrap();
        assert_ne!(port, 0);
        assert_eq!(resolve_port("tcp/127.0.0.1:7447").unwrap(), "tcp/127.0.0.1:7447");
        assert_eq!(resolve_port("udp/127.0.0.1:0").unwrap(), "udp/127.0.0.1:0");
    }

    #[test]
    fn run_folders_are_named_by_preset_model_seed_and_resume_finds_the_newest() {
        let tmp = tempfile::tempdir().unwrap();
        let mut config = Config::preset(omt_common::config::Preset::Quick);
        config.run.dir = tmp.path().to_owned();
        config.run.seed = 3;
        let new = run_folder(&config, &TrainArgs::default()).unwrap();
        let name = new.file_name().unwrap().to_string_lossy().into_owned();
        assert!(name.starts_with("quick__omt__3__"), "{name}");
        let resume = TrainArgs { resume: true, ..TrainArgs::default() };
        assert!(run_folder(&config, &resume).is_err(), "nothing to resume yet");
        for t in ["quick__omt__3__100", "quick__omt__3__200", "quick__omt__4__300"] {
            std::fs::create_dir(tmp.path().join(t)).unwrap();
        }
        assert_eq!(run_folder(&config, &resume).unwrap(), tmp.path().join("quick__omt__3__200"));
        let given = TrainArgs { run_dir: Some("/x".into()), resume: true, ..TrainArgs::default() };
        assert_eq!(run_folder(&config, &given).unwrap(), PathBuf::from("/x"));
    }
}
