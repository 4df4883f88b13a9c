//! The live environment: `reset(scene, target, start)` and `step(action)` over a generated room,
//! rendering each view.
//!
//! It keeps each room's [`StateTable`] (built on first use: every state's boxes, for the goal
//! distances d*), so `step` only renders the new view. Rewards and termination come from
//! [`crate::task::Episode`], the same rules an environment over a stored table uses.

use crate::render::{Detection, Geometry, RenderConfig, RenderError, Renderer, View};
use crate::rng::Rng;
use crate::scene::{generate, GenError, Scene};
use crate::table::StateTable;
use crate::task::{object_grid, target_visible, Episode, TaskConfig};
use crate::world::{AgentState, StateError};
use omt_common::action::Action;
use omt_common::dims::{GRID_SIDE, WORD_DIM};
use omt_common::objects::{object_id, ObjectId};
use omt_common::wordvec::WordVectors;
use std::collections::HashMap;
use std::sync::Arc;

/// Settings of one live [`SimEnv`] (not the run config's `[env]` section, `omt_common::config::EnvConfig`,
/// from which actors build their offline environments).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimEnvConfig {
    /// Camera and boxes.
    pub render: RenderConfig,
    /// Rewards, visibility, caps.
    pub task: TaskConfig,
    /// Room generation seed.
    pub scene_seed: u64,
    /// Evaluation caps (`max_steps_eval`) instead of training caps.
    pub eval: bool,
}

