//! The cost-aware context encoder (SPEC section 6, paper Eq. 3-5): i.i.d. contexts of
//! transitions (s, a, c, s'), an attention encoder with separate value and weight networks,
//! and the distance-metric (Eq. 4) and cost-contrastive (Eq. 5) losses; the baselines' encoders
//! are its siblings (`focal`).

pub mod focal;

use crate::data::context::transition_width;
use crate::data::context::{set_costs, split_rows};
use crate::nn::{Activation, Mlp};
use candle_core::{DType, Device, Result, Tensor, Var, D};
use rand_chacha::ChaCha8Rng;

/// What the policy and the trainer need of a context encoder, so that other encoders (the
/// baselines' mean pooling, probabilistic or per-transition encoders) plug into the same
/// trainer: contexts (B, n, width) -> embeddings (B, latent).
pub trait ContextEncoder {
    /// Embeddings of contexts (B, n, width) -> (B, latent).
    fn encode(&self, contexts: &Tensor) -> Result<Tensor>;
    /// The trainable variables, in a fixed order (checkpoints use it).
    fn vars(&self) -> Vec<Var>;
    /// Size of an embedding.
    fn latent(&self) -> usize;
}

/// Eq. 3: `z = sum_j softmax(m(e))_j v(e_j)` with separate MLPs v (value) and m (logit), or,
/// in the authors' variant, one MLP whose last output is the logit and `tanh` on z.
pub struct AttentionEncoder {
    /// v: `[width, hidden..., latent]`, or `[width, hidden..., latent + 1]` when shared.
    pub value: Mlp,
    /// m: `[width, hidden..., 1]`; `None` when the value network's last output is the logit.
    pub weight: Option<Mlp>,
    pub latent: usize,
}

impl AttentionEncoder {
    /// Separate networks `[width, hidden..., latent]` and `[width, hidden..., 1]`, ReLU.
    pub fn new(
        width: usize,
        hidden: &[usize],
        latent: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        Ok(AttentionEncoder {
            value: Mlp::new(
                &layer_sizes(width, hidden, latent),
                Activation::Relu,
                rng,
                DType::F32,
            )?,
            weight: Some(Mlp::new(
                &layer_sizes(width, hidden, 1),
                Activation::Relu,
                rng,
                DType::F32,
            )?),
            latent,
        })
    }

    /// The authors' variant: one trunk `[width, hidden..., latent + 1]`, tanh on z.
    pub fn shared_trunk(
        width: usize,
        hidden: &[usize],
        latent: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        Ok(AttentionEncoder {
            value: Mlp::new(
                &layer_sizes(width, hidden, latent + 1),
                Activation::Relu,
                rng,
                DType::F32,
            )?,
            weight: None,
            latent,
        })
    }

    /// Per-transition values (B, n, latent) and attention logits (B, n).
    fn values_and_logits(&self, contexts: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, n, width) = contexts.dims3()?;
        let flat = contexts.reshape((b * n, width))?;
        let out = self.value.forward(&flat)?;
        let (values, logits) = match &self.weight {
            Some(weight) => (out, weight.forward(&flat)?),
            None => (
                out.narrow(D::Minus1, 0, self.latent)?,
                out.narrow(D::Minus1, self.latent, 1)?,
            ),
        };
        Ok((
            values.reshape((b, n, self.latent))?,
            logits.reshape((b, n))?,
        ))
    }

    /// Attention weights of each context's transitions: contexts (B, n, width) -> (B, n),
    /// each row summing to 1.
    pub fn attention(&self, contexts: &Tensor) -> Result<Tensor> {
        candle_nn::ops::softmax(&self.values_and_logits(contexts)?.1, D::Minus1)
    }
}

