#!/usr/bin/env python3
"""Import real AI2-THOR data made by the reference create_dataset.py into omt's per-room format.

Why: omt trains on per-room safetensors files (sim/src/dataset.rs); a user who has the reference's
HDF5 files (one per scene, rendered and ResNet-50-encoded in real AI2-THOR) should train on them
without re-rendering. This tool converts each HDF5 file into `<out>/<scene>.safetensors` that
`omt_sim::dataset::RoomData::load` accepts. docs/dataset.md describes both layouts and the mapping.

Usage (with the repository's virtual environment, which deploy/setup.sh makes):
    .venv/bin/python deploy/import_ai2thor.py FloorPlan1.hdf5 [more files or folders] --out data/ai2thor
Options: --f32 (full-precision features; default f16), --rgb (store the `observation` views),
--view K (which of the K features per state of `resnet_feature` [N, K, 2048] to keep; default 0).

Three things real files need (docs/dataset.md, "Real AI2-THOR data", says why for each):
- `resnet_feature` is [N, K, 2048] as create_dataset.py writes it (K = 1 there); [N, 2048] is read too.
  omt's rooms hold one feature per state, so one view is kept (--view, default 0) and the other K - 1
  are dropped with a warning; with K = 1 nothing is lost.
- AI2-THOR's reachable positions lie on a 0.5 m lattice whose origin is often not a multiple of 0.5 m
  (x = -1.25, -0.75, ...): the origin is found from the data (per axis), never assumed to be 0.
- Newer AI2-THOR builds report object types outside the 147 names: a few are mapped to the vocabulary
  class that names the same kind of thing (ALIASES below); the rest are dropped, and both are counted.

The object vocabulary, the paper targets and the format version are read from the Rust sources
(common/src/objects.rs, sim/src/dataset.rs), so this tool cannot drift from the library.
"""

import argparse
import json
import os
import re
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
GRID_METRES = 0.5
HORIZONS = (-30, 0, 30)
VISIBILITY_DISTANCE = 1.5
# Distance given to boxes of objects the reference did not list as visible: beyond any visibility
# distance, so our rule (box and within 1.5 m) reproduces the reference's visibility.
FAR = 1e9
MOVES = 8
GENERATOR = "ai2thor-import"
ENCODER = "keras-resnet50 (reference create_dataset.py)"
# The render settings that are not in the data: RenderConfig's defaults (sim/src/render.rs).
RENDER_DEFAULTS = {"vfov_deg": 90.0, "eye_height": 1.5, "min_box_pixels": 10, "threads": 1}
# A position more than this far from its lattice point (in cells: 0.1 = 5 cm) is reported as off the lattice.
OFF_LATTICE = 0.1

# Object types of newer AI2-THOR builds that are outside the 147 names, mapped to the vocabulary class
# that names the same kind of thing. A box of a mapped type enters the grid with that class's word
# vector. Nothing maps onto a paper target (checked at start): a new type must never add goal states.
# Types not listed here (Desktop, GarbageBag, Stool, RoomDecor, Floor, ...) are dropped and counted:
# Desktop is not a Laptop and GarbageBag is not a GarbageCan (both targets), and Stool could be a
# Chair or a Footstool, so no class clearly fits.
ALIASES = {
    "DiningTable": "TableTop",  # the vocabulary's table class (older builds' name for dining tables)
    "CoffeeTable": "TableTop",
    "SideTable": "TableTop",
    "TVStand": "Shelf",  # the low stand under the television, shelves and top: the nearest furniture class
    "ShelvingUnit": "Shelf",
    "Bottle": "Glassbottle",  # the vocabulary's name for the glass bottle
}


class ImportFailure(Exception):
    """A bad input: the message names the file and the fix."""


def warn(path, text):
    print(f"import_ai2thor: warning: {path}: {text}", file=sys.stderr)


# --- facts read from the Rust sources -----------------------------------------------------------


