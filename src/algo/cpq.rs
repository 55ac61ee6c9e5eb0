//! The pieces of context-conditioned CPQ (SPEC section 7, paper Eq. 10-13): the tanh-Gaussian
//! actor, Polyak averaging, the gated reward target, the cost-critic loss whose OOD penalty
//! carries gradient into Q_c, the actor loss and the entropy-temperature loss. Every function
//! works on batches: rows are transitions, z is already concatenated to s by the caller.

use crate::algo::cvae::OodDetector;
use crate::config::check;
use crate::nn::adam::Adam;
use crate::nn::parallel::{run_tasks, shard_ranges, summed_grads, Task};
use crate::nn::{Activation, Mlp};
use candle_core::{backprop::GradStore, DType, Result, Tensor, Var, D};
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
        let out = self.net.forward(x)?;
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
        let u = (&mean + (log_std.exp()? * noise)?)?;
        let action = u.tanh()?;
        let log_prob = tanh_gaussian_log_prob(noise, &log_std, &action)?;
        Ok((action, log_prob))
    }

    /// The deterministic action `tanh(mean)`.
    pub fn deterministic(&self, x: &Tensor) -> Result<Tensor> {
        self.distribution(x)?.0.tanh()
    }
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

pub use crate::algo::cvae::ood_mask;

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

/// CPQ hyper-parameters (SPEC section 7).
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct CpqConfig {
    pub hidden: Vec<usize>,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub gamma: f64,
    /// Discount of the cost critic's backup (1: undiscounted).
    pub cost_gamma: f64,
    pub tau: f64,
    pub log_std_range: [f64; 2],
    /// Weight of the OOD penalty of Eq. 10.
    pub alpha_cpq: f64,
    /// Policy samples per state checked for OOD (and CQL's repeated actions).
    pub ood_samples: usize,
    /// CQL regulariser weight on the reward critics; 0 disables it.
    pub cql_weight: f64,
    /// The env's Table 6 KL threshold d (nats, summed over the CVAE's latent dims), used
    /// where `ood_threshold = "table"`.
    pub kl_threshold: f64,
    /// Where each task's OOD threshold comes from.
    pub ood_threshold: OodThreshold,
    /// Whether the OOD penalty trains the cost critic.
    pub ood_penalty: OodPenalty,
    /// Transitions per update batch.
    pub batch_size: usize,
    pub epochs: usize,
    /// Steps per epoch; each step updates every training task once.
    pub steps_per_epoch: usize,
    /// Deterministic evaluation episodes per task after each epoch.
    pub eval_episodes: usize,
    /// An epoch whose mean actor or critic loss exceeds this in magnitude (or is not finite)
    /// stops training as diverged.
    pub divergence_bound: f64,
    /// Precision of the actor's and critics' matrix products.
    #[serde(default, skip_serializing_if = "crate::nn::Precision::is_fp32")]
    pub precision: crate::nn::Precision,
}

impl CpqConfig {
    /// A lower bound of the memory (bytes) one update's activations take for inputs of
    /// `input` values per row (state and embedding) and `act` action values: each of the
    /// batch's rows and its `ood_samples` sampled actions (plus the next state's) passes
    /// forward and backward through the actor, the two reward critics, the cost critic and
    /// the CVAE, each holding at least one float per unit of every layer.
    pub fn update_bytes_at_least(&self, input: usize, act: usize) -> f64 {
        let (rows, units) = self.update_rows_units(input, act);
        rows as f64 * units as f64 * 5.0 * 2.0 * 4.0
    }

