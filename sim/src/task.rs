//! The rules of the object-goal task, over per-state data only: visibility, reward (paper eq. 6),
//! termination, and the object context grid.
//!
//! Nothing here renders: an [`Episode`] is fed what the agent's resulting state shows (its boxes), so
//! the live simulator ([`crate::env`]) and an environment over a precomputed per-state table give the
//! same rewards for the same states by construction.

use crate::render::Detection;
use omt_common::action::Action;
pub use omt_common::config::ObjectGrid;
use omt_common::dims::GRID_SIDE;
use omt_common::objects::ObjectId;
use omt_common::wordvec::WordVectors;

/// The task's numbers; the defaults are the paper's (and the reference code's where the paper is
/// silent).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// An object is visible when it has a box and is at most this far (metres; AI2-THOR's
    /// `visibilityDistance`, the paper's 1.5 m).
    pub visibility_distance: f32,
    /// Reward for Done while the target is visible (paper eq. 6).
    pub success_reward: f32,
    /// Reward of a step that is neither a success nor a new largest target box.
    pub step_reward: f32,
    /// Factor on the S_bbox reward (1 = the paper's eq. 6: the box's share of the image).
    pub bbox_reward_scale: f32,
    /// Reward of a Done that is not a success (paper eq. 6: the step reward, -0.01).
    pub failed_done_reward: f32,
    /// Reward per action of progress towards the target: every move adds
    /// `progress_reward x (d(s) - d(s'))`, d = the fewest actions to a state where the target is
    /// visible (the dataset's goal distances), so a step closer pays +k, a step away -k. Habitat's
    /// ObjectNav distance reward, counted in actions; the simulator's knowledge, for training. 0 = the
    /// paper's eq. 6.
    pub progress_reward: f32,
    /// How the object context grid marks a box (`env.object_grid`).
    pub object_grid: ObjectGrid,
    /// Clip every reward to [-1, 1] as the reference code does (so success gives +1); the paper does not.
    pub clip_rewards: bool,
    /// Episode cap in training (reference code).
    pub max_steps_train: u32,
    /// Episode cap in evaluation (paper, `ep_fail_threshold`).
    pub max_steps_eval: u32,
}

impl Default for TaskConfig {
    fn default() -> Self {
        TaskConfig {
            visibility_distance: 1.5,
            success_reward: 5.0,
            step_reward: -0.01,
            bbox_reward_scale: 1.0,
            failed_done_reward: -0.01,
            progress_reward: 0.0,
            object_grid: ObjectGrid::Centre,
            clip_rewards: false,
            max_steps_train: 200,
            max_steps_eval: 300,
        }
    }
}

impl TaskConfig {
    /// The rules a run's `[env]` config gives (rewards, visibility, caps, clipping as configured). Every
    /// place that steps episodes for a run starts from this, so a new number of the task is wired once:
    /// the actor (rewards unclipped on the wire), evaluation (eq. 6 shape with the config's numbers) and
    /// the oracle.
    pub fn of_env(env: &omt_common::config::EnvConfig) -> TaskConfig {
        TaskConfig {
            visibility_distance: env.visibility_distance,
            success_reward: env.success_reward,
            step_reward: env.step_reward,
            bbox_reward_scale: env.bbox_reward_scale,
            failed_done_reward: env.failed_done_reward,
            progress_reward: env.progress_reward,
            object_grid: env.object_grid,
            clip_rewards: env.clip_rewards,
            max_steps_train: env.train_episode_cap,
            max_steps_eval: env.eval_episode_cap,
        }
    }
}

/// Whether an object of class `target` is visible in a state's boxes.
pub fn target_visible(dets: &[Detection], target: ObjectId, visibility_distance: f32) -> bool {
    dets.iter().any(|d| d.class == target && d.distance <= visibility_distance)
}

/// S_bbox: the largest box area of class `target` as a share of the image (0 when none is in view).
/// Boxes count at any distance, as in the paper's eq. 6.
pub fn target_area(dets: &[Detection], target: ObjectId, width: usize, height: usize) -> f32 {
    dets.iter().filter(|d| d.class == target).map(|d| d.area_ratio(width, height)).fold(0.0, f32::max)
}

