//! RMSprop written on tensors, so that its state (the square averages) can be checkpointed.
//!
//! tch's `nn::Optimizer` keeps its state inside libtorch where it cannot be read back, and a resumed run
//! must continue with the same square averages or its first updates are far too large. The update is
//! PyTorch's `RMSprop` without momentum or centring, as the reference code's shared RMSprop:
//! `s = alpha s + (1 - alpha) g^2; p -= lr g / (sqrt(s) + eps)`.
//!
//! The step runs in place through one scratch buffer per parameter, kept across updates: the same
//! operations in the same order as the plain expression (bit for bit, unit test), without its six
//! temporaries of every parameter's size per update (fresh allocations of megabytes each, whose pages
//! the kernel faults in again every time: `docs/training.md`, "Where the update's time goes").

use tch::Tensor;

/// RMSprop over a fixed, named list of parameters.
pub struct RmsProp {
    params: Vec<(String, Tensor)>,
    square_avg: Vec<Tensor>,
    /// One buffer per parameter for the step's intermediate values (never checkpointed).
    scratch: Vec<Tensor>,
    alpha: f64,
    eps: f64,
}

/// A checkpoint's square averages do not fit the model.
#[derive(Debug, thiserror::Error)]
#[error("optimizer state does not fit the model: {0} (fix: resume with the same `model` config, or start a new run)")]
pub struct StateMismatch(pub String);

impl RmsProp {
    /// An optimizer over `params` (name, trainable tensor), with zero square averages.
    pub fn new(mut params: Vec<(String, Tensor)>, alpha: f64, eps: f64) -> RmsProp {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let square_avg = params.iter().map(|(_, p)| p.zeros_like().detach()).collect();
        let scratch = params.iter().map(|(_, p)| p.zeros_like().detach()).collect();
        RmsProp { params, square_avg, scratch, alpha, eps }
    }

    /// The parameters, sorted by name.
    pub fn params(&self) -> Vec<Tensor> {
        self.params.iter().map(|(_, p)| p.shallow_clone()).collect()
    }

    /// Clears every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One update with learning rate `lr`; parameters without a gradient are left alone.
    pub fn step(&mut self, lr: f64) {
        self.step_inner(lr, false);
    }

    /// [`RmsProp::step`], also measuring each parameter's step: `(name, |update|^2, |weights before|^2)`
    /// for the parameters that had a gradient (the learner's update-to-weight ratios).
    pub fn step_measured(&mut self, lr: f64) -> Vec<(String, f64, f64)> {
        self.step_inner(lr, true)
    }

