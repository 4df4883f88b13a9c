//! Learner capacity alone: frames per second of `update` (batcher included) on synthetic rollouts with
//! full memory prefixes, for OMT-32 and OMT-4 at F = 1280 (EfficientNet-Lite0) and several batch sizes:
//! full 5-step rollouts, and a mix of 1 to 5 steps as a learner sees when episodes end early, padded
//! to one length: with the padded positions skipped by the network (what `train` does) and, for
//! comparison in the same run, computed. Printed as a table.
//!
//! Run: `cargo bench -p omt-learner --bench capacity` (one CPU thread and libtorch's default, or CUDA
//! when present).

use std::time::Instant;

use omt_common::config::A3cConfig;
use omt_common::model::{Model, ModelConfig};
use omt_common::wire::{Floats, Precision, Rollout, Steps, Target, GRID_CELLS, WORD_DIM};
use omt_learner::batcher::build;
use omt_learner::rmsprop::RmsProp;
use omt_learner::update::{trainable, update};
use tch::Device;

const F: usize = 1280;

fn rollout(context: usize, seed: usize, steps: usize) -> Rollout {
    let frames = context + steps + 1;
    let features: Vec<f32> = (0..frames * F).map(|i| ((i * 31 + seed * 7) % 97) as f32 / 32.0).collect();
    let grids: Vec<f32> =
        (0..frames * GRID_CELLS).map(|i| if (i + seed) % 53 == 0 { 0.7 } else { 0.0 }).collect();
    Rollout {
        actor: 0,
        env: seed as u32,
        policy_epoch: 0,
        policy_version: 0,
        feature_dim: F as u32,
        context: context as u32,
        starts_episode: false,
        features: Floats::from_f32(&features, Precision::F32),
        grids: Floats::from_f32(&grids, Precision::F32),
        steps: Steps {
            actions: (0..steps).map(|i| (i % 9) as u8).collect(),
            behaviour_logp: vec![-2.2; steps],
            rewards: vec![-0.01; steps],
            terminated: vec![false; steps],
            truncated: vec![false; steps],
        },
        target: Target { object: 14, word: vec![0.05; WORD_DIM] },
        recurrent: None,
        episode: None,
    }
}

fn main() {
    let device = Device::cuda_if_available();
    let default_threads = tch::get_num_threads();
    println!("device {device:?}");
    println!(
        "| model | CPU threads | rollouts/update | steps/rollout | padding | update (batcher + learn) | frames/s |"
    );
    println!("|---|---|---|---|---|---|---|");
    // Full 5-step rollouts, and the mix a learner sees when episodes end early (1 to 5 steps, mean 3):
    // the batch is padded to its longest rollout, so short rollouts cost nearly as much as full ones.
    type Mix = (&'static str, fn(usize) -> usize);
    let mixes: [Mix; 2] = [("5", |_| 5), ("1-5 (mean 3)", |i| 1 + i % 5)];
    for (memory, threads) in [(32usize, 1), (32, default_threads), (4, 1), (4, default_threads)] {
        tch::set_num_threads(threads);
        let config = ModelConfig { memory, ..ModelConfig::default() };
        let mut model = Model::new(&config, F as i64, device).expect("OMT builds");
        let mut opt = RmsProp::new(trainable(&model), 0.99, 0.1);
        let a3c = A3cConfig::default();
        let rows = [
            (1usize, mixes[0], true),
            (4, mixes[0], true),
            (16, mixes[0], true),
            (16, mixes[1], true),
            (16, mixes[1], false),
        ];
        for (batch, (mix, steps_of), skip) in rows {
            let rollouts: Vec<Rollout> =
                (0..batch).map(|i| rollout(model.context_len(), i, steps_of(i))).collect();
            let frames: usize = rollouts.iter().map(|r| r.steps.len()).sum();
            let reps = 5;
            let mut times = Vec::new();
            for rep in 0..=reps {
                let start = Instant::now();
                let mut g = build(&rollouts, model.context_len(), F, None, 0.7, true, device).expect("batch");
                if !skip {
                    g.input.lengths = None;
                }
                update(&mut model, &mut opt, &[g], &a3c, 7e-4).expect("update");
                if rep > 0 {
                    times.push(start.elapsed().as_secs_f64());
                }
            }
            times.sort_by(f64::total_cmp);
            let t = times[times.len() / 2];
            println!(
                "| OMT-{memory} | {threads} | {batch} | {mix} | {} | {:.1} ms | {:.0} |",
                if mix == "5" {
                    "none"
                } else if skip {
                    "skipped"
                } else {
                    "computed"
                },
                t * 1e3,
                frames as f64 / t
            );
        }
    }
}