    /// The rows one update passes through each network (the batch with its sampled and next
    /// actions) and the units a row meets in one network (inputs, layers, output).
    pub fn update_rows_units(&self, input: usize, act: usize) -> (usize, usize) {
        let units = input + act + self.hidden.iter().sum::<usize>() + 1;
        (self.batch_size * (self.ood_samples + 2), units)
    }

    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let bad = |k: &str, m: &str| Err((k.to_string(), m.to_string()));
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden", "needs one or more non-zero sizes");
        }
        check::positive(&[
            ("actor_lr", self.actor_lr),
            ("critic_lr", self.critic_lr),
            ("alpha_lr", self.alpha_lr),
        ])?;
        if !(0.0..=1.0).contains(&self.gamma) {
            return bad("gamma", "must be in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.cost_gamma) {
            return bad("cost_gamma", "must be in [0, 1]");
        }
        if !(self.tau > 0.0 && self.tau <= 1.0) {
            return bad("tau", "must be in (0, 1]");
        }
        if self.log_std_range[0] >= self.log_std_range[1] {
            return bad("log_std_range", "must be [low, high] with low < high");
        }
        check::non_negative(&[
            ("alpha_cpq", self.alpha_cpq),
            ("cql_weight", self.cql_weight),
            ("kl_threshold", self.kl_threshold),
        ])?;
        check::positive(&[("divergence_bound", self.divergence_bound)])?;
        check::counts(&[
            ("ood_samples", self.ood_samples),
            ("batch_size", self.batch_size),
            ("epochs", self.epochs),
            ("steps_per_epoch", self.steps_per_epoch),
            ("eval_episodes", self.eval_episodes),
        ])
    }
}

/// One batch of transitions with their context embedding; rows (n, ·).
pub struct CpqBatch {
    /// `[s, z]` and `[s', z]` (n, obs + latent).
    pub x: Tensor,
    pub x_next: Tensor,
    /// s alone (n, obs), for the CVAE.
    pub obs: Tensor,
    pub actions: Tensor,
    /// (n, 1) each.
    pub rewards: Tensor,
    pub costs: Tensor,
    /// 1 where the transition ended in a failure (n, 1): the reward critics bootstrap through
    /// time-limit ends.
    pub dones: Tensor,
    /// 1 where the trajectory ended there, by failure or time limit (n, 1): the cost critic's
    /// cost-to-go is the cost until the episode ends, the quantity the budget b bounds.
    pub episode_ends: Tensor,
    /// The embedding (1, latent) that `x` and `x_next` were built from, as a leaf, when an
    /// encoder learns through the critics (CORRO's aggregator, PEARL):
    /// [`CpqLearner::update_with_z_grad`] then returns the critics' gradient with respect to
    /// it. `None` when z is a constant of the update (COSTA, FOCAL, Vanilla).
    pub z: Option<Var>,
}

/// What one update measured.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct CpqMetrics {
    pub actor_loss: f64,
    pub reward_critic_loss: f64,
    pub cost_critic_loss: f64,
    pub alpha: f64,
    /// Share of sampled policy actions the CVAE flagged as OOD.
    pub ood_share: f64,
    /// Share of batch states whose policy action the cost critic deems safe (Q_c <= b): only
    /// those carry the reward's gradient into the actor.
    pub safe_share: f64,
    /// Mean cost critic value Q_c(s, a_pi) of the policy's actions.
    pub policy_cost_value: f64,
}

/// The CPQ learner: actor, two reward critics, a cost critic, their targets, optimisers and
/// the entropy temperature. The frozen CVAE of the batch's task comes with each update.
pub struct CpqLearner {
    pub actor: TanhGaussianActor,
    pub critics: [Mlp; 3],
    pub targets: [Mlp; 3],
    pub log_alpha: Var,
    /// Episode cost budget b that the cost critic's values are compared with.
    pub budget: f64,
    /// Largest possible cost-to-go (the episode length: at most one unit of cost per step).
    pub cost_cap: f64,
    pub config: CpqConfig,
    /// Threads for an update's work: the two row shards' sides, then their four losses each
    /// (1: in turn).
    pub threads: usize,
    actor_opt: Adam,
    /// One Adam per reward critic (element-wise, so the same as one over both).
    reward_opts: [Adam; 2],
    cost_opt: Adam,
    alpha_opt: Adam,
}

fn critic_input(x: &Tensor, a: &Tensor) -> Result<Tensor> {
    Tensor::cat(&[x, a], D::Minus1)
}

