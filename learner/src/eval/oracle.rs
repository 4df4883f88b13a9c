//! `omt-learner oracle`: the full-knowledge ceiling of a reward setting. Every learned SR and SPL is
//! read against what the best possible policy under the same rooms, reward and discount achieves, and
//! that policy also says whether the reward by itself makes giving up (an immediate Done) optimal.
//!
//! A room with one target is a finite deterministic MDP, except that the S_bbox term of eq. 6 pays a
//! move only when the target's box is larger than any seen before in the episode
//! ([`omt_sim::task::Episode::step`]): the reward is Markov in (state, largest area so far), not in
//! the state alone. [`RoomMdp`] holds the room's moves and the rewards of the task rules, computed by
//! stepping the env's own [`Episode`] into every state; [`solve`] computes the optimal values of the
//! augmented MDP exactly. The largest area only rises and only the room's distinct target areas occur,
//! so the levels are solved from the highest down: at each level a move either stays on it or jumps
//! to a solved higher level, whose value is then a constant. The greedy policy is then acted in the
//! real [`OfflineEnv`] on the start list of `omt-learner eval` ([`crate::eval::episodes::episode_list`]),
//! each step checked against the model, and scored with eval's metrics (docs/evaluation.md).

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use indicatif::ProgressBar;
use omt_common::action::{Action, NUM_ACTIONS};
use omt_common::config::Config;
use omt_common::objects::{ObjectId, RoomType, OBJECT_NAMES};
use omt_sim::dataset::RoomData;
use omt_sim::offline::{spl, OfflineEnv};
use omt_sim::render::Detection;
use omt_sim::rng::Rng;
use omt_sim::task::{Episode, TaskConfig};
use omt_sim::world::MOVES;
use serde::{Deserialize, Serialize};

use crate::eval::episodes::{episode_list, EpisodeSpec};
use crate::eval::metrics::{breakdown, markdown, Breakdown, EpisodeRecord, LONG_EPISODE_D};
use crate::eval::{eval_task, open_rooms, resolve_scenes, PAPER_EPISODES};

/// Q values closer than this to the best count as tied; ties go to the lowest action index (the
/// reference order: moves before Done). Values are O(1) and f64, so only paths that differ beyond
/// about 75 steps at gamma 0.7 fall under it.
pub const TIE_TOLERANCE: f64 = 1e-12;

/// Largest gap allowed between V*(start) and the discounted return the greedy policy collects in the
/// environment (a larger one is reported as a disagreement of model and environment).
pub const VALUE_CHECK_TOLERANCE: f64 = 1e-9;

/// A room and target that the solver cannot take, or a solve that did not settle.
#[derive(Debug, thiserror::Error)]
pub enum OracleError {
    /// The room's tables do not fit together.
    #[error("the room's tables disagree: {0}")]
    Room(String),
    /// A reward rule the level-by-level solve does not assume (a new largest box must pay at least
    /// what any other move pays).
    #[error("reward rules outside the solver's assumption: {0}")]
    Rewards(String),
    /// The discount is not in (0, 1].
    #[error("gamma {0} is not a discount in (0, 1]")]
    Gamma(f64),
    /// The value updates did not stop (never seen; a bug guard).
    #[error("value iteration did not reach its fixpoint after {0} state updates")]
    NoFixpoint(u64),
}

/// One (room, target) as an MDP over states, with the rewards of the task rules.
#[derive(Clone, Debug, PartialEq)]
pub struct RoomMdp {
    /// Successor of each state per movement action 0..8 (a blocked move stays).
    pub next: Vec<[u32; MOVES]>,
    /// S_bbox of each state: the target's largest box share (0 when none is in view).
    pub area: Vec<f32>,
    /// Reward of a move into the state when its box is larger than any seen before.
    pub up_reward: Vec<f32>,
    /// Reward of a move into the state otherwise.
    pub flat_reward: Vec<f32>,
    /// Reward of Done in the state.
    pub done_reward: Vec<f32>,
    /// Whether Done in the state succeeds.
    pub success: Vec<bool>,
    /// `env.progress_reward`'s part of move rewards, when it is on.
    pub progress: Option<ProgressReward>,
}

/// The progress reward (`env.progress_reward`): a move x -> t pays
/// `clip(raw(t) + reward x (dist[x] - dist[t]))`, the same sum in the same order as
/// [`Episode::step_with_progress`], so the oracle's rewards equal the environment's bit for bit.
#[derive(Clone, Debug, PartialEq)]
pub struct ProgressReward {
    /// Reward per action of progress.
    pub reward: f32,
    /// Whether the sum is clipped to [-1, 1].
    pub clip: bool,
    /// Goal distance of each state in actions (-1 = unknown or unreachable: no progress counted).
    pub dist: Vec<i32>,
    /// Unclipped [`RoomMdp::up_reward`].
    pub up_raw: Vec<f32>,
    /// Unclipped [`RoomMdp::flat_reward`].
    pub flat_raw: Vec<f32>,
}

/// What one action does in the augmented MDP.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// The state after it.
    pub state: usize,
    /// The best-area level after it.
    pub level: usize,
    /// Its reward.
    pub reward: f32,
    /// Done was taken.
    pub done: bool,
}

/// Runs the env's own episode rules for one step into `dets` with `best` as the largest area so far:
/// the reward and the largest area after the step.
fn rule(
    task: &TaskConfig,
    target: ObjectId,
    action: Action,
    dets: &[Detection],
    w: usize,
    h: usize,
    best: f32,
) -> (f32, f32, bool) {
    let mut episode = Episode::new(target, u32::MAX);
    episode.best_area = best;
    let out = episode.step(task, action, dets, w, h);
    (out.reward, episode.best_area, out.success)
}

