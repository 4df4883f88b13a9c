//! The rooms: floor plan, walls, furniture and objects as axis-aligned boxes.
//!
//! A [`Scene`] is pure geometry and semantics, the input of the renderer, the top-down map and the
//! walkable grid. Rooms are made by [`generate`] deterministically from their iTHOR name and a seed;
//! tests build small rooms by hand with [`Scene::empty`] and [`Scene::add`].
//!
//! Conventions: metres; `x` east, `z` north, `y` up; the floor is `y = 0`. The grid cell `(i, j)`
//! covers `x in [0.5 i, 0.5 i + 0.5]`, `z in [0.5 j, 0.5 j + 0.5]`.

mod catalog;
mod gen;

pub use catalog::{style_of, Material};
pub use gen::{generate, parse_scene_name, GenError, SCENE_NUMBERS};

use omt_common::objects::{split_of, ObjectId, RoomType, Split, OBJECT_NAMES};

/// Version of the room generator and renderer: bump it whenever a change alters rooms, views or boxes,
/// so that stored datasets made by an older version are detected as stale.
pub const GENERATOR_VERSION: u32 = 1;

/// Grid cell size in metres (the paper's 0.5 m grid).
pub const CELL: f32 = 0.5;
/// Half-size of the agent's square footprint: a cell is blocked when furniture overlaps the square of
/// this half-size around its centre.
pub const AGENT_HALF: f32 = 0.15;

/// A scene selection ([`select_scenes`]) that names something else than rooms.
#[derive(Debug, thiserror::Error)]
#[error(
    "bad --scenes {spec:?}: use all, train, val, eval, a room type (kitchen, living_room, bedroom, bathroom) or comma-separated room names"
)]
pub struct SelectError {
    /// The selection as given.
    pub spec: String,
    /// Why its first bad name is not a room.
    #[source]
    pub source: GenError,
}

/// The room names a `--scenes` value selects (of `omt-sim` and of the learner's eval, oracle and
/// tables): `all`, a split (`train`, `val`, `eval`), a room type (`kitchen`, ...), or comma-separated
/// room names.
pub fn select_scenes(spec: &str) -> Result<Vec<String>, SelectError> {
    let all = SCENE_NUMBERS.iter().map(|n| (format!("FloorPlan{n}"), *n));
    let pick =
        |f: &dyn Fn(u32) -> bool| all.clone().filter(|(_, n)| f(*n)).map(|(s, _)| s).collect::<Vec<_>>();
    let out = match spec {
        "all" => pick(&|_| true),
        "train" => pick(&|n| split_of(n) == Some(Split::Train)),
        "val" => pick(&|n| split_of(n) == Some(Split::Val)),
        "eval" => pick(&|n| split_of(n) == Some(Split::Eval)),
        _ => match RoomType::ALL.iter().find(|t| t.name() == spec) {
            Some(ty) => pick(&|n| RoomType::of_scene_number(n) == Some(*ty)),
            None => {
                let names: Vec<String> = spec.split(',').map(|s| s.trim().to_string()).collect();
                for n in &names {
                    parse_scene_name(n).map_err(|source| SelectError { spec: spec.to_owned(), source })?;
                }
                names
            }
        },
    };
    Ok(out)
}

/// An axis-aligned box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Lowest corner (x, y, z).
    pub min: [f32; 3],
    /// Highest corner (x, y, z).
    pub max: [f32; 3],
}

impl Aabb {
    /// The box between two corners given in any order.
    pub fn new(a: [f32; 3], b: [f32; 3]) -> Aabb {
        Aabb {
            min: [a[0].min(b[0]), a[1].min(b[1]), a[2].min(b[2])],
            max: [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2])],
        }
    }

    /// Centre point.
    pub fn centre(&self) -> [f32; 3] {
        [
            0.5 * (self.min[0] + self.max[0]),
            0.5 * (self.min[1] + self.max[1]),
            0.5 * (self.min[2] + self.max[2]),
        ]
    }

    /// True when the floor footprints overlap with positive area.
    pub fn overlaps_xz(&self, x0: f32, z0: f32, x1: f32, z1: f32) -> bool {
        self.min[0] < x1 && x0 < self.max[0] && self.min[2] < z1 && z0 < self.max[2]
    }

    /// The union of two boxes.
    pub fn union(&self, o: &Aabb) -> Aabb {
        Aabb::new(
            [self.min[0].min(o.min[0]), self.min[1].min(o.min[1]), self.min[2].min(o.min[2])],
            [self.max[0].max(o.max[0]), self.max[1].max(o.max[1]), self.max[2].max(o.max[2])],
        )
    }
}

/// One box of an instance, with its look.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Part {
    /// Where it is.
    pub aabb: Aabb,
    /// Linear RGB in [0, 1], already varied per instance.
    pub color: [f32; 3],
    /// Its procedural texture.
    pub material: Material,
}

