//! The arithmetic of the networks' matrix products: float32, or bf16 inputs with float32
//! accumulation and output (mixed precision), both on oneDNN for the fused dense layers
//! ([`dense`]: every float32 network's layers; only float64 networks, in tests, stay on
//! candle's gemm). Weights, gradients and
//! Adam's state stay float32 either way; only the products' inputs are rounded to bf16.

use super::dnnl;
use candle_core::{CpuStorage, Layout, Result, Shape, Storage, Tensor};
use std::sync::{Mutex, Once};

/// The environment variable that, set to 1, keeps bf16 on a CPU whose oneDNN only emulates
/// it: bf16's numerics at emulation's speed, for studying bf16 training (its learning curves)
/// on a machine without AVX512-BF16 or AMX.
pub const EMULATE_BF16: &str = "COSTA_EMULATE_BF16";

fn emulation_allowed() -> bool {
    std::env::var(EMULATE_BF16).is_ok_and(|v| v == "1")
}

/// Precision of a network's matrix products (`precision` in the training configs).
#[derive(
    Debug,
    Clone,
    Copy,
    Default,
    PartialEq,
    Eq,
    serde::Deserialize,
    serde::Serialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// float32 throughout.
    #[default]
    Fp32,
    /// bf16 product inputs, float32 accumulation, output, weights and optimiser state.
    Bf16,
}

impl Precision {
    /// The precision a network actually gets: bf16 only where oneDNN has a bf16 product on
    /// this CPU and the CPU has bf16 instructions for it ([`dnnl::bf16_native`]), or anywhere
    /// when [`EMULATE_BF16`] is 1 (oneDNN's emulated product on AVX-512 CPUs without bf16
    /// instructions; on others, where oneDNN has none, the bf16 values widened onto float32's
    /// `sgemm`, the same numerics); otherwise float32, with a one-line notice
    /// on stderr (once per process) saying which is missing.
    pub fn effective(self) -> Precision {
        if self == Precision::Fp32 || dnnl::bf16_native() && dnnl::bf16_support().is_ok() {
            return self;
        }
        let isa = dnnl::effective_isa();
        let (how, missing) = match dnnl::bf16_support() {
            Err(status) => (
                "float32's sgemm, the bf16 values widened",
                format!(
                    "oneDNN has no bf16 matrix product on this CPU (ISA {isa}, status {})",
                    status.0
                ),
            ),
            Ok(()) => (
                "oneDNN's emulated bf16 product",
                format!(
                    "this CPU has no bf16 instructions (ISA {isa}: oneDNN would emulate bf16, \
                     slower than float32)"
                ),
            ),
        };
        if emulation_allowed() {
            static EMULATED: Once = Once::new();
            EMULATED.call_once(|| {
                crate::errln!(
                    "notice: {EMULATE_BF16}=1: {missing}; running bf16 numerics on {how} (not \
                     bf16's speed)"
                )
            });
            return self;
        }
        static NOTICE: Once = Once::new();
        NOTICE.call_once(|| crate::errln!("notice: {missing}; running in float32"));
        Precision::Fp32
    }

    /// Whether this is float32, the default: settings records written before bf16 existed
    /// (and their keys) stay what they were, since float32 is not written out.
    pub fn is_fp32(&self) -> bool {
        *self == Precision::Fp32
    }

    /// Its name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// `x w` for `x` (..., in) and `w` (in, out) in `precision` (take it from
/// [`Precision::effective`]): (..., out), float32, differentiable in both arguments.
pub fn matmul(x: &Tensor, w: &Tensor, precision: Precision) -> Result<Tensor> {
    match precision {
        Precision::Fp32 if x.rank() > 2 => x.broadcast_matmul(w),
        Precision::Fp32 => x.matmul(w),
        Precision::Bf16 => {
            let dims = x.dims();
            let inputs = *dims.last().expect("matmul of a scalar");
            let rows: usize = dims[..dims.len() - 1].iter().product();
            let outputs = w.dim(1)?;
            let no_bias = Tensor::zeros(outputs, candle_core::DType::F32, x.device())?;
            let product = dense(
                &x.reshape((rows, inputs))?,
                w,
                &no_bias,
                Fused::Identity,
                precision,
            )?;
            let mut out_dims = dims.to_vec();
            *out_dims.last_mut().expect("non-empty dims") = outputs;
            product.reshape(out_dims)
        }
    }
}

fn error(message: impl Into<String>) -> candle_core::Error {
    candle_core::Error::Msg(format!("bf16 matmul: {}", message.into()))
}

/// The contiguous f32 values of a (rows, cols) storage.
fn values<'a>(storage: &'a CpuStorage, layout: &Layout) -> Result<((usize, usize), &'a [f32])> {
    let CpuStorage::F32(values) = storage else {
        return Err(error("inputs must be f32"));
    };
    let dims = layout.shape().dims2()?;
    Ok((dims, super::ops::contiguous(values, layout, "bf16 matmul")?))
}

/// oneDNN's bf16 product ([`dnnl::gemm_bf16`]) on candle's threads, errors as candle's.
/// Where oneDNN has no bf16 product (a CPU without AVX-512), the same product of the bf16
/// values in float32's `sgemm`: the products of two bf16 values are exact in float32 and the
/// sums float32 either way, so it has bf16's numerics (up to summation order), at float32's
/// speed plus the widening, for testing bf16 networks on any CPU ([`Precision::effective`]
/// still runs float32 there).
pub(crate) fn product(
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: &[u16],
    b: &[u16],
) -> Result<Vec<f32>> {
    if dnnl::bf16_support().is_err() {
        let widened = |bits: &[u16]| {
            bits.iter()
                .map(|&b| dnnl::bf16_value(b))
                .collect::<Vec<_>>()
        };
        return sgemm(trans, dims, &widened(a), &widened(b));
    }
    dnnl::gemm_bf16(trans, dims, a, b, candle_core::utils::get_num_threads())
        .map_err(|e| error(e.to_string()))
}

