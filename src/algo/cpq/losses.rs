//! The paper's CPQ losses (Eq. 10-13) and the tanh-Gaussian actor: the gated reward target,
//! the cost target, the cost-critic loss whose OOD penalty carries gradient into Q_c, the
//! actor loss and the entropy-temperature loss, and Polyak averaging. Every function works on
//! batches: rows are transitions, z is already concatenated to s by the caller.

use crate::nn::whole::WeightGrads;
use crate::nn::{repeat_rows, Activation, Mlp};
use candle_core::{DType, Result, Tensor, Var, D};
use rand_chacha::ChaCha8Rng;

/// A tanh-squashed Gaussian policy: an MLP gives mean and log-std (clamped).
pub struct TanhGaussianActor {
    pub net: Mlp,
    pub act_dim: usize,
    pub log_std_range: [f64; 2],
}

impl TanhGaussianActor {
    /// Layers `[input, hidden..., 2 act]`, ReLU.
    pub fn new(
        input: usize,
        act_dim: usize,
        hidden: &[usize],
        log_std_range: [f64; 2],
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let sizes: Vec<usize> = std::iter::once(input)
            .chain(hidden.iter().copied())
            .chain(std::iter::once(2 * act_dim))
            .collect();
        Ok(TanhGaussianActor {
            net: Mlp::new(&sizes, Activation::Relu, rng, DType::F32)?,
            act_dim,
            log_std_range,
        })
    }

    /// Mean and clamped log-std of the pre-tanh Gaussian, each (n, act).
    pub fn distribution(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.split(&self.net.forward(x)?)
    }

    /// The network's output (n, 2 act) as mean and clamped log-std.
    fn split(&self, out: &Tensor) -> Result<(Tensor, Tensor)> {
        let mean = out.narrow(D::Minus1, 0, self.act_dim)?;
        let log_std = out
            .narrow(D::Minus1, self.act_dim, self.act_dim)?
            .clamp(self.log_std_range[0], self.log_std_range[1])?;
        Ok((mean, log_std))
    }

    /// Reparameterised actions `tanh(mean + std * noise)` and their log-densities (n);
    /// `noise` (n, act) comes from the caller's seeded RNG.
    pub fn sample(&self, x: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mean, log_std) = self.distribution(x)?;
        sample_from(&mean, &log_std, noise)
    }

    /// [`TanhGaussianActor::sample`] with the network as one whole-network node
    /// ([`Mlp::forward_whole`]; in a bf16 network its hidden outputs kept as bf16 bits): the
    /// weights' gradients are not in the loss's store but in the returned [`WeightGrads`],
    /// which the caller adds to it after the backward pass.
    pub fn sample_whole(
        &self,
        x: &Tensor,
        noise: &Tensor,
    ) -> Result<(Tensor, Tensor, WeightGrads)> {
        let (out, weight_grads) = self.net.forward_whole(x, true)?;
        let (mean, log_std) = self.split(&out)?;
        let (action, log_prob) = sample_from(&mean, &log_std, noise)?;
        Ok((action, log_prob, weight_grads))
    }

    /// The detached action of [`TanhGaussianActor::sample`] (n, act), the network run as one
    /// whole-network node with its weights as constants.
    pub fn sample_detached(&self, x: &Tensor, noise: &Tensor) -> Result<Tensor> {
        let (mean, log_std) = self.constant_distribution(x)?;
        Ok(sample_from(&mean, &log_std, noise)?.0)
    }

    /// [`TanhGaussianActor::distribution`] without gradient, through the whole-network node.
    fn constant_distribution(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        self.split(&self.net.forward_whole(&x.detach(), false)?.0)
    }

    /// `k` reparameterised actions per state of `x` (n, in), detached, as (n k, act) in
    /// [`repeat_rows`] order: the network runs once per state, not once per draw (as one
    /// whole-network node, its weights constants), and its mean and log-std are repeated;
    /// `noise` (n k, act).
    pub fn sample_repeated(&self, x: &Tensor, k: usize, noise: &Tensor) -> Result<Tensor> {
        let (mean, log_std) = self.constant_distribution(x)?;
        let repeated = |t: &Tensor| repeat_rows(t, k);
        Ok(sample_from(&repeated(&mean)?, &repeated(&log_std)?, noise)?.0)
    }

    /// The deterministic action `tanh(mean)`.
    pub fn deterministic(&self, x: &Tensor) -> Result<Tensor> {
        self.distribution(x)?.0.tanh()
    }
}

/// `tanh(mean + std * noise)` and its log-densities (n), all (n, act) but the last.
fn sample_from(mean: &Tensor, log_std: &Tensor, noise: &Tensor) -> Result<(Tensor, Tensor)> {
    let u = (mean + (log_std.exp()? * noise)?)?;
    let action = u.tanh()?;
    let log_prob = tanh_gaussian_log_prob(noise, log_std, &action)?;
    Ok((action, log_prob))
}

