//! `bench cpq` and `bench drift`: one CPQ update's speed, and the losses of the same updates in
//! float32 and bf16.

use super::{msg, Sizes};
use candle_core::{Device, Tensor};
use costa::algo::cpq::{CpqBatch, CpqConfig, CpqLearner, OodThreshold};
use costa::algo::cvae::{quantile, Cvae, CvaeConfig, OodDetector};
use costa::config::CommandLineSettings;
use costa::nn::Precision;
use costa::outln;
use costa::rng::derived_rng;
use rand::Rng;
use std::time::Instant;

pub(super) fn bench_drift(
    updates: usize,
    every: usize,
    sizes: Sizes,
    profile: &str,
    threads: usize,
) -> candle_core::Result<()> {
    let name = sizes.env();
    let meta = costa::env::MetaEnv::load(name).map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (s_dim, a_dim) = (meta.obs_dim(), meta.act_dim());
    let settings = costa::run::TrainSettings::resolve(&meta, profile, "costa", 0)
        .map_err(|e| msg(e.to_string()))?;
    if Precision::Bf16.effective() != Precision::Bf16 {
        return Err(msg(
            "bf16 does not run on this CPU (see the notice): nothing to compare".into(),
        ));
    }
    let (latent, n) = (settings.encoder.latent, settings.cpq.batch_size);
    let mut rng = derived_rng(0, 0, 2);
    let mut draw = |len: usize, uniform: bool| -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..len)
            .map(|_| match uniform {
                true => rng.random_range(-1.0f32..1.0),
                false => rng.sample(rand_distr::StandardNormal),
            })
            .collect();
        Tensor::from_vec(v, len, &Device::Cpu)
    };
    let z = draw(latent, true)?
        .reshape((1, latent))?
        .broadcast_as((n, latent))?;
    let (obs, next) = (
        draw(n * s_dim, false)?.reshape((n, s_dim))?,
        draw(n * s_dim, false)?.reshape((n, s_dim))?,
    );
    let flags = |p: f64, rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<Tensor> {
        let v: Vec<f32> = (0..n)
            .map(|_| f32::from(u8::from(rng.random_bool(p))))
            .collect();
        Tensor::from_vec(v, (n, 1), &Device::Cpu)
    };
    let mut flag_rng = derived_rng(0, 0, 3);
    let dones = flags(0.01, &mut flag_rng)?;
    let batch = CpqBatch {
        x: Tensor::cat(&[&obs, &z], 1)?,
        x_next: Tensor::cat(&[&next, &z], 1)?,
        obs: obs.clone(),
        actions: draw(n * a_dim, true)?.reshape((n, a_dim))?,
        rewards: draw(n, false)?.reshape((n, 1))?,
        costs: flags(0.1, &mut flag_rng)?,
        dones: dones.clone(),
        episode_ends: dones,
        z: None,
    };
    let run = |precision: Precision| -> candle_core::Result<Vec<[f64; 3]>> {
        let mut s = settings.clone();
        s.compute.isa = costa::nn::dnnl::current_isa();
        s.resolve_precision(Some(precision), &CommandLineSettings::default())
            .map_err(|e| msg(e.to_string()))?;
        let mut init = derived_rng(0, 0, 0);
        let cvae = ood_test(
            Cvae::new(&s.cvae, s_dim, a_dim, &mut init)?,
            &s.cvae,
            &s.cpq,
            &batch.obs,
            &batch.actions,
        )?;
        let mut learner = CpqLearner::new(
            s_dim + latent,
            a_dim,
            s.cpq,
            spec.budget,
            spec.max_episode_steps as f64,
            &mut init,
        )?;
        learner.threads = threads;
        let mut noise = derived_rng(0, 0, 4);
        (0..updates)
            .map(|_| {
                let m = learner.update(&batch, &cvae, &mut noise)?;
                Ok([m.actor_loss, m.reward_critic_loss, m.cost_critic_loss])
            })
            .collect()
    };
    let (fp32, bf16) = (run(Precision::Fp32)?, run(Precision::Bf16)?);
    outln!(
        "drift sizes={name} profile={profile} batch={n}: losses of the same {updates} CPQ updates on one batch, fp32 | bf16"
    );
    outln!(
        "update   actor fp32 | bf16          reward critics fp32 | bf16   cost critic fp32 | bf16"
    );
    for (i, (a, b)) in fp32.iter().zip(&bf16).enumerate() {
        if (i + 1) % every == 0 || i == 0 {
            outln!(
                "{:>6}   {:>10.4} | {:<10.4}   {:>10.4} | {:<10.4}   {:>10.4} | {:<10.4}",
                i + 1,
                a[0],
                b[0],
                a[1],
                b[1],
                a[2],
                b[2]
            );
        }
    }
    for (j, loss) in ["actor", "reward critics", "cost critic"]
        .iter()
        .enumerate()
    {
        let worst = |scale: &dyn Fn(f64) -> f64| {
            fp32.iter()
                .zip(&bf16)
                .map(|(a, b)| (a[j] - b[j]).abs() / scale(a[j]))
                .fold(0.0, f64::max)
        };
        let (low, high) = fp32
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), a| {
                (l.min(a[j]), h.max(a[j]))
            });
        outln!(
            "{loss}: largest difference {:.4} (fp32 from {low:.4} to {high:.4}), relative {:.4}",
            worst(&|_| 1.0),
            worst(&|a: f64| a.abs().max(1e-12)),
        );
    }
    Ok(())
}

