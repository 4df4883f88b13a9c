//! The shapes of things: how each piece of furniture (tables, chairs, bookcases, the television, arm
//! chairs, the floor lamp), each wall fixture with more than one box (windows with blinds or curtains,
//! pictures) and each small object with parts (laptop, lamps, plant, appliances) is built from boxes.
//! Where things go is decided by the room recipes and the placement engine in `mod.rs`.

use super::{id, scale, Builder, Frame, DIRS, OPEN_ABOVE};
use crate::scene::{Aabb, Material};
use omt_common::objects::ObjectId;

/// Height of a dining table (kitchen and living room).
const DINING_TABLE_HEIGHT: f32 = 0.76;
/// Height of an arm chair's seat, where pillows and the laptop go.
pub(super) const ARMCHAIR_SEAT: f32 = 0.42;
/// Thickness of a table top; the legs or the body end below it.
const TABLE_TOP_THICKNESS: f32 = 0.04;
/// The side of the floor lamp's square footprint.
const FLOOR_LAMP_SIZE: f32 = 0.35;
/// The floor lamp's height (the top of its shade).
const FLOOR_LAMP_HEIGHT: f32 = 1.6;
/// How many wall positions `floor_lamp` tries.
const FLOOR_LAMP_TRIES: usize = 60;

impl Builder {
    /// Builds a small object's boxes centred at (x, z) standing on height `y`; `size` is in world axes.
    pub(super) fn small_object(
        &mut self,
        name: &str,
        x: f32,
        z: f32,
        y: f32,
        size: [f32; 3],
        facing: u8,
    ) -> usize {
        let class = id(name);
        let (hw, hd, h) = (size[0] / 2.0, size[1] / 2.0, size[2]);
        let full = Aabb::new([x - hw, y, z - hd], [x + hw, y + h, z + hd]);
        let sub = |fx0: f32, fx1: f32, fz0: f32, fz1: f32, fy0: f32, fy1: f32| {
            Aabb::new(
                [x - hw + fx0 * size[0], y + fy0 * h, z - hd + fz0 * size[1]],
                [x - hw + fx1 * size[0], y + fy1 * h, z - hd + fz1 * size[1]],
            )
        };
        // The "back" of an oriented object (screen of a laptop, door of a microwave) in unit coordinates.
        let back = |t0: f32, t1: f32| match facing {
            0 => (0.0, 1.0, t0, t1),
            2 => (0.0, 1.0, 1.0 - t1, 1.0 - t0),
            1 => (t0, t1, 0.0, 1.0),
            _ => (1.0 - t1, 1.0 - t0, 0.0, 1.0),
        };
        let dark = [0.05, 0.05, 0.07];
        let parts = match name {
            "Laptop" => {
                let (a, b, c, d) = back(0.0, 0.08);
                let base = self.part(class, sub(0.0, 1.0, 0.0, 1.0, 0.0, 0.1));
                let screen = self.part(class, sub(a, b, c, d, 0.1, 1.0));
                vec![base, screen]
            }
            "Lamp" => {
                let pole = Builder::part_color(
                    sub(0.4, 0.6, 0.4, 0.6, 0.0, 0.55),
                    [0.35, 0.3, 0.25],
                    Material::Metal,
                );
                let foot =
                    Builder::part_color(sub(0.3, 0.7, 0.3, 0.7, 0.0, 0.08), [0.3, 0.25, 0.2], Material::Wood);
                let shade = self.part(class, sub(0.0, 1.0, 0.0, 1.0, 0.55, 1.0));
                vec![foot, pole, shade]
            }
            "DeskLamp" => {
                let foot = self.part(class, sub(0.2, 0.8, 0.2, 0.8, 0.0, 0.06));
                let arm = self.part(class, sub(0.45, 0.55, 0.45, 0.55, 0.0, 0.85));
                let head = Builder::part_color(
                    sub(0.1, 0.9, 0.1, 0.9, 0.8, 1.0),
                    [0.95, 0.9, 0.6],
                    Material::Plastic,
                );
                vec![foot, arm, head]
            }
            "HousePlant" => {
                let pot = Builder::part_color(
                    sub(0.2, 0.8, 0.2, 0.8, 0.0, 0.35),
                    [0.6, 0.32, 0.2],
                    Material::Ceramic,
                );
                let leaves = self.part(class, sub(0.0, 1.0, 0.0, 1.0, 0.35, 1.0));
                vec![pot, leaves]
            }
            "Microwave" | "CoffeeMachine" | "Toaster" => {
                let body = self.part(class, full);
                let (a, b, c, d) = back(0.9, 1.0);
                let (a, b, c, d) =
                    if facing % 2 == 0 { (0.1, 0.7, c, d + 0.005) } else { (a, b + 0.005, 0.1, 0.7) };
                let (ya, yb) = if name == "Toaster" { (0.6, 1.01) } else { (0.15, 0.85) };
                let window = Builder::part_color(sub(a, b, c, d, ya, yb), dark, Material::Screen);
                vec![body, window]
            }
            _ => vec![self.part(class, full)],
        };
        self.scene.add(class, parts, false)
    }

