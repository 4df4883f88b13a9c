//! One learner update: recompute the batch with gradients, build the targets (n-step returns, or V-trace
//! when configured), take the A3C loss, clip the gradient norm, step RMSprop at the scheduled rate.
//!
//! The loss of a batch combines each rollout's summed loss by `a3c.batch_loss`: their sum (default, as
//! IMPALA and TorchBeast sum over batch and time, so a batch of B rollouts steps like B of the
//! reference's one-rollout A3C updates applied at once) or their mean. Either way a batch of one rollout
//! is exactly the reference's per-worker update, and groups of different lengths (episodes that ended
//! early) weigh in by their number of rollouts.
//!
//! A guard stands before every optimizer step: when the loss or the global gradient norm is not finite,
//! the step is not taken and [`update`] returns [`UpdateError::NonFinite`]. Without it one bad batch
//! (input that passed the wire's checks, or a run that diverges) writes NaN into every weight and into
//! RMSprop's square averages for good: a NaN norm clips nothing.

use std::collections::BTreeMap;

use omt_common::config::{A3cConfig, BatchLoss};
use omt_common::model::{LearnOutput, Model, ModelError};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::train::a3c::{
    actor_critic_loss, clip_scale, global_grad_norm, n_step_returns, taken_log_probs, vtrace, LossCoefs,
    Surrogate, Trajectory,
};
use crate::train::batcher::Batch;
use crate::train::rmsprop::RmsProp;

/// Why [`update`] did not apply an update.
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// The model refused the batch.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The loss or the gradient norm was NaN or infinite; that optimizer step was not taken (with
    /// `a3c.ppo_epochs`, the steps of earlier epochs, all finite, stay applied).
    #[error("{what} is {value} at optimizer step {step} of the update: the step was skipped (fix: if this repeats, lower optim.lr or a3c.grad_clip, and check what the actors send)")]
    NonFinite {
        /// `"loss"` or `"gradient norm"`.
        what: &'static str,
        /// The value.
        value: f64,
        /// The optimizer step (PPO epoch) it happened at, from 0.
        step: usize,
    },
}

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
    /// Learning-health metrics of the batch (first pass).
    pub health: Health,
}

/// Learning-health metrics of one update, over the batch's real steps (`updates.jsonl` key `health`,
/// drawn by `omt-learner plot`). They make a collapse visible as it happens: a policy that ends every
/// episode at once shows `action_probs[8]` (Done) near 1 and low entropy; a value head that learned
/// nothing an explained variance near 0; dying units a rising `dead_head_units`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Health {
    /// Mean probability of each action (reference order; Done last) under the current weights.
    pub action_probs: Vec<f64>,
    /// Mean policy entropy per step (nats; uniform over 9 actions = 2.197).
    pub entropy_per_step: f64,
    /// 1 - Var(target - V) / Var(target) of the value head against its targets.
    pub explained_variance: f64,
    /// Mean of the policy-gradient advantages (before any normalisation).
    pub advantage_mean: f64,
    /// Standard deviation of the policy-gradient advantages (before any normalisation).
    pub advantage_std: f64,
    /// Global gradient norm after clipping (`grad_norm` is before).
    pub grad_norm_clipped: f64,
    /// Mean of log mu(a) - log pi(a) over the taken actions: how far the acting weights were from the
    /// learner's (0 at no lag and no dropout).
    pub behaviour_log_ratio: f64,
    /// Share of the controller head's hidden ReLU units that are zero on every position of the batch.
    pub dead_head_units: f64,
    /// |step| / |weights| per parameter group (`f_v`, `f_o`, `f_m`, `transformer`, `head`, ...), mean
    /// over the update's optimizer steps.
    pub update_ratio: BTreeMap<String, f64>,
    /// With PPO: share of steps whose ratio was clipped on the last epoch.
    pub clip_fraction: f64,
}

/// The trainable variables of `model` by name, for [`RmsProp::new`].
pub fn trainable(model: &Model) -> Vec<(String, Tensor)> {
    model.var_store().variables().into_iter().filter(|(_, t)| t.requires_grad()).collect()
}

