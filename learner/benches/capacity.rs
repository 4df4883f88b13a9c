//! Learner capacity alone: frames per second of `update` (batcher included) on synthetic rollouts with
//! full memory prefixes, for OMT-32 and OMT-4 at F = 1280 (EfficientNet-Lite0) and several batch sizes:
//! full 5-step rollouts, and a mix of 1 to 5 steps as a learner sees when episodes end early, padded
//! to one length: with the padded positions skipped by the network (what `train` does) and, for
//! comparison in the same run, computed. Every row in both `learner.precision`s, f32 and bf16 (the
//! same weights, the repetitions interleaved, so that the ratio is measured under one load), printed
//! as a table, with how far the bf16 outputs of the 16-rollout batch are from the f32 ones. Times are
//! medians of wall time; the one-thread rows also give the ratio of on-CPU time (the update runs on
//! the calling thread then), which other work on a shared machine barely moves.
//!
//! Run: `cargo bench -p omt-learner --bench capacity` (one CPU thread and libtorch's default, or CUDA
//! when present).

mod shared;

use omt_common::config::A3cConfig;
use omt_common::model::{self, Model, ModelConfig};
use omt_common::wire::Rollout;
use omt_learner::train::batcher::build;
use omt_learner::train::rmsprop::RmsProp;
use omt_learner::train::update::{trainable, update};
use shared::{interleaved, rollout, F};
use tch::{Device, Tensor};

/// `max |b - a| / max |a|`.
fn relative_error(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[]) / a.abs().max().double_value(&[]).max(1e-30)
}

fn main() {
    let device = Device::cuda_if_available();
    let default_threads = tch::get_num_threads();
    println!("device {device:?}");
    println!(
        "| model | CPU threads | rollouts/update | steps/rollout | padding | f32 update | f32 frames/s | bf16 update | bf16 frames/s | speed-up bf16 | on-CPU speed-up |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    // Full 5-step rollouts, and the mix a learner sees when episodes end early (1 to 5 steps, mean 3):
    // the batch is padded to its longest rollout, so short rollouts cost nearly as much as full ones.
    type Mix = (&'static str, fn(usize) -> usize);
    let mixes: [Mix; 2] = [("5", |_| 5), ("1-5 (mean 3)", |i| 1 + i % 5)];
    let mut errors = Vec::new();
    for (memory, threads) in [(32usize, 1), (32, default_threads), (4, 1), (4, default_threads)] {
        tch::set_num_threads(threads);
        let config = ModelConfig { memory, ..ModelConfig::default() };
        // The same initial weights in both precisions.
        let mut models = [
            Model::new(&config, F as i64, device).expect("OMT builds"),
            Model::new(&config, F as i64, device).expect("OMT builds"),
        ];
        let (first, second) = models.split_at_mut(1);
        second[0].var_store_mut().copy(first[0].var_store()).expect("same variables");
        second[0].set_precision(model::Precision::Bf16);
        let mut opts = models.each_ref().map(|m| RmsProp::new(trainable(m), 0.99, 0.1));
        let a3c = A3cConfig::default();
        let context = models[0].context_len();
        if threads == 1 {
            // Before any update: afterwards the two models' weights have parted.
            let rollouts: Vec<Rollout> = (0..16).map(|i| rollout(context, i, 5)).collect();
            let g = build(&rollouts, context, F, None, 0.7, true, device).expect("batch");
            let [f, b] = models.each_ref().map(|m| m.learn_forward(&g.input, false).expect("forward"));
            errors.push((memory, relative_error(&f.logits, &b.logits), relative_error(&f.values, &b.values)));
        }
        let rows = [
            (1usize, mixes[0], true),
            (4, mixes[0], true),
            (16, mixes[0], true),
            (16, mixes[1], true),
            (16, mixes[1], false),
        ];
        for (batch, (mix, steps_of), skip) in rows {
            let rollouts: Vec<Rollout> = (0..batch).map(|i| rollout(context, i, steps_of(i))).collect();
            let frames: usize = rollouts.iter().map(|r| r.steps.len()).sum();
            let [(f, f_cpu), (b, b_cpu)] = interleaved(5, |arm| {
                let mut g = build(&rollouts, context, F, None, 0.7, true, device).expect("batch");
                if !skip {
                    g.input.lengths = None;
                }
                update(&mut models[arm], &mut opts[arm], &[g], &a3c, 7e-4).expect("update");
            });
            let on_cpu = if threads == 1 && f_cpu.is_finite() {
                format!("{:.2}", f_cpu / b_cpu)
            } else {
                String::new()
            };
            println!(
                "| OMT-{memory} | {threads} | {batch} | {mix} | {} | {:.1} ms | {:.0} | {:.1} ms | {:.0} | {:.2} | {on_cpu} |",
                if mix == "5" {
                    "none"
                } else if skip {
                    "skipped"
                } else {
                    "computed"
                },
                f * 1e3,
                frames as f64 / f,
                b * 1e3,
                frames as f64 / b,
                f / b
            );
        }
    }
    for (memory, logits, values) in errors {
        println!(
            "OMT-{memory}, 16 rollouts of 5 steps, fresh weights: bf16 logits {logits:.1e}, values {values:.1e} of the largest f32 one off"
        );
    }
}