    /// A table (TableTop, Desk, NightStand...) of class `class` with legs; returns its top surface.
    pub(super) fn table(&mut self, class: ObjectId, f: &Frame, h: f32, legs: bool) -> usize {
        let top = self.part(class, f.aabb(0.0, f.w, 0.0, f.d, h - TABLE_TOP_THICKNESS, h));
        let mut parts = vec![top];
        if legs {
            let c = parts[0].color;
            let m = parts[0].material;
            let l = 0.05;
            for (u, v) in [(0.0, 0.0), (f.w - l, 0.0), (0.0, f.d - l), (f.w - l, f.d - l)] {
                parts.push(Builder::part_color(
                    f.aabb(u, u + l, v, v + l, 0.0, h - TABLE_TOP_THICKNESS),
                    scale(c, 0.8),
                    m,
                ));
            }
        } else {
            let body = self.part(class, f.aabb(0.0, f.w, 0.02, f.d, 0.0, h - TABLE_TOP_THICKNESS));
            // A drawer line across the front.
            let line = Builder::part_color(
                f.aabb(0.05, f.w - 0.05, f.d, f.d + 0.01, h - 0.2, h - 0.17),
                scale(body.color, 0.5),
                Material::Wood,
            );
            parts.extend([body, line]);
        }
        self.scene.add(class, parts, true);
        self.add_surface(f, 0.02, f.w - 0.02, 0.02, f.d - 0.02, h, OPEN_ABOVE);
        self.surfaces.len() - 1
    }

    /// A free-standing dining table `w x d` with between `chairs.0` and `chairs.1` chairs around it;
    /// returns its top surface.
    pub(super) fn table_with_chairs(&mut self, w: f32, d: f32, chairs: (i32, i32)) -> Option<usize> {
        let f = self.free_standing(w, d, DINING_TABLE_HEIGHT, None, None)?;
        let si = self.table(id("TableTop"), &f, DINING_TABLE_HEIGHT, true);
        let (cx, cz) = ((f.x0 + f.x1) / 2.0, (f.z0 + f.z1) / 2.0);
        for _ in 0..self.rng.int(chairs.0, chairs.1) {
            self.chair_near((cx, cz), None);
        }
        Some(si)
    }

