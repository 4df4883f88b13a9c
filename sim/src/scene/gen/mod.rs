//! The room generator: iTHOR's 120 room names become rooms with type-specific furniture and object
//! placement rules, deterministically from the name and a seed.
//!
//! The rules follow where things are in AI2-THOR (`docs/paper.md`, `docs/sim.md`): appliances on counter
//! tops, the fridge against a wall, pillows on sofas, arm chairs and beds, the television on a stand
//! or dresser facing the room, the light switch beside the door, the toilet paper on its hanger by the
//! toilet, and so on. Every placement is checked against the floor plan, the other furniture, the
//! door's clearance and the connectivity of the walkable cells, and retried a bounded number of times;
//! a target that cannot be placed is simply absent (see [`Scene::absent_targets`]).
//!
//! This file is the placement engine that all rooms share: the floor plan and the door, wall slots,
//! frames (a footprint with a front), the fit test, and the surfaces small objects stand on.
//! `furniture.rs` builds each kind of furniture and object from boxes, and one file per room type
//! holds its recipe: `kitchen.rs`, `living_room.rs`, `bedroom.rs`, `bathroom.rs`.

mod bathroom;
mod bedroom;
mod furniture;
mod kitchen;
mod living_room;

use super::catalog::{small_size, style_of, Material};
use super::{Aabb, Part, Scene, AGENT_HALF, CELL};
use crate::rng::Rng;
use omt_common::objects::{object_id, ObjectId, RoomType};

/// How many random wall slots `door` tries to find two cells of wall for the door.
const DOOR_TRIES: usize = 100;
/// How many placements `against_wall` tries; the first half only on walls facing the preferred way.
const WALL_TRIES: usize = 120;
/// How many positions `free_standing` tries.
const FREE_TRIES: usize = 150;
/// How many positions `put_on` tries on each surface.
const SURFACE_TRIES: usize = 20;
/// How many wall positions `put_on_floor` tries.
const FLOOR_TRIES: usize = 80;
/// The clearance of a surface with nothing above it (a table, a kitchen island).
const OPEN_ABOVE: f32 = 2.0;

/// All 120 iTHOR scene numbers, kitchens first.
pub const SCENE_NUMBERS: [u32; 120] = {
    let mut out = [0u32; 120];
    let firsts = [1u32, 201, 301, 401];
    let mut t = 0;
    while t < 4 {
        let mut k = 0;
        while k < 30 {
            out[t * 30 + k] = firsts[t] + k as u32;
            k += 1;
        }
        t += 1;
    }
    out
};

/// Errors naming a room.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    /// The name is not one of iTHOR's 120 rooms.
    #[error("unknown room {0:?}: use FloorPlan1-30 (kitchens), FloorPlan201-230 (living rooms), FloorPlan301-330 (bedrooms) or FloorPlan401-430 (bathrooms)")]
    UnknownScene(String),
}

/// The scene number and room type of an iTHOR name such as `FloorPlan201`.
pub fn parse_scene_name(name: &str) -> Result<(u32, RoomType), GenError> {
    let unknown = || GenError::UnknownScene(name.to_string());
    let digits = name.strip_prefix("FloorPlan").ok_or_else(unknown)?;
    if digits.starts_with('0') || digits.starts_with('+') {
        return Err(unknown());
    }
    let n: u32 = digits.parse().map_err(|_| unknown())?;
    let ty = RoomType::of_scene_number(n).ok_or_else(unknown)?;
    Ok((n, ty))
}

/// Generates room `name` (an iTHOR name) with `seed`; the same pair always gives the same room.
pub fn generate(name: &str, seed: u64) -> Result<Scene, GenError> {
    let (_, ty) = parse_scene_name(name)?;
    let mut b = Builder::new(name, ty, seed);
    b.floor_plan();
    b.door();
    match ty {
        RoomType::Kitchen => b.kitchen(),
        RoomType::LivingRoom => b.living_room(),
        RoomType::Bedroom => b.bedroom(),
        RoomType::Bathroom => b.bathroom(),
    }
    Ok(b.scene)
}

/// The class id of a vocabulary name used by the generator (all are in the vocabulary: a test checks).
fn id(name: &str) -> ObjectId {
    object_id(name).unwrap_or(0)
}

/// A place on the floor with a front: local `u` runs along the width, `v` from the back (0) to the
/// front (depth).
#[derive(Clone, Copy, Debug)]
struct Frame {
    x0: f32,
    z0: f32,
    x1: f32,
    z1: f32,
    /// Direction the front faces: 0 north (+z), 1 east (+x), 2 south, 3 west.
    facing: u8,
    w: f32,
    d: f32,
}

impl Frame {
    fn new(cx: f32, cz: f32, w: f32, d: f32, facing: u8) -> Frame {
        let (hx, hz) = if facing % 2 == 0 { (w / 2.0, d / 2.0) } else { (d / 2.0, w / 2.0) };
        Frame { x0: cx - hx, z0: cz - hz, x1: cx + hx, z1: cz + hz, facing, w, d }
    }

    fn world(&self, u: f32, v: f32) -> (f32, f32) {
        match self.facing {
            0 => (self.x0 + u, self.z0 + v),
            2 => (self.x1 - u, self.z1 - v),
            1 => (self.x0 + v, self.z1 - u),
            _ => (self.x1 - v, self.z0 + u),
        }
    }

