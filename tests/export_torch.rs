//! `omt-learner export` and the `omt_torch` package agree with the Rust networks:
//! for every kind, a checkpoint written by the learner's own checkpoint writer is exported with the
//! real binary, loaded by `omt_torch.load` in the venv's Python (strict state_dict names), and the
//! same observations stepped through `Model::act` and `omt_torch.Actor` give the same logits, values
//! and attention within 1e-5; a file saved by `omt_torch.save` loads back into the Rust model.
//! Needs the virtual environment that `deploy/setup.sh` makes (torch, safetensors). One Python
//! process checks every kind.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use omt_common::config::{Config, EnvConfig};
use omt_common::dims::shape::WORD_DIM;
use omt_common::model::sp::SceneGraph;
use omt_common::model::{weights, ActOptions, Model, ModelConfig, ModelKind, Observations};
use omt_common::objects::NUM_OBJECTS;
use omt_learner::train::checkpoint::{self, Checkpoint, Meta};
use omt_learner::train::rmsprop::RmsProp;
use omt_tests::bin;
use safetensors::tensor::{Dtype, TensorView};
use tch::{Device, Kind, Tensor};

const FEATURE_DIM: i64 = 24;
const MEMORY: usize = 4;
const ENVS: usize = 3;
const STEPS: usize = 9;
const TOLERANCE: f64 = 1e-5;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn python() -> PathBuf {
    let p = repo().join(".venv/bin/python");
    assert!(p.exists(), "{} is missing: run deploy/setup.sh first (it installs torch)", p.display());
    p
}

/// Every kind with weights (random has none: see `random_has_nothing_to_export`).
fn kinds() -> Vec<ModelKind> {
    ModelKind::ALL.into_iter().filter(|&k| k != ModelKind::Random).collect()
}

fn meta(config: &Config) -> Meta {
    Meta {
        format: checkpoint::FORMAT_VERSION,
        frames: 1234,
        updates: 7,
        weights_version: 3,
        epoch: 1,
        lr: 7e-4,
        counters: Default::default(),
        config_toml: config.to_toml(),
        metrics: None,
        checksum: 0,
    }
}

/// A fresh network of `kind` (sp with the graph of the generated training rooms), saved as a run
/// folder's checkpoint by the learner's writer; returns the run folder. With `feature_norm`, the
/// network normalises its scene features with made-up statistics.
fn write_run(root: &Path, kind: ModelKind, seed: i64, feature_norm: bool) -> PathBuf {
    let defaults = Config::default();
    let config = Config {
        // The paper's sizes, but a narrower LSTM (128, not 512): the same names, a tenth of the time.
        model: ModelConfig { kind, memory: MEMORY, lstm_hidden: 128, feature_norm, ..ModelConfig::of(kind) },
        // No dataset: the export must find the feature size in the weights (or be told it).
        env: EnvConfig { dataset_dir: root.join("no-dataset"), ..defaults.env.clone() },
        ..defaults
    };
    tch::manual_seed(seed);
    let mut model = omt_sim::relations::build_model(&config.model, FEATURE_DIM, Device::Cpu, 0).unwrap();
    if feature_norm {
        let (mean, std): (Vec<f32>, Vec<f32>) =
            (0..FEATURE_DIM).map(|i| ((i as f32).cos() * 0.3, 0.4 + 0.05 * i as f32)).unzip();
        model.set_feature_norm(&mean, &std).unwrap();
    }
    let vars: Vec<(String, Tensor)> =
        model.var_store().variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    let opt = RmsProp::new(vars, config.optim.alpha, config.optim.eps);
    let run = root.join(format!("quick__{}__0__1", kind.name()));
    checkpoint::write(&run, &Checkpoint::capture(model.var_store(), &opt, meta(&config))).unwrap();
    run
}

fn export(run: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut cmd = Command::new(bin("omt-learner"));
    cmd.arg("export").arg("--checkpoint").arg(run).arg("--out").arg(out).args(extra);
    omt_tests::process::output_within(&mut cmd, 300, "omt-learner export")
}

/// Features, grids, targets and episode starts `[STEPS, ENVS, ...]`: environment 0 restarts at step
/// 5, environment 2 at step 3, and every memory of 4 fills and wraps.
fn observations() -> (Tensor, Tensor, Tensor, Vec<Vec<bool>>) {
    tch::manual_seed(99);
    let opts = (Kind::Float, Device::Cpu);
    let features = Tensor::randn([STEPS as i64, ENVS as i64, FEATURE_DIM], opts);
    let occupied = Tensor::rand([STEPS as i64, ENVS as i64, 16, 16], opts).lt(0.15).to_kind(Kind::Float);
    let grids = occupied * Tensor::rand([STEPS as i64, ENVS as i64, 16, 16], opts);
    let starts: Vec<Vec<bool>> = (0..STEPS)
        .map(|j| (0..ENVS).map(|e| j == 0 || (e == 0 && j == 5) || (e == 2 && j == 3)).collect())
        .collect();
    // One target per episode, L2-normalised.
    let words = Tensor::randn([ENVS as i64, 3, WORD_DIM], opts);
    let words = &words / words.square().sum_dim_intlist(-1, true, Kind::Float).sqrt();
    let mut episode = [0i64; ENVS];
    let targets: Vec<Tensor> = (0..STEPS)
        .map(|j| {
            let rows: Vec<Tensor> = (0..ENVS)
                .map(|e| {
                    if starts[j][e] && j > 0 {
                        episode[e] += 1;
                    }
                    words.get(e as i64).get(episode[e])
                })
                .collect();
            Tensor::stack(&rows, 0)
        })
        .collect();
    (features, grids, Tensor::stack(&targets, 0), starts)
}

