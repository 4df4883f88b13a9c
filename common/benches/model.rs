//! Speed of the models against the machine's FLOP floor: acting one step of OMT at batch 1
//! (cached slot embeddings) and one learner forward + backward over 16 rollouts of 5 steps
//! (F = 1280), for OMT-32 and OMT-4, at 1 and 2 threads. The floor is the analytic FLOP count
//! divided by the libtorch matmul rate measured here.
//!
//! The "short episodes" rows are the case of the real training stream: episodes of a few steps in a memory of 32,
//! computed with the windows trimmed to their filled slots (the default) and, in the same run,
//! at the full 32 slots (`Model::set_window_trimming(false)`). Their FLOP count is the work of
//! the filled slots only, so the untrimmed row's "x floor" shows what computing the empty slots
//! costs.
//!
//! The learner rows run in f32 and in bf16 (`learner.precision`), each against the floor of its own
//! format: the FLOP count divided by the matmul rate of that format measured here (bf16 uses the
//! CPU's AMX / AVX512-BF16 units where it has them). The bf16 floor counts all the work at the bf16
//! rate, although the grid encoders and the head stay f32 (`model::precision`), so it is a lower bound.
//!
//! The "keyed masks" rows draw the dropout masks from the rollouts' keys, as the learner does for an
//! actor with `actor.share_dropout_masks` (a hash per element, and the explicit attention instead of
//! libtorch's fused kernel, which draws its own); the rows above them draw fresh masks.
//!
//! Each time is the fastest of several batches, so that other work on a shared machine inflates it
//! as little as possible. On one thread the times (and the matmul rate of the floor) are the
//! thread's CPU time, which other work on a shared machine barely moves; on two they are wall time.
//!
//! Run: `cargo bench -p omt-common --bench model` (prints a table; `OMT_BENCH_MEMORY=4` and
//! `OMT_BENCH_THREADS=1` pick rows).

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use omt_common::model::{ActOptions, Model, ModelConfig, ModelKind, Observations, Precision, RolloutBatch};
use tch::{Device, Kind, Tensor};

const D: f64 = 300.0;
const FEATURE_DIM: i64 = 1280;
const ROLLOUTS: i64 = 16;
const STEPS: i64 = 5;

/// Forward FLOPs of embedding one step: f_v, f_o (two convolutions, or their 7 x 7 composition
/// in large batches, see `OmtGridEncoder::forward`), f_m, and the first encoder layer's
/// projection of f_m's output (computed once per step, see `Omt::embed`). The second number is
/// the part whose input is data (f_v and the first convolution), which needs no input gradient.
fn embed_flops(f: f64, composed: bool) -> (f64, f64) {
    let f_v = 2.0 * f * 512.0;
    let (conv1, conv2) = if composed {
        (2.0 * 10.0 * 10.0 * 16.0 * 49.0, 0.0)
    } else {
        (2.0 * 14.0 * 14.0 * 8.0 * 9.0, 2.0 * 10.0 * 10.0 * 16.0 * 8.0 * 25.0)
    };
    let f_m = 2.0 * 912.0 * D;
    let qkv = 2.0 * D * 3.0 * D;
    (f_v + conv1 + conv2 + f_m + qkv, f_v + conv1)
}

/// Forward FLOPs of the Transformer (1 + 1 layers, 1 decoder token) and the head for one window
/// of `t` slots. The encoder's input projection comes with the cached slot embeddings; the
/// decoder's one-token self-attention needs only its value projection.
fn core_flops(t: f64, ff: f64) -> f64 {
    let encoder = 4.0 * t * t * D + 2.0 * t * D * D + 4.0 * t * D * ff;
    let decoder_self = 2.0 * D * D + 2.0 * D * D;
    let decoder_cross = 2.0 * D * D + 2.0 * t * D * 2.0 * D + 4.0 * t * D + 2.0 * D * D;
    let decoder = decoder_self + decoder_cross + 4.0 * D * ff;
    let head = 2.0 * D * D + 2.0 * D * 10.0;
    encoder + decoder + head
}

fn matmul_gflops(n: i64, precision: Precision) -> f64 {
    let a = Tensor::randn([n, n], (precision.kind(), Device::Cpu));
    let b = Tensor::randn([n, n], (precision.kind(), Device::Cpu));
    let secs = fastest(10, 5, || {
        let _ = a.matmul(&b);
    });
    2.0 * (n as f64).powi(3) / secs / 1e9
}

