//! What the learner's benches share: synthetic rollouts with full memory prefixes, the thread's CPU
//! clock, medians and the interleaving of two arms.
#![allow(dead_code)]

use std::time::Instant;

use omt_common::dims::{GRID_CELLS, WORD_DIM};
use omt_common::wire::{Floats, Rollout, Steps, StoredPrecision, Target};

/// The scene feature size of the benches: EfficientNet-Lite0's.
pub const F: usize = 1280;

/// A synthetic rollout of `steps` steps after a `context`-frame memory prefix (`seed` varies its values).
pub fn rollout(context: usize, seed: usize, steps: usize) -> Rollout {
    let frames = context + steps + 1;
    let features: Vec<f32> = (0..frames * F).map(|i| ((i * 31 + seed * 7) % 97) as f32 / 32.0).collect();
    let grids: Vec<f32> =
        (0..frames * GRID_CELLS).map(|i| if (i + seed) % 53 == 0 { 0.7 } else { 0.0 }).collect();
    Rollout {
        actor: 0,
        process: 0,
        seq: 0,
        env: seed as u32,
        policy_epoch: 0,
        policy_version: 0,
        feature_dim: F as u32,
        context: context as u32,
        starts_episode: false,
        features: Floats::from_f32(&features, StoredPrecision::F32),
        grids: Floats::from_f32(&grids, StoredPrecision::F32),
        steps: Steps {
            actions: (0..steps).map(|i| (i % 9) as u8).collect(),
            behaviour_logp: vec![-2.2; steps],
            rewards: vec![-0.01; steps],
            terminated: vec![false; steps],
            truncated: vec![false; steps],
        },
        target: Target { object: 14, word: vec![0.05; WORD_DIM] },
        recurrent: None,
        dropout_keys: None,
        episode: None,
    }
}

/// Nanoseconds the calling thread has run on a CPU (`CLOCK_THREAD_CPUTIME_ID`), if the clock reads.
pub fn thread_cpu_ns() -> Option<u64> {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `t` is a valid, writable timespec for the duration of the call.
    let ok = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0;
    ok.then(|| t.tv_sec as u64 * 1_000_000_000 + t.tv_nsec as u64)
}

/// The median of `times`.
pub fn median(mut times: Vec<f64>) -> f64 {
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Median wall and CPU seconds of `f(arm)` for two arms, `reps` times each in turn (after one untimed
/// round), so that both are measured under one load; the CPU figure is NaN where the clock does not read.
pub fn interleaved(reps: usize, mut f: impl FnMut(usize)) -> [(f64, f64); 2] {
    let mut times = [(Vec::new(), Vec::new()), (Vec::new(), Vec::new())];
    for rep in 0..=reps {
        for (arm, (wall, cpu)) in times.iter_mut().enumerate() {
            let (start, on_cpu) = (Instant::now(), thread_cpu_ns());
            f(arm);
            if rep > 0 {
                wall.push(start.elapsed().as_secs_f64());
                if let (Some(a), Some(b)) = (on_cpu, thread_cpu_ns()) {
                    cpu.push((b - a) as f64 * 1e-9);
                }
            }
        }
    }
    times.map(|(wall, cpu)| (median(wall), if cpu.is_empty() { f64::NAN } else { median(cpu) }))
}
