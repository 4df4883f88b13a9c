//! `omt-sim build`: renders every reachable state of each room, encodes the views in batches with
//! the frozen encoder, and writes one [`crate::dataset`] file per room.
//!
//! Builds are incremental: a room whose file already has the requested [`BuildKey`] is skipped; a
//! stale, foreign or corrupt file is rebuilt (and said so). `workers` threads, each with its own
//! encoder on one libtorch thread (two one-thread workers beat one two-thread encoder on two cores:
//! docs/encoder.md), take batches of a room's states in turn. Files are written atomically. A build
//! reports where its CPU time went per view ([`StageTimes`]).

use crate::dataset::{
    room_path, write_room, BuildKey, DatasetError, RoomArrays, RoomData, RoomMeta, FORMAT_VERSION,
};
use crate::encoder::{Encoder, EncoderConfig, EncoderError, RgbImage};
use crate::render::{Detection, Geometry, RenderConfig, RenderError, Renderer};
use crate::scene::{generate, GenError, Scene, GENERATOR_VERSION};
use crate::task::{target_visible, TaskConfig};
use crate::world::{goal_distances, World};
use indicatif::{ProgressBar, ProgressStyle};
use omt_common::objects::{object_id, OBJECT_NAMES};
use omt_common::wire::StoredPrecision;
use omt_common::wordvec::WordVectors;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// What to build and how.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Output folder, one file per room.
    pub out: PathBuf,
    /// Room generation seed.
    pub scene_seed: u64,
    /// Camera and boxes (`threads` is ignored: states are spread over workers instead).
    pub render: RenderConfig,
    /// Metres within which a boxed object is visible (AI2-THOR's 1.5 m).
    pub visibility_distance: f32,
    /// The frozen encoder.
    pub encoder: EncoderConfig,
    /// How features are stored.
    pub precision: StoredPrecision,
    /// Also store the RGB views.
    pub rgb: bool,
    /// Worker threads, each with its own encoder.
    pub workers: usize,
    /// Views per encoder batch.
    pub batch: usize,
    /// Rebuild even rooms whose file is up to date.
    pub force: bool,
    /// Draw a progress bar on the terminal.
    pub progress: bool,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions {
            out: PathBuf::from("data/rooms"),
            scene_seed: 0,
            render: RenderConfig::default(),
            visibility_distance: TaskConfig::default().visibility_distance,
            encoder: EncoderConfig::default(),
            precision: StoredPrecision::F16,
            rgb: false,
            workers: 2,
            batch: 8,
            force: false,
            progress: true,
        }
    }
}

/// Errors of a build, naming the input.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// An unknown room name.
    #[error(transparent)]
    Scene(#[from] GenError),
    /// Bad camera settings.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// The encoder could not load or run.
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    /// A file could not be written.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// A worker thread panicked.
    #[error("a build worker for {0} stopped unexpectedly")]
    Worker(String),
}

/// What a build did.
#[derive(Clone, Debug, Default)]
pub struct BuildReport {
    /// Rooms built: name, states, seconds.
    pub built: Vec<(String, usize, f64)>,
    /// Rooms already up to date.
    pub skipped: Vec<String>,
    /// Rooms whose old file was stale, foreign or corrupt, with the reason.
    pub replaced: Vec<(String, String)>,
    /// Where the time of the rooms built went.
    pub stages: StageTimes,
}

/// Where a build's time goes, in seconds. The stages are CPU time of the thread that ran them
/// ([`CpuClock`]), so they say what a stage costs even when other processes share the cores; the
/// per-view stages run on the worker threads and are summed over them (with two busy workers they
/// add up to about twice the wall time on an idle machine); goals and write run once per room
/// between the rooms' parallel parts; setup and wall are wall time.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StageTimes {
    /// Views rendered and encoded.
    pub views: usize,
    /// Loading the encoders, checking existing files and generating the rooms to build.
    pub setup: f64,
    /// Rasterising and shading the views.
    pub render: f64,
    /// Boxes from the instance masks, and storing each batch's results in the room's arrays.
    pub boxes: f64,
    /// The encoder: resizing and normalising the views, and the network's forward pass.
    pub encode: f64,
    /// Goal distances of the room's targets (breadth-first search).
    pub goals: f64,
    /// Converting and writing the room's file.
    pub write: f64,
    /// Wall time of the whole build.
    pub wall: f64,
}