def read_vocabulary():
    """The 147 object names (index = id) and the paper targets per room type, from objects.rs."""
    src_path = ROOT / "common" / "src" / "objects.rs"
    src = src_path.read_text()
    m = re.search(r"OBJECT_NAMES: \[&str; NUM_OBJECTS\] = \[(.*?)\];", src, re.S)
    names = re.findall(r'"([^"]+)"', m.group(1)) if m else []
    targets = {
        ty: re.findall(r'"([^"]+)"', body)
        for ty, body in re.findall(r"RoomType::(\w+) => &\[([^\]]*)\]", src)
    }
    if len(names) != 147 or sorted(targets) != ["Bathroom", "Bedroom", "Kitchen", "LivingRoom"]:
        raise ImportFailure(f"{src_path}: cannot read OBJECT_NAMES or the room targets; is the checkout complete?")
    return names, targets


def check_aliases(names, targets):
    """ALIASES must map onto vocabulary classes that are no paper target (see ALIASES)."""
    target_names = {t for ts in targets.values() for t in ts}
    for new, ours in ALIASES.items():
        if new in names or ours not in names or ours in target_names:
            raise ImportFailure(
                f"ALIASES[{new!r}] = {ours!r}: an alias must map a type outside the vocabulary onto a "
                f"vocabulary class that is no paper target; fix the table in {Path(__file__).name}"
            )


def read_format_version():
    src_path = ROOT / "sim" / "src" / "dataset.rs"
    m = re.search(r"pub const FORMAT_VERSION: u32 = (\d+);", src_path.read_text())
    if not m:
        raise ImportFailure(f"{src_path}: cannot read FORMAT_VERSION; is the checkout complete?")
    return int(m.group(1))


def room_type_of(path, scene):
    m = re.fullmatch(r"FloorPlan(\d+)(_physics)?", scene)
    n = int(m.group(1)) if m else -1
    for lo, ty in ((1, "Kitchen"), (201, "LivingRoom"), (301, "Bedroom"), (401, "Bathroom")):
        if lo <= n < lo + 30:
            return ty
    raise ImportFailure(
        f"{path}: the file name must be an iTHOR scene (FloorPlan1-30, 201-230, 301-330, 401-430) "
        f"followed by .hdf5 or .h5, to give the room type; rename it (got {scene!r})"
    )


# --- reading the HDF5 file ----------------------------------------------------------------------


def dataset(f, path, name, ndim=None, rows=None, required=True):
    if name not in f:
        if not required:
            return None
        raise ImportFailure(
            f"{path}: dataset `{name}` is missing; this is not a create_dataset.py file, "
            f"or it is incomplete: re-run create_dataset.py for this scene"
        )
    d = f[name]
    if ndim is not None and d.ndim not in ((ndim,) if isinstance(ndim, int) else ndim):
        want = " or ".join(str(k) for k in ((ndim,) if isinstance(ndim, int) else ndim))
        raise ImportFailure(f"{path}: dataset `{name}` has shape {d.shape}, expected {want} dimensions (see docs/dataset.md)")
    if rows is not None and d.shape[0] != rows:
        raise ImportFailure(f"{path}: dataset `{name}` has {d.shape[0]} rows, but `resnet_feature` has {rows} states")
    return d


def text_of(x):
    return x.decode("utf-8") if isinstance(x, (bytes, np.bytes_)) else str(x)


def json_rows(path, d, what):
    out = []
    for i, raw in enumerate(d[()]):
        try:
            out.append(json.loads(text_of(raw)))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ImportFailure(f"{path}: `{what}` row {i} is not valid JSON ({e}); the file is damaged: re-create it")
    return out


def object_index(f, path):
    """The file's object_ids attribute: name -> reference index."""
    raw = f.attrs.get("object_ids")
    if raw is None and "object_ids" in f:
        raw = f["object_ids"][()]
    if raw is None:
        raise ImportFailure(f"{path}: attribute `object_ids` (JSON name -> index) is missing: re-create the file with create_dataset.py")
    try:
        ids = json.loads(text_of(raw))
    except json.JSONDecodeError as e:
        raise ImportFailure(f"{path}: attribute `object_ids` is not valid JSON ({e}): re-create the file")
    if not isinstance(ids, dict):
        raise ImportFailure(f"{path}: attribute `object_ids` must be a JSON object name -> index")
    return {str(k): int(v) for k, v in ids.items()}