    fn aabb(&self, u0: f32, u1: f32, v0: f32, v1: f32, y0: f32, y1: f32) -> Aabb {
        let (ax, az) = self.world(u0, v0);
        let (bx, bz) = self.world(u1, v1);
        Aabb::new([ax, y0, az], [bx, y1, bz])
    }

    fn rect(&self) -> [f32; 4] {
        [self.x0, self.z0, self.x1, self.z1]
    }

    /// A point `out` metres in front of the middle of the front edge.
    fn front_point(&self, out: f32) -> (f32, f32) {
        self.world(self.w / 2.0, self.d + out)
    }
}

/// A flat top where small objects can stand.
#[derive(Clone, Debug)]
struct Surface {
    rect: [f32; 4],
    y: f32,
    facing: u8,
    items: Vec<[f32; 4]>,
    /// Largest object height that fits (shelves have a board above).
    clearance: f32,
}

/// A wall edge: floor cell `(i, j)` with no floor in direction `dir` (0 N, 1 E, 2 S, 3 W).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Slot {
    i: i32,
    j: i32,
    dir: u8,
}

const DIRS: [(i32, i32); 4] = [(0, 1), (1, 0), (0, -1), (-1, 0)];

impl Slot {
    /// The wall line's point at the middle of this edge, and the unit vector along the wall.
    fn wall_point(&self) -> (f32, f32) {
        let (cx, cz) = Scene::cell_centre(self.i, self.j);
        let (dx, dz) = DIRS[self.dir as usize];
        (cx + dx as f32 * CELL / 2.0, cz + dz as f32 * CELL / 2.0)
    }

    /// The direction facing away from this wall, into the room.
    fn inward(&self) -> u8 {
        (self.dir + 2) % 4
    }
}

struct Builder {
    scene: Scene,
    rng: Rng,
    /// Footprints of everything standing on the floor (blocking or not), with heights.
    floor_items: Vec<Aabb>,
    /// Rectangles kept free (the door's way in).
    reserved: Vec<[f32; 4]>,
    surfaces: Vec<Surface>,
    used_slots: Vec<Slot>,
    walk: Vec<bool>,
}

impl Builder {
    fn new(name: &str, ty: RoomType, seed: u64) -> Builder {
        let mut rng = Rng::from_name(name, seed);
        let (cols, rows) = match ty {
            RoomType::Kitchen => (rng.int(8, 12), rng.int(7, 10)),
            RoomType::LivingRoom => (rng.int(11, 15), rng.int(9, 12)),
            RoomType::Bedroom => (rng.int(9, 12), rng.int(8, 10)),
            RoomType::Bathroom => (rng.int(5, 7), rng.int(4, 6)),
        };
        let mut scene = Scene::empty(name, ty, cols as usize, rows as usize);
        let vary = |rng: &mut Rng, c: [f32; 3], k: f32| {
            let s = rng.range(1.0 - k, 1.0 + k);
            [
                (c[0] * s * rng.range(0.95, 1.05)).min(1.0),
                (c[1] * s).min(1.0),
                (c[2] * s * rng.range(0.95, 1.05)).min(1.0),
            ]
        };
        let (floor_c, floor_m, wall_c, wall_m) = match ty {
            RoomType::Kitchen => ([0.78, 0.76, 0.72], Material::Tile, [0.93, 0.9, 0.8], Material::Paint),
            RoomType::LivingRoom => ([0.62, 0.44, 0.28], Material::Wood, [0.86, 0.82, 0.72], Material::Paint),
            RoomType::Bedroom => ([0.62, 0.56, 0.5], Material::Carpet, [0.72, 0.8, 0.86], Material::Paint),
            RoomType::Bathroom => {
                ([0.85, 0.88, 0.9], Material::SmallTile, [0.8, 0.88, 0.92], Material::SmallTile)
            }
        };
        scene.floor.color = vary(&mut rng, floor_c, 0.12);
        scene.floor.material = floor_m;
        scene.wall.color = vary(&mut rng, wall_c, 0.08);
        scene.wall.material = wall_m;
        scene.ceiling = rng.range(2.5, 2.8);
        let walk = scene.inside.clone();
        Builder {
            scene,
            rng,
            floor_items: Vec::new(),
            reserved: Vec::new(),
            surfaces: Vec::new(),
            used_slots: Vec::new(),
            walk,
        }
    }

    fn cols(&self) -> i32 {
        self.scene.cols as i32
    }

    fn rows(&self) -> i32 {
        self.scene.rows as i32
    }

