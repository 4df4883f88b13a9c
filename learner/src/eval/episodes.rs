//! The evaluation's episodes: which ones ([`episode_list`]) and how they are acted ([`run_episodes`]).
//!
//! The list is a function of the rooms, the targets, the episode count and the seed only: the starts of
//! a (room, target) are drawn from an RNG keyed by (seed, room name, target), so adding rooms, sharding
//! over processes or changing the batch leaves every episode where it was. Actions are sampled from the
//! policy's softmax with an RNG keyed by (seed, room, target, rank), one per episode, never libtorch's
//! global generator, so an episode's actions depend only on its own observations and its own memory.
//! K episodes share one batched model call; a slot whose list has run out is fed an empty step that
//! clears its memory, so the batch keeps its shape K to the end.

use anyhow::{bail, Context, Result};
use omt_common::action::{Action, NUM_ACTIONS};
use omt_common::model::{ActOptions, ActOutput, Model, ObservationBatch};
use omt_common::objects::{ObjectId, OBJECT_NAMES};
use omt_sim::dataset::Dataset;
use omt_sim::offline::{spl, OfflineEnv, OfflineStep};
use omt_sim::rng::Rng;
use omt_sim::task::TaskConfig;
use tch::{Device, Kind};

use super::metrics::EpisodeRecord;

/// One episode to evaluate.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeSpec {
    /// Position in the whole list.
    pub index: usize,
    /// Room index into the dataset.
    pub room: usize,
    /// Target.
    pub target: ObjectId,
    /// Rank among the (room, target)'s episodes.
    pub rank: usize,
    /// Start state.
    pub start: usize,
    /// d* of the start (> 0).
    pub d_star: u32,
}

/// How the policy picks actions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ActPolicy {
    /// Environments per model call.
    pub envs: usize,
    /// The most likely action instead of a sample.
    pub greedy: bool,
    /// Dropout on while acting, as the reference code acts (its masks come from libtorch's generator).
    pub dropout: bool,
    /// The evaluation seed (keys the action RNG of each episode).
    pub seed: u64,
}

/// An episode's full course, for figures: its record, the states visited (start first) and, when
/// asked, the decoder's attention over slots at each step (`[T]` per step, slot 0 newest).
#[derive(Clone, Debug)]
pub struct EpisodeTrace {
    /// The record of `episodes.jsonl`.
    pub record: EpisodeRecord,
    /// States, the start first, then one per step.
    pub states: Vec<usize>,
    /// Attention per step (empty unless asked).
    pub attention: Vec<Vec<f32>>,
}

fn target_name(target: ObjectId) -> &'static str {
    OBJECT_NAMES.get(target as usize).copied().unwrap_or("?")
}

/// The episodes of `tasks` ((room index, target) pairs of `dataset`): `per_task` starts with d* > 0 each,
/// seeded by (seed, room name, target).
pub fn episode_list(
    dataset: &Dataset,
    tasks: &[(usize, ObjectId)],
    per_task: usize,
    seed: u64,
    task: &TaskConfig,
) -> Result<Vec<EpisodeSpec>> {
    let mut out = Vec::with_capacity(tasks.len() * per_task);
    let mut env = OfflineEnv::new(task.clone(), true);
    for &(room, target) in tasks {
        let data =
            dataset.rooms.get(room).with_context(|| format!("task room index {room} outside the dataset"))?;
        let mut rng = Rng::from_name(&format!("start/{}/{}", data.meta.scene, target_name(target)), seed);
        for rank in 0..per_task {
            let first = env.reset(data.clone(), target, None, &mut rng)?;
            out.push(EpisodeSpec {
                index: out.len(),
                room,
                target,
                rank,
                start: first.state,
                d_star: first.start_steps_to_goal,
            });
        }
    }
    Ok(out)
}

/// The RNG of one episode's actions.
fn action_rng(scene: &str, target: ObjectId, rank: usize, seed: u64) -> Rng {
    Rng::from_name(&format!("act/{scene}/{}/{rank}", target_name(target)), seed)
}

