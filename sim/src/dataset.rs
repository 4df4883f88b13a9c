//! The per-room dataset: every reachable state of a room rendered and encoded once, so that an
//! environment step becomes a table lookup (like the reference's offline HDF5 data).
//!
//! One file per room, `<dir>/<scene>.safetensors`: arrays as safetensors tensors, and a JSON
//! [`RoomMeta`] under the header's `omt` metadata key. The big array (features) is memory-mapped
//! and converted on access; the small ones are copied out at load. A [`BuildKey`] records what made
//! the file (format, generator, seed, camera, visibility, encoder, precision); a file whose key
//! differs from the one a build asks for is stale or foreign, and is rebuilt, never used.
//!
//! Tensors (N states, D detections, V visible entries, T targets, F feature size):
//! `features` [N, F] f16 or f32; `states` [N, 4] i32 (cell x, cell z, heading 0..8, horizon index
//! 0..3); `transitions` [N, 8] i32 (next state per action 0..8, -1 = blocked); `det_offsets`
//! [N + 1] i32 and `det_class`/`det_instance` [D] u16, `det_bbox` [D, 4] u16, `det_pixels` [D] u32,
//! `det_distance` [D] f32 (per-state boxes); `visible_offsets` [N + 1] i32 and `visible_objects` [V]
//! u16 (per-state visible object ids); `goal_distance` [T, N] i32 (steps to the nearest state where
//! target t is visible, -1 = unreachable); `object_vector` [147, 300] f32; `rgb` [N, H, W, 3] u8
//! only when asked for.

use crate::render::{Detection, RenderConfig};
use crate::world::{AgentState, MOVES};
use half::f16;
use omt_common::dims::WORD_DIM;
use omt_common::objects::{object_id, ObjectId, RoomType, NUM_OBJECTS, OBJECT_NAMES};
use omt_common::wire::StoredPrecision;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Version of the file layout; a change of tensors or metadata bumps it.
pub const FORMAT_VERSION: u32 = 1;

/// The safetensors metadata key that holds the JSON [`RoomMeta`].
const META_KEY: &str = "omt";

/// What made a dataset file. Two files with equal keys hold the same data for the same room.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildKey {
    /// [`FORMAT_VERSION`] of the writer.
    pub format: u32,
    /// The world generator (`omt-sim generator N`) or the origin of imported data (`ai2thor-import`).
    pub generator: String,
    /// Room generation seed.
    pub scene_seed: u64,
    /// Camera and box settings.
    pub render: RenderConfig,
    /// Metres within which a boxed object is visible.
    pub visibility_distance: f32,
    /// The encoder, as [`crate::encoder::EncoderInfo::version`] gives it.
    pub encoder: String,
    /// Feature length.
    pub feature_dim: usize,
    /// How features are stored.
    pub precision: StoredPrecision,
    /// Whether the RGB views are stored.
    pub rgb: bool,
}

/// A room's metadata, stored as JSON in the file header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RoomMeta {
    /// What made the file.
    pub key: BuildKey,
    /// Room name, e.g. FloorPlan1.
    pub scene: String,
    /// Its type.
    pub room_type: RoomType,
    /// Number of states N.
    pub num_states: usize,
    /// Targets with a `goal_distance` row, in row order (the room type's paper targets that the room
    /// has and that are visible from some state).
    pub targets: Vec<String>,
    /// The room type's paper targets that are absent, or visible from no state.
    pub absent_targets: Vec<String>,
    /// The object vocabulary, index = id (the reference `OBJECT_IDS`).
    pub object_names: Vec<String>,
}

/// Errors naming the file and the fix.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// No file for a room.
    #[error("no dataset for {scene} at {path}: build it with `omt-sim build --scenes {scene} --out {dir}`")]
    Missing { scene: String, path: PathBuf, dir: String },
    /// The file could not be read or written.
    #[error("cannot access {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Not a safetensors file, truncated, or a tensor or metadata field is wrong.
    #[error("{path} is not a valid omt dataset file ({why}): delete it and rebuild with `omt-sim build`")]
    Corrupt { path: PathBuf, why: String },
    /// Made by another format version, generator or configuration than asked for.
    #[error("{path} is stale or foreign ({why}): rebuild it with `omt-sim build` (it rebuilds stale files)")]
    Stale { path: PathBuf, why: String },
    /// Rooms of one dataset with different feature sizes.
    #[error("{a} has {fa}-d features but {b} has {fb}-d: build all rooms with one encoder")]
    MixedFeatures { a: String, fa: usize, b: String, fb: usize },
    /// Training rooms built with different keys: the learner builds its model from the first one's.
    #[error(
        "{scene} was built with another key than {first} ({why}); the learner builds its model from the key \
         of the first training room ({first}), so every training room must share it (fix: rebuild the rooms \
         with one set of `omt-sim build` options, or train on rooms of one build)"
    )]
    MixedKeys { first: String, scene: String, why: String },
    /// No rooms named.
    #[error("no rooms: name at least one training room (env.rooms)")]
    NoRooms,
    /// A room built with another visibility distance than the run's.
    #[error(
        "{scene} was built with visibility distance {have} m, but env.visibility_distance is {want} m; a room's \
         goal states and d* are computed with it when the room is made (fix: {fix})"
    )]
    Visibility { scene: String, have: f32, want: f32, fix: String },
}