impl RoomMdp {
    /// The MDP of `target` over a room given by its transition table (next state per move, -1 =
    /// blocked, as datasets store it) and each state's boxes in a `width` x `height` image. Every
    /// reward comes from [`Episode::step`] under `task`.
    pub fn new(
        transitions: &[[i32; MOVES]],
        detections: &[&[Detection]],
        target: ObjectId,
        task: &TaskConfig,
        width: usize,
        height: usize,
    ) -> Result<RoomMdp, OracleError> {
        let n = transitions.len();
        if detections.len() != n {
            return Err(OracleError::Room(format!("{n} transition rows but {} box lists", detections.len())));
        }
        let mut next = Vec::with_capacity(n);
        for (s, row) in transitions.iter().enumerate() {
            let mut out = [0u32; MOVES];
            for (o, &t) in out.iter_mut().zip(row) {
                *o = match t {
                    -1 => s as u32,
                    t if t >= 0 && (t as usize) < n => t as u32,
                    t => return Err(OracleError::Room(format!("state {s} moves to {t}, outside 0..{n}"))),
                };
            }
            next.push(out);
        }
        let mut mdp = RoomMdp {
            next,
            area: Vec::with_capacity(n),
            up_reward: Vec::with_capacity(n),
            flat_reward: Vec::with_capacity(n),
            done_reward: Vec::with_capacity(n),
            success: Vec::with_capacity(n),
            progress: None,
        };
        let raw_task = TaskConfig { clip_rewards: false, ..task.clone() };
        let mut progress = (task.progress_reward != 0.0).then(|| ProgressReward {
            reward: task.progress_reward,
            clip: task.clip_rewards,
            dist: vec![-1; n],
            up_raw: Vec::with_capacity(n),
            flat_raw: Vec::with_capacity(n),
        });
        for (s, dets) in detections.iter().enumerate() {
            let (up, area, _) = rule(task, target, Action::MoveAhead, dets, width, height, 0.0);
            let (flat, after, _) = rule(task, target, Action::MoveAhead, dets, width, height, area);
            let (done, _, success) = rule(task, target, Action::Done, dets, width, height, area);
            if after.to_bits() != area.to_bits() || area.is_nan() || area < 0.0 {
                return Err(OracleError::Rewards(format!("state {s}: area {area} then {after}")));
            }
            if area > 0.0 && up < flat {
                return Err(OracleError::Rewards(format!(
                    "state {s}: a new largest box pays {up}, less than an ordinary step ({flat})"
                )));
            }
            if let Some(p) = &mut progress {
                let (up, area, _) = rule(&raw_task, target, Action::MoveAhead, dets, width, height, 0.0);
                let (flat, _, _) = rule(&raw_task, target, Action::MoveAhead, dets, width, height, area);
                p.up_raw.push(if area > 0.0 { up } else { flat });
                p.flat_raw.push(flat);
            }
            mdp.area.push(area);
            mdp.up_reward.push(if area > 0.0 { up } else { flat });
            mdp.flat_reward.push(flat);
            mdp.done_reward.push(done);
            mdp.success.push(success);
        }
        mdp.progress = progress;
        Ok(mdp)
    }

    /// Sets the goal distances (actions to a state where the target is visible, -1 = unreachable) that
    /// the progress reward counts; without them, or with it off, moves pay no progress.
    pub fn set_goal_distance(&mut self, dist: &[i32]) -> Result<(), OracleError> {
        if dist.len() != self.num_states() {
            return Err(OracleError::Room(format!(
                "{} goal distances for {} states",
                dist.len(),
                self.num_states()
            )));
        }
        if let Some(p) = &mut self.progress {
            p.dist.copy_from_slice(dist);
        }
        Ok(())
    }

    /// The reward of a move from `x` into `t`, on a new largest box (`up`) or not.
    fn move_reward(&self, x: usize, t: usize, up: bool) -> f32 {
        match &self.progress {
            None => {
                if up {
                    self.up_reward[t]
                } else {
                    self.flat_reward[t]
                }
            }
            Some(p) => {
                let raw = if up { p.up_raw[t] } else { p.flat_raw[t] };
                let (a, b) = (p.dist[x], p.dist[t]);
                let progress = if a >= 0 && b >= 0 { a - b } else { 0 };
                let r = raw + p.reward * progress as f32;
                if p.clip {
                    r.clamp(-1.0, 1.0)
                } else {
                    r
                }
            }
        }
    }

    /// The MDP of `target` in a built room under `task`.
    pub fn from_room(room: &RoomData, target: ObjectId, task: &TaskConfig) -> Result<RoomMdp, OracleError> {
        let dets: Vec<&[Detection]> = (0..room.num_states()).map(|i| room.detections(i)).collect();
        let (w, h) = (room.meta.key.render.width, room.meta.key.render.height);
        let mut mdp = RoomMdp::new(&room.transitions, &dets, target, task, w, h)?;
        if let Some(dist) = room.goal_row(target) {
            mdp.set_goal_distance(dist)?;
        }
        Ok(mdp)
    }

    /// Number of states.
    pub fn num_states(&self) -> usize {
        self.next.len()
    }
}

/// The exact optimal values of a [`RoomMdp`] over (state, best-area level).
#[derive(Clone, Debug)]
pub struct Solved {
    /// The MDP.
    pub mdp: RoomMdp,
    /// The discount.
    pub gamma: f64,
    /// Best-area levels: 0 (no box seen yet) first, then the room's distinct positive target areas,
    /// ascending.
    pub levels: Vec<f32>,
    /// The level of each state's own area.
    level_of: Vec<u32>,
    /// V*(s, level_of[s]): the value where a move that makes s's box the largest lands.
    own: Vec<f64>,
    /// Per state, (level, V*) from the top level down; an entry holds for every level down to the
    /// next entry's (a value changes from one level to the next only where it rose).
    history: Vec<Vec<(u32, f64)>>,
    /// State value updates the solve took, all levels together.
    pub updates: u64,
    /// Bellman evaluations of a state, all levels together.
    pub evaluations: u64,
}

/// Predecessors of each state (CSR: `preds[offsets[s]..offsets[s + 1]]`), without repeats.
fn predecessors(next: &[[u32; MOVES]]) -> (Vec<usize>, Vec<u32>) {
    let n = next.len();
    let mut lists: Vec<Vec<u32>> = vec![Vec::new(); n];
    for (s, row) in next.iter().enumerate() {
        for &t in row {
            let list = &mut lists[t as usize];
            if list.last() != Some(&(s as u32)) {
                list.push(s as u32);
            }
        }
    }
    let mut offsets = Vec::with_capacity(n + 1);
    offsets.push(0);
    let mut preds = Vec::new();
    for mut l in lists {
        l.dedup();
        preds.extend_from_slice(&l);
        offsets.push(preds.len());
    }
    (offsets, preds)
}

/// The distinct largest-target areas of the states, ascending from 0 (the levels of [`solve`]), each
/// state's level and the states of each level.
fn area_levels(area: &[f32]) -> (Vec<f32>, Vec<u32>, Vec<Vec<u32>>) {
    let mut levels: Vec<f32> = area.iter().copied().filter(|&a| a > 0.0).collect();
    levels.push(0.0);
    levels.sort_by(f32::total_cmp);
    levels.dedup();
    let level_of: Vec<u32> =
        area.iter().map(|a| levels.binary_search_by(|l| l.total_cmp(a)).map_or(0, |i| i as u32)).collect();
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); levels.len()];
    for (s, &l) in level_of.iter().enumerate() {
        members[l as usize].push(s as u32);
    }
    (levels, level_of, members)
}

