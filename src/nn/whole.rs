//! A whole MLP's forward pass as one node of candle's graph (float32 networks with fused
//! activations): its hidden activations never become graph tensors, so backward has no zero
//! fill and add per hidden layer (candle's gradient accumulation), forms each layer's
//! pre-activation gradient in place, and reuses no more memory than the layers' outputs. The
//! node's only argument besides the input is the last layer's bias (so candle visits it when
//! the weights train); the weights' and biases' gradients come back through [`WeightGrads`],
//! which the caller adds to the loss's [`GradStore`]. [`Linearised`] keeps one forward pass
//! of such a network for repeated Gauss-Newton products (CPO's Fisher-vector products).

use super::dnnl::{self, Fused};
use super::parallel::{run_tasks, shard_ranges, Task};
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
/// in bf16 the rounded input and weight (for a first layer over shared states, the states'
/// bits then the actions').
struct Saved {
    outputs: Vec<Vec<f32>>,
    rounded: Vec<(Vec<u16>, Vec<u16>)>,
}

/// The first layer's second input when rows share their states ([`Mlp::forward_whole_shared`]).
struct SharedStates {
    /// Every row's action, blocks in order (rows, `width`), row-major.
    actions: Vec<f32>,
    width: usize,
    /// Per block, its rows per state k: the block has `states * k` rows, row `r` of it pairs
    /// state `r / k` with its action.
    repeats: Vec<usize>,
}

impl SharedStates {
    /// Rows in all blocks for `states` states.
    fn rows(&self, states: usize) -> usize {
        states * self.repeats.iter().sum::<usize>()
    }

    /// Each row's (rows, h) values `y` plus its state's (states, h) values `p`, then `act`.
    fn add_states(&self, activation: Fused, y: &mut [f32], p: &[f32], h: usize) {
        let mut blocks = y;
        for &k in &self.repeats {
            let (block, rest) = blocks.split_at_mut(p.len() * k);
            for (rows, state) in block.chunks_exact_mut(k * h).zip(p.chunks_exact(h)) {
                dnnl::bias_activation(activation, rows, state);
            }
            blocks = rest;
        }
    }

    /// The (states, h) sums of the (rows, h) gradient `g` over each state's rows.
    fn sum_over_states(&self, g: &[f32], states: usize, h: usize) -> Vec<f32> {
        let mut sums = vec![0.0f32; states * h];
        let mut blocks = g;
        for &k in &self.repeats {
            let (block, rest) = blocks.split_at(states * k * h);
            for (rows, sum) in block.chunks_exact(k * h).zip(sums.chunks_exact_mut(h)) {
                for row in rows.chunks_exact(h) {
                    dnnl::add_assign(sum, row);
                }
            }
            blocks = rest;
        }
        sums
    }
}

