//! `bench matmul`: a hidden layer's three products as the CPQ update forms them (oneDNN's
//! `gemm` entry points; in the forward pass then our one pass of bias, ReLU and, in bf16, the
//! rounding to bits) against oneDNN's matmul primitive for the same shape (the bias and ReLU as
//! its post-ops, a bf16 output in bf16), with the implementation oneDNN chose and the largest
//! difference between the two.

use crate::gemm::{aligned, median_rate};
use crate::msg;
use costa::nn::buffers;
use costa::nn::dnnl::matmul::{Matmul, MatmulShape};
use costa::nn::dnnl::{
    bf16_support, bf16_value, bias_activation, bias_activation_bits, gemm_bf16, sgemm,
    to_bf16_bits, DnnlStatus, Fused, Staggered,
};
use costa::nn::Precision;
use costa::outln;

/// The largest absolute difference between two sets of values.
fn max_difference(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// One product's GFLOP/s: ours, the primitive's (or why it has none), and the largest
/// difference between their outputs.
struct Compared {
    ours: f64,
    primitive: Result<(f64, String, f32), DnnlStatus>,
}

impl std::fmt::Display for Compared {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match &self.primitive {
            Ok((rate, name, diff)) => write!(
                f,
                "ours {:.1}, primitive {rate:.1} [{name}], max difference {diff:.1e}",
                self.ours
            ),
            Err(e) => write!(f, "ours {:.1}, no primitive ({e})", self.ours),
        }
    }
}

/// The primitive for `shape`, timed over `reps` runs into `out`: its rate, name and output.
fn time_primitive<T: Copy, O: Copy>(
    shape: MatmulShape,
    reps: usize,
    (a, b, bias): (&[T], &[T], &[f32]),
    out: &mut [O],
) -> Result<(f64, String), DnnlStatus> {
    let matmul = Matmul::new(shape)?;
    let (m, n, k) = shape.dims;
    let mut result = Ok(());
    let rate = median_rate(reps, 2.0 * (m * n * k) as f64, || {
        if let Err(e) = matmul.run(a, b, bias, out) {
            result = Err(e);
        }
    });
    result.map(|()| (rate, matmul.implementation()))
}

/// oneDNN's product entry point for one operand type, as [`sgemm`] and [`gemm_bf16`] are.
type Gemm<T> =
    fn((bool, bool), (usize, usize, usize), &[T], &[T], usize) -> Result<Vec<f32>, DnnlStatus>;

/// Ours (`ours` filling its output, from a pooled buffer or into the one it is given) against
/// the primitive for `shape`, outputs compared as `value` reads them.
fn compare<T: Copy, O: Copy + Default>(
    shape: MatmulShape,
    (a, b, bias): (&[T], &[T], &[f32]),
    reps: usize,
    mut ours: impl FnMut(&mut Vec<O>) -> Result<(), DnnlStatus>,
    value: fn(O) -> f32,
) -> Result<Compared, DnnlStatus> {
    let (m, n, k) = shape.dims;
    let mut ours_out = vec![O::default(); m * n];
    let mut failed = Ok(());
    let rate = median_rate(reps, 2.0 * (m * n * k) as f64, || {
        if let Err(e) = ours(&mut ours_out) {
            failed = Err(e);
        }
    });
    failed?;
    let mut out = vec![O::default(); m * n];
    let primitive = time_primitive(shape, reps, (a, b, bias), &mut out).map(|(rate, name)| {
        let read = |v: &[O]| v.iter().map(|&x| value(x)).collect::<Vec<_>>();
        (rate, name, max_difference(&read(&ours_out), &read(&out)))
    });
    Ok(Compared {
        ours: rate,
        primitive,
    })
}

/// A product's float32 output kept as `out`, its old buffer given back to the pool.
fn keep(out: &mut Vec<f32>, y: Vec<f32>) {
    buffers::give(std::mem::replace(out, y));
}

