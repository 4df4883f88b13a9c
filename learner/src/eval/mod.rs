//! `omt-learner eval`: success rate and SPL of a checkpoint (or of a fresh network, `random` for the
//! paper's Random row) on unseen rooms, by the paper's protocol: 250 episodes per (room, target) from
//! seeded random starts with d* > 0, a cap of 300 steps, Done ends the episode.
//!
//! [`episodes`] makes the episode list and acts it, [`metrics`] turns the records into SR and SPL,
//! [`policy`] loads the network. This module joins them into the command: it validates every input
//! before any work, runs the list in this process or in `--workers` copies of itself (each a shard of the
//! list, one libtorch thread each, records streamed back as JSON lines on their stdout), shows progress,
//! and writes `episodes.jsonl`, `summary.json` and `summary.md` (docs/evaluation.md).
//!
//! The folder is the crate's second room: the tools run on a training run's checkpoints and metrics
//! afterwards, beside the command above: [`oracle`] (the full-knowledge optimum), [`figures`] and
//! [`tables`] (the paper's figures and tables from checkpoints), [`plot`] (learning curves from the
//! metrics files) and [`export`] (a checkpoint's network as a PyTorch `state_dict`).

pub mod episodes;
pub mod export;
pub mod figures;
pub mod metrics;
pub mod oracle;
pub mod plot;
pub mod policy;
pub mod report;
pub mod tables;

use std::ffi::OsString;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{mpsc, Arc};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use omt_common::config::Config;
use omt_common::device::DeviceChoice;
use omt_common::model::Model;
use omt_sim::dataset::Dataset;
use omt_sim::task::TaskConfig;
use serde::{Deserialize, Serialize};

use episodes::{episode_list, run_episodes, ActPolicy, EpisodeSpec};
use metrics::{breakdown, markdown, Breakdown, EpisodeRecord, LONG_EPISODE_D};
use policy::{read_checkpoint, restore, PolicySource};

/// Episodes per (room, target) of the paper's protocol.
pub const PAPER_EPISODES: usize = 250;

/// What `omt-learner eval` is asked to do: its command line, but for the network, which the command
/// line names with `--checkpoint` or `--model` (`cli.rs`).
#[derive(Clone, Debug, PartialEq, clap::Args)]
pub struct EvalArgs {
    /// The network: a checkpoint (file or run folder) or a fresh one of a kind (`random`).
    #[arg(skip = PolicySource::Fresh(omt_common::model::ModelKind::Random))]
    pub source: PolicySource,
    /// Name of the method in the summary (default: the run folder's name, or the kind).
    #[arg(long)]
    pub label: Option<String>,
    /// A config file for the dataset folder, the episode cap and a fresh network's [model] (default: the
    /// checkpoint's saved config, or the built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The dataset folder (default: env.dataset_dir of the config).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Rooms: eval (22-26 of each type), train, val, all, a room type, or room names (comma-separated or
    /// several values).
    #[arg(long, num_args = 1.., default_values_t = vec!["eval".to_string()])]
    pub scenes: Vec<String>,
    /// Episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = PAPER_EPISODES)]
    pub episodes: usize,
    /// Seed of the starts and of the action sampling (and of a fresh network's weights).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Processes, each a shard of the episodes with one libtorch thread (1 runs in this process).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Environments per model call (results do not depend on it).
    #[arg(long, default_value_t = 16)]
    pub envs: usize,
    /// Take the most likely action instead of sampling from the softmax.
    #[arg(long)]
    pub greedy: bool,
    /// Keep dropout on while acting, as the reference code does (then results depend on --workers and
    /// --envs).
    #[arg(long)]
    pub dropout: bool,
    /// Where the network runs: cpu (default), cuda (an error naming the fix if libtorch sees no CUDA
    /// device) or auto. Every worker uses it.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceChoice,
    /// Output folder (default: eval/ in the checkpoint's run folder, or <run.dir>/eval__<kind>__<seed>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Niceness (0-19) this process and its workers take before evaluating, so that a training on the
    /// same cores keeps its speed (evaluation during training uses eval.nice).
    #[arg(long, default_value_t = 0)]
    pub nice: i32,
    /// The executable that `--workers` starts (default: this one).
    #[arg(skip)]
    pub exe: Option<PathBuf>,
}