impl ContextEncoder for AttentionEncoder {
    fn encode(&self, contexts: &Tensor) -> Result<Tensor> {
        let (values, logits) = self.values_and_logits(contexts)?;
        let weights = candle_nn::ops::softmax(&logits, D::Minus1)?.unsqueeze(D::Minus1)?;
        let z = values.broadcast_mul(&weights)?.sum(1)?;
        match self.weight {
            Some(_) => Ok(z),
            None => z.tanh(),
        }
    }

    fn vars(&self) -> Vec<Var> {
        let mut vars = self.value.vars();
        if let Some(weight) = &self.weight {
            vars.extend(weight.vars());
        }
        vars
    }

    fn latent(&self) -> usize {
        self.latent
    }
}

/// No encoder (Vanilla): embeddings of width 0, so the policy and the critics see s alone.
pub struct NoContext;

impl ContextEncoder for NoContext {
    fn encode(&self, contexts: &Tensor) -> Result<Tensor> {
        Tensor::zeros((contexts.dim(0)?, 0), DType::F32, &Device::Cpu)
    }
    fn vars(&self) -> Vec<Var> {
        Vec::new()
    }
    fn latent(&self) -> usize {
        0
    }
}

/// A fresh encoder of `kind` for context rows of `width` values (initialised from `rng`).
pub fn build_encoder(
    kind: crate::method::EncoderKind,
    cfg: &EncoderConfig,
    width: usize,
    rng: &mut ChaCha8Rng,
) -> Result<Box<dyn ContextEncoder>> {
    use crate::method::EncoderKind;
    Ok(match kind {
        EncoderKind::Costa => Box::new(cfg.build(width, rng)?),
        EncoderKind::Focal => Box::new(focal::MeanPoolEncoder::new(
            width,
            &cfg.hidden,
            cfg.latent,
            rng,
        )?),
        EncoderKind::None => Box::new(NoContext),
    })
}

/// `[input, hidden..., output]`.
pub(crate) fn layer_sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    std::iter::once(input)
        .chain(hidden.iter().copied())
        .chain(std::iter::once(output))
        .collect()
}

/// Squared distances `||z_i - z_j||^2` of two batches of embeddings (B, latent) -> (B).
fn squared_distance(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.sub(b)?.sqr()?.sum(D::Minus1)
}

/// `lambda / (||a - b||^p + eps)` from squared distances; p = 2 avoids the square root (whose
/// gradient is infinite at 0).
fn repulsion(d2: &Tensor, lambda: f64, p: f64, eps: f64) -> Result<Tensor> {
    let dp = if p == 2.0 {
        d2.clone()
    } else {
        d2.sqrt()?.powf(p)?
    };
    (dp + eps)?.recip()? * lambda
}

/// Eq. 4 averaged over the unordered pairs i < j of a batch of embeddings (B, latent) with
/// task labels: `||z_i - z_j||^2` for equal labels, `lambda1 / (||z_i - z_j||^p + eps)`
/// otherwise.
pub fn dml_loss(z: &Tensor, labels: &[usize], lambda1: f64, p: f64, eps: f64) -> Result<Tensor> {
    let b = z.dim(0)?;
    assert_eq!(labels.len(), b, "one label per embedding");
    let (mut left, mut right, mut same) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..b {
        for j in i + 1..b {
            left.push(i as u32);
            right.push(j as u32);
            same.push(if labels[i] == labels[j] { 1f32 } else { 0.0 });
        }
    }
    let pairs = left.len();
    assert!(pairs > 0, "dml needs two embeddings");
    let zi = z.index_select(&Tensor::from_vec(left, pairs, &Device::Cpu)?, 0)?;
    let zj = z.index_select(&Tensor::from_vec(right, pairs, &Device::Cpu)?, 0)?;
    let d2 = squared_distance(&zi, &zj)?;
    let same = Tensor::from_vec(same, pairs, &Device::Cpu)?;
    let different = (1.0 - &same)?;
    let repel = repulsion(&d2, lambda1, p, eps)?;
    ((same * &d2)? + (different * repel)?)?.mean_all()
}