pub use super::dnnl::Fused;

/// `act(x w + b)` for `x` (n, in), `w` (in, out), `b` (out), as one node of the graph: the
/// product on oneDNN (bf16 inputs with float32 accumulation, or float32's `sgemm`), the bias
/// and the activation in one pass over its output; the backward pass forms the
/// pre-activation gradient and the bias gradient (and, in bf16, its rounding) in one pass,
/// then `dx` and `dw`, each only where needed. One node instead of two or three also saves
/// candle's gradient accumulation (a zero fill and an add) for the others.
pub fn dense(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    activation: Fused,
    precision: Precision,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        Dense {
            activation,
            precision,
            rounded: Mutex::new(None),
        },
    )
}

struct Dense {
    activation: Fused,
    precision: Precision,
    /// bf16: the bits of x (n, in) and w (in, out), from the forward pass.
    rounded: Mutex<Option<(Vec<u16>, Vec<u16>)>>,
}

/// Runs `f` on a tensor's contiguous f32 values.
pub(crate) fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let t = t.contiguous()?;
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(CpuStorage::F32(v)) = &*storage else {
        return Err(error("tensors must be f32 on the CPU"));
    };
    f(super::ops::contiguous(v, layout, "bf16 matmul")?)
}

/// oneDNN's float32 product ([`dnnl::sgemm`]) on candle's threads, errors as candle's.
pub(crate) fn sgemm(
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: &[f32],
    b: &[f32],
) -> Result<Vec<f32>> {
    dnnl::sgemm(trans, dims, a, b, candle_core::utils::get_num_threads())
        .map_err(|e| error(e.to_string()))
}

/// [`sgemm`]'s product placed as [`dnnl::Staggered`] says, for a weight gradient to read.
pub(crate) fn sgemm_staggered(
    trans: (bool, bool),
    dims: (usize, usize, usize),
    a: &[f32],
    b: &[f32],
) -> Result<dnnl::Staggered> {
    dnnl::sgemm_staggered(trans, dims, a, b, candle_core::utils::get_num_threads())
        .map_err(|e| error(e.to_string()))
}

impl candle_core::CustomOp3 for Dense {
    fn name(&self) -> &'static str {
        "dense"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let ((m, k), x) = values(s1, l1)?;
        let ((kw, n), w) = values(s2, l2)?;
        let CpuStorage::F32(bias) = s3 else {
            return Err(error("the bias must be f32"));
        };
        let bias = super::ops::contiguous(bias, l3, "dense bias")?;
        if k != kw || bias.len() != n {
            return Err(error(format!(
                "shapes ({m}, {k}) x ({kw}, {n}) + ({}) do not fit",
                bias.len()
            )));
        }
        let mut y = match self.precision {
            Precision::Fp32 => sgemm((false, false), (m, n, k), x, w)?,
            Precision::Bf16 => {
                let (x, w) = (dnnl::to_bf16_bits(x), dnnl::to_bf16_bits(w));
                let y = product((false, false), (m, n, k), &x, &w)?;
                *self.rounded.lock().expect("not poisoned") = Some((x, w));
                y
            }
        };
        dnnl::bias_activation(self.activation, &mut y, bias);
        Ok((CpuStorage::F32(y), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let ((m, k), (_, n)) = (x.dims2()?, w.dims2()?);
        let mut bias_grad = vec![0.0f32; n];
        let (dx, dw) = match self.precision {
            Precision::Fp32 => {
                let mut g_pre = vec![0.0f32; m * n];
                with_values(grad, |g| {
                    with_values(res, |y| {
                        dnnl::pre_activation_grad_f32(
                            self.activation,
                            g,
                            y,
                            &mut g_pre,
                            &mut bias_grad,
                        );
                        Ok(())
                    })
                })?;
                let dx = match x.track_op() {
                    true => Some(with_values(w, |w| {
                        sgemm((false, true), (m, k, n), &g_pre, w)
                    })?),
                    false => None,
                };
                let dw = match w.track_op() {
                    true => Some(with_values(x, |x| {
                        sgemm((true, false), (k, n, m), x, &g_pre)
                    })?),
                    false => None,
                };
                (dx, dw)
            }
            Precision::Bf16 => {
                let (xb, wb) = match self.rounded.lock().expect("not poisoned").take() {
                    Some(both) => both,
                    None => (
                        with_values(x, |v| Ok(dnnl::to_bf16_bits(v)))?,
                        with_values(w, |v| Ok(dnnl::to_bf16_bits(v)))?,
                    ),
                };
                let mut g_bits = vec![0u16; m * n];
                with_values(grad, |g| {
                    with_values(res, |y| {
                        dnnl::pre_activation_grad(
                            self.activation,
                            g,
                            y,
                            &mut g_bits,
                            &mut bias_grad,
                        );
                        Ok(())
                    })
                })?;
                let dx = match x.track_op() {
                    true => Some(product((false, true), (m, k, n), &g_bits, &wb)?),
                    false => None,
                };
                let dw = match w.track_op() {
                    true => Some(product((true, false), (k, n, m), &xb, &g_bits)?),
                    false => None,
                };
                (dx, dw)
            }
        };
        let dx = dx
            .map(|v| Tensor::from_vec(v, (m, k), x.device()))
            .transpose()?;
        let dw = dw
            .map(|v| Tensor::from_vec(v, (k, n), w.device()))
            .transpose()?;
        let db = match b.track_op() {
            true => Some(Tensor::from_vec(bias_grad, n, b.device())?),
            false => None,
        };
        Ok((dx, dw, db))
    }
}