def lattice_cells(u):
    """Integer cells of coordinates `u` (in grid units) on a lattice of spacing 1 whose origin is unknown.

    Returns (cells, origin, residual): cells start at 0; origin in [0, 1) is the lattice offset, found
    as the circular mean of the fractional parts (robust to float noise around the 0/1 wrap) and then
    refined by the median offset from the nearest lattice points; residual is each coordinate's
    distance to its lattice point. Rounding x / 0.5 instead would put x = -1.25 and -0.75 (-2.5 and
    -1.5 cells) both into cell -2.
    """
    u = np.asarray(u, dtype=np.float64)
    origin = (np.angle(np.exp(2j * np.pi * u).mean()) / (2 * np.pi)) % 1.0
    off = u - origin - np.round(u - origin)
    # Rounded so that an origin a hair below 1 (float noise around 0) reads as 0.
    origin = round(origin + float(np.median(off)), 6) % 1.0
    cells = np.round(u - origin)
    residual = np.abs(u - origin - cells)
    return (cells - cells.min()).astype(np.int64), origin, residual


def states_of(path, location, rotation):
    """[N, 4] int32 (cell x, cell z, heading, horizon index) from location and rotation, and the
    lattice origin (x, z) in metres.

    rotation [N, 3] (what create_dataset.py writes): rows are AI2-THOR rotation (x, yaw, horizon),
    location rows are (x, height, z). rotation [N] (the reference layout of docs/paper.md): the yaw,
    with location rows (x, z, horizon). Cells are counted from the lattice the positions lie on
    (`lattice_cells`), per axis.
    """
    location = np.asarray(location, dtype=np.float64)
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.ndim == 2:
        if rotation.shape[1] != 3:
            raise ImportFailure(f"{path}: `rotation` has shape {rotation.shape}; expected [N] or [N, 3]")
        x, z, yaw, hor = location[:, 0], location[:, 2], rotation[:, 1], rotation[:, 2]
    else:
        x, z, yaw, hor = location[:, 0], location[:, 1], rotation, location[:, 2]
    if not (np.isfinite(x).all() and np.isfinite(z).all()):
        raise ImportFailure(f"{path}: `location` holds values that are not finite: the file is damaged, re-create it")
    cx, ox, rx = lattice_cells(x / GRID_METRES)
    cz, oz, rz = lattice_cells(z / GRID_METRES)
    origin = (ox * GRID_METRES, oz * GRID_METRES)
    off = np.maximum(rx, rz)
    if (off > OFF_LATTICE).any():
        warn(
            path,
            f"{int((off > OFF_LATTICE).sum())} of {len(off)} positions are more than {OFF_LATTICE * GRID_METRES * 100:g} cm "
            f"off the {GRID_METRES} m lattice with origin x {origin[0]:.3f} m, z {origin[1]:.3f} m (the one most positions "
            f"lie on; up to {off.max() * GRID_METRES * 100:.0f} cm off); rounded to the nearest lattice point. "
            f"Is this a {GRID_METRES} m grid file?",
        )
    heading = np.round(yaw / 45.0)
    if (np.abs(yaw / 45.0 - heading) > 1.0 / 45.0).any():
        warn(path, "some yaws are not multiples of 45 degrees; rounded to the nearest")
    heading = np.mod(heading, 8).astype(np.int32)
    hor = np.mod(hor + 180.0, 360.0) - 180.0  # AI2-THOR reports -30 as 330
    hi = np.argmin(np.abs(hor[:, None] - np.array(HORIZONS)[None, :]), axis=1)
    bad = np.abs(hor - np.array(HORIZONS)[hi]) > 1.0
    if bad.any():
        warn(path, f"{int(bad.sum())} horizons are not -30, 0 or 30 (e.g. {hor[bad][0]:g}); clamped to the nearest")
    states = np.stack([cx, cz, heading, hi], axis=1).astype(np.int32)
    unique = len({tuple(s) for s in states.tolist()})
    if unique < len(states):
        warn(
            path,
            f"{len(states) - unique} states repeat another's (cell, heading, horizon): maps and figures "
            f"draw them on one cell (transitions still come from `graph`)",
        )
    return states, origin


