//! Real AI2-THOR data in the reference `create_dataset.py` layout imports into omt's format: a
//! small HDF5 file written by h5py (`fixtures/ai2thor/make_fixture.py`, whose docstring gives the
//! room) goes through `deploy/import_ai2thor.py`, and the result loads and steps. Files as newer
//! AI2-THOR builds make them (`resnet_feature` [N, K, 2048], positions on a
//! shifted 0.5 m lattice, object types outside the 147 names) import without merged states, with the
//! chosen view and the stated type mapping; `fixtures/ai2thor/check_lattice.py` checks the lattice fit
//! on many origins. Needs the virtual environment that `deploy/setup.sh` makes (h5py, numpy,
//! safetensors).

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use omt_common::action::Action;
use omt_common::objects::object_id;
use omt_common::wire::StoredPrecision;
use omt_sim::dataset::Dataset;
use omt_sim::dataset::{room_path, RoomData, FORMAT_VERSION};
use omt_sim::offline::OfflineEnv;
use omt_sim::rng::Rng;
use omt_sim::task::TaskConfig;
use omt_sim::world::AgentState;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::Arc;

const SCENE: &str = "FloorPlan401";

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(p.exists(), "{} is missing: run deploy/setup.sh first (it installs h5py)", p.display());
    p
}

fn run(args: &[&str]) -> Output {
    let out = Command::new(python()).args(args).current_dir(repo()).output().unwrap();
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    out
}

