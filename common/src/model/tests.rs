//! Tests of the model interface: every kind acts and learns; the learner recomputes what the actor
//! computed; caching equals re-embedding; empty slots change nothing; ablations lack their parts;
//! weights round-trip with stable names and clear errors.

use super::window::{Widths, WindowPlan};
use super::*;
use crate::objects::NUM_OBJECTS;
use crate::testing::{deterministic_weights, uniform};

const F: i64 = 16;

fn config(kind: ModelKind, memory: usize) -> ModelConfig {
    ModelConfig { kind, memory, ..Default::default() }
}

fn graph() -> SceneGraph {
    let vectors: Vec<f32> = (0..NUM_OBJECTS * 300).map(|i| ((i as f32) * 0.37).sin() * 0.05).collect();
    SceneGraph::from_relations(&[(13, 27), (16, 27), (45, 77)], &vectors).unwrap()
}

/// A fresh model whose weights depend on `seed` alone (see [`crate::testing`]).
fn model(kind: ModelKind, memory: usize, seed: i64) -> Model {
    let m = Model::with_graph(&config(kind, memory), F, Device::Cpu, &graph()).unwrap();
    deterministic_weights(&m, seed as u64);
    m
}

/// Unit-variance values of `shape` (uniform, scaled): a deterministic stand-in for `randn`.
fn spread(shape: &[i64], seed: u64) -> Tensor {
    (uniform(shape, seed) * 2.0 - 1.0) * 3f64.sqrt()
}

/// A recorded stream of `steps` observations for `envs` environments.
struct Stream {
    features: Tensor,
    grids: Tensor,
    targets: Tensor,
    starts: Vec<Vec<bool>>,
}

fn stream(envs: i64, steps: i64, restarts: &[(usize, usize)], seed: i64) -> Stream {
    let seed = seed as u64 * 3;
    let features = spread(&[steps, envs, F], seed);
    let grids = uniform(&[steps, envs, 16, 16], seed + 1);
    let targets = spread(&[steps, envs, 300], seed + 2);
    let targets = &targets / targets.norm_scalaropt_dim(2, [2], true);
    let mut starts = vec![vec![false; envs as usize]; steps as usize];
    starts[0] = vec![true; envs as usize];
    for &(step, env) in restarts {
        starts[step][env] = true;
    }
    Stream { features, grids, targets, starts }
}

fn act(m: &Model, state: &mut ActorState, s: &Stream, j: i64, options: ActOptions) -> ActOutput {
    let obs = Observations {
        features: &s.features.get(j),
        grids: &s.grids.get(j),
        targets: &s.targets.get(j),
        episode_start: &s.starts[j as usize],
        dropout_keys: None,
    };
    m.act(state, &obs, options).unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}

/// The learner's batch for rollout steps `first..first + n` (+ bootstrap) of every environment
/// of `s`, with the model's context before them (zero-padded before the stream's start).
fn batch(m: &Model, s: &Stream, first: i64, n: i64, lstm_state: Option<(Tensor, Tensor)>) -> RolloutBatch {
    let c = m.context_len() as i64;
    let envs = s.features.size()[1];
    let len = c + n + 1;
    let pick = |x: &Tensor| {
        let rows: Vec<Tensor> = (first - c..first + n + 1)
            .map(|j| if j < 0 { x.get(0).zeros_like() } else { x.get(j) })
            .collect();
        Tensor::stack(&rows, 1)
    };
    let mut episode_start = Vec::new();
    for env in 0..envs as usize {
        for j in first - c..first + n + 1 {
            episode_start.push(j >= 0 && s.starts[j as usize][env]);
        }
    }
    let batch = RolloutBatch {
        features: pick(&s.features),
        grids: pick(&s.grids),
        targets: pick(&s.targets),
        episode_start,
        context: c as usize,
        lstm_state,
        lengths: None,
        dropout_keys: None,
    };
    assert_eq!(batch.features.size(), vec![envs, len, F]);
    batch
}

#[test]
fn every_kind_acts_and_learns_with_the_right_shapes() {
    for kind in ModelKind::ALL {
        let m = model(kind, 4, 1);
        let s = stream(3, 6, &[(3, 1)], 2);
        let mut state = m.new_actor_state(3).unwrap();
        for j in 0..6 {
            let out = act(&m, &mut state, &s, j, ActOptions { dropout: true, attention: true });
            assert_eq!(out.logits.size(), vec![3, 9], "{kind}");
            assert_eq!(out.values.size(), vec![3], "{kind}");
            assert_eq!(out.attention.map(|a| a.size()), m.has_attention().then(|| vec![3, 4]), "{kind}");
        }
        let lstm = state.lstm_state();
        let out = m.learn_forward(&batch(&m, &s, 1, 3, lstm), true).unwrap();
        assert_eq!(out.logits.size(), vec![3, 3, 9], "{kind}");
        assert_eq!(out.values.size(), vec![3, 4], "{kind}");
        if kind != ModelKind::Random {
            (out.logits.sum(Kind::Float) + out.values.sum(Kind::Float)).backward();
            let grads = m.var_store().trainable_variables().iter().filter(|v| v.grad().defined()).count();
            assert_eq!(
                grads,
                m.var_store().trainable_variables().len(),
                "{kind}: every parameter gets a gradient"
            );
        } else {
            assert!(m.var_store().variables().is_empty());
            assert_eq!(max_diff(&out.logits, &out.logits.zeros_like()), 0.0);
        }
    }
}

#[test]
fn the_learner_recomputes_what_the_actor_computed() {
    let kinds = [
        ModelKind::Omt,
        ModelKind::Baseline,
        ModelKind::BaselineLstm,
        ModelKind::OmtNoObjectMemory,
        ModelKind::OmtNoSceneMemory,
        ModelKind::OmtNoScene,
        ModelKind::OmtNoTemporalEncoding,
        ModelKind::OmtNoTransformer,
        ModelKind::Sp,
    ];
    for kind in kinds {
        let m = model(kind, 4, 3);
        // Env 0 restarts inside the rollout, env 1 fills and wraps its memory.
        let s = stream(2, 12, &[(7, 0)], 4);
        let (first, n) = (5, 4);
        let mut state = m.new_actor_state(2).unwrap();
        let mut logits = Vec::new();
        let mut values = Vec::new();
        let mut lstm = None;
        for j in 0..=first + n {
            if j == first {
                lstm = state.lstm_state();
            }
            let out = act(&m, &mut state, &s, j, ActOptions::default());
            logits.push(out.logits);
            values.push(out.values);
        }
        let learned = m.learn_forward(&batch(&m, &s, first, n, lstm), false).unwrap();
        for i in 0..n {
            let actor = &logits[(first + i) as usize];
            let d = max_diff(&learned.logits.select(1, i), actor);
            assert!(d < 1e-5, "{kind}: step {i} logits differ by {d:e}");
        }
        for i in 0..=n {
            let d = max_diff(&learned.values.select(1, i), &values[(first + i) as usize]);
            assert!(d < 1e-5, "{kind}: step {i} values differ by {d:e}");
        }
    }
}

