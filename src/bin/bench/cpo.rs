//! `bench policy-step` and `bench value-fit`: CPO's policy update and value fitting at Ant's
//! sizes.

use super::msg;
use candle_core::{Device, Tensor};
use costa::nn::Precision;
use costa::outln;
use costa::rng::derived_rng;
use rand::Rng;
use std::time::Instant;

pub(super) fn bench_policy_step(threads: usize, updates: usize) -> candle_core::Result<()> {
    use costa::algo::cpo::{update_policy, Batch, CpoConfig};
    let meta = costa::env::MetaEnv::load("ant-dir").map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (cfg, _): (CpoConfig, _) =
        costa::config::layered("cpo", &[(&spec.path, spec.overrides("cpo"))])
            .map_err(|e| msg(e.to_string()))?;
    let (obs_dim, act_dim, n) = (meta.obs_dim(), meta.act_dim(), cfg.steps_per_epoch);
    let mut rng = derived_rng(0, 0, 0);
    let mut normal = |shape: (usize, usize)| -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..shape.0 * shape.1)
            .map(|_| rng.sample(rand_distr::StandardNormal))
            .collect();
        Tensor::from_vec(v, shape, &Device::Cpu)
    };
    let batch = Batch {
        obs: normal((n, obs_dim))?,
        actions: normal((n, act_dim))?,
        advantages: normal((n, 1))?.squeeze(1)?,
        cost_advantages: normal((n, 1))?.squeeze(1)?,
        returns: normal((n, 1))?,
        cost_returns: normal((n, 1))?,
    };
    // The collection's own policy, as `collect --seed 0` initialises it.
    let policy = costa::collect::Learner::new(obs_dim, act_dim, &cfg, 0)?.policy;
    // A feasible constraint value: the search may take the full step.
    let c = -0.05;
    update_policy(&policy, &batch, c, &cfg, threads)?;
    let clock = Instant::now();
    for _ in 0..updates {
        update_policy(&policy, &batch, c, &cfg, threads)?;
    }
    outln!(
        "policy-step sizes=ant-dir states={n} cg_iters={} threads={threads} {:.3} s/update",
        cfg.cg_iters,
        clock.elapsed().as_secs_f64() / updates as f64
    );
    Ok(())
}

pub(super) fn bench_value_fit(
    threads: usize,
    epochs: usize,
    precision: Precision,
) -> candle_core::Result<()> {
    use costa::algo::cpo::{CpoConfig, ValueNet};
    let meta = costa::env::MetaEnv::load("ant-dir").map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (cfg, _): (CpoConfig, _) =
        costa::config::layered("cpo", &[(&spec.path, spec.overrides("cpo"))])
            .map_err(|e| msg(e.to_string()))?;
    let precision = precision.effective();
    let (obs_dim, n) = (meta.obs_dim(), cfg.steps_per_epoch);
    let mut rng = derived_rng(0, 0, 0);
    let mut normal = |len: usize| -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..len)
            .map(|_| rng.sample(rand_distr::StandardNormal))
            .collect();
        Tensor::from_vec(v, len, &Device::Cpu)
    };
    let states = normal(n * obs_dim)?.reshape((n, obs_dim))?;
    let (returns, cost_returns) = (normal(n)?.reshape((n, 1))?, normal(n)?.reshape((n, 1))?);
    let mut rng = derived_rng(0, 0, 1);
    let mut value = ValueNet::new(obs_dim, &cfg.hidden, cfg.value_lr, precision, &mut rng)?;
    let mut cost_value = ValueNet::new(obs_dim, &cfg.hidden, cfg.value_lr, precision, &mut rng)?;
    let mut epoch = || -> candle_core::Result<()> {
        let iters = cfg.value_iters;
        if threads > 1 {
            let (a, b) = std::thread::scope(|scope| {
                let h = scope.spawn(|| value.fit(&states, &returns, iters));
                let b = cost_value.fit(&states, &cost_returns, iters);
                (h.join().expect("value fit thread"), b)
            });
            a?;
            b?;
        } else {
            value.fit(&states, &returns, iters)?;
            cost_value.fit(&states, &cost_returns, iters)?;
        }
        Ok(())
    };
    epoch()?;
    let clock = Instant::now();
    for _ in 0..epochs {
        epoch()?;
    }
    outln!(
        "value-fit sizes=ant-dir states={n} iters={} threads={threads} precision={} isa={} {:.3} s/epoch",
        cfg.value_iters,
        precision.name(),
        costa::nn::dnnl::current_isa().name(),
        clock.elapsed().as_secs_f64() / epochs as f64
    );
    Ok(())
}
