//! Fused elementwise kernels as candle custom ops: candle's own `tanh` calls libm per element
//! (about 20 ns each on this CPU), which dominated MLP training; these loops vectorise.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// tanh for f32 as a rational function (the odd 13/even 6 minimax form used by Eigen and XLA),
/// clamped where it saturates; within 4e-7 of libm's tanh (tests/ops.rs).
#[inline(always)]
// The coefficients are the published ones, digit for digit.
#[allow(clippy::excessive_precision)]
pub fn tanh_f32(x: f32) -> f32 {
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_187_9e-13;
    p = x2 * p + -8.604_671_5e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619_3e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = x2 * q + 2.268_434_6e-3;
    q = x2 * q + 4.893_525e-3;
    p / q
}

/// The values of a contiguous layout; an error naming `what` otherwise.
pub(crate) fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => Err(candle_core::Error::Msg(format!(
            "{what}: input must be contiguous"
        ))),
    }
}

/// `tanh(x)`, with backward `g * (1 - tanh(x)^2)` in one pass.
struct Tanh;

impl CustomOp1 for Tanh {
    fn name(&self) -> &'static str {
        "fast-tanh"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match storage {
            CpuStorage::F32(v) => CpuStorage::F32(
                contiguous(v, layout, "tanh")?
                    .iter()
                    .map(|&x| tanh_f32(x))
                    .collect(),
            ),
            CpuStorage::F64(v) => CpuStorage::F64(
                contiguous(v, layout, "tanh")?
                    .iter()
                    .map(|x| x.tanh())
                    .collect(),
            ),
            _ => {
                return Err(candle_core::Error::Msg(
                    "tanh: dtype must be f32 or f64".into(),
                ))
            }
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            res.contiguous()?
                .apply_op2_no_bwd(&grad_res.contiguous()?, &TanhGrad)?,
        ))
    }
}

/// `(y, g) -> g * (1 - y^2)`.
struct TanhGrad;

impl CustomOp2 for TanhGrad {
    fn name(&self) -> &'static str {
        "fast-tanh-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Ok((binary(self, s1, l1, s2, l2)?, l1.shape().clone()))
    }
}

impl Kernel2 for TanhGrad {
    const WHAT: &'static str = "tanh grad";
    fn apply<T: Element>(&self, y: &[T], g: &[T]) -> Vec<T> {
        y.iter()
            .zip(g)
            .map(|(&y, &g)| g * (T::ONE - y * y))
            .collect()
    }
}

/// Elementwise tanh with a fused backward pass.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Tanh)
}

/// Element types of the bias kernels.
trait Element:
    Copy
    + Default
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
{
    const ONE: Self;
}
impl Element for f32 {
    const ONE: f32 = 1.0;
}
impl Element for f64 {
    const ONE: f64 = 1.0;
}

/// An element-wise kernel of two contiguous inputs, written once for f32 and f64.
trait Kernel2 {
    /// Name used in error messages.
    const WHAT: &'static str;
    fn apply<T: Element>(&self, a: &[T], b: &[T]) -> Vec<T>;
}

/// Runs `kernel` on two f32 or two f64 storages.
fn binary<K: Kernel2>(
    kernel: &K,
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
) -> Result<CpuStorage> {
    Ok(match (s1, s2) {
        (CpuStorage::F32(a), CpuStorage::F32(b)) => {
            CpuStorage::F32(kernel.apply(contiguous(a, l1, K::WHAT)?, contiguous(b, l2, K::WHAT)?))
        }
        (CpuStorage::F64(a), CpuStorage::F64(b)) => {
            CpuStorage::F64(kernel.apply(contiguous(a, l1, K::WHAT)?, contiguous(b, l2, K::WHAT)?))
        }
        _ => {
            return Err(candle_core::Error::Msg(format!(
                "{}: dtypes must be f32 or f64 and agree",
                K::WHAT
            )))
        }
    })
}

