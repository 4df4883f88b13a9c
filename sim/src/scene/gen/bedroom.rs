//! The bedroom recipe: the bed against a wall with night stands at its head, a lamp on a night stand,
//! a dresser (sometimes with the television on it), a desk with its chair and lamp, a bookcase, the
//! alarm clock, books, a plant, pillows and the teddy bear on the bed, things on the floor, small
//! things on tops and shelves, and a picture, a window and a mirror on the walls.

use super::{id, Builder, Frame};
use crate::scene::Material;

/// Height of the bed frame, on which the mattress and the blanket lie.
const BED_FRAME_HEIGHT: f32 = 0.3;
/// Height of the blanket's top, where pillows, books and the teddy bear go.
const BED_TOP: f32 = 0.58;
/// A night stand's width along the wall.
const NIGHTSTAND_WIDTH: f32 = 0.45;
/// A night stand's depth from the wall.
const NIGHTSTAND_DEPTH: f32 = 0.4;
/// A night stand's height.
const NIGHTSTAND_HEIGHT: f32 = 0.55;
/// Height of the dresser (the television sometimes stands on it).
const DRESSER_HEIGHT: f32 = 0.8;
/// Height of the desk.
const DESK_HEIGHT: f32 = 0.75;
/// Height of the bookcase.
const BOOKCASE_HEIGHT: f32 = 1.6;

/// Small things on the tops and shelves of a bedroom.
const BEDROOM_THINGS: [&str; 11] = [
    "CellPhone",
    "KeyChain",
    "CreditCard",
    "Watch",
    "Pen",
    "Pencil",
    "CD",
    "Box",
    "Mug",
    "TissueBox",
    "Candle",
];

impl Builder {
    pub(super) fn bedroom(&mut self) {
        let (beds, nightstands) = self.bed_and_nightstands();
        let mut tops = nightstands.clone();
        if self.rng.chance(0.9) && !self.put_on("Lamp", &nightstands) {
            if let Some(f) = self.against_wall(NIGHTSTAND_WIDTH, NIGHTSTAND_DEPTH, NIGHTSTAND_HEIGHT, None) {
                let si = self.table(id("NightStand"), &f, NIGHTSTAND_HEIGHT, false);
                tops.push(si);
                self.put_on("Lamp", &[si]);
            }
        }
        let dresser = self.dresser();
        if let Some((_, si)) = dresser {
            tops.push(si);
        }
        let desk: Vec<usize> = self.desk().into_iter().collect();
        tops.extend(&desk);
        let mut shelves = Vec::new();
        if self.rng.chance(0.55) {
            if let Some(f) = self.against_wall(0.9, 0.35, BOOKCASE_HEIGHT, None) {
                shelves = self.shelf(&f, BOOKCASE_HEIGHT, 4);
            }
        }
        let mut clock_places = nightstands.clone();
        clock_places.extend(&desk);
        if let Some((_, si)) = dresser {
            clock_places.push(si);
        }
        if self.rng.chance(0.88) {
            self.put_on("AlarmClock", &clock_places);
        }
        let mut book_places = tops.clone();
        book_places.extend(&beds);
        book_places.extend(&shelves);
        if self.rng.chance(0.9) {
            let n = self.rng.int(1, 3);
            for _ in 0..n {
                self.put_on("Book", &book_places);
            }
        }
        if self.rng.chance(0.88) {
            let mut places = tops.clone();
            places.extend(&shelves);
            self.bedroom_plant(&places);
        }
        for _ in 0..self.rng.int(1, 2) {
            self.pillow(&beds);
        }
        if self.rng.chance(0.4) {
            self.put_on("TeddyBear", &beds);
        }
        if self.rng.chance(0.5) {
            self.put_on("Laptop", &book_places);
        }
        if self.rng.chance(0.7) {
            self.put_on_floor("GarbageCan", true);
        }
        if self.rng.chance(0.4) {
            self.put_on_floor("LaundryHamper", true);
        }
        for name in ["BaseballBat", "BasketBall", "TennisRacket", "Box"] {
            if self.rng.chance(0.25) {
                self.put_on_floor(name, false);
            }
        }
        let mut places = tops.clone();
        places.extend(&shelves);
        let n = self.rng.int(3, 8) as usize;
        self.scatter(&BEDROOM_THINGS, n, &places);
        self.bedroom_walls();
    }