impl Default for EvalArgs {
    fn default() -> Self {
        EvalArgs {
            source: PolicySource::Fresh(omt_common::model::ModelKind::Random),
            label: None,
            config: None,
            dataset: None,
            scenes: vec!["eval".into()],
            episodes: PAPER_EPISODES,
            seed: 0,
            workers: 1,
            envs: 16,
            greedy: false,
            dropout: false,
            device: DeviceChoice::Cpu,
            out: None,
            nice: 0,
            exe: None,
        }
    }
}

/// `sampling` in `summary.json` of a greedy evaluation (`--greedy`; otherwise `softmax`).
pub const GREEDY: &str = "greedy";

/// What an evaluation reports (`summary.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// The method's name.
    pub label: String,
    /// The checkpoint file, or `fresh <kind>`.
    pub source: String,
    /// Model kind.
    pub model: String,
    /// Memory length T of the model config.
    pub memory: usize,
    /// Updates of the checkpoint's run (none for a fresh network).
    pub checkpoint_updates: Option<u64>,
    /// Frames (environment steps) of the checkpoint's run.
    pub checkpoint_frames: Option<u64>,
    /// The evaluation seed.
    pub seed: u64,
    /// Episodes per (room, target).
    pub episodes_per_task: usize,
    /// Rooms evaluated.
    pub scenes: Vec<String>,
    /// (room, target) pairs evaluated.
    pub tasks: usize,
    /// `softmax` or `greedy`.
    pub sampling: String,
    /// Dropout while acting.
    pub dropout: bool,
    /// Environments per model call.
    pub envs: usize,
    /// Processes.
    pub workers: usize,
    /// Step cap.
    pub episode_cap: u32,
    /// Episodes evaluated.
    pub episodes: usize,
    /// Steps taken, all episodes together.
    pub steps: u64,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Episodes per second.
    pub episodes_per_s: f64,
    /// Steps per second.
    pub steps_per_s: f64,
    /// SR and SPL of all episodes.
    pub all: Breakdown,
    /// SR and SPL of the episodes with d* >= 5.
    pub long: Breakdown,
    /// Where the files were written.
    pub out_dir: PathBuf,
}

/// Everything an evaluation needs, validated.
pub struct Prepared {
    /// The resolved config (the checkpoint's, or --config, or defaults).
    pub config: Config,
    /// The rooms.
    pub dataset: Arc<Dataset>,
    /// Episode rules of the evaluation.
    pub task: TaskConfig,
    /// The network, weights loaded.
    pub model: Model,
    /// The method's name.
    pub label: String,
    /// The checkpoint, when there is one.
    pub checkpoint: Option<CheckpointInfo>,
    /// Room names.
    pub scenes: Vec<String>,
}

/// Which checkpoint a network was loaded from.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckpointInfo {
    /// The file.
    pub path: PathBuf,
    /// Updates of its run.
    pub updates: u64,
    /// Frames of its run.
    pub frames: u64,
}

/// A network ready to act, with the config and rooms it acts in.
pub struct LoadedPolicy {
    /// The network, weights loaded.
    pub model: Model,
    /// The resolved config.
    pub config: Config,
    /// The rooms.
    pub dataset: Arc<Dataset>,
    /// The checkpoint, when there is one.
    pub checkpoint: Option<CheckpointInfo>,
}

/// The room names that `specs` select (`eval`, `train`, `val`, `all`, a room type, comma-separated
/// names), in order, without repeats.
pub fn resolve_scenes(specs: &[String]) -> Result<Vec<String>> {
    let mut names: Vec<String> = Vec::new();
    let specs: &[String] = if specs.is_empty() { &["eval".to_owned()] } else { specs };
    for spec in specs {
        for name in omt_sim::scene::select_scenes(spec).with_context(|| format!("--scenes {spec}"))? {
            if !names.contains(&name) {
                names.push(name);
            }
        }
    }
    Ok(names)
}