impl StageTimes {
    /// Adds `other`'s times and views to these.
    pub fn add(&mut self, other: &StageTimes) {
        self.views += other.views;
        self.setup += other.setup;
        self.render += other.render;
        self.boxes += other.boxes;
        self.encode += other.encode;
        self.goals += other.goals;
        self.write += other.write;
        self.wall += other.wall;
    }

    /// One line for users: milliseconds per view of each stage and of the wall time.
    pub fn summary(&self) -> String {
        let per = |s: f64| 1e3 * s / self.views.max(1) as f64;
        format!(
            "ms per view: render {:.2}, boxes {:.2}, encoder {:.2} (CPU, summed over workers); \
             goals {:.2}, write {:.2}, setup {:.2}; wall {:.2}",
            per(self.render),
            per(self.boxes),
            per(self.encode),
            per(self.goals),
            per(self.write),
            per(self.setup),
            per(self.wall)
        )
    }
}

/// The key every file of this build gets.
pub fn build_key(opts: &BuildOptions, encoder: &str, feature_dim: usize) -> BuildKey {
    BuildKey {
        format: FORMAT_VERSION,
        generator: format!("omt-sim generator {GENERATOR_VERSION}"),
        scene_seed: opts.scene_seed,
        render: RenderConfig { threads: 1, ..opts.render.clone() },
        visibility_distance: opts.visibility_distance,
        encoder: encoder.to_string(),
        feature_dim,
        precision: opts.precision,
        rgb: opts.rgb,
    }
}