    /// The bed against a wall, single or double, and night stands on either side of its head
    /// against the same wall; returns the bed's surface and the night stands' surfaces.
    fn bed_and_nightstands(&mut self) -> (Vec<usize>, Vec<usize>) {
        let double = self.rng.chance(0.6);
        let w = if double { 1.6 } else { 1.0 };
        let mut beds = Vec::new();
        let mut tops = Vec::new();
        if let Some(f) = self.against_wall(w, 2.0, 1.0, None) {
            let class = id("Bed");
            let frame = Builder::part_color(
                f.aabb(0.0, f.w, 0.0, f.d, 0.0, BED_FRAME_HEIGHT),
                [0.4, 0.28, 0.18],
                Material::Wood,
            );
            let mattress =
                self.part(class, f.aabb(0.03, f.w - 0.03, 0.08, f.d - 0.03, BED_FRAME_HEIGHT, 0.55));
            let blanket_c = [self.rng.range(0.2, 0.8), self.rng.range(0.2, 0.8), self.rng.range(0.3, 0.9)];
            let blanket = Builder::part_color(
                f.aabb(0.0, f.w, 0.75, f.d, BED_FRAME_HEIGHT, BED_TOP),
                blanket_c,
                Material::Fabric,
            );
            let head = Builder::part_color(
                f.aabb(0.0, f.w, 0.0, 0.08, 0.0, 1.05),
                [0.35, 0.24, 0.15],
                Material::Wood,
            );
            self.scene.add(class, vec![frame, mattress, blanket, head], true);
            self.add_surface(&f, 0.1, f.w - 0.1, 0.1, f.d - 0.1, BED_TOP, 1.0);
            beds.push(self.surfaces.len() - 1);
            // Night stands on either side of the head, against the same wall.
            for side in [-1.0f32, 1.0] {
                if !double && side > 0.0 && self.rng.chance(0.5) {
                    continue;
                }
                let u = if side < 0.0 { -0.3 } else { f.w + 0.3 };
                let (cx, cz) = f.world(u, 0.22);
                let ns = Frame::new(cx, cz, NIGHTSTAND_WIDTH, NIGHTSTAND_DEPTH, f.facing);
                if self.fits(ns.rect(), true) {
                    self.commit(ns.rect(), NIGHTSTAND_HEIGHT, true);
                    tops.push(self.table(id("NightStand"), &ns, NIGHTSTAND_HEIGHT, false));
                }
            }
        }
        (beds, tops)
    }

    /// Sometimes a dresser against a wall, sometimes with the television on it; returns its frame
    /// and surface.
    fn dresser(&mut self) -> Option<(Frame, usize)> {
        if !self.rng.chance(0.75) {
            return None;
        }
        let f = self.against_wall(1.2, 0.5, DRESSER_HEIGHT, None)?;
        let si = self.table(id("Dresser"), &f, DRESSER_HEIGHT, false);
        if self.rng.chance(0.3) {
            self.surfaces[si].items.push(f.aabb(0.2, 1.0, 0.0, 0.5, 0.0, 0.0).xz());
            self.television(&f, DRESSER_HEIGHT);
        }
        Some((f, si))
    }

    /// Sometimes a desk against a wall with its chair, sometimes a desk lamp; returns its surface.
    fn desk(&mut self) -> Option<usize> {
        if !self.rng.chance(0.65) {
            return None;
        }
        let f = self.against_wall(1.2, 0.6, DESK_HEIGHT, None)?;
        let si = self.table(id("Desk"), &f, DESK_HEIGHT, true);
        let p = f.front_point(0.3);
        self.chair_near(p, Some((f.facing + 2) % 4));
        if self.rng.chance(0.5) {
            self.put_on("DeskLamp", &[si]);
        }
        Some(si)
    }

    /// The house plant: on the floor or on one of `places`, whichever works.
    fn bedroom_plant(&mut self, places: &[usize]) {
        let on_floor = self.rng.chance(0.6);
        if on_floor && self.put_on_floor("HousePlant", true) {
            return;
        }
        if !self.put_on("HousePlant", places) {
            self.put_on_floor("HousePlant", true);
        }
    }

    /// A poster or a painting, usually a window, sometimes a mirror.
    fn bedroom_walls(&mut self) {
        let kind = if self.rng.chance(0.5) { "Poster" } else { "Painting" };
        self.picture(kind);
        if self.rng.chance(0.8) {
            let c = self.rng.chance(0.5);
            self.window(c);
        }
        if self.rng.chance(0.4) {
            if let Some(s) = self.free_wall_slot(1.0, None, 0.5) {
                let at = s.wall_point();
                self.wall_fixture(id("Mirror"), s, at, 0.5, 1.1, 1.9, 0.02);
            }
        }
    }
}
