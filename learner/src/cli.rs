//! The `omt-learner` command line.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};
use omt_common::cli::out;

use crate::eval::export::ExportArgs;
use crate::eval::figures::FigureArgs;
use crate::eval::oracle::OracleArgs;
use crate::eval::policy::PolicySource;
use crate::eval::tables::TablesArgs;
use crate::eval::EvalArgs;
use crate::train::{train, TrainArgs};

// Public (its fields stay private): tests/docs.rs parses every documented `omt-learner` command with it.
/// omt's learner process.
#[derive(Parser, Debug)]
#[command(name = "omt-learner", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train: receive rollouts, update, broadcast weights, write metrics and checkpoints into a run folder.
    Train(TrainArgs),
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
    Tables(TablesArgs),
    /// The full-knowledge ceiling: solve every (room, target) exactly under the config's rewards and gamma,
    /// act the optimum on eval's starts, print its SR / SPL and how often it prefers an immediate Done.
    Oracle(OracleArgs),
    /// Benchmark: the learner's frames/s alone on the batches a run recorded with `train
    /// --record-rollouts` (no actors, transport or publication beside it).
    Replay(ReplayCli),
    /// Export a checkpoint's network as a PyTorch state_dict in safetensors (for `omt_torch.load`).
    Export(ExportArgs),
    /// Write a run folder's updates.jsonl, episodes.jsonl and val.jsonl as TensorBoard event files (in <run>/tb/).
    Tensorboard(TensorboardCli),
}

