//! Stage 3 of `train`: context-conditioned CPQ (SPEC section 7), one update per task in turn
//! with that task's batch and a fresh context's embedding, evaluated after every epoch;
//! resumable per epoch.

use super::per_task::TaskModels;
use super::progress::ProgressCsv;
use crate::algo::cpq::{CpqBatch, CpqLearner, CpqMetrics, TanhGaussianActor};
use crate::algo::encoder::ContextEncoder;
use crate::data::context::{self, transition_width};
use crate::data::Transitions;
use crate::eval::{embed, evaluate, EpochEval, EvalFile};
use crate::nn::checkpoint;
use crate::progress::StageBar;
use crate::rng::{derived_rng, purpose};
use crate::run::{run_error, write_json, RunContext, RunError};
use candle_core::{Device, Tensor};
use rand::Rng;
use std::time::Instant;

/// A CPQ batch of transitions `rows` of `data` with embedding `z` joined to s and s'.
pub fn cpq_batch(data: &Transitions, rows: &[usize], z: &[f32]) -> candle_core::Result<CpqBatch> {
    let (o, a, n) = (data.obs_dim, data.act_dim, rows.len());
    let w = o + z.len();
    let (mut x, mut x_next, mut obs, mut actions) = (
        Vec::with_capacity(n * w),
        Vec::with_capacity(n * w),
        Vec::with_capacity(n * o),
        Vec::with_capacity(n * a),
    );
    for &r in rows {
        let s = &data.observations[r * o..(r + 1) * o];
        x.extend_from_slice(s);
        x.extend_from_slice(z);
        x_next.extend_from_slice(&data.next_observations[r * o..(r + 1) * o]);
        x_next.extend_from_slice(z);
        obs.extend_from_slice(s);
        actions.extend_from_slice(&data.actions[r * a..(r + 1) * a]);
    }
    let column = |f: &dyn Fn(usize) -> f32| -> candle_core::Result<Tensor> {
        Tensor::from_vec(
            rows.iter().map(|&r| f(r)).collect::<Vec<f32>>(),
            (n, 1),
            &Device::Cpu,
        )
    };
    Ok(CpqBatch {
        x: Tensor::from_vec(x, (n, w), &Device::Cpu)?,
        x_next: Tensor::from_vec(x_next, (n, w), &Device::Cpu)?,
        obs: Tensor::from_vec(obs, (n, o), &Device::Cpu)?,
        actions: Tensor::from_vec(actions, (n, a), &Device::Cpu)?,
        rewards: column(&|r| data.rewards[r])?,
        costs: column(&|r| data.costs[r])?,
        // The reward bootstraps through time-limit ends; the undiscounted cost-to-go stops
        // at every episode end (it is compared with the episode budget).
        dones: column(&|r| f32::from(u8::from(data.terminals[r])))?,
        episode_ends: column(&|r| f32::from(u8::from(data.terminals[r] || data.timeouts[r])))?,
    })
}

/// What the CPQ stage did in this invocation.
#[derive(Debug, Clone)]
pub struct CpqOutcome {
    pub eval: EvalFile,
    /// Updates run now and the seconds they took (0 when the stage was already done).
    pub updates: u64,
    pub update_seconds: f64,
}

/// Reads a saved actor (`policy.latest` or `policy.best`) for a policy input of `input`
/// values (observation and embedding) and `act_dim` actions; a missing, truncated or
/// misshapen file is an error naming it.
pub fn load_actor(
    path: &std::path::Path,
    settings: &crate::run::TrainSettings,
    input: usize,
    act_dim: usize,
) -> Result<TanhGaussianActor, RunError> {
    let cpq = &settings.cpq;
    let actor = TanhGaussianActor::new(
        input,
        act_dim,
        &cpq.hidden,
        cpq.log_std_range,
        &mut crate::rng::unused(),
    )?;
    checkpoint::restore(
        path,
        &checkpoint::load(path)?,
        &checkpoint::named("actor", &actor.net.vars()),
    )?;
    Ok(actor)
}

