//! Per-state data of a whole room: every reachable state's boxes, and from them each target's goal
//! states and distances. This is what an environment needs besides the pixels, and what the dataset
//! builder stores next to the features.

use crate::render::{Detection, Geometry, Renderer, View};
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
        StateTable::build_with_views(scene, renderer, threads, false, &|_, _| {})
    }

    /// Renders every reachable state once, hands each view to `sink` (state index, view; called from
    /// the worker threads, in no particular order) and keeps the boxes. With `rgb` the views are
    /// shaded, so a dataset builder gets pixels and boxes from one pass.
    pub fn build_with_views(
        scene: &Scene,
        renderer: &Renderer,
        threads: usize,
        rgb: bool,
        sink: &(dyn Fn(usize, &View) + Sync),
    ) -> StateTable {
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
                        let i = k * chunk + j;
                        let view = renderer.render_state(geom, &world.state(i), rgb);
                        *slot = renderer.detections(geom, &view);
                        sink(i, &view);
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::RenderConfig;
    use crate::scene::{Aabb, Material, Part};
    use omt_common::objects::{object_id, RoomType};
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn one_pass_with_views_gives_the_same_boxes_and_goals() {
        let mut s = Scene::empty("t", RoomType::Bedroom, 4, 4);
        let lamp = Part {
            aabb: Aabb::new([0.1, 0.0, 1.8], [0.3, 1.2, 2.0]),
            color: [0.9; 3],
            material: Material::Fabric,
        };
        s.add(object_id("Lamp").unwrap(), vec![lamp], true);
        let r = Renderer::new(RenderConfig { width: 80, height: 60, ..RenderConfig::default() }).unwrap();
        let a = StateTable::build(&s, &r, 1);
        let seen = AtomicUsize::new(0);
        let b = StateTable::build_with_views(&s, &r, 3, true, &|_, v| {
            assert_eq!(v.rgb.len(), 80 * 60 * 3);
            seen.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(seen.load(Ordering::Relaxed), a.world.num_states());
        assert_eq!(a.detections, b.detections);
        let lamp = object_id("Lamp").unwrap();
        let d = a.goal_distances(lamp, 1.5);
        assert!(
            d.contains(&0) && d.iter().all(|v| *v >= 0),
            "the lamp is seen from some state, reachable from all"
        );
        assert_eq!(a.visible_classes(1.5), vec![lamp]);
    }
}