#[test]
fn cached_slot_embeddings_equal_re_embedding_every_slot() {
    for kind in [ModelKind::Omt, ModelKind::OmtNoTemporalEncoding, ModelKind::OmtNoSceneMemory] {
        let m = model(kind, 4, 5);
        let s = stream(2, 10, &[(6, 1)], 6);
        let mut cached = m.new_actor_state(2).unwrap();
        let mut naive = m.new_actor_state(2).unwrap();
        for j in 0..10 {
            let a = act(&m, &mut cached, &s, j, ActOptions::default());
            naive.invalidate();
            let b = act(&m, &mut naive, &s, j, ActOptions::default());
            assert_eq!(max_diff(&a.logits, &b.logits), 0.0, "{kind} step {j}");
            assert_eq!(max_diff(&a.values, &b.values), 0.0, "{kind} step {j}");
        }
    }
}

#[test]
fn new_weights_invalidate_the_cache() {
    let mut m = model(ModelKind::Omt, 4, 7);
    let other = model(ModelKind::Omt, 4, 8).export_weights().unwrap();
    let s = stream(1, 6, &[], 9);
    let mut state = m.new_actor_state(1).unwrap();
    for j in 0..5 {
        act(&m, &mut state, &s, j, ActOptions::default());
    }
    m.load_weights(&other).unwrap();
    let after = act(&m, &mut state, &s, 5, ActOptions::default());
    let mut fresh = m.new_actor_state(1).unwrap();
    let mut expected = None;
    for j in 0..6 {
        expected = Some(act(&m, &mut fresh, &s, j, ActOptions::default()));
    }
    let expected = expected.unwrap();
    assert_eq!(max_diff(&after.logits, &expected.logits), 0.0);
}

#[test]
fn empty_slots_change_nothing() {
    for kind in
        [ModelKind::Omt, ModelKind::OmtNoTransformer, ModelKind::OmtNoTemporalEncoding, ModelKind::Baseline]
    {
        let m = model(kind, 8, 10);
        // Env 0 holds a finished episode's steps in its rows when its new episode starts at step 6;
        // env 1 sees only the new episode.
        let s = stream(2, 9, &[(6, 0)], 11);
        let mut used = m.new_actor_state(1).unwrap();
        let mut fresh = m.new_actor_state(1).unwrap();
        for j in 0..9 {
            let one = |x: &Tensor| x.get(j).narrow(0, 0, 1);
            let (f, g, t) = (one(&s.features), one(&s.grids), one(&s.targets));
            let a = m
                .act(
                    &mut used,
                    &Observations {
                        features: &f,
                        grids: &g,
                        targets: &t,
                        episode_start: &[s.starts[j as usize][0]],
                        dropout_keys: None,
                    },
                    ActOptions::default(),
                )
                .unwrap();
            if j >= 6 {
                // Garbage in the fresh memory's empty rows, too: they must stay invisible.
                let b = m
                    .act(
                        &mut fresh,
                        &Observations {
                            features: &f,
                            grids: &g,
                            targets: &t,
                            episode_start: &[j == 6],
                            dropout_keys: None,
                        },
                        ActOptions::default(),
                    )
                    .unwrap();
                let d = max_diff(&a.logits, &b.logits).max(max_diff(&a.values, &b.values));
                assert!(d < 1e-6, "{kind} step {j}: {d:e}");
            } else {
                let junk = Tensor::full([1, F], 1e3, (Kind::Float, Device::Cpu));
                let jg = Tensor::full([1, 16, 16], -5.0, (Kind::Float, Device::Cpu));
                m.act(
                    &mut fresh,
                    &Observations {
                        features: &junk,
                        grids: &jg,
                        targets: &t,
                        episode_start: &[j == 0],
                        dropout_keys: None,
                    },
                    ActOptions::default(),
                )
                .unwrap();
            }
        }
    }
}

/// Logits and value of one rollout whose bootstrap step is `last` (eval mode), after `edit`
/// changes the batch.
fn last_output(m: &Model, s: &Stream, last: i64, edit: impl Fn(&mut RolloutBatch)) -> Tensor {
    let mut b = batch(m, s, last - 1, 1, None);
    edit(&mut b);
    let out = m.learn_forward(&b, false).unwrap();
    out.values.narrow(0, 0, 1).select(1, 1)
}

fn changes(m: &Model, s: &Stream, edit: impl Fn(&mut RolloutBatch)) -> bool {
    let base = last_output(m, s, 6, |_| {});
    max_diff(&base, &last_output(m, s, 6, edit)) > 1e-7
}

#[test]
fn ablations_really_lack_their_part() {
    let s = stream(1, 8, &[], 12);
    let old = |b: &mut RolloutBatch, grid: bool| {
        let c = b.context as i64;
        let x = if grid { &mut b.grids } else { &mut b.features };
        let _ = x.narrow(1, c - 1, 1).fill_(0.77);
    };
    let current = |b: &mut RolloutBatch, grid: bool| {
        let last = b.features.size()[1] - 1;
        let x = if grid { &mut b.grids } else { &mut b.features };
        let _ = x.narrow(1, last, 1).fill_(0.77);
    };
    let omt = model(ModelKind::Omt, 4, 13);
    assert!(
        changes(&omt, &s, |b| old(b, true)) && changes(&omt, &s, |b| old(b, false)),
        "omt remembers both"
    );

    let no_object = model(ModelKind::OmtNoObjectMemory, 4, 13);
    assert!(!changes(&no_object, &s, |b| old(b, true)), "no object memory: an old grid is forgotten");
    assert!(changes(&no_object, &s, |b| current(b, true)) && changes(&no_object, &s, |b| old(b, false)));

    let no_scene_memory = model(ModelKind::OmtNoSceneMemory, 4, 13);
    assert!(!changes(&no_scene_memory, &s, |b| old(b, false)), "no scene memory: an old scene is forgotten");
    assert!(
        changes(&no_scene_memory, &s, |b| current(b, false))
            && changes(&no_scene_memory, &s, |b| old(b, true))
    );

    let no_scene = model(ModelKind::OmtNoScene, 4, 13);
    assert!(!changes(&no_scene, &s, |b| old(b, false)) && !changes(&no_scene, &s, |b| current(b, false)));
    assert!(no_scene.var_store().variables().keys().all(|k| !k.starts_with("f_v.")));

    let names = |m: &Model| {
        m.var_store().variables().into_iter().map(|(k, v)| (k, v.size())).collect::<HashMap<_, _>>()
    };
    let no_transformer = names(&model(ModelKind::OmtNoTransformer, 4, 13));
    assert!(no_transformer.keys().all(|k| !k.starts_with("transformer.")));
    assert_eq!(no_transformer["core.fc1.weight"], vec![300, 4 * 300 + 300]);
    let no_temporal = names(&model(ModelKind::OmtNoTemporalEncoding, 4, 13));
    assert_eq!(no_temporal["f_m.weight"], vec![300, 512 + 400 + 1], "the time feature is one more f_m input");
    assert_eq!(names(&omt)["f_m.weight"], vec![300, 512 + 400]);
    assert_eq!(names(&no_object)["head.weight"], vec![300, 300 + 400]);
    assert_eq!(names(&no_scene_memory)["head.weight"], vec![300, 300 + 512]);
}

