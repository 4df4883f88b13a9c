//! Environments over built rooms (a [`crate::dataset::Dataset`]): a step is a transition-table lookup, the task rules of
//! [`crate::task`] on the stored boxes, and a 16x16 grid. No rendering, no CNN.
//!
//! [`OfflineEnv`] is one environment with `reset`/`step` (what [`crate::env::SimEnv`] gives for the
//! same states, without pixels); [`VecEnv`] steps K of them over a list of (room, target) tasks,
//! resetting each at its episode end to a new random task and start, as actors need.

use crate::dataset::{Dataset, DatasetError, RoomData};
use crate::rng::Rng;
use crate::task::{object_grid_by, Episode, TaskConfig};
use omt_common::action::Action;
use omt_common::dims::{GRID_SIDE, WORD_DIM};
use omt_common::objects::{ObjectId, NUM_OBJECTS, OBJECT_NAMES};
use std::sync::Arc;

/// Errors naming the bad input.
#[derive(Debug, thiserror::Error)]
pub enum OfflineError {
    /// A dataset file could not be used.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The target has no goal states in the room.
    #[error("target {target} has no goal states in {scene}: pick one of {targets}")]
    Target { target: String, scene: String, targets: String },
    /// A start index outside the room, or one from which the goal is unreachable.
    #[error("start state {start} of {scene} is {why}: pick a state with 0 <= d* (see `omt-sim map`)")]
    Start { start: usize, scene: String, why: &'static str },
    /// No tasks to sample from.
    #[error("no (room, target) tasks: the selected rooms have none of their type's targets")]
    NoTasks,
    /// A task names a room index the dataset does not have.
    #[error("task room index {room} is outside the dataset's {rooms} rooms: take tasks from Dataset::tasks")]
    TaskRoom { room: usize, rooms: usize },
    /// `step` before `reset` or after the end.
    #[error("step called {0}: call reset first")]
    NotRunning(&'static str),
}

/// One step's result (the observation is read with [`OfflineEnv::grid`] and
/// [`OfflineEnv::feature_into`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OfflineStep {
    /// The state the agent is in now.
    pub state: usize,
    /// Reward (paper eq. 6).
    pub reward: f32,
    /// Done was chosen.
    pub terminated: bool,
    /// The step cap was reached.
    pub truncated: bool,
    /// Done while the target was visible.
    pub success: bool,
    /// d* from the new state.
    pub steps_to_goal: u32,
    /// d* of the episode's start.
    pub start_steps_to_goal: u32,
    /// Steps taken so far.
    pub steps: u32,
}

/// One environment over a built room.
#[derive(Debug)]
pub struct OfflineEnv {
    task: TaskConfig,
    eval: bool,
    room: Option<Arc<RoomData>>,
    target: ObjectId,
    target_row: usize,
    state: usize,
    start_d: u32,
    episode: Episode,
    similarity: Vec<f32>,
}

impl OfflineEnv {
    /// An environment with the task's rules; `eval` picks the evaluation step cap.
    pub fn new(task: TaskConfig, eval: bool) -> OfflineEnv {
        OfflineEnv {
            task,
            eval,
            room: None,
            target: 0,
            target_row: 0,
            state: 0,
            start_d: 0,
            episode: Episode { target: 0, max_steps: 0, steps: 0, best_area: 0.0, finished: true },
            similarity: vec![0.0; NUM_OBJECTS],
        }
    }

    /// Starts an episode in `room` for `target` at state `start`, or at a random state with d* > 0.
    pub fn reset(
        &mut self,
        room: Arc<RoomData>,
        target: ObjectId,
        start: Option<usize>,
        rng: &mut Rng,
    ) -> Result<OfflineStep, OfflineError> {
        self.reset_with(room, target, start, rng, None)
    }

