//! The `omt-sim` command line: objects, render, map and stats (the dataset build lives in its own
//! subcommands, added by the dataset code).

use crate::builder::BuildOptions;
use crate::image::Image;
use crate::map::{draw_map, path_to_goal};
use crate::render::{Geometry, RenderConfig, Renderer};
use crate::scene::{generate, select_scenes, Scene};
use crate::stats::{report, rooms_stats};
use crate::table::StateTable;
use crate::task::{object_grid, ObjectGrid, TaskConfig};
use crate::world::{AgentState, World};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use omt_common::cli::out;
use omt_common::device::DeviceChoice;
use omt_common::dims::GRID_SIDE;
use omt_common::objects::{object_id, RoomType, OBJECT_NAMES};
use omt_common::wordvec::WordVectors;
use std::path::PathBuf;

// Public (its fields stay private): tests/docs.rs parses every documented `omt-sim` command with it.
/// omt's indoor simulator: rooms, views, maps and per-room datasets.
#[derive(Parser, Debug)]
#[command(name = "omt-sim", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the object vocabulary and the paper's targets per room type.
    Objects,
    /// Render one agent state: the RGB view, the view with labelled boxes, and the object grid (PNGs).
    Render(RenderArgs),
    /// Draw a room from above: walls, furniture, objects, reachable cells, optionally a shortest path.
    Map(MapArgs),
    /// Per room type: rooms, reachable cells, states, objects, target presence and visibility.
    Stats(StatsArgs),
    /// Render and encode every reachable state of rooms into per-room dataset files (incremental).
    Build(BuildArgs),
}