/// One room's data, loaded. Features stay memory-mapped.
#[derive(Debug)]
pub struct RoomData {
    /// Metadata.
    pub meta: RoomMeta,
    /// Where it was loaded from.
    pub path: PathBuf,
    /// Agent state of each state index.
    pub states: Vec<AgentState>,
    /// Next state per action 0..8 (-1 = blocked).
    pub transitions: Vec<[i32; MOVES]>,
    /// All boxes, state by state; state `i` has `detections[det_offsets[i]..det_offsets[i + 1]]`.
    pub detections: Vec<Detection>,
    /// Offsets into `detections`, N + 1 entries.
    pub det_offsets: Vec<u32>,
    /// Visible object ids, state by state (offsets as for detections).
    pub visible: Vec<ObjectId>,
    /// Offsets into `visible`, N + 1 entries.
    pub visible_offsets: Vec<u32>,
    /// `goal_distance[t][i]` for target `meta.targets[t]`.
    pub goal_distance: Vec<Vec<i32>>,
    /// Word vectors [147 x 300] stored with the room.
    pub object_vector: Vec<f32>,
    map: memmap2::Mmap,
    features_at: (usize, usize),
    rgb_at: Option<(usize, usize)>,
}

/// What a writer hands over for one room.
pub struct RoomArrays<'a> {
    /// Metadata (its `num_states` must match the arrays).
    pub meta: &'a RoomMeta,
    /// Features, N x F, row-major.
    pub features: &'a [f32],
    /// Agent state per state.
    pub states: &'a [AgentState],
    /// Transitions per state.
    pub transitions: &'a [[i32; MOVES]],
    /// Boxes per state.
    pub detections: &'a [Vec<Detection>],
    /// Goal distance rows, one per `meta.targets` entry.
    pub goal_distance: &'a [Vec<i32>],
    /// Word vectors [147 x 300].
    pub object_vector: &'a [f32],
    /// RGB views N x H x W x 3, when stored.
    pub rgb: Option<&'a [u8]>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.to_path_buf(), source }
}

fn corrupt(path: &Path, why: impl Into<String>) -> DatasetError {
    DatasetError::Corrupt { path: path.to_path_buf(), why: why.into() }
}

/// The file of `scene` in `dir`.
pub fn room_path(dir: &Path, scene: &str) -> PathBuf {
    dir.join(format!("{scene}.safetensors"))
}

fn bytes_of<T: plain::Plain>(v: &[T]) -> Vec<u8> {
    let mut out = Vec::with_capacity(std::mem::size_of_val(v));
    for x in v {
        x.put_le(&mut out);
    }
    out
}