/// Solves `mdp` under discount `gamma` exactly.
///
/// Level by level from the highest: a move into state s' from level l pays `up_reward[s']` and lands
/// on s''s own level when s''s area exceeds level l's, else `flat_reward[s']` on level l; Done pays
/// `done_reward` and ends. Each level starts from a lower bound of its values (Done everywhere on the
/// top level; the level above's values below it, as a lower largest area never pays less) and raises
/// values through a worklist of states whose successors rose, until none rises. The stop is the exact
/// fixpoint of the (f64) Bellman equations, not a tolerance: values only rise, float rounding is
/// monotone, and the optimum ends every episode within a finite path, so the updates stop. The horizon
/// is infinite (discounted): the episode caps play no part in the values.
pub fn solve(mdp: RoomMdp, gamma: f64) -> Result<Solved, OracleError> {
    if !(gamma > 0.0 && gamma <= 1.0) {
        return Err(OracleError::Gamma(gamma));
    }
    let n = mdp.num_states();
    let (levels, level_of, members) = area_levels(&mdp.area);
    let (offsets, preds) = predecessors(&mdp.next);
    let limit =
        1_000_000u64.saturating_add((n as u64).saturating_mul(levels.len() as u64).saturating_mul(64));

    let top = levels.len() - 1;
    let mut value: Vec<f64> = mdp.done_reward.iter().map(|&r| f64::from(r)).collect();
    let mut own = vec![f64::NAN; n];
    let mut history: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n];
    let mut queued = vec![false; n];
    let mut changed = vec![false; n];
    let mut queue: VecDeque<u32> = VecDeque::new();
    let (mut updates, mut evaluations) = (0u64, 0u64);
    for level in (0..=top).rev() {
        let mut touched: Vec<u32> = Vec::new();
        if level == top {
            queue.extend(0..n as u32);
            queued.iter_mut().for_each(|q| *q = true);
            touched.extend(0..n as u32);
            changed.iter_mut().for_each(|c| *c = true);
        } else {
            // Only moves into the states whose area is the level above's changed (they now pay S_bbox).
            for &s in &members[level + 1] {
                for &p in &preds[offsets[s as usize]..offsets[s as usize + 1]] {
                    if !queued[p as usize] {
                        queued[p as usize] = true;
                        queue.push_back(p);
                    }
                }
            }
        }
        while let Some(x) = queue.pop_front() {
            let x = x as usize;
            queued[x] = false;
            evaluations += 1;
            let best = bellman(&mdp, gamma, &level_of, &own, &value, x, level);
            if best > value[x] {
                value[x] = best;
                updates += 1;
                if updates > limit {
                    return Err(OracleError::NoFixpoint(updates));
                }
                if !changed[x] {
                    changed[x] = true;
                    touched.push(x as u32);
                }
                for &p in &preds[offsets[x]..offsets[x + 1]] {
                    if !queued[p as usize] {
                        queued[p as usize] = true;
                        queue.push_back(p);
                    }
                }
            }
        }
        for &x in &touched {
            changed[x as usize] = false;
            history[x as usize].push((level as u32, value[x as usize]));
        }
        for &s in &members[level] {
            own[s as usize] = value[s as usize];
        }
    }
    Ok(Solved { mdp, gamma, levels, level_of, own, history, updates, evaluations })
}

/// The best of Done and the moves from `x` on `level`, with `value` the level's values and `own`
/// the solved values of the higher levels.
fn bellman(
    mdp: &RoomMdp,
    gamma: f64,
    level_of: &[u32],
    own: &[f64],
    value: &[f64],
    x: usize,
    level: usize,
) -> f64 {
    let mut best = f64::from(mdp.done_reward[x]);
    for &t in &mdp.next[x] {
        let t = t as usize;
        let q = if level_of[t] as usize > level {
            f64::from(mdp.move_reward(x, t, true)) + gamma * own[t]
        } else {
            f64::from(mdp.move_reward(x, t, false)) + gamma * value[t]
        };
        if q > best {
            best = q;
        }
    }
    best
}

impl Solved {
    /// V*(state, level).
    pub fn value(&self, state: usize, level: usize) -> f64 {
        let h = &self.history[state];
        // Entries run from the top level down; the one that holds is the last at or above `level`.
        let i = h.partition_point(|&(l, _)| l as usize >= level);
        h[i.saturating_sub(1)].1
    }

    /// The level whose area is `area` (0 for an area that is no level).
    pub fn level_of_area(&self, area: f32) -> usize {
        self.levels.binary_search_by(|l| l.total_cmp(&area)).unwrap_or(0)
    }

    /// What `action` does from `state` on `level`.
    pub fn step(&self, state: usize, level: usize, action: Action) -> Transition {
        if action == Action::Done {
            return Transition { state, level, reward: self.mdp.done_reward[state], done: true };
        }
        let t = self.mdp.next[state][action as usize] as usize;
        let own = self.level_of[t] as usize;
        if own > level {
            Transition { state: t, level: own, reward: self.mdp.move_reward(state, t, true), done: false }
        } else {
            Transition { state: t, level, reward: self.mdp.move_reward(state, t, false), done: false }
        }
    }

    /// Q*(state, level, a) for the nine actions in the reference order.
    pub fn q(&self, state: usize, level: usize) -> [f64; NUM_ACTIONS] {
        let mut q = [0f64; NUM_ACTIONS];
        for (a, out) in Action::ALL.iter().zip(q.iter_mut()) {
            let t = self.step(state, level, *a);
            *out = f64::from(t.reward)
                + if t.done {
                    0.0
                } else if t.level > level {
                    self.gamma * self.own[t.state]
                } else {
                    self.gamma * self.value(t.state, level)
                };
        }
        q
    }

    /// The greedy action: the best Q, ties (within [`TIE_TOLERANCE`]) to the lowest index.
    pub fn greedy(&self, state: usize, level: usize) -> Action {
        greedy_of(&self.q(state, level))
    }

    /// Whether Done is an optimal first action: Q*(state, level, Done) >= every move's Q* (less
    /// [`TIE_TOLERANCE`]).
    pub fn done_preferred(&self, state: usize, level: usize) -> bool {
        let q = self.q(state, level);
        let moves = q[..MOVES].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        q[Action::Done as usize] >= moves - TIE_TOLERANCE
    }

    /// The largest |V - max_a Q| over every state and level: 0 at the exact fixpoint (for tests; it
    /// costs a full sweep of every level).
    pub fn residual(&self) -> f64 {
        let mut worst = 0f64;
        for level in 0..self.levels.len() {
            for s in 0..self.mdp.num_states() {
                let best = self.q(s, level).iter().copied().fold(f64::NEG_INFINITY, f64::max);
                worst = worst.max((best - self.value(s, level)).abs());
            }
        }
        worst
    }
}

/// The lowest index whose Q is within [`TIE_TOLERANCE`] of the best.
fn greedy_of(q: &[f64; NUM_ACTIONS]) -> Action {
    let best = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let i = q.iter().position(|&v| v >= best - TIE_TOLERANCE).unwrap_or(NUM_ACTIONS - 1);
    Action::ALL[i]
}

