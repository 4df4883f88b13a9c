//! RMSprop written on tensors, so that its state (the square averages) can be checkpointed.
//!
//! tch's `nn::Optimizer` keeps its state inside libtorch where it cannot be read back, and a resumed run
//! must continue with the same square averages or its first updates are far too large. The update is
//! PyTorch's `RMSprop` without momentum or centring, as the reference code's shared RMSprop:
//! `s = alpha s + (1 - alpha) g^2; p -= lr g / (sqrt(s) + eps)`.
//!
//! On the CPU the step is one fused pass per parameter (gradient clip, square average, step and the
//! measured sizes together), written in Rust over the tensors' memory, where libtorch needs nine passes
//! over every parameter and two more for the sizes, each reading and writing megabytes
//! (`docs/experiments/speed.md`). It is the same operations in the same order,
//! each rounded once as IEEE 754 rounds it: the square averages equal libtorch's bit for bit, and the
//! weights are within one unit in the last place of them (unit tests), because libtorch's square root
//! goes through MKL's vector math, which is not correctly rounded (1 ulp off in about a fifth of the
//! elements). Elsewhere (CUDA, or a tensor that is not a contiguous f32 one) the step runs the same
//! operations as libtorch calls, in place through one scratch buffer per parameter (made on its first
//! such step, so the fused path holds no second copy of the model).

use tch::Tensor;