    pub(super) fn chair_near(&mut self, near: (f32, f32), facing: Option<u8>) {
        let Some(f) = self.free_standing(0.45, 0.45, 0.9, Some((near.0, near.1, 0.5)), facing) else {
            return;
        };
        let class = id("Chair");
        let seat = self.part(class, f.aabb(0.0, f.w, 0.0, f.d, 0.42, 0.47));
        let (c, m) = (seat.color, seat.material);
        let mut parts = vec![seat, Builder::part_color(f.aabb(0.0, f.w, 0.0, 0.05, 0.47, 0.95), c, m)];
        for (u, v) in [(0.0, 0.0), (f.w - 0.04, 0.0), (0.0, f.d - 0.04), (f.w - 0.04, f.d - 0.04)] {
            parts.push(Builder::part_color(f.aabb(u, u + 0.04, v, v + 0.04, 0.0, 0.42), scale(c, 0.8), m));
        }
        self.scene.add(class, parts, true);
    }

    /// A bookcase with `levels` boards; returns the surfaces.
    pub(super) fn shelf(&mut self, f: &Frame, h: f32, levels: usize) -> Vec<usize> {
        let class = id("Shelf");
        let side = self.part(class, f.aabb(0.0, 0.03, 0.0, f.d, 0.0, h));
        let (c, m) = (side.color, side.material);
        let mut parts = vec![
            side,
            Builder::part_color(f.aabb(f.w - 0.03, f.w, 0.0, f.d, 0.0, h), c, m),
            Builder::part_color(f.aabb(0.0, f.w, 0.0, 0.02, 0.0, h), scale(c, 0.7), m),
        ];
        let mut out = Vec::new();
        let step = h / levels as f32;
        for k in 0..=levels {
            let y = (k as f32 * step).min(h - 0.03);
            parts.push(Builder::part_color(f.aabb(0.0, f.w, 0.0, f.d, y, y + 0.03), c, m));
            if k < levels {
                self.add_surface(f, 0.04, f.w - 0.04, 0.03, f.d - 0.02, y + 0.03, step - 0.06);
                out.push(self.surfaces.len() - 1);
            }
        }
        self.scene.add(class, parts, true);
        out
    }

    /// A window (with blinds or curtains) on a free wall.
    pub(super) fn window(&mut self, curtains: bool) {
        let Some(s) = self.free_wall_slot(0.85, None, 1.4) else { return };
        let at = s.wall_point();
        self.wall_fixture(id("Window"), s, at, 0.9, 0.9, 2.0, 0.02);
        if curtains {
            let (dx, _) = DIRS[s.dir as usize];
            for side in [-1.0f32, 1.0] {
                let off = side * 0.55;
                let p = if dx == 0 { (at.0 + off, at.1) } else { (at.0, at.1 + off) };
                self.wall_fixture(id("Curtains"), s, p, 0.22, 0.6, 2.2, 0.06);
            }
        } else {
            self.wall_fixture(id("Blinds"), s, at, 0.95, 1.75, 2.02, 0.04);
        }
    }

    /// A picture (Painting or Poster) on a free wall.
    pub(super) fn picture(&mut self, name: &str) {
        let (w, h) = (self.rng.range(0.35, 0.6), self.rng.range(0.3, 0.55));
        let Some(s) = self.free_wall_slot(1.2, None, w) else { return };
        let at = s.wall_point();
        let idx = self.wall_fixture(id(name), s, at, w, 1.35, 1.35 + h, 0.03);
        // The picture itself: a random colour field over the class colour.
        let mut p = self.scene.instances[idx].parts[0];
        p.color = [self.rng.range(0.2, 0.9), self.rng.range(0.2, 0.9), self.rng.range(0.2, 0.9)];
        p.aabb = shrink_on_wall(p.aabb, 0.04);
        self.scene.instances[idx].parts.push(p);
    }

