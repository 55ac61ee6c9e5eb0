//! A whole MLP's forward pass as one node of candle's graph (float32 inputs, fused
//! activations): its hidden activations never become graph tensors, so backward has no zero
//! fill and add per hidden layer (candle's gradient accumulation), forms each layer's
//! pre-activation gradient in place, and reuses no more memory than the layers' outputs. Each
//! layer's bias and activation run in one pass after its product; in a bf16 network that pass
//! also rounds the output to the bf16 bits the next product takes, and only those bits are kept
//! for the backward pass. Rows that pair a few states with many actions (CQL's and the OOD
//! penalty's samples) can share their states ([`Mlp::forward_whole_shared`]): the first layer's
//! state part is then one product per state. The node's only argument besides the input is the
//! last layer's bias (so candle visits it when the weights train); the weights' and biases'
//! gradients come back through [`WeightGrads`], which the caller adds to the loss's
//! [`GradStore`]. [`Linearised`] keeps one forward pass of such a network for repeated
//! Gauss-Newton products (CPO's Fisher-vector products).

use super::buffers::{self, Pooled};
use super::dnnl::{self, Fused};
use super::parallel::{run_tasks, shard_ranges, Task};
use super::precision::{with_values, Precision};
use super::Mlp;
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

/// A layer's input as the backward pass reads it: float32 values, or in a bf16 network the
/// bits the product took (half the values' size, rounded once, in the pass that made them).
enum Kept {
    Values(Pooled),
    Bits(Vec<u16>),
}

/// A product's operand: float32 values, or bf16 bits.
#[derive(Clone, Copy)]
enum Operand<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

impl Kept {
    fn operand(&self) -> Operand<'_> {
        match self {
            Kept::Values(v) => Operand::F32(v),
            Kept::Bits(b) => Operand::Bf16(b),
        }
    }
}

impl<'a> Operand<'a> {
    /// Values `range` of it.
    fn part(self, range: std::ops::Range<usize>) -> Operand<'a> {
        match self {
            Operand::F32(v) => Operand::F32(&v[range]),
            Operand::Bf16(b) => Operand::Bf16(&b[range]),
        }
    }
}

/// `a b` (transposed as `trans` says) of two operands of one precision.
fn product(
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: Operand,
    b: Operand,
) -> Result<Vec<f32>> {
    match (a, b) {
        (Operand::F32(a), Operand::F32(b)) => super::precision::sgemm(trans, dims, a, b),
        (Operand::Bf16(a), Operand::Bf16(b)) => super::precision::product(trans, dims, a, b),
        _ => Err(error("a product of a float32 and a bf16 operand")),
    }
}

/// [`product`] placed as [`dnnl::Staggered`] says: a gradient that a weight gradient's product
/// reads next.
fn product_staggered(
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: Operand,
    b: Operand,
) -> Result<dnnl::Staggered> {
    match (a, b) {
        (Operand::F32(a), Operand::F32(b)) => super::precision::sgemm_staggered(trans, dims, a, b),
        _ => product(trans, dims, a, b).map(dnnl::Staggered::from_vec),
    }
}

/// What the backward pass needs from the forward one.
struct Saved {
    /// Per layer, its input (for a first layer over shared states, the states); the last
    /// layer's output is the node's.
    inputs: Vec<Kept>,
    /// In bf16, per layer, its weight's bits.
    weight_bits: Vec<Vec<u16>>,
    /// In bf16 with shared states, the actions' bits.
    action_bits: Option<Vec<u16>>,
}

/// Which states the rows of a block of [`Mlp::forward_whole_shared`] pair with, in order.
#[derive(Clone, Copy, Debug)]
pub enum StateRows<'a> {
    /// k rows for every state: row `r` pairs with state `r / k`.
    Each(usize),
    /// `counts[s]` rows for state `s` (one count per state), states in order: a subset of a
    /// block of `Each` rows, such as the OOD penalty's flagged samples.
    Counts(&'a [usize]),
}

impl StateRows<'_> {
    /// The rows per state for `states` states.
    fn counts(self, states: usize) -> Vec<usize> {
        match self {
            StateRows::Each(k) => vec![k; states],
            StateRows::Counts(counts) => counts.to_vec(),
        }
    }
}

/// The first layer's second input when rows share their states ([`Mlp::forward_whole_shared`]).
struct SharedStates {
    /// Every row's action, blocks in order (rows, `width`), row-major.
    actions: Vec<f32>,
    width: usize,
    /// Per block, its rows per state: the block's rows are state 0's, then state 1's, and so
    /// on.
    counts: Vec<Vec<usize>>,
}

impl SharedStates {
    /// Rows in all blocks.
    fn rows(&self) -> usize {
        self.counts.iter().flatten().sum()
    }