/// Episode rules: the paper's eq. 6 with the config's numbers (`env.success_reward`,
/// `env.step_reward`, a failed Done costing a step, no S_bbox scale, no progress reward), unclipped;
/// the config's evaluation cap and visibility distance, which the rooms must have been made with.
pub fn eval_task(config: &Config, dataset: &Dataset) -> Result<TaskConfig> {
    dataset.check_visibility(config.env.visibility_distance)?;
    Ok(TaskConfig {
        clip_rewards: false,
        bbox_reward_scale: 1.0,
        failed_done_reward: config.env.step_reward,
        progress_reward: 0.0,
        ..TaskConfig::of_env(&config.env)
    })
}

/// Opens `scenes` of `dir`, naming the build command that makes missing rooms.
pub fn open_rooms(dir: &Path, scenes: &[String]) -> Result<Dataset> {
    check_rooms_built(dir, scenes)?;
    Dataset::open(dir, scenes, None).with_context(|| format!("opening the rooms in {}", dir.display()))
}

/// Fails when a room of `scenes` has no file in `dir`, naming the build command that makes it.
pub fn check_rooms_built(dir: &Path, scenes: &[String]) -> Result<()> {
    let missing: Vec<&String> =
        scenes.iter().filter(|s| !omt_sim::dataset::room_path(dir, s).exists()).collect();
    if !missing.is_empty() {
        let all_eval = resolve_scenes(&["eval".to_owned()]).unwrap_or_default();
        let which = if missing.iter().all(|m| all_eval.contains(m)) {
            "eval".to_owned()
        } else {
            missing.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(",")
        };
        bail!(
            "the dataset folder {} lacks {} of the {} rooms asked for ({}) (fix: run `omt-sim build --scenes {which} --out {}`, or pass --dataset)",
            dir.display(),
            missing.len(),
            scenes.len(),
            missing.iter().take(5).map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            dir.display()
        );
    }
    Ok(())
}

/// Loads the network of `source` for `dataset` under `config` (a checkpoint brings its own config,
/// which then replaces `config`); a fresh network is seeded with `seed`.
pub fn load_policy(
    source: &PolicySource,
    config: Option<Config>,
    dataset_dir: Option<&Path>,
    scenes: &[String],
    seed: u64,
    device: tch::Device,
) -> Result<LoadedPolicy> {
    let (config, ckpt) = match source {
        PolicySource::Checkpoint(path) => {
            let ckpt = read_checkpoint(path)?;
            let mut cfg = config.unwrap_or_else(|| ckpt.config.clone());
            // The network is always the one the checkpoint was trained as.
            cfg.model = ckpt.config.model.clone();
            (cfg, Some(ckpt))
        }
        PolicySource::Fresh(kind) => {
            let mut cfg = config.unwrap_or_default();
            cfg.model.kind = *kind;
            (cfg, None)
        }
    };
    let dir = dataset_dir.map_or_else(|| config.env.dataset_dir.clone(), Path::to_path_buf);
    let dataset = Arc::new(open_rooms(&dir, scenes)?);
    let scene_seed = dataset.rooms.first().map_or(0, |r| r.meta.key.scene_seed);
    tch::manual_seed(seed as i64);
    let mut model = policy::build(&config, dataset.feature_dim(), scene_seed, device)?;
    let checkpoint = match ckpt {
        Some(c) => {
            restore(&mut model, &c.tensors, &c.path)?;
            Some(CheckpointInfo { path: c.path, updates: c.updates, frames: c.frames })
        }
        None => None,
    };
    Ok(LoadedPolicy { model, config, dataset, checkpoint })
}

