//! The `omt-learner` command line.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use crate::train::{train, TrainArgs};

/// omt's learner process.
#[derive(Parser, Debug)]
#[command(name = "omt-learner", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train: receive rollouts, update, broadcast weights, write metrics and checkpoints into a run folder.
    Train(TrainCli),
    /// Plot a run folder's learning curves (success, SPL, return, length, losses) to a PNG.
    Plot(PlotCli),
    /// Evaluate a checkpoint (or `--model random`) on unseen rooms: SR and SPL per room type and target.
    Eval(EvalCli),
    /// One shard of an evaluation, records as JSON lines on stdout (started by `eval --workers`).
    #[command(hide = true)]
    EvalWorker(EvalWorkerCli),
    /// Draw the paper's figures: a trajectory map (Fig. 3) or the decoder's attention (Fig. 1a).
    Figure(FigureCli),
    /// The paper's Tables I and II: train every method for a frame budget and seeds, evaluate, write both
    /// tables beside the paper's numbers; resumes where it stopped.
    Tables(TablesCli),
    /// The full-knowledge ceiling: solve every (room, target) exactly under the config's rewards and gamma,
    /// act the optimum on eval's starts, print its SR / SPL and how often it prefers an immediate Done.
    Oracle(OracleCli),
    /// Benchmark: the learner's frames/s alone on the batches a run recorded with `train
    /// --record-rollouts` (no actors, transport or publication beside it).
    Replay(ReplayCli),
    /// Export a checkpoint's network as a PyTorch state_dict in safetensors (for `omt_torch.load`).
    Export(ExportCli),
    /// Write a run folder's updates.jsonl and episodes.jsonl as TensorBoard event files (in <run>/tb/).
    Tensorboard(TensorboardCli),
}

#[derive(clap::Args, Debug)]
struct ExportCli {
    /// A checkpoint file, or a run folder (its newest checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// The safetensors file to write.
    #[arg(long)]
    out: PathBuf,
    /// Scene-feature size, needed only for omt-no-scene when the run's dataset is not readable here.
    #[arg(long)]
    feature_dim: Option<usize>,
}

#[derive(clap::Args, Debug)]
struct TensorboardCli {
    /// The run folder (holds updates.jsonl and episodes.jsonl).
    run_dir: PathBuf,
    /// Output folder (default: `<run_dir>/tb`); event files already there are replaced.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct OracleCli {
    /// The run's config: its [env] rewards and visibility distance, a3c.gamma, env.eval_episode_cap and the
    /// dataset folder.
    #[arg(long)]
    config: PathBuf,
    /// The dataset folder (default: env.dataset_dir of the config).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Rooms, as for eval: eval (22-26 of each type), train, val, all, a room type, or room names.
    #[arg(long, num_args = 1.., default_values_t = vec!["eval".to_string()])]
    scenes: Vec<String>,
    /// Episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = crate::eval::PAPER_EPISODES)]
    episodes: usize,
    /// Seed of the starts (the same starts as eval --seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write summary.json, summary.md and episodes.jsonl here.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct ReplayCli {
    /// The config of the recorded run (model, batch size, optimizer).
    #[arg(long)]
    config: PathBuf,
    /// The recording.
    #[arg(long)]
    rollouts: PathBuf,
    /// Seconds of updates to measure, cycling over the recording (default: every batch once).
    #[arg(long)]
    seconds: Option<f64>,
    /// libtorch CPU threads.
    #[arg(long, default_value_t = 1)]
    threads: usize,
}

#[derive(clap::Args, Debug)]
struct TablesCli {
    /// The training config every run starts from (rooms, hyperparameters); model kind and memory, seed and
    /// a3c.total_frames are set per run.
    #[arg(long)]
    config: PathBuf,
    /// Frames (environment steps) per trained run (default: the config's a3c.total_frames).
    #[arg(long)]
    frames: Option<u64>,
    /// Training seeds (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = vec![0u64])]
    seeds: Vec<u64>,
    /// Methods (comma-separated; default all 17): random, sp, baseline, baseline-lstm, omt-32, omt-16,
    /// omt-4, and omt-no-object-memory-32, omt-no-scene-memory-4, ... (the ablations at 32 and 4).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Evaluation episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = crate::eval::PAPER_EPISODES)]
    episodes: usize,
    /// Evaluation seed, the same for every method (so all meet the same episodes).
    #[arg(long, default_value_t = 0)]
    eval_seed: u64,
    /// Evaluation rooms (default: the eval split, 22-26 of each type).
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<String>,
    /// omt-actor processes of each training run.
    #[arg(long, default_value_t = 2)]
    local_actors: usize,
    /// Evaluation worker processes.
    #[arg(long, default_value_t = 2)]
    eval_workers: usize,
    /// Output folder: runs/, evals/, tables.md, tables.json.
    #[arg(long)]
    out: PathBuf,
}

