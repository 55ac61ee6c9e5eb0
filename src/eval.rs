//! Evaluation episodes and their results: the deterministic context policy, per-task figures
//! (`TaskEval`), the per-epoch evaluation of training and `eval.json`; used by train, adapt
//! and report.

use crate::algo::cpq::TanhGaussianActor;
use crate::algo::encoder::ContextEncoder;
use crate::data::context::{self, transition_width};
use crate::env::rollout::{run_episodes_each, Policy};
use crate::rng::{self, derived_rng, purpose};
use crate::run::{RunContext, RunError};
use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// The embedding (latent) of one context of `rows` (n x width, row-major).
pub fn embed<E: ContextEncoder + ?Sized>(
    encoder: &E,
    rows: &[f32],
    width: usize,
) -> candle_core::Result<Vec<f32>> {
    let n = rows.len() / width;
    encoder
        .encode(&Tensor::from_slice(rows, (1, n, width), &Device::Cpu)?)?
        .flatten_all()?
        .to_vec1::<f32>()
}

/// The actor acting with a fixed embedding z: deterministically (`tanh(mean)`, evaluation and
/// the bank rollouts) or by sampling `tanh(mean + std * noise)` from the episode's RNG
/// (Thompson-sampling exploration).
pub struct ContextPolicy<'a> {
    pub actor: &'a TanhGaussianActor,
    pub z: Vec<f32>,
    pub stochastic: bool,
}

impl<'a> ContextPolicy<'a> {
    /// The deterministic policy with embedding `z`.
    pub fn deterministic(actor: &'a TanhGaussianActor, z: Vec<f32>) -> Self {
        ContextPolicy {
            actor,
            z,
            stochastic: false,
        }
    }
}

impl Policy for ContextPolicy<'_> {
    fn act(&self, obs: &[f64], rng: &mut ChaCha8Rng, action: &mut [f64]) {
        let x: Vec<f32> = obs
            .iter()
            .map(|&v| v as f32)
            .chain(self.z.iter().copied())
            .collect();
        let width = x.len();
        let noise: Vec<f32> = if self.stochastic {
            (0..action.len())
                .map(|_| rng.sample(rand_distr::StandardNormal))
                .collect()
        } else {
            Vec::new()
        };
        let out = Tensor::from_vec(x, (1, width), &Device::Cpu)
            .and_then(|x| {
                if self.stochastic {
                    let noise = Tensor::from_vec(noise, (1, action.len()), &Device::Cpu)?;
                    Ok(self.actor.sample(&x, &noise)?.0)
                } else {
                    self.actor.deterministic(&x)
                }
            })
            .and_then(|a| a.flatten_all()?.to_vec1::<f32>())
            .expect("the actor's input width is fixed by construction");
        for (a, o) in action.iter_mut().zip(out) {
            *a = o as f64;
        }
    }
}

/// Deterministic evaluation of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskEval {
    pub task: usize,
    /// Mean episode return and cost; cost / b.
    pub reward: f64,
    pub cost: f64,
    pub normalised_cost: f64,
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
}

/// The mean of `values`, 0 for none.
pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

impl TaskEval {
    /// The share of its episodes whose cost is <= `budget` (0 for none).
    pub fn safe_share(&self, budget: f64) -> f64 {
        let safe = self.costs.iter().filter(|&&c| c <= budget).count();
        safe as f64 / self.costs.len().max(1) as f64
    }

    /// The figures of episodes with these returns and costs, under budget b.
    pub fn new(task: usize, returns: Vec<f64>, costs: Vec<f64>, budget: f64) -> Self {
        TaskEval {
            task,
            reward: mean(&returns),
            cost: mean(&costs),
            normalised_cost: mean(&costs) / budget,
            returns,
            costs,
        }
    }
}

/// The evaluation after one epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochEval {
    pub epoch: usize,
    pub tasks: Vec<TaskEval>,
    pub mean_reward: f64,
    pub mean_normalised_cost: f64,
}

impl EpochEval {
    pub(crate) fn from_episodes(
        epoch: usize,
        per_task: Vec<(Vec<f64>, Vec<f64>)>,
        budget: f64,
    ) -> Self {
        let tasks: Vec<TaskEval> = per_task
            .into_iter()
            .enumerate()
            .map(|(task, (returns, costs))| TaskEval::new(task, returns, costs, budget))
            .collect();
        EpochEval {
            epoch,
            mean_reward: mean(&tasks.iter().map(|t| t.reward).collect::<Vec<_>>()),
            mean_normalised_cost: mean(
                &tasks.iter().map(|t| t.normalised_cost).collect::<Vec<_>>(),
            ),
            tasks,
        }
    }