/// Eq. 5 averaged over a batch: `||z - z_pos||^2 + lambda2 / (||z - z_neg||^p + eps)`.
pub fn cc_loss(
    z: &Tensor,
    positive: &Tensor,
    negative: &Tensor,
    lambda2: f64,
    p: f64,
    eps: f64,
) -> Result<Tensor> {
    let attract = squared_distance(z, positive)?;
    let repel = repulsion(&squared_distance(z, negative)?, lambda2, p, eps)?;
    (attract + repel)?.mean_all()
}

/// Eq. 6's decoder: predicts the cost of a transition from `(s, a, s', z)`.
pub struct CostDecoder {
    pub net: Mlp,
}

/// Weights of Eq. 7 and the constants of Eq. 4-5.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderLossConfig {
    pub lambda1: f64,
    pub lambda2: f64,
    pub p: f64,
    pub epsilon: f64,
    pub alpha_dml: f64,
    pub alpha_cc: f64,
    pub alpha_dec: f64,
}

/// The same context rows with their cost column replaced by `model`'s labels (Eq. 5's
/// relabelling of another task's transitions).
pub fn relabel(
    rows: &[f32],
    obs_dim: usize,
    act_dim: usize,
    model: &crate::algo::cost_model::CostModel,
) -> Result<Vec<f32>> {
    let width = transition_width(obs_dim, act_dim);
    let (inputs, _) = split_rows(rows, obs_dim, act_dim);
    let n = rows.len() / width;
    let labels = model.labels(&crate::nn::matrix(inputs, n, width - 1)?)?;
    let mut out = rows.to_vec();
    set_costs(&mut out, obs_dim, act_dim, &labels);
    Ok(out)
}

impl CostDecoder {
    /// A decoder `[2 obs + act + latent, hidden..., 1]`, ReLU.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        latent: usize,
        hidden: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let sizes = layer_sizes(2 * obs_dim + act_dim + latent, hidden, 1);
        Ok(CostDecoder {
            net: Mlp::new(&sizes, Activation::Relu, rng, DType::F32)?,
        })
    }

    /// Eq. 6 averaged over contexts: BCE of each transition's cost given `(s, a, s', z)` of
    /// its context; `rows` is (B x n x width) row-major, `z` (B, latent).
    pub fn loss(
        &self,
        rows: &[f32],
        b: usize,
        obs_dim: usize,
        act_dim: usize,
        z: &Tensor,
    ) -> Result<Tensor> {
        let width = transition_width(obs_dim, act_dim);
        let n = rows.len() / width / b;
        let (inputs, costs) = split_rows(rows, obs_dim, act_dim);
        let x = Tensor::from_vec(inputs, (b, n, width - 1), &Device::Cpu)?;
        let latent = z.dim(1)?;
        let zs = z.unsqueeze(1)?.broadcast_as((b, n, latent))?;
        let joined = Tensor::cat(&[&x, &zs], D::Minus1)?.reshape((b * n, width - 1 + latent))?;
        let logits = self.net.forward(&joined)?;
        let targets = Tensor::from_vec(costs, (b * n, 1), &Device::Cpu)?;
        crate::algo::cost_model::bce_with_logits(&logits, &targets)
    }
}