struct Node {
    /// Per layer: weight (in, out) and bias (out), contiguous (the last bias is also the
    /// node's second argument, so that candle's graph reaches the network).
    weights: Vec<(Tensor, Tensor)>,
    activations: Vec<Fused>,
    precision: Precision,
    /// Whether the weights train (else backward forms the input's gradient only).
    train: bool,
    /// Where the node's input is the rows' states, the actions they pair with.
    shared: Option<SharedStates>,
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

/// In bf16, the bits of `values`.
fn rounded(precision: Precision, values: &[f32]) -> Option<Vec<u16>> {
    (precision == Precision::Bf16).then(|| dnnl::to_bf16_bits(values))
}

impl Node {
    /// The first layer over shared states `x` (n, s): `x W_s + b` once per state, then each
    /// row's `a W_a` plus its state's, then the activation: (rows, out).
    fn shared_first_layer(
        &self,
        shared: &SharedStates,
        x: &[f32],
        (w, b): (&[f32], &[f32]),
        (n, width): (usize, usize),
        saved: &mut Saved,
    ) -> Result<Vec<f32>> {
        let out = b.len();
        let (w_states, w_actions) = w.split_at(width * out);
        let (xb, wb) = (rounded(self.precision, x), rounded(self.precision, w));
        let ab = rounded(self.precision, &shared.actions);
        let bits = |v: &Option<Vec<u16>>, range: std::ops::Range<usize>| {
            v.as_ref().map(|v| v[range].to_vec())
        };
        let mut p = product(
            self.precision,
            (false, false),
            (n, out, width),
            (x, xb.as_deref()),
            (w_states, bits(&wb, 0..width * out).as_deref()),
        )?;
        dnnl::bias_activation(Fused::Identity, &mut p, b);
        let rows = shared.rows(n);
        let mut y = product(
            self.precision,
            (false, false),
            (rows, out, shared.width),
            (&shared.actions, ab.as_deref()),
            (w_actions, bits(&wb, width * out..w.len()).as_deref()),
        )?;
        shared.add_states(self.activations[0], &mut y, &p, out);
        if let (Some(mut xb), Some(ab), Some(wb)) = (xb, ab, wb) {
            xb.extend_from_slice(&ab);
            saved.rounded.push((xb, wb));
        }
        Ok(y)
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
        _bias: &CpuStorage,
        _bias_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        // The second argument, the last layer's bias, is there for the graph: its values are
        // the last of `weights`.
        let CpuStorage::F32(x) = s1 else {
            return Err(error("inputs must be f32"));
        };
        let (n, inputs) = l1.shape().dims2()?;
        let m = match &self.shared {
            Some(shared) => shared.rows(n),
            None => n,
        };
        let mut h = super::ops::contiguous(x, l1, "mlp node input")?.to_vec();
        let mut saved = Saved {
            outputs: Vec::with_capacity(self.weights.len() + 1),
            rounded: Vec::new(),
        };
        let mut width = inputs;
        for (i, (w, b)) in self.weights.iter().enumerate() {
            let (k, out) = w.dims2()?;
            let extra = match (i, &self.shared) {
                (0, Some(shared)) => shared.width,
                _ => 0,
            };
            if k != width + extra {
                return Err(error(format!(
                    "layer {i} takes {k} inputs, not {}",
                    width + extra
                )));
            }
            let y = with_values(w, |w| {
                with_values(b, |b| match (i, &self.shared) {
                    (0, Some(shared)) => {
                        self.shared_first_layer(shared, &h, (w, b), (n, width), &mut saved)
                    }
                    _ => {
                        let (xb, wb) = (rounded(self.precision, &h), rounded(self.precision, w));
                        let mut y = product(
                            self.precision,
                            (false, false),
                            (m, out, k),
                            (&h, xb.as_deref()),
                            (w, wb.as_deref()),
                        )?;
                        if let (Some(xb), Some(wb)) = (xb, wb) {
                            saved.rounded.push((xb, wb));
                        }
                        dnnl::bias_activation(self.activations[i], &mut y, b);
                        Ok(y)
                    }
                })
            })?;
            saved.outputs.push(std::mem::replace(&mut h, y));
            width = out;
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
        let Saved {
            outputs,
            rounded: layer_bits,
        } = self
            .saved
            .lock()
            .expect("not poisoned")
            .take()
            .ok_or_else(|| error("backward before forward, or twice"))?;
        let n = x.dim(0)?;
        let m = match &self.shared {
            Some(shared) => shared.rows(n),
            None => n,
        };
        let layers = self.weights.len();
        let mut grads: Vec<Tensor> = Vec::with_capacity(2 * layers);
        // The gradient with respect to the current layer's output, then (in place) its
        // pre-activation.
        let mut g = with_values(grad, |g| Ok(g.to_vec()))?;
        let mut dx = None;
        for i in (0..layers).rev() {
            let (w, _) = &self.weights[i];
            let (k, out) = w.dims2()?;
            let mut bias_grad = vec![0.0f32; out];
            let bits = match self.precision {
                Precision::Bf16 => {
                    let mut bits = vec![0u16; m * out];
                    dnnl::pre_activation_grad(
                        self.activations[i],
                        &g,
                        &outputs[i + 1],
                        &mut bits,
                        &mut bias_grad,
                    );
                    // The shared first layer sums the rounded gradient over each state's rows.
                    if i == 0 && self.shared.is_some() {
                        g = bits.iter().map(|&b| dnnl::bf16_value(b)).collect();
                    }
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
            let (xb, wb) = match layer_bits.get(i) {
                Some((xb, wb)) => (Some(xb.as_slice()), Some(wb.as_slice())),
                None => (None, None),
            };
            if let (0, Some(shared)) = (i, &self.shared) {
                let width = k - shared.width;
                let per_state = shared.sum_over_states(&g, n, out);
                let per_state_bits = rounded(self.precision, &per_state);
                let (xb_states, xb_actions) = match xb {
                    Some(xb) => {
                        let (s, a) = xb.split_at(n * width);
                        (Some(s), Some(a))
                    }
                    None => (None, None),
                };
                if self.train {
                    let mut dw = product(
                        self.precision,
                        (true, false),
                        (width, out, n),
                        (&outputs[0], xb_states),
                        (&per_state, per_state_bits.as_deref()),
                    )?;
                    dw.extend(product(
                        self.precision,
                        (true, false),
                        (shared.width, out, m),
                        (&shared.actions, xb_actions),
                        (&g, bits.as_deref()),
                    )?);
                    grads.push(Tensor::from_vec(bias_grad, out, x.device())?);
                    grads.push(Tensor::from_vec(dw, (k, out), x.device())?);
                }
                if x.track_op() {
                    let next = with_values(w, |w| {
                        product(
                            self.precision,
                            (false, true),
                            (n, width, out),
                            (&per_state, per_state_bits.as_deref()),
                            (&w[..width * out], wb.map(|wb| &wb[..width * out])),
                        )
                    })?;
                    dx = Some(Tensor::from_vec(next, (n, width), x.device())?);
                }
                continue;
            }
            let input = &outputs[i];
            if self.train {
                let dw = product(
                    self.precision,
                    (true, false),
                    (k, out, m),
                    (input, xb),
                    (&g, bits.as_deref()),
                )?;
                grads.push(Tensor::from_vec(bias_grad, out, x.device())?);
                grads.push(Tensor::from_vec(dw, (k, out), x.device())?);
            }
            if i > 0 || x.track_op() {
                let next = with_values(w, |w| {
                    product(
                        self.precision,
                        (false, true),
                        (m, k, out),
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
        self.whole_node(x, None, train)
    }

    /// [`Mlp::forward_whole`] of the rows `[states[r / k], actions[r]]` of blocks that share
    /// the states (n, s): per block its actions (n k, act) and its k; the output (rows, out)
    /// has the blocks' rows in order, as `forward_whole` of the blocks' rows concatenated
    /// would (up to float rounding: the first layer's state part is one product per state, not
    /// per row, added to each row's). Gradients reach the states and the weights; the actions
    /// must be constants.
    pub fn forward_whole_shared(
        &self,
        states: &Tensor,
        blocks: &[(&Tensor, usize)],
        train: bool,
    ) -> Result<(Tensor, WeightGrads)> {
        let n = states.dim(0)?;
        for (actions, k) in blocks {
            if actions.track_op() {
                return Err(error("the actions of shared-state rows must be constants"));
            }
            if actions.dim(0)? != n * k {
                return Err(error(format!(
                    "a block of {} actions for {n} states {k} times",
                    actions.dim(0)?
                )));
            }
        }
        if !self.fuses(states) {
            let rows = blocks
                .iter()
                .map(|(a, k)| {
                    let repeated = super::repeat_rows(states, *k)?;
                    Tensor::cat(&[&repeated, *a], candle_core::D::Minus1)
                })
                .collect::<Result<Vec<_>>>()?;
            return self.forward_whole(&Tensor::cat(&rows, 0)?, train);
        }
        let actions = Tensor::cat(&blocks.iter().map(|(a, _)| *a).collect::<Vec<_>>(), 0)?;
        let shared = SharedStates {
            width: actions.dim(1)?,
            actions: actions.flatten_all()?.to_vec1::<f32>()?,
            repeats: blocks.iter().map(|(_, k)| *k).collect(),
        };
        self.whole_node(states, Some(shared), train)
    }

    /// Whether [`Mlp::forward_whole`] takes `x` in one node: a fused activation (ReLU, tanh)
    /// and float32 rows (n, in).
    fn fuses(&self, x: &Tensor) -> bool {
        self.activation != Activation::Swish
            && x.rank() == 2
            && x.dtype() == candle_core::DType::F32
    }

    fn whole_node(
        &self,
        x: &Tensor,
        shared: Option<SharedStates>,
        train: bool,
    ) -> Result<(Tensor, WeightGrads)> {
        let grads = WeightGrads::default();
        if !self.fuses(x) {
            let out = match train {
                true => self.forward(x)?,
                false => self.forward_frozen(x)?,
            };
            return Ok((out, grads));
        }
        let hidden = match self.activation {
            Activation::Tanh => Fused::Tanh,
            _ => Fused::Relu,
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
            shared,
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

/// A float32 MLP with fused activations (ReLU, tanh) linearised at inputs x (n, in): one
/// forward pass's layer outputs kept, in [`Linearised::SHARDS`] row shards (fewer for fewer
/// rows), for repeated Gauss-Newton products `J' diag(d) J v` (J: the Jacobian of the
/// outputs, all rows, with respect to the weights; `d` one weight per output column), each
/// two products per layer forward (the tangent) and two back, every shard on one core.
/// Vectors are flat in [`Mlp::vars`] order. The result does not depend on the thread count.
pub struct Linearised {
    layers: Vec<KeptLayer>,
    /// Per shard: its rows' input and every layer's output, row-major.
    shards: Vec<Vec<Vec<f32>>>,
    threads: usize,
}

/// A layer's values as [`Linearised`] keeps them.
struct KeptLayer {
    /// (inputs x outputs, row-major).
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
    activation: Fused,
}

impl Linearised {
    /// Row shards of the inputs, whatever the thread count.
    pub const SHARDS: usize = 2;

    /// `mlp` linearised at `x` (n, in) (float32, fused activation), its products on up to
    /// `threads` threads.
    pub fn new(mlp: &Mlp, x: &Tensor, threads: usize) -> Result<Self> {
        let hidden = match mlp.activation {
            Activation::Relu => Fused::Relu,
            Activation::Tanh => Fused::Tanh,
            Activation::Swish => return Err(error("a linearised network needs ReLU or tanh")),
        };
        if x.dtype() != candle_core::DType::F32 {
            return Err(error("a linearised network takes float32 inputs"));
        }
        let (rows, inputs) = x.dims2()?;
        if rows == 0 {
            return Err(error("a linearised network needs at least one input row"));
        }
        let last = mlp.layers.len() - 1;
        let layers = mlp
            .layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                let w = l.weight.as_tensor();
                let (k, n) = w.dims2()?;
                let values = |t: &Tensor| {
                    t.flatten_all()?
                        .to_dtype(candle_core::DType::F32)?
                        .to_vec1::<f32>()
                };
                Ok(KeptLayer {
                    weight: values(w)?,
                    bias: values(l.bias.as_tensor())?,
                    inputs: k,
                    outputs: n,
                    activation: if i < last { hidden } else { Fused::Identity },
                })
            })
            .collect::<Result<Vec<_>>>()?;
        if layers[0].inputs != inputs {
            return Err(error(format!(
                "{inputs} inputs, the network takes {}",
                layers[0].inputs
            )));
        }
        let x = x.flatten_all()?.to_vec1::<f32>()?;
        let forward: Vec<Task<'_, Vec<Vec<f32>>>> = shard_ranges(rows, Self::SHARDS)
            .into_iter()
            .filter(|range| !range.is_empty())
            .map(|range| {
                let mut h = x[range.start * inputs..range.end * inputs].to_vec();
                let layers = &layers;
                let task: Task<'_, Vec<Vec<f32>>> = Box::new(move || {
                    let m = range.len();
                    let mut outputs = Vec::with_capacity(layers.len() + 1);
                    for l in layers {
                        let mut y =
                            dnnl::sgemm((false, false), (m, l.outputs, l.inputs), &h, &l.weight, 1)
                                .map_err(|s| error(format!("sgemm status {}", s.0)))?;
                        dnnl::bias_activation(l.activation, &mut y, &l.bias);
                        outputs.push(std::mem::replace(&mut h, y));
                    }
                    outputs.push(h);
                    Ok(outputs)
                });
                task
            })
            .collect();
        let shards = run_tasks(threads, forward)?;
        Ok(Linearised {
            layers,
            shards,
            threads,
        })
    }

    /// The network's outputs at its inputs (n, out), row-major.
    pub fn outputs(&self) -> Vec<f32> {
        self.shards
            .iter()
            .flat_map(|s| s.last().expect("outputs").iter().copied())
            .collect()
    }

    /// `J' diag(column_weights) J v`, summed over the rows: `v` and the result flat in
    /// [`Mlp::vars`] order (weight, bias per layer).
    pub fn gauss_newton(&self, v: &[f32], column_weights: &[f32]) -> Result<Vec<f32>> {
        // Per layer: the offset of its weight in `v`, and of its bias.
        let mut offsets = Vec::with_capacity(self.layers.len());
        let mut size = 0;
        for l in &self.layers {
            offsets.push((size, size + l.weight.len()));
            size += l.weight.len() + l.bias.len();
        }
        if v.len() != size {
            return Err(error(format!("a vector of {} values, not {size}", v.len())));
        }
        let outputs = self.layers.last().expect("a layer").outputs;
        if column_weights.len() != outputs {
            return Err(error(format!(
                "{} column weights for {outputs} outputs",
                column_weights.len()
            )));
        }
        let offsets = &offsets;
        let status = |s: dnnl::DnnlStatus| error(format!("sgemm status {}", s.0));
        let tasks: Vec<Task<'_, Vec<f32>>> = self
            .shards
            .iter()
            .map(|outs| {
                let task: Task<'_, Vec<f32>> = Box::new(move || {
                    let m = outs[0].len() / self.layers[0].inputs;
                    // Forward: the outputs' tangent along v.
                    let mut tangent: Option<Vec<f32>> = None;
                    for (i, l) in self.layers.iter().enumerate() {
                        let (w_at, b_at) = offsets[i];
                        let dims = (m, l.outputs, l.inputs);
                        let mut t = dnnl::sgemm((false, false), dims, &outs[i], &v[w_at..b_at], 1)
                            .map_err(status)?;
                        if let Some(dh) = &tangent {
                            let carried = dnnl::sgemm((false, false), dims, dh, &l.weight, 1)
                                .map_err(status)?;
                            dnnl::add_assign(&mut t, &carried);
                        }
                        let db = &v[b_at..b_at + l.outputs];
                        dnnl::tangent_activation(l.activation, &mut t, db, &outs[i + 1]);
                        tangent = Some(t);
                    }
                    let mut g = tangent.expect("a layer");
                    dnnl::scale_columns(&mut g, column_weights);
                    // Back: the weights' gradient of sum(g * outputs).
                    let mut out = vec![0.0f32; size];
                    for (i, l) in self.layers.iter().enumerate().rev() {
                        let (w_at, b_at) = offsets[i];
                        let (dw, db) = out[w_at..b_at + l.outputs].split_at_mut(b_at - w_at);
                        dnnl::pre_activation_grad_in_place(l.activation, &mut g, &outs[i + 1], db);
                        let dims = (l.inputs, l.outputs, m);
                        dw.copy_from_slice(
                            &dnnl::sgemm((true, false), dims, &outs[i], &g, 1).map_err(status)?,
                        );
                        if i > 0 {
                            let dims = (m, l.inputs, l.outputs);
                            g = dnnl::sgemm((false, true), dims, &g, &l.weight, 1)
                                .map_err(status)?;
                        }
                    }
                    Ok(out)
                });
                task
            })
            .collect();
        let mut shards = run_tasks(self.threads, tasks)?.into_iter();
        let mut total = shards.next().expect("a shard");
        for part in shards {
            dnnl::add_assign(&mut total, &part);
        }
        Ok(total)
    }
}
