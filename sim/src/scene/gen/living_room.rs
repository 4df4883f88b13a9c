//! The living-room recipe: a sofa against a wall with a coffee table in front, the television on a low
//! stand facing the sofa, arm chairs, a side table, a bookcase, a dining table with chairs in large
//! rooms, an ottoman, pillows on the seats, the laptop, the bowl, things on the floor, small things on
//! tables and shelves, paintings and curtained windows.

use super::furniture::ARMCHAIR_SEAT;
use super::{id, scale, Builder, Frame};
use crate::scene::Material;

/// Height of the sofa's seat, where pillows and the laptop go.
const SOFA_SEAT: f32 = 0.45;
/// Height of the coffee table in front of the sofa.
const COFFEE_TABLE_HEIGHT: f32 = 0.45;
/// Height of the low stand the television stands on.
const TV_STAND_HEIGHT: f32 = 0.5;
/// The side of an arm chair's square footprint.
const ARMCHAIR_SIZE: f32 = 0.85;
/// The height recorded for an arm chair's footprint, which wall fixtures behind it must clear (its
/// back, built in `furniture.rs`, reaches 0.9 m).
const ARMCHAIR_HEIGHT: f32 = 0.8;
/// Height of the side table.
const SIDE_TABLE_HEIGHT: f32 = 0.6;
/// Height of the bookcase.
const BOOKCASE_HEIGHT: f32 = 1.8;
/// Height of the ottoman.
const OTTOMAN_HEIGHT: f32 = 0.42;

/// Small things on the tables and shelves of a living room.
const LIVING_ROOM_THINGS: [&str; 12] = [
    "RemoteControl",
    "Box",
    "Newspaper",
    "KeyChain",
    "CreditCard",
    "CellPhone",
    "Vase",
    "Statue",
    "Candle",
    "TissueBox",
    "Book",
    "Watch",
];

impl Builder {
    pub(super) fn living_room(&mut self) {
        let mut seats = Vec::new();
        let mut tables = Vec::new();
        let sofa = self.sofa_and_coffee_table(&mut seats, &mut tables);
        // The television on a low stand, facing the sofa when possible.
        if self.rng.chance(0.94) {
            tables.extend(self.tv_stand(sofa.map(|f| (f.facing + 2) % 4)));
        }
        for _ in 0..self.rng.int(1, 2) {
            seats.extend(self.armchair_seat());
        }
        if self.rng.chance(0.6) {
            if let Some(f) = self.against_wall(0.5, 0.5, SIDE_TABLE_HEIGHT, None) {
                tables.push(self.table(id("TableTop"), &f, SIDE_TABLE_HEIGHT, true));
            }
        }
        let mut shelves = Vec::new();
        if self.rng.chance(0.65) {
            if let Some(f) = self.against_wall(1.0, 0.35, BOOKCASE_HEIGHT, None) {
                shelves = self.shelf(&f, BOOKCASE_HEIGHT, 4);
            }
        }
        if self.rng.chance(0.45) && self.cols() >= 12 {
            tables.extend(self.table_with_chairs(1.2, 0.8, (2, 4)));
        }
        if self.rng.chance(0.5) {
            if let Some(f) = self.free_standing(0.5, 0.5, OTTOMAN_HEIGHT, None, None) {
                let p = self.part(id("Ottoman"), f.aabb(0.0, f.w, 0.0, f.d, 0.0, OTTOMAN_HEIGHT));
                self.scene.add(id("Ottoman"), vec![p], true);
            }
        }
        if self.rng.chance(0.88) {
            let n = self.rng.int(1, 3);
            for _ in 0..n {
                self.pillow(&seats);
            }
        }
        let mut tops = tables.clone();
        tops.extend(&shelves);
        let mut laptop_places = tables.clone();
        laptop_places.extend(&seats);
        if self.rng.chance(0.88) {
            self.put_on("Laptop", &laptop_places);
        }
        if self.rng.chance(0.88) {
            self.put_on("Bowl", &tops);
        }
        if self.rng.chance(0.9) && !self.put_on_floor("GarbageCan", true) {
            self.put_on_floor("GarbageCan", false);
        }
        if self.rng.chance(0.6) {
            self.put_on_floor("HousePlant", true);
        }
        if self.rng.chance(0.6) {
            self.floor_lamp();
        }
        let n = self.rng.int(5, 10) as usize;
        self.scatter(&LIVING_ROOM_THINGS, n, &tops);
        for _ in 0..self.rng.int(1, 3) {
            self.picture("Painting");
        }
        for _ in 0..self.rng.int(1, 2) {
            self.window(true);
        }
    }