    /// Rectangle, L-shape or a partition wall.
    fn floor_plan(&mut self) {
        let (c, r) = (self.cols(), self.rows());
        let bath = self.scene.room_type == RoomType::Bathroom;
        let roll = self.rng.f32();
        if roll < 0.45 {
            // rectangle
        } else if roll < 0.78 || bath {
            let a = self.rng.int((c / 4).max(2), c / 2 - 1);
            let b = self.rng.int((r / 4).max(2), r / 2 - 1);
            let (east, north) = (self.rng.chance(0.5), self.rng.chance(0.5));
            for j in 0..b {
                for i in 0..a {
                    let ii = if east { c - 1 - i } else { i };
                    let jj = if north { r - 1 - j } else { j };
                    self.scene.inside[(jj * c + ii) as usize] = false;
                }
            }
        } else {
            // A partition: a wall stub one cell thick from a wall into the room.
            let along_x = self.rng.chance(0.5);
            let (span, other) = if along_x { (c, r) } else { (r, c) };
            let at = self.rng.int(3, other - 4);
            let len = self.rng.int(span * 3 / 10, span / 2);
            let from_far = self.rng.chance(0.5);
            for k in 0..len {
                let k = if from_far { span - 1 - k } else { k };
                let (i, j) = if along_x { (k, at) } else { (at, k) };
                self.scene.inside[(j * c + i) as usize] = false;
            }
        }
        self.scene.rebuild_walls();
        self.walk = self.scene.inside.clone();
    }

    fn slots(&self) -> Vec<Slot> {
        let mut out = Vec::new();
        for j in 0..self.rows() {
            for i in 0..self.cols() {
                if !self.scene.is_inside(i, j) {
                    continue;
                }
                for (dir, (dx, dz)) in DIRS.iter().enumerate() {
                    if !self.scene.is_inside(i + dx, j + dz) {
                        out.push(Slot { i, j, dir: dir as u8 });
                    }
                }
            }
        }
        out
    }

    /// The slot next to `s` along its wall (`step` = +1 or -1 along the wall's axis), if the wall goes on.
    fn neighbour_slot(&self, s: Slot, step: i32) -> Option<Slot> {
        let (dx, dz) = DIRS[s.dir as usize];
        let (ai, aj) = if dx == 0 { (step, 0) } else { (0, step) };
        let n = Slot { i: s.i + ai, j: s.j + aj, dir: s.dir };
        (self.scene.is_inside(n.i, n.j) && !self.scene.is_inside(n.i + dx, n.j + dz)).then_some(n)
    }

    fn door(&mut self) {
        let slots = self.slots();
        for _ in 0..DOOR_TRIES {
            let s = slots[self.rng.index(slots.len())];
            let Some(n) = self.neighbour_slot(s, 1) else { continue };
            let (ax, az) = s.wall_point();
            let (bx, bz) = n.wall_point();
            let (mx, mz) = ((ax + bx) / 2.0, (az + bz) / 2.0);
            let (dx, dz) = DIRS[s.dir as usize];
            // The door panel: 0.9 m wide, 2.05 m high, just inside the wall.
            let (hw, t) = (0.45, 0.03);
            let aabb = if dx == 0 {
                Aabb::new([mx - hw, 0.0, mz - dz as f32 * t], [mx + hw, 2.05, mz])
            } else {
                Aabb::new([mx - dx as f32 * t, 0.0, mz - hw], [mx, 2.05, mz + hw])
            };
            let c = self.rng.range(0.75, 1.1);
            self.scene.structure.push(Part {
                aabb,
                color: [0.45 * c, 0.3 * c, 0.18 * c],
                material: Material::Wood,
            });
            // Keep the way in free: the two door cells and two cells into the room.
            let (ix, iz) = (-dx as f32, -dz as f32);
            let far = (mx + ix * 1.0, mz + iz * 1.0);
            self.reserved.push([
                mx.min(far.0) - 0.5,
                mz.min(far.1) - 0.5,
                mx.max(far.0) + 0.5,
                mz.max(far.1) + 0.5,
            ]);
            self.used_slots.extend([s, n]);
            // The light switch beside the door, at 1.2 m.
            let side = if self.rng.chance(0.5) { -1 } else { 1 };
            for step in [side, -side] {
                let next = if step == 1 { self.neighbour_slot(n, 1) } else { self.neighbour_slot(s, -1) };
                if let Some(sw) = next {
                    let (px, pz) = if step == 1 { n.wall_point() } else { s.wall_point() };
                    let off = step as f32 * 0.4;
                    let (px, pz) = if dx == 0 { (px + off, pz) } else { (px, pz + off) };
                    self.wall_fixture(id("LightSwitch"), sw, (px, pz), 0.08, 1.15, 1.27, 0.02);
                    break;
                }
            }
            return;
        }
    }

    /// Puts a thin box of class `class` on the wall of `slot` centred at `at`, `width` wide, between
    /// heights `y0` and `y1`, `depth` thick.
    #[allow(clippy::too_many_arguments)]
    fn wall_fixture(
        &mut self,
        class: ObjectId,
        slot: Slot,
        at: (f32, f32),
        width: f32,
        y0: f32,
        y1: f32,
        depth: f32,
    ) -> usize {
        let (dx, dz) = DIRS[slot.dir as usize];
        let (wx, wz) = slot.wall_point();
        let hw = width / 2.0;
        let aabb = if dx == 0 {
            Aabb::new([at.0 - hw, y0, wz - dz as f32 * depth], [at.0 + hw, y1, wz])
        } else {
            Aabb::new([wx - dx as f32 * depth, y0, at.1 - hw], [wx, y1, at.1 + hw])
        };
        let part = self.part(class, aabb);
        self.used_slots.push(slot);
        if width > CELL {
            self.used_slots
                .extend([1, -1].iter().filter_map(|d| self.neighbour_slot(slot, *d)).collect::<Vec<_>>());
        }
        self.scene.add(class, vec![part], false)
    }

