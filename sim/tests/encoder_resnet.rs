//! The ResNet-50 loader on a torchvision-layout state dict with random weights.
//!
//! `fixtures/encoder/gen_fixture.py` filled torchvision's ResNet-50 names and shapes with seeded
//! random values and recorded a PyTorch forward's 2048-d feature of one image. The 100 MB weights are
//! not committed: this test redraws them bit-for-bit from the same libtorch generator (same seed,
//! order and formulas), checks them against the sums the script recorded, writes them as a
//! safetensors file with torchvision's extra entries (`fc`, `num_batches_tracked`), and loads that
//! file through the user-facing loader.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use omt_sim::encoder::{Encoder, EncoderConfig, EncoderKind, ResNet50, RgbImage};
use tch::{Device, Kind, Tensor};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/encoder");

#[derive(serde::Deserialize)]
struct Meta {
    seed: i64,
    keys: Vec<(String, Vec<i64>)>,
    sums: std::collections::HashMap<String, f64>,
}

/// Mirrors `random_value` in gen_fixture.py.
fn random_value(name: &str, shape: &[i64]) -> Tensor {
    if name.ends_with("num_batches_tracked") {
        return Tensor::zeros(shape, (Kind::Int64, Device::Cpu));
    }
    let x = Tensor::randn(shape, (Kind::Float, Device::Cpu));
    if shape.len() == 4 {
        let fan_in = (shape[1] * shape[2] * shape[3]) as f64;
        return x * (2.0 / fan_in).powf(0.5);
    }
    if name.ends_with("running_var") {
        return x.abs() * 0.2 + 1.0;
    }
    if name.ends_with("weight") && name.starts_with("fc") {
        return x * 0.01;
    }
    if name.ends_with("weight") {
        return x * 0.1 + 1.0;
    }
    x * 0.1
}

fn regenerate() -> Vec<(String, Tensor)> {
    let meta: Meta =
        serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/resnet50_random.json")).unwrap())
            .unwrap();
    tch::manual_seed(meta.seed);
    let tensors: Vec<_> = meta.keys.iter().map(|(n, s)| (n.clone(), random_value(n, s))).collect();
    for (name, t) in &tensors {
        let got = t.to_kind(Kind::Double).sum(Kind::Double).double_value(&[]);
        let want = meta.sums[name];
        assert!(
            (got - want).abs() <= 1e-6 * want.abs().max(1.0),
            "{name}: regenerated sum {got} != {want}: the random draw diverged from gen_fixture.py"
        );
    }
    tensors
}

fn fixture(name: &str) -> Tensor {
    let tensors = Tensor::read_safetensors(format!("{DIR}/resnet50_random.safetensors")).unwrap();
    tensors.into_iter().find(|(n, _)| n == name).unwrap().1
}

#[test]
fn loads_a_torchvision_state_dict_and_matches_pytorch() {
    let tensors = regenerate();
    // The loader reads exactly the torchvision names except the classifier and the counters.
    let wanted = ResNet50::weight_shapes();
    let file_keys: Vec<_> = tensors
        .iter()
        .filter(|(n, _)| !n.starts_with("fc.") && !n.ends_with("num_batches_tracked"))
        .map(|(n, t)| (n.clone(), t.size()))
        .collect();
    let mut sorted = file_keys.clone();
    sorted.sort();
    assert_eq!(sorted, wanted);

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet50.safetensors");
    Tensor::write_safetensors(&tensors, &path).unwrap();
    let enc = Encoder::load(&EncoderConfig::resnet50(&path)).unwrap();
    assert_eq!(enc.feature_dim(), 2048);
    assert_eq!(enc.info().kind, EncoderKind::ResNet50);
    assert_eq!(enc.info().input_size, None, "the paper's encoder sees the full frame");

    let image = fixture("image_64x48");
    let bytes = Vec::<u8>::try_from(image.flatten(0, -1)).unwrap();
    let got = enc.encode_batch(&[RgbImage::new(64, 48, &bytes).unwrap()]).unwrap();
    let want = fixture("features_64x48");
    let err = (&got - &want).abs().max().double_value(&[]) / want.abs().max().double_value(&[]);
    eprintln!("resnet50 random weights: relative error {err:.2e}");
    assert!(err < 1e-4, "relative error {err}");

    // A file with one tensor of the wrong shape is refused, naming the file and the tensor.
    let mut bad = tensors;
    for (name, t) in bad.iter_mut() {
        if name == "layer3.0.conv2.weight" {
            *t = Tensor::zeros([256, 256, 1, 1], (Kind::Float, Device::Cpu));
        }
    }
    let bad_path = dir.path().join("bad.safetensors");
    Tensor::write_safetensors(&bad, &bad_path).unwrap();
    let err = Encoder::load(&EncoderConfig::resnet50(&bad_path)).unwrap_err().to_string();
    assert!(
        err.contains("bad.safetensors")
            && err.contains("layer3.0.conv2.weight")
            && err.contains("[256, 256, 3, 3]"),
        "{err}"
    );
    assert!(err.contains("docs/encoder.md"), "{err}");
}