/// Builds the rooms `scenes` (iTHOR names) into `opts.out`.
pub fn build(opts: &BuildOptions, scenes: &[String]) -> Result<BuildReport, BuildError> {
    let t_build = Instant::now();
    opts.render.validate()?;
    // The encoder frees and allocates activations of up to 22 MB per layer for every batch (96
    // channels at 96x72, batch 8): let malloc keep them (docs/experiments/room-build.md).
    omt_common::cli::keep_freed_heap(1024);
    let workers = opts.workers.clamp(1, 16);
    // One encoder per worker; the first also gives the key (encoder identity and feature size).
    let mut encoders = vec![Encoder::load(&opts.encoder)?];
    let info = encoders[0].info().clone();
    let key = build_key(opts, &info.version(), info.feature_dim);
    let mut report = BuildReport::default();
    let mut todo: Vec<(Scene, World)> = Vec::new();
    for name in scenes {
        let path = room_path(&opts.out, name);
        if path.exists() {
            // A full load, not just the header: a damaged file is rebuilt, not skipped.
            match RoomData::load(&path, Some(&key)) {
                Ok(_) if !opts.force => {
                    report.skipped.push(name.clone());
                    continue;
                }
                Ok(_) => {}
                Err(e) => report.replaced.push((name.clone(), e.to_string())),
            }
        }
        let scene = generate(name, opts.scene_seed)?;
        let world = World::new(&scene);
        todo.push((scene, world));
    }
    for (name, why) in &report.replaced {
        tracing::warn!("rebuilding {name}: {why}");
    }
    if !report.skipped.is_empty() {
        tracing::info!("{} room(s) up to date in {}, skipped", report.skipped.len(), opts.out.display());
    }
    let total: usize = todo.iter().map(|(_, w)| w.num_states()).sum();
    // The other workers' encoders are loaded only when there is something to build.
    while total > 0 && encoders.len() < workers {
        encoders.push(Encoder::load(&opts.encoder)?);
    }
    let bar = if opts.progress && total > 0 { ProgressBar::new(total as u64) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{msg:>14} [{bar:30}] {pos}/{len} views, {per_sec}, ETA {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let renderer = Renderer::new(RenderConfig { threads: 1, ..opts.render.clone() })?;
    report.stages.setup = t_build.elapsed().as_secs_f64();
    for (scene, world) in &todo {
        bar.set_message(scene.name.clone());
        let t0 = Instant::now();
        let room = Room { opts, key: &key, scene, world, renderer: &renderer, bar: &bar };
        report.stages.add(&build_room(&room, &mut encoders)?);
        let secs = t0.elapsed().as_secs_f64();
        tracing::info!(
            "built {} ({} states, {:.1} s, {:.2} ms/view)",
            scene.name,
            world.num_states(),
            secs,
            1e3 * secs / world.num_states().max(1) as f64
        );
        report.built.push((scene.name.clone(), world.num_states(), secs));
    }
    bar.finish_and_clear();
    report.stages.wall = t_build.elapsed().as_secs_f64();
    if !report.built.is_empty() {
        tracing::debug!("{}", report.stages.summary());
    }
    Ok(report)
}

/// One room to build and what builds it.
struct Room<'a> {
    opts: &'a BuildOptions,
    key: &'a BuildKey,
    scene: &'a Scene,
    world: &'a World,
    renderer: &'a Renderer,
    bar: &'a ProgressBar,
}

/// Renders, encodes and writes one room; returns where its time went.
fn build_room(room: &Room<'_>, encoders: &mut [Encoder]) -> Result<StageTimes, BuildError> {
    let Room { opts, key, scene, world, .. } = *room;
    let n = world.num_states();
    let Views { features, detections, rgb, mut times } = render_and_encode(room, encoders)?;
    let mut clock = CpuClock::start();
    let (targets, goal_rows, absent) = goal_targets(scene, world, &detections, opts.visibility_distance);
    times.goals = clock.lap();
    let meta = RoomMeta {
        key: key.clone(),
        scene: scene.name.clone(),
        room_type: scene.room_type,
        num_states: n,
        targets,
        absent_targets: absent,
        object_names: OBJECT_NAMES.iter().map(|s| s.to_string()).collect(),
    };
    let states: Vec<_> = (0..n).map(|i| world.state(i)).collect();
    write_room(
        &room_path(&opts.out, &scene.name),
        &RoomArrays {
            meta: &meta,
            features: &features,
            states: &states,
            transitions: world.transitions(),
            detections: &detections,
            goal_distance: &goal_rows,
            object_vector: WordVectors::global().as_flat(),
            rgb: opts.rgb.then_some(&rgb[..]),
        },
    )?;
    times.write = clock.lap();
    Ok(times)
}

/// What the states of a room show: features `[N x F]`, boxes, and the RGB views when asked.
struct Views {
    features: Vec<f32>,
    detections: Vec<Vec<Detection>>,
    rgb: Vec<u8>,
    /// The workers' render, boxes and encoder times, summed.
    times: StageTimes,
}

/// Renders and encodes every state of `world` on one thread per encoder. The threads take batches
/// of states in turn from a shared counter until none are left, so a thread whose views happen to
/// be cheaper does not wait idle for the other at the end of each room.
fn render_and_encode(room: &Room<'_>, encoders: &mut [Encoder]) -> Result<Views, BuildError> {
    let Room { opts, scene, world, .. } = *room;
    let n = world.num_states();
    let (w, h) = (opts.render.width, opts.render.height);
    let geom = Geometry::new(scene);
    let mut views = Views {
        features: vec![0f32; n * room.key.feature_dim],
        detections: vec![Vec::new(); n],
        rgb: if opts.rgb { vec![0u8; n * w * h * 3] } else { Vec::new() },
        times: StageTimes::default(),
    };
    let next = AtomicUsize::new(0);
    let out = Mutex::new(&mut views);
    let results: Vec<Result<StageTimes, BuildError>> = std::thread::scope(|sc| {
        let handles: Vec<_> = encoders
            .iter_mut()
            .map(|encoder| {
                let (geom, next, out) = (&geom, &next, &out);
                sc.spawn(move || encode_batches(room, geom, encoder, next, out))
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(BuildError::Worker(scene.name.clone()))))
            .collect()
    });
    let mut times = StageTimes::default();
    for part in results {
        times.add(&part?);
    }
    views.times = times;
    Ok(views)
}

/// One worker: takes batches of `opts.batch` states from `next`, renders, boxes and encodes them,
/// and stores the results in `out`; returns this thread's render, boxes and encoder times.
fn encode_batches(
    room: &Room<'_>,
    geom: &Geometry,
    encoder: &mut Encoder,
    next: &AtomicUsize,
    out: &Mutex<&mut Views>,
) -> Result<StageTimes, BuildError> {
    let Room { opts, key, world, renderer, bar, .. } = *room;
    // OpenMP keeps the thread count per thread: one intra-op thread per worker.
    tch::set_num_threads(1);
    let (f, px) = (key.feature_dim, opts.render.width * opts.render.height * 3);
    let (batch, n) = (opts.batch.max(1), world.num_states());
    let mut times = StageTimes::default();
    let mut clock = CpuClock::start();
    loop {
        let start = next.fetch_add(batch, Ordering::Relaxed);
        if start >= n {
            return Ok(times);
        }
        let end = (start + batch).min(n);
        let views: Vec<_> =
            (start..end).map(|i| renderer.render_state(geom, &world.state(i), true)).collect();
        times.render += clock.lap();
        let dets: Vec<_> = views.iter().map(|v| renderer.detections(geom, v)).collect();
        times.boxes += clock.lap();
        let images =
            views.iter().map(|v| RgbImage::new(v.width, v.height, &v.rgb)).collect::<Result<Vec<_>, _>>()?;
        let features = encoder.encode_batch(&images)?;
        let features = Vec::<f32>::try_from(features.flatten(0, -1)).map_err(EncoderError::from)?;
        times.encode += clock.lap();
        {
            // A poisoned lock means the other worker panicked; its join reports that.
            let mut out = out.lock().map_err(|_| BuildError::Worker(room.scene.name.clone()))?;
            out.features[start * f..end * f].copy_from_slice(&features);
            for (slot, d) in out.detections[start..end].iter_mut().zip(dets) {
                *slot = d;
            }
            if opts.rgb {
                for (k, v) in views.iter().enumerate() {
                    out.rgb[(start + k) * px..(start + k + 1) * px].copy_from_slice(&v.rgb);
                }
            }
        }
        times.boxes += clock.lap();
        times.views += end - start;
        bar.inc((end - start) as u64);
    }
}

/// The room type's targets visible from some state within `visibility_distance` with their goal
/// distances, and those that are not.
fn goal_targets(
    scene: &Scene,
    world: &World,
    detections: &[Vec<Detection>],
    visibility_distance: f32,
) -> (Vec<String>, Vec<Vec<i32>>, Vec<String>) {
    let mut targets = Vec::new();
    let mut goal_rows = Vec::new();
    let mut absent = Vec::new();
    for &t in scene.room_type.targets() {
        let Some(id) = object_id(t) else { continue };
        let goal: Vec<bool> = detections.iter().map(|d| target_visible(d, id, visibility_distance)).collect();
        if goal.iter().any(|&g| g) {
            targets.push(t.to_string());
            goal_rows.push(goal_distances(world.transitions(), &goal));
        } else {
            absent.push(t.to_string());
        }
    }
    (targets, goal_rows, absent)
}

/// The CPU time of the calling thread (user and system), lap by lap.
struct CpuClock {
    last: f64,
}

impl CpuClock {
    fn start() -> CpuClock {
        CpuClock { last: thread_cpu_seconds() }
    }

    /// CPU seconds since the last lap (or the start).
    fn lap(&mut self) -> f64 {
        let now = thread_cpu_seconds();
        let secs = now - self.last;
        self.last = now;
        secs
    }
}

/// This thread's CPU time in seconds; libtorch on one intra-op thread computes on the calling
/// thread, so the encoder's time is in it too.
#[cfg(target_os = "linux")]
fn thread_cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into memory this function owns.
    if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Elsewhere the wall clock stands in (the same under no other load).
#[cfg(not(target_os = "linux"))]
fn thread_cpu_seconds() -> f64 {
    static ORIGIN: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed().as_secs_f64()
}