/// What `omt-learner oracle` is asked to do (its command line).
#[derive(Clone, Debug, PartialEq, clap::Args)]
pub struct OracleArgs {
    /// The run's config: its [env] rewards and visibility distance, a3c.gamma, env.eval_episode_cap and the
    /// dataset folder.
    #[arg(long)]
    pub config: PathBuf,
    /// The dataset folder (default: env.dataset_dir of the config).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Rooms, as for eval: eval (22-26 of each type), train, val, all, a room type, or room names.
    #[arg(long, num_args = 1.., default_values_t = vec!["eval".to_string()])]
    pub scenes: Vec<String>,
    /// Episodes per (room, target) (the paper: 250).
    #[arg(long, default_value_t = PAPER_EPISODES)]
    pub episodes: usize,
    /// Seed of the starts (the same starts as eval --seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write summary.json, summary.md and episodes.jsonl here (nothing is written without).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// One greedy episode: eval's record plus what the oracle knows of its start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OracleRecord {
    /// The record as `omt-learner eval` writes it (`return` is the sum of the run's rewards).
    #[serde(flatten)]
    pub episode: EpisodeRecord,
    /// V*(start) under the run's reward and gamma.
    pub value: f64,
    /// Q*(start, Done).
    pub q_done: f64,
    /// Whether Done is an optimal first action.
    pub done_preferred: bool,
    /// The discounted return the greedy episode collected (equals `value` unless capped).
    pub discounted_return: f64,
}

/// The share of starts where the optimum prefers an immediate Done, for one group.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DoneShare {
    /// Group name (`all`, a room type, or `type / target`).
    pub group: String,
    /// Starts (episodes) in the group.
    pub starts: usize,
    /// Percent of them where Done is an optimal first action.
    pub done_preferred: Option<f64>,
    /// Percent of them where the optimum walks first (collecting S_bbox) and then gives up with a
    /// failed Done. With SR and `done_preferred` it makes 100 % (no episode is capped; exact ties of
    /// Done with a move aside, which the greedy policy breaks towards the move).
    pub late_give_up: Option<f64>,
    /// Mean V*(start).
    pub mean_value: Option<f64>,
}

/// The reward setting the oracle solved for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RewardSetting {
    /// Discount (`a3c.gamma`).
    pub gamma: f64,
    /// Rewards clipped to [-1, 1] (`env.clip_rewards`).
    pub clip_rewards: bool,
    /// S_bbox factor (`env.bbox_reward_scale`).
    pub bbox_reward_scale: f32,
    /// Reward of an ordinary step (after clipping).
    pub step_reward: f32,
    /// Reward of a success (after clipping).
    pub success_reward: f32,
    /// Reward of a failed Done (clipped when the run clips).
    pub failed_done_reward: f32,
    /// Visibility distance of the rooms (metres).
    pub visibility_distance: f32,
    /// Reward per action of progress (`env.progress_reward`; 0 = off).
    #[serde(default)]
    pub progress_reward: f32,
}

/// What the solves took.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SolverStats {
    /// How the values were computed.
    pub method: String,
    /// Stopping tolerance on value changes: 0, the exact fixpoint.
    pub tolerance: f64,
    /// Q values this close count as tied (lowest action index wins).
    pub tie_tolerance: f64,
    /// States of the largest room.
    pub max_states: usize,
    /// Largest number of best-area levels of a (room, target).
    pub max_levels: usize,
    /// Mean number of levels.
    pub mean_levels: f64,
    /// State value updates, all tasks.
    pub updates: u64,
    /// Bellman evaluations, all tasks.
    pub evaluations: u64,
    /// Seconds spent solving.
    pub solve_s: f64,
}

/// What `omt-learner oracle` reports (`summary.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OracleSummary {
    /// `oracle`.
    pub label: String,
    /// The config file.
    pub config: PathBuf,
    /// Its preset.
    pub preset: String,
    /// The rewards and discount solved for.
    pub rewards: RewardSetting,
    /// The start seed.
    pub seed: u64,
    /// Episodes per (room, target).
    pub episodes_per_task: usize,
    /// Rooms.
    pub scenes: Vec<String>,
    /// (room, target) pairs.
    pub tasks: usize,
    /// Step cap of the greedy episodes (`env.eval_episode_cap`).
    pub episode_cap: u32,
    /// Episodes.
    pub episodes: usize,
    /// Steps of all episodes.
    pub steps: u64,
    /// Episodes that reached the cap (the optimum never wanders, so 0 is expected).
    pub capped: usize,
    /// Largest |V*(start) - discounted return| over the episodes that ended with Done.
    pub max_value_gap: f64,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// The solves.
    pub solver: SolverStats,
    /// SR and SPL of all episodes, as eval reports them.
    pub all: Breakdown,
    /// SR and SPL of the episodes with d* >= 5.
    pub long: Breakdown,
    /// Immediate-Done share overall, per room type, per target.
    pub immediate_done: Vec<DoneShare>,
    /// Where the files were written.
    pub out_dir: Option<PathBuf>,
}

fn target_name(target: ObjectId) -> &'static str {
    OBJECT_NAMES.get(target as usize).copied().unwrap_or("?")
}

/// Progress: a bar over the (room, target) tasks on a terminal, a log line every few seconds otherwise.
struct Progress {
    bar: ProgressBar,
    total: usize,
    started: Instant,
    last_log: Instant,
}

impl Progress {
    fn new(total: usize) -> Progress {
        let bar = omt_common::cli::terminal_bar(
            total as u64,
            "{elapsed_precise} [{wide_bar}] {pos}/{len} tasks ETA {eta} {msg}",
        );
        let now = Instant::now();
        Progress { bar, total, started: now, last_log: now }
    }

    fn done(&mut self, done: usize, what: &str, successes: usize, episodes: usize) {
        let msg = format!("{what}, SR {:.1}%", 100.0 * successes as f64 / episodes.max(1) as f64);
        self.bar.set_position(done as u64);
        self.bar.set_message(msg.clone());
        if self.bar.is_hidden() && (self.last_log.elapsed() >= Duration::from_secs(5) || done == self.total) {
            self.last_log = Instant::now();
            let secs = self.started.elapsed().as_secs_f64();
            let eta = secs / done.max(1) as f64 * (self.total - done) as f64;
            tracing::info!("oracle: {done}/{} tasks, {msg}, {secs:.0} s, ETA {eta:.0} s", self.total);
        }
    }
}

