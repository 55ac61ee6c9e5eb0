//! Fused elementwise kernels as candle custom ops: candle's own `tanh` calls libm per element
//! (about 20 ns each on this CPU), which dominated MLP training; these loops vectorise.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

/// tanh for f32 as a rational function (the odd 13/even 6 minimax form used by Eigen and XLA),
/// clamped where it saturates; within 2e-7 of libm's tanh (tested).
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

fn contiguous<'a, T>(data: &'a [T], layout: &Layout, what: &str) -> Result<&'a [T]> {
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
        let out = match (s1, s2) {
            (CpuStorage::F32(y), CpuStorage::F32(g)) => {
                let (y, g) = (
                    contiguous(y, l1, "tanh grad")?,
                    contiguous(g, l2, "tanh grad")?,
                );
                CpuStorage::F32(y.iter().zip(g).map(|(y, g)| g * (1.0 - y * y)).collect())
            }
            (CpuStorage::F64(y), CpuStorage::F64(g)) => {
                let (y, g) = (
                    contiguous(y, l1, "tanh grad")?,
                    contiguous(g, l2, "tanh grad")?,
                );
                CpuStorage::F64(y.iter().zip(g).map(|(y, g)| g * (1.0 - y * y)).collect())
            }
            _ => {
                return Err(candle_core::Error::Msg(
                    "tanh grad: dtypes must be f32 or f64 and agree".into(),
                ))
            }
        };
        Ok((out, l1.shape().clone()))
    }
}

/// Elementwise tanh with a fused backward pass.
pub fn tanh(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Tanh)
}