/// One hidden layer of width `w` over `m` rows on `T` operands (x, weight, g): the forward
/// product with its bias and ReLU (ours: `gemm`, then `epilogue` into an output read as
/// `value`), the input gradient `g W^T` and the weight gradient `x^T g` (float32 outputs).
#[allow(clippy::too_many_arguments)]
fn compare_layer<T: Copy, O: Copy + Default>(
    (x, weight, g): (&[T], &[T], &[T]),
    bias: &[f32],
    (m, w): (usize, usize),
    reps: usize,
    bf16: bool,
    gemm: Gemm<T>,
    epilogue: fn(Vec<f32>, &[f32], &mut Vec<O>),
    value: fn(O) -> f32,
) -> Result<[Compared; 3], DnnlStatus> {
    let shape = |trans, dims, bias_relu| MatmulShape {
        trans,
        dims,
        bf16,
        bias_relu,
        bf16_output: bf16 && bias_relu,
    };
    let forward_dims = (m, w, w);
    let forward = compare(
        shape((false, false), forward_dims, true),
        (x, weight, bias),
        reps,
        |out| {
            epilogue(gemm((false, false), forward_dims, x, weight, 1)?, bias, out);
            Ok(())
        },
        value,
    )?;
    let gradient = |trans, dims, a, b| {
        compare(
            shape(trans, dims, false),
            (a, b, &[]),
            reps,
            |out: &mut Vec<f32>| {
                keep(out, gemm(trans, dims, a, b, 1)?);
                Ok(())
            },
            |v| v,
        )
    };
    Ok([
        forward,
        gradient((false, true), (m, w, w), g, weight)?,
        gradient((true, false), (w, w, m), x, g)?,
    ])
}

/// For each precision and row count, one hidden layer of `width` on one thread: the forward
/// product with its bias and ReLU, the input gradient `g W^T` and the weight gradient `x^T g`.
pub fn bench_matmul(
    rows: &[usize],
    width: usize,
    reps: usize,
    precisions: &[Precision],
) -> candle_core::Result<()> {
    let w = width;
    let (weight, at) = aligned(w * w, 3);
    let weight = &weight[at..];
    let bias: Vec<f32> = (0..w).map(|i| 0.01 * i as f32 - 1.0).collect();
    for &precision in precisions {
        let (bf16, name) = match precision {
            Precision::Bf16 => (true, "bf16"),
            Precision::Fp32 => (false, "fp32"),
        };
        if bf16 {
            if let Err(e) = bf16_support() {
                outln!("matmul bf16 width={w}: no bf16 product on this CPU ({e})");
                continue;
            }
        }
        for &m in rows {
            let (x, x_at) = aligned(m * w, 1);
            // The gradient placed as the update places it (`Staggered`), for both.
            let (g, g_at) = aligned(m * w, 2);
            let (x, g) = (&x[x_at..], Staggered::copy_of(&g[g_at..]));
            let figures = if bf16 {
                let (xb, wb, gb) = (to_bf16_bits(x), to_bf16_bits(weight), to_bf16_bits(&g));
                let bits = |y: Vec<f32>, bias: &[f32], out: &mut Vec<u16>| {
                    bias_activation_bits(Fused::Relu, &y, bias, out);
                    buffers::give(y);
                };
                let operands = (&xb[..], &wb[..], &gb[..]);
                compare_layer(
                    operands,
                    &bias,
                    (m, w),
                    reps,
                    true,
                    gemm_bf16,
                    bits,
                    bf16_value,
                )
            } else {
                let values = |mut y: Vec<f32>, bias: &[f32], out: &mut Vec<f32>| {
                    bias_activation(Fused::Relu, &mut y, bias);
                    keep(out, y);
                };
                let operands = (x, weight, &g[..]);
                compare_layer(operands, &bias, (m, w), reps, false, sgemm, values, |v| v)
            };
            let [forward, input_grad, weight_grad] = figures.map_err(|e| msg(e.to_string()))?;
            outln!(
                "matmul {name} rows={m} width={w} threads=1 GFLOP/s (median of {reps}): forward with bias and ReLU: {forward}; input gradient: {input_grad}; weight gradient: {weight_grad}"
            );
        }
    }
    Ok(())
}