/// Solves every (room, target) of `args`, acts the greedy policies on eval's starts, and returns (and,
/// with `--out`, writes) the summary.
pub fn oracle(args: &OracleArgs) -> Result<OracleSummary> {
    let started = Instant::now();
    if args.episodes == 0 {
        bail!("--episodes 0: act at least 1 episode per (room, target) (the paper: {PAPER_EPISODES})");
    }
    let config = Config::load(&args.config).with_context(|| format!("--config {}", args.config.display()))?;
    let scenes = resolve_scenes(&args.scenes)?;
    let dir = args.dataset.clone().unwrap_or_else(|| config.env.dataset_dir.clone());
    let dataset = Arc::new(open_rooms(&dir, &scenes)?);
    let tasks = dataset.tasks();
    if tasks.is_empty() {
        bail!("the rooms {} have none of their type's targets (fix: pick other --scenes)", scenes.join(", "));
    }
    // The starts are exactly eval's; the rewards are the run's (the learner's view: scaled, clipped).
    let eval = eval_task(&config, &dataset)?;
    let specs = episode_list(&dataset, &tasks, args.episodes, args.seed, &eval)?;
    let task = TaskConfig::of_env(&config.env);
    let gamma = config.a3c.gamma;
    tracing::info!(
        "oracle: {} (room, target) tasks in {} rooms, {} starts each, gamma {gamma}, clip {}, S_bbox x{}, cap {}",
        tasks.len(),
        scenes.len(),
        args.episodes,
        task.clip_rewards,
        task.bbox_reward_scale,
        task.max_steps_eval
    );

    let mut progress = Progress::new(tasks.len());
    let mut tally = Tally::new(specs.len());
    for (k, &(room_index, target)) in tasks.iter().enumerate() {
        let room = &dataset.rooms[room_index];
        let what = format!("{} / {}", room.meta.scene, target_name(target));
        let starts = specs.iter().filter(|s| s.room == room_index && s.target == target);
        tally.solve_and_act(&what, room, target, &task, gamma, starts, tasks.len())?;
        progress.done(k + 1, &what, tally.successes, tally.records.len());
    }
    progress.bar.finish_and_clear();
    let Tally { mut records, stats, capped, max_gap, .. } = tally;
    if max_gap > VALUE_CHECK_TOLERANCE {
        bail!(
            "the greedy episodes collected up to {max_gap:e} less or more than V*(start): the oracle's model and the environment disagree (a bug: please report it)"
        );
    }
    records.sort_by_key(|r| r.episode.index);
    let episodes: Vec<EpisodeRecord> = records.iter().map(|r| r.episode.clone()).collect();
    let summary = OracleSummary {
        label: "oracle".to_owned(),
        config: args.config.clone(),
        preset: config.preset.name().to_owned(),
        rewards: RewardSetting::of(&task, gamma),
        seed: args.seed,
        episodes_per_task: args.episodes,
        scenes,
        tasks: tasks.len(),
        episode_cap: task.max_steps_eval,
        episodes: records.len(),
        steps: episodes.iter().map(|e| u64::from(e.length)).sum(),
        capped,
        max_value_gap: max_gap,
        elapsed_s: started.elapsed().as_secs_f64(),
        solver: stats,
        all: breakdown(&episodes, 0),
        long: breakdown(&episodes, LONG_EPISODE_D),
        immediate_done: done_shares(&records),
        out_dir: args.out.clone(),
    };
    if let Some(dir) = &args.out {
        write_outputs(dir, &records, &summary)?;
    }
    Ok(summary)
}

impl RewardSetting {
    /// The rewards of `task` as the learner sees them (clipped when it clips) and `gamma`.
    fn of(task: &TaskConfig, gamma: f64) -> RewardSetting {
        let clip = |r: f32| if task.clip_rewards { r.clamp(-1.0, 1.0) } else { r };
        RewardSetting {
            gamma,
            clip_rewards: task.clip_rewards,
            bbox_reward_scale: task.bbox_reward_scale,
            step_reward: clip(task.step_reward),
            success_reward: clip(task.success_reward),
            failed_done_reward: clip(task.failed_done_reward),
            visibility_distance: task.visibility_distance,
            progress_reward: task.progress_reward,
        }
    }
}

/// What the oracle has solved and acted so far.
struct Tally {
    records: Vec<OracleRecord>,
    stats: SolverStats,
    /// Episodes that reached the cap instead of ending with Done.
    capped: usize,
    /// The largest difference between an episode's discounted return and V*(start).
    max_gap: f64,
    successes: usize,
}

impl Tally {
    fn new(episodes: usize) -> Tally {
        Tally {
            records: Vec::with_capacity(episodes),
            stats: SolverStats {
                method: "value iteration on (state, best-area level), levels from the highest down"
                    .to_owned(),
                tolerance: 0.0,
                tie_tolerance: TIE_TOLERANCE,
                max_states: 0,
                max_levels: 0,
                mean_levels: 0.0,
                updates: 0,
                evaluations: 0,
                solve_s: 0.0,
            },
            capped: 0,
            max_gap: 0.0,
            successes: 0,
        }
    }

    /// Solves (`room`, `target`), named `what` in errors, and acts its optimum from each of `starts`;
    /// `tasks` is the number of (room, target) pairs of the run, for the mean level count.
    #[allow(clippy::too_many_arguments)]
    fn solve_and_act<'a>(
        &mut self,
        what: &str,
        room: &Arc<RoomData>,
        target: ObjectId,
        task: &TaskConfig,
        gamma: f64,
        starts: impl Iterator<Item = &'a EpisodeSpec>,
        tasks: usize,
    ) -> Result<()> {
        let t0 = Instant::now();
        let mdp = RoomMdp::from_room(room, target, task).with_context(|| format!("the MDP of {what}"))?;
        let solved = solve(mdp, gamma).with_context(|| format!("solving {what}"))?;
        let stats = &mut self.stats;
        stats.solve_s += t0.elapsed().as_secs_f64();
        stats.max_states = stats.max_states.max(solved.mdp.num_states());
        stats.max_levels = stats.max_levels.max(solved.levels.len());
        stats.mean_levels += solved.levels.len() as f64 / tasks as f64;
        stats.updates += solved.updates;
        stats.evaluations += solved.evaluations;
        for spec in starts {
            let r = act(&solved, room, task, spec)
                .with_context(|| format!("acting the optimum in {what} from state {}", spec.start))?;
            // An episode ends with Done or at the cap.
            if !r.episode.actions.ends_with(&[Action::Done as u8]) {
                self.capped += 1;
            } else {
                self.max_gap = self.max_gap.max((r.discounted_return - r.value).abs());
            }
            self.successes += usize::from(r.episode.success);
            self.records.push(r);
        }
        Ok(())
    }
}

