//! `bench`: training-workload benchmarks that print their own figures.
//! `bench cpq` measures one context-conditioned CPQ update at the workload of
//! `../shared/bench/cpq_torch.py` (AntDir sizes: state 29 + latent 16, action 8, batch 1024,
//! CQL with 10 repeated actions, 10 OOD samples per state); `bench encoder` one training step
//! of the context encoder at the env's sizes; `bench value-fit` one CPO epoch's value fitting
//! at Ant sizes (the yardstick's `valuefit`). Each takes `--precision fp32,bf16` to measure
//! both back to back.

use candle_core::{Device, Tensor};
use clap::{Parser, Subcommand, ValueEnum};
use costa::algo::cpq::{CpqBatch, CpqConfig, CpqLearner};
use costa::algo::cvae::{Cvae, CvaeConfig, OodDetector, OodScore};
use costa::nn::Precision;
use costa::outln;
use costa::rng::derived_rng;
use rand::Rng;
use std::process::ExitCode;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser)]
#[command(name = "bench", about = "Benchmarks of the training workloads")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Updates per second of one CPQ update (actor, temperature, 2 reward critics with the gate
    /// and CQL, cost critic with the OOD penalty, Polyak targets).
    Cpq {
        /// Threads for the update's independent losses and shards (each product on one core).
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 1)]
        threads: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 100)]
        updates: usize,
        #[arg(long, value_enum, default_value_t = Sizes::AntDir)]
        sizes: Sizes,
        /// The profile whose `[cpq]` and `[cvae]` sections apply after the env's (network
        /// sizes, batch, OOD samples), as `train --profile` does.
        #[arg(long, default_value = "paper")]
        profile: String,
        /// Rows of the update's batch, instead of the profile's `cpq.batch_size` (the demo: 256).
        #[arg(long, value_parser = costa::config::parse_positive)]
        batch: Option<usize>,
        /// Hidden widths of the actor and the critics, instead of the profile's `cpq.hidden`
        /// (the demo: 256,256).
        #[arg(long, value_delimiter = ',', value_parser = costa::config::parse_positive)]
        hidden: Option<Vec<usize>>,
        /// Policy samples per state for the OOD and CQL terms, instead of the profile's
        /// `cpq.ood_samples` (the demo: 4).
        #[arg(long, value_parser = costa::config::parse_positive)]
        ood_samples: Option<usize>,
        /// Methods (assets/methods/), measured back to back: each update embeds a context of
        /// the method's size with its encoder, in the update's graph for CORRO and PEARL
        /// (their encoder's step included), as a constant otherwise.
        #[arg(long, value_delimiter = ',', default_value = "costa")]
        method: Vec<String>,
        /// Precisions of the matrix products, measured back to back (per method): fp32, bf16
        /// (oneDNN; float32 with a notice where the CPU has no bf16 product).
        #[arg(long, value_enum, value_delimiter = ',', default_value = "fp32")]
        precision: Vec<Precision>,
    },
    /// Steps per second of one context-encoder training step (Eq. 7 on a meta-batch of 8
    /// contexts of 300 transitions per task, all ordered task pairs for L_cc, AdamW).
    Encoder {
        /// Threads for the step's two shards (each product on one core), as `train` runs it.
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 1)]
        threads: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 30)]
        steps: usize,
        #[arg(long, value_enum, default_value_t = Sizes::AntDir)]
        sizes: Sizes,
        #[arg(long, value_enum, value_delimiter = ',', default_value = "fp32")]
        precision: Vec<Precision>,
    },
    /// bf16 against float32 on the same learning problem: COSTA's CPQ learner at the env's
    /// sizes (the profile's networks), from the same initial weights, on one fixed batch with
    /// the same noise, `updates` times; prints both runs' losses every `every` updates and
    /// each loss's largest relative difference.
    Drift {
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 200)]
        updates: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 20)]
        every: usize,
        #[arg(long, value_enum, default_value_t = Sizes::CheetahWalk)]
        sizes: Sizes,
        #[arg(long, default_value = "paper")]
        profile: String,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 2)]
        threads: usize,
    },
    /// Seconds per CPO epoch of value fitting at AntDir's sizes: the value and cost-value
    /// networks (cpo.toml: [obs, 256, 256, 1] tanh, Adam) fitted full-batch on one epoch of
    /// states (steps_per_epoch), value_iters iterations each; on two threads side by side as
    /// `collect` runs them, or one after the other on one.
    ValueFit {
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 1)]
        threads: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 3)]
        epochs: usize,
        #[arg(long, value_enum, value_delimiter = ',', default_value = "fp32")]
        precision: Vec<Precision>,
    },
    /// Seconds per CPO policy update at AntDir's sizes: one epoch of states (steps_per_epoch,
    /// synthetic), the [obs, 256, 256, act] tanh policy, the gradients of both surrogates,
    /// cg_iters conjugate-gradient iterations on Fisher products for each, and the line
    /// search, as `collect` runs it; the Fisher products on `--threads` threads.
    PolicyStep {
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 1)]
        threads: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 5)]
        updates: usize,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Sizes {
    /// AntDir's config (assets/envs/ant-dir.toml): state 29, action 8, CQL on, d 26, b 25
    AntDir,
    /// CheetahWalk's config: state 21, action 6, CQL off, d 12, b 10
    CheetahWalk,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Read by candle once, before its first operation. Every benchmark spreads independent
    // work (a CPQ update's losses and shards, the encoder step's shards, the two value nets)
    // over its threads, each product on one core, as `train` and `collect` do.
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    let result = match cli.command {
        Command::Cpq {
            threads,
            updates,
            sizes,
            profile,
            batch,
            hidden,
            ood_samples,
            method,
            precision,
        } => {
            let shape = CpqShape {
                batch,
                hidden,
                ood_samples,
            };
            method.iter().try_for_each(|m| {
                precision
                    .iter()
                    .try_for_each(|&p| bench_cpq(threads, updates, sizes, &profile, &shape, m, p))
            })
        }
        Command::Encoder {
            threads,
            steps,
            sizes,
            precision,
        } => precision
            .iter()
            .try_for_each(|&p| bench_encoder(threads, steps, sizes, p)),
        Command::Drift {
            updates,
            every,
            sizes,
            profile,
            threads,
        } => bench_drift(updates, every, sizes, &profile, threads),
        Command::ValueFit {
            threads,
            epochs,
            precision,
        } => precision
            .iter()
            .try_for_each(|&p| bench_value_fit(threads, epochs, p)),
        Command::PolicyStep { threads, updates } => bench_policy_step(threads, updates),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            costa::errln!("error: {e}");
            ExitCode::from(1)
        }
    }
}