/// Validates `args` and loads the rooms and the network.
pub fn prepare(args: &EvalArgs) -> Result<Prepared> {
    if args.episodes == 0 {
        bail!("--episodes 0: evaluate at least 1 episode per (room, target) (the paper: {PAPER_EPISODES})");
    }
    if args.envs == 0 {
        bail!("--envs 0: use at least 1 environment per model call");
    }
    if args.workers == 0 {
        bail!("--workers 0: use at least 1 process");
    }
    if !(0..=19).contains(&args.nice) {
        bail!(
            "--nice {}: use 0 (unchanged) to 19 (yield the most); a negative niceness would need root",
            args.nice
        );
    }
    let config = args
        .config
        .as_deref()
        .map(|p| Config::load(p).with_context(|| format!("--config {}", p.display())))
        .transpose()?;
    let scenes = resolve_scenes(&args.scenes)?;
    let device = args.device.resolve().with_context(|| format!("--device {}", args.device))?;
    // A warning about unreachable GPUs only when the user asked for a GPU-capable choice.
    omt_common::device::log_device("eval", device, args.device != DeviceChoice::Cpu);
    let LoadedPolicy { model, config, dataset, checkpoint } =
        load_policy(&args.source, config, args.dataset.as_deref(), &scenes, args.seed, device)?;
    let task = eval_task(&config, &dataset)?;
    let label = args.label.clone().unwrap_or_else(|| args.source.default_label());
    Ok(Prepared { config, dataset, task, model, label, checkpoint, scenes })
}

/// The episode list of a prepared evaluation.
pub fn specs_of(p: &Prepared, args: &EvalArgs) -> Result<Vec<EpisodeSpec>> {
    let tasks = p.dataset.tasks();
    if tasks.is_empty() {
        bail!(
            "the rooms {} have none of their type's targets (fix: pick other --scenes)",
            p.scenes.join(", ")
        );
    }
    episode_list(&p.dataset, &tasks, args.episodes, args.seed, &p.task)
}

fn act_policy(args: &EvalArgs) -> ActPolicy {
    ActPolicy { envs: args.envs, greedy: args.greedy, dropout: args.dropout, seed: args.seed }
}

/// The default output folder.
pub fn default_out(args: &EvalArgs, p: &Prepared) -> PathBuf {
    match &p.checkpoint {
        Some(c) => c.path.parent().unwrap_or(Path::new(".")).join("eval"),
        None => p.config.run.dir.join(format!("eval__{}__{}", p.config.model.kind, args.seed)),
    }
}

/// One worker's share of the list: every `shards`-th episode from `shard`, its records as JSON lines on
/// stdout (the hidden `eval-worker` subcommand).
pub fn worker(args: &EvalArgs, shard: usize, shards: usize) -> Result<()> {
    if shard >= shards {
        bail!("eval-worker --shard {shard} --shards {shards}: the shard must be below the shard count");
    }
    tch::set_num_threads(1);
    let p = prepare(args)?;
    let specs: Vec<EpisodeSpec> =
        specs_of(&p, args)?.into_iter().filter(|s| s.index % shards == shard).collect();
    let stdout = std::io::stdout();
    run_episodes(&p.model, &p.dataset, &p.task, &specs, act_policy(args), false, |t| {
        let mut out = stdout.lock();
        serde_json::to_writer(&mut out, &t.record)?;
        out.write_all(b"\n")?;
        out.flush().context("writing a record to the parent")
    })
}

/// The arguments that make `eval-worker` evaluate `args`.
fn worker_args(args: &EvalArgs, shard: usize, shards: usize) -> Vec<OsString> {
    let mut v: Vec<OsString> = vec!["eval-worker".into(), "--shard".into(), shard.to_string().into()];
    v.extend(["--shards".into(), shards.to_string().into()]);
    match &args.source {
        PolicySource::Checkpoint(p) => v.extend(["--checkpoint".into(), p.clone().into_os_string()]),
        PolicySource::Fresh(k) => v.extend(["--model".into(), k.name().into()]),
    }
    if let Some(c) = &args.config {
        v.extend(["--config".into(), c.clone().into_os_string()]);
    }
    if let Some(d) = &args.dataset {
        v.extend(["--dataset".into(), d.clone().into_os_string()]);
    }
    v.push("--scenes".into());
    if args.scenes.is_empty() {
        v.push("eval".into());
    }
    v.extend(args.scenes.iter().map(OsString::from));
    v.extend(["--episodes".into(), args.episodes.to_string().into()]);
    v.extend(["--seed".into(), args.seed.to_string().into()]);
    v.extend(["--envs".into(), args.envs.to_string().into()]);
    if args.greedy {
        v.push("--greedy".into());
    }
    if args.dropout {
        v.push("--dropout".into());
    }
    v.extend(["--device".into(), args.device.name().into()]);
    v
}