def transitions_of(path, graph, n):
    g = np.asarray(graph)
    if g.ndim != 2 or g.shape[1] not in (6, 8):
        raise ImportFailure(f"{path}: `graph` has shape {g.shape}; expected [N, 8] (or [N, 6] in older files)")
    if g.shape[1] == 6:
        warn(path, "`graph` has 6 columns (older file): MoveRight and MoveLeft are blocked everywhere")
        g = np.concatenate([g, -np.ones((n, 2), dtype=g.dtype)], axis=1)
    g = g.astype(np.int64)
    bad = (g < -1) | (g >= n)
    if bad.any():
        i, a = np.argwhere(bad)[0]
        raise ImportFailure(f"{path}: `graph` row {i} action {a} points to {g[i, a]}, outside -1..{n - 1}: the file is damaged, re-create it")
    return g.astype(np.int32)


def goal_distances(transitions, goal):
    """Fewest actions from every state to a goal state: BFS backwards (self-loops ignored), -1 if none."""
    n = len(transitions)
    preds = [[] for _ in range(n)]
    for s, row in enumerate(transitions.tolist()):
        for t in row:
            if t >= 0 and t != s:
                preds[t].append(s)
    dist = np.full(n, -1, dtype=np.int32)
    queue = deque()
    for s in np.flatnonzero(goal):
        dist[s] = 0
        queue.append(s)
    while queue:
        s = queue.popleft()
        for p in preds[s]:
            if dist[p] < 0:
                dist[p] = dist[s] + 1
                queue.append(p)
    return dist


# --- one file -----------------------------------------------------------------------------------


class TypeCounts:
    """Boxes (and visibility entries) of types outside the vocabulary: mapped by ALIASES, or dropped."""

    def __init__(self):
        self.mapped = {}  # type -> boxes
        self.dropped = {}  # type -> [boxes, states with such a box]
        self.dropped_visible = 0  # visibility entries of dropped types

    def add(self, other):
        for t, k in other.mapped.items():
            self.mapped[t] = self.mapped.get(t, 0) + k
        for t, (b, st) in other.dropped.items():
            have = self.dropped.setdefault(t, [0, 0])
            have[0] += b
            have[1] += st
        self.dropped_visible += other.dropped_visible

    def describe(self):
        def many(k, what):
            return f"{k} {what}" + ("" if k == 1 else ("es" if what.endswith("x") else "s"))

        parts = []
        if self.mapped:
            parts.append(
                "mapped to vocabulary classes: "
                + ", ".join(f"{t} -> {ALIASES[t]} ({many(k, 'box')})" for t, k in sorted(self.mapped.items()))
            )
        if self.dropped:
            boxes = sum(b for b, _ in self.dropped.values())
            parts.append(
                f"dropped ({many(boxes, 'box')} of {many(len(self.dropped), 'type')} outside the 147 names"
                + (f", and {self.dropped_visible} visibility entries" if self.dropped_visible else "")
                + "): "
                + ", ".join(
                    f"{t} ({many(b, 'box')} in {many(st, 'state')})" for t, (b, st) in sorted(self.dropped.items())
                )
            )
        return "; ".join(parts)