/// The health metrics' parameter group of a variable: its first path segment, with the controller
/// head's three layers as one group `head`.
pub fn param_group(name: &str) -> &str {
    let first = name.split('.').next().unwrap_or(name);
    match first {
        "head" | "policy" | "value" => "head",
        other => other,
    }
}

/// Targets and advantages of one group, fixed from the first pass.
struct Targets {
    value: Tensor,
    advantages: Tensor,
}

fn masked_mean_std(x: &Tensor, mask: &Tensor) -> (f64, f64) {
    let n = mask.sum(Kind::Float).double_value(&[]).max(1.0);
    let mean = (x * mask).sum(Kind::Float).double_value(&[]) / n;
    let var = ((x - mean).square() * mask).sum(Kind::Float).double_value(&[]) / n;
    (mean, var.max(0.0).sqrt())
}

fn targets_of(g: &Batch, values: &Tensor, logits: &Tensor, a3c: &A3cConfig) -> Targets {
    let n = g.steps as i64;
    let v_det = values.narrow(1, 0, n).detach();
    let next_v = values.narrow(1, 1, n).detach();
    let tr = Trajectory {
        rewards: &g.rewards,
        values: &v_det,
        next_values: &next_v,
        discounts: &g.discounts,
        cont: &g.cont,
    };
    let (value, advantages) = if a3c.vtrace {
        let target_logp = taken_log_probs(&logits.detach(), &g.actions);
        let vt = vtrace(&tr, &g.behaviour_logp, &target_logp, a3c.vtrace_rho_clip, a3c.vtrace_c_clip);
        (vt.vs, vt.pg_advantages)
    } else {
        let returns = n_step_returns(&tr);
        let adv = &returns - &v_det;
        (returns, adv)
    };
    Targets { value, advantages }
}

/// Sums of the health metrics over an update's groups, weighted by their real steps.
#[derive(Default)]
struct HealthSums {
    steps: f64,
    probs: Vec<f64>,
    entropy: f64,
    residual_var: f64,
    target_var: f64,
    adv_mean: f64,
    adv_sq: f64,
    log_ratio: f64,
    dead: Option<f64>,
}

impl HealthSums {
    fn add(&mut self, g: &Batch, model: &Model, logits: &Tensor, values: &Tensor, t: &Targets) {
        tch::no_grad(|| {
            let mask = &g.mask;
            let n = mask.sum(Kind::Float).double_value(&[]);
            let log_probs = logits.log_softmax(-1, Kind::Float);
            let probs = log_probs.exp();
            let m3 = mask.unsqueeze(-1);
            let per_action = (&probs * &m3).sum_dim_intlist(&[0i64, 1][..], false, Kind::Double);
            let per_action = Vec::<f64>::try_from(per_action).unwrap_or_default();
            if self.probs.len() < per_action.len() {
                self.probs.resize(per_action.len(), 0.0);
            }
            for (s, p) in self.probs.iter_mut().zip(per_action) {
                *s += p;
            }
            let ent = -(&probs * &log_probs).sum_dim_intlist(-1, false, Kind::Float);
            self.entropy += (ent * mask).sum(Kind::Float).double_value(&[]);
            let v = values.narrow(1, 0, g.steps as i64);
            let (_, res_std) = masked_mean_std(&(&t.value - &v), mask);
            let (_, tgt_std) = masked_mean_std(&t.value, mask);
            self.residual_var += res_std * res_std * n;
            self.target_var += tgt_std * tgt_std * n;
            let (am, asd) = masked_mean_std(&t.advantages, mask);
            self.adv_mean += am * n;
            self.adv_sq += (asd * asd + am * am) * n;
            let taken = log_probs.gather(-1, &g.actions.unsqueeze(-1), false).squeeze_dim(-1);
            self.log_ratio += ((&g.behaviour_logp - taken) * mask).sum(Kind::Float).double_value(&[]);
            if let Some(h) = model.head_hidden() {
                let dead = h.amax([0i64], false).le(0.0).to_kind(Kind::Float).mean(Kind::Float);
                let d = dead.double_value(&[]);
                self.dead = Some(self.dead.map_or(d, |x: f64| x.max(d)));
            }
            self.steps += n;
        })
    }