/// Progress of the parent: a bar on a terminal, a log line every few seconds otherwise.
struct Progress {
    bar: ProgressBar,
    total: usize,
    done: usize,
    steps: u64,
    successes: usize,
    started: Instant,
    last_log: Instant,
}

impl Progress {
    fn new(total: usize) -> Progress {
        let bar = omt_common::cli::terminal_bar(
            total as u64,
            "{elapsed_precise} [{wide_bar}] {pos}/{len} episodes {per_sec} ETA {eta} {msg}",
        );
        let now = Instant::now();
        Progress { bar, total, done: 0, steps: 0, successes: 0, started: now, last_log: now }
    }

    fn add(&mut self, r: &EpisodeRecord) {
        self.done += 1;
        self.steps += u64::from(r.length);
        self.successes += usize::from(r.success);
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let msg = format!(
            "{:.0} steps/s, SR {:.1}%",
            self.steps as f64 / secs,
            100.0 * self.successes as f64 / self.done as f64
        );
        self.bar.set_position(self.done as u64);
        self.bar.set_message(msg.clone());
        if self.bar.is_hidden() && self.last_log.elapsed() >= Duration::from_secs(5) {
            self.last_log = Instant::now();
            let rate = self.done as f64 / secs;
            let eta = (self.total - self.done) as f64 / rate.max(1e-9);
            tracing::info!(
                "eval: {}/{} episodes, {rate:.1} episodes/s, {msg}, ETA {eta:.0} s",
                self.done,
                self.total
            );
        }
    }
}

enum FromWorker {
    Record(EpisodeRecord),
    Garbage(usize, String),
    End,
}

/// Runs `specs` over `args.workers` child processes and collects their records.
fn run_workers(args: &EvalArgs, total: usize, progress: &mut Progress) -> Result<Vec<EpisodeRecord>> {
    let shards = args.workers.min(total).max(1);
    let exe = match &args.exe {
        Some(e) => e.clone(),
        None => std::env::current_exe().context("locating this executable to start --workers copies")?,
    };
    let (tx, rx) = mpsc::channel();
    let mut children = Vec::with_capacity(shards);
    for shard in 0..shards {
        let mut child = Command::new(&exe)
            .args(worker_args(args, shard, shards))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting eval worker {shard} ({})", exe.display()))?;
        let stdout = child.stdout.take().context("the worker's stdout pipe")?;
        let tx = tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let msg = match line {
                    Ok(l) => match serde_json::from_str::<EpisodeRecord>(&l) {
                        Ok(r) => FromWorker::Record(r),
                        Err(e) => FromWorker::Garbage(shard, format!("{e}: {l:.200}")),
                    },
                    Err(e) => FromWorker::Garbage(shard, e.to_string()),
                };
                if tx.send(msg).is_err() {
                    return;
                }
            }
            let _ = tx.send(FromWorker::End);
        });
        children.push(child);
    }
    drop(tx);
    let mut records = Vec::with_capacity(total);
    let mut ended = 0;
    let mut garbage = None;
    while ended < shards {
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(FromWorker::Record(r)) => {
                progress.add(&r);
                records.push(r);
            }
            Ok(FromWorker::Garbage(shard, what)) => garbage = garbage.or(Some((shard, what))),
            Ok(FromWorker::End) => ended += 1,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    for (shard, mut child) in children.into_iter().enumerate() {
        let status = child.wait().with_context(|| format!("waiting for eval worker {shard}"))?;
        if !status.success() {
            bail!("eval worker {shard} of {shards} failed ({status}); its error is printed above");
        }
    }
    if let Some((shard, what)) = garbage {
        bail!("eval worker {shard} wrote a line that is not an episode record: {what}");
    }
    if records.len() != total {
        bail!("the workers returned {} episodes, {total} were asked for", records.len());
    }
    Ok(records)
}