    /// A wall slot that is free, not behind anything taller than `y0`, with wall enough for `width`,
    /// and (optionally) the closest to a point.
    fn free_wall_slot(&mut self, y0: f32, near: Option<(f32, f32)>, width: f32) -> Option<Slot> {
        let mut slots: Vec<Slot> = self
            .slots()
            .into_iter()
            .filter(|s| !self.used_slots.contains(s))
            // Wider than a cell: the wall must go on at both sides.
            .filter(|s| {
                width <= CELL - 0.02
                    || [1, -1]
                        .iter()
                        .all(|d| self.neighbour_slot(*s, *d).is_some_and(|n| !self.used_slots.contains(&n)))
            })
            .filter(|s| {
                let (wx, wz) = s.wall_point();
                let (dx, dz) = DIRS[s.dir as usize];
                let (fx, fz) = (wx - dx as f32 * 0.3, wz - dz as f32 * 0.3);
                let r = [wx.min(fx) - 0.2, wz.min(fz) - 0.2, wx.max(fx) + 0.2, wz.max(fz) + 0.2];
                !self.floor_items.iter().any(|b| b.max[1] > y0 && b.overlaps_xz(r[0], r[1], r[2], r[3]))
            })
            .collect();
        if slots.is_empty() {
            return None;
        }
        match near {
            Some((x, z)) => {
                slots.sort_by(|a, b| {
                    let da = dist2(a.wall_point(), (x, z));
                    let db = dist2(b.wall_point(), (x, z));
                    da.total_cmp(&db)
                });
                Some(slots[0])
            }
            None => Some(slots[self.rng.index(slots.len())]),
        }
    }

    /// A part of class `class`'s look with this instance's colour variation.
    fn part(&mut self, class: ObjectId, aabb: Aabb) -> Part {
        let (c, material) = style_of(class);
        let s = self.rng.range(0.82, 1.12);
        let color = [
            (c[0] * s * self.rng.range(0.93, 1.07)).min(1.0),
            (c[1] * s).min(1.0),
            (c[2] * s * self.rng.range(0.93, 1.07)).min(1.0),
        ];
        Part { aabb, color, material }
    }

    fn part_color(aabb: Aabb, color: [f32; 3], material: Material) -> Part {
        Part { aabb, color, material }
    }

    /// Whether a footprint fits: on the floor plan, clear of other floor items, the reserved way in,
    /// and (for blocking items) without cutting any walkable cell off the rest.
    fn fits(&self, r: [f32; 4], blocks: bool) -> bool {
        let eps = 0.01;
        if r[0] < -eps || r[1] < -eps {
            return false;
        }
        // Every cell the footprint covers must have floor.
        let (i0, i1) = ((r[0] / CELL + eps).floor() as i32, ((r[2] / CELL) - eps).floor() as i32);
        let (j0, j1) = ((r[1] / CELL + eps).floor() as i32, ((r[3] / CELL) - eps).floor() as i32);
        for j in j0..=j1 {
            for i in i0..=i1 {
                if !self.scene.is_inside(i, j) {
                    return false;
                }
            }
        }
        let g = 0.03;
        if self.floor_items.iter().any(|b| b.overlaps_xz(r[0] - g, r[1] - g, r[2] + g, r[3] + g)) {
            return false;
        }
        if self.reserved.iter().any(|q| r[0] < q[2] && q[0] < r[2] && r[1] < q[3] && q[1] < r[3]) {
            return false;
        }
        if blocks {
            let before = largest_component(&self.walk, self.scene.cols, self.scene.rows);
            let mut after = self.walk.clone();
            let newly = block_rect(&mut after, self.scene.cols, self.scene.rows, r);
            let left = largest_component(&after, self.scene.cols, self.scene.rows);
            if left + newly < before || left < 4 {
                return false;
            }
        }
        true
    }

    fn commit(&mut self, r: [f32; 4], height: f32, blocks: bool) {
        self.floor_items.push(Aabb::new([r[0], 0.0, r[1]], [r[2], height, r[3]]));
        if blocks {
            let (c, rr) = (self.scene.cols, self.scene.rows);
            block_rect(&mut self.walk, c, rr, r);
        }
    }

    /// A frame `w x d` with its back against a wall (facing into the room).
    fn against_wall(&mut self, w: f32, d: f32, height: f32, prefer: Option<u8>) -> Option<Frame> {
        let slots = self.slots();
        for attempt in 0..WALL_TRIES {
            let s = slots[self.rng.index(slots.len())];
            if let Some(p) = prefer {
                if attempt < WALL_TRIES / 2 && s.inward() != p {
                    continue;
                }
            }
            let shift = self.rng.int(-1, 1) as f32 * 0.25;
            if let Some(f) = self.frame_at_slot(s, w, d, shift) {
                if self.fits(f.rect(), true) && self.approachable_after(&f) {
                    self.commit(f.rect(), height, true);
                    return Some(f);
                }
            }
        }
        None
    }

