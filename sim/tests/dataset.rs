//! A built room gives exactly what the live simulator gives for the same states, builds are
//! incremental, and damaged files are rebuilt. Needs the EfficientNet-Lite0 weights that
//! `deploy/setup.sh` converts (the test command runs it first).

use omt_common::action::Action;
use omt_common::objects::object_id;
use omt_common::wire::StoredPrecision;
use omt_sim::builder::{build, BuildOptions};
use omt_sim::dataset::Dataset;
use omt_sim::dataset::{room_path, RoomData};
use omt_sim::encoder::{Encoder, EncoderConfig, RgbImage};
use omt_sim::env::{SimEnv, SimEnvConfig};
use omt_sim::offline::{OfflineEnv, VecEnv};
use omt_sim::render::RenderConfig;
use omt_sim::rng::Rng;
use omt_sim::task::TaskConfig;
use std::path::Path;
use std::sync::Arc;

const SCENE: &str = "FloorPlan401";

fn small_render() -> RenderConfig {
    RenderConfig { width: 96, height: 72, ..RenderConfig::default() }
}

fn options(out: &Path) -> BuildOptions {
    BuildOptions {
        out: out.to_path_buf(),
        render: small_render(),
        encoder: EncoderConfig { input_size: Some([64, 48]), ..EncoderConfig::default() },
        progress: false,
        ..BuildOptions::default()
    }
}

#[test]
fn a_built_room_steps_like_the_live_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path());
    let report = build(&opts, &[SCENE.to_string()]).unwrap();
    assert_eq!(report.built.len(), 1);
    let data = Arc::new(Dataset::open(dir.path(), &[SCENE.to_string()], None).unwrap());
    let room = data.rooms[0].clone();
    assert_eq!(room.feature_dim(), 1280);
    assert!(!room.meta.targets.is_empty());

    // With the progress reward on, both pay it from their own goal distances.
    let task = TaskConfig { progress_reward: 0.05, ..TaskConfig::default() };
    let cfg = SimEnvConfig { render: small_render(), task: task.clone(), ..SimEnvConfig::default() };
    let mut live = SimEnv::new(cfg, 7).unwrap();
    let mut offline = OfflineEnv::new(task, false);
    let mut paid_progress = 0;
    let encoder = Encoder::load(&opts.encoder).unwrap();
    let mut rng = Rng::new(11);
    let mut compared_features = 0;
    let mut compared_steps = 0;
    for episode in 0..24 {
        let target_name = &room.meta.targets[episode % room.meta.targets.len()];
        let target = object_id(target_name).unwrap();
        let dist = room.goal_row(target).unwrap();
        let starts: Vec<usize> = (0..dist.len()).filter(|&i| dist[i] > 0).collect();
        let start = starts[rng.index(starts.len())];
        let (obs, info) = live.reset(SCENE, target_name, Some(room.states[start])).unwrap();
        let first = offline.reset(room.clone(), target, Some(start), &mut rng).unwrap();
        assert_eq!(info.steps_to_goal, first.steps_to_goal);
        assert_eq!(obs.grid, offline.grid(), "grid at the start of episode {episode}");
        assert_eq!(obs.detections, room.detections(start), "boxes of state {start}");
        assert_eq!(&obs.target_vector[..], offline.target_vector());
        if episode < 4 {
            // The stored feature is the encoder's output for the live view, up to f16 rounding.
            let image = RgbImage::new(obs.view.width, obs.view.height, &obs.view.rgb).unwrap();
            let want = Vec::<f32>::try_from(encoder.encode_batch(&[image]).unwrap().flatten(0, -1)).unwrap();
            let mut have = vec![0.0; room.feature_dim()];
            offline.feature_into(&mut have);
            let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
            let err = want.iter().zip(&have).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
            assert!(err < 2e-3, "stored feature differs by {err} (relative)");
            compared_features += 1;
        }
        let mut d = first.steps_to_goal as i32;
        for _ in 0..40 {
            // Mostly moves, sometimes Done, as a policy would.
            let a = if rng.chance(0.05) { Action::Done } else { Action::ALL[rng.index(8)] };
            let l = live.step(a).unwrap();
            let o = offline.step(a).unwrap();
            let progress = d - o.steps_to_goal as i32;
            d = o.steps_to_goal as i32;
            if progress != 0 && (o.reward - (-0.01 + 0.05 * progress as f32)).abs() < 1e-6 {
                paid_progress += 1;
            }
            assert_eq!(room.states[o.state], l.info.state, "state after {a:?}");
            assert_eq!(
                (l.reward, l.terminated, l.truncated, l.info.success, l.info.steps_to_goal),
                (o.reward, o.terminated, o.truncated, o.success, o.steps_to_goal),
                "outcome of {a:?}"
            );
            assert_eq!(l.observation.grid, offline.grid());
            compared_steps += 1;
            if o.terminated || o.truncated {
                break;
            }
        }
    }
    assert_eq!(compared_features, 4);
    assert!(paid_progress > 20, "steps that changed the goal distance paid 0.05 per action: {paid_progress}");
    assert!(compared_steps > 200, "{compared_steps}");

    // The vectorised form: K environments, each reset at its episode's end.
    let tasks = data.tasks();
    let mut vec = VecEnv::new(data.clone(), tasks, 3, TaskConfig::default(), false, 5).unwrap();
    let mut ended = 0;
    for _ in 0..300 {
        let steps = vec.step(&[Action::Done, Action::MoveAhead, Action::RotateLeft]).unwrap();
        assert!(steps[0].ended.is_some(), "Done ends the episode");
        let end = steps[0].ended.as_ref().unwrap();
        assert_eq!(end.length, 1);
        assert!(end.success == (end.spl > 0.0));
        ended += steps.iter().filter(|s| s.ended.is_some()).count();
    }
    assert!(ended >= 300 + 2, "env 1 and 2 hit the 200-step cap: {ended}");
}

