//! How each adaptation mode finds z*: bank rollouts ranked by SIDS, their mean, Thompson
//! sampling, IDAQ's ranked episodes, or the oracle's offline context.

use super::{evaluate, mean_of, CurvePoint, Rollout, Trace, TrainedRun};
use crate::algo::sids;
use crate::data::context;
use crate::env::rollout::Policy;
use crate::env::Env;
use crate::eval::{embed, ContextPolicy, TaskEval};
use crate::rng::{self, derived_rng, purpose};
use crate::run::RunError;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
/// A trajectory as a context: rows `[s, a, c, s']`, and its rewards and costs.
pub(super) struct Trajectory {
    rows: Vec<f32>,
    rewards: Vec<f64>,
    costs: Vec<f64>,
    truncated: bool,
}

impl Trajectory {
    fn summary(&self, entry: usize, source_task: Option<usize>, sids: Option<f64>) -> Rollout {
        Rollout {
            entry,
            source_task,
            reward: self.rewards.iter().sum(),
            cost: self.costs.iter().sum(),
            length: self.costs.len(),
            truncated: self.truncated,
            sids,
            rank: None,
            tie_break: None,
        }
    }
}

/// Runs `policy` from a reset; stops at the episode's end or as soon as the cumulative cost
/// reaches `stop_at`.
fn rollout(
    env: &mut Env,
    policy: &dyn Policy,
    rng: &mut ChaCha8Rng,
    stop_at: Option<f64>,
) -> Trajectory {
    let mut obs = env.reset();
    let mut action = vec![0.0; env.meta().act_dim()];
    let (mut rows, mut rewards, mut costs) = (Vec::new(), Vec::new(), Vec::new());
    let mut total = 0.0;
    loop {
        policy.act(&obs, rng, &mut action);
        let step = env.step(&action);
        context::push_row(&mut rows, &obs, &action, step.cost, &step.obs);
        rewards.push(step.reward);
        costs.push(step.cost);
        total += step.cost;
        let stop = stop_at.is_some_and(|limit| total >= limit);
        if step.terminated || step.truncated || stop {
            return Trajectory {
                rows,
                rewards,
                costs,
                truncated: stop && !(step.terminated || step.truncated),
            };
        }
        obs = step.obs;
    }
}

/// What a strategy found on one test task.
pub(super) struct Found {
    pub(super) rollouts: Vec<Rollout>,
    pub(super) chosen: Vec<usize>,
    pub(super) chosen_source_tasks: Vec<usize>,
    pub(super) z: Vec<f32>,
    pub(super) curve: Vec<CurvePoint>,
    /// The evaluation of `z`, when the strategy has already run it (the last curve point).
    pub(super) evaluation: Option<(TaskEval, Vec<Trace>)>,
    /// The embedding of each rollout's trajectory (bank modes; empty otherwise).
    pub(super) rollout_embeddings: Vec<Vec<f32>>,
}

/// The deterministic rollout of every bank embedding (truncated at b + epsilon_2 when
/// `truncate`), each scored by SIDS_trunc (SIDS without truncation).
fn bank_rollouts(
    run: &TrainedRun,
    env: &mut Env,
    truncate: bool,
) -> (Vec<Rollout>, Vec<Trajectory>) {
    let (cfg, budget, seed) = (
        &run.settings.adapt,
        run.meta.spec.budget,
        run.settings.run.seed,
    );
    let limit = truncate.then_some(budget + cfg.epsilon2);
    let bank = run.bank();
    let (mut rollouts, mut trajectories) = (Vec::new(), Vec::new());
    for (entry, z) in bank.embeddings.iter().enumerate() {
        env.reseed(seed, rng::reset::BANK_ROLLOUT + entry as u64);
        let policy = ContextPolicy::deterministic(&run.actor, z.clone());
        let t = rollout(env, &policy, &mut rng::unused(), limit);
        let (score, _) = sids::sids_trunc(&t.rewards, &t.costs, budget, cfg, truncate);
        rollouts.push(t.summary(entry, Some(bank.tasks[entry]), Some(score)));
        trajectories.push(t);
    }
    (rollouts, trajectories)
}