    fn frame_at_slot(&self, s: Slot, w: f32, d: f32, shift: f32) -> Option<Frame> {
        let (wx, wz) = s.wall_point();
        let (dx, dz) = DIRS[s.dir as usize];
        let gap = 0.02;
        let (cx, cz) = (wx - dx as f32 * (gap + d / 2.0), wz - dz as f32 * (gap + d / 2.0));
        let (cx, cz) = if dx == 0 { (cx + shift, cz) } else { (cx, cz + shift) };
        Some(Frame::new(cx, cz, w, d, s.inward()))
    }

    /// Whether, once `f` blocks its cells, the cell in front is still walkable.
    fn approachable_after(&self, f: &Frame) -> bool {
        let mut walk = self.walk.clone();
        block_rect(&mut walk, self.scene.cols, self.scene.rows, f.rect());
        [0.3, 0.55].iter().any(|out| {
            let (x, z) = f.front_point(*out);
            let (i, j) = ((x / CELL).floor() as i32, (z / CELL).floor() as i32);
            self.scene.is_inside(i, j) && walk[(j * self.cols() + i) as usize]
        })
    }

    /// A free-standing frame, near `near` when given (within `radius`), else anywhere.
    fn free_standing(
        &mut self,
        w: f32,
        d: f32,
        height: f32,
        near: Option<(f32, f32, f32)>,
        facing: Option<u8>,
    ) -> Option<Frame> {
        let (xm, zm) = (self.cols() as f32 * CELL, self.rows() as f32 * CELL);
        for _ in 0..FREE_TRIES {
            let (cx, cz) = match near {
                Some((x, z, rad)) => (x + self.rng.range(-rad, rad), z + self.rng.range(-rad, rad)),
                None => (self.rng.range(0.5, xm - 0.5), self.rng.range(0.5, zm - 0.5)),
            };
            let (cx, cz) = ((cx * 4.0).round() / 4.0, (cz * 4.0).round() / 4.0);
            let f = Frame::new(cx, cz, w, d, facing.unwrap_or(self.rng.int(0, 3) as u8));
            if self.fits(f.rect(), true) && self.approachable_after(&f) {
                self.commit(f.rect(), height, true);
                return Some(f);
            }
        }
        None
    }

    #[allow(clippy::too_many_arguments)]
    fn add_surface(&mut self, f: &Frame, u0: f32, u1: f32, v0: f32, v1: f32, y: f32, clearance: f32) {
        let a = f.aabb(u0, u1, v0, v1, y, y);
        self.surfaces.push(Surface {
            rect: [a.min[0], a.min[2], a.max[0], a.max[2]],
            y,
            facing: f.facing,
            items: Vec::new(),
            clearance,
        });
    }

    /// Puts a small object on one of `surfaces` (indices), trying each in random order.
    fn put_on(&mut self, name: &str, surfaces: &[usize]) -> bool {
        let Some(size) = small_size(name) else { return false };
        let mut order: Vec<usize> = surfaces.to_vec();
        for k in (1..order.len()).rev() {
            order.swap(k, self.rng.index(k + 1));
        }
        for &si in &order {
            let s = &self.surfaces[si];
            if size[2] > s.clearance {
                continue;
            }
            for _ in 0..SURFACE_TRIES {
                let s = &self.surfaces[si];
                let turn = self.rng.chance(0.3);
                let (w, d) = if turn ^ (s.facing % 2 == 1) { (size[1], size[0]) } else { (size[0], size[1]) };
                let inset = 0.02;
                let (sw, sd) =
                    (s.rect[2] - s.rect[0] - 2.0 * inset - w, s.rect[3] - s.rect[1] - 2.0 * inset - d);
                if sw < 0.0 || sd < 0.0 {
                    break;
                }
                let x = s.rect[0] + inset + self.rng.range(0.0, sw.max(1e-4)) + w / 2.0;
                let z = s.rect[1] + inset + self.rng.range(0.0, sd.max(1e-4)) + d / 2.0;
                let r = [x - w / 2.0, z - d / 2.0, x + w / 2.0, z + d / 2.0];
                let g = 0.01;
                if s.items
                    .iter()
                    .any(|q| r[0] - g < q[2] && q[0] < r[2] + g && r[1] - g < q[3] && q[1] < r[3] + g)
                {
                    continue;
                }
                let (y, facing) = (s.y, s.facing);
                self.surfaces[si].items.push(r);
                self.small_object(name, x, z, y, [w, d, size[2]], facing);
                return true;
            }
        }
        false
    }

    /// Puts a small object on the floor against a wall or beside furniture.
    fn put_on_floor(&mut self, name: &str, blocks: bool) -> bool {
        let Some(size) = small_size(name) else { return false };
        let slots = self.slots();
        for _ in 0..FLOOR_TRIES {
            let s = slots[self.rng.index(slots.len())];
            let shift = self.rng.range(-0.2, 0.2);
            let Some(f) = self.frame_at_slot(s, size[0], size[1], shift) else { continue };
            if self.fits(f.rect(), blocks) {
                self.commit(f.rect(), size[2], blocks);
                let (cx, cz) = ((f.x0 + f.x1) / 2.0, (f.z0 + f.z1) / 2.0);
                let (w, d) = (f.x1 - f.x0, f.z1 - f.z0);
                let idx = self.small_object(name, cx, cz, 0.0, [w, d, size[2]], f.facing);
                self.scene.instances[idx].blocks = blocks;
                return true;
            }
        }
        false
    }