    fn step_inner(&mut self, lr: f64, measure: bool) -> Vec<(String, f64, f64)> {
        let mut sizes = Vec::new();
        tch::no_grad(|| {
            for (((name, p), s), update) in
                self.params.iter_mut().zip(&mut self.square_avg).zip(&mut self.scratch)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                // s = alpha s + (g^2 (1 - alpha)); update = g / (sqrt(s) + eps) lr, all in `update`.
                let _ = g.square_out(update);
                let _ = update.g_mul_scalar_(1.0 - self.alpha);
                let _ = s.g_mul_scalar_(self.alpha);
                let _ = s.g_add_(update);
                let _ = s.sqrt_out(update);
                let _ = update.g_add_scalar_(self.eps);
                let _ = g.div_out(update, update);
                let _ = update.g_mul_scalar_(lr);
                if measure {
                    // One fused reduction each (a fraction of the step's own cost).
                    let u = update.norm().double_value(&[]).powi(2);
                    let w = p.norm().double_value(&[]).powi(2);
                    sizes.push((name.clone(), u, w));
                }
                let _ = p.g_sub_(update);
            }
        });
        sizes
    }

    /// The state to checkpoint: `(parameter name, square average)`, sorted by name.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        self.params.iter().zip(&self.square_avg).map(|((n, _), s)| (n.clone(), s.shallow_clone())).collect()
    }

    /// Restores square averages saved by [`RmsProp::state`]; every parameter must be present with its shape.
    pub fn load_state(&mut self, state: &[(String, Tensor)]) -> Result<(), StateMismatch> {
        if state.len() != self.params.len() {
            return Err(StateMismatch(format!(
                "{} buffers saved, {} parameters now",
                state.len(),
                self.params.len()
            )));
        }
        for (name, saved) in state {
            let Some(i) = self.params.iter().position(|(n, _)| n == name) else {
                return Err(StateMismatch(format!("no parameter {name:?}")));
            };
            if saved.size() != self.params[i].1.size() {
                return Err(StateMismatch(format!(
                    "{name:?} is {:?} now, {:?} saved",
                    self.params[i].1.size(),
                    saved.size()
                )));
            }
            let device = self.params[i].1.device();
            self.square_avg[i] = saved.to_device(device).to_kind(tch::Kind::Float).detach();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn one_step_matches_the_hand_value() {
        let p = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        let mut opt = RmsProp::new(vec![("p".into(), p.shallow_clone())], 0.99, 0.1);
        // loss = 2 p -> g = 2; s = 0.01 * 4 = 0.04; p -= 0.1 * 2 / (0.2 + 0.1) = 2/3 * 0.1.
        (&p * 2.0).sum(Kind::Float).backward();
        opt.step(0.1);
        assert!((p.double_value(&[0]) - (1.0 - 0.2 / 0.3)).abs() < 1e-6);
        assert!((opt.state()[0].1.double_value(&[0]) - 0.04).abs() < 1e-7);
        // Second step, same gradient after zero_grad: s = 0.99*0.04 + 0.04 = 0.0796.
        opt.zero_grad();
        (&p * 2.0).sum(Kind::Float).backward();
        opt.step(0.1);
        let expect = 1.0 - 0.2 / 0.3 - 0.2 / (0.0796f64.sqrt() + 0.1);
        assert!((p.double_value(&[0]) - expect).abs() < 1e-6);
    }

    #[test]
    fn the_in_place_step_is_the_plain_expression_bit_for_bit() {
        tch::manual_seed(3);
        let shapes: [&[i64]; 3] = [&[7, 5], &[5], &[1]];
        let params: Vec<Tensor> = shapes
            .iter()
            .map(|s| Tensor::randn(*s, (Kind::Float, tch::Device::Cpu)).set_requires_grad(true))
            .collect();
        let mut plain: Vec<Tensor> = params.iter().map(|p| p.detach().copy()).collect();
        let mut squares: Vec<Tensor> = params.iter().map(|p| p.zeros_like()).collect();
        let named = params.iter().enumerate().map(|(i, p)| (format!("p{i}"), p.shallow_clone())).collect();
        let mut opt = RmsProp::new(named, 0.99, 0.1);
        for (step, lr) in [1e-2, 3e-3, 7e-4].into_iter().enumerate() {
            opt.zero_grad();
            let loss = params.iter().map(|p| (p * p * (step as f64 + 1.5)).sin().sum(Kind::Float));
            loss.reduce(|a, b| a + b).unwrap().backward();
            for ((p, s), q) in params.iter().zip(&mut squares).zip(&mut plain) {
                let g = p.grad();
                let _ = s.g_mul_scalar_(0.99);
                let _ = s.g_add_(&(g.square() * (1.0 - 0.99)));
                let _ = q.g_sub_(&(&g / (s.sqrt() + 0.1) * lr));
            }
            if step == 1 {
                opt.step_measured(lr);
            } else {
                opt.step(lr);
            }
            for (i, (p, q)) in params.iter().zip(&plain).enumerate() {
                assert!(p.detach().equal(q), "parameter {i} after step {step}");
                assert!(opt.state()[i].1.equal(&squares[i]), "square average {i} after step {step}");
            }
        }
    }

    #[test]
    fn measured_step_reports_the_step_and_the_weights_before_it() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = RmsProp::new(vec![("p".into(), p.shallow_clone())], 0.99, 0.1);
        // g = (2, 2): each element steps 0.1 * 2 / 0.3 as in the hand value above.
        (&p * 2.0).sum(Kind::Float).backward();
        let sizes = opt.step_measured(0.1);
        assert_eq!(sizes.len(), 1);
        let (name, u, w) = &sizes[0];
        assert_eq!(name, "p");
        assert!((u - 2.0 * (0.2f64 / 0.3).powi(2)).abs() < 1e-6, "{u}");
        assert!((w - 5.0).abs() < 1e-6, "{w}");
    }

    #[test]
    fn state_round_trips_and_mismatches_are_named() {
        let p = Tensor::ones([2, 3], (Kind::Float, tch::Device::Cpu)).set_requires_grad(true);
        let mut opt = RmsProp::new(vec![("w".into(), p.shallow_clone())], 0.99, 0.1);
        p.sum(Kind::Float).backward();
        opt.step(0.01);
        let saved: Vec<(String, Tensor)> = opt.state().into_iter().map(|(n, t)| (n, t.copy())).collect();
        let mut fresh = RmsProp::new(vec![("w".into(), p.shallow_clone())], 0.99, 0.1);
        fresh.load_state(&saved).unwrap();
        assert!(fresh.state()[0].1.equal(&saved[0].1));
        let wrong = vec![("w".to_string(), Tensor::zeros([3], (Kind::Float, tch::Device::Cpu)))];
        assert!(fresh.load_state(&wrong).unwrap_err().to_string().contains("\"w\""));
        let other = vec![("v".to_string(), Tensor::zeros([2, 3], (Kind::Float, tch::Device::Cpu)))];
        assert!(fresh.load_state(&other).is_err());
    }
}