/// Log-density of `a = tanh(mean + std * noise)`: the Gaussian density of the pre-tanh value
/// (`-noise^2 / 2 - log std - log(2 pi) / 2` per dim) minus `log(1 - a^2 + 1e-6)`, summed (n).
pub fn tanh_gaussian_log_prob(noise: &Tensor, log_std: &Tensor, action: &Tensor) -> Result<Tensor> {
    let gaussian = ((noise.sqr()? * -0.5)? - log_std)? - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let squash = ((1.0 - action.sqr()?)? + 1e-6)?.log()?;
    (gaussian? - squash)?.sum(D::Minus1)
}

/// Polyak averaging `target <- tau * source + (1 - tau) * target`, var by var.
pub fn soft_update(target: &[Var], source: &[Var], tau: f64) -> Result<()> {
    assert_eq!(target.len(), source.len(), "matching var lists");
    for (t, s) in target.iter().zip(source) {
        let mixed = ((s.as_tensor() * tau)? + (t.as_tensor() * (1.0 - tau))?)?;
        t.set(&mixed)?;
    }
    Ok(())
}

/// Eq. 11's target `r + gamma (1 - done) 1{Q_c(s', a') <= b} V(s')`: the bootstrap is zeroed
/// where the next cost value exceeds the budget. All (n, 1); the result is detached.
pub fn gated_reward_target(
    reward: &Tensor,
    done: &Tensor,
    next_cost_value: &Tensor,
    next_value: &Tensor,
    gamma: f64,
    budget: f64,
) -> Result<Tensor> {
    let safe = next_cost_value.le(budget)?.to_dtype(reward.dtype())?;
    let keep = ((1.0 - done)? * safe)?;
    Ok((reward + ((keep * next_value)? * gamma)?)?.detach())
}

/// The cost target `c + gamma_c (1 - done) Q_c'(s', a')`, clamped to `[0, cap]` (detached).
/// `cap` is the largest possible cost-to-go (one unit per remaining step of an episode): with
/// the undiscounted backup, a target above it could only come from an overestimate.
pub fn cost_target(
    cost: &Tensor,
    done: &Tensor,
    next_cost_value: &Tensor,
    gamma_c: f64,
    cap: f64,
) -> Result<Tensor> {
    Ok((cost + (((1.0 - done)? * next_cost_value)? * gamma_c)?)?
        .clamp(0.0, cap)?
        .detach())
}

/// Whether Eq. 10's OOD penalty trains the cost critic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OodPenalty {
    /// Eq. 10 as the paper writes it: the penalty's gradient raises Q_c at OOD actions.
    Active,
    /// The authors' code (and OSRL's CPQ): the penalty is computed without gradient, so it
    /// changes no network.
    Inert,
}

/// Where each task's OOD threshold d_i comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OodThreshold {
    /// The `cvae.ood_quantile` quantile of the score over the task's held-out transitions.
    Calibrated,
    /// The env's Table 6 d (`kl_threshold`; KL score only).
    Table,
}

/// Eq. 10: `mean((Q_c - y_c)^2) - alpha_cpq * mean_k(mask_k * min(Q_c(s, a_k), cap))`.
/// `ood_values` (k, 1) are Q_c at sampled actions, `ood_mask` (k, 1) marks the OOD ones (the
/// expectation over the OOD distribution as a masked mean over all samples, as OSRL's CPQ); the
/// penalty keeps its gradient into Q_c (the authors' code computes it without gradient) until
/// Q_c reaches `cap`, the largest possible cost-to-go: without the cap the penalty is unbounded
/// below and, through the undiscounted backup, drives every cost value to infinity.
/// With `OodPenalty::Inert` the penalty is the same value without gradient.
pub fn cost_critic_loss(
    cost_value: &Tensor,
    target: &Tensor,
    ood_values: &Tensor,
    ood_mask: &Tensor,
    alpha_cpq: f64,
    cap: f64,
    penalty_mode: OodPenalty,
) -> Result<Tensor> {
    let bellman = cost_value.sub(target)?.sqr()?.mean_all()?;
    let ood_values = match penalty_mode {
        OodPenalty::Active => ood_values.clone(),
        OodPenalty::Inert => ood_values.detach(),
    };
    let capped = ood_values.minimum(cap)?;
    let penalty = (capped * ood_mask)?.mean_all()?;
    bellman - (penalty * alpha_cpq)?
}

/// Eq. 13 with the entropy term, as a loss: `mean(alpha log pi - 1{Q_c <= b} Q_r)`.
pub fn actor_loss(
    cost_value: &Tensor,
    reward_value: &Tensor,
    log_prob: &Tensor,
    alpha: f64,
    budget: f64,
) -> Result<Tensor> {
    let safe = cost_value
        .le(budget)?
        .to_dtype(reward_value.dtype())?
        .detach();
    ((log_prob * alpha)? - (safe * reward_value)?.squeeze(D::Minus1)?)?.mean_all()
}

/// SAC's temperature loss `-mean(log_alpha * (log pi + target_entropy))`, log pi detached.
pub fn temperature_loss(log_alpha: &Var, log_prob: &Tensor, target_entropy: f64) -> Result<Tensor> {
    let drive = (log_prob.detach() + target_entropy)?;
    drive.broadcast_mul(log_alpha.as_tensor())?.mean_all()? * -1.0
}