def read_features(f, path, view, f32):
    """`resnet_feature` [N, K, F] (create_dataset.py, K = 1) or [N, F]: one view per state, [N, F]."""
    feats = dataset(f, path, "resnet_feature", ndim=(2, 3))
    if feats.shape[0] == 0 or (feats.ndim == 3 and feats.shape[1] == 0):
        raise ImportFailure(f"{path}: `resnet_feature` has shape {feats.shape}: no features; re-create the file")
    if feats.ndim == 2:
        if view != 0:
            raise ImportFailure(f"{path}: --view {view}, but `resnet_feature` is [N, F] with one feature per state: drop --view")
        data = feats[()]
    else:
        k = feats.shape[1]
        if view >= k:
            raise ImportFailure(f"{path}: --view {view}, but `resnet_feature` has {k} views per state (0..{k - 1})")
        if k > 1:
            warn(
                path,
                f"`resnet_feature` has {k} views per state; omt keeps view {view} and drops the other {k - 1} "
                f"(the reference reader draws one at random per visit; omt's rooms hold one feature per state)",
            )
        data = feats[:, view, :]
    features = np.asarray(data, dtype=np.float32 if f32 else np.float16)
    if not np.isfinite(features).all():
        bad = int((~np.isfinite(features)).sum())
        raise ImportFailure(f"{path}: {bad} feature values are not finite (or overflow f16): re-create the file, or use --f32")
    return np.ascontiguousarray(features)


