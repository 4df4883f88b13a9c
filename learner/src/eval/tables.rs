//! `omt-learner tables`: the paper's Tables I and II by one command. Every method is trained for a frame
//! budget and each of a list of seeds, evaluated on the unseen rooms with one evaluation seed (so every
//! method meets the same episodes), and the two tables are written in the paper's layout, mean and
//! standard deviation over the seeds, with the paper's numbers beside ours.
//!
//! The harness resumes where it stopped: a run whose `summary.json` shows the budget reached is not
//! trained again, a run with checkpoints but no finished summary continues with `--resume`, and an
//! evaluation whose `summary.json` exists is read back instead of repeated. Training runs as a child
//! `omt-learner train` process (with its own local actors on a free port), so a crash or a signal in one
//! run leaves the others' files whole; evaluation runs in this process (`eval::evaluate`, with worker
//! processes).
//!
//! Layout under `--out`: `runs/<method>__s<seed>/` (the run folder, its config and checkpoints),
//! `evals/<method>__s<seed>/` (episodes.jsonl, summary.json, summary.md), `tables.md` and `tables.json`.

use std::path::{Path, PathBuf};
use std::process::Command;

use std::time::Instant;

use anyhow::{bail, Context, Result};
use omt_common::config::Config;
use omt_common::model::ModelKind;
use serde::{Deserialize, Serialize};

use crate::eval::policy::PolicySource;
use crate::eval::{evaluate, EvalArgs, EvalSummary};
use crate::train::Summary;

/// One row of the tables: a network kind at a memory length.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Method {
    /// The network.
    pub kind: ModelKind,
    /// Memory T (omt and its ablations; the others ignore it).
    pub memory: usize,
}

impl Method {
    /// The method's name: the kind, with `-<T>` for omt and its ablations (`omt-32`,
    /// `omt-no-scene-4`).
    pub fn name(self) -> String {
        if uses_memory(self.kind) {
            format!("{}-{}", self.kind.name(), self.memory)
        } else {
            self.kind.name().to_string()
        }
    }

    /// Parses a [`Method::name`].
    pub fn parse(text: &str) -> Result<Method> {
        if let Ok(kind) = text.parse::<ModelKind>() {
            if uses_memory(kind) {
                bail!("method {text:?} needs its memory length: write {text}-32, {text}-16 or {text}-4");
            }
            return Ok(Method { kind, memory: 0 });
        }
        if let Some((kind, memory)) = text.rsplit_once('-') {
            if let (Ok(kind), Ok(memory)) = (kind.parse::<ModelKind>(), memory.parse::<usize>()) {
                if uses_memory(kind) && memory > 0 {
                    return Ok(Method { kind, memory });
                }
            }
        }
        let all: Vec<String> = all_methods().iter().map(|m| m.name()).collect();
        bail!("unknown method {text:?}; use one of {}", all.join(", "))
    }

    /// Whether the method trains (Random has no parameters).
    pub fn trains(self) -> bool {
        self.kind != ModelKind::Random
    }
}

fn uses_memory(kind: ModelKind) -> bool {
    !matches!(kind, ModelKind::Random | ModelKind::Sp | ModelKind::Baseline | ModelKind::BaselineLstm)
}

const ABLATIONS: [ModelKind; 5] = [
    ModelKind::OmtNoObjectMemory,
    ModelKind::OmtNoSceneMemory,
    ModelKind::OmtNoScene,
    ModelKind::OmtNoTemporalEncoding,
    ModelKind::OmtNoTransformer,
];

/// Table I's rows, in the paper's order.
pub fn table1_methods() -> Vec<Method> {
    let m = |kind, memory| Method { kind, memory };
    vec![
        m(ModelKind::Random, 0),
        m(ModelKind::Sp, 0),
        m(ModelKind::Baseline, 0),
        m(ModelKind::BaselineLstm, 0),
        m(ModelKind::Omt, 32),
        m(ModelKind::Omt, 16),
        m(ModelKind::Omt, 4),
    ]
}

/// Every method of both tables, Table I's first, then the ablations at 32 and at 4.
pub fn all_methods() -> Vec<Method> {
    let mut all = table1_methods();
    for memory in [32, 4] {
        all.extend(ABLATIONS.iter().map(|&kind| Method { kind, memory }));
    }
    all
}