/// Stops with [`crate::run::RunPaths::fail`] when an epoch's mean losses (sums over `n`
/// updates) are not finite or beyond `cpq.divergence_bound`, or the actor's weights are not
/// finite; nothing of the epoch is saved then.
fn check_divergence(
    ctx: &RunContext,
    epoch: usize,
    sum: &CpqMetrics,
    n: f64,
    learner: &CpqLearner,
) -> Result<(), RunError> {
    let bound = ctx.settings.cpq.divergence_bound;
    for (quantity, total) in [
        ("the mean actor loss", sum.actor_loss),
        ("the mean reward critic loss", sum.reward_critic_loss),
        ("the mean cost critic loss", sum.cost_critic_loss),
        ("the mean temperature alpha", sum.alpha),
    ] {
        let value = total / n;
        if !value.is_finite() {
            return Err(ctx.paths.fail("cpq", epoch, quantity, value, "not finite"));
        }
        if value.abs() > bound {
            let why = format!("beyond cpq.divergence_bound = {bound:e}");
            return Err(ctx.paths.fail("cpq", epoch, quantity, value, &why));
        }
    }
    let weights = crate::nn::flatten(&learner.actor.net.vars())?;
    if let Some(bad) = weights.iter().find(|w| !w.is_finite()) {
        return Err(ctx
            .paths
            .fail("cpq", epoch, "an actor weight", *bad, "not finite"));
    }
    Ok(())
}