def import_file(path, out_dir, names, targets_of, fmt, f32, rgb, view=0):
    """Imports one HDF5 file; returns (out path, states, boxes, targets, absent targets, bytes,
    lattice origin (x, z) in metres, TypeCounts)."""
    import h5py
    from safetensors.numpy import save

    scene = path.name.split(".")[0]
    room_type = room_type_of(path, scene)
    ours = {name: i for i, name in enumerate(names)}
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ImportFailure(f"{path}: not a readable HDF5 file ({e}): re-create or re-download it")
    with f:
        features = read_features(f, path, view, f32)
        n, fdim = features.shape
        location = dataset(f, path, "location", ndim=2, rows=n)
        if location.shape[1] != 3:
            raise ImportFailure(f"{path}: `location` has shape {location.shape}; expected [N, 3]")
        rotation = dataset(f, path, "rotation", ndim=(1, 2), rows=n)
        bbox = dataset(f, path, "bbox", ndim=1, rows=n)
        graph = dataset(f, path, "graph", ndim=2, rows=n)
        vis_d = dataset(f, path, "object_visibility", ndim=1, rows=n, required=False)
        obs = dataset(f, path, "observation", ndim=4, rows=n, required=False)
        ov = np.asarray(dataset(f, path, "object_vector", ndim=2)[()], dtype=np.float32)
        ref_ids = object_index(f, path)

        states, origin = states_of(path, location[()], rotation[()])
        transitions = transitions_of(path, graph[()], n)
        boxes = json_rows(path, bbox, "bbox")
        visibility = json_rows(path, vis_d, "object_visibility") if vis_d is not None else None
        if visibility is None:
            warn(path, "NO `object_visibility` (older file): every boxed object counts as VISIBLE at any distance; "
                 "success and goal distances are then looser than the reference's")

        # Word vectors by our ids (the reference ids are ours, but map by name to be sure).
        ref_name = {i: name for name, i in ref_ids.items()}
        if ov.shape[1] != 300 or ov.shape[0] <= max(ref_ids.values(), default=-1):
            raise ImportFailure(f"{path}: `object_vector` has shape {ov.shape}; expected [147, 300] indexed by `object_ids`")
        object_vector = np.zeros((len(names), 300), dtype=np.float32)
        unknown_names = sorted(name for name in ref_ids if name not in ours)
        for name, i in ref_ids.items():
            if name in ours:
                object_vector[ours[name]] = ov[i]
        missing = [name for name in names if name not in ref_ids]
        if missing:
            warn(path, f"`object_ids` lacks {len(missing)} of our names (zero word vectors): {', '.join(missing[:8])}")

        if obs is not None:
            height, width = int(obs.shape[1]), int(obs.shape[2])
        else:
            height, width = 300, 400
        if rgb and obs is None:
            raise ImportFailure(f"{path}: --rgb needs the `observation` dataset, which this file lacks: drop --rgb")

        def class_of(ty):
            """Our class of an object type (through ALIASES), or None for a type that is dropped."""
            c = ours.get(ty)
            return ours.get(ALIASES.get(ty, ""), None) if c is None else c

        # Boxes and visibility.
        instances = {}
        counts = TypeCounts()
        det_offsets, vis_offsets = [0], [0]
        d_class, d_inst, d_box, d_pix, d_dist, visible = [], [], [], [], [], []
        visible_without_box = 0
        for i in range(n):
            row = boxes[i]
            if not isinstance(row, dict):
                raise ImportFailure(f"{path}: `bbox` row {i} is not a JSON object {{\"Type|x|y|z\": [x1, y1, x2, y2]}}")
            vis_ids, vis_classes = set(), set()
            if visibility is not None:
                entries = visibility[i]
                if not isinstance(entries, list):
                    raise ImportFailure(f"{path}: `object_visibility` row {i} is not a JSON list")
                for e in entries:
                    if isinstance(e, str):
                        vis_ids.add(e)
                        c = class_of(e.split("|")[0])
                    else:
                        c = class_of(ref_name.get(int(e), ""))
                    if c is not None:
                        vis_classes.add(c)
                    else:
                        counts.dropped_visible += 1
            seen = set()
            dropped_here = set()
            for obj, b in row.items():
                ty = obj.split("|")[0]
                c = class_of(ty)
                if c is None:
                    counts.dropped.setdefault(ty, [0, 0])[0] += 1
                    dropped_here.add(ty)
                    continue
                if ty not in ours:
                    counts.mapped[ty] = counts.mapped.get(ty, 0) + 1
                if not (isinstance(b, list) and len(b) == 4):
                    raise ImportFailure(f"{path}: `bbox` row {i} object {obj}: expected [x1, y1, x2, y2], got {b!r}")
                x1, x2 = (int(np.clip(round(float(v)), 0, width)) for v in (b[0], b[2]))
                y1, y2 = (int(np.clip(round(float(v)), 0, height)) for v in (b[1], b[3]))
                x1, x2 = min(x1, x2), max(x1, x2)
                y1, y2 = min(y1, y2), max(y1, y2)
                inst = instances.setdefault(obj, len(instances))
                is_vis = visibility is None or obj in vis_ids or c in vis_classes
                d_class.append(c)
                d_inst.append(inst)
                d_box.append((x1, y1, x2, y2))
                d_pix.append((x2 - x1) * (y2 - y1))
                d_dist.append(0.0 if is_vis else FAR)
                if is_vis:
                    seen.add(c)
            for ty in dropped_here:
                counts.dropped[ty][1] += 1
            visible_without_box += len(vis_classes - {d_class[k] for k in range(det_offsets[-1], len(d_class))})
            visible.extend(sorted(seen))
            det_offsets.append(len(d_class))
            vis_offsets.append(len(visible))
        if len(instances) > 65535:
            raise ImportFailure(f"{path}: more than 65535 object instances; omt stores instance ids as u16")
        if counts.mapped or counts.dropped:
            warn(path, "object types outside the 147-name vocabulary: " + counts.describe())
        if unknown_names:
            warn(path, f"names in object_ids outside the vocabulary (their word vectors unused): {', '.join(unknown_names)}")
        if visible_without_box:
            warn(path, f"{visible_without_box} (state, visible object) pairs have no box and cannot count as visible")

        # Goal distances: recomputed by BFS (the file's shortest_path_distance is often all ones).
        vis_set = [set(visible[vis_offsets[i]:vis_offsets[i + 1]]) for i in range(n)]
        targets, absent, rows = [], [], []
        for name in targets_of[room_type]:
            goal = np.array([ours[name] in s for s in vis_set])
            if goal.any():
                targets.append(name)
                rows.append(goal_distances(transitions, goal))
            else:
                absent.append(name)

        d = len(d_class)
        tensors = {
            "features": features,
            "states": states,
            "transitions": np.ascontiguousarray(transitions),
            "det_offsets": np.array(det_offsets, dtype=np.int32),
            "det_class": np.array(d_class, dtype=np.uint16).reshape(d),
            "det_instance": np.array(d_inst, dtype=np.uint16).reshape(d),
            "det_bbox": np.array(d_box, dtype=np.uint16).reshape(d, 4),
            "det_pixels": np.array(d_pix, dtype=np.uint32).reshape(d),
            "det_distance": np.array(d_dist, dtype=np.float32).reshape(d),
            "visible_offsets": np.array(vis_offsets, dtype=np.int32),
            "visible_objects": np.array(visible, dtype=np.uint16).reshape(len(visible)),
            "goal_distance": np.array(rows, dtype=np.int32).reshape(len(rows), n),
            "object_vector": object_vector,
        }
        if rgb:
            tensors["rgb"] = np.ascontiguousarray(np.asarray(obs[()], dtype=np.uint8))

    meta = {
        "key": {
            "format": fmt,
            "generator": GENERATOR,
            "scene_seed": 0,
            "render": {"width": width, "height": height, **RENDER_DEFAULTS},
            "visibility_distance": VISIBILITY_DISTANCE,
            "encoder": ENCODER,
            "feature_dim": int(fdim),
            "precision": "f32" if f32 else "f16",
            "rgb": bool(rgb),
        },
        "scene": scene,
        "room_type": room_type,
        "num_states": int(n),
        "targets": targets,
        "absent_targets": absent,
        "object_names": list(names),
    }
    data = save(tensors, metadata={"omt": json.dumps(meta)})
    out = out_dir / f"{scene}.safetensors"
    tmp = out_dir / f".{out.name}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out, n, d, targets, absent, len(data), origin, counts