/// Writes the fixture `variant` as `<dir>/in/<name>` and imports it into `<dir>/out` with `flags`.
fn import(dir: &Path, variant: &str, name: &str, flags: &[&str]) -> Output {
    let input = dir.join("in");
    std::fs::create_dir_all(&input).unwrap();
    let file = input.join(name);
    let script = repo().join("sim/tests/fixtures/ai2thor/make_fixture.py");
    let made = run(&[script.to_str().unwrap(), file.to_str().unwrap(), variant]);
    assert!(made.status.success(), "fixture script failed");
    let out = dir.join("out");
    let tool = repo().join("deploy/import_ai2thor.py");
    let mut args = vec![tool.to_str().unwrap(), file.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(flags);
    run(&args)
}

fn state(i: usize) -> (usize, usize, usize) {
    (i / 12, (i % 12) / 3, i % 3)
}

#[test]
fn a_create_dataset_file_imports_loads_and_steps() {
    let dir = tempfile::tempdir().unwrap();
    let out = import(dir.path(), "new", "FloorPlan401.hdf5", &["--rgb"]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("Widget"), "unknown types are reported: {stderr}");
    let path = room_path(&dir.path().join("out"), SCENE);
    let room = RoomData::load(&path, None).unwrap();

    let key = &room.meta.key;
    assert_eq!(key.format, FORMAT_VERSION);
    assert_eq!(
        (key.generator.as_str(), key.feature_dim, key.precision),
        ("ai2thor-import", 2048, StoredPrecision::F16)
    );
    assert_eq!((key.render.width, key.render.height, key.visibility_distance), (400, 300, 1.5));
    assert_eq!(room.num_states(), 24);
    assert_eq!(room.meta.targets, vec!["Sink".to_string()]);
    assert_eq!(room.meta.absent_targets, vec!["ToiletPaper", "SoapBottle", "LightSwitch"]);

    // States: x = -1.0 m is one column; z = 2.0 and 2.5 m are rows 0 and 1; yaw 90 is heading 2;
    // horizon 330 (= -30) is index 0.
    for i in 0..24 {
        let (p, r, h) = state(i);
        let want = AgentState { x: 0, z: p as i32, heading: 2 * r as u8, horizon: h as u8 };
        assert_eq!(room.states[i], want, "state {i}");
        // Features (4 i + j % 4) / 4 are exact in f16.
        let f = room.feature(i);
        assert!(f.iter().enumerate().all(|(j, &v)| v == (4 * i + j % 4) as f32 / 4.0), "feature {i}");
        assert_eq!(room.rgb(i).unwrap()[..3], [i as u8; 3]);
    }
    // Transitions are the graph: from p0 yaw 0, MoveAhead reaches p1; the side steps are blocked.
    assert_eq!(room.transitions[0], [12, 3, 9, -1, -1, 1, -1, -1]);
    assert_eq!(room.transitions[19][0], 7, "MoveAhead from p1 yaw 180");
    assert_eq!(room.transitions[13][3], 1, "MoveBack from p1 yaw 0");

    // Boxes: unknown types skipped, boxes clamped to the image, pixels = box area; visibility is the
    // reference's list (the Sink boxed at p0 is too far).
    let sink = object_id("Sink").unwrap();
    let toilet = object_id("Toilet").unwrap();
    assert!(room.detections(4).is_empty(), "the Widget box is dropped");
    let t = room.detections(16)[0];
    assert_eq!((t.class, t.bbox, t.pixels), (toilet, [350, 250, 400, 300], 2500));
    assert_eq!(room.detections(13)[0].pixels, 200 * 140);
    assert_eq!(room.visible(13), &[sink]);
    assert_eq!(room.visible(12), &[] as &[u16], "boxed at horizon -30 but not listed as visible");
    assert_eq!(room.visible(0), &[] as &[u16]);
    assert_eq!(room.visible(11), &[] as &[u16], "ToiletPaper is boxed, never visible");
    assert_eq!(room.visible(15), &[toilet], "listed by object id string");
    assert_eq!(room.visible(16), &[toilet], "listed by class id");

    // Goal distances by BFS (the file's all-ones shortest_path_distance is ignored).
    let d = room.goal_row(sink).unwrap();
    let hand = [(13, 0), (14, 0), (12, 1), (1, 1), (2, 1), (16, 1), (0, 2), (19, 2), (7, 3), (6, 4)];
    for (i, want) in hand {
        assert_eq!(d[i], want, "goal distance of state {i}");
    }
    assert!(d.iter().all(|&x| x >= 0), "every state reaches the Sink");

    // An environment on the imported room: two moves to a visible state, then Done succeeds.
    let data = Dataset::open(&dir.path().join("out"), &[SCENE.to_string()], None).unwrap();
    assert_eq!(data.feature_dim(), 2048);
    assert_eq!(data.tasks(), vec![(0, sink)]);
    let room = data.rooms[0].clone();
    let mut env = OfflineEnv::new(TaskConfig::default(), false);
    let mut rng = Rng::new(1);
    assert_eq!(env.reset(Arc::clone(&room), sink, Some(0), &mut rng).unwrap().steps_to_goal, 2);
    let s = env.step(Action::MoveAhead).unwrap();
    assert_eq!((s.state, s.steps_to_goal, s.terminated), (12, 1, false));
    assert!(s.reward > 0.0, "the Sink box grew: {}", s.reward);
    let s = env.step(Action::LookDown).unwrap();
    assert_eq!((s.state, s.steps_to_goal), (13, 0));
    // The grid holds the Sink's self-similarity (unit word vectors) at its box centre (200, 220).
    let g = env.grid();
    assert!((g[11][7] - 1.0).abs() < 1e-5, "{}", g[11][7]);
    let done = env.step(Action::Done).unwrap();
    assert!(done.terminated && done.success);
    assert_eq!(done.reward, TaskConfig::default().success_reward);

    // Done where the Sink is boxed but not visible fails.
    env.reset(room, sink, Some(12), &mut rng).unwrap();
    let done = env.step(Action::Done).unwrap();
    assert!(done.terminated && !done.success);
}

/// A file as create_dataset.py writes it with a newer AI2-THOR build (features
/// [N, 1, 2048], positions on a lattice shifted by a quarter cell with float noise, and object types
/// outside the vocabulary) gives the same room as the `new` layout, and says what it mapped and dropped.
#[test]
fn a_newer_ai2thor_file_keeps_its_cells_and_maps_or_counts_new_types() {
    let dir = tempfile::tempdir().unwrap();
    let out = import(dir.path(), "thor", "FloorPlan401.hdf5", &[]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("repeat another's") && !stderr.contains("off the"),
        "no merged or off-lattice states: {stderr}"
    );
    assert!(stderr.contains("origin x 0.25 m, z 0.25 m"), "the lattice origin is reported: {stderr}");
    for report in [
        "CoffeeTable -> TableTop (1 box)",
        "DiningTable -> TableTop (2 boxes)",
        "SideTable -> TableTop (1 box)",
        "TVStand -> Shelf (1 box)",
        "dropped (3 boxes of 2 types outside the 147 names, and 1 visibility entries)",
        "Desktop (2 boxes in 2 states)",
        "Widget (1 box in 1 state)",
    ] {
        assert!(stderr.contains(report), "{report:?} is reported: {stderr}");
    }
    let room = RoomData::load(&room_path(&dir.path().join("out"), SCENE), None).unwrap();
    assert_eq!(room.num_states(), 24);
    let mut cells = std::collections::HashSet::new();
    for i in 0..24 {
        let (p, r, h) = state(i);
        let want = AgentState { x: 0, z: p as i32, heading: 2 * r as u8, horizon: h as u8 };
        assert_eq!(room.states[i], want, "state {i}");
        assert!(cells.insert(room.states[i]), "state {i} shares a cell");
        let f = room.feature(i);
        assert!(f.iter().enumerate().all(|(j, &v)| v == (4 * i + j % 4) as f32 / 4.0), "feature {i}");
    }
    // Mapped types become their vocabulary class; dropped ones leave no box.
    let table = object_id("TableTop").unwrap();
    let shelf = object_id("Shelf").unwrap();
    let boxes = |i: usize| room.detections(i).iter().map(|d| (d.class, d.bbox)).collect::<Vec<_>>();
    assert_eq!(
        boxes(4),
        vec![(table, [20, 100, 220, 300])],
        "DiningTable kept as TableTop; Widget, Desktop dropped"
    );
    assert_eq!(boxes(5), vec![(table, [20, 150, 220, 300])]);
    assert_eq!(boxes(7), vec![(table, [100, 200, 300, 300])], "CoffeeTable");
    assert_eq!(boxes(10), vec![(table, [0, 180, 60, 260])], "SideTable");
    assert_eq!(boxes(19), vec![(shelf, [150, 160, 250, 240])], "TVStand");
    assert!(boxes(20).is_empty(), "a Desktop is not a Laptop");
    assert_eq!(room.visible(4), &[] as &[u16], "the listed Desktop is dropped, the table is not listed");
    // The room's task is the `new` layout's.
    assert_eq!(room.meta.targets, vec!["Sink".to_string()]);
    assert_eq!(room.visible(13), &[object_id("Sink").unwrap()]);
    let d = room.goal_row(object_id("Sink").unwrap()).unwrap();
    assert_eq!((d[13], d[12], d[0], d[6]), (0, 1, 2, 4));
}

/// K features per state; one view is kept (`--view`, default 0), the others are
/// dropped with a warning, and a view that is not in the file is refused by name.
#[test]
fn of_k_views_per_state_the_chosen_one_is_kept() {
    for (flags, add) in [(&[][..], 0.0), (&["--view", "2"][..], 200.0)] {
        let dir = tempfile::tempdir().unwrap();
        let out = import(dir.path(), "thor3", "FloorPlan401.hdf5", flags);
        assert!(out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        let view = if add == 0.0 { 0 } else { 2 };
        assert!(
            stderr.contains(&format!("3 views per state; omt keeps view {view} and drops the other 2")),
            "{stderr}"
        );
        let room = RoomData::load(&room_path(&dir.path().join("out"), SCENE), None).unwrap();
        assert_eq!(room.feature_dim(), 2048);
        for i in [0, 7, 23] {
            let f = room.feature(i);
            assert!(
                f.iter().enumerate().all(|(j, &v)| v == (4 * i + j % 4) as f32 / 4.0 + add),
                "feature {i}"
            );
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let out = import(dir.path(), "thor3", "FloorPlan401.hdf5", &["--view", "3"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("--view 3, but `resnet_feature` has 3 views per state (0..2)"));
    assert!(!room_path(&dir.path().join("out"), SCENE).exists());
}

/// The lattice origin is found from the data on many origins, with holes and float
/// noise, and plain rounding would have failed these checks (the script says how).
#[test]
fn positions_on_shifted_lattices_keep_their_own_cells() {
    let script = repo().join("sim/tests/fixtures/ai2thor/check_lattice.py");
    let out = run(&[script.to_str().unwrap()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn the_older_layout_and_f32_import_and_say_what_they_assume() {
    let dir = tempfile::tempdir().unwrap();
    let out = import(dir.path(), "old", "FloorPlan401.h5", &["--f32"]);
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("NO `object_visibility`") && stderr.contains("6 columns"), "{stderr}");
    let room = RoomData::load(&room_path(&dir.path().join("out"), SCENE), None).unwrap();
    assert_eq!(room.meta.key.precision, StoredPrecision::F32);
    assert!(!room.meta.key.rgb);
    // rotation [N] is the yaw, and location is (x, z, horizon).
    assert_eq!(room.states[16], AgentState { x: 0, z: 1, heading: 2, horizon: 1 });
    assert_eq!(room.transitions[0][6..], [-1, -1], "MoveRight and MoveLeft padded as blocked");
    // Without visibility lists every boxed object counts as visible: the far Sink and the ToiletPaper.
    assert_eq!(room.meta.targets, vec!["Sink".to_string(), "ToiletPaper".to_string()]);
    assert_eq!(room.visible(0), &[object_id("Sink").unwrap()]);
    assert_eq!(room.goal_row(object_id("ToiletPaper").unwrap()).unwrap()[11], 0);
    assert_eq!(room.feature(3)[1], 13.0 / 4.0);
}

#[test]
fn a_file_without_graph_or_with_a_foreign_name_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let out = import(dir.path(), "nograph", "FloorPlan401.hdf5", &[]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("FloorPlan401.hdf5")
            && stderr.contains("`graph` is missing")
            && stderr.contains("create_dataset.py"),
        "{stderr}"
    );
    assert!(!room_path(&dir.path().join("out"), SCENE).exists(), "nothing is written for a bad file");
    let out = import(dir.path(), "new", "room.hdf5", &[]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("must be an iTHOR scene"));
}
