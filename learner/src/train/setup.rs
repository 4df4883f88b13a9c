//! What a learner starts from before its transport opens: the run folder and the trained network
//! (resumed on `--resume`), the learner epoch, the wire limits and codec of the run, the queue shared with
//! the rollout inbox, and the `--record-rollouts` recorder. The Zenoh learner and serial mode both start
//! from a [`Setup`] and differ only in the link they put around it.

use std::sync::Arc;
use std::time::SystemTime;

use anyhow::Result;
use omt_common::wire::{Codec, Limits, RunSizes};

use crate::train::args::TrainArgs;
use crate::train::link::Shared;
use crate::train::replay::Recorder;
use crate::train::run::{next_epoch, open_run, Run};
use crate::train::trainee::{model_fit, open_trainee, Progress, Trainee};

/// Everything a learner starts from before its transport: the run, the model (resumed on `--resume`),
/// the shared queue, the recorder, the codec of the run.
pub(crate) struct Setup {
    pub(crate) run: Run,
    pub(crate) net: Trainee,
    pub(crate) at: Progress,
    pub(crate) shared: Arc<Shared>,
    pub(crate) recorder: Option<Recorder>,
    pub(crate) codec: Codec,
}

/// Opens the run of `args` and its network, and prepares what the link will share with the loop.
pub(crate) fn setup(args: &TrainArgs) -> Result<Setup> {
    let mut run = open_run(args)?;
    let (net, at, counters, resumed_epoch) = open_trainee(&run)?;
    // Epochs only move up (actors fence lower ones off): above every earlier incarnation's even when
    // this host's clock is behind the one that ran before (`next_epoch`). The actors' environment seed
    // takes the epoch, so serial mode, which has no wire to fence, counts its epochs instead of reading
    // the clock: a serial run of one seed sees the same episodes every time, and a resumed one new
    // episodes.
    run.epoch = if args.serial {
        resumed_epoch.saturating_add(1)
    } else {
        next_epoch(&run.dir, resumed_epoch, SystemTime::now())?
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
