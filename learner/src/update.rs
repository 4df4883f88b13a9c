//! One learner update: recompute the batch with gradients, build the targets (n-step returns, or V-trace
//! when configured), take the A3C loss, clip the gradient norm, step RMSprop at the scheduled rate.
//!
//! The loss of a batch combines each rollout's summed loss by `a3c.batch_loss`: their sum (default, as
//! IMPALA and TorchBeast sum over batch and time, so a batch of B rollouts steps like B of the
//! reference's one-rollout A3C updates applied at once) or their mean. Either way a batch of one rollout
//! is exactly the reference's per-worker update, and groups of different lengths (episodes that ended
//! early) weigh in by their number of rollouts.

use omt_common::config::{A3cConfig, BatchLoss};
use omt_common::model::{Model, ModelError};
use tch::Tensor;

use crate::a3c::{a3c_loss, clip_grad_norm, n_step_returns, taken_log_probs, vtrace, LossCoefs, Trajectory};
use crate::batcher::Batch;
use crate::rmsprop::RmsProp;

/// What one update did, for the metrics.
#[derive(Clone, Debug, PartialEq)]
pub struct UpdateStats {
    /// Policy loss (over the batch as `a3c.batch_loss` combines it).
    pub policy_loss: f64,
    /// Value loss, coefficient included.
    pub value_loss: f64,
    /// Policy entropy (over the batch as `a3c.batch_loss` combines it).
    pub entropy: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Rollouts in the update.
    pub rollouts: usize,
    /// Environment steps in the update.
    pub steps: usize,
}

/// The trainable variables of `model` by name, for [`RmsProp::new`].
pub fn trainable(model: &Model) -> Vec<(String, Tensor)> {
    model.var_store().variables().into_iter().filter(|(_, t)| t.requires_grad()).collect()
}