    fn scatter(&mut self, names: &[&str], n: usize, surfaces: &[usize]) {
        for _ in 0..n {
            let name = names[self.rng.index(names.len())];
            self.put_on(name, surfaces);
        }
    }

    /// Whether the wall behind frame `f` goes on at `u` along it (floor in front, none behind).
    fn on_wall(&self, f: &Frame, u: f32) -> bool {
        let cell = |(x, z): (f32, f32)| ((x / CELL).floor() as i32, (z / CELL).floor() as i32);
        let (fi, fj) = cell(f.world(u, 0.1));
        let (bi, bj) = cell(f.world(u, -0.15));
        let margin = [u - 0.12, u + 0.12].iter().all(|&uu| {
            let (i, j) = cell(f.world(uu, 0.1));
            self.scene.is_inside(i, j)
        });
        margin && self.scene.is_inside(fi, fj) && !self.scene.is_inside(bi, bj)
    }
}

impl Aabb {
    /// The floor footprint [x0, z0, x1, z1].
    fn xz(&self) -> [f32; 4] {
        [self.min[0], self.min[2], self.max[0], self.max[2]]
    }

    /// Widens a box that may be flat in x or z to at least `w` in the flat axis.
    fn widen_xz(mut self, w: f32) -> Aabb {
        for a in [0, 2] {
            if self.max[a] - self.min[a] < w * 0.5 {
                let c = 0.5 * (self.max[a] + self.min[a]);
                self.min[a] = c - w / 2.0;
                self.max[a] = c + w / 2.0;
            }
        }
        self
    }
}

fn scale(c: [f32; 3], s: f32) -> [f32; 3] {
    [(c[0] * s).min(1.0), (c[1] * s).min(1.0), (c[2] * s).min(1.0)]
}

fn dist2(a: (f32, f32), b: (f32, f32)) -> f32 {
    (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)
}

/// Marks the cells whose agent square overlaps rectangle `r` as blocked; returns how many changed.
fn block_rect(w: &mut [bool], cols: usize, rows: usize, r: [f32; 4]) -> usize {
    let mut n = 0;
    for j in 0..rows as i32 {
        for i in 0..cols as i32 {
            let (cx, cz) = Scene::cell_centre(i, j);
            let k = j as usize * cols + i as usize;
            if w[k]
                && r[0] < cx + AGENT_HALF
                && cx - AGENT_HALF < r[2]
                && r[1] < cz + AGENT_HALF
                && cz - AGENT_HALF < r[3]
            {
                w[k] = false;
                n += 1;
            }
        }
    }
    n
}

/// Size of the largest 4-connected group of true cells.
pub(crate) fn largest_component(w: &[bool], cols: usize, rows: usize) -> usize {
    let mut seen = vec![false; w.len()];
    let mut best = 0;
    let mut stack = Vec::new();
    for s in 0..w.len() {
        if !w[s] || seen[s] {
            continue;
        }
        seen[s] = true;
        stack.push(s);
        let mut n = 0;
        while let Some(k) = stack.pop() {
            n += 1;
            let (i, j) = ((k % cols) as i32, (k / cols) as i32);
            for (dx, dz) in DIRS {
                let (a, b) = (i + dx, j + dz);
                if a >= 0 && b >= 0 && (a as usize) < cols && (b as usize) < rows {
                    let q = b as usize * cols + a as usize;
                    if w[q] && !seen[q] {
                        seen[q] = true;
                        stack.push(q);
                    }
                }
            }
        }
        best = best.max(n);
    }
    best
}

#[cfg(test)]
mod tests {
    use super::super::{Instance, GENERATOR_VERSION};
    use super::*;

    #[test]
    fn names_parse_and_bad_names_say_what_is_valid() {
        assert_eq!(parse_scene_name("FloorPlan1").unwrap(), (1, RoomType::Kitchen));
        assert_eq!(parse_scene_name("FloorPlan430").unwrap(), (430, RoomType::Bathroom));
        for bad in ["FloorPlan31", "FloorPlan0", "floorplan1", "FloorPlan01", "FloorPlan", "Kitchen1"] {
            let e = parse_scene_name(bad).unwrap_err().to_string();
            assert!(e.contains(bad) && e.contains("FloorPlan201-230"), "{e}");
        }
        assert_eq!(SCENE_NUMBERS[0], 1);
        assert_eq!(SCENE_NUMBERS[30], 201);
        assert_eq!(SCENE_NUMBERS[119], 430);
    }

    #[test]
    fn generation_is_deterministic_and_seed_dependent() {
        let a = generate("FloorPlan203", 0).unwrap();
        let b = generate("FloorPlan203", 0).unwrap();
        let c = generate("FloorPlan203", 1).unwrap();
        assert_eq!(a.instances, b.instances);
        assert_ne!(a.instances, c.instances);
    }