/// The paper's (SR %, SPL %) of a method, where it reports one (Tables I and II, `docs/paper.md`).
pub fn paper_result(m: Method) -> Option<(f64, f64)> {
    use ModelKind::*;
    Some(match (m.kind, m.memory) {
        (Random, _) => (6.10, 1.30),
        (Sp, _) => (18.24, 4.39),
        (Baseline, _) => (61.55, 20.83),
        (BaselineLstm, _) => (63.25, 23.96),
        (Omt, 32) => (69.39, 27.51),
        (Omt, 16) => (70.00, 27.12),
        (Omt, 4) => (71.13, 26.66),
        (OmtNoObjectMemory, 32) => (67.99, 25.49),
        (OmtNoObjectMemory, 4) => (71.23, 26.69),
        (OmtNoSceneMemory, 32) => (65.38, 23.15),
        (OmtNoSceneMemory, 4) => (62.60, 25.10),
        (OmtNoScene, 32) => (62.30, 24.28),
        (OmtNoScene, 4) => (65.59, 24.81),
        (OmtNoTemporalEncoding, 32) => (59.69, 21.95),
        (OmtNoTemporalEncoding, 4) => (61.41, 23.29),
        (OmtNoTransformer, 32) => (64.27, 25.43),
        (OmtNoTransformer, 4) => (68.84, 25.71),
        _ => return None,
    })
}

/// What `omt-learner tables` is asked to do (its command line).
#[derive(Clone, Debug, clap::Args)]
pub struct TablesArgs {
    /// The training config every run starts from (rooms, hyperparameters); model kind and memory, seed and
    /// a3c.total_frames are set per run.
    #[arg(long)]
    pub config: PathBuf,
    /// Frames (environment steps) per trained run (default: the config's a3c.total_frames).
    #[arg(long)]
    pub frames: Option<u64>,
    /// Training seeds (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = vec![0u64])]
    pub seeds: Vec<u64>,
    /// Methods (comma-separated; default, and when empty, all 17): random, sp, baseline, baseline-lstm,
    /// omt-32, omt-16, omt-4, and omt-no-object-memory-32, omt-no-scene-memory-4, ... (the ablations at
    /// 32 and 4).
    #[arg(long, value_delimiter = ',', value_parser = Method::parse)]
    pub methods: Vec<Method>,
    /// Evaluation episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = crate::eval::PAPER_EPISODES)]
    pub episodes: usize,
    /// Evaluation seed, the same for every method (so all meet the same episodes).
    #[arg(long, default_value_t = 0)]
    pub eval_seed: u64,
    /// Evaluation rooms (default, and when empty: the eval split, 22-26 of each type).
    #[arg(long, value_delimiter = ',', default_values_t = vec!["eval".to_string()])]
    pub scenes: Vec<String>,
    /// omt-actor processes of each training run.
    #[arg(long, default_value_t = 2)]
    pub local_actors: usize,
    /// Evaluation worker processes.
    #[arg(long, default_value_t = 2)]
    pub eval_workers: usize,
    /// Output folder: runs/, evals/, tables.md, tables.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Train and evaluate nothing: write tables.md, tables.json, README.md (with the status of every job)
    /// and val_curves.png from the evaluations already in --out (a tables folder, or a campaign's
    /// committed docs/results/medium), each cell the mean over finished seeds with its standard error.
    #[arg(long)]
    pub report: bool,
    /// With --report: the campaign's jobs as method:seed (comma-separated, in their order), when the
    /// methods have different seeds (default: every method with every seed of --seeds).
    #[arg(long, requires = "report", value_delimiter = ',', value_parser = parse_job)]
    pub jobs: Vec<(Method, u64)>,
    /// With --report: the command the status section gives to resume the campaign (default: this
    /// harness's command).
    #[arg(long, requires = "report")]
    pub resume: Option<String>,
    /// With --report: the README's heading.
    #[arg(long, requires = "report")]
    pub title: Option<String>,
    /// The `omt-learner` executable that trains (default: this one).
    #[arg(skip)]
    pub exe: Option<PathBuf>,
}

