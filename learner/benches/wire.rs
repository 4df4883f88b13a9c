//! Wire costs, printed as a table: encoded size and encode/decode time of a rollout (f32 vs f16
//! observations, with and without the OMT-32 memory prefix) and of the weights of the real OMT-32
//! model, and what f16 observations change in the model's outputs and in the A3C loss.
//!
//! Run: `cargo bench -p omt-learner --bench wire`.

mod shared;

use std::time::Instant;

use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::model::{Model, ModelConfig, RolloutBatch};
use omt_common::wire::{
    Codec, EpisodeSummary, Floats, Limits, Rollout, Steps, StoredPrecision, Target, Weights,
};
use omt_learner::train::a3c::{actor_critic_loss, n_step_returns, step_flags, LossCoefs, Trajectory};
use tch::{Device, Kind, Tensor};

/// Deterministic values in [0, scale), like post-ReLU pooled features.
fn values(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 40) as f32 / (1u64 << 24) as f32 * scale
        })
        .collect()
}

fn rollout(feature_dim: usize, context: usize, steps: usize, precision: StoredPrecision) -> Rollout {
    let frames = context + steps + 1;
    let mut terminated = vec![false; steps];
    terminated[steps - 1] = true;
    Rollout {
        actor: 0,
        process: 0,
        seq: 0,
        env: 0,
        policy_epoch: 1,
        policy_version: 1,
        feature_dim: feature_dim as u32,
        context: context as u32,
        starts_episode: false,
        features: Floats::from_f32(&values(frames * feature_dim, 1, 3.0), precision),
        grids: Floats::from_f32(&values(frames * GRID_CELLS, 2, 1.0), precision),
        steps: Steps {
            actions: vec![1; steps],
            behaviour_logp: vec![-2.0; steps],
            rewards: vec![-0.01; steps],
            terminated,
            truncated: vec![false; steps],
        },
        target: Target { object: 14, word: values(WORD_DIM, 3, 0.1) },
        recurrent: None,
        dropout_keys: None,
        episode: Some(EpisodeSummary {
            scene: "FloorPlan1".into(),
            target: 14,
            episode_return: 0.5,
            length: 40,
            success: false,
            spl: 0.0,
        }),
    }
}

/// Median wall and thread-CPU seconds of `iters` runs of `f`.
fn timed(iters: usize, mut f: impl FnMut()) -> (f64, f64) {
    let (mut wall, mut cpu): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    for _ in 0..iters {
        let (start, on_cpu) = (Instant::now(), shared::thread_cpu_ns());
        f();
        wall.push(start.elapsed().as_secs_f64());
        if let (Some(a), Some(b)) = (on_cpu, shared::thread_cpu_ns()) {
            cpu.push((b - a) as f64 * 1e-9);
        }
    }
    let cpu = if cpu.is_empty() { f64::NAN } else { shared::median(cpu) };
    (shared::median(wall), cpu)
}

/// Median seconds of `iters` runs of `f`.
fn median(iters: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..iters)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[iters / 2]
}

fn main() {
    tch::set_num_threads(1);
    let codec = Codec::new("bench", Limits::default()).expect("valid run id");
    println!("| message | precision | bytes | bytes/step | encode | decode |");
    println!("|---|---|---|---|---|---|");
    for (feature_dim, context) in [(1280, 0), (1280, 31), (2048, 0), (2048, 31)] {
        for precision in [StoredPrecision::F32, StoredPrecision::F16] {
            let r = rollout(feature_dim, context, 5, precision);
            let bytes = codec.encode(&r).expect("valid rollout");
            let enc = median(200, || drop(codec.encode(&r)));
            let dec = median(200, || drop(codec.decode::<Rollout>(&bytes)));
            println!(
                "| rollout F={feature_dim} context={context} n=5 | {precision:?} | {} | {} | {:.0} us | {:.0} us |",
                bytes.len(),
                bytes.len() / 5,
                enc * 1e6,
                dec * 1e6
            );
        }
    }

    println!();
    println!(
        "What one weights version costs each side (OMT-32; median of 11, wall and the thread's CPU time):"
    );
    println!("| weights | params | bytes | learner: copy out + encode | actor: decode + load | CPU: copy out + encode | CPU: decode + load |");
    println!("|---|---|---|---|---|---|---|");
    for feature_dim in [1280i64, 2048] {
        let mut model = Model::new(&ModelConfig::default(), feature_dim, Device::Cpu).expect("OMT-32 builds");
        let w = Weights::from_var_store(1, 1, model.var_store()).expect("weights");
        let elements: usize = w.tensors.iter().map(|t| t.data.len()).sum();
        let bytes = codec.encode(&w).expect("valid weights");
        let (send, send_cpu) = timed(11, || {
            let w = Weights::from_var_store(1, 1, model.var_store()).expect("weights");
            drop(codec.encode(&w))
        });
        let (receive, receive_cpu) = timed(11, || {
            let w = codec.decode::<Weights>(&bytes).expect("valid weights");
            w.load_into(model.var_store_mut()).expect("the weights fit");
        });
        println!(
            "| OMT-32 F={feature_dim} | {elements} | {} | {:.1} ms | {:.1} ms | {:.1} ms | {:.1} ms |",
            bytes.len(),
            send * 1e3,
            receive * 1e3,
            send_cpu * 1e3,
            receive_cpu * 1e3
        );
    }

    f16_effect();
}