/// The 16x16 object context grid (Druon et al. 2020): for each box, at the cell of its centre
/// `(x * 15 / w, y * 15 / h)`, the cosine similarity of the box's class and the target's word vectors,
/// keeping the largest per cell; zero elsewhere. Indexed `[row][col]` = `[y][x]`, so it lies like the
/// image (the reference stores `[x][y]`). With [`ObjectGrid::Extent`] each box marks every cell from
/// that of its first pixel to that of its last, by the same mapping.
pub fn object_grid(
    dets: &[Detection],
    target: ObjectId,
    width: usize,
    height: usize,
    mode: ObjectGrid,
    wv: &WordVectors,
) -> [[f32; GRID_SIDE]; GRID_SIDE] {
    object_grid_by(dets, width, height, mode, |class| wv.cosine(class, target))
}

/// [`object_grid`] with the similarity to the target given per class, so that an environment can
/// compute the 147 similarities once per episode instead of once per box.
pub fn object_grid_by(
    dets: &[Detection],
    width: usize,
    height: usize,
    mode: ObjectGrid,
    similarity: impl Fn(ObjectId) -> f32,
) -> [[f32; GRID_SIDE]; GRID_SIDE] {
    let cell = |v: f32, size: usize| ((v * (GRID_SIDE - 1) as f32 / size as f32) as usize).min(GRID_SIDE - 1);
    let mut g = [[0f32; GRID_SIDE]; GRID_SIDE];
    for d in dets {
        let (xs, ys) = match mode {
            ObjectGrid::Centre => {
                let (cx, cy) = d.centre();
                let (x, y) = (cell(cx, width), cell(cy, height));
                (x..=x, y..=y)
            }
            ObjectGrid::Extent => {
                let [x1, y1, x2, y2] = d.bbox.map(f32::from);
                let last = |a: f32, b: f32| (b - 1.0).max(a);
                (cell(x1, width)..=cell(last(x1, x2), width), cell(y1, height)..=cell(last(y1, y2), height))
            }
        };
        let sim = similarity(d.class);
        for row in &mut g[ys] {
            for v in &mut row[xs.clone()] {
                *v = v.max(sim);
            }
        }
    }
    g
}

/// What one step gave.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome {
    /// The reward (clipped when the config says so).
    pub reward: f32,
    /// The episode ended by the task: the agent chose Done.
    pub terminated: bool,
    /// The episode ended by the step cap (never together with `terminated`).
    pub truncated: bool,
    /// Done while the target was visible.
    pub success: bool,
}

/// One episode's running state.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    /// The target class.
    pub target: ObjectId,
    /// Step cap.
    pub max_steps: u32,
    /// Steps taken.
    pub steps: u32,
    /// Largest target box share seen so far (starts at 0: the first view of the target is rewarded).
    pub best_area: f32,
    /// Whether the episode has ended.
    pub finished: bool,
}

impl Episode {
    /// A new episode for `target` with a step cap.
    pub fn new(target: ObjectId, max_steps: u32) -> Episode {
        Episode { target, max_steps, steps: 0, best_area: 0.0, finished: false }
    }

    /// Applies the rules to one step. `after` are the boxes of the state the action led to (for Done,
    /// the current state); `width`/`height` the image size they are in.
    ///
    /// Eq. 6: +success_reward when Done and the target is visible; S_bbox when the target's box share
    /// is larger than any before in this episode; step_reward otherwise. Done always ends the episode.
    pub fn step(
        &mut self,
        cfg: &TaskConfig,
        action: Action,
        after: &[Detection],
        width: usize,
        height: usize,
    ) -> StepOutcome {
        self.step_with_progress(cfg, action, after, width, height, 0)
    }