/// Row-major `(rows, cols)` plus a bias of `cols`, optionally through ReLU.
fn add_bias<T: Element>(x: &[T], b: &[T], relu: bool) -> Vec<T> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks_exact(b.len()) {
        out.extend(row.iter().zip(b).map(|(&v, &c)| {
            let s = v + c;
            if relu && s <= T::default() {
                T::default()
            } else {
                s
            }
        }));
    }
    out
}

/// Column sums of a row-major matrix with `cols` columns: the bias gradient.
fn column_sums<T: Element>(g: &[T], cols: usize) -> Vec<T> {
    let mut acc = vec![T::default(); cols];
    for row in g.chunks_exact(cols) {
        for (a, &v) in acc.iter_mut().zip(row) {
            *a = *a + v;
        }
    }
    acc
}

/// `x + b` (or `relu(x + b)`) for `x` (rows, cols) and `b` (cols), with a backward pass that
/// sums the gradient over rows in one cache-friendly pass (candle's generic reduction over
/// the broadcast dimension was a fifth of encoder training time).
struct BiasAct {
    relu: bool,
}

fn cols_of(l: &Layout) -> Result<usize> {
    match l.shape().dims() {
        [_, cols] => Ok(*cols),
        dims => Err(candle_core::Error::Msg(format!(
            "bias op: input must be (rows, cols), got {dims:?}"
        ))),
    }
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        if self.relu {
            "bias-relu"
        } else {
            "bias-add"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let cols = cols_of(l1)?;
        if l2.shape().dims() != [cols] {
            return Err(candle_core::Error::Msg(format!(
                "bias op: bias must be ({cols}), got {:?}",
                l2.shape().dims()
            )));
        }
        Ok((binary(self, s1, l1, s2, l2)?, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad_res.contiguous()?;
        let grad_pre = if self.relu {
            res.contiguous()?.apply_op2_no_bwd(&grad, &ReluGrad)?
        } else {
            grad
        };
        let grad_b = grad_pre.apply_op1_no_bwd(&ColumnSums)?;
        Ok((Some(grad_pre), Some(grad_b)))
    }
}

/// `(y, g) -> g * (y > 0)`: ReLU's gradient from its output.
struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "relu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        Ok((binary(self, s1, l1, s2, l2)?, l1.shape().clone()))
    }
}

impl Kernel2 for BiasAct {
    const WHAT: &'static str = "bias op";
    fn apply<T: Element>(&self, x: &[T], b: &[T]) -> Vec<T> {
        add_bias(x, b, self.relu)
    }
}

impl Kernel2 for ReluGrad {
    const WHAT: &'static str = "relu grad";
    fn apply<T: Element>(&self, y: &[T], g: &[T]) -> Vec<T> {
        y.iter()
            .zip(g)
            .map(|(&y, &g)| if y > T::default() { g } else { T::default() })
            .collect()
    }
}

/// Column sums of a (rows, cols) matrix -> (cols).
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "column-sums"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let cols = cols_of(layout)?;
        let out = match storage {
            CpuStorage::F32(g) => {
                CpuStorage::F32(column_sums(contiguous(g, layout, "column sums")?, cols))
            }
            CpuStorage::F64(g) => {
                CpuStorage::F64(column_sums(contiguous(g, layout, "column sums")?, cols))
            }
            _ => {
                return Err(candle_core::Error::Msg(
                    "column sums: dtype must be f32 or f64".into(),
                ))
            }
        };
        Ok((out, Shape::from(cols)))
    }
}

/// `x + b` for `x` (rows, cols) and `b` (cols), with a fused bias-gradient pass.
pub fn bias_add(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(b, BiasAct { relu: false })
}

/// `relu(x + b)` for `x` (rows, cols) and `b` (cols), forward and backward fused; the
/// subgradient at 0 is 0, as in PyTorch.
pub fn bias_relu(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(b, BiasAct { relu: true })
}