/// Evaluates `args` end to end: episodes, then `episodes.jsonl`, `summary.json` and `summary.md` in
/// the output folder. Returns the summary. Sets this process's libtorch to one thread (the results
/// do not depend on it, the speed on a shared machine does).
pub fn evaluate(args: &EvalArgs) -> Result<EvalSummary> {
    let started = Instant::now();
    tch::set_num_threads(1);
    let p = prepare(args)?;
    // Before the workers start: they inherit it.
    omt_common::cli::set_niceness(args.nice, "--nice");
    let specs = specs_of(&p, args)?;
    let out_dir = args.out.clone().unwrap_or_else(|| default_out(args, &p));
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("creating the output folder {}", out_dir.display()))?;
    tracing::info!(
        "eval {}: {} episodes ({} rooms, {} (room, target) pairs, {} each), {} workers x {} envs, cap {}",
        p.label,
        specs.len(),
        p.scenes.len(),
        specs.len() / args.episodes,
        args.episodes,
        args.workers,
        args.envs,
        p.task.max_steps_eval
    );
    let mut progress = Progress::new(specs.len());
    let mut records = if args.workers > 1 && specs.len() > 1 {
        run_workers(args, specs.len(), &mut progress)?
    } else {
        let mut records = Vec::with_capacity(specs.len());
        run_episodes(&p.model, &p.dataset, &p.task, &specs, act_policy(args), false, |t| {
            progress.add(&t.record);
            records.push(t.record);
            Ok(())
        })?;
        records
    };
    progress.bar.finish_and_clear();
    records.sort_by_key(|r| r.index);
    let elapsed = started.elapsed().as_secs_f64();
    let steps: u64 = records.iter().map(|r| u64::from(r.length)).sum();
    let summary = EvalSummary {
        label: p.label.clone(),
        source: p
            .checkpoint
            .as_ref()
            .map_or_else(|| format!("fresh {}", p.config.model.kind), |c| c.path.display().to_string()),
        model: p.config.model.kind.name().to_owned(),
        memory: p.config.model.memory,
        checkpoint_updates: p.checkpoint.as_ref().map(|c| c.updates),
        checkpoint_frames: p.checkpoint.as_ref().map(|c| c.frames),
        seed: args.seed,
        episodes_per_task: args.episodes,
        scenes: p.scenes.clone(),
        tasks: specs.len() / args.episodes,
        sampling: if args.greedy { GREEDY } else { "softmax" }.to_owned(),
        dropout: args.dropout,
        envs: args.envs,
        workers: args.workers,
        episode_cap: p.task.max_steps_eval,
        episodes: records.len(),
        steps,
        elapsed_s: elapsed,
        episodes_per_s: records.len() as f64 / elapsed.max(1e-9),
        steps_per_s: steps as f64 / elapsed.max(1e-9),
        all: breakdown(&records, 0),
        long: breakdown(&records, LONG_EPISODE_D),
        out_dir: out_dir.clone(),
    };
    write_outputs(&out_dir, &records, &summary)?;
    Ok(summary)
}

/// The markdown of a summary: a header line and the SR/SPL table.
pub fn summary_markdown(s: &EvalSummary) -> String {
    let title = format!(
        "{} ({}, memory {}): {} episodes, seed {}, {} sampling{}",
        s.label,
        s.model,
        s.memory,
        s.episodes,
        s.seed,
        s.sampling,
        if s.dropout { ", dropout on" } else { "" }
    );
    markdown(&title, &s.all, &s.long)
}

fn write_outputs(dir: &Path, records: &[EpisodeRecord], summary: &EvalSummary) -> Result<()> {
    write_run_outputs(dir, records, summary, &summary_markdown(summary))
}

/// Writes an evaluation-like output folder: `episodes.jsonl` (one record a line), `summary.json` and
/// `summary.md` (eval and oracle write the same three files).
pub fn write_run_outputs<R: serde::Serialize, S: serde::Serialize>(
    dir: &Path,
    records: &[R],
    summary: &S,
    markdown: &str,
) -> Result<()> {
    let path = dir.join("episodes.jsonl");
    let mut text = String::new();
    for r in records {
        text.push_str(&serde_json::to_string(r)?);
        text.push('\n');
    }
    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join("summary.json");
    std::fs::write(&path, serde_json::to_string_pretty(summary)?)
        .with_context(|| format!("writing {}", path.display()))?;
    let path = dir.join("summary.md");
    std::fs::write(&path, markdown).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