/// One object instance: a class of the 147-name vocabulary made of one or more boxes.
#[derive(Clone, Debug, PartialEq)]
pub struct Instance {
    /// Object id (index into `OBJECT_NAMES`).
    pub class: ObjectId,
    /// Its boxes.
    pub parts: Vec<Part>,
    /// Whether it blocks the cells its footprint covers (furniture, not wall fixtures or small things).
    pub blocks: bool,
}

impl Instance {
    /// The union of the parts.
    pub fn bounds(&self) -> Aabb {
        let mut b = self.parts[0].aabb;
        for p in &self.parts[1..] {
            b = b.union(&p.aabb);
        }
        b
    }

    /// The class name.
    pub fn name(&self) -> &'static str {
        OBJECT_NAMES[self.class as usize]
    }
}

/// A room.
#[derive(Clone, Debug)]
pub struct Scene {
    /// iTHOR name, e.g. `FloorPlan201`.
    pub name: String,
    /// Its room type.
    pub room_type: RoomType,
    /// Grid columns (along x).
    pub cols: usize,
    /// Grid rows (along z).
    pub rows: usize,
    /// Floor plan, `cols * rows`, index `j * cols + i`: true where the room has floor.
    pub inside: Vec<bool>,
    /// Ceiling height in metres.
    pub ceiling: f32,
    /// Floor look.
    pub floor: Part,
    /// Wall and ceiling looks (colour, material).
    pub wall: Part,
    /// Ceiling look.
    pub ceiling_part: Part,
    /// Wall boxes, derived from the floor plan by [`Scene::rebuild_walls`].
    pub walls: Vec<Part>,
    /// Other structure without an object class (the door); never reported as boxes.
    pub structure: Vec<Part>,
    /// The objects.
    pub instances: Vec<Instance>,
}

impl Scene {
    /// An empty rectangular room of `cols x rows` cells with plain walls (for tests and tools).
    pub fn empty(name: &str, room_type: RoomType, cols: usize, rows: usize) -> Scene {
        let plain = |c: [f32; 3], m| Part { aabb: Aabb::new([0.0; 3], [0.0; 3]), color: c, material: m };
        let mut s = Scene {
            name: name.to_string(),
            room_type,
            cols,
            rows,
            inside: vec![true; cols * rows],
            ceiling: 2.6,
            floor: plain([0.55, 0.45, 0.35], Material::Wood),
            wall: plain([0.8, 0.78, 0.72], Material::Paint),
            ceiling_part: plain([0.92, 0.92, 0.9], Material::Paint),
            walls: Vec::new(),
            structure: Vec::new(),
            instances: Vec::new(),
        };
        s.rebuild_walls();
        s
    }

    /// Adds an instance and returns its index.
    pub fn add(&mut self, class: ObjectId, parts: Vec<Part>, blocks: bool) -> usize {
        self.instances.push(Instance { class, parts, blocks });
        self.instances.len() - 1
    }

    /// Whether cell `(i, j)` has floor (false off the grid).
    pub fn is_inside(&self, i: i32, j: i32) -> bool {
        i >= 0
            && j >= 0
            && (i as usize) < self.cols
            && (j as usize) < self.rows
            && self.inside[j as usize * self.cols + i as usize]
    }

    /// Centre of cell `(i, j)` on the floor (x, z).
    pub fn cell_centre(i: i32, j: i32) -> (f32, f32) {
        ((i as f32 + 0.5) * CELL, (j as f32 + 0.5) * CELL)
    }

    /// The cells the agent may stand on: floor with no blocking furniture over its footprint.
    pub fn walkable(&self) -> Vec<bool> {
        let mut w = self.inside.clone();
        for inst in self.instances.iter().filter(|i| i.blocks) {
            for p in &inst.parts {
                // Parts high above the floor (a shelf over a desk) do not stop the agent.
                if p.aabb.min[1] > 1.0 {
                    continue;
                }
                mark_blocked(&mut w, self.cols, self.rows, &p.aabb);
            }
        }
        w
    }