#[test]
fn dropout_while_acting_is_a_switch() {
    let m = model(ModelKind::Omt, 4, 14);
    let s = stream(1, 3, &[], 15);
    let run = |options: ActOptions| {
        let mut state = m.new_actor_state(1).unwrap();
        (0..3).map(|j| act(&m, &mut state, &s, j, options).logits).last().unwrap()
    };
    let off = ActOptions::default();
    let on = ActOptions { dropout: true, attention: false };
    assert_eq!(max_diff(&run(off), &run(off)), 0.0);
    assert!(max_diff(&run(on), &run(on)) > 0.0);
}

#[test]
fn random_is_uniform() {
    let m = model(ModelKind::Random, 4, 0);
    let s = stream(2, 1, &[], 0);
    let mut state = m.new_actor_state(2).unwrap();
    let p = act(&m, &mut state, &s, 0, ActOptions::default()).logits.softmax(-1, Kind::Float);
    assert!(max_diff(&p, &Tensor::full([2, 9], 1.0 / 9.0, (Kind::Float, Device::Cpu))) < 1e-7);
}

#[test]
fn weights_round_trip_exactly() {
    for kind in ModelKind::ALL {
        let a = model(kind, 4, 16);
        let mut b = model(kind, 4, 17);
        let bytes = a.export_weights().unwrap();
        b.load_weights(&bytes).unwrap_or_else(|e| {
            panic!("{kind}: {e} {}", String::from_utf8_lossy(&bytes[..bytes.len().min(400)]))
        });
        assert_eq!(b.version(), 1);
        let (va, vb) = (a.var_store().variables(), b.var_store().variables());
        assert_eq!(va.len(), vb.len());
        for (name, t) in &va {
            assert_eq!(max_diff(t, &vb[name]), 0.0, "{kind} {name}");
        }
        let meta = weights::read_metadata(&a.export_weights().unwrap()).unwrap();
        assert_eq!(meta["omt.kind"], kind.name());
        assert_eq!(meta["omt.feature_dim"], F.to_string());
    }
}

/// Tensor names are a checkpoint format: `fixtures/tensor_names.txt` (in common/tests) lists them
/// for every kind. Regenerate deliberately with `OMT_BLESS_NAMES=1 cargo test -p omt-common`.
#[test]
fn tensor_names_are_stable() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tensor_names.txt");
    let mut lines = Vec::new();
    for kind in ModelKind::ALL {
        let m = model(kind, 4, 0);
        let mut vars: Vec<(String, Vec<i64>)> =
            m.var_store().variables().into_iter().map(|(k, v)| (k, v.size())).collect();
        vars.sort();
        for (name, shape) in vars {
            lines.push(format!("{kind} {name} {shape:?}"));
        }
    }
    let text = lines.join("\n") + "\n";
    if std::env::var("OMT_BLESS_NAMES").is_ok() {
        std::fs::write(&path, &text).unwrap();
    }
    let golden = std::fs::read_to_string(&path).unwrap();
    assert!(
        golden == text,
        "tensor names changed (a checkpoint format change); if meant, rerun with OMT_BLESS_NAMES=1"
    );
}

#[test]
fn bad_weights_are_errors_naming_the_tensor() {
    let mut m = model(ModelKind::Omt, 4, 18);
    let good = m.export_weights().unwrap();
    assert!(matches!(m.load_weights(b"not safetensors"), Err(ModelError::CorruptWeights { .. })));
    assert!(matches!(m.load_weights(&good[..good.len() / 2]), Err(ModelError::CorruptWeights { .. })));
    tch::manual_seed(0);
    let wider = Model::new(&config(ModelKind::Omt, 4), F + 1, Device::Cpu).unwrap().export_weights().unwrap();
    let err = m.load_weights(&wider).unwrap_err();
    assert!(matches!(&err, ModelError::TensorShape { name, .. } if name == "f_v.weight"), "{err}");
    let baseline = model(ModelKind::Baseline, 4, 0).export_weights().unwrap();
    let err = m.load_weights(&baseline).unwrap_err();
    assert!(matches!(err, ModelError::MissingTensor { .. } | ModelError::UnexpectedTensor { .. }), "{err}");
    assert_eq!(m.version(), 0, "failed loads change nothing");
    let no_scene = model(ModelKind::OmtNoScene, 4, 0);
    let err = Model::new(&config(ModelKind::Omt, 4), F, Device::Cpu)
        .unwrap()
        .load_weights(&no_scene.export_weights().unwrap())
        .unwrap_err();
    assert!(err.to_string().contains("f_") || err.to_string().contains("head"), "{err}");
}

#[test]
fn bad_inputs_are_errors_naming_the_input() {
    let m = model(ModelKind::Omt, 4, 0);
    let s = stream(2, 2, &[], 0);
    let mut state = m.new_actor_state(3).unwrap();
    let obs = Observations {
        features: &s.features.get(0),
        grids: &s.grids.get(0),
        targets: &s.targets.get(0),
        episode_start: &[true, true],
        dropout_keys: None,
    };
    let err = m.act(&mut state, &obs, ActOptions::default()).unwrap_err();
    assert!(err.to_string().contains("features"), "{err}");
    let mut b = batch(&m, &s, 0, 1, None);
    b.context = 1;
    assert!(m.learn_forward(&b, false).unwrap_err().to_string().contains("context"));
    let lstm = model(ModelKind::BaselineLstm, 4, 0);
    let err = lstm.learn_forward(&batch(&lstm, &s, 0, 1, None), false).unwrap_err();
    assert!(err.to_string().contains("lstm_state"), "{err}");
    assert!(Model::new(&config(ModelKind::Sp, 4), F, Device::Cpu)
        .unwrap_err()
        .to_string()
        .contains("with_graph"));
    assert!(Model::new(&ModelConfig { heads: 7, ..config(ModelKind::Omt, 4) }, F, Device::Cpu).is_err());
}

