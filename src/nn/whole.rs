//! A whole MLP's forward pass as one node of candle's graph (float32 networks with fused
//! activations): its hidden activations never become graph tensors, so backward has no zero
//! fill and add per hidden layer (candle's gradient accumulation), forms each layer's
//! pre-activation gradient in place, and reuses no more memory than the layers' outputs. The
//! node's only argument besides the input is the last layer's bias (so candle visits it when
//! the weights train); the weights' and biases' gradients come back through [`WeightGrads`],
//! which the caller adds to the loss's [`GradStore`].

use super::dnnl::{self, Fused};
use super::precision::{with_values, Precision};
use super::{Activation, Mlp};
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, Layout, Result, Shape, Tensor, Var};
use std::sync::{Arc, Mutex};

/// The gradients (weight (in, out), bias (out) per layer) that the backward pass of a
/// [`Mlp::forward_whole`] node found; empty until the loss's backward pass reaches the node.
#[derive(Clone, Default)]
pub struct WeightGrads(Arc<Mutex<Option<Vec<Tensor>>>>);

impl WeightGrads {
    /// Adds the gradients to `store` under `vars` (the network's [`Mlp::vars`], in order),
    /// summed with what is there (a network used by several nodes of one loss).
    pub fn add_into(&self, vars: &[Var], store: &mut GradStore) -> Result<()> {
        let Some(grads) = self.0.lock().expect("not poisoned").take() else {
            return Ok(());
        };
        for (var, grad) in vars.iter().zip(grads) {
            let sum = match store.get(var) {
                Some(old) => (old + grad)?,
                None => grad,
            };
            store.insert(var, sum);
        }
        Ok(())
    }
}

fn error(message: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(format!("mlp node: {}", message.into()))
}

/// What a layer's backward pass needs from the forward one: its input and output values, and
/// in bf16 the rounded input and weight.
struct Saved {
    outputs: Vec<Vec<f32>>,
    rounded: Vec<(Vec<u16>, Vec<u16>)>,
}

struct Node {
    /// Per layer: weight (in, out) and bias (out), contiguous; the last bias is the node's
    /// second argument and is read from there.
    weights: Vec<(Tensor, Tensor)>,
    activations: Vec<Fused>,
    precision: Precision,
    /// Whether the weights train (else backward forms the input's gradient only).
    train: bool,
    saved: Mutex<Option<Saved>>,
    grads: WeightGrads,
}

fn product(
    precision: Precision,
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: (&[f32], Option<&[u16]>),
    b: (&[f32], Option<&[u16]>),
) -> Result<Vec<f32>> {
    match (precision, a.1, b.1) {
        (Precision::Bf16, Some(a), Some(b)) => super::precision::product(trans, dims, a, b),
        _ => super::precision::sgemm(trans, dims, a.0, b.0),
    }
}