#[test]
fn workers_and_batches_share_out_the_states_and_their_times_are_reported() {
    // Two workers taking batches of 3 in turn against one worker with batches of 8: every state's
    // boxes and feature land in its own row either way.
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let scenes = [SCENE.to_string()];
    let one = BuildOptions { workers: 1, batch: 8, ..options(a.path()) };
    let two = BuildOptions { workers: 2, batch: 3, ..options(b.path()) };
    let (r1, r2) = (build(&one, &scenes).unwrap(), build(&two, &scenes).unwrap());
    let (x, y) = (
        RoomData::load(&room_path(a.path(), SCENE), None).unwrap(),
        RoomData::load(&room_path(b.path(), SCENE), None).unwrap(),
    );
    let n = x.meta.num_states;
    assert_eq!(y.meta.num_states, n);
    let (mut fx, mut fy) = (vec![0f32; x.feature_dim()], vec![0f32; y.feature_dim()]);
    for i in 0..n {
        assert_eq!(x.detections(i), y.detections(i), "state {i}");
        x.feature_into(i, &mut fx);
        y.feature_into(i, &mut fy);
        let scale = fx.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        let diff = fx.iter().zip(&fy).fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        // f16 storage: one half-ulp step apart at most (batch sizes change the rounding only).
        assert!(diff <= scale * 2e-3, "state {i}: {diff} of {scale}");
    }
    for r in [&r1, &r2] {
        let s = &r.stages;
        assert_eq!(s.views, n);
        assert!(s.render > 0.0 && s.encode > 0.0 && s.wall > 0.0, "{s:?}");
        assert!([s.boxes, s.goals, s.write, s.setup].iter().all(|t| *t >= 0.0), "{s:?}");
        assert!(s.summary().starts_with("ms per view: render "), "{}", s.summary());
    }
}

#[test]
fn builds_are_incremental_and_damaged_or_stale_files_are_rebuilt() {
    let dir = tempfile::tempdir().unwrap();
    let opts = options(dir.path());
    let scenes = [SCENE.to_string()];
    assert_eq!(build(&opts, &scenes).unwrap().built.len(), 1);
    let again = build(&opts, &scenes).unwrap();
    assert_eq!((again.built.len(), again.skipped.len()), (0, 1));

    // A truncated file is rebuilt, not skipped.
    let path = room_path(dir.path(), SCENE);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let fixed = build(&opts, &scenes).unwrap();
    assert_eq!(fixed.built.len(), 1);
    assert!(fixed.replaced[0].1.contains("not a valid"), "{:?}", fixed.replaced);
    RoomData::load(&path, None).unwrap();

    // Another configuration (f32 features) makes the file stale.
    let f32 = BuildOptions { precision: StoredPrecision::F32, ..options(dir.path()) };
    let redo = build(&f32, &scenes).unwrap();
    assert_eq!(redo.built.len(), 1);
    assert!(redo.replaced[0].1.contains("precision"), "{:?}", redo.replaced);
    // No temporary files are left.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

    // A missing room names the fix.
    let err = Dataset::open(dir.path(), &["FloorPlan402".to_string()], None).unwrap_err().to_string();
    assert!(err.contains("FloorPlan402") && err.contains("omt-sim build"), "{err}");
}