/// Rate of a batch-1 layer (`[1, 1280] x [1280, 512]`, f_v's shape): bound by reading the weights,
/// not by arithmetic, which is why batch-1 acting cannot reach the matmul rate.
fn matvec_gflops() -> f64 {
    let x = Tensor::randn([1, 1280], (Kind::Float, Device::Cpu));
    let w = Tensor::randn([512, 1280], (Kind::Float, Device::Cpu));
    let secs = fastest(10, 200, || {
        let _ = x.matmul(&w.tr());
    });
    2.0 * 1280.0 * 512.0 / secs / 1e9
}

/// Seconds per acting step at batch 1; `naive` drops the cache before each step, which is what
/// a step right after new weights costs (every slot re-embedded, row by row, so that the result
/// is bit-identical to the cached path).
/// With `episode = Some(n)` every environment starts a new episode each `n` steps (so its memory
/// holds at most `n` filled slots); `None` fills the memory.
fn seconds_per_act(model: &Model, envs: usize, naive: bool, episode: Option<usize>) -> f64 {
    let mut state = model.new_actor_state(envs).expect("at least one environment is a valid actor state");
    let k = envs as i64;
    let obs_f = Tensor::randn([k, FEATURE_DIM], (Kind::Float, Device::Cpu));
    let obs_g = Tensor::rand([k, 16, 16], (Kind::Float, Device::Cpu));
    let obs_t = Tensor::randn([k, 300], (Kind::Float, Device::Cpu));
    let step = |state: &mut omt_common::model::ActorState, start: bool| {
        let starts = vec![start; envs];
        let obs = Observations {
            features: &obs_f,
            grids: &obs_g,
            targets: &obs_t,
            episode_start: &starts,
            dropout_keys: None,
        };
        model.act(state, &obs, ActOptions::default()).expect("bench inputs have the model's shapes")
    };
    let mut i = 0;
    let mut next = |state: &mut omt_common::model::ActorState| {
        let start = episode.map_or(i == 0, |n| i % n == 0);
        i += 1;
        step(state, start);
    };
    for _ in 0..(2 * model.config().memory) {
        next(&mut state);
    }
    fastest(20, 50, || {
        if naive {
            state.invalidate();
        }
        next(&mut state);
    })
}

/// Whether [`fastest`] reads the thread's CPU clock (one libtorch thread) instead of the wall clock.
static CPU_CLOCK: AtomicBool = AtomicBool::new(false);

/// Seconds the calling thread has run on a CPU (`CLOCK_THREAD_CPUTIME_ID`), or wall seconds since an
/// arbitrary start where that clock does not read.
fn thread_cpu_s() -> f64 {
    let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `t` is a valid, writable timespec for the duration of the call.
    if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0 {
        t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
    } else {
        f64::NAN
    }
}

/// Seconds per call of `f`: the fastest of `batches` batches of `reps` calls, on the clock
/// [`CPU_CLOCK`] chooses.
fn fastest(batches: usize, reps: usize, mut f: impl FnMut()) -> f64 {
    let cpu = CPU_CLOCK.load(Ordering::Relaxed);
    (0..batches)
        .map(|_| {
            let (start, start_cpu) = (Instant::now(), thread_cpu_s());
            for _ in 0..reps {
                f();
            }
            let secs = if cpu { thread_cpu_s() - start_cpu } else { start.elapsed().as_secs_f64() };
            secs / reps as f64
        })
        .fold(f64::INFINITY, f64::min)
}