/// A (rows, cols) f32 matrix of N(0, 1) draws, or of U(-1, 1) draws when `uniform`.
fn random_matrix(rng: &mut ChaCha8Rng, rows: usize, cols: usize, uniform: bool) -> Result<Tensor> {
    let v: Vec<f32> = (0..rows * cols)
        .map(|_| {
            if uniform {
                rand::Rng::random_range(rng, -1.0f32..1.0)
            } else {
                rand::Rng::sample(rng, rand_distr::StandardNormal)
            }
        })
        .collect();
    Tensor::from_vec(v, (rows, cols), &candle_core::Device::Cpu)
}

/// `x` repeated `k` times row by row: (n, w) -> (n k, w).
fn repeat_rows(x: &Tensor, k: usize) -> Result<Tensor> {
    let (n, w) = x.dims2()?;
    x.unsqueeze(1)?.broadcast_as((n, k, w))?.reshape((n * k, w))
}

/// Row shards of a CPQ update: its batch's states in this many equal ranges, computed
/// independently (on up to [`CpqLearner::threads`] threads) and their gradients summed in
/// shard order, so an update's result does not depend on the thread count and two threads
/// get equal work whichever loss is the heaviest.
const SHARDS: usize = 2;

/// One row range of a batch: its states and, for the OOD and CQL samples, each repeated k
/// times.
struct Shard {
    start: usize,
    len: usize,
    x: Tensor,
    x_next: Tensor,
    obs: Tensor,
    actions: Tensor,
    rewards: Tensor,
    costs: Tensor,
    dones: Tensor,
    episode_ends: Tensor,
    /// `x` with every row repeated k times (len k, obs + latent).
    xr: Tensor,
}

impl Shard {
    /// The rows `range` of the batch `b`, with `k` samples per state.
    fn of(b: &CpqBatch, range: std::ops::Range<usize>, k: usize) -> Result<Shard> {
        let (start, len) = (range.start, range.len());
        let cut = |t: &Tensor| t.narrow(0, start, len);
        let x = cut(&b.x)?;
        Ok(Shard {
            start,
            len,
            xr: repeat_rows(&x, k)?,
            x,
            x_next: cut(&b.x_next)?,
            obs: cut(&b.obs)?,
            actions: cut(&b.actions)?,
            rewards: cut(&b.rewards)?,
            costs: cut(&b.costs)?,
            dones: cut(&b.dones)?,
            episode_ends: cut(&b.episode_ends)?,
        })
    }

    /// Its share of the batch's `n` states: a mean over the shard times this is its part of
    /// the mean over the batch.
    fn share(&self, n: usize) -> f64 {
        self.len as f64 / n as f64
    }
}

/// What a shard's first phase gives: the current-state samples with their OOD mask, or the
/// next-state side (both targets' values and CQL's next-state actions).
enum Sides {
    Current((Tensor, Tensor)),
    Next((Tensor, Tensor, Option<Tensor>)),
}

/// A shard's targets and samples for its four losses.
struct Targets {
    xa_data: Tensor,
    y: Tensor,
    yc: Tensor,
    a_cur: Tensor,
    mask: Tensor,
    cql_actions: Option<[Tensor; 3]>,
}

/// One shard's loss (already scaled by its share) with its gradients, and for the actor's the
/// policy's log-probabilities and cost values (len, 1) for the temperature and the metrics.
struct Loss {
    value: Tensor,
    grads: GradStore,
    samples: Option<(Tensor, Tensor)>,
}

impl Loss {
    /// A critic's loss with its gradients: the graph's, and its network's from the
    /// whole-network node.
    fn of_critic(
        value: Tensor,
        critic: &Mlp,
        weight_grads: &crate::nn::whole::WeightGrads,
    ) -> Result<Loss> {
        let mut grads = value.backward()?;
        weight_grads.add_into(&critic.vars(), &mut grads)?;
        Ok(Loss {
            value,
            grads,
            samples: None,
        })
    }
}