    pub(super) fn television(&mut self, stand: &Frame, y: f32) {
        let class = id("Television");
        let w = self.rng.range(0.8, 1.1);
        let u0 = (stand.w - w) / 2.0;
        let foot = Builder::part_color(
            stand.aabb(stand.w / 2.0 - 0.15, stand.w / 2.0 + 0.15, 0.1, 0.3, y, y + 0.04),
            [0.1, 0.1, 0.1],
            Material::Plastic,
        );
        let neck = Builder::part_color(
            stand.aabb(stand.w / 2.0 - 0.04, stand.w / 2.0 + 0.04, 0.15, 0.2, y, y + 0.12),
            [0.1, 0.1, 0.1],
            Material::Plastic,
        );
        let bezel = Builder::part_color(
            stand.aabb(u0, u0 + w, 0.15, 0.2, y + 0.1, y + 0.1 + w * 0.6),
            [0.08, 0.08, 0.09],
            Material::Plastic,
        );
        let screen =
            self.part(class, stand.aabb(u0 + 0.03, u0 + w - 0.03, 0.2, 0.21, y + 0.13, y + 0.07 + w * 0.6));
        self.scene.add(class, vec![foot, neck, bezel, screen], false);
    }

    pub(super) fn armchair(&mut self, f: &Frame) {
        let class = id("ArmChair");
        let base = self.part(class, f.aabb(0.0, f.w, 0.0, f.d, 0.1, ARMCHAIR_SEAT));
        let (c, m) = (base.color, base.material);
        let parts = vec![
            base,
            Builder::part_color(f.aabb(0.0, f.w, 0.0, 0.2, ARMCHAIR_SEAT, 0.9), scale(c, 0.9), m),
            Builder::part_color(f.aabb(0.0, 0.14, 0.0, f.d, ARMCHAIR_SEAT, 0.62), scale(c, 0.85), m),
            Builder::part_color(f.aabb(f.w - 0.14, f.w, 0.0, f.d, ARMCHAIR_SEAT, 0.62), scale(c, 0.85), m),
            Builder::part_color(
                f.aabb(0.05, f.w - 0.05, 0.05, f.d - 0.05, 0.0, 0.1),
                [0.15, 0.1, 0.08],
                Material::Wood,
            ),
        ];
        self.scene.add(class, parts, true);
    }

    pub(super) fn pillow(&mut self, seats: &[usize]) {
        self.put_on("Pillow", seats);
    }

    pub(super) fn floor_lamp(&mut self) {
        let slots = self.slots();
        for _ in 0..FLOOR_LAMP_TRIES {
            let s = slots[self.rng.index(slots.len())];
            let shift = self.rng.range(-0.2, 0.2);
            let Some(f) = self.frame_at_slot(s, FLOOR_LAMP_SIZE, FLOOR_LAMP_SIZE, shift) else { continue };
            if self.fits(f.rect(), true) {
                self.commit(f.rect(), FLOOR_LAMP_HEIGHT, true);
                let class = id("FloorLamp");
                let foot = Builder::part_color(
                    f.aabb(0.07, 0.28, 0.07, 0.28, 0.0, 0.04),
                    [0.2, 0.2, 0.2],
                    Material::Metal,
                );
                let pole = Builder::part_color(
                    f.aabb(0.16, 0.19, 0.16, 0.19, 0.0, 1.25),
                    [0.2, 0.2, 0.2],
                    Material::Metal,
                );
                let shade = self
                    .part(class, f.aabb(0.0, FLOOR_LAMP_SIZE, 0.0, FLOOR_LAMP_SIZE, 1.25, FLOOR_LAMP_HEIGHT));
                self.scene.add(class, vec![foot, pole, shade], true);
                return;
            }
        }
    }
}

/// A picture's inner box: shrunk along the wall, pushed out a little from the frame.
fn shrink_on_wall(mut a: Aabb, m: f32) -> Aabb {
    a.min[1] += m;
    a.max[1] -= m;
    let (wx, wz) = (a.max[0] - a.min[0], a.max[2] - a.min[2]);
    if wx > wz {
        a.min[0] += m;
        a.max[0] -= m;
        a.min[2] -= 0.005;
        a.max[2] += 0.005;
    } else {
        a.min[2] += m;
        a.max[2] -= m;
        a.min[0] -= 0.005;
        a.max[0] += 0.005;
    }
    a
}