/// Seconds per learner pass; rollout `r`'s episode starts at step `start(r)` of its sequence of
/// S = 31 + 5 + 1 steps (0: the whole memory is filled; 31: the episode starts with the rollout).
/// `keyed`: the dropout masks from the rollouts' keys (`actor.share_dropout_masks`), else drawn.
fn seconds_per_learn(model: &Model, start: fn(usize, usize) -> usize, keyed: bool) -> f64 {
    let memory = model.config().memory;
    let s = model.context_len() as i64 + STEPS + 1;
    let mut starts = vec![false; (ROLLOUTS * s) as usize];
    for r in 0..ROLLOUTS as usize {
        starts[r * s as usize + start(r, memory)] = true;
    }
    let batch = RolloutBatch {
        features: Tensor::randn([ROLLOUTS, s, FEATURE_DIM], (Kind::Float, Device::Cpu)),
        grids: Tensor::rand([ROLLOUTS, s, 16, 16], (Kind::Float, Device::Cpu)),
        targets: Tensor::randn([ROLLOUTS, s, 300], (Kind::Float, Device::Cpu)),
        episode_start: starts,
        context: model.context_len(),
        lstm_state: None,
        lengths: None,
        dropout_keys: keyed
            .then(|| (0..ROLLOUTS * (STEPS + 1)).map(|i| (i as u32).wrapping_mul(2_654_435_761)).collect()),
    };
    let vars = model.var_store().trainable_variables();
    let pass = || {
        let out = model.learn_forward(&batch, true).expect("bench batch has the model's shapes");
        let loss = out.logits.sum(Kind::Float) + out.values.sum(Kind::Float);
        loss.backward();
        for v in &vars {
            let mut g = v.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    };
    pass();
    fastest(8, 1, pass)
}

/// The short-episode batch: rollout `r`'s episode began `r % 3` steps before its first step, so
/// its windows fill 1 to 8 slots (of 32; at most 4 of 4).
fn short_start(r: usize, memory: usize) -> usize {
    memory - 1 - r % 3
}

/// Forward FLOPs of the short-episode batch as trimming computes it: the steps the windows read
/// embedded, and every window at the batch's longest filled length (one group), with its
/// `W_qkv pe + b`.
fn short_forward_flops(learn_embed: f64, ff: f64, memory: usize) -> (f64, f64) {
    let (mut steps_read, mut width) = (0.0, 0usize);
    for r in 0..ROLLOUTS as usize {
        let before = memory - 1 - short_start(r, memory);
        steps_read += (before + STEPS as usize + 1) as f64;
        width = width.max(before + STEPS as usize + 1);
    }
    let width = width.min(memory);
    let w = width as f64;
    let windows = (ROLLOUTS * (STEPS + 1)) as f64;
    (steps_read * learn_embed + windows * core_flops(w, ff) + 2.0 * w * D * 3.0 * D, steps_read)
}

fn main() {
    for memory in list("OMT_BENCH_MEMORY", &[32, 4]) {
        table(memory);
    }
}

/// The whole numbers of the comma-separated environment variable `name`, or `default` when it is unset
/// (a bench run can pick its rows: `OMT_BENCH_MEMORY=4 OMT_BENCH_THREADS=1`).
fn list(name: &str, default: &[usize]) -> Vec<usize> {
    match std::env::var(name) {
        Ok(v) => v
            .split(',')
            .map(|x| {
                x.trim().parse().unwrap_or_else(|_| panic!("{name}={v:?}: expected numbers such as 4,32"))
            })
            .collect(),
        Err(_) => default.to_vec(),
    }
}

/// The table of OMT-`memory`.
fn table(memory: usize) {
    let config = ModelConfig { kind: ModelKind::Omt, memory, ..Default::default() };
    let mut model = Model::new(&config, FEATURE_DIM, Device::Cpu).expect("the default omt config is valid");
    let ff = config.feedforward as f64;
    let t = memory as f64;
    let (embed, _) = embed_flops(FEATURE_DIM as f64, false);
    let (learn_embed, embed_data) = embed_flops(FEATURE_DIM as f64, true);
    let act_flops = embed + core_flops(t, ff);
    let s = (model.context_len() as i64 + STEPS + 1) as f64;
    let steps_embedded = ROLLOUTS as f64 * s;
    let windows = (ROLLOUTS * (STEPS + 1)) as f64;
    let time_qkv = 2.0 * t * D * 3.0 * D;
    let forward = steps_embedded * learn_embed + windows * core_flops(t, ff) + time_qkv;
    // Backward costs two forwards, except where the input is data (no input gradient there).
    let learn_flops = 3.0 * forward - steps_embedded * embed_data;
    let (short_forward, short_steps) = short_forward_flops(learn_embed, ff, memory);
    let short_learn_flops = 3.0 * short_forward - short_steps * embed_data;
    // Acting with episodes of 5 steps: windows of 1 to 5 slots, 3 on average.
    let short_act_flops = embed + (1..=5).map(|w| core_flops(w.min(memory) as f64, ff)).sum::<f64>() / 5.0;

    println!("omt-{memory}, F = {FEATURE_DIM}, T = {memory}, d = 300, 5 heads, ff = {ff} (1 thread: CPU time; 2: wall time)");
    println!(
        "{:<44} {:>7} {:>12} {:>12} {:>12} {:>7}",
        "measurement", "threads", "MFLOP", "GFLOP/s", "ms", "x floor"
    );
    for threads in list("OMT_BENCH_THREADS", &[1, 2]) {
        tch::set_num_threads(threads as i32);
        CPU_CLOCK.store(threads == 1, Ordering::Relaxed);
        let peak = matmul_gflops(1024, Precision::F32);
        let peak_bf16 = matmul_gflops(1024, Precision::Bf16);
        for (name, rate) in [("libtorch matmul 1024^3", peak), ("libtorch matmul 1024^3, bf16", peak_bf16)] {
            println!(
                "{:<44} {:>7} {:>12.1} {:>12.1} {:>12} {:>7}",
                name,
                threads,
                2.0 * 1024f64.powi(3) / 1e6,
                rate,
                "",
                ""
            );
        }
        let matvec = matvec_gflops();
        println!(
            "{:<44} {:>7} {:>12.2} {:>12.1} {:>12} {:>7}",
            "libtorch matvec 1x1280x512 (f_v, batch 1)",
            threads,
            2.0 * 1280.0 * 512.0 / 1e6,
            matvec,
            "",
            ""
        );
        let act = seconds_per_act(&model, 1, false, None);
        let act_floor = act_flops / (peak * 1e9);
        println!(
            "{:<44} {:>7} {:>12.2} {:>12.1} {:>12.3} {:>7.2}",
            "act: 1 env, 1 step (cached slots)",
            threads,
            act_flops / 1e6,
            act_flops / act / 1e9,
            act * 1e3,
            act / act_floor
        );
        let naive = seconds_per_act(&model, 1, true, None);
        let naive_flops = act_flops + (memory as f64 - 1.0) * embed;
        println!(
            "{:<44} {:>7} {:>12.2} {:>12.1} {:>12.3} {:>7.2}",
            format!("act after new weights ({memory} slots re-embedded)"),
            threads,
            naive_flops / 1e6,
            naive_flops / naive / 1e9,
            naive * 1e3,
            naive / (naive_flops / (peak * 1e9))
        );
        let act8 = seconds_per_act(&model, 8, false, None);
        println!(
            "{:<44} {:>7} {:>12.2} {:>12.1} {:>12.3} {:>7.2}",
            "act: 8 envs, 1 step (cached slots)",
            threads,
            8.0 * act_flops / 1e6,
            8.0 * act_flops / act8 / 1e9,
            act8 * 1e3,
            act8 / (8.0 * act_flops / (peak * 1e9))
        );
        let learn = seconds_per_learn(&model, full_start, false);
        let learn_floor = learn_flops / (peak * 1e9);
        println!(
            "{:<44} {:>7} {:>12.1} {:>12.1} {:>12.1} {:>7.2}",
            "learn: 16 rollouts x 5 steps, fwd + bwd",
            threads,
            learn_flops / 1e6,
            learn_flops / learn / 1e9,
            learn * 1e3,
            learn / learn_floor
        );
        for trim in [true, false] {
            model.set_window_trimming(trim);
            let how = if trim { "trimmed".to_owned() } else { format!("{memory} slots") };
            let act = seconds_per_act(&model, 1, false, Some(5));
            println!(
                "{:<44} {:>7} {:>12.2} {:>12.1} {:>12.3} {:>7.2}",
                format!("act: 1 env, episodes of 5 steps, {how}"),
                threads,
                short_act_flops / 1e6,
                short_act_flops / act / 1e9,
                act * 1e3,
                act / (short_act_flops / (peak * 1e9))
            );
            let learn = seconds_per_learn(&model, short_start, false);
            println!(
                "{:<44} {:>7} {:>12.1} {:>12.1} {:>12.1} {:>7.2}",
                format!("learn: short episodes (1-{} slots), {how}", memory.min(8)),
                threads,
                short_learn_flops / 1e6,
                short_learn_flops / learn / 1e9,
                learn * 1e3,
                learn / (short_learn_flops / (peak * 1e9))
            );
        }
        model.set_window_trimming(true);
        // Dropout masks from the actor's keys (the hash and the explicit attention they need), then the
        // learner's passes in bf16, each against the floor of its format.
        let rows: [LearnRow; 4] = [
            ("learn: 16 rollouts x 5 steps, keyed masks", learn_flops, full_start, true, Precision::F32),
            (
                "learn: short episodes, trimmed, keyed masks",
                short_learn_flops,
                short_start,
                true,
                Precision::F32,
            ),
            ("learn: 16 rollouts x 5 steps, bf16", learn_flops, full_start, false, Precision::Bf16),
            ("learn: short episodes, trimmed, bf16", short_learn_flops, short_start, false, Precision::Bf16),
        ];
        for (name, flops, start, keyed, precision) in rows {
            model.set_precision(precision);
            let rate = if precision == Precision::Bf16 { peak_bf16 } else { peak };
            let learn = seconds_per_learn(&model, start, keyed);
            println!(
                "{:<44} {:>7} {:>12.1} {:>12.1} {:>12.1} {:>7.2}",
                name,
                threads,
                flops / 1e6,
                flops / learn / 1e9,
                learn * 1e3,
                learn / (flops / (rate * 1e9))
            );
        }
        model.set_precision(Precision::F32);
    }
}

/// A learner row of the table: name, FLOPs, the episode starts, keyed masks, number format.
type LearnRow = (&'static str, f64, fn(usize, usize) -> usize, bool, Precision);

/// The full-memory batch: every rollout's episode began before its sequence.
fn full_start(_: usize, _: usize) -> usize {
    0
}