#[test]
fn config_reads_kebab_names_and_rejects_unknown_fields() {
    let c: ModelConfig = toml::from_str("kind = \"omt-no-scene-memory\"\nmemory = 16\n").unwrap();
    assert_eq!(c, ModelConfig { kind: ModelKind::OmtNoSceneMemory, memory: 16, ..Default::default() });
    assert!(toml::from_str::<ModelConfig>("kind = \"omt\"\nmemroy = 16\n").is_err());
    assert_eq!("baseline-lstm".parse::<ModelKind>().unwrap(), ModelKind::BaselineLstm);
    assert!("omt32".parse::<ModelKind>().unwrap_err().to_string().contains("omt-no-transformer"));
    for kind in ModelKind::ALL {
        let back: ModelConfig = toml::from_str(&toml::to_string(&ModelConfig::of(kind)).unwrap()).unwrap();
        assert_eq!(back.kind, kind);
    }
}

#[test]
fn padded_positions_are_skipped_and_real_ones_unchanged() {
    // Three rows of 5 steps; rows 1 and 2 have 2 and 4 real steps (then padding). With `lengths`,
    // every kind gives the same outputs on each row's real steps and its successor frame as without,
    // zeros after (windowed kinds), and the same gradients of a loss over those positions.
    for kind in ModelKind::ALL {
        let m = model(kind, 4, 3);
        let s = stream(3, 12, &[(7, 2)], 4);
        let state = (kind == ModelKind::BaselineLstm).then(|| {
            let st = m.new_actor_state(3).unwrap();
            st.lstm_state().unwrap()
        });
        let full = batch(&m, &s, 4, 5, state.as_ref().map(|(h, c)| (h.copy(), c.copy())));
        let mut ragged = batch(&m, &s, 4, 5, state.as_ref().map(|(h, c)| (h.copy(), c.copy())));
        ragged.lengths = Some(vec![5, 2, 4]);
        let keep = Tensor::from_slice(&[
            1f32, 1., 1., 1., 1., 1., //
            1., 1., 1., 0., 0., 0., //
            1., 1., 1., 1., 1., 0.,
        ])
        .view([3, 6]);
        let loss_and_grads = |b: &RolloutBatch| {
            m.var_store().variables().values().for_each(|v| {
                let mut g = v.grad();
                if g.defined() {
                    let _ = g.zero_();
                }
            });
            let out = m.learn_forward(b, false).unwrap();
            let loss = (&out.values * &keep).sum(Kind::Float)
                + (out.logits.log_softmax(-1, Kind::Float) * keep.narrow(1, 0, 5).unsqueeze(-1))
                    .sum(Kind::Float);
            if loss.requires_grad() {
                loss.backward();
            }
            let mut grads: Vec<(String, Tensor)> = m
                .var_store()
                .variables()
                .into_iter()
                .filter(|(_, v)| v.grad().defined())
                .map(|(k, v)| (k, v.grad().copy()))
                .collect();
            grads.sort_by(|a, b| a.0.cmp(&b.0));
            (out, loss.double_value(&[]), grads)
        };
        let (a, la, ga) = loss_and_grads(&full);
        let (b, lb, gb) = loss_and_grads(&ragged);
        assert!((la - lb).abs() < 1e-4 * la.abs().max(1.0), "{kind}: loss {la} vs {lb}");
        assert!(max_diff(&(&a.values * &keep), &(&b.values * &keep)) < 1e-5, "{kind}: values");
        assert!(
            max_diff(
                &(&a.logits * keep.narrow(1, 0, 5).unsqueeze(-1)),
                &(&b.logits * keep.narrow(1, 0, 5).unsqueeze(-1))
            ) < 1e-5,
            "{kind}: logits"
        );
        if matches!(kind, ModelKind::BaselineLstm | ModelKind::Random) {
            continue;
        }
        assert_eq!(b.values.get(1).narrow(0, 3, 3).abs().sum(Kind::Float).double_value(&[]), 0.0, "{kind}");
        assert_eq!(ga.len(), gb.len(), "{kind}");
        for ((name, x), (_, y)) in ga.iter().zip(&gb) {
            assert!(max_diff(x, y) < 1e-4 * (1.0 + x.abs().max().double_value(&[])), "{kind}: grad {name}");
        }
    }
    // Lengths that do not fit the batch are an input error.
    let m = model(ModelKind::Omt, 4, 3);
    let s = stream(3, 12, &[], 4);
    let mut bad = batch(&m, &s, 4, 5, None);
    bad.lengths = Some(vec![5, 6, 1]);
    let err = m.learn_forward(&bad, false).unwrap_err().to_string();
    assert!(err.contains("lengths"), "{err}");
}

/// The windowed kinds, whose windows trimming narrows (omt-no-transformer only embeds fewer
/// steps: its MLP reads all T slots).
const WINDOWED: [ModelKind; 7] = [
    ModelKind::Omt,
    ModelKind::OmtNoObjectMemory,
    ModelKind::OmtNoSceneMemory,
    ModelKind::OmtNoScene,
    ModelKind::OmtNoTemporalEncoding,
    ModelKind::OmtNoTransformer,
    ModelKind::Baseline,
];

/// Outputs of one learner pass (dropout off) and the gradients of a loss that weighs every real
/// position (`keep [R, n + 1]`) differently, by parameter name.
fn outputs_and_grads(m: &Model, b: &RolloutBatch, keep: &Tensor) -> (LearnOutput, Vec<(String, Tensor)>) {
    for v in m.var_store().variables().values() {
        let mut g = v.grad();
        if g.defined() {
            let _ = g.zero_();
        }
    }
    let out = m.learn_forward(b, false).unwrap();
    let (r, n1) = (keep.size()[0], keep.size()[1]);
    let weights = Tensor::arange(r * n1, (Kind::Float, Device::Cpu)).view([r, n1]).sin() * keep;
    let n = n1 - 1;
    let act_weights = Tensor::arange(r * n * 9, (Kind::Float, Device::Cpu)).view([r, n, 9]).cos()
        * keep.narrow(1, 0, n).unsqueeze(-1);
    let loss = (&out.values * &weights).sum(Kind::Float)
        + (out.logits.log_softmax(-1, Kind::Float) * act_weights).sum(Kind::Float);
    loss.backward();
    let mut grads: Vec<(String, Tensor)> = m
        .var_store()
        .variables()
        .into_iter()
        .filter(|(_, v)| v.grad().defined())
        .map(|(k, v)| (k, v.grad().copy()))
        .collect();
    grads.sort_by(|a, b| a.0.cmp(&b.0));
    (out, grads)
}

/// `|a - b| <= 1e-5 * max|a|` (plus a floor for tensors that are all but zero).
fn close(a: &Tensor, b: &Tensor) -> bool {
    max_diff(a, b) <= 1e-5 * a.abs().max().double_value(&[]) + 1e-7
}