    /// [`OfflineEnv::reset`] with the 147 target similarities given (a [`VecEnv`] computes them once
    /// per task: at one episode per ~50 steps, recomputing 147 dot products of length 300 would cost
    /// more than the steps themselves).
    fn reset_with(
        &mut self,
        room: Arc<RoomData>,
        target: ObjectId,
        start: Option<usize>,
        rng: &mut Rng,
        similarity: Option<&[f32]>,
    ) -> Result<OfflineStep, OfflineError> {
        let name = OBJECT_NAMES.get(target as usize).copied().unwrap_or("?");
        let row = room.meta.targets.iter().position(|t| t == name).ok_or_else(|| OfflineError::Target {
            target: name.to_string(),
            scene: room.meta.scene.clone(),
            targets: room.meta.targets.join(", "),
        })?;
        let dist = &room.goal_distance[row];
        let state = match start {
            Some(s) if s >= dist.len() => {
                return Err(OfflineError::Start {
                    start: s,
                    scene: room.meta.scene.clone(),
                    why: "off the room",
                })
            }
            Some(s) if dist[s] < 0 => {
                return Err(OfflineError::Start {
                    start: s,
                    scene: room.meta.scene.clone(),
                    why: "one from which the target cannot be reached",
                })
            }
            Some(s) => s,
            None => match random_start(dist, rng) {
                Some(s) => s,
                None => {
                    return Err(OfflineError::Target {
                        target: name.to_string(),
                        scene: room.meta.scene.clone(),
                        targets: room.meta.targets.join(", "),
                    })
                }
            },
        };
        let same_task = self.room.as_ref().is_some_and(|r| Arc::ptr_eq(r, &room)) && self.target == target;
        match similarity {
            Some(given) => self.similarity.copy_from_slice(given),
            // The held Arc keeps the old room alive, so pointer equality means the same room.
            None if same_task => {}
            None => target_similarities(&room, target, &mut self.similarity),
        }
        let cap = if self.eval { self.task.max_steps_eval } else { self.task.max_steps_train };
        self.start_d = dist[state] as u32;
        self.target = target;
        self.target_row = row;
        self.state = state;
        self.episode = Episode::new(target, cap);
        self.room = Some(room);
        Ok(OfflineStep {
            state,
            reward: 0.0,
            terminated: false,
            truncated: false,
            success: false,
            steps_to_goal: self.start_d,
            start_steps_to_goal: self.start_d,
            steps: 0,
        })
    }

    /// Takes one action.
    pub fn step(&mut self, action: Action) -> Result<OfflineStep, OfflineError> {
        let room = self.room.as_ref().ok_or(OfflineError::NotRunning("before reset"))?;
        if self.episode.finished {
            return Err(OfflineError::NotRunning("after the episode ended"));
        }
        let before = room.goal_distance[self.target_row][self.state];
        if action != Action::Done {
            let next = room.transitions[self.state][action as usize];
            if next >= 0 {
                self.state = next as usize;
            }
        }
        let (w, h) = (room.meta.key.render.width, room.meta.key.render.height);
        let d = room.goal_distance[self.target_row][self.state];
        let progress = if before >= 0 && d >= 0 { before - d } else { 0 };
        let out =
            self.episode.step_with_progress(&self.task, action, room.detections(self.state), w, h, progress);
        Ok(OfflineStep {
            state: self.state,
            reward: out.reward,
            terminated: out.terminated,
            truncated: out.truncated,
            success: out.success,
            steps_to_goal: d.max(0) as u32,
            start_steps_to_goal: self.start_d,
            steps: self.episode.steps,
        })
    }

    /// The object context grid of the current state, `[y][x]`.
    pub fn grid(&self) -> [[f32; GRID_SIDE]; GRID_SIDE] {
        match &self.room {
            Some(room) => {
                let (w, h) = (room.meta.key.render.width, room.meta.key.render.height);
                object_grid_by(room.detections(self.state), w, h, self.task.object_grid, |c| {
                    self.similarity[c as usize]
                })
            }
            None => [[0.0; GRID_SIDE]; GRID_SIDE],
        }
    }

