//! Offline environment speed: steps per second on one thread from a built room, for the bare step
//! (transition lookup and task rules), the step plus the 16x16 object grid (what an actor needs
//! each step besides the feature), the step plus grid plus the feature copied out, and a VecEnv of
//! K = 16 (step, then the grid of each). The goal: at least 1M steps per second per core for
//! a step plus grid. Prints a table.
//!
//! Self-contained: builds FloorPlan401 (400x300 views, so the boxes and grid cells are those of a
//! real build; EfficientNet-Lite0 at a small input, as the features' values do not matter here)
//! into a temporary folder first. Needs the weights that deploy/setup.sh converts.
//!
//! Run: `cargo bench -p omt-sim --bench env`.

use omt_common::action::Action;
use omt_common::objects::object_id;
use omt_sim::builder::{build, BuildOptions};
use omt_sim::dataset::Dataset;
use omt_sim::encoder::EncoderConfig;
use omt_sim::offline::{OfflineEnv, VecEnv};
use omt_sim::rng::Rng;
use omt_sim::task::TaskConfig;
use std::hint::black_box;
use std::sync::Arc;
use std::time::Instant;

const SCENE: &str = "FloorPlan401";

/// A fixed action sequence: mostly moves, one Done in 50, as an exploring policy gives.
fn actions(len: usize) -> Vec<Action> {
    let mut rng = Rng::new(3);
    (0..len).map(|_| if rng.chance(0.02) { Action::Done } else { Action::ALL[rng.index(8)] }).collect()
}

/// Steps per second of `f` called `steps` times, best of three runs.
fn rate(steps: usize, mut f: impl FnMut(usize)) -> f64 {
    let mut best = 0f64;
    for _ in 0..3 {
        let t = Instant::now();
        for i in 0..steps {
            f(i);
        }
        best = best.max(steps as f64 / t.elapsed().as_secs_f64());
    }
    best
}

fn main() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let opts = BuildOptions {
        out: dir.path().to_path_buf(),
        encoder: EncoderConfig { input_size: Some([64, 48]), ..EncoderConfig::default() },
        progress: false,
        ..BuildOptions::default()
    };
    let t = Instant::now();
    build(&opts, &[SCENE.to_string()]).expect("build the bench room (run deploy/setup.sh first)");
    let build_s = t.elapsed().as_secs_f64();
    let data = Arc::new(Dataset::open(dir.path(), &[SCENE.to_string()], None).expect("open the built room"));
    let room = data.rooms[0].clone();
    let n = room.num_states();
    let boxes = room.detections.len() as f64 / n as f64;
    let target = object_id(&room.meta.targets[0]).expect("targets are vocabulary names");
    let acts = actions(1 << 16);
    let mask = acts.len() - 1;
    let steps = 4_000_000;

    let mut env = OfflineEnv::new(TaskConfig::default(), false);
    let mut rng = Rng::new(1);
    let mut run = |with_grid: bool, with_feature: bool| {
        env.reset(room.clone(), target, None, &mut rng).expect("reset");
        let mut feature = vec![0f32; room.feature_dim()];
        let n = if with_feature { steps / 20 } else { steps };
        rate(n, |i| {
            let s = env.step(acts[i & mask]).expect("running");
            if with_grid {
                black_box(env.grid());
            }
            if with_feature {
                env.feature_into(&mut feature);
                black_box(&feature);
            }
            if s.terminated || s.truncated {
                env.reset(room.clone(), target, None, &mut rng).expect("reset");
            }
            black_box(s);
        })
    };
    let bare = run(false, false);
    let grid = run(true, false);
    let feat = run(true, true);

    let k = 16;
    let mut venv =
        VecEnv::new(data.clone(), data.tasks(), k, TaskConfig::default(), false, 5).expect("vec env");
    let batch: Vec<Vec<Action>> =
        (0..256).map(|j| (0..k).map(|e| acts[(j * k + e) & mask]).collect()).collect();
    let vec_rate = rate(steps / k, |i| {
        let out = venv.step(&batch[i & 255]).expect("running");
        for e in 0..k {
            black_box(venv.env(e).grid());
        }
        black_box(out);
    }) * k as f64;

    println!(
        "{SCENE}: {n} states, {boxes:.1} boxes per state, {}-d {:?} features (built in {build_s:.1} s)",
        room.feature_dim(),
        room.meta.key.precision
    );
    println!("single thread, steps per second (higher is better; goal >= 1M per core for step + grid)");
    println!("| what | steps/s | ns/step |");
    println!("|---|---|---|");
    for (what, r) in [
        ("OfflineEnv step", bare),
        ("OfflineEnv step + grid", grid),
        ("OfflineEnv step + grid + feature copy (f16 -> f32)", feat),
        ("VecEnv K=16 step + 16 grids (per env step)", vec_rate),
    ] {
        println!("| {what} | {:.2}M | {:.0} |", r / 1e6, 1e9 / r);
    }
}