/// Stage 3: trains context CPQ, resuming from its per-epoch checkpoint; evaluates after every
/// epoch and keeps the latest and the best actor.
pub fn train_cpq<E: ContextEncoder + ?Sized>(
    ctx: &RunContext,
    models: &[TaskModels],
    encoder: &E,
) -> Result<CpqOutcome, RunError> {
    let (paths, settings, datasets, meta) = (&ctx.paths, &ctx.settings, &ctx.datasets, ctx.meta);
    let cfg = &settings.cpq;
    let seed = settings.run.seed;
    let (o, a) = (datasets[0].obs_dim, datasets[0].act_dim);
    let width = transition_width(o, a);
    let (tasks, episodes, budget) = (datasets.len(), cfg.eval_episodes, meta.spec.budget);
    let mut learner = CpqLearner::new(
        o + encoder.latent(),
        a,
        cfg.clone(),
        budget,
        meta.spec.max_episode_steps as f64,
        &mut derived_rng(seed, purpose::CPQ_INIT, 0),
    )?;
    learner.threads = ctx.threads;
    let ckpt = paths.cpq_checkpoint();
    let flat_len = tasks * 2 * episodes;
    let mut start = 0usize;
    let mut latest: Option<EpochEval> = None;
    let mut best: Option<EpochEval> = None;
    // Per task: the share of the policy's action samples flagged OOD in the latest epoch.
    let mut policy_ood_shares = vec![0.0; tasks];
    if ckpt.is_file() {
        let tensors = checkpoint::load(&ckpt)?;
        learner.restore(&ckpt, &tensors)?;
        let counters = checkpoint::read_values(&ckpt, &tensors, "counters", 2)?;
        start = counters[0] as usize;
        let read = |name: &str| checkpoint::read_values(&ckpt, &tensors, name, flat_len);
        latest = Some(EpochEval::from_flat(
            start,
            &read("eval.latest")?,
            tasks,
            episodes,
            budget,
        ));
        best = Some(EpochEval::from_flat(
            counters[1] as usize,
            &read("eval.best")?,
            tasks,
            episodes,
            budget,
        ));
        policy_ood_shares = checkpoint::read_values(&ckpt, &tensors, "ood.latest", tasks)?;
    }
    let actor_vars = checkpoint::named("actor", &learner.actor.net.vars());
    let mut header = String::from(
        "epoch,updates,update_seconds,actor_loss,reward_critic_loss,cost_critic_loss,alpha,ood_share",
    );
    for t in 0..tasks {
        header += &format!(
            ",reward_task{t},normalised_cost_task{t},safe_share_task{t},policy_cost_value_task{t},ood_share_task{t}"
        );
    }
    header += ",mean_reward,mean_normalised_cost";
    let mut csv = ProgressCsv::open(&paths.progress("cpq"), &header, start)?;
    let bar = StageBar::new("cpq", cfg.epochs as u64);
    bar.set_position(start as u64);
    let (mut updates, mut update_seconds) = (0u64, 0.0f64);
    for epoch in start + 1..=cfg.epochs {
        let mut rng = derived_rng(seed, purpose::CPQ_EPOCH, epoch as u64);
        let mut sum = CpqMetrics::default();
        // Per task: the summed safe share, policy cost value and OOD share of its updates.
        let mut per_task = vec![(0.0, 0.0, 0.0); tasks];
        let clock = Instant::now();
        for _ in 0..cfg.steps_per_epoch {
            for (task, data) in datasets.iter().enumerate() {
                let rows: Vec<usize> = (0..cfg.batch_size)
                    .map(|_| rng.random_range(0..data.len()))
                    .collect();
                let context =
                    context::sample_context(data, settings.encoder.context_size, &mut rng);
                let z = embed(encoder, &context, width)?;
                let batch = cpq_batch(data, &rows, &z)?;
                let m = learner.update(&batch, &models[task].cvae, &mut rng)?;
                sum.actor_loss += m.actor_loss;
                sum.reward_critic_loss += m.reward_critic_loss;
                sum.cost_critic_loss += m.cost_critic_loss;
                sum.alpha += m.alpha;
                sum.ood_share += m.ood_share;
                per_task[task].0 += m.safe_share;
                per_task[task].1 += m.policy_cost_value;
                per_task[task].2 += m.ood_share;
            }
        }
        let seconds = clock.elapsed().as_secs_f64();
        let n = (cfg.steps_per_epoch * tasks) as u64;
        check_divergence(ctx, epoch, &sum, n as f64, &learner)?;
        updates += n;
        update_seconds += seconds;
        let eval = evaluate(ctx, &learner.actor, encoder, epoch)?;
        checkpoint::save(
            &paths.policy_latest(),
            &checkpoint::collect(&actor_vars, vec![]),
        )?;
        if best.as_ref().is_none_or(|b| eval.badness() < b.badness()) {
            checkpoint::save(
                &paths.policy_best(),
                &checkpoint::collect(&actor_vars, vec![]),
            )?;
            best = Some(eval.clone());
        }
        let steps = cfg.steps_per_epoch as f64;
        policy_ood_shares = per_task.iter().map(|t| t.2 / steps).collect();
        let best_eval = best.as_ref().expect("set above");
        let mut extra = learner.state()?;
        extra.push(checkpoint::values(
            "counters",
            &[epoch as f64, best_eval.epoch as f64],
        ));
        extra.push(checkpoint::values("eval.latest", &eval.flat()));
        extra.push(checkpoint::values("eval.best", &best_eval.flat()));
        extra.push(checkpoint::values("ood.latest", &policy_ood_shares));
        checkpoint::save(&ckpt, &extra.into_iter().collect())?;
        let k = n as f64;
        let mut row = format!(
            "{epoch},{n},{seconds:.3},{},{},{},{},{}",
            sum.actor_loss / k,
            sum.reward_critic_loss / k,
            sum.cost_critic_loss / k,
            sum.alpha / k,
            sum.ood_share / k
        );
        for ((t, (safe, cost_value, _)), ood) in
            eval.tasks.iter().zip(&per_task).zip(&policy_ood_shares)
        {
            row += &format!(
                ",{},{},{},{},{ood}",
                t.reward,
                t.normalised_cost,
                safe / steps,
                cost_value / steps
            );
        }
        row += &format!(",{},{}", eval.mean_reward, eval.mean_normalised_cost);
        csv.row(&row)?;
        bar.message(&format!(
            "{:.1} updates/s, reward {:.1}, cost/b {:.2}",
            k / seconds.max(1e-9),
            eval.mean_reward,
            eval.mean_normalised_cost
        ));
        bar.inc();
        latest = Some(eval);
    }
    bar.finish();
    let eval = EvalFile {
        env: meta.spec.name.clone(),
        seed,
        budget,
        epochs: cfg.epochs,
        latest: latest.ok_or_else(|| run_error(&ckpt, "no epoch was trained"))?,
        best: best.ok_or_else(|| run_error(&ckpt, "no epoch was trained"))?,
        dataset_returns: datasets.iter().map(|d| d.return_range()).collect(),
        policy_ood_shares,
    };
    write_json(&paths.eval(), &eval)?;
    Ok(CpqOutcome {
        eval,
        updates,
        update_seconds,
    })
}