/// Little-endian encoding of the element types the format uses (no unsafe casts).
mod plain {
    pub trait Plain {
        fn put_le(&self, out: &mut Vec<u8>);
    }
    macro_rules! plain {
        ($($t:ty),*) => {$(impl Plain for $t {
            fn put_le(&self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        })*};
    }
    plain!(i32, u16, u32, f32, half::f16);
}

/// Writes one room atomically: to a temporary file in the same folder, flushed to disk, then renamed
/// over the final name, so an interrupted write leaves either the old file or none.
pub fn write_room(path: &Path, arrays: &RoomArrays<'_>) -> Result<(), DatasetError> {
    let meta = arrays.meta;
    let n = meta.num_states;
    let f = meta.key.feature_dim;
    let check =
        |ok: bool, what: &str| if ok { Ok(()) } else { Err(corrupt(path, format!("writer: {what}"))) };
    check(arrays.features.len() == n * f, "features are not N x F")?;
    check(arrays.states.len() == n && arrays.transitions.len() == n, "states or transitions are not N")?;
    check(arrays.detections.len() == n, "detections are not N")?;
    check(arrays.goal_distance.len() == meta.targets.len(), "one goal row per target")?;
    check(arrays.goal_distance.iter().all(|r| r.len() == n), "goal rows are not N")?;
    check(arrays.object_vector.len() == NUM_OBJECTS * WORD_DIM, "object vectors are not 147 x 300")?;

    let features = match meta.key.precision {
        StoredPrecision::F16 => {
            bytes_of(&arrays.features.iter().map(|&x| f16::from_f32(x)).collect::<Vec<_>>())
        }
        StoredPrecision::F32 => bytes_of(arrays.features),
    };
    let states: Vec<i32> =
        arrays.states.iter().flat_map(|s| [s.x, s.z, s.heading as i32, s.horizon as i32]).collect();
    let transitions: Vec<i32> = arrays.transitions.iter().flatten().copied().collect();
    let vis = meta.key.visibility_distance;
    let (mut det_offsets, mut vis_offsets) = (vec![0i32], vec![0i32]);
    let (mut class, mut instance, mut bbox, mut pixels, mut distance) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut visible: Vec<u16> = Vec::new();
    for dets in arrays.detections {
        let mut seen: Vec<u16> = Vec::new();
        for d in dets {
            class.push(d.class);
            instance.push(d.instance);
            bbox.extend_from_slice(&d.bbox);
            pixels.push(d.pixels);
            distance.push(d.distance);
            if d.distance <= vis && !seen.contains(&d.class) {
                seen.push(d.class);
            }
        }
        seen.sort_unstable();
        visible.extend_from_slice(&seen);
        det_offsets.push(class.len() as i32);
        vis_offsets.push(visible.len() as i32);
    }
    let goal: Vec<i32> = arrays.goal_distance.iter().flatten().copied().collect();
    let d = class.len();
    let mut owned: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        ("features", feature_dtype(meta.key.precision), vec![n, f], features),
        ("states", Dtype::I32, vec![n, 4], bytes_of(&states)),
        ("transitions", Dtype::I32, vec![n, MOVES], bytes_of(&transitions)),
        ("det_offsets", Dtype::I32, vec![n + 1], bytes_of(&det_offsets)),
        ("det_class", Dtype::U16, vec![d], bytes_of(&class)),
        ("det_instance", Dtype::U16, vec![d], bytes_of(&instance)),
        ("det_bbox", Dtype::U16, vec![d, 4], bytes_of(&bbox)),
        ("det_pixels", Dtype::U32, vec![d], bytes_of(&pixels)),
        ("det_distance", Dtype::F32, vec![d], bytes_of(&distance)),
        ("visible_offsets", Dtype::I32, vec![n + 1], bytes_of(&vis_offsets)),
        ("visible_objects", Dtype::U16, vec![visible.len()], bytes_of(&visible)),
        ("goal_distance", Dtype::I32, vec![meta.targets.len(), n], bytes_of(&goal)),
        ("object_vector", Dtype::F32, vec![NUM_OBJECTS, WORD_DIM], bytes_of(arrays.object_vector)),
    ];
    if let Some(rgb) = arrays.rgb {
        let (w, h) = (meta.key.render.width, meta.key.render.height);
        check(rgb.len() == n * w * h * 3, "rgb is not N x H x W x 3")?;
        owned.push(("rgb", Dtype::U8, vec![n, h, w, 3], rgb.to_vec()));
    }
    let mut views = Vec::with_capacity(owned.len());
    for (name, dtype, shape, data) in &owned {
        let view = TensorView::new(*dtype, shape.clone(), data)
            .map_err(|e| corrupt(path, format!("writer: tensor {name}: {e}")))?;
        views.push((*name, view));
    }
    let json = serde_json::to_string(meta).map_err(|e| corrupt(path, format!("writer: metadata: {e}")))?;
    let header = Some(HashMap::from([(META_KEY.to_string(), json)]));
    let bytes = safetensors::serialize(views, &header)
        .map_err(|e| corrupt(path, format!("writer: safetensors: {e}")))?;
    write_atomically(path, &bytes)
}

/// Writes `bytes` to a temporary sibling of `path`, syncs it and renames it over `path`.
///
/// A `path` that exists and is not a regular file (`/dev/null`, a FIFO, `/dev/stdout`) is written
/// in place: renaming over it would replace a device node with a plain file, for every process.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    if std::fs::metadata(path).is_ok_and(|m| !m.is_file() && !m.is_dir()) {
        return std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .and_then(|mut f| f.write_all(bytes))
            .map_err(io(path));
    }
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io(path))
}

fn feature_dtype(p: StoredPrecision) -> Dtype {
    match p {
        StoredPrecision::F16 => Dtype::F16,
        StoredPrecision::F32 => Dtype::F32,
    }
}

fn map_file(path: &Path) -> Result<memmap2::Mmap, DatasetError> {
    let file = std::fs::File::open(path).map_err(io(path))?;
    // SAFETY: the map is read-only and omt never writes a dataset file in place (writers rename a
    // new file over the old one, which leaves this mapping's inode untouched).
    unsafe { memmap2::Mmap::map(&file) }.map_err(io(path))
}

