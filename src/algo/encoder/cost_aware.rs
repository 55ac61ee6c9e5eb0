//! COSTA's cost-aware context encoder (SPEC section 6, paper Eq. 3, 5-7): the attention
//! encoder (two MLPs, or the authors' shared trunk with tanh on z), the cost-contrastive loss
//! with cost-model relabelling, the cost decoder of Eq. 6, and Eq. 7 on a meta-batch.

use super::{
    dml_loss, layer_sizes, relu_mlp, repulsion, squared_distance, ContextEncoder,
    EncoderLossConfig, EncoderLosses, MetaBatchShape,
};
use crate::data::context::{set_costs, split_rows, transition_width};
use crate::nn::Mlp;
use candle_core::{Device, Result, Tensor, Var, D};
use rand_chacha::ChaCha8Rng;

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
            value: relu_mlp(&layer_sizes(width, hidden, latent), rng)?,
            weight: Some(relu_mlp(&layer_sizes(width, hidden, 1), rng)?),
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
            value: relu_mlp(&layer_sizes(width, hidden, latent + 1), rng)?,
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
            net: relu_mlp(&sizes, rng)?,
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