/// Acts the greedy policy of `solved` in the real environment from `spec`'s start, checking every
/// step's state and reward against the model.
fn act(
    solved: &Solved,
    room: &Arc<RoomData>,
    task: &TaskConfig,
    spec: &crate::eval::episodes::EpisodeSpec,
) -> Result<OracleRecord> {
    let mut env = OfflineEnv::new(task.clone(), true);
    env.reset(room.clone(), spec.target, Some(spec.start), &mut Rng::new(0))?;
    let (mut state, mut level) = (spec.start, 0usize);
    let (mut ret, mut discounted, mut discount) = (0f32, 0f64, 1f64);
    let mut actions = Vec::new();
    loop {
        let action = solved.greedy(state, level);
        let want = solved.step(state, level, action);
        let step = env.step(action)?;
        if step.state != want.state || step.reward.to_bits() != want.reward.to_bits() {
            bail!(
                "the environment gave state {} and reward {} for {} from state {state}, the oracle's model state {} and reward {} (a bug: please report it)",
                step.state,
                step.reward,
                action.name(),
                want.state,
                want.reward
            );
        }
        actions.push(action as u8);
        ret += step.reward;
        discounted += discount * f64::from(step.reward);
        discount *= solved.gamma;
        (state, level) = (want.state, want.level);
        if step.terminated || step.truncated {
            let moves = step.steps - u32::from(step.terminated);
            let episode = EpisodeRecord {
                index: spec.index,
                scene: room.meta.scene.clone(),
                room_type: room.meta.room_type.name().to_owned(),
                target: target_name(spec.target).to_owned(),
                rank: spec.rank,
                start: spec.start,
                start_label: room.states.get(spec.start).map_or_else(String::new, |s| s.label()),
                d_star: spec.d_star,
                length: step.steps,
                moves,
                success: step.success,
                spl: spl(step.success, step.start_steps_to_goal, moves),
                episode_return: ret,
                actions,
            };
            let q = solved.q(spec.start, 0);
            return Ok(OracleRecord {
                episode,
                value: solved.value(spec.start, 0),
                q_done: q[Action::Done as usize],
                done_preferred: solved.done_preferred(spec.start, 0),
                discounted_return: discounted,
            });
        }
    }
}

/// The immediate-Done share and mean V*(start), overall, per room type (iTHOR order) and per target.
fn done_shares(records: &[OracleRecord]) -> Vec<DoneShare> {
    fn share<'a>(group: String, rs: impl Iterator<Item = &'a OracleRecord>) -> DoneShare {
        let (mut n, mut done, mut late, mut value) = (0usize, 0usize, 0usize, 0f64);
        for r in rs {
            n += 1;
            done += usize::from(r.done_preferred);
            let failed_done = !r.episode.success && r.episode.actions.ends_with(&[Action::Done as u8]);
            late += usize::from(failed_done && r.episode.moves > 0);
            value += r.value;
        }
        let of = |x: f64| (n > 0).then(|| x / n as f64);
        DoneShare {
            group,
            starts: n,
            done_preferred: of(100.0 * done as f64),
            late_give_up: of(100.0 * late as f64),
            mean_value: of(value),
        }
    }
    let mut out = vec![share("all".to_owned(), records.iter())];
    let mut targets = Vec::new();
    for ty in RoomType::ALL {
        let of_type = || records.iter().filter(move |r| r.episode.room_type == ty.name());
        if of_type().next().is_none() {
            continue;
        }
        out.push(share(ty.name().to_owned(), of_type()));
        for t in ty.targets() {
            let s = share(format!("{} / {t}", ty.name()), of_type().filter(|r| r.episode.target == *t));
            if s.starts > 0 {
                targets.push(s);
            }
        }
    }
    out.extend(targets);
    out
}

fn pct(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_owned(), |v| format!("{v:.digits$}"))
}

/// The printed report: eval's SR / SPL table of the optimum, then the immediate-Done share per group,
/// then how the solve went.
pub fn summary_markdown(s: &OracleSummary) -> String {
    let r = &s.rewards;
    let title = format!(
        "oracle ({}: gamma {}, step {}, success {}, S_bbox x{}{}): {} episodes, seed {}, cap {}",
        s.config.display(),
        r.gamma,
        r.step_reward,
        r.success_reward,
        r.bbox_reward_scale,
        if r.clip_rewards { ", clipped" } else { ", unclipped" },
        s.episodes,
        s.seed,
        s.episode_cap
    );
    let mut out = markdown(&title, &s.all, &s.long);
    out.push_str(
        "\n### Starts where the optimum prefers an immediate Done\n\nimmediate Done: Done is an optimal first action; late give-up: the optimum walks first (collecting S_bbox), then ends with a failed Done.\n\n| group | starts | immediate Done % | late give-up % | mean V*(start) |\n|---|---:|---:|---:|---:|\n",
    );
    for d in &s.immediate_done {
        let name = if d.group.contains(" / ") { d.group.clone() } else { format!("**{}**", d.group) };
        out.push_str(&format!(
            "| {name} | {} | {} | {} | {} |\n",
            d.starts,
            pct(d.done_preferred, 2),
            pct(d.late_give_up, 2),
            pct(d.mean_value, 4)
        ));
    }
    let st = &s.solver;
    out.push_str(&format!(
        "\nExact optimum of {} (room, target) MDPs (Bellman fixpoint, tolerance 0; ties within {:e} to the lowest action index): up to {} states and {} best-area levels (mean {:.1}), {} value updates in {:.1} s; {} of {} greedy episodes hit the cap; largest |V*(start) - discounted return| {:.1e}; {:.1} s in all.\n",
        s.tasks,
        st.tie_tolerance,
        st.max_states,
        st.max_levels,
        st.mean_levels,
        st.updates,
        st.solve_s,
        s.capped,
        s.episodes,
        s.max_value_gap,
        s.elapsed_s
    ));
    if let Some(dir) = &s.out_dir {
        out.push_str(&format!("Wrote {}.\n", dir.display()));
    }
    out
}

