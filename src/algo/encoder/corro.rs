//! CORRO's context encoder (docs/method.md §9): FOCAL's per-transition network without pooling,
//! trained contrastively on single transitions (InfoNCE: the positive another transition of
//! the anchor's task, the negatives transitions of the other tasks), then frozen; a context's
//! transition embeddings are pooled by an attention aggregator of Eq. 3's form (two MLPs,
//! value and logit), which the reward and cost critics' losses train during CPQ.

use super::focal::MeanPoolEncoder;
use super::{AttentionEncoder, ContextEncoder};
use candle_core::{Result, Tensor, Var, D};
use rand_chacha::ChaCha8Rng;

/// The transition encoder and the aggregator over its embeddings.
pub struct CorroEncoder {
    /// Per-transition embeddings in [-1, 1]^latent ([`MeanPoolEncoder::transition_embeddings`]:
    /// its pooling is not used).
    pub transition: MeanPoolEncoder,
    /// Eq. 3 over transition embeddings: `[latent, aggregator_hidden..., latent]` value and
    /// `[latent, aggregator_hidden..., 1]` logit networks.
    pub aggregator: AttentionEncoder,
}

impl CorroEncoder {
    /// A fresh encoder for context rows of `width` values: the transition network of
    /// `hidden`, the aggregator of `aggregator_hidden`, both `latent` wide.
    pub fn new(
        width: usize,
        hidden: &[usize],
        aggregator_hidden: &[usize],
        latent: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Self> {
        Ok(CorroEncoder {
            transition: MeanPoolEncoder::new(width, hidden, latent, rng)?,
            aggregator: AttentionEncoder::new(latent, aggregator_hidden, latent, rng)?,
        })
    }
}

impl ContextEncoder for CorroEncoder {
    /// The aggregator over the (frozen) transition embeddings: contexts (B, n, width) ->
    /// (B, latent).
    fn encode(&self, contexts: &Tensor) -> Result<Tensor> {
        let embeddings = self.transition.transition_embeddings(contexts)?.detach();
        self.aggregator.encode(&embeddings)
    }

    /// The transition network's variables, then the aggregator's.
    fn vars(&self) -> Vec<Var> {
        let mut vars = self.transition.vars();
        vars.extend(self.aggregator.vars());
        vars
    }

    fn latent(&self) -> usize {
        self.transition.latent
    }

    fn cpq_vars(&self) -> Vec<Var> {
        self.aggregator.vars()
    }
}

/// InfoNCE with dot-product scores over a temperature: anchors and positives (N, latent),
/// negatives (N, K, latent); `mean_i [log(exp(s_i+) + sum_k exp(s_ik-)) - s_i+]`, where
/// `s = <anchor, other> / temperature`.
pub fn info_nce(
    anchors: &Tensor,
    positives: &Tensor,
    negatives: &Tensor,
    temperature: f64,
) -> Result<Tensor> {
    let positive = (anchors * positives)?
        .sum_keepdim(D::Minus1)?
        .affine(1.0 / temperature, 0.0)?;
    let negative = negatives
        .broadcast_mul(&anchors.unsqueeze(1)?)?
        .sum(D::Minus1)?
        .affine(1.0 / temperature, 0.0)?;
    let all = Tensor::cat(&[&positive, &negative], 1)?;
    (all.log_sum_exp(D::Minus1)? - positive.squeeze(1)?)?.mean_all()
}