/// Picks an action from one row of logits: a softmax sample drawn with `rng` (computed here in f64,
/// so that it depends on this row alone), or the arg-max (lowest index on ties) when `greedy`.
pub fn pick(logits: &[f32], rng: &mut Rng, greedy: bool) -> usize {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if greedy {
        return logits.iter().position(|&l| l == max).unwrap_or(0);
    }
    let weights: Vec<f64> = logits.iter().map(|&l| f64::from(l - max).exp()).collect();
    let total: f64 = weights.iter().sum();
    let u = f64::from(rng.f32()) * total;
    let mut acc = 0.0;
    for (i, w) in weights.iter().enumerate() {
        acc += w;
        if u < acc {
            return i;
        }
    }
    // Rounding can leave u at the very top: the last action with weight.
    weights.iter().rposition(|&w| w > 0.0).unwrap_or(0)
}

/// An episode in progress in one batch slot.
struct Active {
    spec: EpisodeSpec,
    env: OfflineEnv,
    rng: Rng,
    actions: Vec<u8>,
    states: Vec<usize>,
    attention: Vec<Vec<f32>>,
    ret: f32,
    fresh: bool,
}

/// Runs `specs` with `model`, K = `policy.envs` at a time, and hands each finished episode to `done`
/// (in finishing order). With `trace`, the states and (for Transformer models) the attention of every
/// step are kept.
pub fn run_episodes(
    model: &Model,
    dataset: &Dataset,
    task: &TaskConfig,
    specs: &[EpisodeSpec],
    policy: ActPolicy,
    trace: bool,
    mut done: impl FnMut(EpisodeTrace) -> Result<()>,
) -> Result<()> {
    if specs.is_empty() {
        return Ok(());
    }
    if policy.envs == 0 {
        bail!("--envs 0: use at least 1 environment per model call");
    }
    let k = policy.envs.min(specs.len());
    let attention = trace && model.has_attention();
    let mut state = model.new_actor_state(k)?;
    let mut pending = specs.iter();
    let mut start_next =
        || pending.next().map(|spec| start_episode(dataset, task, spec, policy.seed)).transpose();
    let mut slots: Vec<Option<Active>> = Vec::with_capacity(k);
    for _ in 0..k {
        slots.push(start_next()?);
    }
    let mut batch = ObservationBatch::new(k, dataset.feature_dim());
    while slots.iter().any(Option::is_some) {
        fill_batch(&mut batch, &mut slots)?;
        let tensors = batch.tensors(model.var_store().device());
        let out = model.act(
            &mut state,
            &tensors.observations(),
            ActOptions { dropout: policy.dropout, attention },
        )?;
        let (logits, att) = read_outputs(&out)?;
        for (i, slot) in slots.iter_mut().enumerate() {
            let Some(a) = slot else { continue };
            let row = &logits[i * NUM_ACTIONS..(i + 1) * NUM_ACTIONS];
            let index = pick(row, &mut a.rng, policy.greedy);
            let action = Action::from_index(index).context("the policy head has 9 outputs")?;
            let step = a.env.step(action)?;
            a.actions.push(index as u8);
            a.ret += step.reward;
            if trace {
                a.states.push(step.state);
                if let Some(att) = &att {
                    let t = att.len() / k;
                    a.attention.push(att[i * t..(i + 1) * t].to_vec());
                }
            }
            if step.terminated || step.truncated {
                let Some(finished) = slot.take() else { continue };
                done(finish_episode(dataset, finished, &step))?;
                *slot = start_next()?;
            }
        }
    }
    Ok(())
}

/// Resets an environment to the start of `spec`, with its own action RNG of `seed`.
fn start_episode(dataset: &Dataset, task: &TaskConfig, spec: &EpisodeSpec, seed: u64) -> Result<Active> {
    let spec = spec.clone();
    let room = dataset.rooms.get(spec.room).with_context(|| format!("episode room index {}", spec.room))?;
    let mut env = OfflineEnv::new(task.clone(), true);
    let mut unused = Rng::new(0);
    env.reset(room.clone(), spec.target, Some(spec.start), &mut unused)?;
    let rng = action_rng(&room.meta.scene, spec.target, spec.rank, seed);
    Ok(Active {
        states: vec![spec.start],
        spec,
        env,
        rng,
        actions: Vec::new(),
        attention: Vec::new(),
        ret: 0.0,
        fresh: true,
    })
}