impl candle_core::CustomOp2 for Node {
    fn name(&self) -> &'static str {
        "mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), CpuStorage::F32(last_bias)) = (s1, s2) else {
            return Err(error("inputs must be f32"));
        };
        let (m, inputs) = l1.shape().dims2()?;
        let mut h = super::ops::contiguous(x, l1, "mlp node input")?.to_vec();
        let last_bias = super::ops::contiguous(last_bias, l2, "mlp node bias")?;
        let last = self.weights.len() - 1;
        let mut saved = Saved {
            outputs: Vec::with_capacity(self.weights.len() + 1),
            rounded: Vec::new(),
        };
        let mut width = inputs;
        for (i, (w, b)) in self.weights.iter().enumerate() {
            let (k, n) = w.dims2()?;
            if k != width {
                return Err(error(format!("layer {i} takes {k} inputs, not {width}")));
            }
            let mut y = with_values(w, |w| match self.precision {
                Precision::Bf16 => {
                    let (xb, wb) = (dnnl::to_bf16_bits(&h), dnnl::to_bf16_bits(w));
                    let y = product(
                        self.precision,
                        (false, false),
                        (m, n, k),
                        (&h, Some(&xb)),
                        (w, Some(&wb)),
                    )?;
                    saved.rounded.push((xb, wb));
                    Ok(y)
                }
                Precision::Fp32 => product(
                    self.precision,
                    (false, false),
                    (m, n, k),
                    (&h, None),
                    (w, None),
                ),
            })?;
            if i == last {
                dnnl::bias_activation(self.activations[i], &mut y, last_bias);
            } else {
                with_values(b, |b| {
                    dnnl::bias_activation(self.activations[i], &mut y, b);
                    Ok(())
                })?;
            }
            saved.outputs.push(std::mem::replace(&mut h, y));
            width = n;
        }
        let out = h.clone();
        saved.outputs.push(h);
        *self.saved.lock().expect("not poisoned") = Some(saved);
        Ok((CpuStorage::F32(out), Shape::from((m, width))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _last_bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Saved { outputs, rounded } = self
            .saved
            .lock()
            .expect("not poisoned")
            .take()
            .ok_or_else(|| error("backward before forward, or twice"))?;
        let m = x.dim(0)?;
        let layers = self.weights.len();
        let mut grads: Vec<Tensor> = Vec::with_capacity(2 * layers);
        // The gradient with respect to the current layer's output, then (in place) its
        // pre-activation.
        let mut g = with_values(grad, |g| Ok(g.to_vec()))?;
        let mut dx = None;
        for i in (0..layers).rev() {
            let (w, _) = &self.weights[i];
            let (k, n) = w.dims2()?;
            let mut bias_grad = vec![0.0f32; n];
            let bits = match self.precision {
                Precision::Bf16 => {
                    let mut bits = vec![0u16; m * n];
                    dnnl::pre_activation_grad(
                        self.activations[i],
                        &g,
                        &outputs[i + 1],
                        &mut bits,
                        &mut bias_grad,
                    );
                    Some(bits)
                }
                Precision::Fp32 => {
                    dnnl::pre_activation_grad_in_place(
                        self.activations[i],
                        &mut g,
                        &outputs[i + 1],
                        &mut bias_grad,
                    );
                    None
                }
            };
            let (xb, wb) = match rounded.get(i) {
                Some((xb, wb)) => (Some(xb.as_slice()), Some(wb.as_slice())),
                None => (None, None),
            };
            let input = &outputs[i];
            if self.train {
                let dw = product(
                    self.precision,
                    (true, false),
                    (k, n, m),
                    (input, xb),
                    (&g, bits.as_deref()),
                )?;
                grads.push(Tensor::from_vec(bias_grad, n, x.device())?);
                grads.push(Tensor::from_vec(dw, (k, n), x.device())?);
            }
            if i > 0 || x.track_op() {
                let next = with_values(w, |w| {
                    product(
                        self.precision,
                        (false, true),
                        (m, k, n),
                        (&g, bits.as_deref()),
                        (w, wb),
                    )
                })?;
                if i == 0 {
                    dx = Some(Tensor::from_vec(next, (m, k), x.device())?);
                } else {
                    g = next;
                }
            }
        }
        if self.train {
            grads.reverse();
            *self.grads.0.lock().expect("not poisoned") = Some(grads);
        }
        Ok((dx, None))
    }
}

impl Mlp {
    /// [`Mlp::forward`] as one node of candle's graph, for float32 networks whose activation
    /// fuses (ReLU, tanh), inputs (n, in): the output (n, out), and the gradients of the
    /// weights, which the loss's backward pass fills and [`WeightGrads::add_into`] adds to its
    /// store (with `train` false the weights are constants, as [`Mlp::forward_frozen`]).
    /// Other networks take the layer-by-layer path, and their gradients are in the store.
    pub fn forward_whole(&self, x: &Tensor, train: bool) -> Result<(Tensor, WeightGrads)> {
        let fused = match self.activation {
            Activation::Relu => Some(Fused::Relu),
            Activation::Tanh => Some(Fused::Tanh),
            Activation::Swish => None,
        };
        let grads = WeightGrads::default();
        let (Some(hidden), 2, candle_core::DType::F32) = (fused, x.rank(), x.dtype()) else {
            let out = match train {
                true => self.forward(x)?,
                false => self.forward_frozen(x)?,
            };
            return Ok((out, grads));
        };
        let last = self.layers.len() - 1;
        let node = Node {
            weights: self
                .layers
                .iter()
                .map(|l| {
                    Ok((
                        l.weight.as_tensor().contiguous()?.detach(),
                        l.bias.as_tensor().contiguous()?.detach(),
                    ))
                })
                .collect::<Result<_>>()?,
            activations: (0..=last)
                .map(|i| if i < last { hidden } else { Fused::Identity })
                .collect(),
            precision: self.precision,
            train,
            saved: Mutex::new(None),
            grads: grads.clone(),
        };
        let anchor = match train {
            true => self.layers[last].bias.as_tensor().clone(),
            false => self.layers[last].bias.as_tensor().detach(),
        };
        Ok((x.contiguous()?.apply_op2(&anchor, node)?, grads))
    }
}