    /// [`Episode::step`] for a move that changed the goal distance by `progress` = d(s) - d(s')
    /// actions (0 when unknown): the move's reward gains `cfg.progress_reward x progress` before
    /// clipping. Done gains nothing.
    pub fn step_with_progress(
        &mut self,
        cfg: &TaskConfig,
        action: Action,
        after: &[Detection],
        width: usize,
        height: usize,
        progress: i32,
    ) -> StepOutcome {
        self.steps += 1;
        let mut out =
            StepOutcome { reward: cfg.step_reward, terminated: false, truncated: false, success: false };
        if action == Action::Done {
            out.terminated = true;
            if target_visible(after, self.target, cfg.visibility_distance) {
                out.success = true;
                out.reward = cfg.success_reward;
            } else {
                out.reward = cfg.failed_done_reward;
            }
        } else {
            let area = target_area(after, self.target, width, height);
            if area > self.best_area {
                self.best_area = area;
                out.reward = area * cfg.bbox_reward_scale;
            }
            out.reward += cfg.progress_reward * progress as f32;
            out.truncated = self.steps >= self.max_steps;
        }
        if cfg.clip_rewards {
            out.reward = out.reward.clamp(-1.0, 1.0);
        }
        self.finished = out.terminated || out.truncated;
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use omt_common::objects::object_id;

    fn det(class: &str, bbox: [u16; 4], distance: f32) -> Detection {
        Detection { instance: 0, class: object_id(class).unwrap(), bbox, pixels: 100, distance }
    }

    const W: usize = 400;
    const H: usize = 300;

    #[test]
    fn visibility_is_a_box_within_one_and_a_half_metres() {
        let bowl = object_id("Bowl").unwrap();
        assert!(target_visible(&[det("Bowl", [0, 0, 10, 10], 1.5)], bowl, 1.5));
        assert!(!target_visible(&[det("Bowl", [0, 0, 10, 10], 1.51)], bowl, 1.5));
        assert!(!target_visible(&[det("Mug", [0, 0, 10, 10], 0.5)], bowl, 1.5));
        assert!(!target_visible(&[], bowl, 1.5));
    }

    #[test]
    fn every_reward_case() {
        let cfg = TaskConfig::default();
        let bowl = object_id("Bowl").unwrap();
        let mut ep = Episode::new(bowl, 200);
        // No target in view: step penalty.
        let o = ep.step(&cfg, Action::MoveAhead, &[det("Mug", [0, 0, 40, 30], 1.0)], W, H);
        assert_eq!((o.reward, o.terminated, o.truncated, o.success), (-0.01, false, false, false));
        // Target far away but in view: a first box is the largest so far, S_bbox = 40*30/120000.
        let far = [det("Bowl", [0, 0, 40, 30], 3.0)];
        let o = ep.step(&cfg, Action::MoveAhead, &far, W, H);
        assert!((o.reward - 0.01).abs() < 1e-6);
        // The same box again is not higher: penalty.
        assert_eq!(ep.step(&cfg, Action::RotateLeft, &far, W, H).reward, -0.01);
        // A larger box: rewarded with its share.
        let o = ep.step(&cfg, Action::MoveAhead, &[det("Bowl", [0, 0, 200, 150], 1.2)], W, H);
        assert!((o.reward - 0.25).abs() < 1e-6);
        // Done while the target is too far: episode ends, no success.
        let mut ep2 = Episode::new(bowl, 200);
        let o = ep2.step(&cfg, Action::Done, &far, W, H);
        assert_eq!((o.reward, o.terminated, o.success), (-0.01, true, false));
        assert!(ep2.finished);
        // A failed-Done penalty of its own, when configured.
        let harsh = TaskConfig { failed_done_reward: -0.5, ..TaskConfig::default() };
        let o = Episode::new(bowl, 200).step(&harsh, Action::Done, &far, W, H);
        assert_eq!((o.reward, o.terminated, o.success), (-0.5, true, false));
        // Done while visible: success.
        let o = ep.step(&cfg, Action::Done, &[det("Bowl", [0, 0, 200, 150], 1.2)], W, H);
        assert_eq!((o.reward, o.terminated, o.truncated, o.success), (5.0, true, false, true));
        // Clipping turns success into +1.
        let clip = TaskConfig { clip_rewards: true, ..TaskConfig::default() };
        let o = Episode::new(bowl, 200).step(&clip, Action::Done, &[det("Bowl", [0, 0, 10, 10], 1.0)], W, H);
        assert_eq!(o.reward, 1.0); // A scaled S_bbox: the box's share times the factor; the step penalty and success are unchanged.
        let scaled = TaskConfig { bbox_reward_scale: 5.0, ..TaskConfig::default() };
        let mut ep3 = Episode::new(bowl, 200);
        let o = ep3.step(&scaled, Action::MoveAhead, &[det("Bowl", [0, 0, 200, 150], 1.2)], W, H);
        assert!((o.reward - 1.25).abs() < 1e-6);
        assert_eq!(ep3.step(&scaled, Action::MoveAhead, &[], W, H).reward, -0.01);
    }

    #[test]
    fn the_env_config_gives_every_number_and_its_defaults_are_the_task_defaults() {
        let defaults = omt_common::config::EnvConfig::default();
        // The config's defaults are the task's, except the reference code's clipping.
        assert_eq!(TaskConfig::of_env(&defaults), TaskConfig { clip_rewards: true, ..TaskConfig::default() });
        let env = omt_common::config::EnvConfig {
            visibility_distance: 1.0,
            success_reward: 10.0,
            step_reward: -0.05,
            bbox_reward_scale: 5.0,
            failed_done_reward: -0.5,
            progress_reward: 0.05,
            clip_rewards: false,
            train_episode_cap: 20,
            eval_episode_cap: 30,
            ..defaults
        };
        let t = TaskConfig::of_env(&env);
        assert_eq!(
            (t.visibility_distance, t.success_reward, t.step_reward, t.bbox_reward_scale),
            (1.0, 10.0, -0.05, 5.0)
        );
        assert_eq!((t.failed_done_reward, t.progress_reward, t.clip_rewards), (-0.5, 0.05, false));
        assert_eq!((t.max_steps_train, t.max_steps_eval), (20, 30));
        // The numbers reach the rewards: a step, a too-far Done, a success.
        let bowl = object_id("Bowl").unwrap();
        let far = [det("Bowl", [0, 0, 40, 30], 1.2)];
        let mut ep = Episode::new(bowl, 20);
        assert_eq!(ep.step(&t, Action::MoveAhead, &[], W, H).reward, -0.05);
        let o = Episode::new(bowl, 20).step(&t, Action::Done, &far, W, H);
        assert_eq!((o.reward, o.success), (-0.5, false), "1.2 m is beyond 1.0 m");
        let near = [det("Bowl", [0, 0, 40, 30], 0.9)];
        let o = ep.step(&t, Action::Done, &near, W, H);
        assert_eq!((o.reward, o.success), (10.0, true));
    }

    #[test]
    fn progress_pays_per_action_closer_and_costs_per_action_away() {
        let bowl = object_id("Bowl").unwrap();
        let cfg = TaskConfig { progress_reward: 0.05, ..TaskConfig::default() };
        let far = [det("Bowl", [0, 0, 40, 30], 3.0)];
        let mut ep = Episode::new(bowl, 200);
        let o = ep.step_with_progress(&cfg, Action::MoveAhead, &[], W, H, 1);
        assert!((o.reward - 0.04).abs() < 1e-6, "closer: -0.01 + 0.05, got {}", o.reward);
        let o = ep.step_with_progress(&cfg, Action::MoveBack, &[], W, H, -1);
        assert!((o.reward + 0.06).abs() < 1e-6, "away: -0.01 - 0.05, got {}", o.reward);
        // On top of S_bbox; Done gains nothing; clipping applies to the sum.
        let o = ep.step_with_progress(&cfg, Action::MoveAhead, &far, W, H, 1);
        assert!((o.reward - 0.06).abs() < 1e-6, "S_bbox 0.01 + 0.05, got {}", o.reward);
        let o = Episode::new(bowl, 200).step_with_progress(&cfg, Action::Done, &far, W, H, 0);
        assert_eq!(o.reward, -0.01);
        let clip = TaskConfig { progress_reward: 2.0, clip_rewards: true, ..TaskConfig::default() };
        let o = Episode::new(bowl, 200).step_with_progress(&clip, Action::MoveAhead, &[], W, H, 1);
        assert_eq!(o.reward, 1.0);
        // Off (the paper): progress changes nothing.
        let o = Episode::new(bowl, 200).step_with_progress(
            &TaskConfig::default(),
            Action::MoveAhead,
            &[],
            W,
            H,
            3,
        );
        assert_eq!(o.reward, -0.01);
    }

    #[test]
    fn the_cap_truncates_and_done_on_the_last_step_terminates() {
        let cfg = TaskConfig::default();
        let mut ep = Episode::new(13, 3);
        assert!(!ep.step(&cfg, Action::MoveAhead, &[], W, H).truncated);
        assert!(!ep.step(&cfg, Action::MoveAhead, &[], W, H).truncated);
        let o = ep.step(&cfg, Action::MoveAhead, &[], W, H);
        assert!(o.truncated && !o.terminated && ep.finished);
        let mut ep = Episode::new(13, 1);
        let o = ep.step(&cfg, Action::Done, &[], W, H);
        assert!(o.terminated && !o.truncated);
    }

    #[test]
    fn object_grid_cells_and_max() {
        let wv = WordVectors::global();
        let bowl = object_id("Bowl").unwrap();
        let mug = object_id("Mug").unwrap();
        // A box centred at (200, 150) -> cell (x 7, y 7); a bowl there too: the max (1.0) wins.
        let dets = [
            det("Mug", [190, 140, 210, 160], 2.0),
            det("Bowl", [195, 145, 205, 155], 2.0),
            det("Bowl", [398, 0, 400, 4], 9.0),
        ];
        let g = object_grid(&dets, bowl, W, H, ObjectGrid::Centre, wv);
        assert!((g[7][7] - 1.0).abs() < 1e-5);
        // Top-right corner: centre (399, 2) -> x = 399*15/400 = 14, y = 0: row 0, column 14.
        assert!((g[0][14] - 1.0).abs() < 1e-5);
        let nonzero = g.iter().flatten().filter(|v| **v != 0.0).count();
        assert_eq!(nonzero, 2);
        let only_mug = object_grid(&dets[..1], bowl, W, H, ObjectGrid::Centre, wv);
        assert!((only_mug[7][7] - wv.cosine(mug, bowl)).abs() < 1e-6);
    }

    #[test]
    fn the_extent_grid_marks_every_cell_a_box_covers_keeping_the_max() {
        let wv = WordVectors::global();
        let bowl = object_id("Bowl").unwrap();
        let mug = object_id("Mug").unwrap();
        // The mug spans x 0..=199 -> columns 0..=7 (199 * 15 / 400 = 7.46), y 0..=99 -> rows 0..=4
        // (99 * 15 / 300 = 4.95); the bowl spans x 180..=219 -> 6..=8 (180 * 15 / 400 = 6.75), y 60..=89
        // -> rows 3..=4; a 1-pixel box at (399, 299) marks cell (14, 14) only (399 * 15 / 400 = 14.96).
        let dets = [
            det("Mug", [0, 0, 200, 100], 2.0),
            det("Bowl", [180, 60, 220, 90], 2.0),
            det("Bowl", [399, 299, 400, 300], 9.0),
        ];
        let g = object_grid(&dets, bowl, W, H, ObjectGrid::Extent, wv);
        let m = wv.cosine(mug, bowl);
        for (y, row) in g.iter().enumerate() {
            for (x, &v) in row.iter().enumerate() {
                let in_bowl = (6..=8).contains(&x) && (3..=4).contains(&y);
                let in_mug = x <= 7 && y <= 4;
                let want = if in_bowl || (x, y) == (14, 14) {
                    1.0
                } else if in_mug {
                    m
                } else {
                    0.0
                };
                assert!((v - want).abs() < 1e-6, "cell row {y} column {x}: {v}, want {want}");
            }
        }
        // The centre grid of the same boxes marks one cell per box.
        let centre = object_grid(&dets, bowl, W, H, ObjectGrid::Centre, wv);
        assert_eq!(centre.iter().flatten().filter(|v| **v != 0.0).count(), 3);
    }
}