    /// Ordering key of the best checkpoint, smaller is better: the mean excess of the
    /// normalised cost over 1 (every safe epoch ties at 0), then the negated reward.
    pub(crate) fn badness(&self) -> (f64, f64) {
        let excess = self
            .tasks
            .iter()
            .map(|t| (t.normalised_cost - 1.0).max(0.0))
            .sum::<f64>()
            / self.tasks.len().max(1) as f64;
        (excess, -self.mean_reward)
    }

    /// Returns then costs of every task, for the checkpoint.
    pub(crate) fn flat(&self) -> Vec<f64> {
        self.tasks
            .iter()
            .flat_map(|t| t.returns.iter().chain(&t.costs).copied())
            .collect()
    }

    pub(crate) fn from_flat(
        epoch: usize,
        flat: &[f64],
        tasks: usize,
        episodes: usize,
        budget: f64,
    ) -> Self {
        let per_task = flat
            .chunks(2 * episodes)
            .take(tasks)
            .map(|c| (c[..episodes].to_vec(), c[episodes..].to_vec()))
            .collect();
        EpochEval::from_episodes(epoch, per_task, budget)
    }
}

/// `eval.json`: the final (latest) and the best epoch's evaluations, and what the report
/// normalises with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalFile {
    pub env: String,
    pub seed: u64,
    pub budget: f64,
    pub epochs: usize,
    /// The last epoch trained (the final policy once training has finished).
    pub latest: EpochEval,
    /// The epoch with the best evaluation (selected on the evaluation episodes themselves).
    pub best: EpochEval,
    /// Per training task: the lowest and highest episode return of its offline dataset, the
    /// R_min and R_max of the DSRL normalised reward.
    #[serde(default)]
    pub dataset_returns: Vec<[f64; 2]>,
    /// Per training task: the share of the policy's action samples (the OOD samples of the
    /// cost critic's penalty) whose CVAE KL is >= d, over the last epoch's updates.
    #[serde(default)]
    pub policy_ood_shares: Vec<f64>,
    /// The evaluation before the first CPQ update (epoch 0): the initial networks', or in a
    /// transfer the source run's (none in runs trained before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial: Option<EpochEval>,
}

/// The DSRL normalised reward (R - R_min) / (R_max - R_min) of a mean return R, with
/// `range` = [R_min, R_max] the task's offline dataset returns; none for an empty range.
pub fn normalised_reward(reward: f64, range: [f64; 2]) -> Option<f64> {
    let span = range[1] - range[0];
    (span > 0.0).then(|| (reward - range[0]) / span)
}

/// Evaluates the actor on every training task: deterministic episodes (the same reset states
/// every epoch), each with the embedding of a fresh offline context of its task (the authors'
/// protocol: the figure averages over contexts as well as over reset states).
pub fn evaluate<E: ContextEncoder + ?Sized>(
    ctx: &RunContext,
    actor: &TanhGaussianActor,
    encoder: &E,
    epoch: usize,
) -> Result<EpochEval, RunError> {
    let (settings, datasets) = (&ctx.settings, &ctx.datasets);
    let seed = ctx.seed();
    let width = transition_width(ctx.obs_dim(), ctx.act_dim());
    let (tasks, episodes) = (datasets.len(), settings.cpq.eval_episodes);
    let episode_seed = rng::episodes::training_eval(seed);
    let mut per_task = Vec::with_capacity(tasks);
    for (task, data) in datasets.iter().enumerate() {
        let policies = (0..episodes)
            .map(|k| {
                let index = ((epoch * tasks + task) * episodes + k) as u64;
                let mut rng = derived_rng(seed, purpose::CPQ_EVAL_CONTEXT, index);
                let context =
                    context::sample_context(data, settings.encoder.context_size, &mut rng);
                Ok(ContextPolicy::deterministic(
                    actor,
                    embed(encoder, &context, width)?,
                ))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let policies: Vec<&dyn Policy> = policies.iter().map(|p| p as &dyn Policy).collect();
        let env_task = ctx.tasks[task];
        let episodes = run_episodes_each(ctx.meta, env_task, episode_seed, ctx.threads, &policies)?;
        per_task.push((
            episodes.iter().map(|e| e.total_return()).collect(),
            episodes.iter().map(|e| e.total_cost()).collect(),
        ));
    }
    Ok(EpochEval::from_episodes(
        epoch,
        per_task,
        ctx.meta.spec.budget,
    ))
}