#[test]
fn trimmed_windows_give_the_full_windows_outputs_and_gradients() {
    // Memory 16; rollouts of 4 steps at steps 19..=23 (+ bootstrap), the context before them.
    // "short": every episode is younger than T (filled 1..=7 slots). "mixed": env 0 and env 3's
    // first two positions fill all 16 slots, the rest are short; with lengths, rows end early.
    type Case = (&'static str, i64, Vec<(usize, usize)>, Option<Vec<usize>>, [usize; 2]);
    let cases: [Case; 4] = [
        ("short", 3, vec![(17, 0), (18, 1), (15, 2), (20, 2)], None, [7, 0]),
        ("just started", 3, vec![(19, 0), (19, 1), (19, 2)], None, [5, 0]),
        ("mixed", 4, vec![(17, 1), (15, 2), (20, 2), (21, 3)], None, [7, 16]),
        ("mixed, ragged", 4, vec![(17, 1), (15, 2), (20, 2), (21, 3)], Some(vec![4, 2, 4, 3]), [5, 16]),
    ];
    for kind in WINDOWED {
        let mut m = model(kind, 16, 21);
        for (case, envs, restarts, lengths, [short, full]) in &cases {
            let s = stream(*envs, 24, restarts, 22);
            let mut b = batch(&m, &s, 19, 4, None);
            b.lengths = lengths.clone();
            let keep: Vec<f32> = (0..*envs as usize)
                .flat_map(|i| {
                    let l = lengths.as_ref().map_or(4, |l| l[i]);
                    (0..5).map(move |j| if j <= l { 1.0 } else { 0.0 })
                })
                .collect();
            let keep = Tensor::from_slice(&keep).view([*envs, 5]);
            m.set_window_trimming(false);
            let (a, ga) = outputs_and_grads(&m, &b, &keep);
            let full_width = if kind == ModelKind::Baseline { 4 } else { 16 };
            assert_eq!(m.last_window_widths(), vec![full_width], "{kind} {case}: untrimmed");
            m.set_window_trimming(true);
            let (t, gt) = outputs_and_grads(&m, &b, &keep);
            let widths = match kind {
                ModelKind::Baseline => vec![4.min(*short)],
                ModelKind::OmtNoTransformer => vec![16],
                _ if *full > 0 => vec![*short, *full],
                _ => vec![*short],
            };
            assert_eq!(m.last_window_widths(), widths, "{kind} {case}: the trimmed widths");
            let real = |x: &Tensor| x * &keep;
            assert!(close(&real(&a.values), &real(&t.values)), "{kind} {case}: values");
            let real_logits = |x: &Tensor| x * keep.narrow(1, 0, 4).unsqueeze(-1);
            assert!(close(&real_logits(&a.logits), &real_logits(&t.logits)), "{kind} {case}: logits");
            assert_eq!(ga.len(), m.var_store().trainable_variables().len(), "{kind} {case}");
            assert_eq!(
                ga.iter().map(|g| &g.0).collect::<Vec<_>>(),
                gt.iter().map(|g| &g.0).collect::<Vec<_>>()
            );
            for ((name, x), (_, y)) in ga.iter().zip(&gt) {
                assert!(close(x, y), "{kind} {case}: grad {name} differs by {:e}", max_diff(x, y));
            }
        }
    }
}

#[test]
fn the_actor_reads_only_filled_slots_and_acts_as_with_full_windows() {
    // Memory 16, three environments: short episodes, and env 2's long one that fills the memory.
    let restarts = [(4, 0), (9, 0), (13, 0), (22, 0), (6, 1), (11, 1), (19, 1), (12, 2), (24, 2)];
    let steps = 28;
    for kind in WINDOWED {
        let mut m = model(kind, 16, 23);
        let s = stream(3, steps, &restarts, 24);
        let (mut full, mut trimmed, mut naive) =
            (m.new_actor_state(3).unwrap(), m.new_actor_state(3).unwrap(), m.new_actor_state(3).unwrap());
        let options = ActOptions { dropout: false, attention: m.has_attention() };
        let mut narrow = 0;
        for j in 0..steps {
            m.set_window_trimming(false);
            let a = act(&m, &mut full, &s, j, options);
            m.set_window_trimming(true);
            let b = act(&m, &mut trimmed, &s, j, options);
            let filled = trimmed.memory().unwrap().max_len();
            let width = if kind == ModelKind::OmtNoTransformer { 16 } else { filled };
            assert_eq!(m.last_window_widths(), vec![width], "{kind} step {j}");
            narrow += usize::from(width < full.memory().unwrap().capacity());
            assert!(close(&a.logits, &b.logits) && close(&a.values, &b.values), "{kind} step {j}");
            if let (Some(x), Some(y)) = (&a.attention, &b.attention) {
                assert_eq!(y.size(), vec![3, 16], "{kind}");
                assert!(close(x, y), "{kind} step {j}: attention");
            }
            // A re-embedding after new weights fills only the read rows, and gives the same.
            naive.invalidate();
            let c = act(&m, &mut naive, &s, j, options);
            assert_eq!(max_diff(&b.logits, &c.logits), 0.0, "{kind} step {j}: re-embedded");
            assert_eq!(max_diff(&b.values, &c.values), 0.0, "{kind} step {j}: re-embedded");
        }
        if kind == ModelKind::OmtNoTransformer {
            assert_eq!(narrow, 0, "{kind}: its MLP reads all T slots");
        } else if kind == ModelKind::Baseline {
            // Narrower than its 4 frames only while every environment is younger than 4 steps.
            assert!(narrow > 0, "{kind}: no step read fewer than 4 frames");
        } else {
            assert!(narrow > steps as usize / 2, "{kind}: {narrow} of {steps} steps read narrow windows");
        }
    }
}

#[test]
fn window_plan_groups_by_filled_length_and_reads_only_filled_steps() {
    // Two sequences of S = 12 with context 9 (T = 10): row 0's episode starts at step 8, row 1's
    // at step 0. Output steps 9, 10, 11: row 0 fills 2, 3, 4 slots; row 1 fills 10.
    let mut starts = vec![false; 24];
    starts[8] = true;
    starts[12] = true;
    let computed: Vec<i64> = (0..6).collect();
    let plan = WindowPlan::new(&starts, 12, 9, 10, &computed, Widths::Buckets);
    let widths: Vec<usize> = plan.groups.iter().map(|g| g.width).collect();
    assert_eq!(widths, vec![4, 10]);
    assert_eq!(plan.groups[0].members, vec![0, 1, 2]);
    assert_eq!(plan.order, Some(vec![0, 1, 2, 3, 4, 5]));
    // Output step 10 of row 0 (position 1): slots 0..3 are steps 10, 9, 8, then one empty slot.
    assert_eq!(&plan.groups[0].flat[4..8], &[10, 9, 8, 10]);
    assert_eq!(&plan.groups[0].pad[4..8], &[false, false, false, true]);
    // Steps 0..8 of row 0 are read by no window; all of row 1 (12..24) is read.
    assert_eq!(plan.rows, [8, 9, 10, 11].into_iter().chain(12..24).collect::<Vec<i64>>());
    assert_eq!(&plan.groups[0].compact[4..8], &[2, 1, 0, 2]);
    assert!(!plan.reads_every_step());
    let longest = WindowPlan::new(&starts, 12, 9, 10, &[0, 2, 1], Widths::Longest);
    assert_eq!(longest.groups.len(), 1);
    assert_eq!(longest.groups[0].width, 4);
    assert_eq!(longest.order, None);
    let full = WindowPlan::new(&starts, 12, 9, 10, &computed, Widths::Full);
    assert_eq!(full.groups.iter().map(|g| g.width).collect::<Vec<_>>(), vec![10]);
}

#[test]
fn feature_norm_equals_the_plain_model_on_normalised_features_and_travels_with_the_weights() {
    let (mean, std): (Vec<f32>, Vec<f32>) =
        (0..F).map(|i| ((i as f32 * 0.7).sin(), 0.5 + 0.1 * i as f32)).unzip();
    let options = ActOptions { dropout: false, attention: false };
    let lstm = |m: &Model| m.new_actor_state(2).unwrap().lstm_state();
    for kind in ModelKind::ALL {
        let plain = model(kind, 4, 31);
        let cfg = ModelConfig { feature_norm: true, ..config(kind, 4) };
        let mut normed = Model::with_graph(&cfg, F, Device::Cpu, &graph()).unwrap();
        let theirs = plain.var_store().variables();
        tch::no_grad(|| {
            for (name, v) in normed.var_store().variables() {
                if let Some(t) = theirs.get(&name) {
                    v.shallow_clone().copy_(t);
                }
            }
        });
        normed.set_feature_norm(&mean, &std).unwrap();
        let s = stream(2, 8, &[(5, 1)], 32);
        let pre = Stream {
            features: (&s.features - Tensor::from_slice(&mean)) / Tensor::from_slice(&std),
            grids: s.grids.shallow_clone(),
            targets: s.targets.shallow_clone(),
            starts: s.starts.clone(),
        };
        let (mut a, mut b) = (plain.new_actor_state(2).unwrap(), normed.new_actor_state(2).unwrap());
        for j in 0..8 {
            let (x, y) = (act(&plain, &mut a, &pre, j, options), act(&normed, &mut b, &s, j, options));
            assert!(max_diff(&x.logits, &y.logits) < 1e-5, "{kind}: act logits at step {j}");
        }
        let (x, y) = (
            plain.learn_forward(&batch(&plain, &pre, 0, 3, lstm(&plain)), false).unwrap(),
            normed.learn_forward(&batch(&normed, &s, 0, 3, lstm(&normed)), false).unwrap(),
        );
        assert!(max_diff(&x.values, &y.values) < 1e-5, "{kind}: learner values");
        // The statistics are variables: a fresh model loading the weights acts the same.
        let mut fresh = Model::with_graph(&cfg, F, Device::Cpu, &graph()).unwrap();
        fresh.load_weights(&normed.export_weights().unwrap()).unwrap();
        let z = fresh.learn_forward(&batch(&fresh, &s, 0, 3, lstm(&fresh)), false).unwrap();
        assert!(max_diff(&z.values, &y.values) < 1e-6, "{kind}: after export and load");
        let trainable = normed.var_store().trainable_variables().len();
        assert_eq!(
            trainable,
            plain.var_store().trainable_variables().len(),
            "{kind}: statistics are not trained"
        );
    }
}

#[test]
fn feature_norm_statistics_are_exact_and_bad_ones_are_refused() {
    let rows: [&[f32]; 3] = [&[1.0, 5.0], &[2.0, 5.0], &[3.0, 5.0]];
    let (mean, std) = feature_statistics(rows, 2);
    assert_eq!(mean, vec![2.0, 5.0]);
    assert!((std[0] - (2.0f32 / 3.0).sqrt()).abs() < 1e-6 && std[1] == 0.0, "{std:?}");
    let mut m =
        Model::new(&ModelConfig { feature_norm: true, ..config(ModelKind::Omt, 4) }, 2, Device::Cpu).unwrap();
    m.set_feature_norm(&mean, &std).unwrap();
    let vars = m.var_store().variables();
    assert_eq!(Vec::<f32>::try_from(&vars["feature_norm.std"]).unwrap()[1], FEATURE_STD_FLOOR, "floored");
    let err = m.set_feature_norm(&[0.0], &[1.0]).unwrap_err().to_string();
    assert!(err.contains("expected 2"), "{err}");
    let err = m.set_feature_norm(&[f32::NAN, 0.0], &[1.0, 1.0]).unwrap_err().to_string();
    assert!(err.contains("non-finite"), "{err}");
    let mut plain = Model::new(&config(ModelKind::Omt, 4), 2, Device::Cpu).unwrap();
    assert!(plain.set_feature_norm(&mean, &std).unwrap_err().to_string().contains("model.feature_norm"));
}

/// `max |b - a| / max |a|` (0 when they are equal).
fn relative_error(a: &Tensor, b: &Tensor) -> f64 {
    let d = max_diff(a, b);
    if d == 0.0 {
        0.0
    } else {
        d / a.abs().max().double_value(&[]).max(1e-30)
    }
}

/// Cosine of the angle between `a` and `b` (both flattened).
fn cosine(a: &Tensor, b: &Tensor) -> f64 {
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    let dot = (&a * &b).sum(Kind::Double).double_value(&[]);
    dot / (a.norm().double_value(&[]) * b.norm().double_value(&[])).max(1e-300)
}

/// How far bf16 outputs may be from f32 ones, relative to the largest f32 output (docs/models.md;
/// measured at most 0.63% on logits and 1.4% on values over every kind and four seeds).
const BF16_TOLERANCE: f64 = 0.03;

/// The least cosine between a bf16 and the f32 gradient over all variables (docs/models.md; measured
/// at least 0.985, omt-no-transformer, and 0.996 for the other kinds).
const BF16_GRAD_COSINE: f64 = 0.98;

/// The least such cosine per variable (measured at least 0.88: variables with small gradients are
/// the noisiest).
const BF16_VARIABLE_COSINE: f64 = 0.8;

/// The f32 and bf16 passes of a learner batch of `m` (every kind but random has gradients).
fn learn_both(m: &mut Model, b: &RolloutBatch, keep: &Tensor) -> [(LearnOutput, Vec<(String, Tensor)>); 2] {
    [Precision::F32, Precision::Bf16].map(|p| {
        m.set_precision(p);
        if m.config().kind == ModelKind::Random {
            (m.learn_forward(b, false).unwrap(), Vec::new())
        } else {
            outputs_and_grads(m, b, keep)
        }
    })
}

#[test]
fn bf16_outputs_are_f32_ones_within_the_stated_tolerance() {
    // Memory 8: env 0 restarts at step 5 and env 1 at step 9 (short windows), env 2 fills its memory.
    for kind in ModelKind::ALL {
        let mut m = model(kind, 8, 31);
        let s = stream(3, 14, &[(5, 0), (9, 1)], 32);
        let (first, n) = (9, 4);
        let mut states = [m.new_actor_state(3).unwrap(), m.new_actor_state(3).unwrap()];
        let mut outputs: [Vec<ActOutput>; 2] = [Vec::new(), Vec::new()];
        let mut lstm = None;
        for j in 0..=first + n {
            if j == first {
                lstm = states[0].lstm_state();
            }
            for (i, p) in [Precision::F32, Precision::Bf16].into_iter().enumerate() {
                m.set_precision(p);
                outputs[i].push(act(&m, &mut states[i], &s, j, ActOptions::default()));
            }
        }
        let series = |i: usize, pick: fn(&ActOutput) -> &Tensor| {
            Tensor::stack(&outputs[i].iter().map(pick).collect::<Vec<_>>(), 0)
        };
        for (what, pick) in
            [("logits", (|o| &o.logits) as fn(&ActOutput) -> &Tensor), ("values", |o| &o.values)]
        {
            let (a, b) = (series(0, pick), series(1, pick));
            assert_eq!(b.kind(), Kind::Float, "{kind}: acting {what} come out f32");
            let e = relative_error(&a, &b);
            assert!(e <= BF16_TOLERANCE, "{kind}: acting {what} in bf16 are {e:.2e} off f32");
        }
        let keep = Tensor::ones([3, n + 1], (Kind::Float, Device::Cpu));
        let b = batch(&m, &s, first, n, lstm);
        let [(a, _), (b, _)] = learn_both(&mut m, &b, &keep);
        for (what, x, y) in [("logits", &a.logits, &b.logits), ("values", &a.values, &b.values)] {
            assert_eq!(y.kind(), Kind::Float, "{kind}: learner {what} come out f32");
            let e = relative_error(x, y);
            assert!(e <= BF16_TOLERANCE, "{kind}: learner {what} in bf16 are {e:.2e} off f32");
        }
    }
}

#[test]
fn bf16_gradients_land_in_the_f32_variables_and_point_the_f32_way() {
    for kind in ModelKind::ALL.into_iter().filter(|&k| k != ModelKind::Random) {
        let mut m = model(kind, 8, 33);
        let s = stream(3, 14, &[(5, 0), (9, 1)], 34);
        let lstm =
            (kind == ModelKind::BaselineLstm).then(|| m.new_actor_state(3).unwrap().lstm_state().unwrap());
        let keep = Tensor::ones([3, 5], (Kind::Float, Device::Cpu));
        let b = batch(&m, &s, 9, 4, lstm);
        let [(_, f), (_, b)] = learn_both(&mut m, &b, &keep);
        assert_eq!(f.len(), m.var_store().trainable_variables().len(), "{kind}");
        assert_eq!(f.iter().map(|g| &g.0).collect::<Vec<_>>(), b.iter().map(|g| &g.0).collect::<Vec<_>>());
        for ((name, x), (_, y)) in f.iter().zip(&b) {
            assert_eq!(y.kind(), Kind::Float, "{kind}: grad {name}");
            assert!(y.isfinite().all().int64_value(&[]) == 1, "{kind}: grad {name} is not finite");
            let c = cosine(x, y);
            assert!(c > BF16_VARIABLE_COSINE, "{kind}: grad {name} at cosine {c:.4} to the f32 one");
        }
        let flat =
            |g: &[(String, Tensor)]| Tensor::cat(&g.iter().map(|(_, t)| t.view(-1)).collect::<Vec<_>>(), 0);
        let (x, y) = (flat(&f), flat(&b));
        let c = cosine(&x, &y);
        assert!(c > BF16_GRAD_COSINE, "{kind}: the bf16 gradient is at cosine {c:.4} to the f32 one");
        let ratio = y.norm().double_value(&[]) / x.norm().double_value(&[]);
        assert!((ratio - 1.0).abs() < 0.05, "{kind}: the bf16 gradient's norm is {ratio:.3} of the f32 one");
        assert!(m.var_store().variables().values().all(|v| v.kind() == Kind::Float), "{kind}: f32 variables");
    }
}

#[test]
fn bf16_acting_follows_new_weights_and_precision_switches() {
    let mut m = model(ModelKind::Omt, 4, 35);
    let other = model(ModelKind::Omt, 4, 36).export_weights().unwrap();
    let s = stream(2, 7, &[], 37);
    m.set_precision(Precision::Bf16);
    assert_eq!(m.precision(), Precision::Bf16);
    let mut state = m.new_actor_state(2).unwrap();
    for j in 0..5 {
        act(&m, &mut state, &s, j, ActOptions::default());
    }
    // New weights: the bf16 copies and the slot cache follow them.
    m.load_weights(&other).unwrap();
    let after = act(&m, &mut state, &s, 5, ActOptions::default());
    let fresh = |m: &Model| {
        let mut st = m.new_actor_state(2).unwrap();
        (0..6).map(|j| act(m, &mut st, &s, j, ActOptions::default())).last().unwrap()
    };
    assert_eq!(max_diff(&after.logits, &fresh(&m).logits), 0.0);
    // Back to f32: exactly the f32 outputs, the bf16 cache re-embedded.
    m.set_precision(Precision::F32);
    let f32_after = act(&m, &mut state, &s, 6, ActOptions::default());
    let mut st = m.new_actor_state(2).unwrap();
    let expected = (0..7).map(|j| act(&m, &mut st, &s, j, ActOptions::default())).last().unwrap();
    assert_eq!(max_diff(&f32_after.logits, &expected.logits), 0.0);
    assert!(m.var_store().variables().values().all(|v| v.kind() == Kind::Float));
}

/// Names and shapes of every variable, sorted.
fn variable_shapes(m: &Model) -> Vec<(String, Vec<i64>)> {
    let mut v: Vec<_> = m.var_store().variables().into_iter().map(|(n, t)| (n, t.size())).collect();
    v.sort();
    v
}

#[test]
fn as_read_forgets_exactly_the_fields_a_kind_does_not_read() {
    type Edit = (&'static str, fn(&mut ModelConfig));
    let edits: [Edit; 10] = [
        ("memory", |c| c.memory = 8),
        ("heads", |c| c.heads = 3),
        ("feedforward", |c| c.feedforward = 64),
        ("encoder_layers", |c| c.encoder_layers = 2),
        ("decoder_layers", |c| c.decoder_layers = 2),
        ("dropout", |c| c.dropout = 0.3),
        ("baseline_history", |c| c.baseline_history = 2),
        ("lstm_layers", |c| c.lstm_layers = 1),
        ("lstm_hidden", |c| c.lstm_hidden = 32),
        ("gcn_hidden", |c| c.gcn_hidden = 32),
    ];
    let s = stream(3, 14, &[(9, 1)], 21);
    // Dropout 0 in the base, so that every output without dropout is deterministic in train mode.
    let outputs = |c: &ModelConfig| {
        let m = Model::with_graph(c, F, Device::Cpu, &graph()).unwrap();
        deterministic_weights(&m, 22);
        let lstm = m.new_actor_state(3).unwrap().lstm_state();
        let out = m.learn_forward(&batch(&m, &s, 9, 3, lstm), true).unwrap();
        (variable_shapes(&m), out.logits, out.values)
    };
    let mut forgotten = 0;
    for kind in ModelKind::ALL {
        let base = ModelConfig { dropout: 0.0, ..config(kind, 4) };
        let (vars, logits, values) = outputs(&base);
        for (field, edit) in edits {
            let mut c = base.clone();
            edit(&mut c);
            let (v, l, val) = outputs(&c);
            let same = v == vars && max_diff(&l, &logits) == 0.0 && max_diff(&val, &values) == 0.0;
            if c.as_read() == base.as_read() {
                assert!(same, "{kind} ignores {field} by as_read, but its variables or outputs change");
                forgotten += 1;
            } else {
                assert!(!same, "{kind} reads {field} by as_read, but nothing changes");
            }
        }
        assert_eq!(base.as_read().as_read(), base.as_read(), "{kind}");
    }
    // Random reads none of them; omt none of baseline / lstm / sp's (4 fields), and so on.
    assert!(forgotten > 40, "as_read forgets only {forgotten} (kind, field) pairs");
}

#[test]
fn keyed_dropout_is_a_function_of_key_site_and_place_alone() {
    use super::transformer::{dropout, Masks};
    let index = |slots: i64| {
        Tensor::arange(slots, (Kind::Int64, Device::Cpu)).view([slots, 1]) * 300
            + Tensor::arange(300, (Kind::Int64, Device::Cpu)).view([1, 300])
    };
    let keys = Tensor::arange(64, (Kind::Int64, Device::Cpu)) * 7919;
    let x = Tensor::ones([64, 4, 300], (Kind::Float, Device::Cpu));
    let mask = dropout(&x, 0.3, Masks::Keyed(&keys), 5, &index(4));
    let dropped = mask.eq(0.0).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
    assert!((dropped - 0.3).abs() < 0.01, "dropped {dropped}");
    let kept = mask.masked_select(&mask.ne(0.0));
    assert!(max_diff(&kept, &kept.ones_like().g_mul_scalar(1.0 / 0.7)) < 1e-6);
    // The same keys drop the same values, in a narrower window too; another site or key does not.
    assert_eq!(max_diff(&mask, &dropout(&x, 0.3, Masks::Keyed(&keys), 5, &index(4))), 0.0);
    let narrow = dropout(&x.narrow(1, 0, 2), 0.3, Masks::Keyed(&keys), 5, &index(2));
    assert_eq!(max_diff(&narrow, &mask.narrow(1, 0, 2)), 0.0);
    assert!(max_diff(&mask, &dropout(&x, 0.3, Masks::Keyed(&keys), 6, &index(4))) > 0.0);
    assert!(max_diff(&mask.get(0), &mask.get(1)) > 0.0);
    // A batch of other rows around a key leaves its mask alone.
    let one = dropout(&x.narrow(0, 9, 1), 0.3, Masks::Keyed(&keys.narrow(0, 9, 1)), 5, &index(4));
    assert_eq!(max_diff(&one, &mask.narrow(0, 9, 1)), 0.0);
    assert_eq!(max_diff(&dropout(&x, 0.3, Masks::Off, 5, &index(4)), &x), 0.0);
}

#[test]
fn the_learner_draws_the_actors_dropout_masks_from_their_keys() {
    let kinds = [
        ModelKind::Omt,
        ModelKind::OmtNoObjectMemory,
        ModelKind::OmtNoSceneMemory,
        ModelKind::OmtNoScene,
        ModelKind::OmtNoTemporalEncoding,
    ];
    let (envs, steps, first, n) = (2i64, 12i64, 5i64, 4i64);
    let keys: Vec<Vec<u32>> =
        (0..steps).map(|j| (0..envs).map(|e| dropout_key(99 + e as u64, j as u64)).collect()).collect();
    let on = ActOptions { dropout: true, attention: false };
    for kind in kinds {
        for trim in [false, true] {
            let c = ModelConfig { dropout: 0.3, ..config(kind, 4) };
            let mut m = Model::with_graph(&c, F, Device::Cpu, &graph()).unwrap();
            deterministic_weights(&m, 31);
            m.set_window_trimming(trim);
            // Env 0 restarts inside the rollout, env 1 fills and wraps its memory.
            let s = stream(envs, steps, &[(7, 0)], 32);
            let mut state = m.new_actor_state(envs as usize).unwrap();
            let mut logits = Vec::new();
            for j in 0..=first + n {
                let obs = Observations {
                    features: &s.features.get(j),
                    grids: &s.grids.get(j),
                    targets: &s.targets.get(j),
                    episode_start: &s.starts[j as usize],
                    dropout_keys: Some(keys[j as usize].as_slice()),
                };
                logits.push(m.act(&mut state, &obs, on).unwrap().logits);
            }
            // The keys of the output positions (the n steps and the bootstrap), env by env.
            let rows = &keys[first as usize..=(first + n) as usize];
            let positions = |shift: u32| -> Vec<u32> {
                (0..envs as usize).flat_map(|e| rows.iter().map(move |k| k[e].wrapping_add(shift))).collect()
            };
            let learn = |keys: Option<Vec<u32>>| {
                let mut b = batch(&m, &s, first, n, None);
                b.dropout_keys = keys;
                m.learn_forward(&b, true).unwrap().logits
            };
            let same = learn(Some(positions(0)));
            for i in 0..n {
                let d = max_diff(&same.select(1, i), &logits[(first + i) as usize]);
                assert!(d < 1e-5, "{kind} trim {trim}: step {i} logits differ by {d:e}");
            }
            // Other keys, or fresh masks, give another policy: the masks matter.
            let actor = Tensor::stack(&logits[first as usize..(first + n) as usize], 1);
            assert!(max_diff(&learn(Some(positions(1))), &actor) > 1e-3, "{kind} trim {trim}");
            assert!(max_diff(&learn(None), &actor) > 1e-3, "{kind} trim {trim}");
        }
    }
}
