//! The kitchen recipe: counter modules (a cabinet or drawers under a stone top, some with a wall
//! cabinet above) along up to three walls, the sink and the stove on modules of their own, the fridge
//! against a wall, an island or a table with chairs, the targets Microwave, Toaster and CoffeeMachine
//! on the counters, the garbage can, and kitchen things on counters and tables.

use super::{id, scale, Builder, Frame, Slot, OPEN_ABOVE};
use crate::scene::{style_of, Material, CELL};

/// Height of the counter tops, where the sink, the stove and the appliances stand.
const COUNTER_HEIGHT: f32 = 0.94;
/// Thickness of a stone counter top.
const COUNTER_TOP_THICKNESS: f32 = 0.04;
/// Height of the cabinets under a counter top.
const CABINET_HEIGHT: f32 = COUNTER_HEIGHT - COUNTER_TOP_THICKNESS;
/// Height of the recessed plinth (toe kick) under the counter cabinets.
const KICK_HEIGHT: f32 = 0.08;
/// A counter module's width along the wall: one wall slot.
const MODULE_WIDTH: f32 = CELL;
/// A counter module's depth: with the gap to the wall it stays clear of the next cell's agent square.
const MODULE_DEPTH: f32 = 0.55;
/// Height of the fridge.
const FRIDGE_HEIGHT: f32 = 1.85;

/// Small things on the counters and tables of a kitchen.
const KITCHEN_THINGS: [&str; 26] = [
    "Apple",
    "Tomato",
    "Bread",
    "Pan",
    "Knife",
    "Fork",
    "Spoon",
    "Mug",
    "Plate",
    "Cup",
    "Egg",
    "Lettuce",
    "Potato",
    "Kettle",
    "ButterKnife",
    "DishSponge",
    "PaperTowelRoll",
    "PepperShaker",
    "SaltShaker",
    "Spatula",
    "Ladle",
    "WineBottle",
    "SoapBottle",
    "Glassbottle",
    "Container",
    "Vase",
];

impl Builder {
    pub(super) fn kitchen(&mut self) {
        let counters = self.counters();
        let mut free: Vec<usize> = counters.iter().map(|c| c.1).collect();
        // The sink and the stove take a module each.
        if let Some((f, si)) = self.take_module(&counters, &mut free) {
            self.sink(&f, si);
        }
        if let Some((f, si)) = self.take_module(&counters, &mut free) {
            self.stove(&f, si);
        }
        self.fridge();
        let tables = self.island_or_table(&mut free);
        // Appliances on counters (the targets Toaster, Microwave, CoffeeMachine).
        for name in ["Microwave", "Toaster", "CoffeeMachine"] {
            if self.rng.chance(0.9) {
                self.put_on(name, &free);
            }
        }
        if self.rng.chance(0.92) && !self.put_on_floor("GarbageCan", true) {
            self.put_on_floor("GarbageCan", false);
        }
        let mut holders = free.clone();
        holders.extend(&tables);
        if self.rng.chance(0.9) {
            self.put_on("Bowl", &holders);
        }
        let n = self.rng.int(8, 16) as usize;
        self.scatter(&KITCHEN_THINGS, n, &holders);
        if self.rng.chance(0.3) {
            self.put_on("HousePlant", &holders);
        }
        if self.rng.chance(0.75) {
            self.window(false);
        }
        if self.rng.chance(0.3) {
            self.picture("Painting");
        }
    }

