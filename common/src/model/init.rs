//! How a fresh network's weights are drawn (`model.init`), and the policy output's scale.
//!
//! tch's layer constructors draw every linear and convolution weight from a Kaiming-uniform with the
//! ReLU gain, U(±sqrt(6 / fan_in)): about 2.45 times the spread of PyTorch's own default
//! (U(±1 / sqrt(fan_in)), `kaiming_uniform_(a = sqrt(5))`), which is what the reference code's
//! networks start from. Through the five layers between a scene feature and the policy logits the
//! difference compounds: the tch-initialised OMT starts with logits several times larger, a policy far
//! from uniform, and a head whose ReLU units die in the first updates. [`Init::Pytorch`] redraws
//! every variable as PyTorch would have: linear and convolution weights and biases U(±1 / sqrt(fan_in)),
//! the Transformer's matrices Xavier-uniform with zero attention biases (`nn.Transformer` and
//! `nn.MultiheadAttention`'s `_reset_parameters`), LSTM variables U(±1 / sqrt(hidden)), LayerNorms 1
//! and 0. [`Init::Kaiming`] keeps tch's draw (omt before this switch).
//!
//! `model.policy_init_scale` then multiplies the policy layer's weights and zeroes its bias, so the
//! first policy is close to uniform (the small policy-output gain of CleanRL's and Sample Factory's
//! PPO, 0.01); 1 leaves the draw alone. `model.value_init_scale` does the same to the value layer,
//! so the first value estimates are close to 0 rather than noise as large as the returns.

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::Tensor;

/// Which distribution a fresh network's weights come from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    /// PyTorch's defaults, as the reference code's networks start (the paper preset).
    #[default]
    Pytorch,
    /// tch's constructors: Kaiming-uniform with the ReLU gain for linear and convolution weights.
    Kaiming,
}

impl Init {
    /// The config name.
    pub fn name(self) -> &'static str {
        match self {
            Init::Pytorch => "pytorch",
            Init::Kaiming => "kaiming",
        }
    }
}

fn uniform_(t: &Tensor, bound: f64) {
    let mut t = t.shallow_clone();
    let _ = t.uniform_(-bound, bound);
}

fn fan_in(weight: &Tensor) -> f64 {
    let size = weight.size();
    size.iter().skip(1).product::<i64>().max(1) as f64
}

/// Redraws the variables of `vs` by `init` and scales the policy output by `policy_scale` (see the
/// module doc). Variable names are the checkpoint's (`f_v.weight`, `transformer.encoder.layers.0...`).
pub fn apply(vs: &VarStore, init: Init, policy_scale: f64, value_scale: f64) {
    // Only trainable variables: constants such as sp's adjacency and node vectors keep their values.
    let vars: std::collections::HashMap<String, Tensor> =
        vs.variables().into_iter().filter(|(_, t)| t.requires_grad()).collect();
    tch::no_grad(|| {
        if init == Init::Pytorch {
            for (name, t) in &vars {
                pytorch_init(name, t, &vars);
            }
        }
        for (scale, layer) in [(policy_scale, "policy"), (value_scale, "value")] {
            if scale == 1.0 {
                continue;
            }
            for (name, t) in &vars {
                if is_output(name, layer) {
                    let mut t = t.shallow_clone();
                    if name.ends_with("weight") {
                        let _ = t.g_mul_scalar_(scale);
                    } else {
                        let _ = t.zero_();
                    }
                }
            }
        }
    });
}

/// The output layer `layer` (`policy` or `value`): `<layer>.weight` / `<layer>.bias` under any prefix.
fn is_output(name: &str, layer: &str) -> bool {
    let base = name.rsplit('.').nth(1);
    base == Some(layer) && (name.ends_with(".weight") || name.ends_with(".bias"))
}

fn pytorch_init(name: &str, t: &Tensor, vars: &std::collections::HashMap<String, Tensor>) {
    let parts: Vec<&str> = name.split('.').collect();
    let leaf = parts.last().copied().unwrap_or("");
    let in_transformer = parts.first() == Some(&"transformer");
    if parts.iter().any(|p| p.starts_with("norm")) {
        // LayerNorm: weight 1, bias 0, as constructed.
        return;
    }
    if parts.contains(&"lstm") {
        let hidden = vars
            .iter()
            .find(|(n, _)| n.contains("weight_hh"))
            .map_or(1.0, |(_, w)| w.size().get(1).copied().unwrap_or(1) as f64);
        uniform_(t, 1.0 / hidden.sqrt());
        return;
    }
    if in_transformer {
        if t.dim() > 1 {
            let size = t.size();
            let (fan_out, fan_in) = (size[0] as f64, fan_in(t));
            uniform_(t, (6.0 / (fan_in + fan_out)).sqrt());
        } else if leaf == "in_proj_bias" || (leaf == "bias" && parts.contains(&"out_proj")) {
            let mut t = t.shallow_clone();
            let _ = t.zero_();
        } else if leaf == "bias" {
            uniform_(t, 1.0 / sibling_fan_in(name, vars).sqrt());
        }
        return;
    }
    if t.dim() > 1 {
        uniform_(t, 1.0 / fan_in(t).sqrt());
    } else if leaf == "bias" {
        uniform_(t, 1.0 / sibling_fan_in(name, vars).sqrt());
    }
}