/// Mean distance between embeddings of different tasks over mean distance between embeddings
/// of the same task: the separation figure logged each epoch. `z` is (B, latent).
pub fn between_within_ratio(z: &Tensor, labels: &[usize]) -> Result<f64> {
    let rows: Vec<Vec<f32>> = z.to_vec2()?;
    let (mut between, mut nb, mut within, mut nw) = (0.0, 0usize, 0.0, 0usize);
    for i in 0..rows.len() {
        for j in i + 1..rows.len() {
            let d = rows[i]
                .iter()
                .zip(&rows[j])
                .map(|(a, b)| ((a - b) as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            if labels[i] == labels[j] {
                within += d;
                nw += 1;
            } else {
                between += d;
                nb += 1;
            }
        }
    }
    Ok((between / nb.max(1) as f64) / (within / nw.max(1) as f64).max(1e-12))
}

/// The terms of Eq. 7 for one meta-batch.
pub struct EncoderLosses {
    pub total: Tensor,
    pub dml: f64,
    pub cc: f64,
    pub dec: f64,
}

/// How a meta-batch of contexts is laid out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MetaBatchShape {
    /// Contexts per task (m).
    pub per_task: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
}

/// Eq. 7 on a meta-batch: `contexts[i]` holds `m` contexts of task i (m x n x width,
/// row-major). L_cc is computed for every ordered pair of different tasks (i, j): positives
/// are task j's contexts relabelled by task i's cost model, negatives task i's contexts
/// relabelled by task j's; `relabelled(i, j)` gives task j's contexts with task i's labels
/// (see [`model_relabelling`]).
pub fn encoder_losses<E: ContextEncoder + ?Sized>(
    encoder: &E,
    decoder: &CostDecoder,
    contexts: &[Vec<f32>],
    shape: MetaBatchShape,
    relabelled: &dyn Fn(usize, usize) -> Result<Vec<f32>>,
    cfg: &EncoderLossConfig,
) -> Result<EncoderLosses> {
    let MetaBatchShape {
        per_task: m,
        obs_dim,
        act_dim,
    } = shape;
    let width = transition_width(obs_dim, act_dim);
    let tasks = contexts.len();
    let n = contexts[0].len() / width / m;
    let encode =
        |rows: &[f32]| encoder.encode(&Tensor::from_slice(rows, (m, n, width), &Device::Cpu)?);
    let z: Vec<Tensor> = contexts.iter().map(|c| encode(c)).collect::<Result<_>>()?;
    let labels: Vec<usize> = (0..tasks).flat_map(|t| std::iter::repeat_n(t, m)).collect();
    let all = Tensor::cat(&z, 0)?;
    let dml = dml_loss(&all, &labels, cfg.lambda1, cfg.p, cfg.epsilon)?;
    let mut cc_terms = Vec::new();
    for (i, anchor) in z.iter().enumerate() {
        for j in (0..tasks).filter(|&j| j != i) {
            let positive = encode(&relabelled(i, j)?)?;
            let negative = encode(&relabelled(j, i)?)?;
            cc_terms.push(cc_loss(
                anchor,
                &positive,
                &negative,
                cfg.lambda2,
                cfg.p,
                cfg.epsilon,
            )?);
        }
    }
    let cc = if cc_terms.is_empty() {
        Tensor::new(0f32, &Device::Cpu)?
    } else {
        (Tensor::stack(&cc_terms, 0)?.sum_all()? / cc_terms.len() as f64)?
    };
    let rows: Vec<f32> = contexts.concat();
    let dec = decoder.loss(&rows, tasks * m, obs_dim, act_dim, &all)?;
    let total = (((&dml * cfg.alpha_dml)? + (&cc * cfg.alpha_cc)?)? + (&dec * cfg.alpha_dec)?)?;
    Ok(EncoderLosses {
        dml: dml.to_scalar::<f32>()? as f64,
        cc: cc.to_scalar::<f32>()? as f64,
        dec: dec.to_scalar::<f32>()? as f64,
        total,
    })
}

/// The relabelling of [`encoder_losses`] computed with the cost models: `(i, j)` -> task j's
/// `contexts` with their cost column from `cost_models[i]`.
pub fn model_relabelling<'a>(
    contexts: &'a [Vec<f32>],
    shape: MetaBatchShape,
    cost_models: &'a [&'a crate::algo::cost_model::CostModel],
) -> impl Fn(usize, usize) -> Result<Vec<f32>> + 'a {
    move |i, j| relabel(&contexts[j], shape.obs_dim, shape.act_dim, cost_models[i])
}