impl CpqLearner {
    /// Fresh networks for inputs `[s, z]` of `input` values and `act_dim` actions.
    pub fn new(
        input: usize,
        act_dim: usize,
        config: CpqConfig,
        budget: f64,
        cost_cap: f64,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let mut actor =
            TanhGaussianActor::new(input, act_dim, &config.hidden, config.log_std_range, rng)?;
        actor.net.precision = config.precision.effective();
        let sizes: Vec<usize> = std::iter::once(input + act_dim)
            .chain(config.hidden.iter().copied())
            .chain(std::iter::once(1))
            .collect();
        let critic = |rng: &mut ChaCha8Rng| {
            Ok::<_, candle_core::Error>(
                Mlp::new(&sizes, Activation::Relu, rng, DType::F32)?
                    .with_precision(config.precision),
            )
        };
        let critics = [critic(rng)?, critic(rng)?, critic(rng)?];
        let targets = [critic(rng)?, critic(rng)?, critic(rng)?];
        for (t, c) in targets.iter().zip(&critics) {
            soft_update(&t.vars(), &c.vars(), 1.0)?;
        }
        let log_alpha =
            Var::from_tensor(&Tensor::zeros(1, DType::F32, &candle_core::Device::Cpu)?)?;
        Ok(CpqLearner {
            actor_opt: Adam::new(&actor.net.vars(), config.actor_lr),
            reward_opts: [
                Adam::new(&critics[0].vars(), config.critic_lr),
                Adam::new(&critics[1].vars(), config.critic_lr),
            ],
            threads: 1,
            cost_opt: Adam::new(&critics[2].vars(), config.critic_lr),
            alpha_opt: Adam::new(std::slice::from_ref(&log_alpha), config.alpha_lr),
            actor,
            critics,
            targets,
            log_alpha,
            budget,
            cost_cap,
            config,
        })
    }

    /// One update of actor, temperature, reward critics and cost critic, then the targets;
    /// `ood` is the batch's task's OOD test. Noise for every sample comes from `rng`,
    /// drawn before any work starts, so the result does not depend on [`CpqLearner::threads`].
    pub fn update(
        &mut self,
        b: &CpqBatch,
        ood: &OodDetector,
        rng: &mut ChaCha8Rng,
    ) -> Result<CpqMetrics> {
        Ok(self.update_with_z_grad(b, ood, rng)?.0)
    }

