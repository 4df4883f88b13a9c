//! The top-down map of a room: floor plan, walls, door, furniture, objects, reachable cells and,
//! optionally, a path of agent states.

use crate::image::Image;
use crate::scene::{Scene, CELL};
use crate::world::{AgentState, World};

/// Pixels per grid cell in the map.
pub const PX_PER_CELL: i64 = 48;

/// Pixels between the image border and the room in [`draw_map`].
pub const MAP_MARGIN: i64 = 24;

/// The pixel of floor point (`x`, `z`) metres in [`draw_map`]'s image, so that other drawings (the
/// learner's trajectory figure) can overlay it.
pub fn map_pixel(scene: &Scene, x: f32, z: f32) -> (i64, i64) {
    let cell = PX_PER_CELL as f32;
    (
        MAP_MARGIN + (x / CELL * cell) as i64,
        MAP_MARGIN + scene.rows as i64 * PX_PER_CELL - (z / CELL * cell) as i64,
    )
}

/// Draws the map; north (+z) is up, east (+x) right. `highlight` classes get a thick outline and a
/// label (for example the room's targets).
pub fn draw_map(scene: &Scene, world: &World, path: &[AgentState], highlight: &[u16]) -> Image {
    let m = MAP_MARGIN;
    let (w, h) = (scene.cols as i64 * PX_PER_CELL + 2 * m, scene.rows as i64 * PX_PER_CELL + 2 * m + 16);
    let mut im = Image::new(w as usize, h as usize, [40, 40, 44]);
    draw_floor(&mut im, scene);
    draw_furniture(&mut im, scene);
    draw_walls_and_cells(&mut im, scene, world);
    draw_labels(&mut im, scene, highlight);
    draw_path(&mut im, scene, path);
    let title = format!("{} {}x{} CELLS OF 0.5 M, N UP", scene.name, scene.cols, scene.rows);
    im.text(m, h - 14, &title, 2, [230, 230, 230]);
    im
}

/// A colour of `[0, 1]` channels as bytes.
fn to8(c: [f32; 3]) -> [u8; 3] {
    [(c[0] * 255.0) as u8, (c[1] * 255.0) as u8, (c[2] * 255.0) as u8]
}

/// The floor cells with their grid lines.
fn draw_floor(im: &mut Image, scene: &Scene) {
    let px = |x: f32| map_pixel(scene, x, 0.0).0;
    let pz = |z: f32| map_pixel(scene, 0.0, z).1;
    let floor = to8(scene.floor.color);
    for j in 0..scene.rows as i32 {
        for i in 0..scene.cols as i32 {
            if !scene.is_inside(i, j) {
                continue;
            }
            let (x0, z0) = (i as f32 * CELL, j as f32 * CELL);
            im.fill(px(x0), pz(z0 + CELL), px(x0 + CELL), pz(z0), floor);
            // Grid lines.
            im.outline(px(x0), pz(z0 + CELL), px(x0 + CELL) + 1, pz(z0) + 1, 1, [90, 90, 90]);
        }
    }
}

/// The furniture and objects, floor items first and things on top of them later.
fn draw_furniture(im: &mut Image, scene: &Scene) {
    let px = |x: f32| map_pixel(scene, x, 0.0).0;
    let pz = |z: f32| map_pixel(scene, 0.0, z).1;
    // Floor items first, then things on top of them (higher bottoms drawn later).
    let mut order: Vec<usize> = (0..scene.instances.len()).collect();
    order.sort_by(|a, b| scene.instances[*a].bounds().max[1].total_cmp(&scene.instances[*b].bounds().max[1]));
    for &k in &order {
        let inst = &scene.instances[k];
        let mut parts: Vec<_> = inst.parts.iter().collect();
        parts.sort_by(|a, b| a.aabb.max[1].total_cmp(&b.aabb.max[1]));
        // Wall cabinets and shelves high up: outline only, so the floor below stays readable.
        let high = inst.bounds().min[1] > 1.3;
        for p in parts.into_iter().filter(|_| !high) {
            let b = &p.aabb;
            im.fill(
                px(b.min[0]),
                pz(b.max[2]),
                px(b.max[0]).max(px(b.min[0]) + 2),
                pz(b.min[2]).max(pz(b.max[2]) + 2),
                to8(p.color),
            );
        }
        let b = inst.bounds();
        let dark = [20, 20, 20];
        im.outline(
            px(b.min[0]),
            pz(b.max[2]),
            px(b.max[0]).max(px(b.min[0]) + 3),
            pz(b.min[2]).max(pz(b.max[2]) + 3),
            1,
            dark,
        );
    }
}