    /// The sofa against a wall, its seat a surface in `seats`, and the coffee table in front of it
    /// (into `tables`); returns the sofa's frame.
    fn sofa_and_coffee_table(&mut self, seats: &mut Vec<usize>, tables: &mut Vec<usize>) -> Option<Frame> {
        let sofa = self.against_wall(2.0, 0.9, 0.85, None);
        if let Some(f) = sofa {
            let class = id("Sofa");
            let base = self.part(class, f.aabb(0.0, f.w, 0.0, f.d, 0.1, SOFA_SEAT));
            let (c, m) = (base.color, base.material);
            let parts = vec![
                base,
                Builder::part_color(f.aabb(0.0, f.w, 0.0, 0.22, SOFA_SEAT, 0.88), scale(c, 0.92), m),
                Builder::part_color(f.aabb(0.0, 0.18, 0.0, f.d, SOFA_SEAT, 0.62), scale(c, 0.85), m),
                Builder::part_color(f.aabb(f.w - 0.18, f.w, 0.0, f.d, SOFA_SEAT, 0.62), scale(c, 0.85), m),
                Builder::part_color(
                    f.aabb(0.05, f.w - 0.05, 0.05, f.d - 0.05, 0.0, 0.1),
                    [0.15, 0.1, 0.08],
                    Material::Wood,
                ),
            ];
            self.scene.add(class, parts, true);
            self.add_surface(&f, 0.2, f.w - 0.2, 0.24, f.d - 0.05, SOFA_SEAT, 1.0);
            seats.push(self.surfaces.len() - 1);
            // The coffee table in front of the sofa.
            let (fx, fz) = f.front_point(0.6);
            if let Some(t) =
                self.free_standing(1.0, 0.6, COFFEE_TABLE_HEIGHT, Some((fx, fz, 0.3)), Some(f.facing))
            {
                tables.push(self.table(id("TableTop"), &t, COFFEE_TABLE_HEIGHT, true));
            }
        }
        sofa
    }

    /// The television on a low stand against a wall, facing `prefer` when it can; returns the stand's
    /// surface (the television's foot takes its middle).
    fn tv_stand(&mut self, prefer: Option<u8>) -> Option<usize> {
        let f = self.against_wall(1.4, 0.45, TV_STAND_HEIGHT, prefer)?;
        let si = self.table(id("Shelf"), &f, TV_STAND_HEIGHT, false);
        self.surfaces[si].items.push(f.aabb(0.3, 1.1, 0.0, 0.45, 0.0, 0.0).xz());
        self.television(&f, TV_STAND_HEIGHT);
        Some(si)
    }

    /// An arm chair against a wall, or else free-standing; returns its seat surface.
    fn armchair_seat(&mut self) -> Option<usize> {
        let f = self
            .against_wall(ARMCHAIR_SIZE, ARMCHAIR_SIZE, ARMCHAIR_HEIGHT, None)
            .or_else(|| self.free_standing(ARMCHAIR_SIZE, ARMCHAIR_SIZE, ARMCHAIR_HEIGHT, None, None))?;
        self.armchair(&f);
        self.add_surface(&f, 0.15, f.w - 0.15, 0.22, f.d - 0.05, ARMCHAIR_SEAT, 1.0);
        Some(self.surfaces.len() - 1)
    }
}
