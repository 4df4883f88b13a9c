//! The learner's loss: n-step returns (the reference A3C), V-trace targets (IMPALA), and the A3C loss
//! with its policy, value and entropy terms.
//!
//! Everything works on `[B, T]` tensors: B rollouts of T steps. Episodes may end inside a rollout, so the
//! recursions take two per-step flags instead of assuming one episode per row:
//! - `discounts[t]` = gamma, or 0 when the episode terminated after step t (no bootstrap);
//! - `cont[t]` = 1 when step t+1 of the same row continues the same episode, 0 when step t is the row's
//!   last step or its episode ended after it (terminated or truncated). Where `cont` is 0 the
//!   return bootstraps from `next_values[t]`, the value of step t's successor frame (which a
//!   terminated step multiplies by a zero discount).
//!
//! With these two flags a truncated episode bootstraps, a terminated one does not, and no return or
//! trace ever crosses an episode boundary.

use tch::{Kind, Tensor};

/// The per-step inputs of the return recursions, all `[B, T]` f32 on one device, without gradient.
pub struct Trajectory<'a> {
    /// Rewards (already clipped when the config says so).
    pub rewards: &'a Tensor,
    /// V(x_t) of each step's frame.
    pub values: &'a Tensor,
    /// V of each step's successor frame (the next step's frame, or an episode's final frame).
    pub next_values: &'a Tensor,
    /// gamma, or 0 after a terminating step.
    pub discounts: &'a Tensor,
    /// 1 where the next step continues the same episode, else 0.
    pub cont: &'a Tensor,
}

/// The flags of one row from its `terminated`/`truncated` step flags: `(discounts, cont)` as f32 vectors.
pub fn step_flags(terminated: &[bool], truncated: &[bool], gamma: f64) -> (Vec<f32>, Vec<f32>) {
    let n = terminated.len();
    let discounts = terminated.iter().map(|&t| if t { 0.0 } else { gamma as f32 }).collect();
    let cont = (0..n).map(|t| if t + 1 == n || terminated[t] || truncated[t] { 0.0 } else { 1.0 }).collect();
    (discounts, cont)
}

/// n-step returns: R_t = r_t + d_t * (cont_t ? R_{t+1} : V(x_{t+1})). `[B, T]`.
pub fn n_step_returns(tr: &Trajectory) -> Tensor {
    let steps = tr.rewards.size()[1];
    let mut out: Vec<Tensor> = Vec::with_capacity(steps as usize);
    let mut next_return: Option<Tensor> = None;
    for t in (0..steps).rev() {
        let boot = tr.next_values.select(1, t);
        let next = match &next_return {
            Some(r) => &tr.cont.select(1, t) * r + (1.0 - tr.cont.select(1, t)) * &boot,
            None => boot,
        };
        let r = tr.rewards.select(1, t) + tr.discounts.select(1, t) * next;
        next_return = Some(r.shallow_clone());
        out.push(r);
    }
    out.reverse();
    Tensor::stack(&out, 1)
}

/// V-trace targets and policy-gradient advantages (IMPALA `vtrace.py`, generalised to episode ends
/// inside a row through `cont`).
pub struct VTrace {
    /// Value targets v_s.
    pub vs: Tensor,
    /// Policy-gradient advantages min(rho_bar, rho_t) (r_t + d_t v_{t+1} - V(x_t)).
    pub pg_advantages: Tensor,
}

