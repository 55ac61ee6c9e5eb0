//! The rollouts of a collection: CPO's training epoch (20 envs, one episode each, turned into
//! a batch with GAE advantages) and a checkpoint's dataset trajectories (raw actions).

use super::{CollectError, Learner};
use crate::algo::cpo::{self, Batch, CpoConfig, GaussianPolicy};
use crate::data::Transitions;
use crate::env::rollout::{Horizon, RolloutClock, VecEnv};
use crate::nn;
use crate::rng::derived_rng;
use candle_core::{Device, Tensor};
use rand_chacha::ChaCha8Rng;

/// One env's stream of steps in an epoch, cut into segments at episode ends.
#[derive(Default)]
struct Segment {
    rewards: Vec<f64>,
    costs: Vec<f64>,
    /// Row indices into the epoch's observation table.
    rows: Vec<usize>,
    /// Observation to bootstrap from (None: a failure, value 0).
    bootstrap: Option<Vec<f32>>,
}

/// Seeds epoch `epoch`'s rollout of `venv` under `seed`: env i resets from stream
/// `reset_base + epoch x envs + i` and draws its action noise from the returned RNG i, stream
/// `epoch x envs + i` of `purpose` (`streams` = (reset_base, purpose)).
pub(super) fn seed_rollout(
    venv: &mut VecEnv,
    seed: u64,
    (reset_base, purpose): (u64, u64),
    epoch: u64,
) -> Vec<ChaCha8Rng> {
    let envs = venv.num_envs() as u64;
    venv.reseed(seed, reset_base + epoch * envs);
    (0..envs)
        .map(|i| derived_rng(seed, purpose, epoch * envs + i))
        .collect()
}

fn to_f32(v: &[f64]) -> Vec<f32> {
    v.iter().map(|&x| x as f32).collect()
}

/// Episode statistics of an epoch: count, mean return, mean cost, mean length.
pub(super) type EpisodeStats = (usize, f64, f64, f64);