    /// [`CpqLearner::update`], and when the batch carries its embedding as a leaf
    /// ([`CpqBatch::z`]) the gradient (1, latent) of the critics' losses (both reward
    /// critics', CQL included, and the cost critic's) with respect to it: the targets and the
    /// policy's samples are constants, and the actor's loss contributes nothing (the actor
    /// sees z detached).
    pub fn update_with_z_grad(
        &mut self,
        b: &CpqBatch,
        ood: &OodDetector,
        rng: &mut ChaCha8Rng,
    ) -> Result<(CpqMetrics, Option<Tensor>)> {
        let cfg = &self.config;
        let (n, _) = b.x.dims2()?;
        let act_dim = self.actor.act_dim;
        let k = cfg.ood_samples;
        let alpha = self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64;
        let noise_pi = random_matrix(rng, n, act_dim, false)?;
        let noise_next = random_matrix(rng, n, act_dim, false)?;
        let noise_cur = random_matrix(rng, n * k, act_dim, false)?;
        let cql_noise = if cfg.cql_weight > 0.0 {
            Some((
                random_matrix(rng, n * k, act_dim, true)?,
                random_matrix(rng, n * k, act_dim, false)?,
            ))
        } else {
            None
        };
        // The batch's states in SHARDS row ranges, each state's k samples with it: every loss
        // below is a sum over states (means scaled by the shard's share), so the shards'
        // gradients add up to the whole batch's.
        let shards = shard_ranges(n, SHARDS)
            .into_iter()
            .filter(|range| !range.is_empty())
            .map(|range| Shard::of(b, range, k))
            .collect::<Result<Vec<_>>>()?;
        let rows = |t: &Tensor, s: &Shard, per_state: usize| {
            t.narrow(0, s.start * per_state, s.len * per_state)
        };

        // Policy samples that carry no gradient: next actions for both targets, and
        // current-state samples that serve as CQL's current-policy actions and as the cost
        // critic's OOD candidates (one distribution, drawn once), with their OOD mask.
        let current_side = |s: &Shard| -> Result<(Tensor, Tensor)> {
            let a_cur = self
                .actor
                .sample(&s.xr, &rows(&noise_cur, s, k)?)?
                .0
                .detach();
            let mask = ood.flags(&repeat_rows(&s.obs, k)?, &a_cur)?;
            Ok((a_cur, mask))
        };
        let next_side = |s: &Shard| -> Result<(Tensor, Tensor, Option<Tensor>)> {
            let a_next = self
                .actor
                .sample(&s.x_next, &rows(&noise_next, s, 1)?)?
                .0
                .detach();
            let xa_next = critic_input(&s.x_next, &a_next)?;
            let q_next = self.targets[0]
                .forward(&xa_next)?
                .minimum(&self.targets[1].forward(&xa_next)?)?;
            let qc_next = self.targets[2].forward(&xa_next)?;
            let a_nxt = match &cql_noise {
                Some((_, noise)) => {
                    let x_next_rep = repeat_rows(&s.x_next, k)?;
                    Some(
                        self.actor
                            .sample(&x_next_rep, &rows(noise, s, k)?)?
                            .0
                            .detach(),
                    )
                }
                None => None,
            };
            Ok((q_next, qc_next, a_nxt))
        };
        let mut first: Vec<Task<'_, Sides>> = Vec::new();
        for s in &shards {
            first.push(Box::new(move || Ok(Sides::Current(current_side(s)?))));
            first.push(Box::new(move || Ok(Sides::Next(next_side(s)?))));
        }
        let mut sides = run_tasks(self.threads, first)?.into_iter();
        let mut per_shard = Vec::with_capacity(shards.len());
        for s in &shards {
            let (Some(Sides::Current((a_cur, mask))), Some(Sides::Next((q_next, qc_next, a_nxt)))) =
                (sides.next(), sides.next())
            else {
                unreachable!("two sides per shard, in order");
            };
            // Eq. 11-12 and the undiscounted cost backup of Eq. 10.
            let y = gated_reward_target(
                &s.rewards,
                &s.dones,
                &qc_next,
                &q_next,
                cfg.gamma,
                self.budget,
            )?;
            let yc = cost_target(
                &s.costs,
                &s.episode_ends,
                &qc_next,
                cfg.cost_gamma,
                self.cost_cap,
            )?;
            // CQL's actions at the current states: uniform, current-policy, next-state-policy.
            let cql_actions = match (&cql_noise, a_nxt) {
                (Some((a_rand, _)), Some(a_nxt)) => {
                    Some([rows(a_rand, s, k)?, a_cur.clone(), a_nxt])
                }
                _ => None,
            };
            per_shard.push(Targets {
                xa_data: critic_input(&s.x, &s.actions)?,
                y,
                yc,
                a_cur,
                mask,
                cql_actions,
            });
        }

        // Four independent losses with their gradients per shard, on up to `threads` threads.
        let actor_job = |s: &Shard| -> Result<Loss> {
            let (a_pi, logp) = self.actor.sample(&s.x, &rows(&noise_pi, s, 1)?)?;
            let xa = critic_input(&s.x, &a_pi)?;
            // The critics are constants here: no gradient for their weights.
            let frozen = |q: &Mlp| Ok::<_, candle_core::Error>(q.forward_whole(&xa, false)?.0);
            let q_pi = frozen(&self.critics[0])?.minimum(&frozen(&self.critics[1])?)?;
            let qc_pi = frozen(&self.critics[2])?;
            let loss = (actor_loss(&qc_pi, &q_pi, &logp, alpha, self.budget)? * s.share(n))?;
            let grads = loss.backward()?;
            Ok(Loss {
                value: loss,
                grads,
                samples: Some((logp.detach(), qc_pi)),
            })
        };
        // Each critic sees all its inputs of a shard in one pass: one product per layer.
        let reward_job = |q: &Mlp, s: &Shard, t: &Targets| -> Result<Loss> {
            let mut inputs = vec![t.xa_data.clone()];
            if let Some(actions) = &t.cql_actions {
                for a in actions {
                    inputs.push(critic_input(&s.xr, a)?);
                }
            }
            let (out, weight_grads) = q.forward_whole(&Tensor::cat(&inputs, 0)?, true)?;
            let q_data = out.narrow(0, 0, s.len)?;
            let mut loss = q_data.sub(&t.y)?.sqr()?.mean_all()?;
            if t.cql_actions.is_some() {
                let qs = (0..3)
                    .map(|i| {
                        out.narrow(0, s.len + i * s.len * k, s.len * k)?
                            .reshape((s.len, k))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let lse = Tensor::cat(&qs, 1)?.log_sum_exp(D::Minus1)?.mean_all()?;
                loss = (loss + ((lse - q_data.mean_all()?)? * cfg.cql_weight)?)?;
            }
            Loss::of_critic((loss * s.share(n))?, q, &weight_grads)
        };
        let cost_job = |s: &Shard, t: &Targets| -> Result<Loss> {
            let qc = &self.critics[2];
            let (out, weight_grads) = qc.forward_whole(
                &Tensor::cat(&[&t.xa_data, &critic_input(&s.xr, &t.a_cur)?], 0)?,
                true,
            )?;
            let (qc_data, qc_ood) = (out.narrow(0, 0, s.len)?, out.narrow(0, s.len, s.len * k)?);
            let loss = (cost_critic_loss(
                &qc_data,
                &t.yc,
                &qc_ood,
                &t.mask,
                cfg.alpha_cpq,
                self.cost_cap,
                cfg.ood_penalty,
            )? * s.share(n))?;
            Loss::of_critic(loss, qc, &weight_grads)
        };
        // The heaviest first (the cost critic's OOD pass, or with CQL the reward critics'), so
        // that equal halves run side by side.
        let mut second: Vec<Task<'_, Loss>> = Vec::new();
        let pairs: Vec<(&Shard, &Targets)> = shards.iter().zip(&per_shard).collect();
        for &(s, t) in &pairs {
            second.push(Box::new(move || cost_job(s, t)));
        }
        for q in &self.critics[..2] {
            for &(s, t) in &pairs {
                second.push(Box::new(move || reward_job(q, s, t)));
            }
        }
        for &(s, _) in &pairs {
            second.push(Box::new(move || actor_job(s)));
        }
        let mut losses = run_tasks(self.threads, second)?.into_iter();
        let mut take = |count: usize| -> Vec<Loss> { losses.by_ref().take(count).collect() };
        let m = shards.len();
        let (cost, reward0, reward1, actor) = (take(m), take(m), take(m), take(m));
        let total = |parts: &[Loss]| -> Result<f64> {
            parts
                .iter()
                .map(|l| Ok(l.value.to_scalar::<f32>()? as f64))
                .sum()
        };
        let z_grad = match &b.z {
            Some(z) => {
                let mut sum = z.zeros_like()?;
                for part in reward0.iter().chain(&reward1).chain(&cost) {
                    if let Some(g) = part.grads.get(z) {
                        sum = (sum + g)?;
                    }
                }
                Some(sum)
            }
            None => None,
        };
        let (logp, qc_pi): (Vec<Tensor>, Vec<Tensor>) = actor
            .iter()
            .map(|l| {
                l.samples
                    .clone()
                    .expect("the actor's loss keeps its samples")
            })
            .unzip();
        let (logp, qc_pi) = (Tensor::cat(&logp, 0)?, Tensor::cat(&qc_pi, 0)?);
        let masks: Vec<&Tensor> = per_shard.iter().map(|t| &t.mask).collect();
        let mask = Tensor::cat(&masks, 0)?;

        let loss_alpha = temperature_loss(&self.log_alpha, &logp, -(act_dim as f64))?;
        self.alpha_opt.step(
            std::slice::from_ref(&self.log_alpha),
            &loss_alpha.backward()?,
        )?;
        // Each network's optimiser step, then its target's Polyak step: independent of the
        // other networks', so they run side by side.
        let tau = self.config.tau;
        let step = |opt: &mut Adam, net: &Mlp, parts: &[Loss], target: Option<&Mlp>| {
            let vars = net.vars();
            opt.step(&vars, &summed_grads(&vars, parts.iter().map(|l| &l.grads))?)?;
            match target {
                Some(t) => soft_update(&t.vars(), &vars, tau),
                None => Ok(()),
            }
        };
        let CpqLearner {
            actor: policy,
            critics: [critic0, critic1, critic2],
            targets: [target0, target1, target2],
            actor_opt,
            reward_opts: [reward_opt0, reward_opt1],
            cost_opt,
            threads,
            ..
        } = self;
        let steps: Vec<Task<'_, ()>> = vec![
            Box::new(|| step(cost_opt, critic2, &cost, Some(target2))),
            Box::new(|| step(reward_opt0, critic0, &reward0, Some(target0))),
            Box::new(|| step(reward_opt1, critic1, &reward1, Some(target1))),
            Box::new(|| step(actor_opt, &policy.net, &actor, None)),
        ];
        run_tasks(*threads, steps)?;
        let metrics = CpqMetrics {
            actor_loss: total(&actor)?,
            reward_critic_loss: total(&reward0)? + total(&reward1)?,
            cost_critic_loss: total(&cost)?,
            alpha,
            ood_share: mask.mean_all()?.to_scalar::<f32>()? as f64,
            safe_share: qc_pi
                .le(self.budget)?
                .to_dtype(DType::F32)?
                .mean_all()?
                .to_scalar::<f32>()? as f64,
            policy_cost_value: qc_pi.mean_all()?.to_scalar::<f32>()? as f64,
        };
        Ok((metrics, z_grad))
    }
}

impl CpqLearner {
    /// Every variable with a stable name: actor, critics, targets, temperature.
    fn named_vars(&self) -> Vec<(String, Var)> {
        use crate::nn::checkpoint::named;
        let mut out = named("actor", &self.actor.net.vars());
        for (i, (c, t)) in self.critics.iter().zip(&self.targets).enumerate() {
            out.extend(named(&format!("critic{i}"), &c.vars()));
            out.extend(named(&format!("target{i}"), &t.vars()));
        }
        out.push(("log_alpha".into(), self.log_alpha.clone()));
        out
    }