/// Softmax-weighted pooling of groups of rows (Eq. 3's attention, fused): rows (groups n,
/// d + 1), each holding a value (its first d columns) and a logit (its last); per group of n
/// consecutive rows `sum_j softmax(logits)_j value_j`. Forward and backward in one pass each,
/// without the graph's softmax, broadcast and sum temporaries.
struct AttentionPool {
    groups: usize,
}

/// The softmax of one group's logits into `weights` (n), from its rows (n x (d + 1)).
fn group_weights(rows: &[f32], d: usize, weights: &mut [f32]) {
    let logit = |r: &[f32]| r[d];
    let max = rows
        .chunks_exact(d + 1)
        .map(logit)
        .fold(f32::NEG_INFINITY, f32::max);
    let mut total = 0.0f32;
    for (w, r) in weights.iter_mut().zip(rows.chunks_exact(d + 1)) {
        *w = (logit(r) - max).exp();
        total += *w;
    }
    weights.iter_mut().for_each(|w| *w /= total);
}

impl AttentionPool {
    /// Rows per group and value width of a (groups n, d + 1) layout.
    fn dims(&self, layout: &Layout) -> Result<(usize, usize)> {
        let (rows, cols) = layout.shape().dims2()?;
        if self.groups == 0 || rows % self.groups != 0 || cols < 2 {
            return Err(candle_core::Error::Msg(format!(
                "attention pooling: {rows} x {cols} rows do not form {} groups of values and a logit",
                self.groups
            )));
        }
        Ok((rows / self.groups, cols - 1))
    }
}

impl CustomOp1 for AttentionPool {
    fn name(&self) -> &'static str {
        "attention-pool"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, d) = self.dims(layout)?;
        let CpuStorage::F32(x) = storage else {
            return Err(candle_core::Error::Msg(
                "attention pooling: dtype must be f32".into(),
            ));
        };
        let x = contiguous(x, layout, "attention pooling")?;
        let mut out = vec![0.0f32; self.groups * d];
        let mut weights = vec![0.0f32; n];
        for (rows, pooled) in x.chunks_exact(n * (d + 1)).zip(out.chunks_exact_mut(d)) {
            group_weights(rows, d, &mut weights);
            for (w, r) in weights.iter().zip(rows.chunks_exact(d + 1)) {
                for (p, &v) in pooled.iter_mut().zip(&r[..d]) {
                    *p += w * v;
                }
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((self.groups, d))))
    }

    /// With w the weights, z the pooled value and g its gradient: value_j gets `w_j g`, logit_j
    /// gets `w_j (value_j . g - z . g)`.
    fn bwd(&self, arg: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        let (n, d) = self.dims(arg.layout())?;
        let x = arg.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let g = grad_res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let z = res.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let mut dx = vec![0.0f32; x.len()];
        let mut weights = vec![0.0f32; n];
        let groups = x
            .chunks_exact(n * (d + 1))
            .zip(dx.chunks_exact_mut(n * (d + 1)))
            .zip(g.chunks_exact(d).zip(z.chunks_exact(d)));
        for ((rows, d_rows), (g, z)) in groups {
            group_weights(rows, d, &mut weights);
            let mean_score: f32 = z.iter().zip(g).map(|(z, g)| z * g).sum();
            for ((w, r), dr) in weights
                .iter()
                .zip(rows.chunks_exact(d + 1))
                .zip(d_rows.chunks_exact_mut(d + 1))
            {
                let mut score = 0.0f32;
                for ((dv, &v), &gk) in dr[..d].iter_mut().zip(&r[..d]).zip(g) {
                    *dv = w * gk;
                    score += v * gk;
                }
                dr[d] = w * (score - mean_score);
            }
        }
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

/// Eq. 3's attention over groups of rows, fused: `x` (groups n, d + 1) f32, each row a value
/// (d) and a logit -> (groups, d), per group `sum_j softmax(logits)_j value_j`.
pub fn attention_pool(x: &Tensor, groups: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(AttentionPool { groups })
}
