//! Parity of our tch omt with the PyTorch reference built from `torch.nn.Transformer`
//! (`fixtures/gen_omt_parity.py`): same tensor names and shapes as the reference's `state_dict`,
//! and the same logits and values, within 1e-5, for two environments stepped through the actor
//! API with full, wrapped and partly filled memories. Runs without Python (the fixture is
//! committed); rerun the script after changing the reference.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;

use omt_common::model::{ActOptions, Model, ModelConfig, ModelKind, Observations};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Device, Tensor};

const FIXTURE: &[u8] = include_bytes!("fixtures/omt_parity.safetensors");

fn tensor(file: &SafeTensors, name: &str) -> Tensor {
    let view = file.tensor(name).unwrap();
    let data: Vec<f32> =
        view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
    Tensor::from_slice(&data).view(shape.as_slice())
}

/// The script's `fill`: tensor number `index` in name order.
fn fill(name: &str, shape: &[i64], index: usize) -> Vec<f32> {
    let numel: i64 = shape.iter().product();
    let parts: Vec<&str> = name.split('.').collect();
    let fan_in = (numel / shape[0]) as f64;
    (0..numel)
        .map(|i| {
            let s = (i as f64 * 0.7 + index as f64 * 1.3).sin();
            let v = if parts[parts.len() - 1].ends_with("bias") {
                0.1 * s
            } else if parts[parts.len() - 2].starts_with("norm") {
                1.0 + 0.1 * s
            } else {
                s * (3.0 / fan_in).sqrt()
            };
            v as f32
        })
        .collect()
}

#[test]
fn omt_matches_the_pytorch_reference() {
    let file = SafeTensors::deserialize(FIXTURE).unwrap();
    let (_, meta) = SafeTensors::read_metadata(FIXTURE).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let feature_dim: i64 = meta["feature_dim"].parse().unwrap();
    let memory: usize = meta["memory"].parse().unwrap();
    let names: Vec<(String, Vec<i64>)> = serde_json::from_str(&meta["names"]).unwrap();

    let config = ModelConfig { kind: ModelKind::Omt, memory, ..Default::default() };
    let mut model = Model::new(&config, feature_dim, Device::Cpu).unwrap();
    let mut ours: Vec<(String, Vec<i64>)> =
        model.var_store().variables().into_iter().map(|(k, v)| (k, v.size())).collect();
    ours.sort();
    assert_eq!(ours, names, "tensor names/shapes differ from the reference's state_dict");

    let values: Vec<(String, Vec<i64>, Vec<u8>)> = names
        .iter()
        .enumerate()
        .map(|(i, (name, shape))| {
            let bytes = fill(name, shape, i).iter().flat_map(|v| v.to_le_bytes()).collect();
            (name.clone(), shape.clone(), bytes)
        })
        .collect();
    let views: Vec<(String, TensorView)> = values
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), TensorView::new(Dtype::F32, s.iter().map(|&d| d as usize).collect(), b).unwrap())
        })
        .collect();
    let bytes = safetensors::tensor::serialize(views, &Some(HashMap::new())).unwrap();
    model.load_weights(&bytes).unwrap();

    let features = tensor(&file, "features");
    let grids = tensor(&file, "grids");
    let targets = tensor(&file, "targets");
    let starts = tensor(&file, "starts");
    let expected_logits = tensor(&file, "logits");
    let expected_values = tensor(&file, "values");
    let steps = features.size()[0];
    let envs = features.size()[1] as usize;
    let mut state = model.new_actor_state(envs).unwrap();
    let mut worst = 0f64;
    for j in 0..steps {
        let episode_start: Vec<bool> =
            Vec::<f32>::try_from(starts.get(j)).unwrap().iter().map(|&s| s > 0.5).collect();
        let obs = Observations {
            features: &features.get(j),
            grids: &grids.get(j),
            targets: &targets.get(j),
            episode_start: &episode_start,
            dropout_keys: None,
        };
        let out = model.act(&mut state, &obs, ActOptions::default()).unwrap();
        let dl = (&out.logits - expected_logits.get(j)).abs().max().double_value(&[]);
        let dv = (&out.values - expected_values.get(j)).abs().max().double_value(&[]);
        worst = worst.max(dl).max(dv);
        assert!(dl < 1e-5 && dv < 1e-5, "step {j}: logits differ by {dl:e}, values by {dv:e}");
    }
    // The reference's outputs vary across steps, so matching them is not matching a constant.
    assert!(expected_logits.std(true).double_value(&[]) > 1e-3);
    eprintln!("omt parity: worst difference {worst:e} over {steps} steps x {envs} environments");
}
