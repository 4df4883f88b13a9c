//! The optimizer's share of an update: RMSprop's step with the gradient clip, as one fused pass per
//! parameter (the learner's default on the CPU) and as libtorch calls (nine passes per parameter and
//! two norms, what every update ran before, and what CUDA runs), alone and inside a whole update of
//! OMT-4 and OMT-32 on synthetic batches of full 5-step rollouts. The two arms run interleaved on one
//! thread with the same starting weights, so their ratio is measured under one load; times are medians
//! of wall time, and the ratio of the thread's CPU time is given beside it (other work on a shared
//! machine barely moves it).
//!
//! Run: `cargo bench -p omt-learner --bench optimizer`.

mod shared;

use omt_common::config::A3cConfig;
use omt_common::model::{Model, ModelConfig};
use omt_learner::train::a3c::{clip_scale, global_grad_norm};
use omt_learner::train::batcher::build;
use omt_learner::train::rmsprop::RmsProp;
use omt_learner::train::update::{trainable, update};
use shared::{interleaved, rollout, F};
use tch::{Device, Kind};

fn main() {
    tch::set_num_threads(1);
    let a3c = A3cConfig::default();
    println!("| model | parameters | what | libtorch calls | fused pass | speed-up | on-CPU speed-up |");
    println!("|---|---|---|---|---|---|---|");
    for memory in [4usize, 32] {
        let config = ModelConfig { memory, ..ModelConfig::default() };
        let mut models = [
            Model::new(&config, F as i64, Device::Cpu).expect("OMT builds"),
            Model::new(&config, F as i64, Device::Cpu).expect("OMT builds"),
        ];
        let (first, second) = models.split_at_mut(1);
        second[0].var_store_mut().copy(first[0].var_store()).expect("same variables");
        let mut opts = models.each_ref().map(|m| RmsProp::new(trainable(m), 0.99, 0.1));
        opts[0].set_fused(false);
        let parameters: i64 = opts[0].params().iter().map(|p| p.numel() as i64).sum();
        let context = models[0].context_len();
        let row = |what: &str, t: [(f64, f64); 2]| {
            println!(
                "| OMT-{memory} | {:.2} M | {what} | {:.1} ms | {:.1} ms | {:.2} | {:.2} |",
                parameters as f64 * 1e-6,
                t[0].0 * 1e3,
                t[1].0 * 1e3,
                t[0].0 / t[1].0,
                t[0].1 / t[1].1
            );
        };
        // The step alone, on the gradients of one real backward pass (clipped: the learner's usual case).
        let rollouts: Vec<_> = (0..4).map(|i| rollout(context, i, 5)).collect();
        for (model, opt) in models.iter_mut().zip(&mut opts) {
            let g = build(&rollouts, context, F, None, 0.7, true, Device::Cpu).expect("batch");
            opt.zero_grad();
            let out = model.learn_forward(&g.input, true).expect("forward");
            (out.logits.sum(Kind::Float) * 1e3 + out.values.sum(Kind::Float)).backward();
        }
        row(
            "gradient norm, clip and step",
            interleaved(20, |arm| {
                let norm = global_grad_norm(&opts[arm].params());
                opts[arm].step_measured(7e-4, clip_scale(norm, a3c.grad_clip));
            }),
        );
        for batch in [4usize, 16] {
            let rollouts: Vec<_> = (0..batch).map(|i| rollout(context, i, 5)).collect();
            row(
                &format!("whole update, {batch} rollouts of 5 steps"),
                interleaved(8, |arm| {
                    let g = build(&rollouts, context, F, None, 0.7, true, Device::Cpu).expect("batch");
                    update(&mut models[arm], &mut opts[arm], &[g], &a3c, 7e-4).expect("update");
                }),
            );
        }
    }
}