/// Errors naming the bad input.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// Unknown room name.
    #[error(transparent)]
    Scene(#[from] GenError),
    /// Bad render settings.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// Bad start state.
    #[error(transparent)]
    State(#[from] StateError),
    /// The target is not an object name, or not in this room, or never visible here.
    #[error("target {target:?} {why} in {scene}: {fix}")]
    Target { target: String, scene: String, why: &'static str, fix: String },
    /// `step` before `reset`, or after the episode ended.
    #[error("step called {0}: call reset first")]
    NotRunning(&'static str),
}

/// What the agent observes.
#[derive(Clone, Debug)]
pub struct Observation {
    /// The RGB view.
    pub view: View,
    /// Its boxes.
    pub detections: Vec<Detection>,
    /// The object context grid, `[y][x]`.
    pub grid: [[f32; GRID_SIDE]; GRID_SIDE],
    /// The target class.
    pub target: ObjectId,
    /// The target's word vector.
    pub target_vector: [f32; WORD_DIM],
}

/// Facts about the episode that the agent does not observe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Info {
    /// The agent's state.
    pub state: AgentState,
    /// Done while the target was visible (only on the Done step).
    pub success: bool,
    /// d*: fewest actions from this state to a state where the target is visible.
    pub steps_to_goal: u32,
    /// d* of the episode's start state.
    pub start_steps_to_goal: u32,
    /// Steps taken.
    pub steps: u32,
}

/// One step's result; `terminated` (Done) and `truncated` (cap) are kept apart.
#[derive(Clone, Debug)]
pub struct StepResult {
    /// The new observation.
    pub observation: Observation,
    /// Reward (paper eq. 6).
    pub reward: f32,
    /// Done was chosen.
    pub terminated: bool,
    /// The step cap was reached.
    pub truncated: bool,
    /// Facts.
    pub info: Info,
}

struct Room {
    scene: Scene,
    geom: Geometry,
    table: StateTable,
    goal: std::sync::Mutex<HashMap<ObjectId, Arc<Vec<i32>>>>,
}

struct Running {
    room: Arc<Room>,
    target: ObjectId,
    state: usize,
    dist: Arc<Vec<i32>>,
    start_d: u32,
    episode: Episode,
}

/// The live simulator environment.
pub struct SimEnv {
    cfg: SimEnvConfig,
    renderer: Renderer,
    rooms: HashMap<String, Arc<Room>>,
    run: Option<Running>,
    rng: Rng,
    wv: &'static WordVectors,
}

impl SimEnv {
    /// An environment; `seed` drives random starts.
    pub fn new(cfg: SimEnvConfig, seed: u64) -> Result<SimEnv, EnvError> {
        let renderer = Renderer::new(cfg.render.clone())?;
        Ok(SimEnv {
            cfg,
            renderer,
            rooms: HashMap::new(),
            run: None,
            rng: Rng::new(seed),
            wv: WordVectors::global(),
        })
    }

    /// Uses a hand-made scene under its name instead of generating one (for tests and tools).
    pub fn insert_scene(&mut self, scene: Scene) {
        let name = scene.name.clone();
        let room = self.build_room(scene);
        self.rooms.insert(name, Arc::new(room));
    }

    fn build_room(&self, scene: Scene) -> Room {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(4);
        let single = Renderer::new(RenderConfig { threads: 1, ..self.cfg.render.clone() });
        let r = single.as_ref().unwrap_or(&self.renderer);
        let table = StateTable::build(&scene, r, threads);
        let geom = Geometry::new(&scene);
        Room { scene, geom, table, goal: std::sync::Mutex::new(HashMap::new()) }
    }

    fn room(&mut self, name: &str) -> Result<Arc<Room>, EnvError> {
        if let Some(r) = self.rooms.get(name) {
            return Ok(r.clone());
        }
        let scene = generate(name, self.cfg.scene_seed)?;
        let room = Arc::new(self.build_room(scene));
        self.rooms.insert(name.to_string(), room.clone());
        Ok(room)
    }

    /// The goal distances of `target` in room `name` (builds the room on first use).
    pub fn goal_distances(&mut self, name: &str, target: ObjectId) -> Result<Arc<Vec<i32>>, EnvError> {
        let room = self.room(name)?;
        // A poisoned lock only means another thread panicked mid-insert; the map is still valid.
        let mut goal = room.goal.lock().unwrap_or_else(|e| e.into_inner());
        let vis = self.cfg.task.visibility_distance;
        Ok(goal.entry(target).or_insert_with(|| Arc::new(room.table.goal_distances(target, vis))).clone())
    }

    /// Starts an episode in `scene` looking for `target`, at `start` or, when `None`, at a random
    /// state from which the target is reachable but not yet visible (d* > 0).
    pub fn reset(
        &mut self,
        scene: &str,
        target: &str,
        start: Option<AgentState>,
    ) -> Result<(Observation, Info), EnvError> {
        let target_id = object_id(target).ok_or_else(|| EnvError::Target {
            target: target.to_string(),
            scene: scene.to_string(),
            why: "is not an object name",
            fix: "use one of the 147 names of `omt-sim objects` (CamelCase, e.g. GarbageCan)".to_string(),
        })?;
        let room = self.room(scene)?;
        if !room.scene.classes().contains(&target_id) {
            return Err(EnvError::Target {
                target: target.to_string(),
                scene: scene.to_string(),
                why: "is absent",
                fix: format!("pick one of the room's targets: {}", present_targets(&room.scene).join(", ")),
            });
        }
        let dist = self.goal_distances(scene, target_id)?;
        let world = &room.table.world;
        let state = match start {
            Some(s) => world.index(&s).ok_or_else(|| StateError::OffGrid(s.label(), scene.to_string()))?,
            None => {
                let candidates: Vec<usize> = (0..dist.len()).filter(|&i| dist[i] > 0).collect();
                if candidates.is_empty() {
                    return Err(EnvError::Target {
                        target: target.to_string(),
                        scene: scene.to_string(),
                        why: "is visible from no reachable state",
                        fix: "choose another target or scene (see `omt-sim stats`)".to_string(),
                    });
                }
                candidates[self.rng.index(candidates.len())]
            }
        };
        let d = dist[state];
        if d < 0 {
            return Err(EnvError::Target {
                target: target.to_string(),
                scene: scene.to_string(),
                why: "cannot be reached from this start",
                fix: "choose another start state".to_string(),
            });
        }
        let cap = if self.cfg.eval { self.cfg.task.max_steps_eval } else { self.cfg.task.max_steps_train };
        let run = Running {
            room,
            target: target_id,
            state,
            dist,
            start_d: d as u32,
            episode: Episode::new(target_id, cap),
        };
        let obs = self.observe(&run);
        let info = Info {
            state: run.room.table.world.state(state),
            success: false,
            steps_to_goal: d as u32,
            start_steps_to_goal: d as u32,
            steps: 0,
        };
        self.run = Some(run);
        Ok((obs, info))
    }

    /// Takes one action.
    pub fn step(&mut self, action: Action) -> Result<StepResult, EnvError> {
        let mut run = self.run.take().ok_or(EnvError::NotRunning("before reset"))?;
        if run.episode.finished {
            self.run = Some(run);
            return Err(EnvError::NotRunning("after the episode ended"));
        }
        let before = run.dist[run.state];
        run.state = run.room.table.world.next(run.state, action);
        let (w, h) = (self.cfg.render.width, self.cfg.render.height);
        let d = run.dist[run.state];
        let progress = if before >= 0 && d >= 0 { before - d } else { 0 };
        let dets = &run.room.table.detections[run.state];
        let out = run.episode.step_with_progress(&self.cfg.task, action, dets, w, h, progress);
        let obs = self.observe(&run);
        let info = Info {
            state: run.room.table.world.state(run.state),
            success: out.success,
            steps_to_goal: d.max(0) as u32,
            start_steps_to_goal: run.start_d,
            steps: run.episode.steps,
        };
        self.run = Some(run);
        Ok(StepResult {
            observation: obs,
            reward: out.reward,
            terminated: out.terminated,
            truncated: out.truncated,
            info,
        })
    }

    fn observe(&self, run: &Running) -> Observation {
        let s = run.room.table.world.state(run.state);
        let view = self.renderer.render_state(&run.room.geom, &s, true);
        let detections = run.room.table.detections[run.state].clone();
        let grid =
            object_grid(&detections, run.target, view.width, view.height, self.cfg.task.object_grid, self.wv);
        let target_vector = *self.wv.get(run.target).unwrap_or(&[0.0; WORD_DIM]);
        Observation { view, detections, grid, target: run.target, target_vector }
    }

    /// Whether the target is visible from the current state.
    pub fn target_visible_now(&self) -> bool {
        self.run.as_ref().is_some_and(|r| {
            target_visible(&r.room.table.detections[r.state], r.target, self.cfg.task.visibility_distance)
        })
    }
}

/// The paper targets of a room's type that the room has.
pub fn present_targets(scene: &Scene) -> Vec<&'static str> {
    let absent = scene.absent_targets();
    scene.room_type.targets().iter().copied().filter(|t| !absent.contains(t)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Aabb, Material, Part};
    use omt_common::objects::RoomType;

    /// A 4x6 room with a bowl on a stand at the north end, at (1, 5).
    fn scene() -> Scene {
        let mut s = Scene::empty("Hand1", RoomType::Kitchen, 4, 6);
        let stand = Part {
            aabb: Aabb::new([0.5, 0.0, 2.5], [1.0, 0.8, 3.0]),
            color: [0.5; 3],
            material: Material::Wood,
        };
        s.add(object_id("TableTop").unwrap(), vec![stand], true);
        let bowl = Part {
            aabb: Aabb::new([0.65, 0.8, 2.65], [0.85, 0.9, 2.85]),
            color: [0.2, 0.4, 0.9],
            material: Material::Ceramic,
        };
        s.add(object_id("Bowl").unwrap(), vec![bowl], false);
        s
    }

    fn env() -> SimEnv {
        let cfg = SimEnvConfig {
            render: RenderConfig { width: 160, height: 120, ..RenderConfig::default() },
            ..SimEnvConfig::default()
        };
        let mut e = SimEnv::new(cfg, 1).unwrap();
        e.insert_scene(scene());
        e
    }

    #[test]
    fn an_episode_walks_to_the_bowl_and_succeeds() {
        let mut e = env();
        let start = AgentState { x: 1, z: 0, heading: 0, horizon: 1 };
        let (obs, info) = e.reset("Hand1", "Bowl", Some(start)).unwrap();
        assert_eq!(obs.view.rgb.len(), 160 * 120 * 3);
        assert!(info.steps_to_goal > 0);
        let d0 = info.steps_to_goal;
        // Follow the goal distances greedily: each step lowers d* by one.
        let dist = e.goal_distances("Hand1", object_id("Bowl").unwrap()).unwrap();
        let mut left = d0;
        let mut total = 0.0;
        while left > 0 {
            let run = e.run.as_ref().unwrap();
            let world = &run.room.table.world;
            let a = Action::ALL[..8]
                .iter()
                .copied()
                .find(|a| dist[world.next(run.state, *a)] == left as i32 - 1)
                .expect("a step towards the goal");
            let r = e.step(a).unwrap();
            assert!(!r.terminated && !r.truncated);
            total += r.reward;
            left = r.info.steps_to_goal;
        }
        assert!(e.target_visible_now());
        assert!(total > -0.01 * d0 as f32, "the bowl's growing box pays: {total}");
        let r = e.step(Action::Done).unwrap();
        assert!(r.terminated && r.info.success && r.reward == 5.0);
        assert!(matches!(e.step(Action::MoveAhead), Err(EnvError::NotRunning(_))));
    }

    #[test]
    fn bad_inputs_name_the_input() {
        let mut e = env();
        let err = e.reset("Hand1", "Spaceship", None).unwrap_err().to_string();
        assert!(err.contains("Spaceship") && err.contains("147"), "{err}");
        let err = e.reset("Hand1", "Fridge", None).unwrap_err().to_string();
        assert!(err.contains("Fridge") && err.contains("absent"), "{err}");
        let off = AgentState { x: 9, z: 9, heading: 0, horizon: 1 };
        let err = e.reset("Hand1", "Bowl", Some(off)).unwrap_err().to_string();
        assert!(err.contains("9,9,0,0") && err.contains("map"), "{err}");
        let err = e.reset("FloorPlan999", "Bowl", None).unwrap_err().to_string();
        assert!(err.contains("FloorPlan999"), "{err}");
        assert!(matches!(e.step(Action::Done), Err(EnvError::NotRunning(_))));
    }

    #[test]
    fn random_starts_are_not_goals_and_the_cap_truncates() {
        let cfg = SimEnvConfig {
            render: RenderConfig { width: 160, height: 120, ..RenderConfig::default() },
            task: TaskConfig { max_steps_train: 3, ..TaskConfig::default() },
            ..SimEnvConfig::default()
        };
        let mut e = SimEnv::new(cfg, 7).unwrap();
        e.insert_scene(scene());
        for _ in 0..5 {
            let (_, info) = e.reset("Hand1", "Bowl", None).unwrap();
            assert!(info.steps_to_goal > 0);
        }
        e.step(Action::RotateLeft).unwrap();
        e.step(Action::RotateLeft).unwrap();
        let r = e.step(Action::RotateLeft).unwrap();
        assert!(r.truncated && !r.terminated);
    }
}