/// Logits `[STEPS, ENVS, 9]`, values `[STEPS, ENVS]` and (when the network has it) attention
/// `[STEPS, ENVS, T]` of `model` acting on the observations, dropout off.
fn act_all(model: &Model, obs: &(Tensor, Tensor, Tensor, Vec<Vec<bool>>)) -> Vec<(String, Tensor)> {
    let (features, grids, targets, starts) = obs;
    let mut state = model.new_actor_state(ENVS).unwrap();
    let options = ActOptions { dropout: false, attention: model.has_attention() };
    let (mut logits, mut values, mut attention) = (Vec::new(), Vec::new(), Vec::new());
    for (j, start) in starts.iter().enumerate() {
        let j = j as i64;
        let o = Observations {
            features: &features.get(j),
            grids: &grids.get(j),
            targets: &targets.get(j),
            episode_start: start,
            dropout_keys: None,
        };
        let out = model.act(&mut state, &o, options).unwrap();
        logits.push(out.logits);
        values.push(out.values);
        attention.extend(out.attention);
    }
    let mut named = vec![
        ("logits".to_string(), Tensor::stack(&logits, 0)),
        ("values".to_string(), Tensor::stack(&values, 0)),
    ];
    if !attention.is_empty() {
        named.push(("attention".to_string(), Tensor::stack(&attention, 0)));
    }
    named
}

fn save_tensors(path: &Path, tensors: &[(String, Tensor)]) {
    let data: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, t)| {
            let t = t.to_kind(Kind::Float).contiguous();
            let v = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            let shape = t.size().iter().map(|&d| d as usize).collect();
            (n.clone(), shape, v.iter().flat_map(|x| x.to_le_bytes()).collect())
        })
        .collect();
    let views: Vec<(String, TensorView)> = data
        .iter()
        .map(|(n, s, b)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::tensor::serialize(views, &None).unwrap()).unwrap();
}

fn no_graph() -> SceneGraph {
    SceneGraph {
        adjacency: vec![0.0; NUM_OBJECTS * NUM_OBJECTS],
        node_vectors: vec![0.0; NUM_OBJECTS * WORD_DIM as usize],
    }
}

/// The network an export file describes, with its weights, built from the file alone.
fn model_of(bytes: &[u8]) -> (Model, HashMap<String, String>) {
    let meta = weights::read_metadata(bytes).unwrap();
    let config: ModelConfig = serde_json::from_str(&meta["omt.config"]).unwrap();
    let fd: i64 = meta["omt.feature_dim"].parse().unwrap();
    let mut model = Model::with_graph(&config, fd, Device::Cpu, &no_graph()).unwrap();
    model.load_weights(bytes).unwrap();
    (model, meta)
}