    fn finish(self, grad_norm: f64, clip: f64) -> Health {
        let n = self.steps.max(1.0);
        let adv_mean = self.adv_mean / n;
        Health {
            action_probs: self.probs.iter().map(|p| p / n).collect(),
            entropy_per_step: self.entropy / n,
            explained_variance: if self.target_var > 0.0 {
                1.0 - self.residual_var / self.target_var
            } else {
                0.0
            },
            advantage_mean: adv_mean,
            advantage_std: (self.adv_sq / n - adv_mean * adv_mean).max(0.0).sqrt(),
            grad_norm_clipped: grad_norm.min(clip),
            behaviour_log_ratio: self.log_ratio / n,
            dead_head_units: self.dead.unwrap_or(0.0),
            update_ratio: BTreeMap::new(),
            clip_fraction: 0.0,
        }
    }
}

/// Adds one optimizer step's per-parameter sizes into per-group ratios.
fn add_ratios(into: &mut BTreeMap<String, (f64, f64)>, sizes: &[(String, f64, f64)]) {
    let mut step: BTreeMap<&str, (f64, f64)> = BTreeMap::new();
    for (name, u, w) in sizes {
        let e = step.entry(param_group(name)).or_default();
        e.0 += u;
        e.1 += w;
    }
    for (group, (u, w)) in step {
        let e = into.entry(group.to_owned()).or_default();
        e.0 += (u / w.max(1e-30)).sqrt();
        e.1 += 1.0;
    }
}

/// Applies one update over `groups` (each from `batcher::build`; the learner passes one) with learning
/// rate `lr`: one A3C step, or with `a3c.ppo_epochs` that many clipped-surrogate steps on the same
/// batch (targets and advantages fixed from the first pass).
pub fn update(
    model: &mut Model,
    opt: &mut RmsProp,
    groups: &[Batch],
    a3c: &A3cConfig,
    lr: f64,
) -> Result<UpdateStats, UpdateError> {
    let total: usize = groups.iter().map(|g| g.rollouts).sum();
    let pass = Pass {
        a3c,
        coefs: LossCoefs { value: a3c.value_coef, entropy: a3c.entropy_coef },
        epochs: a3c.ppo_epochs.max(1),
        rollouts: total,
    };
    let steps: usize = groups.iter().map(|g| g.real_steps).sum();
    let mut targets: Vec<Targets> = Vec::with_capacity(groups.len());
    let mut sums = HealthSums::default();
    let mut ratios: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    let (mut first, mut last) = (EpochSums::default(), EpochSums::default());
    let mut first_norm = 0.0;
    for epoch in 0..pass.epochs {
        opt.zero_grad();
        let mut epoch_sums = EpochSums::default();
        for (i, g) in groups.iter().enumerate() {
            let out = model.learn_forward(&g.input, true)?;
            if epoch == 0 {
                targets.push(pass.targets(g, model, &out, &mut sums));
            }
            pass.backward(g, &out, &targets[i], epoch, &mut epoch_sums);
        }
        let grad_norm = global_grad_norm(&opt.params());
        for (what, value) in [("loss", epoch_sums.loss), ("gradient norm", grad_norm)] {
            if !value.is_finite() {
                opt.zero_grad();
                return Err(UpdateError::NonFinite { what, value, step: epoch });
            }
        }
        if epoch == 0 {
            first_norm = grad_norm;
            first = epoch_sums;
        } else {
            last = epoch_sums;
        }
        // The clip is applied inside the step (one pass over each parameter: `RmsProp`).
        let sizes = opt.step_measured(lr, clip_scale(grad_norm, a3c.grad_clip));
        add_ratios(&mut ratios, &sizes);
        model.weights_changed();
    }
    // The clip fraction is measured in the last epoch (the first when there is one).
    let (clipped, counted) =
        if pass.epochs > 1 { (last.clipped, last.counted) } else { (first.clipped, first.counted) };
    let mut health = sums.finish(first_norm, a3c.grad_clip);
    health.update_ratio = ratios.into_iter().map(|(k, (sum, n))| (k, sum / n.max(1.0))).collect();
    health.clip_fraction = if counted > 0.0 { clipped / counted } else { 0.0 };
    Ok(UpdateStats {
        policy_loss: first.policy,
        value_loss: first.value,
        entropy: first.entropy,
        grad_norm: first_norm,
        lr,
        rollouts: total,
        steps,
        health,
    })
}