fn parse_meta(path: &Path, bytes: &[u8]) -> Result<RoomMeta, DatasetError> {
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| corrupt(path, format!("safetensors: {e:?}")))?;
    let json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| corrupt(path, "no omt metadata in the header"))?;
    serde_json::from_str(json).map_err(|e| corrupt(path, format!("metadata: {e}")))
}

/// Reads only the metadata of a file (its header), e.g. to decide whether a build can skip it.
pub fn read_meta(path: &Path) -> Result<RoomMeta, DatasetError> {
    let map = map_file(path)?;
    parse_meta(path, &map)
}

struct Reader<'a> {
    path: &'a Path,
    st: &'a SafeTensors<'a>,
    base: usize,
}

impl<'a> Reader<'a> {
    fn tensor(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<&'a [u8], DatasetError> {
        let t = self.st.tensor(name).map_err(|_| corrupt(self.path, format!("tensor {name} is missing")))?;
        if t.dtype() != dtype || t.shape() != shape {
            return Err(corrupt(
                self.path,
                format!("tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}", t.dtype(), t.shape()),
            ));
        }
        Ok(t.data())
    }

    fn len_of(&self, name: &str) -> Result<usize, DatasetError> {
        let t = self.st.tensor(name).map_err(|_| corrupt(self.path, format!("tensor {name} is missing")))?;
        Ok(t.shape().first().copied().unwrap_or(0))
    }

    fn at(&self, data: &[u8]) -> (usize, usize) {
        (data.as_ptr() as usize - self.base, data.len())
    }
}

fn le<const K: usize>(data: &[u8]) -> impl Iterator<Item = [u8; K]> + '_ {
    // chunks_exact yields exactly K bytes each, so the conversion cannot fail.
    data.chunks_exact(K).map(|c| <[u8; K]>::try_from(c).unwrap_or([0; K]))
}

impl RoomData {
    /// Loads and validates a room file. With `expected`, a file made with another key is refused as
    /// stale.
    pub fn load(path: &Path, expected: Option<&BuildKey>) -> Result<RoomData, DatasetError> {
        let map = map_file(path)?;
        let st = SafeTensors::deserialize(&map).map_err(|e| corrupt(path, format!("safetensors: {e:?}")))?;
        let meta = parse_meta(path, &map)?;
        check_meta(path, &meta, expected)?;
        let r = Reader { path, st: &st, base: map.as_ptr() as usize };
        let n = meta.num_states;
        let f = meta.key.feature_dim;
        let features = r.tensor("features", feature_dtype(meta.key.precision), &[n, f])?;
        let features_at = r.at(features);
        let states = read_states(&r, n)?;
        let transitions = read_transitions(&r, n)?;
        let (detections, det_offsets) = read_detections(&r, n)?;
        let (visible, visible_offsets) = read_visible(&r, n)?;
        let t = meta.targets.len();
        let goal: Vec<i32> =
            le::<4>(r.tensor("goal_distance", Dtype::I32, &[t, n])?).map(i32::from_le_bytes).collect();
        let goal_distance = goal.chunks_exact(n.max(1)).take(t).map(|c| c.to_vec()).collect();
        let object_vector: Vec<f32> =
            le::<4>(r.tensor("object_vector", Dtype::F32, &[NUM_OBJECTS, WORD_DIM])?)
                .map(f32::from_le_bytes)
                .collect();
        let rgb_at = if meta.key.rgb {
            let (w, h) = (meta.key.render.width, meta.key.render.height);
            Some(r.at(r.tensor("rgb", Dtype::U8, &[n, h, w, 3])?))
        } else {
            None
        };
        drop(st);
        Ok(RoomData {
            meta,
            path: path.to_path_buf(),
            states,
            transitions,
            detections,
            det_offsets,
            visible,
            visible_offsets,
            goal_distance,
            object_vector,
            map,
            features_at,
            rgb_at,
        })
    }

    /// Number of states.
    pub fn num_states(&self) -> usize {
        self.meta.num_states
    }

    /// Feature length F.
    pub fn feature_dim(&self) -> usize {
        self.meta.key.feature_dim
    }

    /// The boxes of state `i`.
    pub fn detections(&self, i: usize) -> &[Detection] {
        &self.detections[self.det_offsets[i] as usize..self.det_offsets[i + 1] as usize]
    }

    /// The object ids visible from state `i`, sorted.
    pub fn visible(&self, i: usize) -> &[ObjectId] {
        &self.visible[self.visible_offsets[i] as usize..self.visible_offsets[i + 1] as usize]
    }

