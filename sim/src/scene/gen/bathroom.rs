//! The bathroom recipe: the toilet with its paper hanger on the wall beside it, the vanity (cabinet,
//! counter top, sink, faucet, mirror, hand towel), a bathtub or a shower corner, the towel on its
//! holder, and bathroom things on the tops and the floor.

use super::{id, scale, Builder};
use crate::scene::{style_of, Aabb, Material, Part};

/// Height of the toilet bowl; the seat lies on it.
const BOWL_HEIGHT: f32 = 0.4;
/// Height of the toilet's tank, whose lid is a surface.
const TANK_HEIGHT: f32 = 0.8;
/// Height of the vanity's counter top, on which the sink and the faucet stand.
const VANITY_HEIGHT: f32 = 0.86;
/// Thickness of the vanity's counter top.
const VANITY_TOP_THICKNESS: f32 = 0.04;
/// Height of the cabinet under the vanity's top.
const VANITY_CABINET_HEIGHT: f32 = VANITY_HEIGHT - VANITY_TOP_THICKNESS;
/// Height of the bathtub's walls, whose back rim is a surface.
const BATHTUB_HEIGHT: f32 = 0.55;

/// Small things on the tops of a bathroom.
const BATHROOM_THINGS: [&str; 7] =
    ["SprayBottle", "SoapBar", "Candle", "TissueBox", "Cloth", "ToiletPaperRoll", "SoapBottle"];

impl Builder {
    pub(super) fn bathroom(&mut self) {
        let mut tops = Vec::new();
        tops.extend(self.toilet());
        tops.extend(self.vanity());
        tops.extend(self.bath_or_shower());
        if self.rng.chance(0.92) {
            self.put_on("SoapBottle", &tops);
        }
        if let Some(s) = self.free_wall_slot(0.95, None, 0.45) {
            let at = s.wall_point();
            self.wall_fixture(id("TowelHolder"), s, at, 0.45, 1.3, 1.33, 0.06);
            self.wall_fixture(id("Towel"), s, at, 0.38, 0.85, 1.3, 0.05);
        }
        if self.rng.chance(0.7) {
            self.put_on_floor("GarbageCan", false);
        }
        for name in ["Plunger", "ScrubBrush"] {
            if self.rng.chance(0.5) {
                self.put_on_floor(name, false);
            }
        }
        let n = self.rng.int(2, 5) as usize;
        self.scatter(&BATHROOM_THINGS, n, &tops);
    }

    /// The toilet against a wall, its paper hanger beside it on the same wall; returns the surface of
    /// its tank's lid.
    fn toilet(&mut self) -> Option<usize> {
        let f = self.against_wall(0.42, 0.7, TANK_HEIGHT, None)?;
        let class = id("Toilet");
        let bowl = self.part(class, f.aabb(0.04, f.w - 0.04, 0.2, f.d, 0.0, BOWL_HEIGHT));
        let (c, m) = (bowl.color, bowl.material);
        let tank = Builder::part_color(f.aabb(0.0, f.w, 0.0, 0.2, 0.0, TANK_HEIGHT), scale(c, 0.97), m);
        let seat = Builder::part_color(
            f.aabb(0.02, f.w - 0.02, 0.22, f.d, BOWL_HEIGHT, BOWL_HEIGHT + 0.03),
            scale(c, 1.02),
            m,
        );
        self.scene.add(class, vec![bowl, tank, seat], true);
        self.add_surface(&f, 0.02, f.w - 0.02, 0.01, 0.19, TANK_HEIGHT, 0.5);
        let lid = self.surfaces.len() - 1;
        let u = if self.rng.chance(0.5) { -0.22 } else { f.w + 0.22 };
        let u = if self.on_wall(&f, u) { u } else { f.w - u };
        if self.rng.chance(0.95) && self.on_wall(&f, u) {
            let (hx, hz) = f.world(u, 0.0);
            let (hx2, hz2) = f.world(u, 0.08);
            let holder = self
                .part(id("ToiletPaperHanger"), Aabb::new([hx, 0.68, hz], [hx2, 0.72, hz2]).widen_xz(0.08));
            self.scene.add(id("ToiletPaperHanger"), vec![holder], false);
            let (px, pz) = f.world(u, 0.09);
            let roll = self.part(id("ToiletPaper"), Aabb::new([px, 0.6, pz], [px, 0.71, pz]).widen_xz(0.06));
            self.scene.add(id("ToiletPaper"), vec![roll], false);
        }
        Some(lid)
    }

