//! Render speed: ms per view for one room of each type, full RGB and boxes only, on one thread and
//! on row bands over two threads, plus the throughput of rendering a whole room's states (boxes only,
//! states spread over two threads, as the dataset builder does). Prints a table.
//!
//! Run: `cargo bench -p omt-sim --bench render`.

use omt_sim::render::{Geometry, RenderConfig, Renderer};
use omt_sim::scene::generate;
use omt_sim::table::StateTable;
use omt_sim::world::World;
use std::time::Instant;

fn ms_per_view(r: &Renderer, g: &Geometry, w: &World, rgb: bool, views: usize) -> f64 {
    let n = w.num_states();
    let t = Instant::now();
    for k in 0..views {
        let s = w.state((k * 7919) % n);
        std::hint::black_box(r.render_state(g, &s, rgb));
    }
    t.elapsed().as_secs_f64() * 1000.0 / views as f64
}

fn main() {
    let one = Renderer::new(RenderConfig::default()).expect("default config is valid");
    let two = Renderer::new(RenderConfig { threads: 2, ..RenderConfig::default() }).expect("valid");
    println!("400x300 views, ms per view (lower is better)");
    println!("| room | states | rgb 1 thread | rgb 2 threads | boxes only 1 thread | whole room, boxes, 2 threads: ms/view | room time s |");
    println!("|---|---|---|---|---|---|---|");
    for name in ["FloorPlan1", "FloorPlan201", "FloorPlan301", "FloorPlan401"] {
        let scene = generate(name, 0).expect("known room");
        let g = Geometry::new(&scene);
        let w = World::new(&scene);
        let views = 200;
        let a = ms_per_view(&one, &g, &w, true, views);
        let b = ms_per_view(&two, &g, &w, true, views);
        let c = ms_per_view(&one, &g, &w, false, views);
        let t = Instant::now();
        let table = StateTable::build(&scene, &one, 2);
        let secs = t.elapsed().as_secs_f64();
        let per = secs * 1000.0 / table.world.num_states() as f64;
        println!("| {name} | {} | {a:.2} | {b:.2} | {c:.2} | {per:.2} | {secs:.1} |", w.num_states());
    }
}