    /// Copies the feature of state `i` into `out` (length F), converting from the stored precision.
    pub fn feature_into(&self, i: usize, out: &mut [f32]) {
        let f = self.feature_dim();
        let (start, _) = self.features_at;
        match self.meta.key.precision {
            StoredPrecision::F16 => {
                let bytes = &self.map[start + i * f * 2..start + (i + 1) * f * 2];
                for (o, b) in out.iter_mut().zip(le::<2>(bytes)) {
                    *o = f16::from_le_bytes(b).to_f32();
                }
            }
            StoredPrecision::F32 => {
                let bytes = &self.map[start + i * f * 4..start + (i + 1) * f * 4];
                for (o, b) in out.iter_mut().zip(le::<4>(bytes)) {
                    *o = f32::from_le_bytes(b);
                }
            }
        }
    }

    /// The feature of state `i` as a new vector.
    pub fn feature(&self, i: usize) -> Vec<f32> {
        let mut v = vec![0.0; self.feature_dim()];
        self.feature_into(i, &mut v);
        v
    }

    /// The stored RGB view of state `i` (H x W x 3), when the file has views.
    pub fn rgb(&self, i: usize) -> Option<&[u8]> {
        let (start, _) = self.rgb_at?;
        let len = self.meta.key.render.width * self.meta.key.render.height * 3;
        Some(&self.map[start + i * len..start + (i + 1) * len])
    }

    /// The `goal_distance` row of `target`, or `None` when the room has no row for it.
    pub fn goal_row(&self, target: ObjectId) -> Option<&[i32]> {
        let name = OBJECT_NAMES.get(target as usize)?;
        let t = self.meta.targets.iter().position(|n| n == name)?;
        Some(&self.goal_distance[t])
    }

    /// The state index of `s`, when `s` is one of the room's states.
    pub fn index_of(&self, s: &AgentState) -> Option<usize> {
        self.states.iter().position(|x| x == s)
    }
}

/// Refuses a file of another format version, of another key than `expected`, or with another object
/// vocabulary.
fn check_meta(path: &Path, meta: &RoomMeta, expected: Option<&BuildKey>) -> Result<(), DatasetError> {
    if meta.key.format != FORMAT_VERSION {
        return Err(DatasetError::Stale {
            path: path.to_path_buf(),
            why: format!("format {} where this omt reads {FORMAT_VERSION}", meta.key.format),
        });
    }
    if let Some(k) = expected {
        if *k != meta.key {
            return Err(DatasetError::Stale { path: path.to_path_buf(), why: key_difference(k, &meta.key) });
        }
    }
    let names_ok = meta.object_names.len() == NUM_OBJECTS
        && meta.object_names.iter().zip(OBJECT_NAMES.iter()).all(|(a, b)| a == b);
    if !names_ok {
        return Err(corrupt(path, "object_names differ from the 147-name reference vocabulary"));
    }
    Ok(())
}

/// The agent state of each of the `n` states.
fn read_states(r: &Reader<'_>, n: usize) -> Result<Vec<AgentState>, DatasetError> {
    Ok(le::<4>(r.tensor("states", Dtype::I32, &[n, 4])?)
        .map(i32::from_le_bytes)
        .collect::<Vec<_>>()
        .chunks_exact(4)
        .map(|c| AgentState { x: c[0], z: c[1], heading: c[2] as u8, horizon: c[3] as u8 })
        .collect())
}

/// The next state per action of each of the `n` states (-1 = blocked), all within the states.
fn read_transitions(r: &Reader<'_>, n: usize) -> Result<Vec<[i32; MOVES]>, DatasetError> {
    let trans: Vec<i32> =
        le::<4>(r.tensor("transitions", Dtype::I32, &[n, MOVES])?).map(i32::from_le_bytes).collect();
    let transitions: Vec<[i32; MOVES]> = trans
        .chunks_exact(MOVES)
        .map(|c| {
            let mut row = [0i32; MOVES];
            row.copy_from_slice(c);
            row
        })
        .collect();
    if transitions.iter().flatten().any(|&t| t < -1 || t >= n as i32) {
        return Err(corrupt(r.path, "a transition points outside the states"));
    }
    Ok(transitions)
}