/// The settings every group of one [`update`] is trained with.
struct Pass<'a> {
    a3c: &'a A3cConfig,
    coefs: LossCoefs,
    /// Passes over the batch: `a3c.ppo_epochs`, at least 1.
    epochs: usize,
    /// Rollouts in all groups.
    rollouts: usize,
}

/// What one epoch's pass over the groups adds up: the weighted loss and its parts, and (with PPO, in
/// the last epoch) the steps whose ratio was clipped out of those counted.
#[derive(Default)]
struct EpochSums {
    loss: f64,
    policy: f64,
    value: f64,
    entropy: f64,
    clipped: f64,
    counted: f64,
}

impl Pass<'_> {
    /// The value targets and advantages of group `g` from the first pass's outputs (normalised when
    /// `a3c.advantage_norm`), its health sums added to `sums`.
    fn targets(&self, g: &Batch, model: &Model, out: &LearnOutput, sums: &mut HealthSums) -> Targets {
        let mut t = targets_of(g, &out.values, &out.logits, self.a3c);
        sums.add(g, model, &out.logits, &out.values, &t);
        if self.a3c.advantage_norm {
            let (m, sd) = masked_mean_std(&t.advantages, &g.mask);
            t.advantages = (&t.advantages - m) / (sd + 1e-8);
        }
        t
    }

    /// Back-propagates group `g`'s loss in `epoch`, weighted by its share of the batch, into the
    /// gradients; adds the loss (and in the last PPO epoch the clip counts) to `sums`.
    fn backward(&self, g: &Batch, out: &LearnOutput, t: &Targets, epoch: usize, sums: &mut EpochSums) {
        let a3c = self.a3c;
        let v = out.values.narrow(1, 0, g.steps as i64);
        let surrogate = (a3c.ppo_epochs > 0)
            .then_some(Surrogate { behaviour_logp: &g.behaviour_logp, clip: a3c.ppo_clip });
        if epoch + 1 == self.epochs && a3c.ppo_epochs > 0 {
            tch::no_grad(|| {
                let ratio = (taken_log_probs(&out.logits, &g.actions) - &g.behaviour_logp).exp();
                let out_of = (ratio - 1.0).abs().gt(a3c.ppo_clip).to_kind(Kind::Float) * &g.mask;
                sums.clipped += out_of.sum(Kind::Float).double_value(&[]);
                sums.counted += g.mask.sum(Kind::Float).double_value(&[]);
            });
        }
        let loss = actor_critic_loss(
            &out.logits,
            &v,
            &g.actions,
            &t.value,
            &t.advantages,
            &g.mask,
            self.coefs,
            surrogate,
        );
        // The loss averages over the group's rollouts; scale back to the group's share.
        let weight = match a3c.batch_loss {
            BatchLoss::Sum => g.rollouts as f64,
            BatchLoss::Mean => g.rollouts as f64 / self.rollouts as f64,
        };
        let weighted = loss.total * weight;
        sums.loss += weighted.double_value(&[]);
        weighted.backward();
        sums.policy += loss.policy.double_value(&[]) * weight;
        sums.value += loss.value.double_value(&[]) * weight;
        sums.entropy += loss.entropy.double_value(&[]) * weight;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::batcher::{build, tests::rollout};
    use omt_common::model::{ModelConfig, ModelKind, Precision};
    use tch::Device;

    fn model() -> Model {
        let config = ModelConfig { kind: ModelKind::Omt, memory: 4, dropout: 0.0, ..ModelConfig::default() };
        let m = Model::new(&config, 4, Device::Cpu).unwrap();
        // Weights of this seed alone, whatever other tests draw from libtorch's generator meanwhile.
        omt_common::testing::deterministic_weights(&m, 0);
        m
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
                last = update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap();
            }
            // Rewards of +1 per step give returns far above the initial values: fitting them is what the
            // value loss measures, and 12 updates on one fixed batch must make progress (to 0.14-0.16 of
            // the first loss here; at 3e-3 the policy collapsed onto one action now and then and the
            // clipped gradient starved the value head: a flaky failure in CI).
            assert!(last.value_loss < first.value_loss * 0.8, "vtrace {vtrace}: {first:?} -> {last:?}");
        }
    }

    #[test]
    fn health_metrics_describe_the_batch() {
        tch::set_num_threads(1);
        let mut m = model();
        let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
        let gs = groups(&m);
        let h = update(&mut m, &mut opt, &gs, &A3cConfig::default(), 1e-3).unwrap().health;
        assert_eq!(h.action_probs.len(), 9);
        assert!((h.action_probs.iter().sum::<f64>() - 1.0).abs() < 1e-4, "{h:?}");
        assert!(h.entropy_per_step > 0.0 && h.entropy_per_step <= 9f64.ln() + 1e-6, "{h:?}");
        assert!(h.explained_variance <= 1.0 && h.advantage_std > 0.0, "{h:?}");
        assert!((0.0..=1.0).contains(&h.dead_head_units), "{h:?}");
        for group in ["f_v", "f_o", "f_m", "transformer", "head"] {
            let r = h.update_ratio.get(group).copied().unwrap_or(-1.0);
            assert!(r > 0.0 && r < 1.0, "{group}: {r} in {h:?}");
        }
        assert!(h.grad_norm_clipped <= 40.0 && h.grad_norm_clipped > 0.0);
        // The test rollouts carry a uniform behaviour log-prob: their log ratio is log(1/9) - log pi.
        assert!(h.behaviour_log_ratio.is_finite());
    }

    #[test]
    fn advantage_norm_and_ppo_epochs_train_and_report() {
        tch::set_num_threads(1);
        let base = model();
        let run = |a3c: A3cConfig| {
            let mut m = model();
            m.var_store_mut().copy(base.var_store()).unwrap();
            let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
            let gs = groups(&m);
            let stats = update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap();
            (stats, m)
        };
        let (plain, plain_m) = run(A3cConfig::default());
        let (normed, normed_m) = run(A3cConfig { advantage_norm: true, ..A3cConfig::default() });
        // Same first pass, so the same health; a different policy step.
        assert_eq!(plain.health.advantage_mean, normed.health.advantage_mean);
        let moved = |a: &Model, b: &Model| {
            let other = b.var_store().variables();
            a.var_store().variables().iter().any(|(n, t)| !t.equal(&other[n]))
        };
        assert!(moved(&plain_m, &normed_m));
        let (ppo, ppo_m) = run(A3cConfig { ppo_epochs: 3, ..A3cConfig::default() });
        assert!(moved(&plain_m, &ppo_m));
        assert!((0.0..=1.0).contains(&ppo.health.clip_fraction));
        // Three optimizer steps: each group's mean ratio is still a per-step figure.
        assert!(ppo.health.update_ratio["head"] < 1.0);
        assert_eq!((ppo.rollouts, ppo.steps), (plain.rollouts, plain.steps));
    }

    #[test]
    fn a_bf16_update_steps_the_f32_weights_as_the_f32_update_does() {
        // learner.precision = "bf16": the forward and backward in bf16, the weights, their gradients
        // and RMSprop's square averages in f32, and a step close to the f32 one.
        tch::set_num_threads(1);
        let base = model();
        let run = |precision| {
            let mut m = model();
            m.var_store_mut().copy(base.var_store()).unwrap();
            m.set_precision(precision);
            let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
            let gs = groups(&m);
            let stats = update(&mut m, &mut opt, &gs, &A3cConfig::default(), 1e-3).unwrap();
            (stats, m, opt)
        };
        let (f, fm, _) = run(Precision::F32);
        let (b, bm, bopt) = run(Precision::Bf16);
        assert!(bm.var_store().variables().values().all(|v| v.kind() == Kind::Float));
        assert!(bopt.state().iter().all(|(_, s)| s.kind() == Kind::Float));
        assert!(bopt.params().iter().all(|p| p.grad().kind() == Kind::Float));
        for (what, x, y) in
            [("policy loss", f.policy_loss, b.policy_loss), ("value loss", f.value_loss, b.value_loss)]
        {
            assert!((x - y).abs() <= 0.02 * x.abs().max(1e-3), "{what}: f32 {x}, bf16 {y}");
        }
        assert!((f.grad_norm - b.grad_norm).abs() <= 0.05 * f.grad_norm, "{f:?} vs {b:?}");
        // The step of each variable points the f32 step's way.
        let (start, fv, bv) =
            (base.var_store().variables(), fm.var_store().variables(), bm.var_store().variables());
        let (mut dot, mut nf, mut nb) = (0.0, 0.0, 0.0);
        for (name, w) in &start {
            let (sf, sb) = ((&fv[name] - w).to_kind(Kind::Double), (&bv[name] - w).to_kind(Kind::Double));
            dot += (&sf * &sb).sum(Kind::Double).double_value(&[]);
            nf += sf.square().sum(Kind::Double).double_value(&[]);
            nb += sb.square().sum(Kind::Double).double_value(&[]);
        }
        let cosine = dot / (nf * nb).sqrt();
        assert!(cosine > 0.95, "the bf16 step is at cosine {cosine} to the f32 one");
    }

    #[test]
    fn a_non_finite_loss_changes_nothing() {
        // Features that overflow the forward pass (finite on the wire before its bounds) used to
        // make every weight and RMSprop square average NaN in one update.
        tch::set_num_threads(1);
        for ppo_epochs in [0, 2] {
            let mut m = model();
            let mut opt = RmsProp::new(trainable(&m), 0.99, 0.1);
            let a3c = A3cConfig { ppo_epochs, ..A3cConfig::default() };
            let gs = groups(&m);
            update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap();
            let weights: Vec<Tensor> = opt.params().iter().map(|p| p.copy()).collect();
            let state: Vec<Tensor> = opt.state().into_iter().map(|(_, t)| t.copy()).collect();
            let mut poisoned = rollouts();
            poisoned[1].features = omt_common::wire::Floats::F32(vec![1e38; poisoned[1].features.len()]);
            let bad = vec![build(&poisoned, m.context_len(), 4, None, 0.7, true, Device::Cpu).unwrap()];
            let e = update(&mut m, &mut opt, &bad, &a3c, 1e-3).unwrap_err();
            assert!(matches!(e, UpdateError::NonFinite { step: 0, .. }), "{e}");
            assert!(e.to_string().contains("skipped"), "{e}");
            for (p, w) in opt.params().iter().zip(&weights) {
                assert!(p.equal(w), "a weight moved on a skipped update");
            }
            for ((_, s), w) in opt.state().iter().zip(&state) {
                assert!(s.equal(w), "RMSprop state moved on a skipped update");
            }
            // The next good batch trains as before.
            assert!(update(&mut m, &mut opt, &gs, &a3c, 1e-3).unwrap().grad_norm.is_finite());
        }
    }

    #[test]
    fn parameter_groups_follow_the_checkpoint_names() {
        assert_eq!(param_group("f_v.weight"), "f_v");
        assert_eq!(param_group("transformer.encoder.layers.0.linear1.weight"), "transformer");
        for n in ["head.weight", "policy.bias", "value.weight"] {
            assert_eq!(param_group(n), "head");
        }
    }
}