/// V-trace from the log-probabilities of the taken actions under the behaviour policy (`behaviour_logp`)
/// and the current one (`target_logp`), both `[B, T]`. `rho_clip`/`c_clip` are IMPALA's rho-bar and c-bar.
pub fn vtrace(
    tr: &Trajectory,
    behaviour_logp: &Tensor,
    target_logp: &Tensor,
    rho_clip: f64,
    c_clip: f64,
) -> VTrace {
    let rho = (target_logp - behaviour_logp).exp();
    let clipped_rho = rho.clamp_max(rho_clip);
    let cs = rho.clamp_max(c_clip);
    let deltas = &clipped_rho * (tr.rewards + tr.discounts * tr.next_values - tr.values);
    let steps = tr.rewards.size()[1];
    // vs_minus_v[t] = delta_t + d_t c_t cont_t vs_minus_v[t+1]
    let mut acc: Vec<Tensor> = Vec::with_capacity(steps as usize);
    let mut next: Option<Tensor> = None;
    for t in (0..steps).rev() {
        let mut x = deltas.select(1, t);
        if let Some(n) = &next {
            x += tr.discounts.select(1, t) * cs.select(1, t) * tr.cont.select(1, t) * n;
        }
        next = Some(x.shallow_clone());
        acc.push(x);
    }
    acc.reverse();
    let vs_minus_v = Tensor::stack(&acc, 1);
    let vs = &vs_minus_v + tr.values;
    // v_{t+1}: the next step's target where the episode goes on, the successor's value where it stops.
    let shifted = Tensor::cat(&[vs.narrow(1, 1, steps - 1), tr.next_values.narrow(1, steps - 1, 1)], 1);
    let vs_next = tr.cont * &shifted + (1.0 - tr.cont) * tr.next_values;
    let pg_advantages = &clipped_rho * (tr.rewards + tr.discounts * vs_next - tr.values);
    VTrace { vs, pg_advantages }
}

/// Coefficients of the loss terms.
#[derive(Clone, Copy, Debug)]
pub struct LossCoefs {
    /// Value loss coefficient (reference 0.25).
    pub value: f64,
    /// Entropy bonus coefficient (reference 0.01).
    pub entropy: f64,
}

/// The A3C loss and its parts, each already divided by the number of rollouts B.
pub struct Loss {
    /// policy + value - entropy bonus; backpropagate this.
    pub total: Tensor,
    /// -sum log pi(a_t) A_t.
    pub policy: Tensor,
    /// value_coef * sum (V - target)^2.
    pub value: Tensor,
    /// sum of the policy entropies (reported; the loss subtracts entropy_coef times it).
    pub entropy: Tensor,
}

/// The surrogate of PPO (Schulman 2017) in place of A3C's `log pi(a) A`: the behaviour policy's
/// log-probabilities of the taken actions `[B, T]` and the ratio clip epsilon.
#[derive(Clone, Copy)]
pub struct Surrogate<'a> {
    /// log mu(a_t) of the acting weights.
    pub behaviour_logp: &'a Tensor,
    /// The ratio pi / mu is clipped to 1 +- this.
    pub clip: f64,
}

/// The reference A3C loss over `[B, T]` steps, summed over steps and averaged over rollouts:
/// `logits` `[B, T, 9]` and `values` `[B, T]` with gradient; `actions` `[B, T]` i64; `value_targets` and
/// `advantages` `[B, T]` without gradient (n-step returns and R - V, or V-trace's vs and pg advantages);
/// `mask` `[B, T]` is 1 on real steps and 0 on the padding of rollouts shorter than T, which adds nothing.
/// With `surrogate` the policy term is the clipped PPO objective
/// `-min(rho A, clip(rho, 1 - eps, 1 + eps) A)` with rho = pi(a) / mu(a), as Sample Factory's APPO.
#[allow(clippy::too_many_arguments)]
pub fn actor_critic_loss(
    logits: &Tensor,
    values: &Tensor,
    actions: &Tensor,
    value_targets: &Tensor,
    advantages: &Tensor,
    mask: &Tensor,
    coefs: LossCoefs,
    surrogate: Option<Surrogate>,
) -> Loss {
    let batch = logits.size()[0] as f64;
    let log_probs = logits.log_softmax(-1, Kind::Float);
    let taken = log_probs.gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1);
    let adv = advantages.detach();
    let objective = match surrogate {
        None => taken * &adv,
        Some(s) => {
            let ratio = (taken - s.behaviour_logp).exp();
            let clipped = ratio.clamp(1.0 - s.clip, 1.0 + s.clip);
            (&ratio * &adv).minimum(&(clipped * &adv))
        }
    };
    let policy = -(objective * mask).sum(Kind::Float) / batch;
    let value = coefs.value * ((values - value_targets.detach()).square() * mask).sum(Kind::Float) / batch;
    let step_entropy = -(log_probs.exp() * &log_probs).sum_dim_intlist(-1, false, Kind::Float);
    let entropy = (step_entropy * mask).sum(Kind::Float) / batch;
    let total = &policy + &value - coefs.entropy * &entropy;
    Loss { total, policy, value, entropy }
}

