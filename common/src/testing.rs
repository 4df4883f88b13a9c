//! Deterministic draws for tests: libtorch has one random generator per process, and tests run in
//! parallel threads, so `tch::manual_seed` does not fix what a test draws (another test's draws can
//! interleave). These helpers draw from a SplitMix64 stream of their own seed instead.

use tch::Tensor;

use crate::model::Model;

/// U(0, 1) values of `shape` from a SplitMix64 stream of `seed`: the same on every run.
pub fn uniform(shape: &[i64], seed: u64) -> Tensor {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
    let n: i64 = shape.iter().product();
    let values: Vec<f32> = (0..n)
        .map(|_| {
            let z = crate::hash::splitmix64(state);
            state = state.wrapping_add(crate::hash::GOLDEN);
            (z >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect();
    Tensor::from_slice(&values).view(shape)
}

/// Redraws every variable of `model` that is not constant at creation (LayerNorm's ones, zeroed
/// biases and sp's graph constants keep their values; so does a one-element variable at 0) from U(+-1 / sqrt(fan_in)) of a stream of
/// `seed`, in name order: the model's weights then depend on `seed` alone.
pub fn deterministic_weights(model: &Model, seed: u64) {
    let mut vars: Vec<(String, Tensor)> = model.var_store().variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    tch::no_grad(|| {
        for (i, (_, v)) in vars.iter_mut().enumerate() {
            // A one-element variable is "constant" by that test; it is redrawn unless it is 0 (a
            // zeroed bias), so that a drawn one (the value layer's bias) depends on `seed` too.
            let drawn = if v.numel() == 1 {
                v.double_value(&[0]) != 0.0
            } else {
                v.numel() > 1 && (v.max() - v.min()).double_value(&[]) != 0.0
            };
            if !drawn {
                continue;
            }
            let size = v.size();
            let fan_in: i64 = if size.len() >= 2 { size[1..].iter().product() } else { size[0] };
            let bound = 1.0 / (fan_in as f64).sqrt();
            let fresh = (uniform(&size, seed * 1000 + i as u64) * 2.0 - 1.0) * bound;
            v.copy_(&fresh);
        }
    });
}