    #[test]
    fn every_room_is_sane() {
        for n in SCENE_NUMBERS {
            let s = generate(&format!("FloorPlan{n}"), 0).unwrap();
            let walk = s.walkable();
            let reach = largest_component(&walk, s.cols, s.rows);
            assert!(reach >= 8, "{}: only {reach} reachable cells", s.name);
            // Objects stay inside the room's bounding box and below the ceiling.
            for inst in &s.instances {
                let b = inst.bounds();
                assert!(
                    b.min[0] >= -0.01 && b.max[0] <= s.cols as f32 * CELL + 0.01,
                    "{} {}",
                    s.name,
                    inst.name()
                );
                assert!(
                    b.min[2] >= -0.01 && b.max[2] <= s.rows as f32 * CELL + 0.01,
                    "{} {}",
                    s.name,
                    inst.name()
                );
                assert!(b.max[1] <= s.ceiling, "{} {}", s.name, inst.name());
            }
            assert!(s.absent_targets().len() <= 2, "{}: absent {:?}", s.name, s.absent_targets());
        }
    }

    #[test]
    fn generator_names_are_in_the_vocabulary() {
        for n in [
            "CounterTop",
            "Drawer",
            "Shelf",
            "NightStand",
            "Dresser",
            "Desk",
            "ToiletPaperHanger",
            "HandTowelHolder",
            "Curtains",
            "Blinds",
            "Poster",
        ] {
            assert!(object_id(n).is_some(), "{n}");
        }
    }

    /// FNV-1a (64-bit) over a byte stream; every number goes in as its exact bits, little-endian.
    struct Fnv(u64);

    impl Fnv {
        fn bytes(&mut self, b: &[u8]) {
            for &x in b {
                self.0 ^= x as u64;
                self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
            }
        }

        fn u64(&mut self, v: u64) {
            self.bytes(&v.to_le_bytes());
        }

        fn f32s(&mut self, v: &[f32]) {
            for x in v {
                self.bytes(&x.to_bits().to_le_bytes());
            }
        }

        fn str(&mut self, s: &str) {
            self.u64(s.len() as u64);
            self.bytes(s.as_bytes());
        }

        fn bools(&mut self, v: &[bool]) {
            self.u64(v.len() as u64);
            self.bytes(&v.iter().map(|&b| b as u8).collect::<Vec<u8>>());
        }

        fn part(&mut self, p: &Part) {
            let Part { aabb: Aabb { min, max }, color, material } = p;
            self.f32s(min);
            self.f32s(max);
            self.f32s(color);
            self.str(&format!("{material:?}"));
        }

        fn parts(&mut self, v: &[Part]) {
            self.u64(v.len() as u64);
            for p in v {
                self.part(p);
            }
        }
    }

    /// A hash of everything `generate` returns for a room, plus its walkable cells and the size of the
    /// largest walkable group. The patterns name every field, so a new field of `Scene`, `Instance` or
    /// `Part` does not compile here until it is hashed too.
    fn room_fingerprint(s: &Scene) -> u64 {
        let Scene {
            name,
            room_type,
            cols,
            rows,
            inside,
            ceiling,
            floor,
            wall,
            ceiling_part,
            walls,
            structure,
            instances,
        } = s;
        let mut h = Fnv(0xcbf2_9ce4_8422_2325);
        h.str(name);
        h.str(&format!("{room_type:?}"));
        h.u64(*cols as u64);
        h.u64(*rows as u64);
        h.bools(inside);
        h.f32s(&[*ceiling]);
        h.parts(&[*floor, *wall, *ceiling_part]);
        h.parts(walls);
        h.parts(structure);
        h.u64(instances.len() as u64);
        for Instance { class, parts, blocks } in instances {
            h.u64(*class as u64);
            h.parts(parts);
            h.bools(&[*blocks]);
        }
        let walk = s.walkable();
        h.bools(&walk);
        h.u64(largest_component(&walk, *cols, *rows) as u64);
        h.0
    }