    /// Recomputes the wall boxes from the floor plan.
    pub fn rebuild_walls(&mut self) {
        let t = 0.05;
        let h = self.ceiling;
        let mut walls = Vec::new();
        // Runs of boundary edges along x (walls facing north or south) and along z.
        for j in 0..=self.rows as i32 {
            for side in [-1, 1] {
                let mut run: Option<i32> = None;
                for i in 0..=self.cols as i32 {
                    // side 1: floor cell at row j-1 with nothing at row j (wall to its north).
                    let edge = if side == 1 {
                        self.is_inside(i, j - 1) && !self.is_inside(i, j)
                    } else {
                        self.is_inside(i, j) && !self.is_inside(i, j - 1)
                    };
                    match (edge, run) {
                        (true, None) => run = Some(i),
                        (false, Some(s)) => {
                            let z = j as f32 * CELL;
                            let (z0, z1) = if side == 1 { (z, z + t) } else { (z - t, z) };
                            walls.push(Aabb::new([s as f32 * CELL, 0.0, z0], [i as f32 * CELL, h, z1]));
                            run = None;
                        }
                        _ => {}
                    }
                }
            }
        }
        for i in 0..=self.cols as i32 {
            for side in [-1, 1] {
                let mut run: Option<i32> = None;
                for j in 0..=self.rows as i32 {
                    let edge = if side == 1 {
                        self.is_inside(i - 1, j) && !self.is_inside(i, j)
                    } else {
                        self.is_inside(i, j) && !self.is_inside(i - 1, j)
                    };
                    match (edge, run) {
                        (true, None) => run = Some(j),
                        (false, Some(s)) => {
                            let x = i as f32 * CELL;
                            let (x0, x1) = if side == 1 { (x, x + t) } else { (x - t, x) };
                            walls.push(Aabb::new([x0, 0.0, s as f32 * CELL], [x1, h, j as f32 * CELL]));
                            run = None;
                        }
                        _ => {}
                    }
                }
            }
        }
        let (color, material) = (self.wall.color, self.wall.material);
        self.walls = walls.into_iter().map(|aabb| Part { aabb, color, material }).collect();
    }

    /// Ids of the object classes present in the room.
    pub fn classes(&self) -> Vec<ObjectId> {
        let mut c: Vec<ObjectId> = self.instances.iter().map(|i| i.class).collect();
        c.sort_unstable();
        c.dedup();
        c
    }

    /// The paper targets of this room's type that have no instance here.
    pub fn absent_targets(&self) -> Vec<&'static str> {
        let present = self.classes();
        self.room_type
            .targets()
            .iter()
            .copied()
            .filter(|t| omt_common::objects::object_id(t).is_none_or(|id| !present.contains(&id)))
            .collect()
    }
}

/// Marks the cells whose agent square overlaps `b`'s footprint as blocked.
fn mark_blocked(w: &mut [bool], cols: usize, rows: usize, b: &Aabb) {
    let lo_i = ((b.min[0] / CELL).floor() as i32 - 1).max(0);
    let hi_i = ((b.max[0] / CELL).ceil() as i32 + 1).min(cols as i32 - 1);
    let lo_j = ((b.min[2] / CELL).floor() as i32 - 1).max(0);
    let hi_j = ((b.max[2] / CELL).ceil() as i32 + 1).min(rows as i32 - 1);
    for j in lo_j..=hi_j {
        for i in lo_i..=hi_i {
            let (cx, cz) = Scene::cell_centre(i, j);
            if b.overlaps_xz(cx - AGENT_HALF, cz - AGENT_HALF, cx + AGENT_HALF, cz + AGENT_HALF) {
                w[j as usize * cols + i as usize] = false;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_selections() {
        assert_eq!(select_scenes("all").unwrap().len(), 120);
        assert_eq!(select_scenes("train").unwrap().len(), 80);
        assert_eq!(select_scenes("eval").unwrap().len(), 20);
        assert_eq!(select_scenes("val").unwrap().len(), 20);
        assert_eq!(select_scenes("bathroom").unwrap()[0], "FloorPlan401");
        assert_eq!(select_scenes("FloorPlan1, FloorPlan2").unwrap(), vec!["FloorPlan1", "FloorPlan2"]);
        let e = select_scenes("FloorPlan1,Kitchen9").unwrap_err();
        let e = format!("{e}: {}", e.source);
        assert!(e.contains("Kitchen9") && e.contains("living_room"), "{e}");
    }

    #[test]
    fn furniture_blocks_the_cells_under_it_only() {
        let mut s = Scene::empty("t", RoomType::Kitchen, 4, 3);
        let part = Part {
            aabb: Aabb::new([0.5, 0.0, 0.5], [1.0, 0.9, 1.1]),
            color: [1.0; 3],
            material: Material::Wood,
        };
        s.add(21, vec![part], true);
        let w = s.walkable();
        // Covers cell (1, 1) fully and 0.1 m of (1, 2): only (1, 1) is blocked.
        assert!(!w[s.cols + 1]);
        assert!(w[2 * s.cols + 1]);
        assert_eq!(w.iter().filter(|b| !**b).count(), 1);
    }

    #[test]
    fn walls_enclose_an_l_shaped_floor() {
        let mut s = Scene::empty("t", RoomType::Bedroom, 3, 3);
        s.inside[2 * 3 + 2] = false;
        s.rebuild_walls();
        // A rectangle has 4 wall runs; an L-shape has 6.
        assert_eq!(s.walls.len(), 6);
    }
}