fn max_diff(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> f64 {
    a.iter().zip(b).map(|((_, x), (_, y))| (x - y).abs().max().double_value(&[])).fold(0.0, f64::max)
}

#[test]
fn every_kind_exports_and_pytorch_gives_the_same_outputs() {
    let tmp = tempfile::tempdir().unwrap();
    // OMT_TORCH_FIXTURES=DIR keeps the exported networks and the Rust model's outputs in DIR, where
    // python/tests (pytest) compares omt_torch with them.
    let dir = match std::env::var_os("OMT_TORCH_FIXTURES") {
        Some(d) => {
            std::fs::create_dir_all(&d).unwrap();
            PathBuf::from(d)
        }
        None => tmp.path().to_path_buf(),
    };
    let dir = dir.as_path();
    let obs = observations();
    let mut expected = HashMap::new();
    for (i, kind) in kinds().into_iter().enumerate() {
        // Every other kind normalises its features (model.feature_norm), which PyTorch must match.
        let run = write_run(dir, kind, i as i64 + 1, i % 2 == 1);
        let original = checkpoint::read(&checkpoint::latest(&run).unwrap().unwrap()).unwrap();
        let out = dir.join(format!("{}.safetensors", kind.name()));
        // omt-no-scene's weights never see a scene feature, and this run has no dataset to ask.
        let extra: &[&str] = if kind == ModelKind::OmtNoScene { &["--feature-dim", "24"] } else { &[] };
        let o = export(&run, &out, extra);
        assert!(o.status.success(), "{kind}: export failed: {}", String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains(kind.name()) && stdout.contains("24-d"), "{stdout}");

        let bytes = std::fs::read(&out).unwrap();
        let (model, meta) = model_of(&bytes);
        assert_eq!(meta["omt.kind"], kind.name());
        assert_eq!(meta["omt.feature_dim"], FEATURE_DIM.to_string());
        assert_eq!((meta["omt.updates"].as_str(), meta["omt.frames"].as_str()), ("7", "1234"));
        assert_eq!(meta["omt.version"], "3");
        assert_eq!(model.config().memory, MEMORY);
        // The export holds the checkpoint's model tensors, exactly, and nothing of the optimizer.
        let vars = model.var_store().variables();
        assert_eq!(vars.len(), original.model.len(), "{kind}");
        for (name, saved) in &original.model {
            assert!(vars[name].equal(saved), "{kind}: {name} changed in the export");
        }
        let outputs = act_all(&model, &obs);
        // The outputs vary across steps and environments: matching them is not matching a constant.
        assert!(outputs[0].1.std(true).double_value(&[]) > 1e-4, "{kind}: constant logits");
        let (features, grids, targets, starts) = &obs;
        let flags: Vec<f32> = starts.iter().flatten().map(|&s| f32::from(u8::from(s))).collect();
        let mut file = vec![
            ("features".to_string(), features.shallow_clone()),
            ("grids".to_string(), grids.shallow_clone()),
            ("targets".to_string(), targets.shallow_clone()),
            ("starts".to_string(), Tensor::from_slice(&flags).view([STEPS as i64, ENVS as i64])),
        ];
        file.extend(outputs.iter().map(|(n, t)| (n.clone(), t.shallow_clone())));
        save_tensors(&dir.join(format!("{}.observations.safetensors", kind.name())), &file);
        expected.insert(kind, outputs);
    }

    // A training checkpoint, which omt_torch.load must refuse with the command that exports it.
    let ckpt = checkpoint::latest(&dir.join("quick__omt__0__1")).unwrap().unwrap();
    let script = repo().join("tests/export_torch.py");
    let mut cmd = Command::new(python());
    cmd.arg(&script).arg(dir).arg(&ckpt).env("PYTHONPATH", repo().join("python"));
    cmd.args(kinds().iter().map(|k| k.name()));
    let o = omt_tests::process::output_within(&mut cmd, 600, "tests/export_torch.py");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "tests/export_torch.py failed:\n{stderr}");
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap());
    for kind in kinds() {
        let r = &report[kind.name()];
        for key in ["logits", "values", "attention", "windows"] {
            if let Some(d) = r[key].as_f64() {
                assert!(d < TOLERANCE, "{kind}: {key} differ by {d:e} between tch and PyTorch");
            }
        }
        assert!(r["logits"].as_f64().is_some() && r["values"].as_f64().is_some(), "{kind}: {r}");
        let has_attention = expected[&kind].iter().any(|(n, _)| n == "attention");
        assert_eq!(r["attention"].as_f64().is_some(), has_attention, "{kind}: attention compared: {r}");
        // What omt_torch.save wrote loads back into the Rust network and acts the same.
        let resaved = std::fs::read(dir.join(format!("{}.resaved.safetensors", kind.name()))).unwrap();
        let (back, _) = model_of(&resaved);
        let d = max_diff(&act_all(&back, &obs), &expected[&kind]);
        assert!(d == 0.0, "{kind}: weights saved by omt_torch.save act differently ({d:e})");
    }
    let refusal = report["checkpoint_refused"].as_str().unwrap_or_default();
    assert!(refusal.contains("omt-learner export --checkpoint"), "omt_torch.load on a checkpoint: {refusal}");
}

#[test]
fn random_and_unknown_feature_sizes_are_refused_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config { model: ModelConfig::of(ModelKind::Random), ..Config::default() };
    let run = dir.path().join("random");
    // A random run has no model tensors; one stray tensor keeps the file a readable checkpoint.
    let ckpt = Checkpoint {
        meta: meta(&config),
        model: vec![("x".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)))],
        optimizer: Vec::new(),
    };
    checkpoint::write(&run, &ckpt).unwrap();
    let o = export(&run, &dir.path().join("r.safetensors"), &[]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("random, which has no weights"), "{stderr}");
    assert!(!dir.path().join("r.safetensors").exists());

    // omt-no-scene without --feature-dim and without a readable dataset names the flag.
    let run = write_run(dir.path(), ModelKind::OmtNoScene, 1, false);
    let o = export(&run, &dir.path().join("n.safetensors"), &[]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("--feature-dim"), "{stderr}");
    // A wrong --feature-dim for weights that show the size is refused.
    let run = write_run(dir.path(), ModelKind::Baseline, 1, false);
    let o = export(&run, &dir.path().join("b.safetensors"), &["--feature-dim", "7"]);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && stderr.contains("disagrees"), "{stderr}");
}
