//! The cost-aware context encoder (SPEC section 6, paper Eq. 3-5): i.i.d. contexts of
//! transitions (s, a, c, s'), an attention encoder with separate value and weight networks,
//! and the distance-metric (Eq. 4) and cost-contrastive (Eq. 5) losses.

use crate::data::Transitions;
use crate::nn::{Activation, Mlp};
use candle_core::{DType, Device, Result, Tensor, D};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Width of one context row `[s, a, c, s']`.
pub fn transition_width(obs_dim: usize, act_dim: usize) -> usize {
    2 * obs_dim + act_dim + 1
}

/// A context of `n` transitions drawn i.i.d. (with replacement) from `data`, as rows
/// `[s, a, c, s']` (n x width, row-major). The reward is not part of a context.
pub fn sample_context(data: &Transitions, n: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let (o, a) = (data.obs_dim, data.act_dim);
    let mut rows = Vec::with_capacity(n * transition_width(o, a));
    for _ in 0..n {
        let r = rng.random_range(0..data.len());
        rows.extend_from_slice(&data.observations[r * o..(r + 1) * o]);
        rows.extend_from_slice(&data.actions[r * a..(r + 1) * a]);
        rows.push(data.costs[r]);
        rows.extend_from_slice(&data.next_observations[r * o..(r + 1) * o]);
    }
    rows
}

/// Eq. 3: `z = sum_j softmax(m(e))_j v(e_j)` with separate MLPs v (value) and m (logit).
pub struct AttentionEncoder {
    pub value: Mlp,
    pub weight: Mlp,
    pub latent: usize,
}

impl AttentionEncoder {
    /// Networks `[width, hidden..., latent]` and `[width, hidden..., 1]`, ReLU.
    pub fn new(
        width: usize,
        hidden: &[usize],
        latent: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        let sizes = |out: usize| -> Vec<usize> {
            std::iter::once(width)
                .chain(hidden.iter().copied())
                .chain(std::iter::once(out))
                .collect()
        };
        Ok(AttentionEncoder {
            value: Mlp::new(&sizes(latent), Activation::Relu, rng, DType::F32)?,
            weight: Mlp::new(&sizes(1), Activation::Relu, rng, DType::F32)?,
            latent,
        })
    }

    /// Attention weights of each context's transitions: contexts (B, n, width) -> (B, n),
    /// each row summing to 1.
    pub fn attention(&self, contexts: &Tensor) -> Result<Tensor> {
        let (b, n, width) = contexts.dims3()?;
        let logits = self
            .weight
            .forward(&contexts.reshape((b * n, width))?)?
            .reshape((b, n))?;
        candle_nn::ops::softmax(&logits, D::Minus1)
    }

    /// Embeddings of contexts (B, n, width) -> (B, latent).
    pub fn encode(&self, contexts: &Tensor) -> Result<Tensor> {
        let (b, n, width) = contexts.dims3()?;
        let values = self
            .value
            .forward(&contexts.reshape((b * n, width))?)?
            .reshape((b, n, self.latent))?;
        let weights = self.attention(contexts)?.unsqueeze(D::Minus1)?;
        values.broadcast_mul(&weights)?.sum(1)
    }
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
