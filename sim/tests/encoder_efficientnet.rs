//! Parity of the tch EfficientNet-Lite0 with the reference PyTorch package, on the real ImageNet
//! weights that deploy/setup.sh converts (relative error < 1e-4). The expected features were
//! computed by `fixtures/encoder/gen_fixture.py` with PyPI `efficientnet-lite-pytorch`.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;

use omt_sim::encoder::{
    Encoder, EncoderConfig, EncoderKind, Precision, RgbImage, DEFAULT_EFFICIENTNET_WEIGHTS,
    DEFAULT_INPUT_SIZE,
};
use tch::Tensor;

const FIXTURE: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/encoder/efficientnet_lite0_parity.safetensors");

fn fixture(name: &str) -> Tensor {
    let tensors = Tensor::read_safetensors(FIXTURE).expect("read the committed parity fixture");
    tensors.into_iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("fixture has no {name}")).1
}

/// The real weights must exist: CI runs deploy/setup.sh before the tests.
fn encoder(input_size: Option<[usize; 2]>) -> Encoder {
    assert!(
        Path::new(DEFAULT_EFFICIENTNET_WEIGHTS).exists(),
        "the EfficientNet-Lite0 weights {DEFAULT_EFFICIENTNET_WEIGHTS} are missing: run deploy/setup.sh first"
    );
    let config = EncoderConfig { input_size, ..EncoderConfig::default() };
    Encoder::load(&config).expect("load the converted weights")
}

/// Images stored as u8 [N, H, W, 3] -> owned byte buffers with their size.
fn images(t: &Tensor) -> (usize, usize, Vec<Vec<u8>>) {
    let (n, h, w, _) = t.size4().unwrap();
    let per = (h * w * 3) as usize;
    let flat = Vec::<u8>::try_from(t.flatten(0, -1)).unwrap();
    (w as usize, h as usize, (0..n as usize).map(|i| flat[i * per..(i + 1) * per].to_vec()).collect())
}

/// max |a - b| / max |b|, the error relative to the features' scale.
fn rel_error(got: &Tensor, want: &Tensor) -> f64 {
    assert_eq!(got.size(), want.size());
    let diff = (got - want).abs().max().double_value(&[]);
    diff / want.abs().max().double_value(&[])
}

fn check(input_size: Option<[usize; 2]>, images_key: &str, features_key: &str) {
    let enc = encoder(input_size);
    let (w, h, bufs) = images(&fixture(images_key));
    let views: Vec<_> = bufs.iter().map(|b| RgbImage::new(w, h, b).unwrap()).collect();
    let got = enc.encode_batch(&views).unwrap();
    let want = fixture(features_key);
    let err = rel_error(&got, &want);
    eprintln!(
        "{features_key}: relative error {err:.2e} (max |feature| {:.3})",
        want.abs().max().double_value(&[])
    );
    assert!(err < 1e-4, "{features_key}: relative error {err} >= 1e-4");
}

#[test]
fn parity_with_pytorch_at_64x48() {
    check(None, "images_64x48", "features_64x48");
}

#[test]
fn parity_with_pytorch_at_400x300() {
    check(None, "images_400x300", "features_400x300");
}

#[test]
fn parity_with_pytorch_resized_to_the_default_192x144() {
    assert_eq!(DEFAULT_INPUT_SIZE, [192, 144], "the fixture covers the default input size");
    check(Some(DEFAULT_INPUT_SIZE), "images_400x300", "features_400x300_at_192x144");
}

#[test]
fn a_batch_encodes_each_image_as_alone() {
    let enc = encoder(None);
    let (w, h, bufs) = images(&fixture("images_64x48"));
    let views: Vec<_> = bufs.iter().map(|b| RgbImage::new(w, h, b).unwrap()).collect();
    let batch = enc.encode_batch(&views).unwrap();
    for (i, v) in views.iter().enumerate() {
        let alone = enc.encode_batch(std::slice::from_ref(v)).unwrap();
        assert!(rel_error(&alone, &batch.narrow(0, i as i64, 1)) < 1e-5);
    }
    assert_eq!(enc.encode_batch(&[]).unwrap().size(), [0, 1280]);
}

#[test]
fn info_identifies_network_size_and_weights() {
    let enc = encoder(Some(DEFAULT_INPUT_SIZE));
    let info = enc.info();
    assert_eq!(enc.feature_dim(), 1280);
    assert_eq!(info.kind, EncoderKind::EfficientNetLite0);
    assert_eq!(info.weights_file, "efficientnet_lite0.safetensors");
    // The converted file holds every tensor of the package's but the 49 `num_batches_tracked`.
    assert_eq!(info.weights_values, 4_694_073 - 49);
    assert_eq!(info.weights_fnv1a64.len(), 16);
    let v = info.version();
    assert!(
        v.starts_with(
            "efficientnet-lite0 1280-d @192x144 f32 efficientnet_lite0.safetensors (4694024 values"
        ),
        "{v}"
    );
    // The same file loaded again gives the same identity; another input size does not.
    assert_eq!(encoder(Some(DEFAULT_INPUT_SIZE)).info(), info);
    assert_ne!(encoder(None).info(), info);

    // The same tensors written by another writer (no metadata, another header) keep the identity.
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("efficientnet_lite0.safetensors");
    let tensors = Tensor::read_safetensors(DEFAULT_EFFICIENTNET_WEIGHTS).unwrap();
    Tensor::write_safetensors(&tensors, &copy).unwrap();
    assert_ne!(std::fs::read(&copy).unwrap(), std::fs::read(DEFAULT_EFFICIENTNET_WEIGHTS).unwrap());
    let config = EncoderConfig { weights: Some(copy), ..EncoderConfig::default() };
    assert_eq!(Encoder::load(&config).unwrap().info(), info);
}

#[test]
fn bf16_stays_close_to_the_f32_reference() {
    assert!(Path::new(DEFAULT_EFFICIENTNET_WEIGHTS).exists(), "run deploy/setup.sh first");
    let config = EncoderConfig { precision: Precision::Bf16, ..EncoderConfig::default() };
    let enc = Encoder::load(&config).unwrap();
    assert_eq!(enc.info().precision, Precision::Bf16);
    assert!(enc.info().version().contains(" bf16 "));
    let (w, h, bufs) = images(&fixture("images_400x300"));
    let got = enc.encode_batch(&[RgbImage::new(w, h, &bufs[0]).unwrap()]).unwrap();
    assert_eq!(got.kind(), tch::Kind::Float);
    let want = fixture("features_400x300_at_192x144");
    let err = rel_error(&got, &want);
    let cos = (&got * &want).sum(tch::Kind::Double).double_value(&[])
        / (got.norm().double_value(&[]) * want.norm().double_value(&[]));
    eprintln!("bf16 at 192x144: relative error {err:.2e}, cosine {cos:.5}");
    // Not parity: bf16 keeps 8 bits of mantissa; the bounds are what the docs promise.
    assert!(err < 0.1 && cos > 0.999, "relative error {err}, cosine {cos}");
}
