//! Statistics over generated rooms, per room type: rooms, reachable cells, states, objects per room,
//! and for each paper target the share of rooms where it is present and where it is visible from at
//! least one reachable state.

use crate::render::Renderer;
use crate::scene::{generate, GenError, Scene};
use crate::table::StateTable;
use omt_common::objects::{object_id, RoomType};
use std::fmt::Write;

/// One room's numbers.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct RoomStats {
    /// Room name.
    pub name: String,
    /// Room type.
    pub room_type: RoomType,
    /// Reachable cells.
    pub cells: usize,
    /// Reachable states.
    pub states: usize,
    /// Object instances.
    pub objects: usize,
    /// Per paper target of the type: (name, present, visible from some state).
    pub targets: Vec<(String, bool, bool)>,
}

/// Computes one room's numbers (renders every state, boxes only).
pub fn room_stats(scene: &Scene, renderer: &Renderer, threads: usize, visibility_distance: f32) -> RoomStats {
    let table = StateTable::build(scene, renderer, threads);
    let visible = table.visible_classes(visibility_distance);
    let present = scene.classes();
    let targets = scene
        .room_type
        .targets()
        .iter()
        .map(|t| {
            let id = object_id(t).unwrap_or(0);
            (t.to_string(), present.contains(&id), visible.contains(&id))
        })
        .collect();
    RoomStats {
        name: scene.name.clone(),
        room_type: scene.room_type,
        cells: table.world.cells().len(),
        states: table.world.num_states(),
        objects: scene.instances.len(),
        targets,
    }
}

/// Stats of the named rooms.
pub fn rooms_stats(
    names: &[String],
    seed: u64,
    renderer: &Renderer,
    threads: usize,
    vis: f32,
) -> Result<Vec<RoomStats>, GenError> {
    names.iter().map(|n| Ok(room_stats(&generate(n, seed)?, renderer, threads, vis))).collect()
}

/// A text report: one table per room type plus the list of absent or never-visible targets.
pub fn report(rooms: &[RoomStats]) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "| type | rooms | reachable cells (mean, min-max) | states (mean, total) | objects per room |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|");
    for ty in RoomType::ALL {
        let rs: Vec<&RoomStats> = rooms.iter().filter(|r| r.room_type == ty).collect();
        if rs.is_empty() {
            continue;
        }
        let n = rs.len() as f32;
        let mean = |f: &dyn Fn(&RoomStats) -> usize| rs.iter().map(|r| f(r)).sum::<usize>() as f32 / n;
        let (lo, hi) =
            (rs.iter().map(|r| r.cells).min().unwrap_or(0), rs.iter().map(|r| r.cells).max().unwrap_or(0));
        let total: usize = rs.iter().map(|r| r.states).sum();
        let _ = writeln!(
            out,
            "| {} | {} | {:.1} ({lo}-{hi}) | {:.0}, {total} | {:.1} |",
            ty.name(),
            rs.len(),
            mean(&|r| r.cells),
            mean(&|r| r.states),
            mean(&|r| r.objects)
        );
    }
    let _ = writeln!(out, "\n| type | target | present | visible |");
    let _ = writeln!(out, "|---|---|---|---|");
    for ty in RoomType::ALL {
        let rs: Vec<&RoomStats> = rooms.iter().filter(|r| r.room_type == ty).collect();
        if rs.is_empty() {
            continue;
        }
        for (k, t) in ty.targets().iter().enumerate() {
            let p = rs.iter().filter(|r| r.targets[k].1).count();
            let v = rs.iter().filter(|r| r.targets[k].2).count();
            let pct = |c: usize| 100.0 * c as f32 / rs.len() as f32;
            let _ = writeln!(
                out,
                "| {} | {t} | {:.0}% ({p}/{}) | {:.0}% ({v}/{}) |",
                ty.name(),
                pct(p),
                rs.len(),
                pct(v),
                rs.len()
            );
        }
    }
    let _ = writeln!(out, "\nTargets left out (absent, or visible from no reachable state):");
    let mut any = false;
    for r in rooms {
        let missing: Vec<String> = r
            .targets
            .iter()
            .filter(|t| !t.2)
            .map(|t| if t.1 { format!("{} (never visible)", t.0) } else { format!("{} (absent)", t.0) })
            .collect();
        if !missing.is_empty() {
            any = true;
            let _ = writeln!(out, "- {}: {}", r.name, missing.join(", "));
        }
    }
    if !any {
        let _ = writeln!(out, "- none");
    }
    out
}
