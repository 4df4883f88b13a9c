//! Per-state data of a whole room: every reachable state's boxes, and from them each target's goal
//! states and distances. This is what an environment needs besides the pixels, and what the dataset
//! builder stores next to the features.

use crate::render::{Detection, Geometry, Renderer};
use crate::scene::Scene;
use crate::task::target_visible;
use crate::world::{goal_distances, World};
use omt_common::objects::ObjectId;

/// A room's states, transitions and per-state boxes.
#[derive(Clone, Debug)]
pub struct StateTable {
    /// The states and transitions.
    pub world: World,
    /// Boxes of every state, indexed by state.
    pub detections: Vec<Vec<Detection>>,
    /// Image size the boxes are in.
    pub width: usize,
    /// Image height.
    pub height: usize,
}

impl StateTable {
    /// Renders every reachable state of `scene` (boxes only) on `threads` threads.
    pub fn build(scene: &Scene, renderer: &Renderer, threads: usize) -> StateTable {
        let world = World::new(scene);
        let geom = Geometry::new(scene);
        let n = world.num_states();
        let threads = threads.clamp(1, 16).min(n.max(1));
        let mut detections: Vec<Vec<Detection>> = vec![Vec::new(); n];
        let chunk = n.div_ceil(threads).max(1);
        std::thread::scope(|sc| {
            for (k, out) in detections.chunks_mut(chunk).enumerate() {
                let (world, geom) = (&world, &geom);
                sc.spawn(move || {
                    for (j, slot) in out.iter_mut().enumerate() {
                        *slot = renderer.detect_state(geom, &world.state(k * chunk + j));
                    }
                });
            }
        });
        let cfg = renderer.config();
        StateTable { world, detections, width: cfg.width, height: cfg.height }
    }

    /// Which states see `target` within `visibility_distance`.
    pub fn goal_states(&self, target: ObjectId, visibility_distance: f32) -> Vec<bool> {
        self.detections.iter().map(|d| target_visible(d, target, visibility_distance)).collect()
    }

    /// Fewest actions from each state to a state where `target` is visible; -1 where none can be
    /// reached (d* for SPL).
    pub fn goal_distances(&self, target: ObjectId, visibility_distance: f32) -> Vec<i32> {
        goal_distances(self.world.transitions(), &self.goal_states(target, visibility_distance))
    }

    /// The object classes visible (box within the distance) somewhere in the room, sorted.
    pub fn visible_classes(&self, visibility_distance: f32) -> Vec<ObjectId> {
        let mut c: Vec<ObjectId> = self
            .detections
            .iter()
            .flatten()
            .filter(|d| d.distance <= visibility_distance)
            .map(|d| d.class)
            .collect();
        c.sort_unstable();
        c.dedup();
        c
    }
}