    /// Copies the current state's scene feature into `out`.
    pub fn feature_into(&self, out: &mut [f32]) {
        if let Some(room) = &self.room {
            room.feature_into(self.state, out);
        }
    }

    /// The target's word vector (the room's own table).
    pub fn target_vector(&self) -> &[f32] {
        match &self.room {
            Some(room) => {
                &room.object_vector[self.target as usize * WORD_DIM..(self.target as usize + 1) * WORD_DIM]
            }
            None => &[],
        }
    }

    /// The task's rules this environment steps by.
    pub fn task(&self) -> &TaskConfig {
        &self.task
    }

    /// The target.
    pub fn target(&self) -> ObjectId {
        self.target
    }

    /// The current state index.
    pub fn state(&self) -> usize {
        self.state
    }

    /// The room of the current episode.
    pub fn room(&self) -> Option<&Arc<RoomData>> {
        self.room.as_ref()
    }
}

/// Cosines of every class with `target` against the room's own word vectors (the reference's for
/// imported data), summed in the same order as `WordVectors::cosine`, so built rooms give the live
/// simulator's grid.
fn target_similarities(room: &RoomData, target: ObjectId, out: &mut [f32]) {
    let tv = &room.object_vector[target as usize * WORD_DIM..(target as usize + 1) * WORD_DIM];
    for (c, s) in out.iter_mut().enumerate() {
        let row = &room.object_vector[c * WORD_DIM..(c + 1) * WORD_DIM];
        *s = row.iter().zip(tv).map(|(p, q)| p * q).sum();
    }
}

/// A uniformly drawn state with d* > 0, or `None` when there is none. Draws by rejection first
/// (most states qualify, and a scan with a list of N candidates per episode costs more than the
/// episode's steps), then falls back to drawing from the full list.
fn random_start(dist: &[i32], rng: &mut Rng) -> Option<usize> {
    if dist.is_empty() {
        return None;
    }
    for _ in 0..32 {
        let s = rng.index(dist.len());
        if dist[s] > 0 {
            return Some(s);
        }
    }
    let candidates: Vec<usize> = (0..dist.len()).filter(|&i| dist[i] > 0).collect();
    (!candidates.is_empty()).then(|| candidates[rng.index(candidates.len())])
}

/// How an episode went.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeEnd {
    /// Room name.
    pub scene: String,
    /// Target id.
    pub target: ObjectId,
    /// Sum of rewards.
    pub episode_return: f32,
    /// Steps taken (Done included).
    pub length: u32,
    /// Done while the target was visible.
    pub success: bool,
    /// d* of the start.
    pub optimal: u32,
    /// Success weighted by path length: `success * d* / max(d, d*)` with `d` the moves taken
    /// (the final Done is not a move).
    pub spl: f32,
}

/// SPL of one episode (Anderson et al. 2018): `success * d* / max(d, d*)`.
pub fn spl(success: bool, optimal: u32, moves: u32) -> f32 {
    if !success {
        return 0.0;
    }
    let longest = moves.max(optimal);
    if longest == 0 {
        1.0
    } else {
        optimal as f32 / longest as f32
    }
}

/// What [`VecEnv::step`] gives per environment.
#[derive(Clone, Debug, PartialEq)]
pub struct VecStep {
    /// The step itself (before any reset).
    pub step: OfflineStep,
    /// When the step ended the episode: its summary; the environment has then been reset, and its
    /// observation is the new episode's first.
    pub ended: Option<EpisodeEnd>,
}

/// K environments over a list of tasks, each reset to a random task and start when its episode ends.
#[derive(Debug)]
pub struct VecEnv {
    dataset: Arc<Dataset>,
    tasks: Vec<(usize, ObjectId)>,
    /// The 147 target similarities of each task, row by row.
    similarities: Vec<f32>,
    envs: Vec<OfflineEnv>,
    returns: Vec<f32>,
    rng: Rng,
}