/// OMT-32 outputs and A3C loss on the same batch with f32 and with f16-rounded observations.
fn f16_effect() {
    let (r, n, f) = (8i64, 5i64, 1280i64);
    tch::manual_seed(0);
    let model = Model::new(&ModelConfig::default(), f, Device::Cpu).expect("OMT-32 builds");
    let context = model.context_len() as i64;
    let s = context + n + 1;
    let feats = values((r * s * f) as usize, 11, 3.0);
    let grids = values((r * s * 256) as usize, 12, 1.0);
    let word = values(WORD_DIM, 13, 0.1);
    let targets =
        Tensor::from_slice(&word).reshape([1, 1, WORD_DIM as i64]).expand([r, s, WORD_DIM as i64], false);
    let mut episode_start = vec![false; (r * s) as usize];
    for row in 0..r as usize {
        episode_start[row * s as usize] = true;
    }
    let run = |precision: StoredPrecision| {
        let fl = Floats::from_f32(&feats, precision).to_f32();
        let gr = Floats::from_f32(&grids, precision).to_f32();
        let batch = RolloutBatch {
            features: Tensor::from_slice(&fl).reshape([r, s, f]),
            grids: Tensor::from_slice(&gr).reshape([r, s, 16, 16]),
            targets: targets.copy(),
            episode_start: episode_start.clone(),
            context: context as usize,
            lstm_state: None,
            lengths: None,
            dropout_keys: None,
        };
        let out = model.learn_forward(&batch, false).expect("learn_forward");
        let rewards = Tensor::from_slice(&values((r * n) as usize, 14, 0.02)) - 0.01;
        let rewards = rewards.reshape([r, n]);
        let (d, c) = step_flags(&[false; 5], &[false; 5], 0.7);
        let discounts = Tensor::from_slice(&d).reshape([1, n]).expand([r, n], false);
        let cont = Tensor::from_slice(&c).reshape([1, n]).expand([r, n], false);
        let v = out.values.narrow(1, 0, n);
        let next_v = out.values.narrow(1, 1, n).detach();
        let v_det = v.detach();
        let tr = Trajectory {
            rewards: &rewards,
            values: &v_det,
            next_values: &next_v,
            discounts: &discounts,
            cont: &cont,
        };
        let returns = n_step_returns(&tr);
        let adv = &returns - &v_det;
        let actions = Tensor::ones([r, n], (Kind::Int64, Device::Cpu));
        let mask = Tensor::ones([r, n], (Kind::Float, Device::Cpu));
        let coefs = LossCoefs { value: 0.25, entropy: 0.01 };
        let loss = actor_critic_loss(&out.logits, &v, &actions, &returns, &adv, &mask, coefs, None);
        (out.logits, out.values, loss.total.double_value(&[]))
    };
    let (l32, v32, loss32) = run(StoredPrecision::F32);
    let (l16, v16, loss16) = run(StoredPrecision::F16);
    let dl = (&l32 - &l16).abs().max().double_value(&[]);
    let dv = (&v32 - &v16).abs().max().double_value(&[]);
    println!();
    println!("| f16 observations, OMT-32 F={f}, {r} rollouts x {n} steps | value |");
    println!("|---|---|");
    println!("| max abs logit change | {dl:.2e} |");
    println!("| max abs value change | {dv:.2e} |");
    println!(
        "| A3C loss f32 / f16 | {loss32:.6} / {loss16:.6} (rel. change {:.2e}) |",
        ((loss32 - loss16) / loss32).abs()
    );
}