#[derive(Args, Debug)]
struct BuildArgs {
    /// Rooms: all, train, val, eval, kitchen, living_room, bedroom, bathroom, or comma-separated names.
    #[arg(long)]
    scenes: String,
    /// Output folder, one `<room>.safetensors` per room.
    #[arg(long, default_value = "data/rooms")]
    out: PathBuf,
    /// Room generation seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width.
    #[arg(long, default_value_t = 400)]
    width: usize,
    /// Image height.
    #[arg(long, default_value_t = 300)]
    height: usize,
    /// Encoder: efficientnet-lite0 (default, 1280-d) or resnet50 (2048-d, needs --weights).
    #[arg(long, default_value = "efficientnet-lite0")]
    encoder: String,
    /// Encoder weights (safetensors); default: the EfficientNet-Lite0 file deploy/setup.sh converts.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// `WxH` the views are resized to before the encoder, or `native` (default 192x144 for
    /// EfficientNet-Lite0, native for ResNet-50).
    #[arg(long)]
    input_size: Option<String>,
    /// Store features as f32 instead of f16.
    #[arg(long)]
    f32: bool,
    /// Also store the RGB views.
    #[arg(long)]
    rgb: bool,
    /// Metres within which a boxed object is visible (AI2-THOR's and the paper's 1.5). Part of each
    /// file's key: training and evaluation refuse rooms whose value is not the config's
    /// `env.visibility_distance`.
    #[arg(long, default_value_t = TaskConfig::default().visibility_distance)]
    visibility_distance: f32,
    /// Worker threads (each with its own encoder on one libtorch thread).
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Views per encoder batch, 1..=64 (features differ across batch sizes in rounding only).
    #[arg(long, default_value_t = BuildOptions::default().batch)]
    batch: usize,
    /// Where the encoder runs: cpu (default), cuda (an error if libtorch sees no CUDA device) or auto.
    #[arg(long, default_value = "cpu")]
    device: DeviceChoice,
    /// Rebuild rooms even when their file is up to date.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
struct RoomArgs {
    /// Room name, FloorPlan1-30, 201-230, 301-330 or 401-430.
    #[arg(long)]
    scene: String,
    /// Room generation seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Args, Debug)]
struct RenderArgs {
    #[command(flatten)]
    room: RoomArgs,
    /// Agent state `x,z,rotation,horizon`: cell column and row, rotation in degrees (0 = north, 90 =
    /// east, multiples of 45), horizon -30 (up), 0 or 30 (down). Example: 3,4,90,0. `best` picks the
    /// level state that sees the most object classes.
    #[arg(allow_hyphen_values = true)]
    state: String,
    /// Target object for the object grid (default: the room type's first target present).
    #[arg(long)]
    target: Option<String>,
    /// How the grid marks a box: `centre` (the paper) or `extent` (every cell it covers), as
    /// `env.object_grid`.
    #[arg(long, default_value = "centre", value_parser = parse_object_grid)]
    object_grid: ObjectGrid,
    /// Output folder (created if missing).
    #[arg(long, default_value = ".")]
    out: PathBuf,
    /// Image width.
    #[arg(long, default_value_t = 400)]
    width: usize,
    /// Image height.
    #[arg(long, default_value_t = 300)]
    height: usize,
}

#[derive(Args, Debug)]
struct MapArgs {
    #[command(flatten)]
    room: RoomArgs,
    /// Output PNG file (default `<scene>_map.png`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Draw the shortest path from this state (`x,z,rotation,horizon`) to where --target is visible.
    #[arg(long, allow_hyphen_values = true, requires = "target")]
    from: Option<String>,
    /// Target for --from, and highlighted on the map.
    #[arg(long)]
    target: Option<String>,
}

#[derive(Args, Debug)]
struct StatsArgs {
    /// Rooms: all, train, val, eval, kitchen, living_room, bedroom, bathroom, or comma-separated names.
    #[arg(long, default_value = "all")]
    scenes: String,
    /// Room generation seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Also write the per-room numbers as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Parses the command line and runs the chosen subcommand.
pub fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Objects => {
            for ty in RoomType::ALL {
                out(format_args!("{}: {}\n", ty.name(), ty.targets().join(", ")))?;
            }
            out(format_args!("vocabulary ({}): {}\n", OBJECT_NAMES.len(), OBJECT_NAMES.join(", ")))?;
            Ok(())
        }
        Command::Render(a) => render(a),
        Command::Map(a) => map(a),
        Command::Stats(a) => stats(a),
        Command::Build(a) => build(a),
    }
}

fn load(room: &RoomArgs) -> Result<Scene> {
    Ok(generate(&room.scene, room.seed)?)
}

fn parse_target(name: &str, scene: &Scene) -> Result<u16> {
    let id = object_id(name).with_context(|| {
        format!(
            "unknown target {name:?}: use an object name such as {} (list: `omt-sim objects`)",
            scene.room_type.targets().join(", ")
        )
    })?;
    if !scene.classes().contains(&id) {
        bail!(
            "target {name:?} is absent from {}: pick one of {}",
            scene.name,
            crate::env::present_targets(scene).join(", ")
        );
    }
    Ok(id)
}

fn parse_state(text: &str, world: &World, scene: &Scene) -> Result<AgentState> {
    let s = AgentState::parse(text)?;
    if world.index(&s).is_none() {
        return Err(crate::world::StateError::OffGrid(text.to_string(), scene.name.clone()).into());
    }
    Ok(s)
}

fn render(a: RenderArgs) -> Result<()> {
    let scene = load(&a.room)?;
    let world = World::new(&scene);
    let target = match &a.target {
        Some(t) => parse_target(t, &scene)?,
        None => {
            let present = crate::env::present_targets(&scene);
            let first = present.first().or(scene.room_type.targets().first()).copied().unwrap_or("Undefined");
            object_id(first).unwrap_or(0)
        }
    };
    let state = if a.state == "best" {
        best_state(&scene, a.width, a.height)?
    } else {
        parse_state(&a.state, &world, &scene)?
    };
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(4);
    let renderer =
        Renderer::new(RenderConfig { width: a.width, height: a.height, threads, ..RenderConfig::default() })
            .context("bad --width/--height")?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create output folder {}", a.out.display()))?;
    let geom = Geometry::new(&scene);
    let view = renderer.render_state(&geom, &state, true);
    let dets = renderer.detections(&geom, &view);
    let stem = format!("{}_{}", scene.name, state.label().replace([',', '-'], "_").replace("__", "_m"));
    let rgb = Image::from_rgb(view.width, view.height, view.rgb.clone());
    let p_rgb = a.out.join(format!("{stem}_rgb.png"));
    rgb.save_png(&p_rgb)?;
    // Boxes: red when visible (within 1.5 m), yellow otherwise; labels with distance.
    let vis = TaskConfig::default().visibility_distance;
    let mut boxed = rgb.clone();
    for d in &dets {
        let c = if d.distance <= vis { [255, 40, 40] } else { [255, 220, 0] };
        let [x0, y0, x1, y1] = d.bbox.map(|v| v as i64);
        boxed.outline(x0, y0, x1, y1, 1, c);
        let text = format!("{} {:.1}", OBJECT_NAMES[d.class as usize], d.distance);
        boxed.label(x0, (y0 - 7).max(0), &text, 1, [0, 0, 0], c);
    }
    let p_box = a.out.join(format!("{stem}_boxes.png"));
    boxed.save_png(&p_box)?;
    let grid = object_grid(&dets, target, view.width, view.height, a.object_grid, WordVectors::global());
    let cell = 16;
    let mut gim = Image::new(GRID_SIDE * cell, GRID_SIDE * cell + 12, [0, 0, 0]);
    for (y, row) in grid.iter().enumerate() {
        for (x, v) in row.iter().enumerate() {
            let g = (v.clamp(0.0, 1.0) * 255.0) as u8;
            gim.fill(
                (x * cell) as i64,
                (y * cell) as i64,
                ((x + 1) * cell) as i64 - 1,
                ((y + 1) * cell) as i64 - 1,
                [g, g, g],
            );
        }
    }
    gim.text(2, (GRID_SIDE * cell + 3) as i64, OBJECT_NAMES[target as usize], 1, [255, 255, 0]);
    let p_grid = a.out.join(format!("{stem}_grid.png"));
    gim.save_png(&p_grid)?;
    out(format_args!("{}\n{}\n{}\n", p_rgb.display(), p_box.display(), p_grid.display()))?;
    for d in &dets {
        out(format_args!(
            "{:<18} box {:?} pixels {:>6} distance {:.2} m{}\n",
            OBJECT_NAMES[d.class as usize],
            d.bbox,
            d.pixels,
            d.distance,
            if d.distance <= vis { " visible" } else { "" }
        ))?;
    }
    Ok(())
}

/// The level state whose view has the most distinct classes (ties: the first).
fn best_state(scene: &Scene, width: usize, height: usize) -> Result<AgentState> {
    let renderer = Renderer::new(RenderConfig { width, height, ..RenderConfig::default() })
        .context("bad --width/--height")?;
    let table = StateTable::build(scene, &renderer, 2);
    let score = |i: usize| {
        let mut c: Vec<u16> = table.detections[i].iter().map(|d| d.class).collect();
        c.sort_unstable();
        c.dedup();
        c.len()
    };
    let best = (0..table.world.num_states())
        .filter(|&i| table.world.state(i).horizon == crate::world::LEVEL)
        .max_by_key(|&i| (score(i), usize::MAX - i))
        .context("the room has no reachable state")?;
    Ok(table.world.state(best))
}

fn map(a: MapArgs) -> Result<()> {
    let scene = load(&a.room)?;
    let world = World::new(&scene);
    let target = a.target.as_deref().map(|t| parse_target(t, &scene)).transpose()?;
    let highlight: Vec<u16> = match target {
        Some(t) => vec![t],
        None => scene.room_type.targets().iter().filter_map(|t| object_id(t)).collect(),
    };
    let mut path = Vec::new();
    if let (Some(from), Some(t)) = (&a.from, target) {
        let start = parse_state(from, &world, &scene)?;
        let renderer = Renderer::new(RenderConfig::default())?;
        let table = StateTable::build(&scene, &renderer, 2);
        let dist = table.goal_distances(t, TaskConfig::default().visibility_distance);
        let s = table.world.index(&start).context("start state not in the table")?;
        path = path_to_goal(&table.world, &dist, s);
        if path.is_empty() {
            bail!(
                "no state of {} sees {} from {from}: pick another target or start",
                scene.name,
                OBJECT_NAMES[t as usize]
            );
        }
        out(format_args!("shortest path: {} actions\n", path.len() - 1))?;
    }
    let im = draw_map(&scene, &world, &path, &highlight);
    let file = a.out.unwrap_or_else(|| PathBuf::from(format!("{}_map.png", scene.name)));
    im.save_png(&file)?;
    out(format_args!("{}\n", file.display()))?;
    Ok(())
}

fn stats(a: StatsArgs) -> Result<()> {
    let names = select_scenes(&a.scenes)?;
    if !(1..=64).contains(&a.threads) {
        bail!("bad --threads {}: use 1 to 64", a.threads);
    }
    let renderer = Renderer::new(RenderConfig::default())?;
    let t0 = std::time::Instant::now();
    let rooms = rooms_stats(&names, a.seed, &renderer, a.threads, TaskConfig::default().visibility_distance)?;
    let states: usize = rooms.iter().map(|r| r.states).sum();
    out(format_args!("{}", report(&rooms)))?;
    out(format_args!(
        "\n{} rooms, {states} states rendered in {:.1} s ({:.2} ms per view over {} threads)\n",
        rooms.len(),
        t0.elapsed().as_secs_f32(),
        t0.elapsed().as_secs_f32() * 1000.0 / states.max(1) as f32,
        a.threads
    ))?;
    if let Some(p) = a.json {
        let text = serde_json::to_string_pretty(&rooms)?;
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

fn build(a: BuildArgs) -> Result<()> {
    use crate::builder::build;
    use crate::encoder::{EncoderConfig, EncoderKind};
    use omt_common::wire::StoredPrecision;
    let scenes = select_scenes(&a.scenes)?;
    if !(a.visibility_distance.is_finite() && a.visibility_distance > 0.0 && a.visibility_distance <= 100.0) {
        bail!(
            "--visibility-distance {}: use metres in (0, 100] (paper and AI2-THOR: 1.5)",
            a.visibility_distance
        );
    }
    if !(1..=64).contains(&a.batch) {
        bail!(
            "--batch {}: use 1 to 64 views per encoder batch (default {})",
            a.batch,
            BuildOptions::default().batch
        );
    }
    let kind = EncoderKind::from_name(&a.encoder)
        .with_context(|| format!("unknown --encoder {:?}: use efficientnet-lite0 or resnet50", a.encoder))?;
    let mut encoder = match kind {
        EncoderKind::ResNet50 => {
            let w = a.weights.clone().context(
                "--encoder resnet50 needs --weights FILE: torchvision's ResNet-50 state dict as safetensors (docs/encoder.md)",
            )?;
            EncoderConfig::resnet50(w)
        }
        EncoderKind::EfficientNetLite0 => {
            EncoderConfig { weights: a.weights.clone(), ..EncoderConfig::default() }
        }
    };
    if let Some(size) = &a.input_size {
        encoder.input_size = parse_input_size(size)?;
    }
    // Resolved here first: its error names the fix (an OMT_CUDA=1 build, or cpu).
    let device = a.device.resolve().context("--device")?;
    encoder.device = if device == tch::Device::Cpu { DeviceChoice::Cpu } else { DeviceChoice::Cuda };
    omt_common::device::log_device("omt-sim build", device, a.device != DeviceChoice::Cpu);
    let opts = BuildOptions {
        out: a.out.clone(),
        scene_seed: a.seed,
        render: RenderConfig { width: a.width, height: a.height, ..RenderConfig::default() },
        encoder,
        precision: if a.f32 { StoredPrecision::F32 } else { StoredPrecision::F16 },
        rgb: a.rgb,
        visibility_distance: a.visibility_distance,
        workers: a.workers,
        batch: a.batch,
        force: a.force,
        progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
    };
    let t0 = std::time::Instant::now();
    let report = build(&opts, &scenes)?;
    let states: usize = report.built.iter().map(|b| b.1).sum();
    out(format_args!(
        "built {} room(s) ({} states) in {:.1} s, skipped {} up to date, replaced {} stale; files in {}\n",
        report.built.len(),
        states,
        t0.elapsed().as_secs_f64(),
        report.skipped.len(),
        report.replaced.len(),
        a.out.display()
    ))?;
    if !report.built.is_empty() {
        out(format_args!("{}\n", report.stages.summary()))?;
    }
    Ok(())
}

fn parse_input_size(text: &str) -> Result<Option<[usize; 2]>> {
    if text == "native" {
        return Ok(None);
    }
    let bad = || format!("bad --input-size {text:?}: write WxH (for example 224x168) or native");
    let (w, h) = text.split_once('x').with_context(bad)?;
    Ok(Some([w.trim().parse().with_context(bad)?, h.trim().parse().with_context(bad)?]))
}

fn parse_object_grid(text: &str) -> std::result::Result<ObjectGrid, String> {
    match text {
        "centre" => Ok(ObjectGrid::Centre),
        "extent" => Ok(ObjectGrid::Extent),
        _ => Err(format!("{text:?} is not a grid mode: write centre (the paper) or extent")),
    }
}