impl VecEnv {
    /// `k` environments over `tasks` (room index into `dataset.rooms`, target), seeded.
    pub fn new(
        dataset: Arc<Dataset>,
        tasks: Vec<(usize, ObjectId)>,
        k: usize,
        task: TaskConfig,
        eval: bool,
        seed: u64,
    ) -> Result<VecEnv, OfflineError> {
        if tasks.is_empty() {
            return Err(OfflineError::NoTasks);
        }
        let mut similarities = vec![0.0; tasks.len() * NUM_OBJECTS];
        for (&(room, target), out) in tasks.iter().zip(similarities.chunks_exact_mut(NUM_OBJECTS)) {
            let rooms = dataset.rooms.len();
            let room = dataset.rooms.get(room).ok_or(OfflineError::TaskRoom { room, rooms })?;
            target_similarities(room, target, out);
        }
        let mut v = VecEnv {
            dataset,
            tasks,
            similarities,
            envs: (0..k).map(|_| OfflineEnv::new(task.clone(), eval)).collect(),
            returns: vec![0.0; k],
            rng: Rng::new(seed),
        };
        for i in 0..k {
            v.reset_one(i)?;
        }
        Ok(v)
    }

    fn reset_one(&mut self, i: usize) -> Result<(), OfflineError> {
        let t = self.rng.index(self.tasks.len());
        let (room, target) = self.tasks[t];
        let room = self.dataset.rooms[room].clone();
        let similarity = &self.similarities[t * NUM_OBJECTS..(t + 1) * NUM_OBJECTS];
        self.envs[i].reset_with(room, target, None, &mut self.rng, Some(similarity))?;
        self.returns[i] = 0.0;
        Ok(())
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Environment `i`.
    pub fn env(&self, i: usize) -> &OfflineEnv {
        &self.envs[i]
    }

    /// Steps every environment with its action; ended episodes are summarised and reset.
    pub fn step(&mut self, actions: &[Action]) -> Result<Vec<VecStep>, OfflineError> {
        let mut out = Vec::with_capacity(self.envs.len());
        for (i, &a) in actions.iter().enumerate().take(self.envs.len()) {
            let step = self.envs[i].step(a)?;
            self.returns[i] += step.reward;
            let ended = if step.terminated || step.truncated {
                let env = &self.envs[i];
                let moves = step.steps - u32::from(step.terminated);
                let end = EpisodeEnd {
                    scene: env.room().map(|r| r.meta.scene.clone()).unwrap_or_default(),
                    target: env.target(),
                    episode_return: self.returns[i],
                    length: step.steps,
                    success: step.success,
                    optimal: step.start_steps_to_goal,
                    spl: spl(step.success, step.start_steps_to_goal, moves),
                };
                self.reset_one(i)?;
                Some(end)
            } else {
                None
            };
            out.push(VecStep { step, ended });
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_starts_are_states_with_positive_distance_drawn_uniformly() {
        let mut rng = Rng::new(2);
        assert_eq!(random_start(&[], &mut rng), None);
        assert_eq!(random_start(&[0, -1, 0], &mut rng), None);
        // One qualifying state among many: the rejection draws mostly miss, the fallback finds it.
        let mut sparse = vec![0; 1000];
        sparse[637] = 4;
        assert_eq!(random_start(&sparse, &mut rng), Some(637));
        let mut counts = [0usize; 4];
        for _ in 0..4000 {
            counts[random_start(&[2, 0, 1, 5], &mut rng).unwrap()] += 1;
        }
        assert_eq!(counts[1], 0);
        assert!(counts.iter().enumerate().all(|(i, &c)| i == 1 || (1150..1520).contains(&c)), "{counts:?}");
    }

    #[test]
    fn spl_cases() {
        assert_eq!(spl(false, 5, 5), 0.0);
        assert_eq!(spl(true, 5, 5), 1.0);
        assert_eq!(spl(true, 5, 10), 0.5);
        assert_eq!(spl(true, 0, 0), 1.0);
        assert_eq!(spl(true, 4, 2), 1.0, "fewer moves than d* cannot happen, but is capped at 1");
    }
}