fn write_outputs(dir: &Path, records: &[OracleRecord], summary: &OracleSummary) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating the output folder {}", dir.display()))?;
    crate::eval::write_run_outputs(dir, records, summary, &summary_markdown(summary))
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::objects::object_id;

    /// A 100 x 1 image: a box `[0, 0, c, 1]` covers the share c / 100.
    const W: usize = 100;
    const H: usize = 1;

    /// A corridor 0 - 1 - 2 - 3 - 4: MoveAhead goes up an index, MoveBack down one, every other move
    /// is blocked (as are MoveAhead at 4 and MoveBack at 0).
    fn corridor() -> Vec<[i32; MOVES]> {
        (0..5)
            .map(|s| {
                let mut row = [-1i32; MOVES];
                if s < 4 {
                    row[Action::MoveAhead as usize] = s + 1;
                }
                if s > 0 {
                    row[Action::MoveBack as usize] = s - 1;
                }
                row
            })
            .collect()
    }

    /// A box of `class` covering the share `cells / 100` of the image, `distance` away.
    fn boxed(class: &str, cells: u16, distance: f32) -> Detection {
        Detection {
            instance: 0,
            class: object_id(class).unwrap(),
            bbox: [0, 0, cells, 1],
            pixels: 1,
            distance,
        }
    }

    fn solved(boxes: &[Vec<Detection>], task: &TaskConfig, gamma: f64) -> Solved {
        let dets: Vec<&[Detection]> = boxes.iter().map(|b| b.as_slice()).collect();
        let bowl = object_id("Bowl").unwrap();
        let mdp = RoomMdp::new(&corridor(), &dets, bowl, task, W, H).unwrap();
        solve(mdp, gamma).unwrap()
    }

    /// Rewards are f32 (-0.01 is -0.00999999978 in f64), values f64.
    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-7
    }

    /// A lure: state 0 shows a big box of the target far away (S_bbox 0.4, not visible), state 4 sees
    /// it within reach (0.5, visible). S_bbox x5, unclipped, success 5, gamma 0.8. By hand:
    /// - top level (0.5 seen): V4 = 5 (Done), V3 = -0.01 + 0.8 * 5 = 3.99, V2 = -0.01 + 0.8 V3, ...
    /// - level 0.4: entering 4 pays 2.5 and lands on the top level: V3 = 2.5 + 0.8 * 5 = 6.5,
    ///   V2 = -0.01 + 0.8 * 6.5 = 5.19, V1 = -0.01 + 0.8 * 5.19 = 4.142, V0 = -0.01 + 0.8 * 4.142.
    /// - level 0 (nothing seen): from 1, MoveBack into the lure pays 2.0 and lands on level 0.4 at
    ///   state 0: 2.0 + 0.8 * 3.3036 = 4.64288 beats MoveAhead (-0.01 + 0.8 * 5.19 = 4.142).
    ///
    /// So the level changes the policy at state 1: back to the lure on level 0, ahead on level 0.4.
    #[test]
    fn the_best_area_level_changes_values_and_the_policy() {
        let task = TaskConfig { bbox_reward_scale: 5.0, ..TaskConfig::default() };
        let boxes = vec![
            vec![boxed("Bowl", 40, 3.0)],
            vec![],
            vec![],
            vec![boxed("Mug", 90, 1.0)],
            vec![boxed("Bowl", 50, 1.0)],
        ];
        let s = solved(&boxes, &task, 0.8);
        assert_eq!(s.levels, vec![0.0, 0.4, 0.5]);
        let top = 2;
        assert!(close(s.value(4, top), 5.0));
        assert!(close(s.value(3, top), 3.99));
        assert!(close(s.value(2, top), -0.01 + 0.8 * 3.99));
        let v1_top = -0.01 + 0.8 * (-0.01 + 0.8 * 3.99);
        assert!(close(s.value(1, top), v1_top));
        assert!(close(s.value(0, top), -0.01 + 0.8 * v1_top));

        let lure = 1;
        assert!(close(s.value(3, lure), 6.5));
        assert!(close(s.value(2, lure), 5.19));
        assert!(close(s.value(1, lure), 4.142));
        let v0_lure = -0.01 + 0.8 * 4.142;
        assert!(close(s.value(0, lure), v0_lure));

        assert!(close(s.value(3, 0), 6.5));
        assert!(close(s.value(2, 0), 5.19));
        assert!(close(s.value(1, 0), 2.0 + 0.8 * v0_lure), "{}", s.value(1, 0));
        // At 0 on level 0, the blocked MoveBack re-views the lure and is paid for it.
        assert!(close(s.value(0, 0), 2.0 + 0.8 * v0_lure));
        assert_eq!(s.greedy(1, 0), Action::MoveBack, "the lure first");
        assert_eq!(s.greedy(1, lure), Action::MoveAhead, "once the lure is seen, straight on");
        assert_eq!(s.greedy(4, top), Action::Done);
        assert!(!s.done_preferred(1, 0));
        assert_eq!(s.residual(), 0.0, "the Bellman equations hold exactly at every state and level");

        // The greedy course from 1 on level 0: back, ahead x 4, Done, collecting V*(1, 0).
        let (mut state, mut level, mut ret, mut discount) = (1, 0, 0.0, 1.0);
        let mut course = Vec::new();
        loop {
            let a = s.greedy(state, level);
            let t = s.step(state, level, a);
            course.push(a);
            ret += discount * f64::from(t.reward);
            discount *= 0.8;
            (state, level) = (t.state, t.level);
            if t.done {
                break;
            }
        }
        use Action::{Done, MoveAhead, MoveBack};
        assert_eq!(course, [MoveBack, MoveAhead, MoveAhead, MoveAhead, MoveAhead, Done]);
        assert!((ret - s.value(1, 0)).abs() < 1e-9, "{ret} vs {}", s.value(1, 0));
    }

    /// The paper's clipped reward (success +1, step -0.01) with no box on the way and gamma 0.1:
    /// V4 = 1, V3 = -0.01 + 0.1 = 0.09, V2 = -0.01 + 0.009 = -0.001, but from 1 walking is worth
    /// -0.01 + 0.1 * -0.001 = -0.0101 < -0.01, so Done at once is optimal there and at 0.
    #[test]
    fn an_immediate_done_is_optimal_when_the_success_is_discounted_away() {
        let task = TaskConfig { clip_rewards: true, ..TaskConfig::default() };
        // The target is visible only at 4; a box of another class elsewhere pays nothing.
        let boxes = vec![vec![], vec![boxed("Mug", 30, 1.0)], vec![], vec![], vec![boxed("Bowl", 0, 1.0)]];
        let s = solved(&boxes, &task, 0.1);
        assert_eq!(s.levels, vec![0.0], "an empty box has no area: no S_bbox level");
        assert!(close(s.value(4, 0), 1.0), "success clipped to +1");
        assert!(close(s.value(3, 0), 0.09));
        assert!(close(s.value(2, 0), -0.001));
        assert!(close(s.value(1, 0), -0.01));
        assert!(close(s.value(0, 0), -0.01));
        assert!(s.done_preferred(1, 0) && s.done_preferred(0, 0));
        assert!(!s.done_preferred(2, 0) && !s.done_preferred(3, 0));
        assert_eq!(s.greedy(1, 0), Action::Done);
        assert_eq!(s.greedy(2, 0), Action::MoveAhead);
        let q = s.q(1, 0);
        assert!(close(q[Action::MoveAhead as usize], -0.0101), "{q:?}");
        assert!(close(q[Action::RotateLeft as usize], -0.01 + 0.1 * -0.01), "a blocked move stays: {q:?}");
        // With gamma 0.9 the walk pays from everywhere.
        let far = solved(&boxes, &task, 0.9);
        assert!((0..4).all(|x| !far.done_preferred(x, 0)));
        assert!(close(far.value(0, 0), -0.01 * (1.0 + 0.9 + 0.81 + 0.729) + 0.9f64.powi(4)));
    }

    #[test]
    fn the_progress_reward_pays_each_action_closer_and_makes_the_walk_pay() {
        let task = TaskConfig { clip_rewards: true, progress_reward: 0.05, ..TaskConfig::default() };
        let boxes = [vec![], vec![boxed("Mug", 30, 1.0)], vec![], vec![], vec![boxed("Bowl", 0, 1.0)]];
        let dets: Vec<&[Detection]> = boxes.iter().map(|b| b.as_slice()).collect();
        let bowl = object_id("Bowl").unwrap();
        let mut mdp = RoomMdp::new(&corridor(), &dets, bowl, &task, W, H).unwrap();
        assert!(mdp.set_goal_distance(&[4, 3]).is_err(), "one distance per state");
        mdp.set_goal_distance(&[4, 3, 2, 1, 0]).unwrap();
        let s = solve(mdp, 0.1).unwrap();
        // Without progress, Done at 0 and 1 is optimal under gamma 0.1 (the test above); with it, every
        // step closer pays -0.01 + 0.05.
        assert!(close(s.value(3, 0), 0.04 + 0.1), "{}", s.value(3, 0));
        assert!(close(s.value(2, 0), 0.04 + 0.1 * 0.14));
        assert!(close(s.value(0, 0), 0.04 + 0.1 * (0.04 + 0.1 * (0.04 + 0.1 * 0.14))));
        assert!((0..4).all(|x| s.greedy(x, 0) == Action::MoveAhead));
        let q = s.q(2, 0);
        assert!(
            close(q[Action::MoveBack as usize], -0.06 + 0.1 * s.value(1, 0)),
            "a step away costs 0.05: {q:?}"
        );
        assert!(
            close(q[Action::RotateLeft as usize], -0.01 + 0.1 * s.value(2, 0)),
            "a blocked move: no progress"
        );
        assert_eq!(s.step(2, 0, Action::MoveAhead).reward, 0.04);
        assert!(s.residual() < 1e-12);
        // Plain value iteration agrees.
        let v = dense(&s);
        assert!((0..5).all(|x| close(v[0][x], s.value(x, 0))));
    }

    /// Plain value iteration over the full (level, state) grid, swept until nothing changes by 1e-14.
    fn dense(s: &Solved) -> Vec<Vec<f64>> {
        let (n, levels) = (s.mdp.num_states(), s.levels.len());
        let mut v = vec![vec![0f64; n]; levels];
        for _ in 0..100_000 {
            let mut change = 0f64;
            for l in (0..levels).rev() {
                for x in 0..n {
                    let mut best = f64::from(s.mdp.done_reward[x]);
                    for &t in &s.mdp.next[x] {
                        let t = t as usize;
                        let own = s.level_of_area(s.mdp.area[t]);
                        let q = if s.mdp.area[t] > s.levels[l] {
                            f64::from(s.mdp.move_reward(x, t, true)) + s.gamma * v[own][t]
                        } else {
                            f64::from(s.mdp.move_reward(x, t, false)) + s.gamma * v[l][t]
                        };
                        best = best.max(q);
                    }
                    change = change.max((best - v[l][x]).abs());
                    v[l][x] = best;
                }
            }
            if change < 1e-14 {
                return v;
            }
        }
        panic!("dense value iteration did not converge");
    }

    #[test]
    fn the_level_by_level_solve_equals_dense_value_iteration_on_random_rooms() {
        let bowl = object_id("Bowl").unwrap();
        for seed in 0..12u64 {
            let mut rng = Rng::new(seed);
            let n = 12 + rng.index(30);
            let transitions: Vec<[i32; MOVES]> = (0..n)
                .map(|_| {
                    let mut row = [-1i32; MOVES];
                    for t in row.iter_mut() {
                        if rng.f32() < 0.6 {
                            *t = rng.index(n) as i32;
                        }
                    }
                    row
                })
                .collect();
            // A few box sizes, repeated over states, some within reach (visible), some far.
            let boxes: Vec<Vec<Detection>> = (0..n)
                .map(|_| match rng.index(4) {
                    0 => vec![boxed(
                        "Bowl",
                        1 + rng.index(6) as u16 * 8,
                        if rng.f32() < 0.3 { 1.0 } else { 3.0 },
                    )],
                    1 => vec![boxed("Mug", 20, 1.0)],
                    _ => vec![],
                })
                .collect();
            let dets: Vec<&[Detection]> = boxes.iter().map(|b| b.as_slice()).collect();
            let (gamma, clip, scale) =
                [(0.7, true, 1.0), (0.9, false, 5.0), (1.0, true, 5.0)][seed as usize % 3];
            let task = TaskConfig { clip_rewards: clip, bbox_reward_scale: scale, ..TaskConfig::default() };
            let s = solve(RoomMdp::new(&transitions, &dets, bowl, &task, W, H).unwrap(), gamma).unwrap();
            let v = dense(&s);
            for (l, row) in v.iter().enumerate() {
                for (x, &want) in row.iter().enumerate() {
                    let got = s.value(x, l);
                    assert!(
                        (got - want).abs() < 1e-9,
                        "seed {seed}: V({x}, level {l}) = {got}, dense {want}"
                    );
                }
            }
            assert_eq!(s.residual(), 0.0, "seed {seed}");
        }
    }

    #[test]
    fn bad_rooms_and_discounts_are_refused() {
        let task = TaskConfig::default();
        let bowl = object_id("Bowl").unwrap();
        let mut t = corridor();
        t[2][0] = 7;
        let none: Vec<&[Detection]> = vec![&[]; 5];
        let e = RoomMdp::new(&t, &none, bowl, &task, W, H).unwrap_err().to_string();
        assert!(e.contains("state 2") && e.contains("7"), "{e}");
        let e = RoomMdp::new(&corridor(), &none[..4], bowl, &task, W, H).unwrap_err().to_string();
        assert!(e.contains("5 transition rows") && e.contains("4 box lists"), "{e}");
        let mdp = RoomMdp::new(&corridor(), &none, bowl, &task, W, H).unwrap();
        assert!(matches!(solve(mdp, 0.0), Err(OracleError::Gamma(_))));
    }

    #[test]
    fn ties_go_to_the_reference_order() {
        let mut q = [0.0; NUM_ACTIONS];
        assert_eq!(greedy_of(&q), Action::MoveAhead);
        q[Action::Done as usize] = 1.0;
        q[Action::LookUp as usize] = 1.0 - TIE_TOLERANCE / 2.0;
        assert_eq!(greedy_of(&q), Action::LookUp, "a move tied with Done is taken");
        q[Action::Done as usize] = 1.0 + 1e-9;
        assert_eq!(greedy_of(&q), Action::Done);
    }
}