#[derive(clap::Args, Debug)]
struct EvalCli {
    /// A checkpoint file, or a run folder (its newest checkpoint).
    #[arg(long, conflicts_with = "model", required_unless_present = "model")]
    checkpoint: Option<PathBuf>,
    /// A fresh network of this kind instead of a checkpoint: `random` is the paper's Random row; other
    /// kinds are untrained (seeded by --seed).
    #[arg(long)]
    model: Option<String>,
    /// Name of the method in the summary (default: the run folder's name, or the kind).
    #[arg(long)]
    label: Option<String>,
    /// A config file for the dataset folder, the episode cap and a fresh network's [model] (default: the
    /// checkpoint's saved config).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The dataset folder (default: env.dataset_dir of the config).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// Rooms: eval (22-26 of each type), train, val, all, a room type, or room names (comma-separated or
    /// several values).
    #[arg(long, num_args = 1.., default_values_t = vec!["eval".to_string()])]
    scenes: Vec<String>,
    /// Episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = crate::eval::PAPER_EPISODES)]
    episodes: usize,
    /// Seed of the starts and of the action sampling (and of a fresh network's weights).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Processes, each a shard of the episodes with one libtorch thread.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Environments per model call (results do not depend on it).
    #[arg(long, default_value_t = 16)]
    envs: usize,
    /// Take the most likely action instead of sampling from the softmax.
    #[arg(long)]
    greedy: bool,
    /// Keep dropout on while acting, as the reference code does (then results depend on --workers and
    /// --envs).
    #[arg(long)]
    dropout: bool,
    /// Where the network runs: cpu (default), cuda (an error naming the fix if libtorch sees no CUDA
    /// device) or auto. Every worker uses it.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Output folder (default: eval/ in the checkpoint's run folder, or <run.dir>/eval__<kind>__<seed>).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl EvalCli {
    fn args(self) -> Result<crate::eval::EvalArgs> {
        use crate::eval::policy::PolicySource;
        let source = match (self.checkpoint, self.model) {
            (Some(p), _) => PolicySource::Checkpoint(p),
            (None, Some(m)) => match PolicySource::parse(&m) {
                PolicySource::Fresh(k) => PolicySource::Fresh(k),
                PolicySource::Checkpoint(_) => {
                    let names: Vec<&str> =
                        omt_common::model::ModelKind::ALL.iter().map(|k| k.name()).collect();
                    anyhow::bail!(
                        "--model {m:?} is no model kind: use one of {} (or --checkpoint FILE)",
                        names.join(", ")
                    )
                }
            },
            (None, None) => anyhow::bail!("pass --checkpoint FILE (or a run folder) or --model random"),
        };
        Ok(crate::eval::EvalArgs {
            source,
            label: self.label,
            config: self.config,
            dataset: self.dataset,
            scenes: self.scenes,
            episodes: self.episodes,
            seed: self.seed,
            workers: self.workers,
            envs: self.envs,
            greedy: self.greedy,
            dropout: self.dropout,
            device: self.device,
            out: self.out,
            exe: None,
        })
    }
}

#[derive(clap::Args, Debug)]
struct FigureCli {
    #[command(subcommand)]
    figure: FigureKind,
}

#[derive(Subcommand, Debug)]
enum FigureKind {
    /// The paper's Fig. 3: one episode's map with the trajectory of each --method.
    Trajectory {
        /// A method: `[LABEL=]SOURCE`, SOURCE a checkpoint file, a run folder or a model kind (random);
        /// repeat for several.
        #[arg(long = "method", required = true)]
        methods: Vec<String>,
        #[command(flatten)]
        episode: EpisodeCli,
        /// Output PNG.
        #[arg(long, default_value = "trajectory.png")]
        out: PathBuf,
    },
    /// The paper's Fig. 1a: the decoder's attention over memory slots along one episode (omt networks).
    Attention {
        /// The method: `[LABEL=]SOURCE`, SOURCE an omt checkpoint file or run folder (or `omt` for an
        /// untrained one).
        #[arg(long)]
        method: String,
        #[command(flatten)]
        episode: EpisodeCli,
        /// Output PNG (the attention values go beside it as .json).
        #[arg(long, default_value = "attention.png")]
        out: PathBuf,
    },
}