/// Parses a `method:seed` job of `--jobs`.
pub fn parse_job(text: &str) -> Result<(Method, u64)> {
    let (m, seed) = text
        .rsplit_once(':')
        .with_context(|| format!("job {text:?}: write method:seed, for example omt-4:0"))?;
    let seed =
        seed.parse().with_context(|| format!("job {text:?}: the seed {seed:?} is not a whole number"))?;
    Ok((Method::parse(m)?, seed))
}

/// SR and SPL of one method over its seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// [`Method::name`].
    pub method: String,
    /// Seeds evaluated.
    pub seeds: Vec<u64>,
    /// Frames each run was trained for (0 for Random).
    pub frames: u64,
    /// Per seed: (SR %, SPL %) over all episodes.
    pub per_seed: Vec<(f64, f64)>,
    /// Mean and standard deviation over seeds of SR, SPL (all episodes).
    pub sr: (f64, f64),
    /// SPL mean and standard deviation.
    pub spl: (f64, f64),
    /// SR and SPL means over episodes with d* >= 5.
    pub long_sr: f64,
    /// SPL mean over episodes with d* >= 5.
    pub long_spl: f64,
    /// Episodes of one evaluation (all rooms and targets).
    pub episodes: usize,
    /// The paper's SR and SPL.
    pub paper: Option<(f64, f64)>,
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

pub(crate) fn run_name(m: Method, seed: u64) -> String {
    format!("{}__s{seed}", m.name())
}

/// Whether the run folder's summary shows `frames` reached.
fn finished(run_dir: &Path, frames: u64) -> bool {
    std::fs::read_to_string(run_dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<Summary>(&t).ok())
        .is_some_and(|s| s.frames >= frames)
}

fn has_checkpoint(run_dir: &Path) -> bool {
    crate::train::checkpoint::latest(run_dir).ok().flatten().is_some()
}

/// The config the harness trains `m` with `seed` for `frames` by.
fn run_config(base: &Config, m: Method, seed: u64, frames: u64) -> Config {
    let mut config = base.clone();
    config.model.kind = m.kind;
    if uses_memory(m.kind) {
        config.model.memory = m.memory;
    }
    config.run.seed = seed;
    config.run.id = String::new();
    config.a3c.total_frames = frames;
    config
}

/// `config` as a record to compare: without the run's id (the trainer names it after its folder) and
/// with the model fields its kind does not read at their defaults ([`omt_common::model::ModelConfig::as_read`]).
fn comparable(config: &Config) -> String {
    let mut c = config.clone();
    c.run.id = String::new();
    c.model = c.model.as_read();
    c.to_toml()
}

/// Refuses to reuse the run in `run_dir` (or its evaluation in `eval_dir`) when the config it was
/// trained with (its `config.toml`) differs from `expected` in anything its network reads or in the
/// training and environment settings: the table would mix two configs under one name.
fn check_recorded(run_dir: &Path, eval_dir: &Path, expected: &Config, name: &str) -> Result<()> {
    let record = run_dir.join("config.toml");
    let text = match std::fs::read_to_string(&record) {
        Ok(t) => t,
        Err(_) if !eval_dir.join("summary.json").exists() => return Ok(()),
        Err(e) => bail!(
            "{name}: {} has an evaluation but its run has no readable {} ({e}), so which config trained it \
             is unknown (fix: move {} and {} away to train and evaluate it again, or use another --out)",
            eval_dir.display(),
            record.display(),
            run_dir.display(),
            eval_dir.display()
        ),
    };
    let trained = Config::from_toml(&text, &record)
        .with_context(|| format!("{name}: reading the config {} was trained with", run_dir.display()))?;
    let changes = crate::train::config_changes(&comparable(&trained), &comparable(expected))?;
    if !changes.is_empty() {
        bail!(
            "{name}: {} was trained with another config than --config gives now ({}); the table would mix \
             the two (fix: use another --out, or move {} and {} away to train and evaluate it again)",
            run_dir.display(),
            changes.join(", "),
            run_dir.display(),
            eval_dir.display()
        );
    }
    Ok(())
}