/// Applies one update over `groups` (each from `batcher::build`; the learner passes one) with learning
/// rate `lr`.
pub fn update(
    model: &mut Model,
    opt: &mut RmsProp,
    groups: &[Batch],
    a3c: &A3cConfig,
    lr: f64,
) -> Result<UpdateStats, ModelError> {
    let total: usize = groups.iter().map(|g| g.rollouts).sum();
    let coefs = LossCoefs { value: a3c.value_coef, entropy: a3c.entropy_coef };
    opt.zero_grad();
    let (mut policy, mut value, mut entropy, mut steps) = (0.0, 0.0, 0.0, 0);
    for g in groups {
        let out = model.learn_forward(&g.input, true)?;
        let n = g.steps as i64;
        let v = out.values.narrow(1, 0, n);
        let v_det = v.detach();
        let next_v = out.values.narrow(1, 1, n).detach();
        let tr = Trajectory {
            rewards: &g.rewards,
            values: &v_det,
            next_values: &next_v,
            discounts: &g.discounts,
            cont: &g.cont,
        };
        let (targets, advantages) = if a3c.vtrace {
            let target_logp = taken_log_probs(&out.logits.detach(), &g.actions);
            let vt = vtrace(&tr, &g.behaviour_logp, &target_logp, a3c.vtrace_rho_clip, a3c.vtrace_c_clip);
            (vt.vs, vt.pg_advantages)
        } else {
            let returns = n_step_returns(&tr);
            let adv = &returns - &v_det;
            (returns, adv)
        };
        let loss = a3c_loss(&out.logits, &v, &g.actions, &targets, &advantages, &g.mask, coefs);
        // `a3c_loss` averages over the group's rollouts; scale back to the group's share.
        let weight = match a3c.batch_loss {
            BatchLoss::Sum => g.rollouts as f64,
            BatchLoss::Mean => g.rollouts as f64 / total as f64,
        };
        (loss.total * weight).backward();
        policy += loss.policy.double_value(&[]) * weight;
        value += loss.value.double_value(&[]) * weight;
        entropy += loss.entropy.double_value(&[]) * weight;
        steps += g.real_steps;
    }
    let grad_norm = clip_grad_norm(&opt.params(), a3c.grad_clip);
    opt.step(lr);
    model.weights_changed();
    Ok(UpdateStats { policy_loss: policy, value_loss: value, entropy, grad_norm, lr, rollouts: total, steps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::batcher::{build, tests::rollout};
    use omt_common::model::{ModelConfig, ModelKind};
    use tch::Device;

    fn model() -> Model {
        tch::manual_seed(0);
        let config = ModelConfig { kind: ModelKind::Omt, memory: 4, dropout: 0.0, ..ModelConfig::default() };
        Model::new(&config, 4, Device::Cpu).unwrap()
    }

    fn rollouts() -> Vec<omt_common::wire::Rollout> {
        vec![
            rollout(5, 3, false, false, 0.1),
            rollout(3, 1, true, true, 0.2),
            rollout(5, 0, true, false, 0.3),
        ]
    }

    fn groups(model: &Model) -> Vec<Batch> {
        vec![build(&rollouts(), model.context_len(), 4, None, 0.7, true, Device::Cpu).unwrap()]
    }

    #[test]
    fn a_padded_batch_equals_one_group_per_length() {
        tch::set_num_threads(1);
        for (vtrace, batch_loss) in
            [(false, BatchLoss::Sum), (true, BatchLoss::Sum), (false, BatchLoss::Mean)]
        {
            let a3c = A3cConfig { vtrace, batch_loss, ..A3cConfig::default() };
            let mut padded = model();
            // Tests run in parallel and share libtorch's generator: copy the weights rather than reseed.
            let mut grouped = model();
            grouped.var_store_mut().copy(padded.var_store()).unwrap();
            let mut opt = RmsProp::new(trainable(&padded), 0.99, 0.1);
            let gs = groups(&padded);
            let p = update(&mut padded, &mut opt, &gs, &a3c, 1e-3).unwrap();
            let mut opt = RmsProp::new(trainable(&grouped), 0.99, 0.1);
            let rs = rollouts();
            let by_length: Vec<Batch> = [vec![rs[1].clone()], vec![rs[0].clone(), rs[2].clone()]]
                .iter()
                .map(|g| build(g, grouped.context_len(), 4, None, 0.7, true, Device::Cpu).unwrap())
                .collect();
            let g = update(&mut grouped, &mut opt, &by_length, &a3c, 1e-3).unwrap();
            assert_eq!((p.rollouts, p.steps), (g.rollouts, g.steps));
            for (x, y) in [
                (p.policy_loss, g.policy_loss),
                (p.value_loss, g.value_loss),
                (p.entropy, g.entropy),
                (p.grad_norm, g.grad_norm),
            ] {
                assert!((x - y).abs() <= 1e-5 * (1.0 + y.abs()), "vtrace {vtrace}: {p:?} vs {g:?}");
            }
            let other = grouped.var_store().variables();
            for (n, a) in padded.var_store().variables() {
                let d = (&a - &other[&n]).abs().max().double_value(&[]);
                assert!(d < 1e-6, "{n} differs by {d}");
            }
        }
    }

    #[test]
    fn sum_steps_the_batch_size_times_the_mean() {
        tch::set_num_threads(1);
        let base = model();
        let run = |batch_loss| {
            let mut m = model();
            m.var_store_mut().copy(base.var_store()).unwrap();
            let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
            let a3c = A3cConfig { batch_loss, grad_clip: 1e9, ..A3cConfig::default() };
            let gs = groups(&m);
            update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap()
        };
        let (sum, mean) = (run(BatchLoss::Sum), run(BatchLoss::Mean));
        for (s, m) in [
            (sum.policy_loss, mean.policy_loss),
            (sum.value_loss, mean.value_loss),
            (sum.grad_norm, mean.grad_norm),
        ] {
            assert!((s - 3.0 * m).abs() <= 1e-4 * s.abs().max(1e-6), "{sum:?} vs {mean:?}");
        }
    }

    #[test]
    fn updates_change_the_weights_and_lower_the_value_loss() {
        // One intra-op thread: the CI machine has two cores shared with other test binaries, where
        // libtorch's spinning worker threads are much slower than one thread.
        tch::set_num_threads(1);
        for vtrace in [false, true] {
            let mut m = model();
            let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
            let a3c = A3cConfig { vtrace, ..A3cConfig::default() };
            let gs = groups(&m);
            let before: Vec<Tensor> = opt.params().iter().map(|p| p.copy()).collect();
            let first = update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap();
            assert_eq!((first.rollouts, first.steps), (3, 13));
            assert!(first.grad_norm.is_finite() && first.grad_norm > 0.0);
            assert!(opt.params().iter().zip(&before).any(|(p, b)| !p.equal(b)), "no weight moved");
            let mut last = first.clone();
            for _ in 0..12 {
                last = update(&mut m, &mut opt, &gs, &a3c, 3e-3).unwrap();
            }
            // Rewards of +1 per step give returns far above the initial values: fitting them is what the
            // value loss measures, and 12 updates on one fixed batch must make progress.
            assert!(last.value_loss < first.value_loss * 0.8, "vtrace {vtrace}: {first:?} -> {last:?}");
        }
    }
}
