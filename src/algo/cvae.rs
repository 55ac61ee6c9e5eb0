//! The per-task conditional VAE of SPEC section 5, used to detect out-of-distribution actions:
//! encoder (s, a) -> hidden -> (mu, log-std clamped), decoder (s, z) -> hidden -> tanh action;
//! loss per sample = squared reconstruction error summed over the action dims + kl_weight *
//! KL(q(z | s, a) || N(0, I)) summed over the latent dims, averaged over the batch (the
//! authors' scaling, on which Table 6's thresholds d were read). An action is OOD when its
//! posterior's KL reaches the env's threshold d.

use crate::config::check;
use crate::data::Transitions;
use crate::nn::whole::WeightGrads;
use crate::nn::{self, adam::Adam, Activation, Mlp};
use candle_core::{DType, Device, Result, Tensor, D};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of the CVAE.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CvaeConfig {
    pub hidden: Vec<usize>,
    pub latent: usize,
    /// Clamp of the posterior log-std, [low, high].
    pub log_std_range: [f64; 2],
    pub kl_weight: f64,
    pub lr: f64,
    pub batch_size: usize,
    pub epochs: usize,
    /// Precision of the encoder's and decoder's matrix products.
    #[serde(default, skip_serializing_if = "crate::nn::Precision::is_fp32")]
    pub precision: crate::nn::Precision,
}

/// A conditional VAE over actions given states.
pub struct Cvae {
    pub encoder: Mlp,
    pub decoder: Mlp,
    pub latent: usize,
    pub log_std_range: [f64; 2],
}

/// Rows of `[s, a]` (n, obs + act) and of `s` (n, obs) for transitions `rows`, f32.
fn state_action_rows(data: &Transitions, rows: &[usize]) -> Result<(Tensor, Tensor)> {
    let (o, a) = (data.obs_dim, data.act_dim);
    let mut sa = Vec::with_capacity(rows.len() * (o + a));
    let mut s = Vec::with_capacity(rows.len() * o);
    for &r in rows {
        let obs = &data.observations[r * o..(r + 1) * o];
        sa.extend_from_slice(obs);
        sa.extend_from_slice(&data.actions[r * a..(r + 1) * a]);
        s.extend_from_slice(obs);
    }
    Ok((
        nn::matrix(sa, rows.len(), o + a)?,
        nn::matrix(s, rows.len(), o)?,
    ))
}

impl Cvae {
    /// Fresh networks for these dims.
    pub fn new(
        cfg: &CvaeConfig,
        obs_dim: usize,
        act_dim: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let sizes = |input: usize, output: usize| -> Vec<usize> {
            std::iter::once(input)
                .chain(cfg.hidden.iter().copied())
                .chain(std::iter::once(output))
                .collect()
        };
        Ok(Cvae {
            encoder: Mlp::new(
                &sizes(obs_dim + act_dim, 2 * cfg.latent),
                Activation::Relu,
                rng,
                DType::F32,
            )?
            .with_precision(cfg.precision),
            decoder: Mlp::new(
                &sizes(obs_dim + cfg.latent, act_dim),
                Activation::Relu,
                rng,
                DType::F32,
            )?
            .with_precision(cfg.precision),
            latent: cfg.latent,
            log_std_range: cfg.log_std_range,
        })
    }

    /// Posterior mean and clamped log-std, each (n, latent), of `[s, a]` rows.
    pub fn posterior(&self, state_action: &Tensor) -> Result<(Tensor, Tensor)> {
        self.split(&self.encoder.forward(state_action)?)
    }

    /// The encoder's output (n, 2 latent) as mean and clamped log-std.
    fn split(&self, out: &Tensor) -> Result<(Tensor, Tensor)> {
        let mu = out.narrow(D::Minus1, 0, self.latent)?;
        let log_std = out
            .narrow(D::Minus1, self.latent, self.latent)?
            .clamp(self.log_std_range[0], self.log_std_range[1])?;
        Ok((mu, log_std))
    }

    /// KL(N(mu, sigma^2) || N(0, I)) summed over latent dims: (n).
    pub fn kl(mu: &Tensor, log_std: &Tensor) -> Result<Tensor> {
        let var = (log_std * 2.0)?.exp()?;
        let per_dim = ((mu.sqr()? + var)? - 1.0)? * 0.5;
        (per_dim? - log_std)?.sum(D::Minus1)
    }

    /// The OOD score of each `[s, a]` row: its posterior's KL to the prior.
    pub fn kl_scores(&self, state_action: &Tensor) -> Result<Vec<f32>> {
        let (mu, log_std) = self.posterior(state_action)?;
        Cvae::kl(&mu, &log_std)?.to_vec1::<f32>()
    }

    /// The training loss on a batch with reparameterisation noise `noise` (n, latent):
    /// `(total, reconstruction, kl)`, each a batch mean of a per-sample sum (over action dims,
    /// over latent dims), and the encoder's and decoder's weight gradients, which the loss's
    /// backward pass fills (see [`crate::nn::whole`]).
    pub fn loss(
        &self,
        state_action: &Tensor,
        state: &Tensor,
        action: &Tensor,
        noise: &Tensor,
        kl_weight: f64,
    ) -> Result<(Tensor, f64, f64, [WeightGrads; 2])> {
        let (out, encoder_grads) = self.encoder.forward_whole(state_action, true)?;
        let (mu, log_std) = self.split(&out)?;
        let z = (&mu + (log_std.exp()? * noise)?)?;
        let (decoded, decoder_grads) = self
            .decoder
            .forward_whole(&Tensor::cat(&[state, &z], D::Minus1)?, true)?;
        let decoded = decoded.tanh()?;
        let reconstruction = decoded.sub(action)?.sqr()?.sum(D::Minus1)?.mean_all()?;
        let kl = Cvae::kl(&mu, &log_std)?.mean_all()?;
        let total = (&reconstruction + (&kl * kl_weight)?)?;
        Ok((
            total,
            reconstruction.to_scalar::<f32>()? as f64,
            kl.to_scalar::<f32>()? as f64,
            [encoder_grads, decoder_grads],
        ))
    }
}