#[derive(clap::Args, Debug)]
struct EpisodeCli {
    /// The room, for example FloorPlan22.
    #[arg(long)]
    scene: String,
    /// The target, for example Toaster.
    #[arg(long)]
    target: String,
    /// Start state index (default: the evaluation's episode --rank of this room and target).
    #[arg(long)]
    start: Option<usize>,
    /// Which of the evaluation's episodes of this (room, target): its `rank` in episodes.jsonl.
    #[arg(long, default_value_t = 0)]
    rank: usize,
    /// The evaluation seed (starts and action sampling).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Take the most likely action instead of sampling.
    #[arg(long)]
    greedy: bool,
    /// Keep dropout on while acting.
    #[arg(long)]
    dropout: bool,
    /// A config for the dataset folder and the episode cap.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The dataset folder.
    #[arg(long)]
    dataset: Option<PathBuf>,
}

impl From<EpisodeCli> for crate::figures::EpisodeChoice {
    fn from(e: EpisodeCli) -> Self {
        crate::figures::EpisodeChoice {
            scene: e.scene,
            target: e.target,
            start: e.start,
            rank: e.rank,
            seed: e.seed,
            greedy: e.greedy,
            dropout: e.dropout,
            config: e.config,
            dataset: e.dataset,
        }
    }
}

impl From<FigureCli> for crate::figures::FigureArgs {
    fn from(f: FigureCli) -> Self {
        use crate::figures::{FigureArgs, Method};
        match f.figure {
            FigureKind::Trajectory { methods, episode, out } => FigureArgs::Trajectory {
                methods: methods.iter().map(|m| Method::parse(m)).collect(),
                episode: episode.into(),
                out,
            },
            FigureKind::Attention { method, episode, out } => {
                FigureArgs::Attention { method: Method::parse(&method), episode: episode.into(), out }
            }
        }
    }
}

#[derive(clap::Args, Debug)]
struct EvalWorkerCli {
    /// This worker's shard.
    #[arg(long)]
    shard: usize,
    /// Number of shards.
    #[arg(long)]
    shards: usize,
    #[command(flatten)]
    eval: EvalCli,
}

#[derive(clap::Args, Debug)]
struct PlotCli {
    /// The run folder (holds episodes.jsonl and updates.jsonl).
    run_dir: PathBuf,
    /// Output PNG (default: `<run_dir>/curves.png`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Episodes per moving average.
    #[arg(long, default_value_t = 200)]
    window: usize,
}