impl Sizes {
    fn env(self) -> &'static str {
        match self {
            Sizes::AntDir => "ant-dir",
            Sizes::CheetahWalk => "cheetah-walk",
        }
    }
}

fn msg(e: String) -> candle_core::Error {
    candle_core::Error::Msg(e)
}

fn bench_drift(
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
        s.resolve_precision(Some(precision));
        let mut init = derived_rng(0, 0, 0);
        let cvae = table_test(
            Cvae::new(&s.cvae, s_dim, a_dim, &mut init)?,
            &s.cvae,
            &s.cpq,
        );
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

fn bench_policy_step(threads: usize, updates: usize) -> candle_core::Result<()> {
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

fn bench_value_fit(threads: usize, epochs: usize, precision: Precision) -> candle_core::Result<()> {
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
        "value-fit sizes=ant-dir states={n} iters={} threads={threads} precision={} {:.3} s/epoch",
        cfg.value_iters,
        precision.name(),
        clock.elapsed().as_secs_f64() / epochs as f64
    );
    Ok(())
}

fn bench_encoder(
    threads: usize,
    steps: usize,
    sizes: Sizes,
    precision: Precision,
) -> candle_core::Result<()> {
    use costa::algo::encoder::{CostDecoder, EncoderConfig};
    use costa::data::context::transition_width;
    use costa::train::encoder::{encoder_step, EncoderData, EncoderNets};
    let name = sizes.env();
    let meta = costa::env::MetaEnv::load(name).map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (o, a, tasks) = (meta.obs_dim(), meta.act_dim(), spec.num_train_tasks());
    let (cfg, _): (EncoderConfig, _) =
        costa::config::layered("encoder", &[(&spec.path, spec.overrides("encoder"))])
            .map_err(|e| msg(e.to_string()))?;
    let mut rng = derived_rng(0, 0, 0);
    // Synthetic datasets and relabelling of the env's sizes.
    let len = 20_000;
    let datasets: Vec<costa::data::Transitions> = (0..tasks)
        .map(|_| {
            let mut t = costa::data::Transitions::new(o, a);
            for _ in 0..len {
                let s: Vec<f32> = (0..o)
                    .map(|_| rng.sample(rand_distr::StandardNormal))
                    .collect();
                let u: Vec<f32> = (0..a).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let cost = f32::from(u8::from(rng.random_bool(0.1)));
                t.push(&s, &u, 0.0, cost, &s, false, false);
            }
            t
        })
        .collect();
    let table: Vec<Vec<Vec<f32>>> = (0..tasks)
        .map(|_| {
            (0..tasks)
                .map(|_| {
                    (0..len)
                        .map(|_| f32::from(u8::from(rng.random_bool(0.1))))
                        .collect()
                })
                .collect()
        })
        .collect();
    let mut nets = EncoderNets::Costa {
        encoder: cfg.build(transition_width(o, a), &mut rng)?,
        decoder: CostDecoder::new(o, a, cfg.latent, &cfg.decoder_hidden, &mut rng)?,
    };
    nets.set_precision(precision);
    let mut opt = costa::nn::adam::Adam::with_weight_decay(&nets.vars(), cfg.lr, cfg.weight_decay);
    let data = EncoderData {
        datasets: &datasets,
        table: &table,
    };
    let step = |opt: &mut costa::nn::adam::Adam, rng: &mut rand_chacha::ChaCha8Rng| {
        encoder_step(&nets, opt, &data, &cfg, rng, threads).map_err(|e| msg(e.to_string()))
    };
    for _ in 0..3 {
        step(&mut opt, &mut rng)?;
    }
    let clock = Instant::now();
    for _ in 0..steps {
        step(&mut opt, &mut rng)?;
    }
    outln!(
        "encoder sizes={name} tasks={tasks} threads={threads} precision={} {:.2} steps/s",
        precision.effective().name(),
        steps as f64 / clock.elapsed().as_secs_f64()
    );
    Ok(())
}

/// The update's sizes that `bench cpq` sets over the profile's (none: the profile's).
struct CpqShape {
    batch: Option<usize>,
    hidden: Option<Vec<usize>>,
    ood_samples: Option<usize>,
}

fn bench_cpq(
    threads: usize,
    updates: usize,
    sizes: Sizes,
    profile: &str,
    shape: &CpqShape,
    method: &str,
    precision: Precision,
) -> candle_core::Result<()> {
    use costa::train::cpq::EncoderThroughCritics;
    let name = sizes.env();
    let meta = costa::env::MetaEnv::load(name).map_err(|e| msg(e.to_string()))?;
    let spec = &meta.spec;
    let (s_dim, a_dim, budget) = (meta.obs_dim(), meta.act_dim(), spec.budget);
    let mut settings = costa::run::TrainSettings::resolve(&meta, profile, method, 0)
        .map_err(|e| msg(e.to_string()))?;
    settings.resolve_precision(Some(precision));
    if let Some(batch) = shape.batch {
        settings.cpq.batch_size = batch;
    }
    if let Some(hidden) = &shape.hidden {
        settings.cpq.hidden = hidden.clone();
    }
    if let Some(samples) = shape.ood_samples {
        settings.cpq.ood_samples = samples;
    }
    let encoder = costa::train::encoder::new_encoder(&settings, s_dim, a_dim)
        .map_err(|e| msg(e.to_string()))?;
    let mut through_critics = EncoderThroughCritics::new(encoder.as_ref(), &settings);
    let precision_used = settings.cpq.precision;
    let (config, cvae_cfg): (CpqConfig, CvaeConfig) = (settings.cpq, settings.cvae);
    let latent = encoder.latent();
    let batch_size = config.batch_size;
    let (hidden, ood_samples) = (config.hidden.clone(), config.ood_samples);
    let mut rng = derived_rng(0, 0, 0);
    let cvae = table_test(
        Cvae::new(&cvae_cfg, s_dim, a_dim, &mut rng)?,
        &cvae_cfg,
        &config,
    );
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
    let mut update =
        |base: CpqBatch, rng: &mut rand_chacha::ChaCha8Rng| -> candle_core::Result<()> {
            match &mut through_critics {
                Some(t) => {
                    t.update(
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
                    .map_err(|e| msg(e.to_string()))?;
                }
                None => {
                    let z = encoder.encode(&contexts)?.detach();
                    learner.update(&attach(base, &z)?, &cvae, rng)?;
                }
            }
            Ok(())
        };
    for _ in 0..3 {
        let base = base_batch(&mut rng)?;
        update(base, &mut rng)?;
    }
    let mut seconds = 0.0;
    for _ in 0..updates {
        let base = base_batch(&mut rng)?;
        let clock = Instant::now();
        update(base, &mut rng)?;
        seconds += clock.elapsed().as_secs_f64();
    }
    outln!(
        "cpq method={method} sizes={name} profile={profile} threads={threads} batch={batch_size} hidden={hidden:?} ood={ood_samples} precision={} {:.2} updates/s",
        precision_used.name(),
        updates as f64 / seconds
    );
    Ok(())
}

/// A CVAE as the OOD test of Table 6 (the KL score, the env's d): the benchmarks' CVAEs are
/// untrained, so a calibrated threshold would mean nothing, and the workload stays the same
/// whatever `cvae.ood_score` says.
fn table_test(cvae: Cvae, cvae_cfg: &CvaeConfig, cpq: &CpqConfig) -> OodDetector {
    OodDetector {
        cvae,
        score: OodScore::Kl,
        threshold: cpq.kl_threshold,
        kl_weight: cvae_cfg.kl_weight,
    }
}