/// Per-epoch figures of CVAE training.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CvaeEpoch {
    pub epoch: usize,
    /// Batch means of the squared error summed over action dims, and of the KL (nats).
    pub reconstruction: f64,
    pub kl: f64,
}

/// Trains a CVAE on the state-action pairs of `data`.
pub fn train(
    data: &Transitions,
    cfg: &CvaeConfig,
    rng: &mut ChaCha8Rng,
) -> Result<(Cvae, Vec<CvaeEpoch>)> {
    let model = Cvae::new(cfg, data.obs_dim, data.act_dim, rng)?;
    let vars: Vec<candle_core::Var> = model
        .encoder
        .vars()
        .into_iter()
        .chain(model.decoder.vars())
        .collect();
    let mut optimiser = Adam::new(&vars, cfg.lr);
    let mut rows: Vec<usize> = (0..data.len()).collect();
    let mut history = Vec::with_capacity(cfg.epochs);
    let a = data.act_dim;
    for epoch in 1..=cfg.epochs {
        rows.shuffle(rng);
        let (mut reconstruction_sum, mut kl_sum, mut batches) = (0.0, 0.0, 0usize);
        for chunk in rows.chunks(cfg.batch_size) {
            let (sa, s) = state_action_rows(data, chunk)?;
            let actions: Vec<f32> = chunk
                .iter()
                .flat_map(|&r| data.actions[r * a..(r + 1) * a].iter().copied())
                .collect();
            let action = nn::matrix(actions, chunk.len(), a)?;
            let noise: Vec<f32> = (0..chunk.len() * cfg.latent)
                .map(|_| rng.sample(StandardNormal))
                .collect();
            let noise = Tensor::from_vec(noise, (chunk.len(), cfg.latent), &Device::Cpu)?;
            let (loss, reconstruction, kl, [encoder_grads, decoder_grads]) =
                model.loss(&sa, &s, &action, &noise, cfg.kl_weight)?;
            let mut grads = loss.backward()?;
            encoder_grads.add_into(&model.encoder.vars(), &mut grads)?;
            decoder_grads.add_into(&model.decoder.vars(), &mut grads)?;
            optimiser.step(&vars, &grads)?;
            reconstruction_sum += reconstruction;
            kl_sum += kl;
            batches += 1;
        }
        history.push(CvaeEpoch {
            epoch,
            reconstruction: reconstruction_sum / batches.max(1) as f64,
            kl: kl_sum / batches.max(1) as f64,
        });
    }
    Ok((model, history))
}

/// The CVAE's KL scores of the data's own actions and of uniform-random actions at the same
/// states: the basis of the threshold d.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct KlFigures {
    /// Mean KL (nats) of data actions and of uniform-random actions.
    pub data_mean: f64,
    pub uniform_mean: f64,
    /// Share of data actions and of uniform actions with KL >= d (flagged OOD).
    pub data_ood_share: f64,
    pub uniform_ood_share: f64,
}

/// [`KlFigures`] on transitions `rows`, uniform actions drawn in [-1, 1], threshold `d`.
pub fn kl_data_vs_uniform(
    model: &Cvae,
    data: &Transitions,
    rows: &[usize],
    d: f64,
    rng: &mut ChaCha8Rng,
) -> Result<KlFigures> {
    let (sa, _) = state_action_rows(data, rows)?;
    // The same rows with their action columns replaced by uniform draws.
    let (o, a) = (data.obs_dim, data.act_dim);
    let mut random: Vec<f32> = sa.flatten_all()?.to_vec1::<f32>()?;
    for row in random.chunks_mut(o + a) {
        row[o..]
            .iter_mut()
            .for_each(|x| *x = rng.random_range(-1.0..=1.0));
    }
    let sa_random = nn::matrix(random, rows.len(), o + a)?;
    let n = rows.len().max(1) as f64;
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let share = |v: &[f32]| v.iter().filter(|&&x| x as f64 >= d).count() as f64 / n;
    let (data_kl, uniform_kl) = (model.kl_scores(&sa)?, model.kl_scores(&sa_random)?);
    Ok(KlFigures {
        data_mean: mean(&data_kl),
        uniform_mean: mean(&uniform_kl),
        data_ood_share: share(&data_kl),
        uniform_ood_share: share(&uniform_kl),
    })
}

impl CvaeConfig {
    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let bad = |k: &str, m: &str| Err((k.to_string(), m.to_string()));
        check::counts(&[
            ("latent", self.latent),
            ("batch_size", self.batch_size),
            ("epochs", self.epochs),
        ])?;
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return bad("hidden", "needs one or more non-zero sizes");
        }
        if self.log_std_range[0] >= self.log_std_range[1] {
            return bad("log_std_range", "must be [low, high] with low < high");
        }
        check::positive(&[("lr", self.lr)])
    }
}