    /// Counter modules along one or two walls, and a third when those gave few; each run gets one
    /// stone top. Returns each module's frame and top surface.
    fn counters(&mut self) -> Vec<(Frame, usize)> {
        let mut counters: Vec<(Frame, usize)> = Vec::new();
        let slots = self.slots();
        let start = slots[self.rng.index(slots.len())];
        let mut runs = vec![start];
        if self.rng.chance(0.65) {
            // An L-shaped counter: a second run on a wall at right angles.
            if let Some(s) = slots.iter().find(|s| s.dir == (start.dir + 1) % 4) {
                runs.push(*s);
            }
        }
        // A third run when the first two gave few modules (short walls, the door in the way).
        runs.push(slots[self.rng.index(slots.len())]);
        let counter_class = id("CounterTop");
        for (k, first) in runs.into_iter().enumerate() {
            if k == 2 && counters.len() >= 6 {
                break;
            }
            let mut top_parts = Vec::new();
            let mut line = vec![first];
            for dir in [1, -1] {
                let mut cur = first;
                while let Some(n) = self.neighbour_slot(cur, dir) {
                    line.push(n);
                    cur = n;
                }
            }
            let want = self.rng.int(4, 9) as usize;
            line.truncate(want);
            for s in line {
                if let Some((f, si)) = self.counter_module(s) {
                    top_parts.push(f.aabb(0.0, f.w, 0.0, f.d + 0.02, CABINET_HEIGHT, COUNTER_HEIGHT));
                    counters.push((f, si));
                }
            }
            if !top_parts.is_empty() {
                let c = style_of(counter_class).0;
                let s = self.rng.range(0.7, 1.2);
                let parts = top_parts
                    .into_iter()
                    .map(|a| Builder::part_color(a, scale(c, s), Material::Stone))
                    .collect();
                self.scene.add(counter_class, parts, true);
            }
        }
        counters
    }

    /// One counter module at wall slot `s`: a cabinet or drawers with a handle over a toe kick, the
    /// surface of its (not yet built) top, and sometimes a wall cabinet above. Returns its frame and
    /// surface, or `None` when it does not fit.
    fn counter_module(&mut self, s: Slot) -> Option<(Frame, usize)> {
        let f = self.frame_at_slot(s, MODULE_WIDTH, MODULE_DEPTH, 0.0)?;
        // Modules touch their neighbours: test a slightly narrower footprint.
        let r = f.rect();
        let narrow = [r[0] + 0.035, r[1] + 0.035, r[2] - 0.035, r[3] - 0.035];
        if !(self.fits(narrow, true) && self.approachable_after(&f)) {
            return None;
        }
        self.commit(narrow, COUNTER_HEIGHT, true);
        let drawer = self.rng.chance(0.3);
        let class = id(if drawer { "Drawer" } else { "Cabinet" });
        let body = self.part(class, f.aabb(0.01, f.w - 0.01, 0.0, f.d - 0.03, KICK_HEIGHT, CABINET_HEIGHT));
        let handle = Builder::part_color(
            f.aabb(0.2, 0.3, f.d - 0.03, f.d - 0.01, 0.75, 0.78),
            [0.6, 0.6, 0.62],
            Material::Metal,
        );
        let kick = Builder::part_color(
            f.aabb(0.0, f.w, 0.0, f.d - 0.06, 0.0, KICK_HEIGHT),
            [0.15, 0.12, 0.1],
            Material::Plastic,
        );
        self.scene.add(class, vec![body, handle], true);
        self.scene.structure.push(kick);
        self.add_surface(&f, 0.0, f.w, 0.03, f.d - 0.01, COUNTER_HEIGHT, 0.5);
        let si = self.surfaces.len() - 1;
        if self.rng.chance(0.6) {
            let up = self.part(id("Cabinet"), f.aabb(0.01, f.w - 0.01, 0.0, 0.35, 1.5, 2.15));
            self.scene.add(id("Cabinet"), vec![up], false);
        }
        Some((f, si))
    }

    /// Takes a random module out of `free` (surface indices), with its frame from `counters`.
    fn take_module(&mut self, counters: &[(Frame, usize)], free: &mut Vec<usize>) -> Option<(Frame, usize)> {
        if free.is_empty() {
            return None;
        }
        let k = self.rng.index(free.len());
        let si = free.swap_remove(k);
        counters.iter().find(|c| c.1 == si).copied()
    }