/// Writes each slot's current observation into its row of `batch` (zeros for an empty slot).
fn fill_batch(batch: &mut ObservationBatch, slots: &mut [Option<Active>]) -> Result<()> {
    for (i, slot) in slots.iter_mut().enumerate() {
        let row = batch.row(i).context("one row per slot")?;
        match slot {
            Some(a) => {
                a.env.feature_into(row.feature);
                for (out, v) in row.grid.iter_mut().zip(a.env.grid().iter().flatten()) {
                    *out = *v;
                }
                row.target.copy_from_slice(a.env.target_vector());
                *row.start = a.fresh;
                a.fresh = false;
            }
            None => row.clear(),
        }
    }
    Ok(())
}

/// The logits `[K x 9]` and, when returned, the attention `[K x T]` of one model call, flat on the CPU.
fn read_outputs(out: &ActOutput) -> Result<(Vec<f32>, Option<Vec<f32>>)> {
    let logits =
        Vec::<f32>::try_from(out.logits.to_device(Device::Cpu).to_kind(Kind::Float).contiguous().view([-1]))
            .context("reading the policy logits")?;
    let att = match &out.attention {
        Some(a) => Some(
            Vec::<f32>::try_from(a.to_device(Device::Cpu).contiguous().view([-1]))
                .context("reading the attention")?,
        ),
        None => None,
    };
    Ok((logits, att))
}

/// The record of an episode that ended with `step`.
fn finish_episode(dataset: &Dataset, finished: Active, step: &OfflineStep) -> EpisodeTrace {
    let moves = step.steps - u32::from(step.terminated);
    let room = &dataset.rooms[finished.spec.room];
    let s = finished.spec.start;
    let record = EpisodeRecord {
        index: finished.spec.index,
        scene: room.meta.scene.clone(),
        room_type: room.meta.room_type.name().to_owned(),
        target: target_name(finished.spec.target).to_owned(),
        rank: finished.spec.rank,
        start: s,
        start_label: room.states.get(s).map_or_else(String::new, |st| st.label()),
        d_star: finished.spec.d_star,
        length: step.steps,
        moves,
        success: step.success,
        spl: spl(step.success, step.start_steps_to_goal, moves),
        episode_return: finished.ret,
        actions: finished.actions,
    };
    EpisodeTrace { record, states: finished.states, attention: finished.attention }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampling_follows_the_softmax_and_greedy_takes_the_arg_max() {
        let logits = [0.0f32, (3.0f32).ln(), f32::NEG_INFINITY, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert_eq!(pick(&logits, &mut Rng::new(0), true), 1);
        assert_eq!(pick(&[1.0; 9], &mut Rng::new(0), true), 0, "ties: the lowest index");
        let mut rng = Rng::new(7);
        let mut counts = [0usize; 9];
        for _ in 0..22_000 {
            counts[pick(&logits, &mut rng, false)] += 1;
        }
        // Weights 1, 3, 0, 1 x 6: probability 3/10 for action 1, 1/10 for the others, never action 2.
        assert_eq!(counts[2], 0);
        assert!((6200..7000).contains(&counts[1]), "{counts:?}");
        assert!(
            counts.iter().enumerate().all(|(i, &c)| i == 1 || i == 2 || (1900..2500).contains(&c)),
            "{counts:?}"
        );
    }

    #[test]
    fn the_same_rng_gives_the_same_actions() {
        let logits = [0.3f32, -1.0, 2.0, 0.1, 0.0, 0.5, -0.2, 0.9, 0.0];
        let a: Vec<usize> = {
            let mut r = action_rng("FloorPlan22", 14, 3, 0);
            (0..50).map(|_| pick(&logits, &mut r, false)).collect()
        };
        let mut r = action_rng("FloorPlan22", 14, 3, 0);
        assert_eq!(a, (0..50).map(|_| pick(&logits, &mut r, false)).collect::<Vec<_>>());
        let mut other = action_rng("FloorPlan22", 14, 4, 0);
        assert_ne!(a, (0..50).map(|_| pick(&logits, &mut other, false)).collect::<Vec<_>>());
    }
}
