//! The command line of `omt-learner train`: [`TrainArgs`], what one invocation is asked to do, kept
//! apart from the loop so that the options read as one table (`omt-learner train --help` prints it).

use std::path::PathBuf;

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