/// Rolls out one epoch and turns it into a CPO batch; returns the batch, the constraint value
/// c and the episode statistics. Env i's action noise comes from `rngs[i]`.
pub(super) fn rollout_epoch(
    learner: &Learner,
    venv: &mut VecEnv,
    cfg: &CpoConfig,
    budget: f64,
    rngs: &mut [ChaCha8Rng],
    clock: &mut RolloutClock,
) -> Result<(Batch, f64, EpisodeStats), CollectError> {
    let n_envs = venv.num_envs();
    let (streams, rollout_clock) = venv.rollout(
        &learner.policy,
        rngs,
        Horizon::Steps(cfg.steps_per_epoch / n_envs),
    )?;
    clock.add(&rollout_clock);
    let obs_dim = streams[0][0].obs.len();
    let mut table_obs: Vec<f32> = Vec::with_capacity(cfg.steps_per_epoch * obs_dim);
    let mut table_act: Vec<f32> = Vec::new();
    let mut closed: Vec<Segment> = Vec::new();
    // Complete episodes (return, cost, length), and each env's unfinished one.
    let mut episodes: Vec<(f64, f64, f64)> = Vec::new();
    let mut partial: Vec<(f64, f64, f64)> = Vec::new();
    for stream in &streams {
        let mut seg = Segment::default();
        let (mut ret, mut cost) = (0.0, 0.0);
        for tr in stream {
            seg.rows.push(table_obs.len() / obs_dim);
            table_obs.extend(tr.obs.iter().map(|&x| x as f32));
            table_act.extend(tr.action.iter().map(|&a| a as f32));
            seg.rewards.push(tr.step.reward);
            seg.costs.push(tr.step.cost);
            (ret, cost) = (ret + tr.step.reward, cost + tr.step.cost);
            if tr.step.terminated || tr.step.truncated {
                episodes.push((ret, cost, seg.rows.len() as f64));
                seg.bootstrap = (!tr.step.terminated).then(|| to_f32(&tr.step.obs));
                closed.push(std::mem::take(&mut seg));
                (ret, cost) = (0.0, 0.0);
            }
        }
        if let Some(last) = stream.last().filter(|_| !seg.rows.is_empty()) {
            partial.push((ret, cost, seg.rows.len() as f64));
            seg.bootstrap = Some(to_f32(&last.step.obs));
            closed.push(seg);
        }
    }
    let n = table_obs.len() / obs_dim;
    let obs_t = nn::matrix(table_obs, n, obs_dim)?;
    let values = learner.value.values(&obs_t)?;
    let cost_values = learner.cost_value.values(&obs_t)?;
    let boot_obs: Vec<f32> = closed
        .iter()
        .filter_map(|s| s.bootstrap.clone())
        .flatten()
        .collect();
    let n_boot = boot_obs.len() / obs_dim;
    let (boot_v, boot_c) = if n_boot > 0 {
        let t = nn::matrix(boot_obs, n_boot, obs_dim)?;
        (learner.value.values(&t)?, learner.cost_value.values(&t)?)
    } else {
        (Vec::new(), Vec::new())
    };
    let (mut adv, mut cadv, mut ret, mut cret) =
        (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut boot_index = 0;
    for seg in &closed {
        let (bv, bc) = if seg.bootstrap.is_some() {
            boot_index += 1;
            (boot_v[boot_index - 1], boot_c[boot_index - 1])
        } else {
            (0.0, 0.0)
        };
        let mut v: Vec<f64> = seg.rows.iter().map(|&r| values[r]).collect();
        v.push(bv);
        let mut vc: Vec<f64> = seg.rows.iter().map(|&r| cost_values[r]).collect();
        vc.push(bc);
        let (a, r) = cpo::gae(&seg.rewards, &v, cfg.gamma, cfg.lambda);
        let (ac, rc) = cpo::gae(&seg.costs, &vc, cfg.gamma, cfg.lambda);
        for (k, &row) in seg.rows.iter().enumerate() {
            (adv[row], ret[row], cadv[row], cret[row]) = (a[k], r[k], ac[k], rc[k]);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let (adv_mean, cadv_mean) = (mean(&adv), mean(&cadv));
    let adv_std =
        (adv.iter().map(|a| (a - adv_mean).powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
    let adv_norm: Vec<f32> = adv
        .iter()
        .map(|a| ((a - adv_mean) / (adv_std + 1e-8)) as f32)
        .collect();
    let cadv_centred: Vec<f32> = cadv.iter().map(|a| (a - cadv_mean) as f32).collect();
    let act_dim = table_act.len() / n;
    let batch = Batch {
        obs: obs_t,
        actions: nn::matrix(table_act, n, act_dim)?,
        advantages: Tensor::from_vec(adv_norm, n, &Device::Cpu)?,
        cost_advantages: Tensor::from_vec(cadv_centred, n, &Device::Cpu)?,
        returns: nn::matrix(to_f32(&ret), n, 1)?,
        cost_returns: nn::matrix(to_f32(&cret), n, 1)?,
    };
    // Statistics from complete episodes; an epoch without one falls back on its partial ones.
    let stats = if episodes.is_empty() {
        partial
    } else {
        episodes
    };
    let count = stats.len();
    let mean_ret = stats.iter().map(|s| s.0).sum::<f64>() / count as f64;
    let mean_cost = stats.iter().map(|s| s.1).sum::<f64>() / count as f64;
    let mean_len = stats.iter().map(|s| s.2).sum::<f64>() / count as f64;
    let c = (mean_cost - budget) / mean_len.max(1.0);
    Ok((batch, c, (count, mean_ret, mean_cost, mean_len)))
}

/// Rolls out one full episode per env of `venv` with the stochastic policy (env i's noise
/// from `rngs[i]`), from resets; returns the transitions, trajectory after trajectory, with raw
/// (unclipped) actions.
pub(super) fn rollout_trajectories(
    policy: &GaussianPolicy,
    venv: &mut VecEnv,
    obs_dim: usize,
    act_dim: usize,
    rngs: &mut [ChaCha8Rng],
    clock: &mut RolloutClock,
) -> Result<Transitions, CollectError> {
    let (trajectories, rollout_clock) = venv.rollout(policy, rngs, Horizon::OneEpisode)?;
    clock.add(&rollout_clock);
    let mut all = Transitions::new(obs_dim, act_dim);
    for tr in trajectories.iter().flatten() {
        all.push(
            &to_f32(&tr.obs),
            &to_f32(&tr.action),
            tr.step.reward as f32,
            tr.step.cost as f32,
            &to_f32(&tr.step.obs),
            tr.step.terminated,
            tr.step.truncated,
        );
    }
    Ok(all)
}