/// The boxes of all `n` states and their offsets.
fn read_detections(r: &Reader<'_>, n: usize) -> Result<(Vec<Detection>, Vec<u32>), DatasetError> {
    let det_offsets = offsets(r, "det_offsets", n)?;
    let d = r.len_of("det_class")?;
    if det_offsets.last().copied() != Some(d as u32) {
        return Err(corrupt(r.path, "det_offsets do not end at the number of boxes"));
    }
    let class: Vec<u16> = le::<2>(r.tensor("det_class", Dtype::U16, &[d])?).map(u16::from_le_bytes).collect();
    let instance: Vec<u16> =
        le::<2>(r.tensor("det_instance", Dtype::U16, &[d])?).map(u16::from_le_bytes).collect();
    let bbox: Vec<u16> =
        le::<2>(r.tensor("det_bbox", Dtype::U16, &[d, 4])?).map(u16::from_le_bytes).collect();
    let pixels: Vec<u32> =
        le::<4>(r.tensor("det_pixels", Dtype::U32, &[d])?).map(u32::from_le_bytes).collect();
    let distance: Vec<f32> =
        le::<4>(r.tensor("det_distance", Dtype::F32, &[d])?).map(f32::from_le_bytes).collect();
    if class.iter().any(|&c| c as usize >= NUM_OBJECTS) {
        return Err(corrupt(r.path, "a box has an object id outside 0..147"));
    }
    let detections = (0..d)
        .map(|i| Detection {
            instance: instance[i],
            class: class[i],
            bbox: [bbox[4 * i], bbox[4 * i + 1], bbox[4 * i + 2], bbox[4 * i + 3]],
            pixels: pixels[i],
            distance: distance[i],
        })
        .collect();
    Ok((detections, det_offsets))
}

/// The visible object ids of all `n` states and their offsets.
fn read_visible(r: &Reader<'_>, n: usize) -> Result<(Vec<ObjectId>, Vec<u32>), DatasetError> {
    let visible_offsets = offsets(r, "visible_offsets", n)?;
    let v = r.len_of("visible_objects")?;
    if visible_offsets.last().copied() != Some(v as u32) {
        return Err(corrupt(r.path, "visible_offsets do not end at the number of entries"));
    }
    let visible: Vec<u16> =
        le::<2>(r.tensor("visible_objects", Dtype::U16, &[v])?).map(u16::from_le_bytes).collect();
    Ok((visible, visible_offsets))
}

fn offsets(r: &Reader<'_>, name: &str, n: usize) -> Result<Vec<u32>, DatasetError> {
    let raw: Vec<i32> = le::<4>(r.tensor(name, Dtype::I32, &[n + 1])?).map(i32::from_le_bytes).collect();
    if raw.first() != Some(&0) || raw.windows(2).any(|w| w[1] < w[0]) {
        return Err(corrupt(r.path, format!("{name} do not start at 0 and rise")));
    }
    Ok(raw.into_iter().map(|x| x as u32).collect())
}

/// Says in words how two keys differ (for a stale-file message).
pub fn key_difference(want: &BuildKey, have: &BuildKey) -> String {
    let mut diffs = Vec::new();
    if want.format != have.format {
        diffs.push(format!("format {} vs {}", have.format, want.format));
    }
    if want.generator != have.generator {
        diffs.push(format!("generator {:?} vs {:?}", have.generator, want.generator));
    }
    if want.scene_seed != have.scene_seed {
        diffs.push(format!("seed {} vs {}", have.scene_seed, want.scene_seed));
    }
    if want.render != have.render {
        diffs.push("camera settings".to_string());
    }
    if want.visibility_distance != have.visibility_distance {
        diffs.push(format!("visibility {} vs {}", have.visibility_distance, want.visibility_distance));
    }
    if want.encoder != have.encoder || want.feature_dim != have.feature_dim {
        diffs.push(format!("encoder {:?} vs {:?}", have.encoder, want.encoder));
    }
    if want.precision != have.precision {
        diffs.push(format!("precision {:?} vs {:?}", have.precision, want.precision));
    }
    if want.rgb != have.rgb {
        diffs.push(format!("rgb {} vs {}", have.rgb, want.rgb));
    }
    format!("file has {}, asked for the second", diffs.join(", "))
}

/// The file of `scene` in `dir`, or the error that names the build command when there is none.
fn existing_room(dir: &Path, scene: &str) -> Result<PathBuf, DatasetError> {
    let path = room_path(dir, scene);
    if !path.exists() {
        return Err(DatasetError::Missing { scene: scene.to_owned(), path, dir: dir.display().to_string() });
    }
    Ok(path)
}

/// Whether rooms of keys `a` and `b` hold data of one build: everything but the storage choices (feature
/// precision, stored views) must agree.
pub fn same_build(a: &BuildKey, b: &BuildKey) -> bool {
    *a == BuildKey { precision: a.precision, rgb: a.rgb, ..b.clone() }
}

/// The build key of the training rooms `scenes` in `dir`, read from the file headers only: the first
/// room's, which the learner builds its model from (feature size, scene seed), after checking that
/// every other room shares it ([`same_build`]). The learner and every actor call it, so both refuse a
/// mixed dataset the same way.
pub fn training_key(dir: &Path, scenes: &[String]) -> Result<BuildKey, DatasetError> {
    let mut first: Option<(&str, BuildKey)> = None;
    for scene in scenes {
        let key = read_meta(&existing_room(dir, scene)?)?.key;
        match &first {
            None => first = Some((scene, key)),
            Some((name, want)) if !same_build(want, &key) => {
                return Err(DatasetError::MixedKeys {
                    first: (*name).to_owned(),
                    scene: scene.clone(),
                    why: key_difference(want, &key),
                })
            }
            Some(_) => {}
        }
    }
    first.map(|(_, key)| key).ok_or(DatasetError::NoRooms)
}