#[derive(clap::Args, Debug)]
struct TensorboardCli {
    /// The run folder (holds updates.jsonl, episodes.jsonl and, when it evaluates during training, val.jsonl).
    run_dir: PathBuf,
    /// Output folder (default: `<run_dir>/tb`); event files already there are replaced.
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

/// `omt-learner eval`'s command line: the network, then [`EvalArgs`].
#[derive(clap::Args, Debug)]
struct EvalCli {
    /// A checkpoint file, or a run folder (its newest checkpoint).
    #[arg(long, conflicts_with = "model", required_unless_present = "model")]
    checkpoint: Option<PathBuf>,
    /// A fresh network of this kind instead of a checkpoint: `random` is the paper's Random row; other
    /// kinds are untrained (seeded by --seed).
    #[arg(long)]
    model: Option<String>,
    #[command(flatten)]
    eval: EvalArgs,
}

impl EvalCli {
    fn args(self) -> Result<EvalArgs> {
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
        Ok(EvalArgs { source, ..self.eval })
    }
}

#[derive(clap::Args, Debug)]
struct FigureCli {
    #[command(subcommand)]
    figure: FigureArgs,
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

/// Parses the command line and runs.
pub fn run() -> Result<()> {
    match Cli::parse().command {
        Cmd::Train(t) => {
            let summary = train(&t)?;
            out(format_args!("{}\n", serde_json::to_string(&summary)?))?;
            Ok(())
        }
        Cmd::Eval(e) => {
            let summary = crate::eval::evaluate(&e.args()?)?;
            out(format_args!("{}", crate::eval::summary_markdown(&summary)))?;
            out(format_args!(
                "\n{} episodes, {} steps in {:.1} s ({:.1} episodes/s, {:.0} steps/s); wrote {}\n",
                summary.episodes,
                summary.steps,
                summary.elapsed_s,
                summary.episodes_per_s,
                summary.steps_per_s,
                summary.out_dir.display()
            ))?;
            Ok(())
        }
        Cmd::EvalWorker(w) => crate::eval::worker(&w.eval.args()?, w.shard, w.shards),
        Cmd::Figure(f) => crate::eval::figures::run(f.figure),
        Cmd::Tables(t) if t.report => {
            let frames = t.frames.unwrap_or(omt_common::config::Config::load(&t.config)?.a3c.total_frames);
            crate::eval::report::write(&t, frames)?;
            out(format_args!("{}\n", t.out.join("README.md").display()))?;
            Ok(())
        }
        Cmd::Tables(t) => {
            crate::eval::tables::tables(&t)?;
            Ok(())
        }
        Cmd::Oracle(o) => {
            let summary = crate::eval::oracle::oracle(&o)?;
            out(format_args!("{}", crate::eval::oracle::summary_markdown(&summary)))?;
            Ok(())
        }
        Cmd::Replay(r) => {
            let report = crate::train::replay::replay(&r.config, &r.rollouts, r.seconds, r.threads)?;
            out(format_args!("{}\n", serde_json::to_string(&report)?))?;
            Ok(())
        }
        Cmd::Export(e) => {
            let r = crate::eval::export::export(&e)?;
            out(format_args!(
                "wrote {}: {} ({} tensors, {} values, {}-d scene features) from {} ({} updates, {} frames)\n",
                r.out.display(),
                r.kind,
                r.tensors,
                r.values,
                r.feature_dim,
                r.checkpoint.display(),
                r.updates,
                r.frames
            ))?;
            Ok(())
        }
        Cmd::Tensorboard(t) => {
            let r = crate::train::tb::convert_run(&t.run_dir, t.out.as_deref())?;
            out(format_args!(
                "wrote {}: {} update and {} episode lines, {} evaluations, {} scalars (replaced {} earlier event files); view with `tensorboard --logdir {}`\n",
                r.file.display(),
                r.updates,
                r.episodes,
                r.val,
                r.scalars,
                r.replaced,
                t.run_dir
                    .parent()
                    .filter(|p| !p.as_os_str().is_empty())
                    .map_or_else(|| ".".to_string(), |p| p.display().to_string())
            ))?;
            Ok(())
        }
        Cmd::Plot(p) => {
            let file = p.out.unwrap_or_else(|| p.run_dir.join("curves.png"));
            crate::eval::plot::plot(&p.run_dir, &file, p.window)?;
            out(format_args!("wrote {}\n", file.display()))?;
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn parse(args: &[&str]) -> Cmd {
        Cli::try_parse_from(std::iter::once("omt-learner").chain(args.iter().copied())).unwrap().command
    }

    #[test]
    fn the_command_line_is_consistent() {
        Cli::command().debug_assert();
    }

    #[test]
    fn options_land_in_the_library_args_with_their_defaults() {
        let Cmd::Train(t) = parse(&["train", "--config", "c.toml", "--serial"]) else { panic!() };
        assert_eq!((t.threads, t.record_max_mb, t.local_actors, t.serial), (1, 256, 0, true));
        let Cmd::Eval(e) =
            parse(&["eval", "--model", "random", "--scenes", "FloorPlan22", "--device", "auto"])
        else {
            panic!()
        };
        let e = e.args().unwrap();
        let expected = EvalArgs {
            source: PolicySource::Fresh(omt_common::model::ModelKind::Random),
            scenes: vec!["FloorPlan22".into()],
            device: omt_common::device::DeviceChoice::Auto,
            ..EvalArgs::default()
        };
        assert_eq!(e, expected);
        assert!(Cli::try_parse_from(["omt-learner", "eval", "--model", "random", "--device", "gpu"]).is_err());
        let Cmd::Tables(t) = parse(&["tables", "--config", "c.toml", "--out", "o", "--methods", "omt-4,sp"])
        else {
            panic!()
        };
        assert_eq!(
            (t.seeds, t.scenes, t.methods.len(), t.eval_workers),
            (vec![0], vec!["eval".into()], 2, 2)
        );
        assert!(Cli::try_parse_from([
            "omt-learner",
            "tables",
            "--config",
            "c",
            "--out",
            "o",
            "--methods",
            "omt"
        ])
        .is_err());
        let Cmd::Figure(f) =
            parse(&["figure", "trajectory", "--method", "a=random", "--scene", "S", "--target", "T"])
        else {
            panic!()
        };
        let FigureArgs::Trajectory { methods, episode, out } = f.figure else { panic!() };
        assert_eq!((methods[0].label.as_str(), episode.scene.as_deref(), episode.rank), ("a", Some("S"), 0));
        assert_eq!(out, PathBuf::from("trajectory.png"));
    }
}