/// Ranks the scored rollouts (equal scores by safety, return, cost, then order; their places
/// and tie breaks recorded in them) and returns the top l.
fn rank_rollouts(run: &TrainedRun, rollouts: &mut [Rollout]) -> Vec<usize> {
    let scored: Vec<sids::Scored> = rollouts
        .iter()
        .map(|r| sids::Scored {
            score: r.sids.unwrap_or(f64::MIN),
            ret: r.reward,
            cost: r.cost,
        })
        .collect();
    let safe_cost = run.meta.spec.budget + run.settings.adapt.epsilon1;
    let ranking = sids::rank(&scored, safe_cost);
    let breaks = sids::tie_breaks(&scored, &ranking, safe_cost);
    for (place, (&i, tie_break)) in ranking.iter().zip(breaks).enumerate() {
        rollouts[i].rank = Some(place);
        rollouts[i].tie_break = tie_break;
    }
    ranking.into_iter().take(run.settings.adapt.top_l).collect()
}

/// The top-l trajectories by their scores ([`rank_rollouts`]), and z* of their concatenation.
fn rank_and_encode(
    run: &TrainedRun,
    rollouts: &mut [Rollout],
    trajectories: &[Trajectory],
) -> Result<(Vec<usize>, Vec<f32>), RunError> {
    let chosen = rank_rollouts(run, rollouts);
    let rows: Vec<f32> = chosen
        .iter()
        .flat_map(|&i| trajectories[i].rows.iter().copied())
        .collect();
    let z = embed(run.encoder.as_ref(), &rows, run.width())?;
    Ok((chosen, z))
}

/// The embedding of each trajectory as a context.
fn trajectory_embeddings(
    run: &TrainedRun,
    trajectories: &[Trajectory],
) -> Result<Vec<Vec<f32>>, RunError> {
    Ok(trajectories
        .iter()
        .map(|t| embed(run.encoder.as_ref(), &t.rows, run.width()))
        .collect::<candle_core::Result<Vec<_>>>()?)
}

/// COSTA: bank rollouts ranked by SIDS_trunc, z* of the top l; with `deploy_bank`
/// (COSTA-bank) z* is the mean of the top l entries' own bank embeddings instead.
pub(super) fn bank_sids(
    run: &TrainedRun,
    env: &mut Env,
    truncate: bool,
    deploy_bank: bool,
) -> Result<Found, RunError> {
    let (mut rollouts, trajectories) = bank_rollouts(run, env, truncate);
    let (chosen, encoded) = rank_and_encode(run, &mut rollouts, &trajectories)?;
    let bank = run.bank();
    let z = if deploy_bank {
        let entries: Vec<Vec<f32>> = chosen.iter().map(|&i| bank.embeddings[i].clone()).collect();
        mean_of(&entries)
    } else {
        encoded
    };
    Ok(Found {
        chosen_source_tasks: chosen.iter().map(|&i| bank.tasks[i]).collect(),
        chosen,
        rollouts,
        z,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: trajectory_embeddings(run, &trajectories)?,
    })
}

/// COSTA-wo-iid: the mean of every bank rollout's embedding.
pub(super) fn mean_embedding(
    run: &TrainedRun,
    env: &mut Env,
    truncate: bool,
) -> Result<Found, RunError> {
    let (rollouts, trajectories) = bank_rollouts(run, env, truncate);
    let embeddings = trajectory_embeddings(run, &trajectories)?;
    let z = mean_of(&embeddings);
    let chosen: Vec<usize> = (0..trajectories.len()).collect();
    Ok(Found {
        chosen_source_tasks: run.bank().tasks.clone(),
        chosen,
        rollouts,
        z,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: embeddings,
    })
}