    /// The sink, its basin and faucet on counter module `f` (surface `si`, now full).
    fn sink(&mut self, f: &Frame, si: usize) {
        let whole = self.surfaces[si].rect;
        self.surfaces[si].items.push(whole);
        let sink = self.part(
            id("Sink"),
            f.aabb(0.04, f.w - 0.04, 0.1, f.d - 0.06, COUNTER_HEIGHT, COUNTER_HEIGHT + 0.02),
        );
        self.scene.add(id("Sink"), vec![sink], false);
        let basin = Builder::part_color(
            f.aabb(0.08, f.w - 0.08, 0.14, f.d - 0.1, COUNTER_HEIGHT, COUNTER_HEIGHT + 0.025),
            [0.55, 0.57, 0.6],
            Material::Metal,
        );
        self.scene.add(id("SinkBasin"), vec![basin], false);
        let faucet =
            self.part(id("Faucet"), f.aabb(0.22, 0.28, 0.04, 0.1, COUNTER_HEIGHT, COUNTER_HEIGHT + 0.26));
        self.scene.add(id("Faucet"), vec![faucet], false);
    }

    /// The stove's burners and knobs on counter module `f` (surface `si`, now full), sometimes a pot.
    fn stove(&mut self, f: &Frame, si: usize) {
        let whole = self.surfaces[si].rect;
        self.surfaces[si].items.push(whole);
        for (u, v) in [(0.05, 0.08), (0.27, 0.08), (0.05, 0.32), (0.27, 0.32)] {
            let b = self.part(
                id("StoveBurner"),
                f.aabb(u, u + 0.18, v, v + 0.18, COUNTER_HEIGHT, COUNTER_HEIGHT + 0.015),
            );
            self.scene.add(id("StoveBurner"), vec![b], false);
        }
        for k in 0..4 {
            let u = 0.06 + k as f32 * 0.1;
            let knob = self.part(id("StoveKnob"), f.aabb(u, u + 0.05, f.d - 0.03, f.d, 0.8, 0.85));
            self.scene.add(id("StoveKnob"), vec![knob], false);
        }
        if self.rng.chance(0.5) {
            self.put_on("Pot", &[si]);
        }
    }

    /// The fridge: against a wall, never on a counter.
    fn fridge(&mut self) {
        if let Some(f) = self.against_wall(0.8, 0.75, FRIDGE_HEIGHT, None) {
            let class = id("Fridge");
            let body = self.part(class, f.aabb(0.0, f.w, 0.0, f.d, 0.0, FRIDGE_HEIGHT));
            let split = Builder::part_color(
                f.aabb(0.02, f.w - 0.02, f.d, f.d + 0.01, 1.18, 1.2),
                scale(body.color, 0.6),
                Material::Metal,
            );
            let handle = Builder::part_color(
                f.aabb(0.06, 0.1, f.d, f.d + 0.04, 0.8, 1.6),
                [0.4, 0.4, 0.42],
                Material::Metal,
            );
            self.scene.add(class, vec![body, split, handle], true);
        }
    }

    /// A kitchen island in a large room (its top joins the `free` counter surfaces), or else
    /// sometimes a table with chairs; returns the table surfaces.
    fn island_or_table(&mut self, free: &mut Vec<usize>) -> Vec<usize> {
        let counter_class = id("CounterTop");
        let island = self.rows() >= 9 && self.cols() >= 10 && self.rng.chance(0.5);
        let mut tables = Vec::new();
        if island {
            if let Some(f) = self.free_standing(1.5, 0.8, COUNTER_HEIGHT, None, None) {
                let cab =
                    self.part(id("Cabinet"), f.aabb(0.05, f.w - 0.05, 0.05, f.d - 0.05, 0.0, CABINET_HEIGHT));
                self.scene.add(id("Cabinet"), vec![cab], true);
                let top =
                    self.part(counter_class, f.aabb(0.0, f.w, 0.0, f.d, CABINET_HEIGHT, COUNTER_HEIGHT));
                self.scene.add(counter_class, vec![top], true);
                self.add_surface(&f, 0.02, f.w - 0.02, 0.02, f.d - 0.02, COUNTER_HEIGHT, OPEN_ABOVE);
                free.push(self.surfaces.len() - 1);
            }
        } else if self.rng.chance(0.6) {
            tables.extend(self.table_with_chairs(1.1, 0.75, (1, 3)));
        }
        tables
    }
}
