//! Bad encoder weights give errors that name the file and the fix. These
//! tests write their own files, so they need no downloaded weights.

// An integration test: a failed unwrap is a failed test (the workspace denies unwrap elsewhere).
#![allow(clippy::unwrap_used)]

use std::path::Path;

use omt_sim::encoder::{EfficientNetLite0, Encoder, EncoderConfig, RgbImage};
use tch::{Device, Kind, Tensor};

fn config(path: &Path) -> EncoderConfig {
    EncoderConfig { weights: Some(path.to_path_buf()), ..EncoderConfig::default() }
}

fn load_err(path: &Path) -> String {
    Encoder::load(&config(path)).unwrap_err().to_string()
}

/// Correctly named and shaped random EfficientNet-Lite0 weights, with `edit` applied to the list.
fn write_weights(path: &Path, edit: impl FnOnce(&mut Vec<(String, Tensor)>)) {
    tch::manual_seed(1);
    let mut tensors: Vec<(String, Tensor)> = EfficientNetLite0::weight_shapes()
        .into_iter()
        .map(|(name, shape)| {
            let t = if name.ends_with("running_var") {
                Tensor::ones(shape.as_slice(), (Kind::Float, Device::Cpu))
            } else {
                Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu)) * 0.1
            };
            (name, t)
        })
        .collect();
    edit(&mut tensors);
    Tensor::write_safetensors(&tensors, path).unwrap();
}

#[test]
fn a_missing_file_names_the_file_and_the_converter() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nowhere.safetensors");
    let err = load_err(&path);
    assert!(err.contains("nowhere.safetensors") && err.contains("does not exist"), "{err}");
    assert!(err.contains("deploy/convert_efficientnet.py") && err.contains("deploy/setup.sh"), "{err}");
}

#[test]
fn garbage_and_truncated_files_are_reported_as_corrupt() {
    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"this is not a safetensors file at all").unwrap();
    let err = load_err(&garbage);
    assert!(err.contains("garbage.safetensors") && err.contains("cannot be read as safetensors"), "{err}");

    let good = dir.path().join("good.safetensors");
    write_weights(&good, |_| {});
    let bytes = std::fs::read(&good).unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = load_err(&truncated);
    assert!(err.contains("truncated.safetensors") && err.contains("cannot be read"), "{err}");
    assert!(err.contains("deploy/setup.sh"), "{err}");
}

#[test]
fn a_wrong_shape_a_missing_tensor_and_a_non_float_tensor_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("shape.safetensors");
    write_weights(&path, |ts| {
        for (name, t) in ts.iter_mut() {
            if name == "_blocks.3._depthwise_conv.weight" {
                *t = Tensor::zeros([144, 1, 3, 3], (Kind::Float, Device::Cpu));
            }
        }
    });
    let err = load_err(&path);
    assert!(
        err.contains("shape.safetensors")
            && err.contains("_blocks.3._depthwise_conv.weight")
            && err.contains("[144, 1, 5, 5]")
            && err.contains("EfficientNet-Lite0"),
        "{err}"
    );

    let path = dir.path().join("missing.safetensors");
    write_weights(&path, |ts| ts.retain(|(n, _)| n != "_conv_head.weight"));
    let err = load_err(&path);
    assert!(err.contains("missing.safetensors") && err.contains("no tensor `_conv_head.weight`"), "{err}");

    let path = dir.path().join("ints.safetensors");
    write_weights(&path, |ts| {
        for (name, t) in ts.iter_mut() {
            if name == "_bn0.running_mean" {
                *t = Tensor::zeros([32], (Kind::Int64, Device::Cpu));
            }
        }
    });
    let err = load_err(&path);
    assert!(err.contains("_bn0.running_mean") && err.contains("Int64"), "{err}");
}

#[test]
fn correctly_shaped_weights_load_and_encode_any_batch() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("random.safetensors");
    // Extra tensors (the classifier) are allowed, as in the converted file.
    write_weights(&path, |ts| {
        ts.push(("_fc.bias".into(), Tensor::zeros([1000], (Kind::Float, Device::Cpu))))
    });
    let enc = Encoder::load(&config(&path)).unwrap();
    let pixels: Vec<u8> = (0..400 * 300 * 3).map(|i| (i % 251) as u8).collect();
    let views = vec![RgbImage::new(400, 300, &pixels).unwrap(); 3];
    let features = enc.encode_batch(&views).unwrap();
    assert_eq!(features.size(), [3, 1280]);
    assert_eq!(features.kind(), Kind::Float);
    assert!(bool::try_from(features.isfinite().all()).unwrap());
    assert_eq!(enc.info().weights_file, "random.safetensors");
}