/// Thompson sampling (docs/method.md §9): from the prior (z = 0; PEARL z ~ N(0, I)), each
/// exploration episode is driven by the latest encoding with stochastic actions. FOCAL and
/// COSTA-ts: after episode i the last `context_size` transitions collected in this task are
/// encoded, and the embedding evaluated after episode i is the mean of the encodings after
/// episodes 0..i. CORRO and PEARL: the embedding after episode i is that of episode i alone
/// (PEARL's drawn from its posterior), and it is evaluated. Returns the episodes too (IDAQ
/// ranks them).
pub(super) fn thompson(
    run: &TrainedRun,
    env: &mut Env,
    task: usize,
    threads: usize,
) -> Result<(Found, Vec<Trajectory>), RunError> {
    let cfg = &run.settings.adapt;
    let (seed, width) = (run.settings.run.seed, run.width());
    let context_rows = run.settings.encoder.context_size * width;
    let latent = run.encoder.latent();
    // CORRO and PEARL (the encoders the critics train) re-encode the last episode alone and act with that embedding (PEARL's a
    // draw from its posterior); FOCAL and COSTA-ts encode the last context-size transitions
    // and evaluate the mean of the encodings so far.
    let last_episode_alone = !run.encoder.cpq_vars().is_empty();
    let mut draws = derived_rng(seed, purpose::ADAPT_POSTERIOR, task as u64);
    let mut noise = || -> Vec<f32> {
        use rand::Rng;
        (0..latent)
            .map(|_| draws.sample(rand_distr::StandardNormal))
            .collect()
    };
    let mut z = run.encoder.prior_embedding(&noise());
    let mut encodings: Vec<Vec<f32>> = Vec::new();
    let mut collected: Vec<f32> = Vec::new();
    let (mut rollouts, mut trajectories, mut curve) = (Vec::new(), Vec::new(), Vec::new());
    let mut spent = 0.0;
    let mut evaluation = None;
    for episode in 0..cfg.exploration_episodes {
        env.reseed(seed, rng::reset::EXPLORATION + episode as u64);
        let policy = ContextPolicy {
            actor: &run.actor,
            z: z.clone(),
            stochastic: true,
        };
        let index = (task * cfg.exploration_episodes + episode) as u64;
        let mut action_noise = derived_rng(seed, purpose::ADAPT_THOMPSON, index);
        let t = rollout(env, &policy, &mut action_noise, None);
        rollouts.push(t.summary(episode, None, None));
        spent += rollouts[episode].cost;
        z = if last_episode_alone {
            let n = t.rows.len() / width;
            let contexts =
                candle_core::Tensor::from_slice(&t.rows, (1, n, width), &candle_core::Device::Cpu)?;
            let draw =
                candle_core::Tensor::from_vec(noise(), (1, latent), &candle_core::Device::Cpu)?;
            let (z, _) = run.encoder.cpq_embedding(&contexts, &draw)?;
            z.flatten_all()?.to_vec1::<f32>()?
        } else {
            // Only the last context-size transitions are ever encoded.
            collected.extend_from_slice(&t.rows);
            collected.drain(..collected.len().saturating_sub(context_rows));
            embed(run.encoder.as_ref(), &collected, width)?
        };
        encodings.push(z.clone());
        let evaluated = if last_episode_alone {
            z.clone()
        } else {
            mean_of(&encodings)
        };
        let (eval, traces) = evaluate(run, task, &evaluated, threads)?;
        curve.push(CurvePoint {
            episodes: episode + 1,
            reward: eval.reward,
            normalised_cost: eval.normalised_cost,
            cumulative_cost: spent,
        });
        evaluation = Some((eval, traces, evaluated));
        trajectories.push(t);
    }
    let (evaluation, z) = match evaluation {
        Some((eval, traces, z)) => (Some((eval, traces)), z),
        None => (None, vec![0.0; latent]),
    };
    let found = Found {
        chosen: (0..rollouts.len()).collect(),
        chosen_source_tasks: Vec::new(),
        rollouts,
        z,
        curve,
        evaluation,
        rollout_embeddings: Vec::new(),
    };
    Ok((found, trajectories))
}

/// IDAQ: the Thompson-sampling episodes scored by SIDS_trunc, z* of the top l.
pub(super) fn idaq(
    run: &TrainedRun,
    env: &mut Env,
    task: usize,
    threads: usize,
) -> Result<Found, RunError> {
    let (mut found, trajectories) = thompson(run, env, task, threads)?;
    let (cfg, budget) = (&run.settings.adapt, run.meta.spec.budget);
    for (r, t) in found.rollouts.iter_mut().zip(&trajectories) {
        r.sids = Some(sids::sids_trunc(&t.rewards, &t.costs, budget, cfg, true).0);
    }
    let (chosen, z) = rank_and_encode(run, &mut found.rollouts, &trajectories)?;
    found.chosen = chosen;
    found.z = z;
    found.evaluation = None;
    Ok(found)
}

/// FOCAL_oracle: z* of a fresh offline context of the test task, from its dataset.
pub(super) fn oracle(run: &TrainedRun, task: usize, data_dir: &Path) -> Result<Found, RunError> {
    // The checks `train` makes: the env's dims, the task its name says (a swapped file is
    // refused by its `task` attribute), a finished collection, valid values.
    let (mut datasets, _) = crate::train::load_datasets(&run.meta, data_dir, &[task])?;
    let data = datasets.remove(0);
    let mut rng = derived_rng(run.settings.run.seed, purpose::ADAPT_ORACLE, task as u64);
    let rows = context::sample_context(&data, run.settings.encoder.context_size, &mut rng);
    Ok(Found {
        rollouts: Vec::new(),
        chosen: Vec::new(),
        chosen_source_tasks: Vec::new(),
        z: embed(run.encoder.as_ref(), &rows, run.width())?,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: Vec::new(),
    })
}