/// RMSprop over a fixed, named list of parameters.
pub struct RmsProp {
    params: Vec<(String, Tensor)>,
    square_avg: Vec<Tensor>,
    /// One buffer per parameter for the libtorch step's intermediate values, made on the parameter's first
    /// such step (never checkpointed; the fused pass needs none).
    scratch: Vec<Option<Tensor>>,
    alpha: f64,
    eps: f64,
    /// Whether CPU tensors take the fused pass (default); off, every tensor steps through libtorch calls.
    fused: bool,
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
        let scratch = params.iter().map(|_| None).collect();
        RmsProp { params, square_avg, scratch, alpha, eps, fused: true }
    }

    /// Whether CPU tensors step in one fused pass (the default) or through libtorch calls as on CUDA: a
    /// switch for the optimizer bench and the tests that compare the two.
    pub fn set_fused(&mut self, fused: bool) {
        self.fused = fused;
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
        self.step_inner(lr, None, false);
    }

    /// [`RmsProp::step`] on the gradients scaled by `grad_scale` (the gradient clip's factor; the stored
    /// gradients are read scaled, not changed), also measuring each parameter's step:
    /// `(name, |update|^2, |weights before|^2)` for the parameters that had a gradient (the learner's
    /// update-to-weight ratios).
    pub fn step_measured(&mut self, lr: f64, grad_scale: Option<f64>) -> Vec<(String, f64, f64)> {
        self.step_inner(lr, grad_scale, true)
    }

    fn step_inner(&mut self, lr: f64, grad_scale: Option<f64>, measure: bool) -> Vec<(String, f64, f64)> {
        let mut sizes = Vec::new();
        let k = Coefs {
            // libtorch casts a scalar to the tensor's type before it multiplies or adds: so does this.
            scale: grad_scale.map(|c| c as f32),
            keep: self.alpha as f32,
            new: (1.0 - self.alpha) as f32,
            eps: self.eps as f32,
            lr: lr as f32,
        };
        let fused = self.fused;
        tch::no_grad(|| {
            for (((name, p), s), scratch) in
                self.params.iter_mut().zip(&mut self.square_avg).zip(&mut self.scratch)
            {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let measured = match fusable(p, &g, s).filter(|_| fused) {
                    // SAFETY: `fusable` checked that the three are contiguous f32 CPU tensors of one
                    // size; they are three allocations (a parameter, its gradient and its square
                    // average, made by `new` or `load_state`), so the slices do not overlap, and
                    // nothing else runs on them while the learner's thread steps.
                    Some(n) => unsafe {
                        fused_step(
                            std::slice::from_raw_parts_mut(p.data_ptr() as *mut f32, n),
                            std::slice::from_raw_parts(g.data_ptr() as *const f32, n),
                            std::slice::from_raw_parts_mut(s.data_ptr() as *mut f32, n),
                            &k,
                            measure,
                        )
                    },
                    None => {
                        let scratch = scratch.get_or_insert_with(|| p.zeros_like().detach());
                        tensor_step(p, &g, s, scratch, &k, measure)
                    }
                };
                if measure {
                    sizes.push((name.clone(), measured.0, measured.1));
                }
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

/// The step's constants in the parameters' type.
struct Coefs {
    /// The gradient clip's factor, if it clips.
    scale: Option<f32>,
    /// `alpha` and `1 - alpha`: the weights of the old square average and of the new square.
    keep: f32,
    new: f32,
    eps: f32,
    lr: f32,
}

/// The element count when `p`, `g` and `s` can be stepped by [`fused_step`]: contiguous f32 tensors in
/// CPU memory, of one size.
fn fusable(p: &Tensor, g: &Tensor, s: &Tensor) -> Option<usize> {
    let ok = |t: &Tensor| t.device() == tch::Device::Cpu && t.kind() == tch::Kind::Float && t.is_contiguous();
    let n = p.numel();
    (ok(p) && ok(g) && ok(s) && g.numel() == n && s.numel() == n).then_some(n)
}

/// One parameter's step in one pass: `g' = g c` (c = 1 when it does not clip: exact, so the same as
/// no product), `s = alpha s + (1 - alpha) g'^2`, `p -= lr g' / (sqrt(s) + eps)`, each operation
/// rounded once (no fused multiply-add: Rust does not contract; the square root correctly rounded).
/// Returns `(|update|^2, |p before|^2)` when `measure`.
fn fused_step(p: &mut [f32], g: &[f32], s: &mut [f32], k: &Coefs, measure: bool) -> (f64, f64) {
    const CHUNK: usize = 512;
    let c = k.scale.unwrap_or(1.0);
    let mut update = [0f32; CHUNK];
    let (mut u2, mut w2) = (0.0f64, 0.0f64);
    for ((p, g), s) in p.chunks_mut(CHUNK).zip(g.chunks(CHUNK)).zip(s.chunks_mut(CHUNK)) {
        let update = &mut update[..p.len()];
        for ((u, &g), s) in update.iter_mut().zip(g).zip(s.iter_mut()) {
            let g = g * c;
            *s = *s * k.keep + g * g * k.new;
            *u = g / (s.sqrt() + k.eps) * k.lr;
        }
        if measure {
            u2 += sum_of_squares(update);
            w2 += sum_of_squares(p);
        }
        for (p, u) in p.iter_mut().zip(update.iter()) {
            *p -= *u;
        }
    }
    (u2, w2)
}

/// The sum of squares of `x` in f64, over 8 lanes (so that it vectorises; a metric, so its order of
/// additions is free).
fn sum_of_squares(x: &[f32]) -> f64 {
    let mut lanes = [0.0f64; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(c) {
            *l += f64::from(v) * f64::from(v);
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&v| f64::from(v) * f64::from(v)).sum();
    lanes.iter().sum::<f64>() + tail
}

/// [`fused_step`]'s operations as libtorch calls, in place through `update` (a scratch buffer of the
/// parameter's size): for CUDA and for tensors it cannot take.
fn tensor_step(
    p: &mut Tensor,
    g: &Tensor,
    s: &mut Tensor,
    update: &mut Tensor,
    k: &Coefs,
    measure: bool,
) -> (f64, f64) {
    let g = match k.scale {
        Some(c) => g * f64::from(c),
        None => g.shallow_clone(),
    };
    // s = alpha s + (g^2 (1 - alpha)); update = g / (sqrt(s) + eps) lr, all in `update`.
    let _ = g.square_out(update);
    let _ = update.g_mul_scalar_(f64::from(k.new));
    let _ = s.g_mul_scalar_(f64::from(k.keep));
    let _ = s.g_add_(update);
    let _ = s.sqrt_out(update);
    let _ = update.g_add_scalar_(f64::from(k.eps));
    let _ = g.div_out(update, update);
    let _ = update.g_mul_scalar_(f64::from(k.lr));
    let sizes = if measure {
        (update.norm().double_value(&[]).powi(2), p.norm().double_value(&[]).powi(2))
    } else {
        (0.0, 0.0)
    };
    let _ = p.g_sub_(update);
    sizes
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// The largest distance between `a` and `b` in units in the last place of f32.
    fn ulps(a: &Tensor, b: &Tensor) -> u32 {
        // f32 bits ordered as integers: negative values mirrored below the positive ones.
        let ordered = |x: f32| {
            let b = x.to_bits() as i64;
            if b < 1 << 31 {
                b
            } else {
                (1 << 31) - b
            }
        };
        let (a, b) = (
            Vec::<f32>::try_from(a.flatten(0, -1)).unwrap(),
            Vec::<f32>::try_from(b.flatten(0, -1)).unwrap(),
        );
        assert_eq!(a.len(), b.len());
        a.iter().zip(&b).map(|(&x, &y)| (ordered(x) - ordered(y)).unsigned_abs() as u32).max().unwrap_or(0)
    }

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
    fn the_step_is_the_plain_expression_to_the_last_place() {
        tch::manual_seed(3);
        let shapes: [&[i64]; 4] = [&[7, 5], &[5], &[1], &[40, 50]];
        let params: Vec<Tensor> = shapes
            .iter()
            .map(|s| Tensor::randn(*s, (Kind::Float, tch::Device::Cpu)).set_requires_grad(true))
            .collect();
        let mut plain: Vec<Tensor> = params.iter().map(|p| p.detach().copy()).collect();
        let mut squares: Vec<Tensor> = params.iter().map(|p| p.zeros_like()).collect();
        let named = params.iter().enumerate().map(|(i, p)| (format!("p{i}"), p.shallow_clone())).collect();
        let mut opt = RmsProp::new(named, 0.99, 0.1);
        // The second step clips, as the learner's clip_scale would: the gradient is multiplied in place
        // first in the plain expression, read scaled by the fused step.
        for (step, lr) in [1e-2, 3e-3, 7e-4].into_iter().enumerate() {
            let scale = (step == 1).then_some(0.37);
            opt.zero_grad();
            let loss = params.iter().map(|p| (p * p * (step as f64 + 1.5)).sin().sum(Kind::Float));
            loss.reduce(|a, b| a + b).unwrap().backward();
            for ((p, s), q) in params.iter().zip(&mut squares).zip(&mut plain) {
                let mut g = p.grad().copy();
                if let Some(c) = scale {
                    let _ = g.g_mul_scalar_(c);
                }
                let _ = s.g_mul_scalar_(0.99);
                let _ = s.g_add_(&(g.square() * (1.0 - 0.99)));
                let _ = q.g_sub_(&(&g / (s.sqrt() + 0.1) * lr));
            }
            if step == 1 {
                opt.step_measured(lr, scale);
            } else {
                opt.step(lr);
            }
            for (i, (p, q)) in params.iter().zip(&plain).enumerate() {
                // Up to one unit in the last place per step from libtorch's square root (module doc).
                assert!(ulps(&p.detach(), q) <= step as u32 + 1, "parameter {i} after step {step}");
                assert!(opt.state()[i].1.equal(&squares[i]), "square average {i} after step {step}");
            }
        }
    }

    #[test]
    fn the_fused_pass_and_the_libtorch_calls_agree_to_the_last_place() {
        // The same state through both implementations, with and without a clip factor; 1000 elements
        // cover a full chunk, a partial one and the 8-lane tail of the sizes.
        tch::manual_seed(5);
        let cpu = (Kind::Float, tch::Device::Cpu);
        for scale in [None, Some(0.25f32)] {
            let k = Coefs { scale, keep: 0.99, new: (1.0f64 - 0.99) as f32, eps: 1e-5, lr: 7e-4 };
            let (p0, g) = (Tensor::randn([1000], cpu), Tensor::randn([1000], cpu) * 30.0);
            let s0 = Tensor::rand([1000], cpu);
            let (mut p1, mut s1, mut scratch) = (p0.copy(), s0.copy(), p0.zeros_like());
            let torch = tensor_step(&mut p1, &g, &mut s1, &mut scratch, &k, true);
            let (mut p2, mut s2) = (Vec::<f32>::try_from(&p0).unwrap(), Vec::<f32>::try_from(&s0).unwrap());
            let fused = fused_step(&mut p2, &Vec::<f32>::try_from(&g).unwrap(), &mut s2, &k, true);
            assert!(ulps(&p1, &Tensor::from_slice(&p2)) <= 1, "weights, clip {scale:?}");
            assert!(s1.equal(&Tensor::from_slice(&s2)), "square averages, clip {scale:?}");
            assert!((torch.0 - fused.0).abs() <= 1e-5 * torch.0, "{torch:?} {fused:?}");
            assert!((torch.1 - fused.1).abs() <= 1e-5 * torch.1, "{torch:?} {fused:?}");
        }
    }

    #[test]
    fn a_tensor_the_fused_pass_cannot_take_steps_through_libtorch() {
        let cpu = (Kind::Float, tch::Device::Cpu);
        let g = Tensor::ones([3, 2], cpu).tr();
        let p = Tensor::ones([2, 3], cpu);
        assert_eq!(fusable(&p, &p.ones_like(), &p.zeros_like()), Some(6));
        assert_eq!(fusable(&p, &g, &p.zeros_like()), None, "a transposed gradient");
        assert_eq!(fusable(&p, &p.to_kind(Kind::Double), &p.zeros_like()), None, "f64");
        assert_eq!(fusable(&p, &Tensor::ones([5], cpu), &p.zeros_like()), None, "another size");
    }

    #[test]
    fn measured_step_reports_the_step_and_the_weights_before_it() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = RmsProp::new(vec![("p".into(), p.shallow_clone())], 0.99, 0.1);
        // g = (2, 2): each element steps 0.1 * 2 / 0.3 as in the hand value above.
        (&p * 2.0).sum(Kind::Float).backward();
        let sizes = opt.step_measured(0.1, None);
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