/// A set of loaded rooms, what actors and evaluation open ([`crate::offline`] steps environments over
/// them).
#[derive(Debug)]
pub struct Dataset {
    /// Rooms in the order asked for.
    pub rooms: Vec<Arc<RoomData>>,
}

impl Dataset {
    /// Opens the files of `scenes` in `dir`; with `expected`, files made with another key are
    /// refused as stale.
    pub fn open(dir: &Path, scenes: &[String], expected: Option<&BuildKey>) -> Result<Dataset, DatasetError> {
        let mut rooms: Vec<Arc<RoomData>> = Vec::with_capacity(scenes.len());
        for scene in scenes {
            let path = existing_room(dir, scene)?;
            let room = RoomData::load(&path, expected)?;
            if let Some(first) = rooms.first() {
                if first.feature_dim() != room.feature_dim() {
                    return Err(DatasetError::MixedFeatures {
                        a: first.meta.scene.clone(),
                        fa: first.feature_dim(),
                        b: room.meta.scene.clone(),
                        fb: room.feature_dim(),
                    });
                }
            }
            rooms.push(Arc::new(room));
        }
        Ok(Dataset { rooms })
    }

    /// Checks that every room was made with `visibility_distance` (the run's `env.visibility_distance`):
    /// success, goal states and d* must follow one rule, and the last two are fixed in the file.
    pub fn check_visibility(&self, visibility_distance: f32) -> Result<(), DatasetError> {
        match self
            .rooms
            .iter()
            .find_map(|r| visibility_mismatch(&r.meta.scene, &r.meta.key, visibility_distance))
        {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Feature size of the rooms (0 for an empty set).
    pub fn feature_dim(&self) -> usize {
        self.rooms.first().map_or(0, |r| r.feature_dim())
    }

    /// Every (room index, target) pair with goal states, in room then target order.
    pub fn tasks(&self) -> Vec<(usize, ObjectId)> {
        let mut out = Vec::new();
        for (i, room) in self.rooms.iter().enumerate() {
            for t in &room.meta.targets {
                if let Some(id) = object_id(t) {
                    out.push((i, id));
                }
            }
        }
        out
    }
}

/// The error for a room of `scene` with `key` under the run's `want`, if they differ. Imported rooms
/// carry the reference's visibility lists, which no other distance can remake.
fn visibility_mismatch(scene: &str, key: &BuildKey, want: f32) -> Option<DatasetError> {
    let have = key.visibility_distance;
    if have == want {
        return None;
    }
    let fix = if key.generator == "ai2thor-import" {
        format!(
            "imported rooms keep the reference's own visibility lists, so set env.visibility_distance = {have}"
        )
    } else {
        format!(
            "set env.visibility_distance = {have}, or rebuild the rooms with \
             `omt-sim build --visibility-distance {want} --scenes ... --out ...` (it replaces rooms of another key)"
        )
    };
    Some(DatasetError::Visibility { scene: scene.to_owned(), have, want, fix })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_room_of_another_visibility_distance_is_named_with_the_fix() {
        let key = BuildKey {
            format: FORMAT_VERSION,
            generator: "omt-sim generator 1".into(),
            scene_seed: 0,
            render: RenderConfig::default(),
            visibility_distance: 1.5,
            encoder: "none".into(),
            feature_dim: 3,
            precision: StoredPrecision::F16,
            rgb: false,
        };
        assert!(visibility_mismatch("FloorPlan1", &key, 1.5).is_none());
        let e = visibility_mismatch("FloorPlan1", &key, 1.0).unwrap().to_string();
        assert!(e.contains("FloorPlan1") && e.contains("1.5 m") && e.contains("is 1 m"), "{e}");
        assert!(e.contains("omt-sim build --visibility-distance 1") && e.contains("= 1.5"), "{e}");
        let imported = BuildKey { generator: "ai2thor-import".into(), ..key };
        let e = visibility_mismatch("FloorPlan401", &imported, 2.0).unwrap().to_string();
        assert!(e.contains("reference's own visibility lists") && !e.contains("omt-sim build"), "{e}");
    }

    fn key() -> BuildKey {
        BuildKey {
            format: FORMAT_VERSION,
            generator: "test".into(),
            scene_seed: 0,
            render: RenderConfig { width: 16, height: 12, ..RenderConfig::default() },
            visibility_distance: 1.5,
            encoder: "none".into(),
            feature_dim: 3,
            precision: StoredPrecision::F16,
            rgb: true,
        }
    }

    fn write(path: &Path, key: BuildKey) {
        let meta = RoomMeta {
            key,
            scene: "FloorPlan1".into(),
            room_type: RoomType::Kitchen,
            num_states: 2,
            targets: vec!["Bowl".into()],
            absent_targets: vec!["Toaster".into()],
            object_names: OBJECT_NAMES.iter().map(|s| s.to_string()).collect(),
        };
        let det = Detection { instance: 3, class: 13, bbox: [1, 2, 5, 6], pixels: 16, distance: 1.2 };
        let far = Detection { distance: 2.0, class: 14, ..det };
        let rgb = vec![7u8; 2 * 16 * 12 * 3];
        write_room(
            path,
            &RoomArrays {
                meta: &meta,
                features: &[0.5, 1.25, -2.0, 3.0, 0.0, 1e-3],
                states: &[
                    AgentState { x: 1, z: 2, heading: 3, horizon: 1 },
                    AgentState { x: 1, z: 2, heading: 4, horizon: 1 },
                ],
                transitions: &[[1, -1, -1, -1, -1, -1, -1, -1], [-1, 0, -1, -1, -1, -1, -1, -1]],
                detections: &[vec![det, far], vec![]],
                goal_distance: &[vec![0, 1]],
                object_vector: &vec![0.25; NUM_OBJECTS * WORD_DIM],
                rgb: Some(&rgb),
            },
        )
        .unwrap();
    }

    #[test]
    fn a_room_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let path = room_path(dir.path(), "FloorPlan1");
        write(&path, key());
        let room = RoomData::load(&path, Some(&key())).unwrap();
        assert_eq!(room.num_states(), 2);
        assert_eq!(room.feature(0), vec![0.5, 1.25, -2.0]);
        let f1 = room.feature(1);
        assert!((f1[2] - 1e-3).abs() < 1e-6, "f16 keeps 1e-3 to 3 digits: {f1:?}");
        assert_eq!(room.detections(0).len(), 2);
        assert_eq!(room.detections(0)[0].bbox, [1, 2, 5, 6]);
        assert!(room.detections(1).is_empty());
        assert_eq!(room.visible(0), &[13], "only the box within 1.5 m is visible");
        assert_eq!(room.transitions[1][1], 0);
        assert_eq!(room.goal_row(13), Some(&[0, 1][..]));
        assert_eq!(room.goal_row(14), None);
        assert_eq!(room.rgb(1).map(|v| v.len()), Some(16 * 12 * 3));
        assert_eq!(room.states[1].heading, 4);
        assert_eq!(read_meta(&path).unwrap().absent_targets, vec!["Toaster".to_string()]);
        // No temporary file is left behind.
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn stale_truncated_and_garbage_files_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let path = room_path(dir.path(), "FloorPlan1");
        write(&path, key());
        let other = BuildKey { scene_seed: 9, ..key() };
        let err = RoomData::load(&path, Some(&other)).unwrap_err().to_string();
        assert!(err.contains("stale") && err.contains("seed 0 vs 9") && err.contains("FloorPlan1"), "{err}");
        let old = BuildKey { format: FORMAT_VERSION + 1, ..key() };
        write(&path, old);
        let err = RoomData::load(&path, None).unwrap_err().to_string();
        assert!(err.contains("stale") && err.contains("format"), "{err}");

        write(&path, key());
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
        let err = RoomData::load(&path, None).unwrap_err().to_string();
        assert!(err.contains("not a valid omt dataset") && err.contains("rebuild"), "{err}");
        std::fs::write(&path, b"garbage").unwrap();
        assert!(RoomData::load(&path, None).unwrap_err().to_string().contains("not a valid"));
        let missing = room_path(dir.path(), "FloorPlan2");
        assert!(RoomData::load(&missing, None).unwrap_err().to_string().contains("FloorPlan2"));
    }

    #[test]
    fn atomic_writes_replace_files_but_write_into_fifos_and_devices() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a.bin");
        std::fs::write(&file, b"old").unwrap();
        write_atomically(&file, b"new").unwrap();
        assert_eq!(std::fs::read(&file).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary file left");

        let fifo = dir.path().join("pipe");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status().unwrap();
        assert!(made.success());
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || std::fs::read(fifo).unwrap())
        };
        write_atomically(&fifo, b"through the pipe").unwrap();
        // Checked before the join: a replaced FIFO would leave the reader waiting for ever.
        let kind = std::fs::symlink_metadata(&fifo).unwrap().file_type();
        assert!(kind.is_fifo(), "the FIFO was replaced by {kind:?}");
        assert_eq!(reader.join().unwrap(), b"through the pipe");
    }
}