/// Log-probabilities of the taken `actions` `[B, T]` under `logits` `[B, T, 9]`.
pub fn taken_log_probs(logits: &Tensor, actions: &Tensor) -> Tensor {
    logits.log_softmax(-1, Kind::Float).gather(-1, &actions.unsqueeze(-1), false).squeeze_dim(-1)
}

/// The global L2 norm of the gradients of `params` (parameters without one are skipped; 0 if none has
/// one): one pass over each gradient, without a temporary of its size.
pub fn global_grad_norm(params: &[Tensor]) -> f64 {
    tch::no_grad(|| {
        let norms: Vec<Tensor> =
            params.iter().map(|p| p.grad()).filter(|g| g.defined()).map(|g| g.norm()).collect();
        if norms.is_empty() {
            return 0.0;
        }
        Tensor::stack(&norms, 0).norm().double_value(&[])
    })
}

/// The factor that scales gradients of global norm `norm` to at most `max_norm` (PyTorch's
/// `clip_grad_norm_`), or `None` when they are within it; a NaN norm gives `None` (the update's guard
/// refuses it first).
pub fn clip_scale(norm: f64, max_norm: f64) -> Option<f64> {
    let scale = max_norm / (norm + 1e-6);
    (scale < 1.0).then_some(scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(rows: &[&[f32]]) -> Tensor {
        let b = rows.len() as i64;
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Tensor::from_slice(&flat).reshape([b, -1])
    }

    fn close(a: &Tensor, want: &[f32]) {
        close_tol(a, want, 1e-5)
    }

    fn close_tol(a: &Tensor, want: &[f32], tol: f32) {
        let got = Vec::<f32>::try_from(a.flatten(0, -1)).unwrap();
        assert_eq!(got.len(), want.len(), "{got:?} vs {want:?}");
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < tol, "{got:?} vs {want:?}");
        }
    }

    #[test]
    fn n_step_returns_bootstrap_and_stop_at_termination() {
        // gamma 0.5, 4 steps; row 0: no episode end, bootstrap from V(x_4) = 2.
        // R3 = 1 + .5*2 = 2; R2 = 0 + .5*2 = 1; R1 = 1 + .5*1 = 1.5; R0 = 0 + .5*1.5 = 0.75.
        // row 1: terminated after step 1 (its successor value 9 must not count), the new episode's
        // steps 2-3 bootstrap from V = 4: R3 = 1 + 2 = 3; R2 = 1 + 1.5 = 2.5; R1 = 1 + 0 = 1; R0 = 1 + .5 = 1.5.
        let (d0, c0) = step_flags(&[false; 4], &[false; 4], 0.5);
        let (d1, c1) = step_flags(&[false, true, false, false], &[false; 4], 0.5);
        let rewards = t(&[&[0.0, 1.0, 0.0, 1.0], &[1.0, 1.0, 1.0, 1.0]]);
        let values = Tensor::zeros([2, 4], (Kind::Float, tch::Device::Cpu));
        let next_values = t(&[&[7.0, 7.0, 7.0, 2.0], &[7.0, 9.0, 7.0, 4.0]]);
        let (discounts, cont) = (t(&[&d0, &d1]), t(&[&c0, &c1]));
        let tr = Trajectory {
            rewards: &rewards,
            values: &values,
            next_values: &next_values,
            discounts: &discounts,
            cont: &cont,
        };
        close(&n_step_returns(&tr), &[0.75, 1.5, 1.0, 2.0, 1.5, 1.0, 2.5, 3.0]);
    }

    #[test]
    fn truncation_bootstraps_from_the_final_frame() {
        // gamma 0.5; truncated after step 0 with final-frame value 4: R0 = 1 + .5*4 = 3;
        // step 1 starts a new episode and bootstraps from 2: R1 = 0 + 1 = 1.
        let (d, c) = step_flags(&[false, false], &[true, false], 0.5);
        assert_eq!((d.clone(), c.clone()), (vec![0.5, 0.5], vec![0.0, 0.0]));
        let rewards = t(&[&[1.0, 0.0]]);
        let values = t(&[&[0.0, 0.0]]);
        let next_values = t(&[&[4.0, 2.0]]);
        let (discounts, cont) = (t(&[&d]), t(&[&c]));
        let tr = Trajectory {
            rewards: &rewards,
            values: &values,
            next_values: &next_values,
            discounts: &discounts,
            cont: &cont,
        };
        close(&n_step_returns(&tr), &[3.0, 1.0]);
    }

    /// Numbers from `learner/tests/vtrace_reference.py` (a numpy transcription of IMPALA's
    /// `from_importance_weights`, with discounts 0 at the termination), pasted here.
    #[test]
    fn vtrace_matches_the_numpy_reference() {
        let gamma = 0.9;
        let terminated = [false, false, true, false, false];
        let (d, c) = step_flags(&terminated, &[false; 5], gamma);
        let rewards = t(&[&[0.1, -0.2, 1.0, 0.0, 0.5]]);
        let values = t(&[&[0.5, 0.4, 0.8, -0.1, 0.3]]);
        let next_values = t(&[&[0.4, 0.8, 0.6, 0.3, 0.7]]);
        let behaviour = t(&[&[-1.2, -0.7, -2.0, -0.3, -1.0]]);
        let target = t(&[&[-0.9, -1.1, -1.5, -0.2, -1.6]]);
        let (discounts, cont) = (t(&[&d]), t(&[&c]));
        let tr = Trajectory {
            rewards: &rewards,
            values: &values,
            next_values: &next_values,
            discounts: &discounts,
            cont: &cont,
        };
        let v = vtrace(&tr, &behaviour, &target, 1.0, 1.0);
        close_tol(&v.vs, &VS_REF, 1e-4);
        close_tol(&v.pg_advantages, &PG_REF, 1e-4);
    }

    // Output of `python learner/tests/vtrace_reference.py`.
    const VS_REF: [f32; 5] = [0.64099, 0.60110, 1.00000, 0.67996, 0.75551];
    const PG_REF: [f32; 5] = [0.14099, 0.20110, 0.20000, 0.77996, 0.45551];

    #[test]
    fn on_policy_vtrace_is_the_n_step_return() {
        let (d, c) =
            step_flags(&[false, true, false, false, false], &[false, false, false, true, false], 0.7);
        let rewards = t(&[&[0.3, 1.0, -0.01, 0.2, 0.5]]);
        let values = t(&[&[0.1, 0.2, 0.3, 0.4, 0.5]]);
        let next_values = t(&[&[0.2, 5.0, 0.4, 0.9, 0.6]]);
        let logp = t(&[&[-1.0, -2.0, -0.5, -0.1, -3.0]]);
        let (discounts, cont) = (t(&[&d]), t(&[&c]));
        let tr = Trajectory {
            rewards: &rewards,
            values: &values,
            next_values: &next_values,
            discounts: &discounts,
            cont: &cont,
        };
        let v = vtrace(&tr, &logp, &logp, 1.0, 1.0);
        let r = n_step_returns(&tr);
        assert!(v.vs.allclose(&r, 1e-6, 1e-6, false));
    }

    #[test]
    fn loss_terms_match_hand_values() {
        // Uniform logits over 9 actions: log pi = -ln 9, entropy ln 9 per step.
        let logits = Tensor::zeros([1, 2, 9], (Kind::Float, tch::Device::Cpu));
        let values = t(&[&[1.0, 2.0]]);
        let actions = Tensor::from_slice(&[0i64, 8]).reshape([1, 2]);
        let targets = t(&[&[2.0, 0.0]]);
        let adv = t(&[&[1.0, -2.0]]);
        let coefs = LossCoefs { value: 0.25, entropy: 0.01 };
        let l =
            actor_critic_loss(&logits, &values, &actions, &targets, &adv, &t(&[&[1.0, 1.0]]), coefs, None);
        let ln9 = 9f64.ln();
        assert!((l.policy.double_value(&[]) - (ln9 * 1.0 - ln9 * 2.0)).abs() < 1e-5);
        assert!((l.value.double_value(&[]) - 0.25 * (1.0 + 4.0)).abs() < 1e-6);
        assert!((l.entropy.double_value(&[]) - 2.0 * ln9).abs() < 1e-5);
        let total = -ln9 + 1.25 - 0.01 * 2.0 * ln9;
        assert!((l.total.double_value(&[]) - total).abs() < 1e-5);
        // A masked second step leaves only the first step's terms.
        let l =
            actor_critic_loss(&logits, &values, &actions, &targets, &adv, &t(&[&[1.0, 0.0]]), coefs, None);
        assert!((l.policy.double_value(&[]) - ln9).abs() < 1e-5);
        assert!((l.value.double_value(&[]) - 0.25).abs() < 1e-6);
        assert!((l.entropy.double_value(&[]) - ln9).abs() < 1e-5);
    }

    #[test]
    fn gradient_norm_is_clipped_to_the_limit() {
        let p = Tensor::from_slice(&[3.0f32, 4.0]).set_requires_grad(true);
        let q = Tensor::from_slice(&[1.0f32]).set_requires_grad(true);
        (&p * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float).backward();
        // grad = (3, 4) and none for q: norm 5; clip to 1 -> factor 0.2 (1 / (5 + 1e-6)).
        let norm = global_grad_norm(&[p.shallow_clone(), q]);
        assert!((norm - 5.0).abs() < 1e-6);
        assert!((clip_scale(norm, 1.0).unwrap() - 0.2).abs() < 1e-6);
        // Under the limit nothing changes; a NaN norm clips nothing (the guard refuses it).
        assert_eq!(clip_scale(norm, 40.0), None);
        assert_eq!(clip_scale(f64::NAN, 40.0), None);
        assert_eq!(global_grad_norm(&[Tensor::from_slice(&[1.0f32])]), 0.0);
    }

    #[test]
    fn ppo_surrogate_has_a3c_gradient_at_ratio_one_and_none_past_the_clip() {
        let coefs = LossCoefs { value: 0.0, entropy: 0.0 };
        let actions = Tensor::from_slice(&[2i64, 5]).view([1, 2]);
        let targets = t(&[&[0.0, 0.0]]);
        let values = t(&[&[0.0, 0.0]]);
        let adv = t(&[&[1.0, -2.0]]);
        let mask = t(&[&[1.0, 1.0]]);
        let grad_of = |surrogate: Option<f64>, behaviour_shift: f32| {
            let logits = Tensor::from_slice(&[0.3f32, -0.2, 0.5, 0.1, 0.0, -0.4, 0.2, 0.7, -0.1])
                .view([1, 1, 9])
                .repeat([1, 2, 1])
                .set_requires_grad(true);
            let behaviour = taken_log_probs(&logits.detach(), &actions) + f64::from(behaviour_shift);
            let s = surrogate.map(|clip| Surrogate { behaviour_logp: &behaviour, clip });
            let l = actor_critic_loss(&logits, &values, &actions, &targets, &adv, &mask, coefs, s);
            l.total.backward();
            logits.grad()
        };
        // rho = 1: d rho / d theta = d log pi / d theta, the A3C gradient.
        let a3c = grad_of(None, 0.0);
        let ppo = grad_of(Some(0.2), 0.0);
        assert!((&a3c - &ppo).abs().max().double_value(&[]) < 1e-6);
        // mu 1.5x smaller than pi (rho = 1.5 > 1.2): the positive-advantage step is clipped (no gradient),
        // the negative one (rho A < clip(rho) A) still pushes down.
        let clipped = grad_of(Some(0.2), -(1.5f32.ln()));
        assert!(clipped.select(1, 0).abs().max().double_value(&[]) < 1e-7);
        assert!(clipped.select(1, 1).abs().max().double_value(&[]) > 1e-3);
    }
}