def inputs(paths):
    files = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix in (".hdf5", ".h5"))
            if not found:
                raise ImportFailure(f"{p}: no .hdf5 or .h5 files in this folder: pass the create_dataset.py output folder")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise ImportFailure(f"{p}: no such file or folder: pass create_dataset.py's HDF5 files")
    return files


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("inputs", nargs="+", help="create_dataset.py HDF5 files (FloorPlanN.hdf5) or folders of them")
    ap.add_argument("--out", required=True, type=Path, help="folder for the <scene>.safetensors files")
    ap.add_argument("--f32", action="store_true", help="store features in f32 (default f16)")
    ap.add_argument("--rgb", action="store_true", help="store the `observation` views")
    ap.add_argument(
        "--view",
        type=int,
        default=0,
        metavar="K",
        help="which feature of `resnet_feature` [N, K, 2048] to keep per state (default 0; create_dataset.py writes K = 1)",
    )
    args = ap.parse_args(argv)
    if args.view < 0:
        ap.error("--view must be >= 0")
    try:
        import h5py  # noqa: F401
    except ImportError:
        print("import_ai2thor: error: h5py is not installed: run deploy/setup.sh (or .venv/bin/python -m pip install h5py)", file=sys.stderr)
        return 2
    try:
        names, targets_of = read_vocabulary()
        check_aliases(names, targets_of)
        fmt = read_format_version()
        files = inputs(args.inputs)
        args.out.mkdir(parents=True, exist_ok=True)
    except ImportFailure as e:
        print(f"import_ai2thor: error: {e}", file=sys.stderr)
        return 1
    failed = 0
    counts = TypeCounts()
    for k, path in enumerate(files, 1):
        start = time.time()
        print(f"[{k}/{len(files)}] {path} ...", file=sys.stderr, flush=True)
        try:
            out, n, d, targets, absent, size, origin, room_counts = import_file(
                path, args.out, names, targets_of, fmt, args.f32, args.rgb, args.view
            )
        except ImportFailure as e:
            print(f"import_ai2thor: error: {e}", file=sys.stderr)
            failed += 1
            continue
        counts.add(room_counts)
        print(
            f"[{k}/{len(files)}] {path.name}: {n} states on the {GRID_METRES} m lattice with origin "
            f"x {origin[0]:.2f} m, z {origin[1]:.2f} m, {d} boxes, targets {', '.join(targets) or 'none'}"
            + (f" (absent: {', '.join(absent)})" if absent else "")
            + f" -> {out} ({size / 1e6:.1f} MB, {time.time() - start:.1f} s)",
            file=sys.stderr,
            flush=True,
        )
    if counts.mapped or counts.dropped:
        print(f"import_ai2thor: object types outside the vocabulary, all files: {counts.describe()}", file=sys.stderr)
    if failed:
        print(f"import_ai2thor: {failed} of {len(files)} files failed", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