    /// The full training state (variables and optimiser moments) as named tensors.
    pub fn state(&self) -> Result<Vec<(String, Tensor)>> {
        let mut out: Vec<(String, Tensor)> = self
            .named_vars()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        out.extend(self.actor_opt.state("actor.adam")?);
        out.extend(self.reward_opts[0].state("reward0.adam")?);
        out.extend(self.reward_opts[1].state("reward1.adam")?);
        out.extend(self.cost_opt.state("cost.adam")?);
        out.extend(self.alpha_opt.state("alpha.adam")?);
        Ok(out)
    }

    /// Sets the networks (actor, critics, targets, temperature) from a state saved by
    /// [`CpqLearner::state`], leaving the optimisers fresh: the start of a transfer.
    pub fn restore_networks(
        &mut self,
        path: &std::path::Path,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> std::result::Result<(), crate::nn::checkpoint::CheckpointError> {
        crate::nn::checkpoint::restore(path, tensors, &self.named_vars())
    }

    /// Restores a state saved from [`CpqLearner::state`]; errors name `path` and the tensor.
    pub fn restore(
        &mut self,
        path: &std::path::Path,
        tensors: &std::collections::HashMap<String, Tensor>,
    ) -> std::result::Result<(), crate::nn::checkpoint::CheckpointError> {
        crate::nn::checkpoint::restore(path, tensors, &self.named_vars())?;
        let [reward0, reward1] = &mut self.reward_opts;
        for (name, opt) in [
            ("actor.adam", &mut self.actor_opt),
            ("reward0.adam", reward0),
            ("reward1.adam", reward1),
            ("cost.adam", &mut self.cost_opt),
            ("alpha.adam", &mut self.alpha_opt),
        ] {
            opt.restore(name, tensors)
                .ok_or_else(|| crate::nn::checkpoint::CheckpointError {
                    path: path.to_path_buf(),
                    message: format!("optimiser state `{name}` missing or of another size"),
                })?;
        }
        Ok(())
    }
}