/// Refuses an earlier evaluation in `eval_dir` made with another evaluation seed, episode count or (for
/// a trained method) a checkpoint short of `frames`.
fn check_evaluation(e: &EvalSummary, args: &TablesArgs, frames: Option<u64>, eval_dir: &Path) -> Result<()> {
    let short = frames.zip(e.checkpoint_frames).filter(|&(f, c)| c < f);
    if e.seed == args.eval_seed && e.episodes_per_task == args.episodes && short.is_none() {
        return Ok(());
    }
    let what = match short {
        Some((f, c)) => format!("a checkpoint of {c} frames, not the {f} asked for"),
        None => format!(
            "evaluation seed {} and {} episodes per (room, target), not --eval-seed {} and --episodes {}",
            e.seed, e.episodes_per_task, args.eval_seed, args.episodes
        ),
    };
    bail!(
        "{}: the evaluation in {} was made with {what} (fix: use another --out, or move {} away to evaluate again)",
        e.label,
        eval_dir.display(),
        eval_dir.display()
    )
}

/// Trains `m` with `seed` for `frames` in `run_dir` (resuming a stopped run) as a child process.
fn train_one(
    args: &TablesArgs,
    base: &Config,
    m: Method,
    seed: u64,
    frames: u64,
    run_dir: &Path,
) -> Result<()> {
    let config = run_config(base, m, seed, frames);
    std::fs::create_dir_all(run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.with_extension("toml");
    std::fs::write(&config_path, config.to_toml())
        .with_context(|| format!("writing {}", config_path.display()))?;
    let exe = match &args.exe {
        Some(e) => e.clone(),
        None => std::env::current_exe().context("locating the omt-learner executable")?,
    };
    let mut cmd = Command::new(&exe);
    cmd.arg("train")
        .arg("--config")
        .arg(&config_path)
        .arg("--run-dir")
        .arg(run_dir)
        .args(["--local-actors", &args.local_actors.to_string()])
        .args(["--listen", "tcp/127.0.0.1:0"])
        // The child's summary line is in its summary.json; this process's stdout carries the tables.
        .stdout(std::process::Stdio::null());
    if has_checkpoint(run_dir) {
        // `check_recorded` passed: the configs differ at most in fields the network does not read.
        cmd.args(["--resume", "--allow-config-change"]);
    }
    let status = cmd.status().with_context(|| format!("starting {}", exe.display()))?;
    if !status.success() {
        bail!(
            "training {} (seed {seed}) in {} failed with {status}; its log is above (fix the cause and run the same command again: finished runs are kept, this one resumes)",
            m.name(),
            run_dir.display()
        );
    }
    if !finished(run_dir, frames) {
        bail!(
            "training {} (seed {seed}) stopped before {frames} frames (a signal?); run the same command again to resume it",
            m.name()
        );
    }
    Ok(())
}

/// The `summary.json` an earlier evaluation (or oracle) wrote into `dir`, if it reads back.
fn read_summary<T: serde::de::DeserializeOwned>(dir: &Path) -> Option<T> {
    let text = std::fs::read_to_string(dir.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// (SR %, SPL %) of a rate, NaN where it has no episodes.
fn sr_spl(r: &crate::eval::metrics::Rate) -> (f64, f64) {
    (r.sr.unwrap_or(f64::NAN), r.spl.unwrap_or(f64::NAN))
}

/// The name of the oracle's row in `tables.json` and its folder under `evals/`.
pub const ORACLE: &str = "oracle";

/// The full-knowledge optimum (`omt-learner oracle`) on the evaluation's rooms, starts and episodes under
/// the config's rewards and discount: the row every method's SR is read against. Computed once, then
/// read back from `evals/oracle/summary.json`.
fn oracle_row(args: &TablesArgs, scenes: &[String]) -> Result<Row> {
    let dir = args.out.join("evals").join(ORACLE);
    let summary = match read_summary::<crate::eval::oracle::OracleSummary>(&dir) {
        Some(s) => s,
        None => crate::eval::oracle::oracle(&crate::eval::oracle::OracleArgs {
            config: args.config.clone(),
            dataset: None,
            scenes: scenes.to_vec(),
            episodes: args.episodes,
            seed: args.eval_seed,
            out: Some(dir),
        })
        .context("the oracle of the evaluation rooms")?,
    };
    let (sr, spl) = sr_spl(&summary.all.overall);
    let (long_sr, long_spl) = sr_spl(&summary.long.overall);
    Ok(Row {
        method: ORACLE.into(),
        seeds: Vec::new(),
        frames: 0,
        per_seed: vec![(sr, spl)],
        sr: (sr, 0.0),
        spl: (spl, 0.0),
        long_sr,
        long_spl,
        episodes: summary.episodes,
        paper: None,
    })
}

/// Runs the harness: trains and evaluates what is missing, then writes `tables.md` and `tables.json`.
pub fn tables(args: &TablesArgs) -> Result<Vec<Row>> {
    let base = Config::load(&args.config)?;
    let frames = args.frames.unwrap_or(base.a3c.total_frames);
    if args.seeds.is_empty() {
        bail!("--seeds is empty: give at least one training seed, for example --seeds 0");
    }
    let methods = if args.methods.is_empty() { all_methods() } else { args.methods.clone() };
    let scenes = if args.scenes.is_empty() { vec!["eval".to_string()] } else { args.scenes.clone() };
    let started = Instant::now();
    let jobs: Vec<(Method, u64)> = methods
        .iter()
        .flat_map(|&m| {
            // Random has no parameters: one evaluation, whatever the seeds.
            let seeds = if m.trains() { args.seeds.clone() } else { vec![args.seeds[0]] };
            seeds.into_iter().map(move |s| (m, s))
        })
        .collect();
    let mut rows = Vec::new();
    let mut done = 0;
    for &m in &methods {
        let mut evals = Vec::new();
        for &(jm, seed) in jobs.iter().filter(|(jm, _)| *jm == m) {
            done += 1;
            let name = run_name(jm, seed);
            let run_dir = args.out.join("runs").join(&name);
            let eval_dir = args.out.join("evals").join(&name);
            tracing::info!(
                "[{done}/{}] {name} ({:.0} s so far)",
                jobs.len(),
                started.elapsed().as_secs_f64()
            );
            if jm.trains() {
                check_recorded(&run_dir, &eval_dir, &run_config(&base, jm, seed, frames), &name)?;
            }
            if let Some(e) = read_summary::<EvalSummary>(&eval_dir) {
                check_evaluation(&e, args, jm.trains().then_some(frames), &eval_dir)?;
                tracing::info!(
                    "{name}: evaluated before, SR {:?} SPL {:?}",
                    e.all.overall.sr,
                    e.all.overall.spl
                );
                evals.push(e);
                continue;
            }
            let source = if jm.trains() {
                if finished(&run_dir, frames) {
                    tracing::info!("{name}: trained before ({frames} frames)");
                } else {
                    train_one(args, &base, jm, seed, frames, &run_dir)?;
                }
                PolicySource::Checkpoint(run_dir.clone())
            } else {
                PolicySource::Fresh(jm.kind)
            };
            let e = evaluate(&EvalArgs {
                source,
                label: Some(jm.name()),
                config: Some(args.config.clone()),
                scenes: scenes.clone(),
                episodes: args.episodes,
                seed: args.eval_seed,
                workers: args.eval_workers,
                out: Some(eval_dir),
                ..EvalArgs::default()
            })?;
            evals.push(e);
        }
        rows.push(row(m, if m.trains() { frames } else { 0 }, &args.seeds, &evals));
    }
    rows.push(oracle_row(args, &scenes)?);
    let md = markdown(&rows, frames, args);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    std::fs::write(args.out.join("tables.md"), &md)
        .with_context(|| format!("writing tables.md into {}", args.out.display()))?;
    std::fs::write(args.out.join("tables.json"), serde_json::to_string_pretty(&rows)?)
        .with_context(|| format!("writing tables.json into {}", args.out.display()))?;
    omt_common::cli::out(format_args!("{md}\n"))?;
    Ok(rows)
}

fn row(m: Method, frames: u64, seeds: &[u64], evals: &[EvalSummary]) -> Row {
    let per_seed: Vec<(f64, f64)> = evals.iter().map(|e| sr_spl(&e.all.overall)).collect();
    let long: Vec<(f64, f64)> = evals.iter().map(|e| sr_spl(&e.long.overall)).collect();
    let sr = mean_std(&per_seed.iter().map(|p| p.0).collect::<Vec<_>>());
    let spl = mean_std(&per_seed.iter().map(|p| p.1).collect::<Vec<_>>());
    Row {
        method: m.name(),
        seeds: if m.trains() { seeds.to_vec() } else { seeds.iter().take(1).copied().collect() },
        frames,
        per_seed,
        sr,
        spl,
        long_sr: mean_std(&long.iter().map(|p| p.0).collect::<Vec<_>>()).0,
        long_spl: mean_std(&long.iter().map(|p| p.1).collect::<Vec<_>>()).0,
        episodes: evals.first().map_or(0, |e| e.episodes),
        paper: paper_result(m),
    }
}

fn cell((mean, std): (f64, f64), seeds: usize) -> String {
    if mean.is_nan() {
        "-".into()
    } else if seeds > 1 {
        format!("{mean:.2} ({std:.2})")
    } else {
        format!("{mean:.2}")
    }
}

fn paper_cell(p: Option<(f64, f64)>, sr: bool) -> String {
    p.map_or("-".into(), |(a, b)| format!("{:.2}", if sr { a } else { b }))
}

pub(crate) fn display_name(m: Method) -> String {
    use ModelKind::*;
    match m.kind {
        Random => "Random".into(),
        Sp => "SP".into(),
        Baseline => "Baseline".into(),
        BaselineLstm => "Baseline - LSTM 3 layer".into(),
        Omt => format!("OMT - {} hist.", m.memory),
        OmtNoObjectMemory => "w/o Object Memory".into(),
        OmtNoSceneMemory => "w/o Scene Memory".into(),
        OmtNoScene => "w/o Scene".into(),
        OmtNoTemporalEncoding => "w/o Temporal Encoding".into(),
        OmtNoTransformer => "w/o Transformer".into(),
    }
}

/// Both tables as markdown, ours beside the paper's.
pub fn markdown(rows: &[Row], frames: u64, args: &TablesArgs) -> String {
    let find = |m: Method| rows.iter().find(|r| r.method == m.name());
    let seeds = args.seeds.len();
    let mut s = String::new();
    s.push_str(&format!(
        "Trained {frames} frames per run from `{}`, seeds {:?}; evaluated with seed {} on {} ({} episodes per (room, target)). \
         Ours: mean (std) over seeds; d* >= 5: means. Paper: Fukushima et al. 2022, 25M frames.\n\n",
        args.config.display(),
        args.seeds,
        args.eval_seed,
        if args.scenes.is_empty() { "the eval split".to_string() } else { args.scenes.join(", ") },
        args.episodes
    ));
    let oracle = rows.iter().find(|r| r.method == ORACLE);
    let of_oracle = |sr: f64| match oracle {
        Some(o) if o.sr.0 > 0.0 && !sr.is_nan() => format!("{:.1}", 100.0 * sr / o.sr.0),
        _ => "-".into(),
    };
    s.push_str("### Table I: unseen rooms, known objects\n\n");
    s.push_str(
        "| Method | SR [%] | SPL [%] | SR of oracle [%] | SR d*>=5 | SPL d*>=5 | paper SR | paper SPL |\n\
         |---|---|---|---|---|---|---|---|\n",
    );
    for m in table1_methods() {
        if let Some(r) = find(m) {
            let n = r.seeds.len().min(seeds);
            s.push_str(&format!(
                "| {} | {} | {} | {} | {:.2} | {:.2} | {} | {} |\n",
                display_name(m),
                cell(r.sr, n),
                cell(r.spl, n),
                of_oracle(r.sr.0),
                r.long_sr,
                r.long_spl,
                paper_cell(r.paper, true),
                paper_cell(r.paper, false)
            ));
        }
    }
    if let Some(o) = oracle {
        s.push_str(&format!(
            "| Oracle (full knowledge, these rewards and gamma) | {} | {} | 100.0 | {:.2} | {:.2} | - | - |\n",
            cell(o.sr, 1),
            cell(o.spl, 1),
            o.long_sr,
            o.long_spl
        ));
    }
    s.push_str("\n### Table II: without each component\n\n");
    s.push_str("| Method | 32 hist. SR | 32 hist. SPL | 4 hist. SR | 4 hist. SPL | paper 32 SR | paper 32 SPL | paper 4 SR | paper 4 SPL |\n|---|---|---|---|---|---|---|---|---|\n");
    let kinds = std::iter::once(ModelKind::Omt).chain(ABLATIONS);
    for kind in kinds {
        let (a, b) = (Method { kind, memory: 32 }, Method { kind, memory: 4 });
        let (ra, rb) = (find(a), find(b));
        if ra.is_none() && rb.is_none() {
            continue;
        }
        let ours = |r: Option<&Row>, sr: bool| {
            r.map_or("-".into(), |r| cell(if sr { r.sr } else { r.spl }, r.seeds.len().min(seeds)))
        };
        let name = if kind == ModelKind::Omt { "OMT (full)".to_string() } else { display_name(a) };
        s.push_str(&format!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            ours(ra, true),
            ours(ra, false),
            ours(rb, true),
            ours(rb, false),
            paper_cell(paper_result(a), true),
            paper_cell(paper_result(a), false),
            paper_cell(paper_result(b), true),
            paper_cell(paper_result(b), false)
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn method_names_round_trip_and_bad_ones_say_what_to_write() {
        for m in all_methods() {
            assert_eq!(Method::parse(&m.name()).unwrap(), m);
        }
        assert_eq!(all_methods().len(), 17);
        assert_eq!(
            Method::parse("omt-no-scene-4").unwrap(),
            Method { kind: ModelKind::OmtNoScene, memory: 4 }
        );
        let e = Method::parse("omt").unwrap_err().to_string();
        assert!(e.contains("omt-32"), "{e}");
        assert!(Method::parse("omt-x").is_err());
        assert!(Method::parse("lstm").unwrap_err().to_string().contains("baseline-lstm"));
        // Every method of both tables has the paper's numbers.
        assert!(all_methods().into_iter().all(|m| paper_result(m).is_some()));
        assert_eq!(paper_result(Method { kind: ModelKind::Omt, memory: 8 }), None);
    }

    #[test]
    fn mean_and_sample_std() {
        let (m, s) = mean_std(&[69.0, 71.0]);
        assert!((m - 70.0).abs() < 1e-12 && (s - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
        assert!(mean_std(&[]).0.is_nan());
    }

    #[test]
    fn tables_put_ours_beside_the_papers() {
        let args = TablesArgs {
            config: "config/quick.toml".into(),
            frames: Some(1000),
            seeds: vec![0, 1],
            methods: vec![],
            episodes: 5,
            eval_seed: 0,
            scenes: vec![],
            local_actors: 1,
            eval_workers: 1,
            out: "x".into(),
            report: false,
            jobs: vec![],
            resume: None,
            title: None,
            exe: None,
        };
        let r = |m: Method, sr: [f64; 2]| Row {
            method: m.name(),
            seeds: vec![0, 1],
            frames: 1000,
            per_seed: vec![(sr[0], 1.0), (sr[1], 3.0)],
            sr: mean_std(&sr),
            spl: (2.0, 2f64.sqrt()),
            long_sr: 1.5,
            long_spl: 0.5,
            episodes: 100,
            paper: paper_result(m),
        };
        let omt4 = Method { kind: ModelKind::Omt, memory: 4 };
        let nots = Method { kind: ModelKind::OmtNoScene, memory: 32 };
        let oracle =
            Row { method: ORACLE.into(), sr: (88.0, 0.0), spl: (50.0, 0.0), ..r(omt4, [88.0, 88.0]) };
        let md = markdown(&[r(omt4, [10.0, 12.0]), r(nots, [4.0, 4.0]), oracle], 1000, &args);
        assert!(
            md.contains(
                "| OMT - 4 hist. | 11.00 (1.41) | 2.00 (1.41) | 12.5 | 1.50 | 0.50 | 71.13 | 26.66 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("| Oracle (full knowledge, these rewards and gamma) | 88.00 | 50.00 | 100.0 | 1.50 | 0.50 | - | - |"),
            "{md}"
        );
        assert!(
            md.contains(
                "| OMT (full) | - | - | 11.00 (1.41) | 2.00 (1.41) | 69.39 | 27.51 | 71.13 | 26.66 |"
            ),
            "{md}"
        );
        assert!(
            md.contains("| w/o Scene | 4.00 (0.00) | 2.00 (1.41) | - | - | 62.30 | 24.28 | 65.59 | 24.81 |"),
            "{md}"
        );
        assert!(!md.contains("Baseline"), "rows without results are left out: {md}");
    }
}
