//! `omt-sim build`: renders every reachable state of each room, encodes the views in batches with
//! the frozen encoder, and writes one [`crate::dataset`] file per room.
//!
//! Builds are incremental: a room whose file already has the requested [`BuildKey`] is skipped; a
//! stale, foreign or corrupt file is rebuilt (and said so). The states of a room are split over
//! `workers` threads, each with its own encoder on one libtorch thread (two one-thread workers beat
//! one two-thread encoder on two cores: docs/encoder.md). Files are written atomically.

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
    opts.render.validate()?;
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
    for (scene, world) in &todo {
        bar.set_message(scene.name.clone());
        let t0 = Instant::now();
        let room = Room { opts, key: &key, scene, world, renderer: &renderer, bar: &bar };
        build_room(&room, &mut encoders)?;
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

/// Renders, encodes and writes one room.
fn build_room(room: &Room<'_>, encoders: &mut [Encoder]) -> Result<(), BuildError> {
    let Room { opts, key, scene, world, .. } = *room;
    let n = world.num_states();
    let Views { features, detections, rgb } = render_and_encode(room, encoders)?;
    let (targets, goal_rows, absent) = goal_targets(scene, world, &detections, opts.visibility_distance);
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
    Ok(())
}

/// What the states of a room show: features `[N x F]`, boxes, and the RGB views when asked.
struct Views {
    features: Vec<f32>,
    detections: Vec<Vec<Detection>>,
    rgb: Vec<u8>,
}

/// Renders and encodes every state of `world`, the states split in one chunk per encoder, each
/// chunk on its own thread.
fn render_and_encode(room: &Room<'_>, encoders: &mut [Encoder]) -> Result<Views, BuildError> {
    let Room { opts, key, scene, world, renderer, bar } = *room;
    let n = world.num_states();
    let f = key.feature_dim;
    let (w, h) = (opts.render.width, opts.render.height);
    let geom = Geometry::new(scene);
    let mut features = vec![0f32; n * f];
    let mut detections: Vec<Vec<Detection>> = vec![Vec::new(); n];
    let mut rgb = if opts.rgb { vec![0u8; n * w * h * 3] } else { Vec::new() };
    let chunk = n.div_ceil(encoders.len()).max(1);
    let results: Vec<Result<(), BuildError>> = std::thread::scope(|sc| {
        let mut handles = Vec::new();
        let rgb_chunks: Vec<Option<&mut [u8]>> = if opts.rgb {
            rgb.chunks_mut(chunk * w * h * 3).map(Some).collect()
        } else {
            (0..n.div_ceil(chunk)).map(|_| None).collect()
        };
        let parts = features.chunks_mut(chunk * f).zip(detections.chunks_mut(chunk)).zip(rgb_chunks);
        for (k, (((feat, dets), pixels), encoder)) in parts.zip(encoders.iter_mut()).enumerate() {
            let part = Chunk { first: k * chunk, feat, dets, pixels };
            let geom = &geom;
            handles.push(sc.spawn(move || encode_chunk(opts, f, world, renderer, geom, encoder, part, bar)));
        }
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(BuildError::Worker(scene.name.clone()))))
            .collect()
    });
    results.into_iter().collect::<Result<Vec<()>, _>>()?;
    Ok(Views { features, detections, rgb })
}

/// One thread's share of a room's states, from state `first`, and where their outputs go.
struct Chunk<'a> {
    first: usize,
    feat: &'a mut [f32],
    dets: &'a mut [Vec<Detection>],
    pixels: Option<&'a mut [u8]>,
}

/// Renders and encodes the states of `part` in batches of `opts.batch`, with `f`-d features.
#[allow(clippy::too_many_arguments)]
fn encode_chunk(
    opts: &BuildOptions,
    f: usize,
    world: &World,
    renderer: &Renderer,
    geom: &Geometry,
    encoder: &mut Encoder,
    mut part: Chunk<'_>,
    bar: &ProgressBar,
) -> Result<(), BuildError> {
    // OpenMP keeps the thread count per thread: one intra-op thread per worker.
    tch::set_num_threads(1);
    let (w, h) = (opts.render.width, opts.render.height);
    let batch = opts.batch.max(1);
    let count = part.dets.len();
    let mut start = 0;
    while start < count {
        let end = (start + batch).min(count);
        let views: Vec<_> =
            (start..end).map(|j| renderer.render_state(geom, &world.state(part.first + j), true)).collect();
        for (j, view) in views.iter().enumerate() {
            part.dets[start + j] = renderer.detections(geom, view);
            if let Some(px) = part.pixels.as_deref_mut() {
                px[(start + j) * w * h * 3..(start + j + 1) * w * h * 3].copy_from_slice(&view.rgb);
            }
        }
        let images =
            views.iter().map(|v| RgbImage::new(v.width, v.height, &v.rgb)).collect::<Result<Vec<_>, _>>()?;
        let out = encoder.encode_batch(&images)?;
        let values = Vec::<f32>::try_from(out.flatten(0, -1)).map_err(EncoderError::from)?;
        part.feat[start * f..end * f].copy_from_slice(&values);
        bar.inc((end - start) as u64);
        start = end;
    }
    Ok(())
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