    /// `f(values, state)` for each state's rows, blocks in order: the range of their values
    /// (`per_row` a row) and the state's index.
    fn for_each_state(&self, per_row: usize, mut f: impl FnMut(std::ops::Range<usize>, usize)) {
        let mut start = 0;
        for counts in &self.counts {
            for (state, &count) in counts.iter().enumerate() {
                f(start..start + count * per_row, state);
                start += count * per_row;
            }
        }
    }

    /// The (states, h) sums of the (rows, h) gradient `g` over each state's rows.
    fn sum_over_states(&self, g: &[f32], states: usize, h: usize) -> Vec<f32> {
        let mut sums = vec![0.0f32; states * h];
        self.for_each_state(h, |rows, state| {
            let sum = &mut sums[state * h..(state + 1) * h];
            for row in g[rows].chunks_exact(h) {
                dnnl::add_assign(sum, row);
            }
        });
        sums
    }
}

/// The bias each row of a layer's product gets: one for all rows, or (a first layer over
/// shared states) its state's `x W_s + b` (states, out).
enum RowBias<'a> {
    All(&'a [f32]),
    PerState {
        shared: &'a SharedStates,
        values: &'a [f32],
        out: usize,
    },
}

impl RowBias<'_> {
    /// `f(values, bias)` over the ranges of a product's `len` values that share a bias.
    fn each(&self, len: usize, mut f: impl FnMut(std::ops::Range<usize>, &[f32])) {
        match *self {
            RowBias::All(bias) => f(0..len, bias),
            RowBias::PerState {
                shared,
                values,
                out,
            } => shared.for_each_state(out, |rows, state| {
                f(rows, &values[state * out..(state + 1) * out])
            }),
        }
    }
}