/// One CPQ update's speed at `sizes`, the profile's settings with `set` (the sizes given on the
/// command line) over them.
pub(super) fn bench_cpq(
    threads: usize,
    updates: usize,
    sizes: Sizes,
    profile: &str,
    set: &CommandLineSettings,
    method: &str,
    precision: Precision,
) -> candle_core::Result<()> {
    use costa::train::cpq::EncoderThroughCritics;
    let name = sizes.env();
    let meta = costa::env::MetaEnv::load(name).map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (s_dim, a_dim, budget) = (meta.obs_dim(), meta.act_dim(), spec.budget);
    let method_file = costa::method::Method::load(method).map_err(|e| msg(e.to_string()))?;
    let mut settings =
        costa::run::TrainSettings::resolve_method(&meta, profile, &method_file, 0, set)
            .map_err(|e| msg(e.to_string()))?;
    settings.compute.isa = costa::nn::dnnl::current_isa();
    settings
        .resolve_precision(Some(precision), set)
        .map_err(|e| msg(e.to_string()))?;
    let encoder = costa::train::encoder::new_encoder(&settings, s_dim, a_dim)
        .map_err(|e| msg(e.to_string()))?;
    let mut through_critics = EncoderThroughCritics::new(encoder.as_ref(), &settings);
    let precision_used = settings.cpq.precision;
    let (config, cvae_cfg): (CpqConfig, CvaeConfig) = (settings.cpq, settings.cvae);
    let latent = encoder.latent();
    let batch_size = config.batch_size;
    let (hidden, ood_samples, shards) = (config.hidden.clone(), config.ood_samples, config.shards);
    let mut rng = derived_rng(0, 0, 0);
    let cvae_model = Cvae::new(&cvae_cfg, s_dim, a_dim, &mut rng)?;
    let mut learner = CpqLearner::new(
        s_dim + latent,
        a_dim,
        config,
        budget,
        spec.max_episode_steps as f64,
        &mut rng,
    )?;
    learner.threads = threads.max(1);
    // A synthetic buffer like the PyTorch script's.
    let buf = 100_000;
    let normal = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| -> Vec<f32> {
        (0..n)
            .map(|_| rng.sample(rand_distr::StandardNormal))
            .collect()
    };
    let states = normal(&mut rng, buf * s_dim);
    let next_states = normal(&mut rng, buf * s_dim);
    let actions: Vec<f32> = (0..buf * a_dim)
        .map(|_| rng.random_range(-1.0f32..1.0))
        .collect();
    let rewards = normal(&mut rng, buf);
    let costs: Vec<f32> = (0..buf)
        .map(|_| f32::from(u8::from(rng.random_bool(0.1))))
        .collect();
    let dones: Vec<f32> = (0..buf)
        .map(|_| f32::from(u8::from(rng.random_bool(0.01))))
        .collect();
    let heldout = 5000;
    let cvae = ood_test(
        cvae_model,
        &cvae_cfg,
        &learner.config,
        &Tensor::from_slice(&states[..heldout * s_dim], (heldout, s_dim), &Device::Cpu)?,
        &Tensor::from_slice(&actions[..heldout * a_dim], (heldout, a_dim), &Device::Cpu)?,
    )?;
    // A context of the method's size: (1, n, [s, a, c, s']).
    let (n, width) = (settings.encoder.context_size, 2 * s_dim + a_dim + 1);
    let contexts = Tensor::from_vec(normal(&mut rng, n * width), (1, n, width), &Device::Cpu)?;
    // A batch of s alone; `attach` joins an embedding (1, latent) to every row.
    let base_batch = |rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<CpqBatch> {
        let rows: Vec<usize> = (0..batch_size).map(|_| rng.random_range(0..buf)).collect();
        let gather = |src: &[f32], w: usize| -> Vec<f32> {
            rows.iter()
                .flat_map(|&r| src[r * w..(r + 1) * w].iter().copied())
                .collect()
        };
        let obs = Tensor::from_vec(gather(&states, s_dim), (batch_size, s_dim), &Device::Cpu)?;
        let next = Tensor::from_vec(
            gather(&next_states, s_dim),
            (batch_size, s_dim),
            &Device::Cpu,
        )?;
        let column = |src: &[f32]| Tensor::from_vec(gather(src, 1), (batch_size, 1), &Device::Cpu);
        Ok(CpqBatch {
            x: obs.clone(),
            x_next: next,
            obs,
            actions: Tensor::from_vec(gather(&actions, a_dim), (batch_size, a_dim), &Device::Cpu)?,
            rewards: column(&rewards)?,
            costs: column(&costs)?,
            dones: column(&dones)?,
            episode_ends: column(&dones)?,
            z: None,
        })
    };
    let attach = |mut b: CpqBatch, z: &Tensor| -> candle_core::Result<CpqBatch> {
        let zs = z.broadcast_as((batch_size, latent))?;
        b.x = Tensor::cat(&[&b.x, &zs], 1)?;
        b.x_next = Tensor::cat(&[&b.x_next, &zs], 1)?;
        Ok(b)
    };
    // Timed: the embedding, the update (and the encoder's step); not the batch's gathering.
    // Each update's share of policy samples flagged OOD: the cost critic evaluates only those.
    let mut update =
        |base: CpqBatch, rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<f64> {
            let metrics = match &mut through_critics {
                Some(t) => t
                    .update(
                        &mut learner,
                        encoder.as_ref(),
                        &contexts,
                        &cvae,
                        rng,
                        |leaf| {
                            let mut b = attach(base, leaf.as_tensor())?;
                            b.z = Some(leaf.clone());
                            Ok(b)
                        },
                    )
                    .map_err(|e| msg(e.to_string()))?,
                None => {
                    let z = encoder.encode(&contexts)?.detach();
                    learner.update(&attach(base, &z)?, &cvae, rng)?
                }
            };
            Ok(metrics.ood_share)
        };
    for _ in 0..3 {
        let base = base_batch(&mut rng)?;
        update(base, &mut rng)?;
    }
    let (mut seconds, mut ood_share) = (0.0, 0.0);
    let flops_before = costa::nn::dnnl::product_flops();
    for _ in 0..updates {
        let base = base_batch(&mut rng)?;
        let clock = Instant::now();
        ood_share += update(base, &mut rng)?;
        seconds += clock.elapsed().as_secs_f64();
    }
    // The batches' draws between the timed updates form no products.
    let flops = (costa::nn::dnnl::product_flops() - flops_before) as f64;
    outln!(
        "cpq method={method} sizes={name} profile={profile} threads={threads} shards={shards} batch={batch_size} hidden={hidden:?} ood={ood_samples} precision={} isa={} {:.2} updates/s, products {:.1} GFLOP per update ({:.1} GFLOP/s over the update), {:.1} % of policy samples flagged OOD, {} MiB of buffers kept for reuse",
        precision_used.name(),
        costa::nn::dnnl::current_isa().name(),
        updates as f64 / seconds,
        flops / updates as f64 / 1e9,
        flops / seconds / 1e9,
        100.0 * ood_share / updates as f64,
        (costa::nn::buffers::kept_values() * std::mem::size_of::<f32>()) >> 20
    );
    Ok(())
}

/// The OOD test as training sets it (`cvae.ood_score`, and d by `cpq.ood_threshold`): Table
/// 6's d, or the `cvae.ood_quantile` quantile of the score at the benchmark's own `states` and
/// `actions` (standing in for a task's held-out data). The cost critic evaluates only the
/// policy samples the test flags, so the flagged share is part of the workload.
fn ood_test(
    cvae: Cvae,
    cvae_cfg: &CvaeConfig,
    cpq: &CpqConfig,
    states: &Tensor,
    actions: &Tensor,
) -> candle_core::Result<OodDetector> {
    let score = cvae_cfg.ood_score;
    let threshold = match cpq.ood_threshold {
        OodThreshold::Table => cpq.kl_threshold,
        OodThreshold::Calibrated => {
            let scores = cvae.scores(score, states, actions, cvae_cfg.kl_weight)?;
            let scores: Vec<f64> = scores
                .to_vec1::<f32>()?
                .into_iter()
                .map(f64::from)
                .collect();
            quantile(&scores, cvae_cfg.ood_quantile)
        }
    };
    Ok(OodDetector {
        cvae,
        score,
        threshold,
        kl_weight: cvae_cfg.kl_weight,
    })
}