    /// `room_fingerprint` of the 120 rooms at seed 0, in `SCENE_NUMBERS` order, 5 rooms a line.
    #[rustfmt::skip]
    const ROOM_FINGERPRINTS: [u64; 120] = [
    // FloorPlan1-30
    0x3bc5e655025928aa, 0xea1c642aa3e0b5c7, 0x82bdcb9e02d0a1c5, 0x803b6e6816b127c8, 0x6d4cab9c98122e51,
    0xba0c7235df302d58, 0xb712433262e41989, 0x7c95b4e56fe6a473, 0x4be150d1feafc9b8, 0x0fd17eccc3cf1572,
    0x3e65bdf230b51cf2, 0x5c21c5ac50872ff3, 0xb99f0be5c418fdb1, 0x33aadd8249b4da07, 0x7ef91172b82285b8,
    0xf02b08f52c9741ce, 0x7dbf4612c6e6a0c5, 0x070d9b3df392d7cb, 0x84cd527f02664c0e, 0xe0a22a519fe7d284,
    0x330555b2a88f9a5f, 0xd6603c51400026f9, 0x028e6ce4f1e00d61, 0x46859fbdee73d33a, 0xa29221d89ddd1c97,
    0x4f7ba8c058126777, 0x4a6092f3330743f2, 0xafb27f936cb9e848, 0x990c05c068e5b2d8, 0x87330930e3e06ca1,
    // FloorPlan201-230
    0x2975aa6a6d38c00f, 0xfdb4fd6ef0c45109, 0x9c005f064db059a1, 0x3a59f6e2cfbd3e64, 0xb1214c34861e0ac1,
    0x5b97721eaaff91df, 0x60651e1e29c615ae, 0xbdb6b110ca5632ab, 0x57bba5ca7d25ccab, 0x14a49011b846daee,
    0x88f81040fd3b0ffb, 0x721c1d50c576fc87, 0xd892e41715e2edc8, 0x1f847a0f40306bc6, 0x03eb598919dcec9e,
    0x27d762713c90cd27, 0x62ca8d49a66d829d, 0xfc6431c507b749e9, 0x65786c315c2cc59b, 0x0fbbf62e1423e87f,
    0x696d4e367784ac8d, 0x0b205ecc056153c0, 0xdba7fdf0e927fa0e, 0xee593bba3ede504d, 0xebfcf716b8910b75,
    0x1d90aa9d2db6f1e2, 0x038b72f131d72565, 0x05069e8c6d20b634, 0xda60140d6b939fcc, 0x6b5bed7b66053293,
    // FloorPlan301-330
    0x4e6787b0d71dfe69, 0x21ff3aa11f102820, 0x77e603c77c8308ba, 0x28fb434605c1f3de, 0x27877c4a4b5e8b16,
    0xc079760c7bec0bbd, 0xd83984b8917f2934, 0xf3b889b308b0b4d9, 0x5667b210bd1555c9, 0x1f99078220738222,
    0xa689f0b926b68a26, 0x7e0cdac68d2c2134, 0x35836a3a3eb0adbc, 0xf0e458cc9f16aebd, 0xabb0cab29ed516a8,
    0x8c5a0477866c8609, 0x2a0df9b7d1f1d567, 0x6b0c2d7a75f4b08c, 0xa1ed9ce4b34ce29f, 0x8f6844e5892d36fb,
    0x3150264aa8a68e5c, 0xfd0e6d6b25e59391, 0x1ee728d9d467e65a, 0x9a6cafcc8f39ab27, 0x59e89a911e8e9e51,
    0x9dbc489c096a7c5b, 0x90c838000a90b689, 0xdc3d405959da4ae7, 0xe62032305b35268a, 0x9e9a7c2a9c414544,
    // FloorPlan401-430
    0xb6827dfe2807750c, 0x2144f149d5e1a751, 0x72e42f8ba32f1b4c, 0x7ce5eca10f48da20, 0xe0277bf56844365b,
    0x36890c5217b50081, 0x8bdec435df122a27, 0xfac07d5f36778581, 0x6f3ee9638610a0d3, 0xfebfa186dd4373bb,
    0x9ca15d56763d9777, 0x91f10a5a1d58ce0c, 0xb4c072e43fdd5ee3, 0x687932b928561220, 0x20e6bb8e93e61a0e,
    0x98cb362e73a38f66, 0xeb939f4a3a909583, 0x4573b7babb969952, 0x74a0454203a4dfd2, 0xd20513dbfdb75614,
    0xdb54967fd40039d2, 0x98844c71700bc5b1, 0x99fc597339854fa8, 0x46071ec4655158b4, 0x4050d4b6f7a3e1d1,
    0xa5441fc61054f9c2, 0x0da38086db01d39a, 0x346c2990fe59fea2, 0x8196c06be0379db1, 0x0a0b16153b6f06bf,
];

    /// The table above as Rust source, for pasting when a change of the rooms is intended.
    fn fingerprint_table(prints: &[u64]) -> String {
        let mut out = String::new();
        for (k, row) in prints.chunks(5).enumerate() {
            if k % 6 == 0 {
                let first = SCENE_NUMBERS[k * 5];
                out += &format!("    // FloorPlan{}-{}\n", first, first + 29);
            }
            let cells: Vec<String> = row.iter().map(|p| format!("{p:#018x},")).collect();
            out += &format!("    {}\n", cells.join(" "));
        }
        out
    }

    /// Guards refactors of the generator: every room must stay bit-identical (geometry, looks, objects,
    /// walkable cells). Floating-point here is only + - * / floor round min max, so the bits are the
    /// same on every IEEE machine.
    #[test]
    fn every_room_keeps_its_fingerprint() {
        let prints: Vec<u64> = SCENE_NUMBERS
            .iter()
            .map(|n| room_fingerprint(&generate(&format!("FloorPlan{n}"), 0).unwrap()))
            .collect();
        let changed: Vec<String> = SCENE_NUMBERS
            .iter()
            .zip(prints.iter().zip(&ROOM_FINGERPRINTS))
            .filter(|(_, (now, pinned))| now != pinned)
            .map(|(n, _)| format!("FloorPlan{n}"))
            .collect();
        assert!(
            changed.is_empty(),
            "{} of 120 rooms are no longer what the generator made (seed 0): {}.\n\
             If you meant only to restructure the code, it changed the output: find the change (an RNG \
             call moved or dropped, a constant or an expression that is not bit-identical) and undo it.\n\
             If you meant to change the rooms: bump GENERATOR_VERSION (now {GENERATOR_VERSION}) in \
             sim/src/scene/mod.rs so that stored datasets are seen as stale, rebuild them, and replace \
             the body of ROOM_FINGERPRINTS in {} with:\n{}",
            changed.len(),
            changed.join(" "),
            file!(),
            fingerprint_table(&prints)
        );
    }
}