/// Hyper-parameters of the context encoder and its training (SPEC section 6, paper Tables 5
/// and 6), from `assets/algos/encoder.toml`.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Hidden sizes of the value and weight networks.
    pub hidden: Vec<usize>,
    /// Embedding size.
    pub latent: usize,
    /// Hidden sizes of the cost decoder of Eq. 6.
    pub decoder_hidden: Vec<usize>,
    /// The authors' variant: one trunk for value and weight, tanh on z.
    pub shared_trunk: bool,
    /// Transitions per context (n).
    pub context_size: usize,
    /// Contexts per task in a meta-batch.
    pub meta_batch: usize,
    pub epochs: usize,
    pub steps_per_epoch: usize,
    /// AdamW learning rate and decoupled weight decay.
    pub lr: f64,
    pub weight_decay: f64,
    /// The learning rate is multiplied by `lr_decay_factor` every `lr_decay_every` steps.
    pub lr_decay_every: u64,
    pub lr_decay_factor: f64,
    pub lambda1: f64,
    pub lambda2: f64,
    pub p: f64,
    pub epsilon: f64,
    /// Weights of Eq. 7's terms: L_dml (COSTA-wo-dml: 0), L_cc (per env, Table 6;
    /// COSTA-wo-cc: 0), L_dec.
    pub alpha_dml: f64,
    pub alpha_cc: f64,
    pub alpha_dec: f64,
}

impl EncoderConfig {
    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), (String, String)> {
        let bad = |k: &str, m: &str| Err((k.to_string(), m.to_string()));
        if self.hidden.contains(&0) || self.decoder_hidden.contains(&0) {
            return bad("hidden", "layer sizes must be >= 1");
        }
        for (key, n) in [
            ("latent", self.latent),
            ("context_size", self.context_size),
            ("epochs", self.epochs),
            ("steps_per_epoch", self.steps_per_epoch),
        ] {
            if n == 0 {
                return bad(key, "must be >= 1");
            }
        }
        if self.meta_batch < 2 {
            return bad(
                "meta_batch",
                "must be >= 2 (L_dml needs pairs of the same task)",
            );
        }
        if self.lr.is_nan() || self.lr <= 0.0 {
            return bad("lr", "must be > 0");
        }
        if !(0.0..=1.0).contains(&self.lr_decay_factor) || self.lr_decay_factor == 0.0 {
            return bad("lr_decay_factor", "must be in (0, 1]");
        }
        if self.epsilon.is_nan() || self.epsilon <= 0.0 {
            return bad("epsilon", "must be > 0 (it keeps the repulsion finite)");
        }
        for (key, value) in [
            ("alpha_dml", self.alpha_dml),
            ("alpha_cc", self.alpha_cc),
            ("alpha_dec", self.alpha_dec),
            ("weight_decay", self.weight_decay),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return bad(key, "must be finite and >= 0");
            }
        }
        Ok(())
    }

    /// The weights and constants of Eq. 4-7.
    pub fn losses(&self) -> EncoderLossConfig {
        EncoderLossConfig {
            lambda1: self.lambda1,
            lambda2: self.lambda2,
            p: self.p,
            epsilon: self.epsilon,
            alpha_dml: self.alpha_dml,
            alpha_cc: self.alpha_cc,
            alpha_dec: self.alpha_dec,
        }
    }

    /// The learning-rate schedule.
    pub fn schedule(&self) -> crate::nn::adam::StepDecay {
        crate::nn::adam::StepDecay {
            base: self.lr,
            every: self.lr_decay_every,
            factor: self.lr_decay_factor,
        }
    }

    /// A fresh encoder of this configuration for context rows of `width` values.
    pub fn build(&self, width: usize, rng: &mut ChaCha8Rng) -> Result<AttentionEncoder> {
        if self.shared_trunk {
            AttentionEncoder::shared_trunk(width, &self.hidden, self.latent, rng)
        } else {
            AttentionEncoder::new(width, &self.hidden, self.latent, rng)
        }
    }
}