/// One layer's values as the node reads them.
struct Layer {
    weight: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

struct Node {
    /// Per layer: the weight's (in, out) and the bias's (out) values, row-major, and the
    /// weight's shape (the last bias is also the node's second argument, so that candle's
    /// graph reaches the network).
    weights: Vec<Layer>,
    activations: Vec<Fused>,
    precision: Precision,
    /// Whether the weights train (else backward forms the input's gradient only).
    train: bool,
    /// Where the node's input is the rows' states, the actions they pair with.
    shared: Option<SharedStates>,
    saved: Mutex<Option<Saved>>,
    grads: WeightGrads,
}

/// A layer's product `y` plus its bias, through `activation`, in one pass: float32, or
/// (`bits`) rounded to bf16 as the next bf16 product takes it.
fn epilogue(activation: Fused, mut y: Vec<f32>, bias: &RowBias, bits: bool) -> Kept {
    let len = y.len();
    if bits {
        let mut out = vec![0u16; len];
        bias.each(len, |r, b| {
            dnnl::bias_activation_bits(activation, &y[r.clone()], b, &mut out[r])
        });
        buffers::give(y);
        return Kept::Bits(out);
    }
    bias.each(len, |r, b| dnnl::bias_activation(activation, &mut y[r], b));
    Kept::Values(y.into())
}

impl Node {
    /// `values` as this network's products take them.
    fn keep(&self, values: &[f32]) -> Kept {
        match self.precision {
            Precision::Fp32 => {
                let mut copy = buffers::take(values.len());
                copy.extend_from_slice(values);
                Kept::Values(copy.into())
            }
            Precision::Bf16 => Kept::Bits(dnnl::to_bf16_bits(values)),
        }
    }
}

/// The gradient a layer's backward step passes on: the previous layer's output's, or the
/// node's input's.
enum Next {
    Hidden(dnnl::Staggered),
    Input(Vec<f32>),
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
        let m = self.shared.as_ref().map_or(n, SharedStates::rows);
        let bf16 = self.precision == Precision::Bf16;
        let last = self.weights.len() - 1;
        let mut saved = Saved {
            inputs: vec![self.keep(super::ops::contiguous(x, l1, "mlp node input")?)],
            weight_bits: Vec::new(),
            action_bits: None,
        };
        let mut width = inputs;
        for (i, layer) in self.weights.iter().enumerate() {
            let (w, b) = (&layer.weight, &layer.bias);
            let (k, out) = (layer.inputs, b.len());
            let shared = self.shared.as_ref().filter(|_| i == 0);
            let expected = width + shared.map_or(0, |s| s.width);
            if k != expected {
                return Err(error(format!("layer {i} takes {k} inputs, not {expected}")));
            }
            let wb = bf16.then(|| dnnl::to_bf16_bits(w));
            let w_op = wb.as_deref().map_or(Operand::F32(w), Operand::Bf16);
            let input = saved.inputs[i].operand();
            let activation = self.activations[i];
            let next = match shared {
                None => {
                    let y = product((false, false), (m, out, k), input, w_op)?;
                    epilogue(activation, y, &RowBias::All(b), bf16 && i < last)
                }
                Some(shared) => {
                    // x W_s + b once per state, a W_a per row, their sum per row.
                    let states = width * out;
                    let mut p =
                        product((false, false), (n, out, width), input, w_op.part(0..states))?;
                    dnnl::bias_activation(Fused::Identity, &mut p, b);
                    let ab = bf16.then(|| dnnl::to_bf16_bits(&shared.actions));
                    let a_op = ab
                        .as_deref()
                        .map_or(Operand::F32(&shared.actions), Operand::Bf16);
                    let y = product(
                        (false, false),
                        (m, out, shared.width),
                        a_op,
                        w_op.part(states..k * out),
                    )?;
                    saved.action_bits = ab;
                    let bias = RowBias::PerState {
                        shared,
                        values: &p,
                        out,
                    };
                    epilogue(activation, y, &bias, bf16 && i < last)
                }
            };
            saved.weight_bits.extend(wb);
            saved.inputs.push(next);
            width = out;
        }
        let Some(Kept::Values(output)) = saved.inputs.pop() else {
            return Err(error("the last layer's output is float32"));
        };
        *self.saved.lock().expect("not poisoned") = Some(saved);
        Ok((CpuStorage::F32(output.into_vec()), Shape::from((m, width))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _last_bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let Saved {
            mut inputs,
            weight_bits,
            action_bits,
        } = self
            .saved
            .lock()
            .expect("not poisoned")
            .take()
            .ok_or_else(|| error("backward before forward, or twice"))?;
        let n = x.dim(0)?;
        let m = self.shared.as_ref().map_or(n, SharedStates::rows);
        let layers = self.weights.len();
        let mut grads: Vec<Tensor> = Vec::with_capacity(2 * layers);
        // The gradient with respect to the current layer's output, then (in place, or as bf16
        // bits) its pre-activation.
        let mut g = with_values(grad, |g| Ok(dnnl::Staggered::copy_of(g)))?;
        let mut dx = None;
        for i in (0..layers).rev() {
            let layer = &self.weights[i];
            let (k, out) = (layer.inputs, layer.bias.len());
            let activation = self.activations[i];
            let mut bias_grad = vec![0.0f32; out];
            // The layer's output: a hidden layer's is the next one's input, the last is `res`.
            let bits = with_values(res, |last_output| {
                let output = match inputs.get(i + 1) {
                    Some(kept) => kept.operand(),
                    None => Operand::F32(last_output),
                };
                Ok(match output {
                    Operand::F32(y) if self.precision == Precision::Fp32 => {
                        dnnl::pre_activation_grad_in_place(activation, &mut g, y, &mut bias_grad);
                        None
                    }
                    Operand::F32(y) => {
                        let mut bits = vec![0u16; m * out];
                        dnnl::pre_activation_grad(activation, &g, y, &mut bits, &mut bias_grad);
                        Some(bits)
                    }
                    Operand::Bf16(y) => {
                        let mut bits = vec![0u16; m * out];
                        dnnl::pre_activation_grad_bits(
                            activation,
                            &g,
                            y,
                            &mut bits,
                            &mut bias_grad,
                        );
                        Some(bits)
                    }
                })
            })?;
            // The layer's output is read for the last time: its buffer can hold the gradient
            // passed on below.
            inputs.truncate(i + 1);
            let g_op = bits.as_deref().map_or(Operand::F32(&g), Operand::Bf16);
            let w_op = weight_bits
                .get(i)
                .map_or(Operand::F32(&layer.weight), |b| Operand::Bf16(b));
            let input = inputs[i].operand();
            let (dw, next) = match self.shared.as_ref().filter(|_| i == 0) {
                None => {
                    let dw = match self.train {
                        true => Some(product((true, false), (k, out, m), input, g_op)?),
                        false => None,
                    };
                    let dims = (m, k, out);
                    let next = match (i > 0, x.track_op()) {
                        (true, _) => Some(Next::Hidden(product_staggered(
                            (false, true),
                            dims,
                            g_op,
                            w_op,
                        )?)),
                        (false, true) => {
                            Some(Next::Input(product((false, true), dims, g_op, w_op)?))
                        }
                        (false, false) => None,
                    };
                    (dw, next)
                }
                Some(shared) => {
                    // Each state's rows summed first: its part of dW and its gradient.
                    let width = k - shared.width;
                    let widened: Vec<f32>;
                    let g_values: &[f32] = match &bits {
                        Some(bits) => {
                            widened = bits.iter().map(|&b| dnnl::bf16_value(b)).collect();
                            &widened
                        }
                        None => &g,
                    };
                    let per_state = shared.sum_over_states(g_values, n, out);
                    let per_state_bits = bits.as_ref().map(|_| dnnl::to_bf16_bits(&per_state));
                    let s_op = per_state_bits
                        .as_deref()
                        .map_or(Operand::F32(&per_state), Operand::Bf16);
                    let g_op = bits
                        .as_deref()
                        .map_or(Operand::F32(g_values), Operand::Bf16);
                    let a_op = action_bits
                        .as_deref()
                        .map_or(Operand::F32(&shared.actions), Operand::Bf16);
                    let dw = match self.train {
                        true => {
                            let mut dw = product((true, false), (width, out, n), input, s_op)?;
                            dw.extend(product((true, false), (shared.width, out, m), a_op, g_op)?);
                            Some(dw)
                        }
                        false => None,
                    };
                    let next = match x.track_op() {
                        true => Some(Next::Input(product(
                            (false, true),
                            (n, width, out),
                            s_op,
                            w_op.part(0..width * out),
                        )?)),
                        false => None,
                    };
                    (dw, next)
                }
            };
            if let Some(dw) = dw {
                grads.push(Tensor::from_vec(bias_grad, out, x.device())?);
                grads.push(Tensor::from_vec(dw, (k, out), x.device())?);
            }
            match next {
                Some(Next::Input(next)) => {
                    let width = next.len() / n.max(1);
                    dx = Some(Tensor::from_vec(next, (n, width), x.device())?);
                }
                Some(Next::Hidden(next)) => g = next,
                None => {}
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

    /// [`Mlp::forward_whole`] of the rows `[state, action]` of blocks that share the states
    /// (n, s): per block its actions (rows, act) and which state each row pairs with; the
    /// output (rows, out) has the blocks' rows in order, as `forward_whole` of the blocks' rows
    /// concatenated would (up to float rounding: the first layer's state part is one product
    /// per state, not per row, added to each row's). Gradients reach the states and the
    /// weights; the actions must be constants.
    pub fn forward_whole_shared(
        &self,
        states: &Tensor,
        blocks: &[(&Tensor, StateRows)],
        train: bool,
    ) -> Result<(Tensor, WeightGrads)> {
        let n = states.dim(0)?;
        let width = blocks.first().map_or(Ok(0), |(a, _)| a.dim(1))?;
        let mut counts = Vec::with_capacity(blocks.len());
        for (actions, rows) in blocks {
            if actions.dim(1)? != width {
                return Err(error(format!(
                    "blocks of {} and {width} action values",
                    actions.dim(1)?
                )));
            }
            if actions.track_op() {
                return Err(error("the actions of shared-state rows must be constants"));
            }
            if let StateRows::Counts(c) = rows {
                if c.len() != n {
                    return Err(error(format!("{} row counts for {n} states", c.len())));
                }
            }
            let block = rows.counts(n);
            let total: usize = block.iter().sum();
            if actions.dim(0)? != total {
                return Err(error(format!(
                    "a block of {} actions for {total} rows of {n} states ({rows:?})",
                    actions.dim(0)?
                )));
            }
            counts.push(block);
        }
        if !self.fuses(states) {
            let rows = blocks
                .iter()
                .zip(&counts)
                .map(|((a, _), block)| {
                    let index: Vec<u32> = block
                        .iter()
                        .enumerate()
                        .flat_map(|(state, &count)| std::iter::repeat_n(state as u32, count))
                        .collect();
                    let index = Tensor::from_vec(index, a.dim(0)?, states.device())?;
                    let repeated = states.index_select(&index, 0)?;
                    Tensor::cat(&[&repeated, *a], candle_core::D::Minus1)
                })
                .collect::<Result<Vec<_>>>()?;
            return self.forward_whole(&Tensor::cat(&rows, 0)?, train);
        }
        let mut actions = Vec::new();
        for (a, _) in blocks {
            actions.extend(a.flatten_all()?.to_vec1::<f32>()?);
        }
        let shared = SharedStates {
            width,
            actions,
            counts,
        };
        self.whole_node(states, Some(shared), train)
    }

    /// Whether [`Mlp::forward_whole`] takes `x` in one node: a fused activation (ReLU, tanh)
    /// and float32 rows (n, in).
    fn fuses(&self, x: &Tensor) -> bool {
        self.activation.fused().is_some() && x.rank() == 2 && x.dtype() == candle_core::DType::F32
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
        let Some(hidden) = self.activation.fused() else {
            return Err(error("a whole-network node needs ReLU or tanh"));
        };
        let last = self.layers.len() - 1;
        let node = Node {
            weights: self
                .layers
                .iter()
                .map(|l| {
                    Ok(Layer {
                        weight: l.weight.as_tensor().flatten_all()?.to_vec1::<f32>()?,
                        bias: l.bias.as_tensor().to_vec1::<f32>()?,
                        inputs: l.weight.dim(0)?,
                    })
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
        let Some(hidden) = mlp.activation.fused() else {
            return Err(error("a linearised network needs ReLU or tanh"));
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