/// The walls and the door, and a dot at the centre of each reachable cell.
fn draw_walls_and_cells(im: &mut Image, scene: &Scene, world: &World) {
    let px = |x: f32| map_pixel(scene, x, 0.0).0;
    let pz = |z: f32| map_pixel(scene, 0.0, z).1;
    for part in scene.walls.iter().chain(&scene.structure) {
        let b = &part.aabb;
        let c = if scene.structure.contains(part) { [150, 90, 40] } else { [230, 230, 230] };
        im.fill(px(b.min[0]) - 2, pz(b.max[2]) - 2, px(b.max[0]) + 2, pz(b.min[2]) + 2, c);
    }
    // Reachable cells: a dot at the centre.
    for &(i, j) in world.cells() {
        let (cx, cz) = Scene::cell_centre(i, j);
        im.fill(px(cx) - 3, pz(cz) - 3, px(cx) + 3, pz(cz) + 3, [40, 170, 60]);
    }
}

/// Labels of the `highlight` classes (outlined) and of large furniture.
fn draw_labels(im: &mut Image, scene: &Scene, highlight: &[u16]) {
    let px = |x: f32| map_pixel(scene, x, 0.0).0;
    let pz = |z: f32| map_pixel(scene, 0.0, z).1;
    // Labels for highlighted classes and large furniture.
    for inst in &scene.instances {
        let b = inst.bounds();
        let big = inst.blocks && (b.max[0] - b.min[0]) * (b.max[2] - b.min[2]) > 0.3;
        let hot = highlight.contains(&inst.class);
        if hot {
            im.outline(
                px(b.min[0]) - 2,
                pz(b.max[2]) - 2,
                px(b.max[0]) + 3,
                pz(b.min[2]) + 3,
                2,
                [255, 40, 200],
            );
        }
        if hot || big {
            let c = b.centre();
            let t = inst.name();
            let x = px(c[0]) - Image::text_width(t, 1) / 2;
            im.label(x, pz(c[2]) - 3, t, 1, [255, 255, 255], if hot { [150, 20, 120] } else { [30, 30, 30] });
        }
    }
}

/// The path: a line through the cells, a heading mark at each state (first blue, last red).
fn draw_path(im: &mut Image, scene: &Scene, path: &[AgentState]) {
    let px = |x: f32| map_pixel(scene, x, 0.0).0;
    let pz = |z: f32| map_pixel(scene, 0.0, z).1;
    // The path: a line through the cells, a triangle-ish heading mark at each state.
    for pair in path.windows(2) {
        let (a, b) = (Scene::cell_centre(pair[0].x, pair[0].z), Scene::cell_centre(pair[1].x, pair[1].z));
        im.line(px(a.0), pz(a.1), px(b.0), pz(b.1), 3, [255, 210, 0]);
    }
    for (k, s) in path.iter().enumerate() {
        let (cx, cz) = Scene::cell_centre(s.x, s.z);
        let (dx, dz) = AgentState::delta(s.heading);
        let (x, y) = (px(cx), pz(cz));
        let c = if k == 0 {
            [0, 120, 255]
        } else if k + 1 == path.len() {
            [255, 60, 60]
        } else {
            [255, 210, 0]
        };
        im.fill(x - 4, y - 4, x + 4, y + 4, c);
        im.line(x, y, x + dx as i64 * 14, y - dz as i64 * 14, 2, c);
    }
}

/// The shortest path of states from `start` to a goal state, following decreasing goal distances
/// (`dist` from [`crate::world::goal_distances`]); empty when no goal is reachable.
pub fn path_to_goal(world: &World, dist: &[i32], start: usize) -> Vec<AgentState> {
    if dist[start] < 0 {
        return Vec::new();
    }
    let mut out = vec![world.state(start)];
    let mut s = start;
    while dist[s] > 0 {
        let next =
            world.transitions()[s].iter().copied().find(|&t| t >= 0 && dist[t as usize] == dist[s] - 1);
        match next {
            Some(t) => {
                s = t as usize;
                out.push(world.state(s));
            }
            None => break,
        }
    }
    out
}