/// fan_in of the weight beside a bias (`x.bias` -> `x.weight`).
fn sibling_fan_in(bias: &str, vars: &std::collections::HashMap<String, Tensor>) -> f64 {
    let weight = format!("{}weight", bias.strip_suffix("bias").unwrap_or(bias));
    vars.get(&weight).map_or(1.0, fan_in)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Model, ModelConfig, ModelKind};
    use tch::Device;

    fn bound_of(t: &Tensor) -> f64 {
        t.abs().max().double_value(&[])
    }

    #[test]
    fn pytorch_init_draws_within_pytorch_bounds() {
        tch::manual_seed(1);
        for kind in [ModelKind::Omt, ModelKind::Baseline, ModelKind::BaselineLstm] {
            let config = ModelConfig { kind, memory: 4, init: Init::Pytorch, ..ModelConfig::default() };
            let model = Model::new(&config, 64, Device::Cpu).unwrap();
            let vars = model.var_store().variables();
            for (name, t) in &vars {
                let b = bound_of(t);
                assert!(t.requires_grad(), "{name}: only trainable variables here");
                if name.contains("norm") {
                    continue;
                }
                if name.contains("lstm") {
                    assert!(b <= 1.0 / (512f64).sqrt() + 1e-6, "{name}: {b}");
                } else if name.starts_with("transformer") && t.dim() > 1 {
                    let s = t.size();
                    let xavier = (6.0 / (s[0] as f64 + fan_in(t))).sqrt();
                    assert!(b <= xavier + 1e-6 && b > 0.5 * xavier, "{name}: {b} vs {xavier}");
                } else if t.dim() > 1 {
                    let want = 1.0 / fan_in(t).sqrt();
                    assert!(b <= want + 1e-6 && b > 0.5 * want, "{name}: {b} vs {want}");
                }
            }
            if kind == ModelKind::Omt {
                let in_bias = vars.iter().find(|(n, _)| n.ends_with("in_proj_bias")).unwrap().1;
                assert_eq!(bound_of(in_bias), 0.0);
                // f_v is Linear(64 -> 512): PyTorch bound 1/8, tch's Kaiming bound sqrt(6/64) = 0.31.
                assert!(bound_of(&vars["f_v.weight"]) <= 0.125 + 1e-6);
            }
        }
    }

    #[test]
    fn kaiming_keeps_tch_draw_and_policy_scale_shrinks_the_policy_layer() {
        tch::manual_seed(2);
        let config = ModelConfig { memory: 4, init: Init::Kaiming, ..ModelConfig::default() };
        let model = Model::new(&config, 64, Device::Cpu).unwrap();
        let vars = model.var_store().variables();
        // tch's Kaiming-uniform with the ReLU gain: sqrt(6 / 64) = 0.306, well above PyTorch's 0.125.
        assert!(bound_of(&vars["f_v.weight"]) > 0.2);
        let small = ModelConfig { policy_init_scale: 0.01, ..config };
        let model = Model::new(&small, 64, Device::Cpu).unwrap();
        let v = model.var_store().variables();
        // The policy layer is Linear(300 -> 9): Kaiming bound sqrt(6 / 300) = 0.141, scaled by 0.01.
        // (Tests share libtorch's generator, so bounds are compared, not draws.)
        let kaiming_300 = (6.0f64 / 300.0).sqrt();
        assert!(bound_of(&v["policy.weight"]) <= 0.01 * kaiming_300 + 1e-7);
        assert_eq!(bound_of(&v["policy.bias"]), 0.0);
        // Nothing else is scaled.
        assert!(bound_of(&v["value.weight"]) > 0.5 * kaiming_300);
        let quiet = ModelConfig { value_init_scale: 0.01, ..config };
        let v = Model::new(&quiet, 64, Device::Cpu).unwrap().var_store().variables();
        assert!(bound_of(&v["value.weight"]) <= 0.01 * kaiming_300 + 1e-7);
        assert_eq!(bound_of(&v["value.bias"]), 0.0);
        assert!(bound_of(&v["policy.weight"]) > 0.5 * kaiming_300, "the policy keeps its draw");
    }
}