    /// The vanity against a wall: cabinet, counter top, sink, faucet, the mirror above and sometimes a
    /// hand towel beside it; returns the two surfaces of the top, left and right of the sink.
    fn vanity(&mut self) -> Vec<usize> {
        let Some(f) = self.against_wall(0.9, 0.5, 0.9, None) else { return Vec::new() };
        let cab =
            self.part(id("Cabinet"), f.aabb(0.02, f.w - 0.02, 0.0, f.d - 0.04, 0.0, VANITY_CABINET_HEIGHT));
        self.scene.add(id("Cabinet"), vec![cab], true);
        let top =
            self.part(id("CounterTop"), f.aabb(0.0, f.w, 0.0, f.d, VANITY_CABINET_HEIGHT, VANITY_HEIGHT));
        self.scene.add(id("CounterTop"), vec![top], true);
        let sink = self.part(id("Sink"), f.aabb(0.22, 0.68, 0.1, 0.44, VANITY_HEIGHT, VANITY_HEIGHT + 0.06));
        self.scene.add(id("Sink"), vec![sink], false);
        let basin =
            self.part(id("SinkBasin"), f.aabb(0.27, 0.63, 0.14, 0.4, VANITY_HEIGHT, VANITY_HEIGHT + 0.065));
        self.scene.add(id("SinkBasin"), vec![Part { color: scale(basin.color, 0.8), ..basin }], false);
        let faucet =
            self.part(id("Faucet"), f.aabb(0.42, 0.48, 0.02, 0.1, VANITY_HEIGHT, VANITY_HEIGHT + 0.16));
        self.scene.add(id("Faucet"), vec![faucet], false);
        self.add_surface(&f, 0.02, 0.2, 0.05, f.d - 0.02, VANITY_HEIGHT, 0.5);
        let mut tops = vec![self.surfaces.len() - 1];
        self.add_surface(&f, 0.7, f.w - 0.02, 0.05, f.d - 0.02, VANITY_HEIGHT, 0.5);
        tops.push(self.surfaces.len() - 1);
        let m = f.aabb(0.15, 0.75, 0.0, 0.02, 1.15, 1.85);
        let mirror = self.part(id("Mirror"), m);
        self.scene.add(id("Mirror"), vec![mirror], false);
        if self.rng.chance(0.7) && self.on_wall(&f, f.w + 0.2) {
            let (hx, hz) = f.world(f.w + 0.2, 0.0);
            let (hx2, hz2) = f.world(f.w + 0.2, 0.05);
            let holder =
                self.part(id("HandTowelHolder"), Aabb::new([hx, 1.1, hz], [hx2, 1.13, hz2]).widen_xz(0.1));
            self.scene.add(id("HandTowelHolder"), vec![holder], false);
            let (tx, tz) = f.world(f.w + 0.2, 0.06);
            let towel = self.part(id("HandTowel"), Aabb::new([tx, 0.8, tz], [tx, 1.1, tz]).widen_xz(0.1));
            self.scene.add(id("HandTowel"), vec![towel], false);
        }
        tops
    }

    /// A bathtub, or else a shower corner; returns the bathtub's back rim, a surface.
    fn bath_or_shower(&mut self) -> Option<usize> {
        if self.rng.chance(0.7) {
            self.bathtub()
        } else {
            self.shower();
            None
        }
    }

    /// A bathtub against a wall, sometimes with a curtain, and the shower head; returns its back rim.
    fn bathtub(&mut self) -> Option<usize> {
        let f = self.against_wall(1.6, 0.75, BATHTUB_HEIGHT, None)?;
        let class = id("Bathtub");
        let c = style_of(class).0;
        let rim = 0.08;
        let wall = |u0, u1, v0, v1| {
            Builder::part_color(f.aabb(u0, u1, v0, v1, 0.0, BATHTUB_HEIGHT), c, Material::Ceramic)
        };
        let parts = vec![
            wall(0.0, f.w, 0.0, rim),
            wall(0.0, f.w, f.d - rim, f.d),
            wall(0.0, rim, 0.0, f.d),
            wall(f.w - rim, f.w, 0.0, f.d),
        ];
        self.scene.add(class, parts, true);
        let basin = self.part(id("BathtubBasin"), f.aabb(rim, f.w - rim, rim, f.d - rim, 0.0, 0.12));
        self.scene.add(id("BathtubBasin"), vec![basin], false);
        self.add_surface(&f, 0.05, f.w - 0.05, 0.0, rim, BATHTUB_HEIGHT, 0.5);
        let rim_surface = self.surfaces.len() - 1;
        if self.rng.chance(0.4) {
            let cur = self.part(id("ShowerCurtain"), f.aabb(0.0, f.w * 0.6, f.d - 0.02, f.d, 0.6, 2.0));
            self.scene.add(id("ShowerCurtain"), vec![cur], false);
        }
        let head = self.part(id("ShowerHead"), f.aabb(0.1, 0.2, 0.0, 0.12, 1.85, 1.95));
        self.scene.add(id("ShowerHead"), vec![head], false);
        Some(rim_surface)
    }

    /// A shower corner against a wall: glass front, tray and head.
    fn shower(&mut self) {
        let Some(f) = self.against_wall(0.9, 0.9, 2.0, None) else { return };
        let glass = self.part(id("ShowerGlass"), f.aabb(0.0, f.w, f.d - 0.02, f.d, 0.0, 1.9));
        self.scene.add(id("ShowerGlass"), vec![glass], true);
        let tray =
            Builder::part_color(f.aabb(0.0, f.w, 0.0, f.d, 0.0, 0.05), [0.9, 0.9, 0.92], Material::Ceramic);
        self.scene.structure.push(tray);
        let head = self.part(id("ShowerHead"), f.aabb(0.4, 0.5, 0.0, 0.12, 1.85, 1.95));
        self.scene.add(id("ShowerHead"), vec![head], false);
    }
}