#[derive(clap::Args, Debug)]
struct TrainCli {
    /// The run's config file (TOML; config/default.toml lists every field).
    #[arg(long)]
    config: PathBuf,
    /// Spawn and supervise this many `omt-actor` processes on this machine.
    #[arg(long, default_value_t = 0)]
    local_actors: usize,
    /// Continue from the latest checkpoint of --run-dir (default: the newest run of this preset, model
    /// and seed under run.dir).
    #[arg(long)]
    resume: bool,
    /// The run folder (default: a new `{preset}__{model}__{seed}__{unix time}` under run.dir).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Stop after this many frames (environment steps) in this invocation.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    max_seconds: Option<f64>,
    /// Zenoh listen endpoint instead of zenoh.learner.listen, for example tcp/0.0.0.0:7447 (repeatable);
    /// port 0 picks a free port.
    #[arg(long)]
    listen: Vec<String>,
    /// A Zenoh config file (JSON5: TLS certificates, access control) under omt's settings instead of
    /// `zenoh.learner.config_file` (docs/cluster.md).
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
    /// Listen on a non-loopback address without TLS client certificates (anyone who reaches the port
    /// can then publish rollouts and weights and read the model); refused without this flag.
    #[arg(long)]
    insecure: bool,
    /// libtorch CPU threads of the learner (one is fastest on a small shared machine).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Benchmarking: accept and count rollouts without updating (the weights never change), to measure
    /// what the actors and the transport deliver alone.
    #[arg(long)]
    consume_only: bool,
    /// Benchmarking: write the batches the learner trains on (their rollout payloads, in order) to this
    /// file, for `omt-learner replay`.
    #[arg(long)]
    record_rollouts: Option<PathBuf>,
    /// Stop recording after this many MB.
    #[arg(long, default_value_t = 256)]
    record_max_mb: u64,
    /// Record only batches trained at least this many seconds after the start.
    #[arg(long, default_value_t = 0.0)]
    record_after_s: f64,
    /// Serial mode, for tests and debugging: one actor and the learner step in turn in this process,
    /// without Zenoh (the same code paths; slower than separate processes).
    #[arg(long)]
    serial: bool,
}

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    match Cli::parse().command {
        Cmd::Train(t) => {
            let summary = train(&TrainArgs {
                config: t.config,
                local_actors: t.local_actors,
                resume: t.resume,
                run_dir: t.run_dir,
                max_frames: t.max_frames,
                max_seconds: t.max_seconds,
                listen: t.listen,
                zenoh_config: t.zenoh_config,
                insecure: t.insecure,
                threads: t.threads,
                consume_only: t.consume_only,
                record_rollouts: t.record_rollouts,
                record_max_mb: t.record_max_mb,
                record_after_s: t.record_after_s,
                serial: t.serial,
            })?;
            println!("{}", serde_json::to_string(&summary)?);
            Ok(())
        }
        Cmd::Eval(e) => {
            let summary = crate::eval::evaluate(&e.args()?)?;
            print!("{}", crate::eval::summary_markdown(&summary));
            println!(
                "\n{} episodes, {} steps in {:.1} s ({:.1} episodes/s, {:.0} steps/s); wrote {}",
                summary.episodes,
                summary.steps,
                summary.elapsed_s,
                summary.episodes_per_s,
                summary.steps_per_s,
                summary.out_dir.display()
            );
            Ok(())
        }
        Cmd::EvalWorker(w) => crate::eval::worker(&w.eval.args()?, w.shard, w.shards),
        Cmd::Figure(f) => crate::figures::run(f.into()),
        Cmd::Tables(t) => {
            let methods = if t.methods.is_empty() {
                crate::tables::all_methods()
            } else {
                t.methods.iter().map(|m| crate::tables::Method::parse(m)).collect::<Result<_>>()?
            };
            let scenes = if t.scenes.is_empty() { vec!["eval".to_string()] } else { t.scenes };
            crate::tables::tables(&crate::tables::TablesArgs {
                config: t.config,
                frames: t.frames,
                seeds: t.seeds,
                methods,
                episodes: t.episodes,
                eval_seed: t.eval_seed,
                scenes,
                local_actors: t.local_actors,
                eval_workers: t.eval_workers,
                out: t.out,
                exe: None,
            })?;
            Ok(())
        }
        Cmd::Oracle(o) => {
            let summary = crate::oracle::oracle(&crate::oracle::OracleArgs {
                config: o.config,
                dataset: o.dataset,
                scenes: o.scenes,
                episodes: o.episodes,
                seed: o.seed,
                out: o.out,
            })?;
            print!("{}", crate::oracle::summary_markdown(&summary));
            Ok(())
        }
        Cmd::Replay(r) => {
            let report = crate::replay::replay(&r.config, &r.rollouts, r.seconds, r.threads)?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Cmd::Export(e) => {
            let args = crate::export::ExportArgs {
                checkpoint: e.checkpoint,
                out: e.out,
                feature_dim: e.feature_dim,
            };
            let r = crate::export::export(&args)?;
            println!(
                "wrote {}: {} ({} tensors, {} values, {}-d scene features) from {} ({} updates, {} frames)",
                r.out.display(),
                r.kind,
                r.tensors,
                r.values,
                r.feature_dim,
                r.checkpoint.display(),
                r.updates,
                r.frames
            );
            Ok(())
        }
        Cmd::Tensorboard(t) => {
            let r = crate::tb::convert_run(&t.run_dir, t.out.as_deref())?;
            println!(
                "wrote {}: {} update and {} episode lines, {} scalars (replaced {} earlier event files); view with `tensorboard --logdir {}`",
                r.file.display(),
                r.updates,
                r.episodes,
                r.scalars,
                r.replaced,
                t.run_dir
                    .parent()
                    .filter(|p| !p.as_os_str().is_empty())
                    .map_or_else(|| ".".to_string(), |p| p.display().to_string())
            );
            Ok(())
        }
        Cmd::Plot(p) => {
            let out = p.out.unwrap_or_else(|| p.run_dir.join("curves.png"));
            crate::plot::plot(&p.run_dir, &out, p.window)?;
            println!("wrote {}", out.display());
            Ok(())
        }
    }
}
