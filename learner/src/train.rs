//! `omt-learner train`: the learner process end to end, joining the pieces of this crate.
//!
//! Two threads of work, because Zenoh closes a `Block` sender's link after about 5 s of waiting: a
//! Tokio task drains the rollout inbox all the time, admitting each payload ([`Counters::admit`]: decode,
//! validate, policy-lag check) and queueing the accepted rollouts; the calling thread runs the update
//! loop: take up to `batch_max_rollouts` queued rollouts, update at the linearly decayed learning rate
//! (a function of frames, the real environment steps consumed), publish new weights every
//! `publish_interval_ms`, write the metrics, checkpoint every `checkpoint_every_updates` updates.
//!
//! The run folder holds `config.toml` (the resolved config), `updates.jsonl` (one line per update),
//! `episodes.jsonl` (one line per finished episode), the checkpoints and, at the end, `summary.json`.
//! SIGINT and SIGTERM end the loop after the current update with a final checkpoint, as does reaching
//! the frame or time budget. `--local-actors N` spawns and supervises N `omt-actor` processes.

use std::collections::VecDeque;
use std::fs::File;
use std::future::IntoFuture;
use std::io::{BufWriter, IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use omt_common::config::Config;
use omt_common::model::{Model, ModelKind};
use omt_common::objects::OBJECT_NAMES;
use omt_common::wire::{check_run_id, keys, Codec, Rollout, Sender, Stats, Weights};
use serde_json::json;
use tch::Device;

use crate::accounting::{Counters, Verdict};
use crate::batcher::build;
use crate::broadcast::{publish_interval, BackgroundPublisher, Broadcaster};
use crate::checkpoint::{self, Checkpoint, Meta};
use crate::flow::FlowControl;
use crate::net::{open_session, RolloutInbox};
use crate::replay::Recorder;
use crate::rmsprop::RmsProp;
use crate::schedule::learning_rate;
use crate::update::{trainable, update};

/// What `omt-learner train` was asked to do.
#[derive(Clone, Debug, Default)]
pub struct TrainArgs {
    /// The config file.
    pub config: PathBuf,
    /// `omt-actor` processes to spawn and supervise on this machine.
    pub local_actors: usize,
    /// Continue the run in `run_dir` (or the newest matching run under `run.dir`) from its latest
    /// checkpoint.
    pub resume: bool,
    /// The run folder; default: a new `{preset}__{model}__{seed}__{unix time}` under `run.dir`.
    pub run_dir: Option<PathBuf>,
    /// Stop after this many frames in this invocation (the run's `a3c.total_frames` still bounds).
    pub max_frames: Option<u64>,
    /// Stop after this many seconds.
    pub max_seconds: Option<f64>,
    /// Listen endpoints instead of `zenoh.learner.listen`; a port of 0 picks a free port.
    pub listen: Vec<String>,
    /// Learner libtorch threads.
    pub threads: usize,
    /// Accept, count and drop rollouts without updating (weights never change): measures what the actors
    /// and the transport deliver, for the benchmark table.
    pub consume_only: bool,
    /// Write the batches the loop trains on, as their rollout payloads, to this file (for `omt-learner
    /// replay`).
    pub record_rollouts: Option<PathBuf>,
    /// Stop recording after this many MB.
    pub record_max_mb: u64,
    /// Record only the batches trained this many seconds after the start (a benchmark's steady state).
    pub record_after_s: f64,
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
    /// Accepted rollouts dropped from the queue because they aged past the policy-lag limit there.
    pub dropped_in_queue: u64,
    /// Local actor restarts after a crash.
    pub actor_restarts: u64,
    /// The last checkpoint written.
    pub checkpoint: Option<PathBuf>,
    /// The accounting counters of this invocation's inbox (plus the resumed run's).
    pub counters: Counters,
    /// Where the update loop's time went.
    #[serde(default)]
    pub loop_s: LoopTimes,
    /// Seconds the publisher thread spent encoding and sending weights (beside the loop).
    #[serde(default)]
    pub publish_thread_s: f64,
    /// Weight versions replaced by a newer one before the publisher thread sent them.
    #[serde(default)]
    pub weights_superseded: u64,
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
    fn json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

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
    let Some(hostport) = endpoint.strip_prefix("tcp/") else { return Ok(endpoint.to_owned()) };
    let Some(host) = hostport.strip_suffix(":0") else { return Ok(endpoint.to_owned()) };
    let listener = std::net::TcpListener::bind(format!("{host}:0"))
        .with_context(|| format!("finding a free port for listen endpoint {endpoint}"))?;
    let port = listener.local_addr().context("reading the free port")?.port();
    Ok(format!("tcp/{host}:{port}"))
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
    let rooms = omt_actor_rooms(config);
    let first = rooms.first().context("no training rooms in env.rooms")?;
    let meta_path = omt_sim::dataset::room_path(&config.env.dataset_dir, first);
    let key = omt_sim::dataset::read_meta(&meta_path)
        .with_context(|| {
            format!(
                "reading {} (fix: build the rooms with `omt-sim build --scenes ... --out {}`)",
                meta_path.display(),
                config.env.dataset_dir.display()
            )
        })?
        .key;
    let dev = device(&config.learner.device)?;
    tch::manual_seed(config.run.seed as i64);
    let model = omt_sim::relations::build_model(&config.model, key.feature_dim as i64, dev, key.scene_seed)?;
    Ok((model, key.feature_dim, dev))
}

/// The recurrent state shape `[layers, _, hidden]` the batcher wants, for baseline-lstm only.
pub(crate) fn lstm_shape(config: &Config) -> Option<[i64; 3]> {
    (config.model.kind == ModelKind::BaselineLstm).then_some([
        config.model.lstm_layers as i64,
        1,
        config.model.lstm_hidden as i64,
    ])
}

fn device(name: &str) -> Result<Device> {
    Ok(match name {
        "cpu" => Device::Cpu,
        "cuda" if tch::Cuda::is_available() => Device::Cuda(0),
        "cuda" => {
            bail!("learner.device = \"cuda\" but libtorch sees no CUDA device (fix: use \"auto\" or \"cpu\")")
        }
        _ => Device::cuda_if_available(),
    })
}

/// State shared by the inbox task and the update loop.
struct Shared {
    counters: Mutex<Counters>,
    /// Accepted rollouts, with their payload when the run records its batches.
    queue: Mutex<VecDeque<(Rollout, Option<Vec<u8>>)>>,
    ready: Condvar,
    version: AtomicU64,
    /// Frames consumed, for heartbeats sent from the inbox task.
    frames: AtomicU64,
    flow: FlowControl,
    started: Instant,
}

impl Shared {
    /// The learner's heartbeat now, with the flow-control flag.
    fn heartbeat(&self) -> Stats {
        let (episodes, rollouts) = {
            let c = lock(&self.counters);
            (c.episodes, c.accepted)
        };
        Stats {
            sender: Sender::Learner,
            policy_version: self.version.load(Ordering::SeqCst),
            frames: self.frames.load(Ordering::SeqCst),
            episodes,
            rollouts,
            uptime_s: self.started.elapsed().as_secs_f64(),
            backlog: lock(&self.queue).len() as u64,
            pause: self.flow.paused(),
        }
    }
}

/// Publishes `stats`; a failure is only logged (heartbeats are periodic, the next one follows).
async fn send_heartbeat(publisher: &zenoh::pubsub::Publisher<'static>, codec: &Codec, stats: &Stats) {
    match codec.encode(stats) {
        Ok(bytes) => {
            if let Err(e) = publisher.put(bytes).await {
                tracing::debug!("publishing the learner heartbeat: {e}");
            }
        }
        Err(e) => tracing::warn!("encoding the learner heartbeat: {e}"),
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // A panic elsewhere leaves the data as it was; the counters stay usable.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Supervises local `omt-actor` children: restarts a crashed one with exponential backoff.
struct Actors {
    children: Vec<Option<Child>>,
    command: Vec<String>,
    exe: PathBuf,
    backoff: Vec<(Duration, Option<Instant>)>,
    started: Vec<Instant>,
    restarts: u64,
}

impl Actors {
    fn spawn_one(&self, id: usize) -> Result<Child> {
        Command::new(&self.exe)
            .args(&self.command)
            .args(["--actor-id", &id.to_string()])
            .stdin(Stdio::null())
            .spawn()
            .with_context(|| {
                format!("starting {} (fix: build it with `cargo build --release --bins`)", self.exe.display())
            })
    }

    fn start(n: usize, command: Vec<String>) -> Result<Actors> {
        let exe = std::env::current_exe().context("locating this executable")?.with_file_name("omt-actor");
        if !exe.exists() {
            bail!("--local-actors needs {} (fix: `cargo build --release --bins`)", exe.display());
        }
        let mut a = Actors {
            children: Vec::new(),
            command,
            exe,
            backoff: Vec::new(),
            started: Vec::new(),
            restarts: 0,
        };
        for id in 0..n {
            let child = a.spawn_one(id)?;
            a.children.push(Some(child));
            a.backoff.push((Duration::from_secs(1), None));
            a.started.push(Instant::now());
        }
        Ok(a)
    }

    /// Restarts actors that exited; call often.
    fn supervise(&mut self) {
        for id in 0..self.children.len() {
            if let Some(child) = &mut self.children[id] {
                if let Ok(Some(status)) = child.try_wait() {
                    // An actor that ran a while before it crashed starts over with a short wait.
                    let wait = if self.started[id].elapsed() > Duration::from_secs(60) {
                        Duration::from_secs(1)
                    } else {
                        self.backoff[id].0
                    };
                    tracing::warn!("local actor {id} exited ({status}); restarting in {wait:?}");
                    self.children[id] = None;
                    self.backoff[id] = (wait, Some(Instant::now() + wait));
                }
            } else if let (wait, Some(at)) = self.backoff[id] {
                if Instant::now() >= at {
                    match self.spawn_one(id) {
                        Ok(c) => {
                            self.restarts += 1;
                            tracing::info!("local actor {id} restarted ({} restarts so far)", self.restarts);
                            self.children[id] = Some(c);
                            self.started[id] = Instant::now();
                        }
                        Err(e) => tracing::warn!("restarting local actor {id}: {e:#}"),
                    }
                    self.backoff[id] = ((wait * 2).min(Duration::from_secs(60)), None);
                    if self.children[id].is_none() {
                        self.backoff[id].1 = Some(Instant::now() + self.backoff[id].0);
                    }
                }
            }
        }
    }

    fn kill_all(&mut self) {
        for child in self.children.iter_mut().flatten() {
            // Actors keep no state worth saving; a kill is enough.
            let _ = child.kill();
            let _ = child.wait();
        }
        self.children.clear();
    }
}

impl Drop for Actors {
    fn drop(&mut self) {
        self.kill_all();
    }
}

/// JSON-lines writer that flushes each line, so a reader (or a crash) sees whole lines only.
struct Lines(BufWriter<File>);

impl Lines {
    fn open(path: &Path) -> Result<Lines> {
        let f = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| {
            format!("opening {} (fix: check that the run folder is writable)", path.display())
        })?;
        Ok(Lines(BufWriter::new(f)))
    }

    fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        writeln!(self.0, "{value}").and_then(|_| self.0.flush()).context("writing metrics")
    }
}

/// Runs `omt-learner train`.
pub fn train(args: &TrainArgs) -> Result<Summary> {
    let mut config = Config::load(&args.config)?;
    if !args.listen.is_empty() {
        config.zenoh.learner.listen = args.listen.clone();
    }
    config.zenoh.learner.listen =
        config.zenoh.learner.listen.iter().map(|e| resolve_port(e)).collect::<Result<_>>()?;
    let run_dir = run_folder(&config, args)?;
    std::fs::create_dir_all(&run_dir)
        .with_context(|| format!("creating run folder {}", run_dir.display()))?;
    if config.run.id.is_empty() {
        config.run.id = run_dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    }
    check_run_id(&config.run.id).map_err(|e| anyhow::anyhow!("{e} (fix: set run.id in the config)"))?;
    let run_id = config.run.id.clone();
    tch::set_num_threads(args.threads.max(1) as i32);
    let resolved = config.to_toml();
    tracing::info!("run {run_id} in {}; resolved config:\n{resolved}", run_dir.display());
    std::fs::write(run_dir.join("config.toml"), &resolved)
        .with_context(|| format!("writing the resolved config into {}", run_dir.display()))?;

    let (mut model, feature_dim, dev) = learner_model(&config)?;
    let params = trainable(&model);
    let learns = !params.is_empty() && !args.consume_only;
    let mut opt = RmsProp::new(params, config.optim.alpha, config.optim.eps);

    let (mut frames, mut updates, mut version, mut counters) = (0u64, 0u64, 0u64, Counters::default());
    if args.resume {
        let path = checkpoint::latest(&run_dir)?.with_context(|| {
            format!("--resume: no checkpoint in {} (fix: start without --resume)", run_dir.display())
        })?;
        let ckpt = checkpoint::read(&path)?;
        ckpt.restore(&path, model.var_store_mut(), &mut opt)?;
        model.weights_changed();
        frames = ckpt.meta.frames;
        updates = ckpt.meta.updates;
        version = ckpt.meta.weights_version;
        counters = ckpt.meta.counters.clone();
        tracing::info!("resumed from {}: {frames} frames, {updates} updates", path.display());
    }
    let (start_frames, start_updates) = (frames, updates);
    let end_frames =
        args.max_frames.map_or(config.a3c.total_frames, |m| (frames + m).min(config.a3c.total_frames));
    // One incarnation of the learner; nanoseconds so that a quick restart still gets a new one.
    let epoch = SystemTime::now().duration_since(UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64);

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the Tokio runtime")?;
    let stop = omt_common::cli::stop_flag(&rt)?;
    let codec = Codec::new(&run_id, config.zenoh.limits()).map_err(anyhow::Error::msg)?;
    let session = rt.block_on(open_session(&config.zenoh))?;
    let broadcaster = rt.block_on(Broadcaster::declare(&session, codec.clone()))?;
    let inbox = rt.block_on(RolloutInbox::declare(&session, &run_id, 1024))?;
    let stats_key = keys::stats(&run_id);
    let stats_pub = Arc::new(
        rt.block_on(session.declare_publisher(stats_key.clone()).into_future())
            .map_err(|e| anyhow::anyhow!("declaring the publisher of {stats_key}: {e}"))?,
    );
    let mut last_stats = Instant::now();
    let stats_every = Duration::from_millis(config.learner.heartbeat_interval_ms);
    let shared = Arc::new(Shared {
        counters: Mutex::new(counters),
        queue: Mutex::new(VecDeque::new()),
        ready: Condvar::new(),
        version: AtomicU64::new(version),
        frames: AtomicU64::new(frames),
        flow: FlowControl::new(config.learner.max_backlog_rollouts),
        started: Instant::now(),
    });
    let mut recorder = args
        .record_rollouts
        .as_deref()
        .map(|p| Recorder::create(p, &run_id, args.record_max_mb.saturating_mul(1 << 20)))
        .transpose()?;
    let recording = recorder.is_some();
    let drain = {
        let shared = shared.clone();
        let codec = codec.clone();
        let stats_pub = stats_pub.clone();
        let max_lag = config.a3c.max_policy_lag;
        rt.spawn(async move {
            while let Some(payload) = inbox.recv().await {
                let current = (epoch, shared.version.load(Ordering::SeqCst));
                let verdict = lock(&shared.counters).admit(&codec, &payload, current, max_lag);
                if let Verdict::Accepted(r) = verdict {
                    let backlog = {
                        let mut q = lock(&shared.queue);
                        q.push_back((*r, recording.then_some(payload)));
                        q.len()
                    };
                    shared.ready.notify_one();
                    // The pause starts here, the moment the backlog reaches the limit: waiting for the
                    // next periodic heartbeat would let the actors overshoot by an interval's rollouts.
                    if shared.flow.observe(backlog).is_some() {
                        send_heartbeat(&stats_pub, &codec, &shared.heartbeat()).await;
                    }
                }
            }
        })
    };
    // Encoding and sending run on the publisher's thread; the loop only copies the weights out.
    let publisher = {
        let shared = shared.clone();
        BackgroundPublisher::start(broadcaster, rt.handle().clone(), move |_, _| {
            lock(&shared.counters).weights_published += 1;
        })
        .context("starting the weights publisher thread")?
    };
    let publish = |version: u64, model: &Model| -> Result<()> {
        let w = Weights::from_var_store(epoch, version, model.var_store())?;
        shared.version.store(version, Ordering::SeqCst);
        publisher.offer(w);
        Ok(())
    };
    publish(version, &model)?;
    // The first version is out (and served to queries) before any local actor starts.
    if !publisher.flush(Duration::from_secs(30)) {
        bail!("publishing the first weights took over 30 s");
    }
    let listen = config.zenoh.learner.listen.clone();
    tracing::info!(
        "learner listening on {listen:?}, run id {run_id}, epoch {epoch}, weights version {version}"
    );

    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    if args.local_actors * config.actor.threads.max(1) > cores {
        tracing::warn!(
            "{} local actors of {} thread(s) each oversubscribe this machine's {cores} cores beside the learner: \
             they crowd each other and the learner (docs/training.md). For more environments raise \
             actor.envs instead",
            args.local_actors,
            config.actor.threads.max(1)
        );
    }
    let mut actors = if args.local_actors > 0 {
        let mut command =
            vec!["--config".to_owned(), args.config.display().to_string(), "--run-id".into(), run_id.clone()];
        for e in &listen {
            command.extend(["--connect".to_owned(), e.replace("0.0.0.0", "127.0.0.1")]);
        }
        Some(Actors::start(args.local_actors, command)?)
    } else {
        None
    };

    let mut update_lines = Lines::open(&run_dir.join("updates.jsonl"))?;
    let mut episode_lines = Lines::open(&run_dir.join("episodes.jsonl"))?;
    let bar = if std::io::stderr().is_terminal() {
        let bar = ProgressBar::new(end_frames);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{wide_bar}] {pos}/{len} frames {per_sec} ETA {eta} {msg}",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_position(frames);
        bar
    } else {
        ProgressBar::hidden()
    };
    let ctx = model.context_len();
    let lstm_shape = lstm_shape(&config);
    let started = Instant::now();
    let mut last_publish = Instant::now();
    let mut last_log = Instant::now();
    let publish_every = Duration::from_millis(config.learner.publish_interval_ms);
    // The weight traffic budget: actors seen in the last 5 s, and the size of one version.
    let weight_bytes: usize = model.var_store().variables().values().map(|t| t.numel() * 4).sum();
    let mut seen: std::collections::HashMap<u32, Instant> = std::collections::HashMap::new();
    let mut dropped_in_queue = 0u64;
    let max_lag = config.a3c.max_policy_lag;

    let write_checkpoint =
        |model: &Model, opt: &RmsProp, frames: u64, updates: u64, version: u64, lr: f64| -> Result<PathBuf> {
            let meta = Meta {
                format: checkpoint::FORMAT_VERSION,
                frames,
                updates,
                weights_version: version,
                lr,
                counters: lock(&shared.counters).clone(),
                config_toml: resolved.clone(),
                checksum: 0,
            };
            let path = checkpoint::write(&run_dir, &Checkpoint::capture(model.var_store(), opt, meta))?;
            checkpoint::prune(&run_dir, config.learner.keep_checkpoints)?;
            Ok(path)
        };

    let mut lr = learning_rate(config.optim.lr, frames, config.a3c.total_frames, config.optim.lr_decay);
    let mut times = LoopTimes::default();
    let mut mark = Instant::now();
    loop {
        if stop.load(Ordering::SeqCst) {
            tracing::info!("signal: stopping");
            break;
        }
        if frames >= end_frames {
            break;
        }
        if args.max_seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            tracing::info!("--max-seconds reached");
            break;
        }
        if let Some(a) = &mut actors {
            a.supervise();
        }
        if last_stats.elapsed() >= stats_every {
            last_stats = Instant::now();
            rt.block_on(send_heartbeat(&stats_pub, &codec, &shared.heartbeat()));
        }
        times.other += lap(&mut mark);
        let flow_changed;
        let batch: Vec<(Rollout, Option<Vec<u8>>)> = {
            let mut q = lock(&shared.queue);
            if q.is_empty() {
                q = shared
                    .ready
                    .wait_timeout(q, Duration::from_millis(200))
                    .map(|(g, _)| g)
                    .unwrap_or_else(|p| p.into_inner().0);
            }
            // Rollouts that aged past the lag limit while queued (the actors outpace the learner) are
            // dropped here and counted, so the queue stays bounded by what the lag limit allows.
            let before = q.len();
            q.retain(|(r, _)| version.saturating_sub(r.policy_version) <= max_lag);
            dropped_in_queue += (before - q.len()) as u64;
            // Newest first: when the actors outpace the learner, the freshest rollouts (least policy
            // lag, closest to the reference's on-policy A3C) are trained on and the oldest age out.
            let n = q.len().min(config.learner.batch_max_rollouts);
            let from = q.len() - n;
            let batch = q.drain(from..).collect();
            flow_changed = shared.flow.observe(q.len()).is_some();
            batch
        };
        times.wait += lap(&mut mark);
        if flow_changed {
            rt.block_on(send_heartbeat(&stats_pub, &codec, &shared.heartbeat()));
            last_stats = Instant::now();
        }
        if let Some(rec) = &mut recorder {
            if !batch.is_empty() && started.elapsed().as_secs_f64() >= args.record_after_s {
                let payloads: Vec<&[u8]> = batch.iter().filter_map(|(_, p)| p.as_deref()).collect();
                rec.record_batch(&payloads);
            }
        }
        let batch: Vec<Rollout> = batch.into_iter().map(|(r, _)| r).collect();
        if batch.is_empty() {
            // An idle learner republishes its weights: an actor that reconnected after this learner's
            // first publication (a restart, a slow link) would otherwise act on another epoch forever,
            // and its rollouts, all dropped, would never bring the update that publishes again.
            if last_publish.elapsed() >= publish_every.max(Duration::from_secs(1)) {
                publish(version, &model)?;
                last_publish = Instant::now();
            }
            times.publish += lap(&mut mark);
            continue;
        }
        let now = Instant::now();
        for r in &batch {
            seen.insert(r.actor, now);
        }
        seen.retain(|_, at| now.duration_since(*at) < Duration::from_secs(5));
        let interval =
            publish_interval(publish_every, seen.len(), weight_bytes, config.learner.weights_mb_per_s);
        let lags: Vec<u64> = batch.iter().map(|r| version.saturating_sub(r.policy_version)).collect();
        let actor_version_max = batch.iter().map(|r| r.policy_version).max().unwrap_or(0);
        let steps: usize = batch.iter().map(|r| r.steps.len()).sum();
        for r in &batch {
            if let Some(e) = &r.episode {
                episode_lines.write(&json!({
                    "frames": frames, "actor": r.actor, "env": r.env, "scene": e.scene,
                    "target": OBJECT_NAMES.get(e.target as usize).copied().unwrap_or("?"),
                    "return": e.episode_return, "length": e.length, "success": e.success, "spl": e.spl,
                    "policy_version": r.policy_version,
                }))?;
            }
        }
        lr = learning_rate(config.optim.lr, frames, config.a3c.total_frames, config.optim.lr_decay);
        times.write += lap(&mut mark);
        let stats = if learns {
            let batch =
                build(&batch, ctx, feature_dim, lstm_shape, config.a3c.gamma, config.env.clip_rewards, dev)?;
            times.build += lap(&mut mark);
            let stats = update(&mut model, &mut opt, std::slice::from_ref(&batch), &config.a3c, lr)?;
            times.update += lap(&mut mark);
            Some(stats)
        } else {
            None
        };
        frames += steps as u64;
        shared.frames.store(frames, Ordering::SeqCst);
        updates += 1;
        let snapshot = {
            let mut c = lock(&shared.counters);
            c.updates = updates;
            c.clone()
        };
        if last_publish.elapsed() >= interval {
            version += 1;
            publish(version, &model)?;
            last_publish = Instant::now();
        }
        times.publish += lap(&mut mark);
        let secs = started.elapsed().as_secs_f64();
        let fps = (frames - start_frames) as f64 / secs.max(1e-9);
        update_lines.write(&json!({
            "update": updates, "frames": frames, "elapsed_s": secs, "fps": fps, "lr": lr,
            "policy_loss": stats.as_ref().map(|s| s.policy_loss),
            "value_loss": stats.as_ref().map(|s| s.value_loss),
            "entropy": stats.as_ref().map(|s| s.entropy),
            "grad_norm": stats.as_ref().map(|s| s.grad_norm),
            "health": stats.as_ref().map(|s| &s.health),
            "rollouts": lags.len(), "steps": steps,
            "policy_lag_mean": lags.iter().sum::<u64>() as f64 / lags.len() as f64,
            "policy_lag_max": lags.iter().max(),
            "actor_version_max": actor_version_max, "weights_version": version,
            "queued": lock(&shared.queue).len(), "dropped_in_queue": dropped_in_queue,
            "counters": snapshot, "loop_s": times.json(),
            "actors_active": seen.len(), "publish_interval_ms": interval.as_millis() as u64,
        }))?;
        bar.set_position(frames.min(end_frames));
        bar.set_message(format!("v{version} lag {:.1}", lags.iter().sum::<u64>() as f64 / lags.len() as f64));
        if bar.is_hidden() && last_log.elapsed() >= Duration::from_secs(5) {
            last_log = Instant::now();
            let left = end_frames.saturating_sub(frames) as f64 / fps.max(1e-9);
            tracing::info!(
                "{frames}/{end_frames} frames, {updates} updates, {fps:.0} frames/s, weights v{version}, ETA {left:.0} s"
            );
        }
        times.write += lap(&mut mark);
        if updates % config.learner.checkpoint_every_updates == 0 {
            let path = write_checkpoint(&model, &opt, frames, updates, version, lr)?;
            tracing::debug!("checkpoint {}", path.display());
            times.checkpoint += lap(&mut mark);
        }
    }
    bar.finish_and_clear();
    let elapsed_s = started.elapsed().as_secs_f64();
    let last_checkpoint = Some(write_checkpoint(&model, &opt, frames, updates, version, lr)?);
    let actor_restarts = actors.as_ref().map_or(0, |a| a.restarts);
    if let Some(mut a) = actors.take() {
        a.kill_all();
    }
    drain.abort();
    if let Some(rec) = recorder.take() {
        let (batches, rollouts) = rec.finish()?;
        let path = args.record_rollouts.as_deref().unwrap_or(Path::new("?"));
        tracing::info!("recorded {batches} batches ({rollouts} rollouts) into {}", path.display());
    }
    let publisher_stats = publisher.stats();
    drop(publisher);
    drop(stats_pub);
    if let Err(e) = rt.block_on(session.close().into_future()) {
        tracing::debug!("closing the session: {e}");
    }
    let counters = lock(&shared.counters).clone();
    let summary = Summary {
        run_dir: run_dir.clone(),
        run_id,
        epoch,
        start_frames,
        frames,
        start_updates,
        updates,
        weights_version: version,
        elapsed_s,
        fps: (frames - start_frames) as f64 / elapsed_s.max(1e-9),
        updates_per_s: (updates - start_updates) as f64 / elapsed_s.max(1e-9),
        dropped_in_queue,
        actor_restarts,
        checkpoint: last_checkpoint,
        counters,
        loop_s: times,
        publish_thread_s: publisher_stats.busy.as_secs_f64(),
        weights_superseded: publisher_stats.superseded,
    };
    let text = serde_json::to_string_pretty(&summary).context("writing the summary")?;
    std::fs::write(run_dir.join("summary.json"), &text)
        .with_context(|| format!("writing summary.json into {}", run_dir.display()))?;
    tracing::info!(
        "update loop: {}; publisher thread busy {:.1} s ({} versions sent, {} superseded)",
        times.shares(),
        summary.publish_thread_s,
        publisher_stats.published,
        summary.weights_superseded
    );
    tracing::info!(
        "done: {} frames ({:.0} frames/s), {} updates ({:.1}/s), weights v{}, checkpoint {:?}",
        summary.frames,
        summary.fps,
        summary.updates,
        summary.updates_per_s,
        summary.weights_version,
        summary.checkpoint
    );
    Ok(summary)
}

/// Training room names (all 80 training rooms when `env.rooms` is empty), as the actors open them.
fn omt_actor_rooms(config: &Config) -> Vec<String> {
    config.room_numbers().into_iter().map(|n| format!("FloorPlan{n}")).collect()
}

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
