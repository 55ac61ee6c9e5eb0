//! bf16 matrix products on oneDNN: rounding by hand, the product and both gradients against
//! exact float64 references within the bound bf16 rounding allows, and the float32 fallback
//! where oneDNN has no bf16 product (forced with `ONEDNN_MAX_CPU_ISA=AVX2`) or only an emulated
//! one (`ONEDNN_MAX_CPU_ISA=AVX512_CORE`). The numerical tests run bf16 on every CPU: on
//! oneDNN's bf16 product where it has one (emulated or not: its rounding is the same), else on
//! the bf16 values widened to float32 (the same products, exact in float32, and float32 sums).
//! And the float32 product placed for a weight gradient to read ([`costa::nn::dnnl::Staggered`]),
//! and oneDNN's matmul primitive (`bench matmul`) against our products.

mod common;

use candle_core::{Device, Tensor, Var};
use costa::nn::dnnl::{bf16_bits, bf16_value, to_bf16_bits};
use costa::nn::precision::matmul;
use costa::nn::Precision;
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;

#[test]
fn rounding_to_bf16_is_to_nearest_with_ties_to_even() {
    assert_eq!(bf16_bits(1.0), 0x3f80);
    assert_eq!(bf16_bits(-2.0), 0xc000);
    // bf16 keeps 7 mantissa bits: the ulp at 1 is 2^-7.
    let ulp = 2f32.powi(-7);
    // Halfway between 1 and 1 + ulp: to the even mantissa, 1.
    assert_eq!(bf16_value(bf16_bits(1.0 + ulp / 2.0)), 1.0);
    // Halfway between 1 + ulp (odd) and 1 + 2 ulp (even): up.
    assert_eq!(bf16_value(bf16_bits(1.0 + 1.5 * ulp)), 1.0 + 2.0 * ulp);
    // Just above halfway: up; just below: down.
    assert_eq!(bf16_value(bf16_bits(1.0 + ulp / 2.0 + 1e-6)), 1.0 + ulp);
    assert_eq!(bf16_value(bf16_bits(1.0 + ulp / 2.0 - 1e-6)), 1.0);
    assert_eq!(bf16_value(bf16_bits(f32::INFINITY)), f32::INFINITY);
    assert!(bf16_value(bf16_bits(f32::NAN)).is_nan());
    // A NaN whose payload sits in the dropped bits must not round into infinity.
    assert!(bf16_value(bf16_bits(f32::from_bits(0x7f80_0001))).is_nan());
    // The largest float32 is above bf16's largest finite value's rounding range.
    assert_eq!(bf16_value(bf16_bits(f32::MAX)), f32::INFINITY);
    // The vectorised slice form (an odd length, past the 16-wide blocks) agrees with the scalar one.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let values: Vec<f32> = (0..1001).map(|_| rng.random_range(-1e4f32..1e4)).collect();
    let scalar: Vec<u16> = values.iter().map(|&v| bf16_bits(v)).collect();
    assert_eq!(to_bf16_bits(&values), scalar);
}

/// Row-major float64 product of (m, k) and (k, n), and the same of the absolute values.
fn reference(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut exact = vec![0.0; m * n];
    let mut magnitude = vec![0.0; m * n];
    for i in 0..m {
        for p in 0..k {
            let x = a[i * k + p] as f64;
            for j in 0..n {
                let y = b[p * n + j] as f64;
                exact[i * n + j] += x * y;
                magnitude[i * n + j] += (x * y).abs();
            }
        }
    }
    (exact, magnitude)
}

fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols * rows)
        .map(|i| a[(i % rows) * cols + i / rows])
        .collect()
}

/// `got` within bf16's bound of the exact product: each input rounded to bf16 (8 significant
/// bits: relative error at most u = 2^-8 each, so 2u + u^2 for a product of two), plus float32
/// accumulation over `k` terms (at most k 2^-24 of the sum of magnitudes, taken twice over).
fn assert_within_bf16(got: &[f32], exact: &[f64], magnitude: &[f64], k: usize, what: &str) {
    let u = 2f64.powi(-8);
    let relative = 2.0 * u + u * u + k as f64 * 2f64.powi(-23);
    let mut worst = 0.0f64;
    for ((&g, &e), &s) in got.iter().zip(exact).zip(magnitude) {
        let err = (g as f64 - e).abs();
        assert!(
            err <= relative * s + 1e-30,
            "{what}: |{g} - {e}| = {err} > {relative} x {s}"
        );
        worst = worst.max(err / s.max(1e-30));
    }
    assert!(
        worst > 0.0 || got.len() < 4,
        "{what}: bf16 equals the exact product: not bf16"
    );
}

#[test]
fn the_bf16_product_and_its_gradients_are_within_bf16_rounding_of_the_exact_ones() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    // (batch, inputs, outputs): the odd input widths of the envs, batch 1 and 10240.
    for (m, k, n) in [
        (1, 53, 37),
        (10240, 21, 16),
        (7, 37, 1),
        (10240, 53, 64),
        (1024, 256, 256),
        (3, 1, 5),
    ] {
        let draw = |rng: &mut rand_chacha::ChaCha8Rng, len: usize| -> Vec<f32> {
            (0..len).map(|_| rng.random_range(-2.0f32..2.0)).collect()
        };
        let (x, w, r) = (
            draw(&mut rng, m * k),
            draw(&mut rng, k * n),
            draw(&mut rng, m * n),
        );
        let xv =
            Var::from_tensor(&Tensor::from_vec(x.clone(), (m, k), &Device::Cpu).unwrap()).unwrap();
        let wv =
            Var::from_tensor(&Tensor::from_vec(w.clone(), (k, n), &Device::Cpu).unwrap()).unwrap();
        let y = matmul(xv.as_tensor(), wv.as_tensor(), Precision::Bf16).unwrap();
        assert_eq!(y.dims(), &[m, n]);
        let what = format!("{m}x{k} by {k}x{n}");
        let (exact, magnitude) = reference(&x, &w, m, k, n);
        let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert_within_bf16(&got, &exact, &magnitude, k, &format!("y of {what}"));
        // sum(y * r): dL/dy = r, so dx = r w^T and dw = x^T r.
        let rt = Tensor::from_vec(r.clone(), (m, n), &Device::Cpu).unwrap();
        let grads = (y * rt).unwrap().sum_all().unwrap().backward().unwrap();
        let dx: Vec<f32> = grads
            .get(xv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let dw: Vec<f32> = grads
            .get(wv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let (dx_exact, dx_mag) = reference(&r, &transpose(&w, k, n), m, n, k);
        assert_within_bf16(&dx, &dx_exact, &dx_mag, n, &format!("dx of {what}"));
        let (dw_exact, dw_mag) = reference(&transpose(&x, m, k), &r, k, m, n);
        assert_within_bf16(&dw, &dw_exact, &dw_mag, m, &format!("dw of {what}"));
    }
}

#[test]
fn a_leading_batch_dimension_is_kept() {
    let x = Tensor::ones((2, 3, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::ones((4, 5), candle_core::DType::F32, &Device::Cpu).unwrap();
    for precision in [Precision::Fp32, Precision::Bf16] {
        let y = matmul(&x, &w, precision).unwrap();
        assert_eq!(y.dims(), &[2, 3, 5], "{precision:?}");
        let values: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        assert!(values.iter().all(|&v| v == 4.0), "{precision:?}");
    }
}

#[test]
fn without_a_bf16_product_or_bf16_instructions_a_bf16_run_is_the_float32_run() {
    let data = common::smoke_cheetah_data();
    let root = common::temp_dir("bf16-fallback");
    // AVX2: oneDNN has no bf16 product; AVX512_CORE: only an emulated one (or, on a CPU
    // without AVX-512, none either). Both must run, and record, float32.
    for isa in ["AVX2", "AVX512_CORE"] {
        let (fp32, fallback) = (
            root.join(format!("fp32-{isa}")),
            root.join(format!("bf16-{isa}")),
        );
        common::run_ok(
            std::process::Command::new(env!("CARGO_BIN_EXE_train"))
                .args(["--env", "cheetah-walk", "--profile", "smoke", "--data"])
                .arg(data)
                .arg("--out")
                .arg(&fp32)
                .args(["--precision", "fp32", "--threads", "2"])
                // bf16 needs the native instruction set, which honours oneDNN's own limit;
                // its float32 product picks its kernels by ISA too: the same for both.
                .args(["--set", "compute.isa=native"])
                .env("ONEDNN_MAX_CPU_ISA", isa),
        );
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_train"))
            .args(["--env", "cheetah-walk", "--profile", "smoke", "--data"])
            .arg(data)
            .arg("--out")
            .arg(&fallback)
            // Two threads, as many as the update's shards: no notice of idle threads.
            .args(["--precision", "bf16", "--threads", "2"])
            .args(["--set", "compute.isa=native"])
            .env("ONEDNN_MAX_CPU_ISA", isa)
            .env_remove(costa::nn::precision::EMULATE_BF16)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{isa}: {stderr}");
        let notices: Vec<&str> = stderr
            .lines()
            .filter(|l| l.starts_with("notice: "))
            .collect();
        assert_eq!(notices.len(), 1, "{isa}: one notice: {stderr}");
        assert!(
            notices[0].ends_with("; running in float32"),
            "{}",
            notices[0]
        );
        if isa == "AVX2" {
            assert!(
                notices[0].starts_with("notice: oneDNN has no bf16 matrix product"),
                "{}",
                notices[0]
            );
        }
        common::assert_same_files(
            &fp32,
            &fallback,
            &format!("bf16 under {isa} against float32"),
        );
        assert_eq!(
            std::fs::read_to_string(fp32.join("config.toml")).unwrap(),
            std::fs::read_to_string(fallback.join("config.toml")).unwrap(),
            "{isa}: the fallback run records float32"
        );
    }
}

#[test]
fn with_emulation_asked_for_a_bf16_run_keeps_bf16_on_the_emulated_product() {
    let data = common::smoke_cheetah_data();
    let root = common::temp_dir("bf16-emulated");
    let (run, fp32) = (root.join("run"), root.join("fp32"));
    let train = |out: &std::path::Path, precision: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_train"))
            .args(["--env", "cheetah-walk", "--profile", "smoke", "--data"])
            .arg(data)
            .arg("--out")
            .arg(out)
            .args(["--precision", precision, "--set", "compute.isa=native"])
            .env("ONEDNN_MAX_CPU_ISA", "AVX512_CORE")
            .env(costa::nn::precision::EMULATE_BF16, "1")
            .output()
            .unwrap()
    };
    let out = train(&run, "bf16");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    // oneDNN's emulated product on an AVX-512 CPU, the bf16 values widened onto sgemm on one
    // without (where oneDNN has no bf16 product at all).
    assert_eq!(
        stderr.matches("running bf16 numerics on").count(),
        1,
        "one notice says so: {stderr}"
    );
    assert!(!stderr.contains("running in float32"), "{stderr}");
    assert!(
        config.contains("precision = \"bf16\""),
        "the run records bf16: {config}"
    );
    // bf16's rounding moved the policy away from float32's.
    assert!(train(&fp32, "fp32").status.success());
    let policy =
        |dir: &std::path::Path| std::fs::read(dir.join("policy.latest.safetensors")).unwrap();
    assert_ne!(policy(&run), policy(&fp32), "the bf16 run trained in bf16");
}

#[test]
fn the_fused_layer_equals_the_product_then_bias_and_activation() {
    use costa::nn::precision::{dense, Fused};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    // bf16: the same rounded inputs, so equal up to float32 noise; float32: oneDNN's sgemm
    // against candle's gemm, which sum the products in other orders.
    let precisions = [(Precision::Fp32, 1e-5), (Precision::Bf16, 1e-6)];
    for (m, k, n) in [(1, 53, 37), (513, 21, 64), (64, 256, 1)] {
        for (activation, (precision, tolerance)) in [Fused::Identity, Fused::Relu, Fused::Tanh]
            .into_iter()
            .flat_map(|a| precisions.iter().map(move |&p| (a, p)))
        {
            let mut var = |dims: &[usize]| {
                let len = dims.iter().product();
                let v: Vec<f32> = (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                Var::from_tensor(&Tensor::from_vec(v, dims, &Device::Cpu).unwrap()).unwrap()
            };
            let (x, w, b, r) = (var(&[m, k]), var(&[k, n]), var(&[n]), var(&[m, n]));
            let (xt, wt, bt) = (x.as_tensor(), w.as_tensor(), b.as_tensor());
            let fused = dense(xt, wt, bt, activation, precision).unwrap();
            let pre = matmul(xt, wt, precision).unwrap();
            let plain = match activation {
                Fused::Identity => costa::nn::ops::bias_add(&pre, bt).unwrap(),
                Fused::Relu => costa::nn::ops::bias_relu(&pre, bt).unwrap(),
                Fused::Tanh => {
                    costa::nn::ops::tanh(&costa::nn::ops::bias_add(&pre, bt).unwrap()).unwrap()
                }
            };
            let what = format!("{precision:?} {activation:?} {m}x{k} by {k}x{n}");
            let values = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
            let close = |a: &[f32], b: &[f32], what: &str| {
                assert_eq!(a.len(), b.len());
                for (x, y) in a.iter().zip(b) {
                    assert!(
                        (x - y).abs() <= tolerance * (1.0 + y.abs()),
                        "{what}: {x} against {y}"
                    );
                }
            };
            close(&values(&fused), &values(&plain), &format!("y of {what}"));
            let grads = |y: &Tensor| {
                let g = (y * r.as_tensor())
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                [xt, wt, bt].map(|t| values(g.get(t).expect("a gradient")))
            };
            let (gf, gp) = (grads(&fused), grads(&plain));
            for ((a, b), name) in gf.iter().zip(&gp).zip(["dx", "dw", "db"]) {
                close(a, b, &format!("{name} of {what}"));
            }
        }
    }
}

/// A small CPQ learner ([`common::small_learner`]) with every network in `precision`.
fn learner_in(
    precision: Precision,
) -> (costa::algo::cpq::CpqLearner, costa::algo::cvae::OodDetector) {
    let (mut learner, cvae) = common::small_learner(21);
    learner.actor.net.precision = precision;
    for net in learner.critics.iter_mut().chain(learner.targets.iter_mut()) {
        net.precision = precision;
    }
    (learner, cvae)
}

#[test]
fn bf16_learns_as_float32_does_on_a_fixed_batch() {
    use costa::algo::cpq::CpqBatch;
    const UPDATES: usize = 100;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
    let n = 128;
    let mut m = |cols: usize| {
        let v: Vec<f32> = (0..n * cols)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        Tensor::from_vec(v, (n, cols), &Device::Cpu).unwrap()
    };
    let flags = |t: Tensor, p: f64| {
        t.ge(1.0 - 2.0 * p)
            .unwrap()
            .to_dtype(candle_core::DType::F32)
            .unwrap()
    };
    let dones = flags(m(1), 0.05);
    let batch = CpqBatch {
        x: m(5),
        x_next: m(5),
        obs: m(3),
        actions: m(2),
        rewards: m(1),
        costs: flags(m(1), 0.2),
        dones: dones.clone(),
        episode_ends: dones,
        z: None,
    };
    let losses = |precision: Precision| -> Vec<[f64; 3]> {
        let (mut learner, cvae) = learner_in(precision);
        let mut noise = costa::rng::derived_rng(4, 0, 0);
        (0..UPDATES)
            .map(|_| {
                let m = learner.update(&batch, &cvae, &mut noise).unwrap();
                [m.actor_loss, m.reward_critic_loss, m.cost_critic_loss]
            })
            .collect()
    };
    let (fp32, bf16) = (losses(Precision::Fp32), losses(Precision::Bf16));
    assert_eq!(
        bf16,
        losses(Precision::Bf16),
        "bf16 training is deterministic"
    );
    assert_ne!(fp32, bf16, "the bf16 run rounds");
    for (j, name) in ["actor", "reward critics", "cost critic"]
        .iter()
        .enumerate()
    {
        let scale = fp32[0][j].abs();
        let worst = fp32
            .iter()
            .zip(&bf16)
            .map(|(a, b)| (a[j] - b[j]).abs())
            .fold(0.0, f64::max);
        assert!(
            worst <= 0.05 * scale,
            "{name}: bf16 departs from fp32 by {worst} (first loss {scale})"
        );
    }
    // Both learn: the cost critic's loss on the batch it fits falls by a fifth or more (the
    // reward critics' CQL term keeps theirs nearly flat this early).
    for run in [&fp32, &bf16] {
        let (first, last) = (run[0][2], run[UPDATES - 1][2]);
        assert!(last < 0.8 * first, "cost critic: {first} -> {last}");
    }
}

/// `len` values of a fixed pattern in [-0.5, 0.5), shifted by `seed`.
fn values(len: usize, seed: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7919 + seed) % 1000) as f32 * 1e-3 - 0.5)
        .collect()
}

#[test]
fn a_staggered_product_sits_16_bytes_past_32_and_equals_the_plain_one() {
    use costa::nn::dnnl::{sgemm, sgemm_staggered, Staggered};
    let (m, k, n) = (37, 19, 23);
    let (a, b) = (values(m * k, 1), values(n * k, 2));
    let placed = |s: &Staggered| s.as_ptr() as usize % 32;
    // The dX product a b^T, as the backward pass forms a hidden layer's gradient.
    let plain = sgemm((false, true), (m, n, k), &a, &b, 1).unwrap();
    let staggered = sgemm_staggered((false, true), (m, n, k), &a, &b, 1).unwrap();
    assert_eq!(placed(&staggered), 16);
    assert_eq!(staggered.len(), m * n);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&plain), bits(&staggered));
    // A weight gradient reading it: the same bits as from the plain copy.
    let x = values(m * 11, 3);
    assert_eq!(
        bits(&sgemm((true, false), (11, n, m), &x, &plain, 1).unwrap()),
        bits(&sgemm((true, false), (11, n, m), &x, &staggered, 1).unwrap())
    );
    for len in [0, 1, 5, 1000] {
        let copy = Staggered::copy_of(&values(len, 4));
        assert_eq!(placed(&copy), 16);
        assert_eq!(&copy[..], &values(len, 4)[..]);
    }
    let empty = sgemm_staggered((false, false), (0, 4, 3), &[], &values(12, 5), 1).unwrap();
    assert!(empty.is_empty());
}

#[test]
fn the_matmul_primitive_forms_our_products_and_has_bf16_only_where_onednn_has_it() {
    use costa::nn::dnnl::matmul::{Matmul, MatmulShape};
    use costa::nn::dnnl::{bf16_support, bias_activation, bias_activation_bits, gemm_bf16, sgemm};
    use costa::nn::precision::Fused;
    let (m, k, n) = (37, 19, 23);
    let (a, b, bias) = (values(m * k, 1), values(k * n, 2), values(n, 3));
    // Every term is at most 0.25 in size: float32 sums of k of them in any order agree to
    // well within this, and bf16 outputs to one rounding (2^-8 of their size) beside it.
    let sum_error = 1e-5 * k as f32 * 0.25;
    let close = |ours: &[f32], theirs: &[f32], relative: f32, what: &str| {
        assert_eq!(ours.len(), theirs.len(), "{what}");
        for (x, y) in ours.iter().zip(theirs) {
            assert!(
                (x - y).abs() <= relative * x.abs() + sum_error,
                "{what}: {x} against {y}"
            );
        }
    };
    let shape = |trans, dims, bf16, bias_relu| MatmulShape {
        trans,
        dims,
        bf16,
        bias_relu,
        bf16_output: bf16 && bias_relu,
    };
    // The three products of a layer (forward, input gradient, weight gradient) and the fourth
    // transpose, each held as `sgemm` reads `trans`.
    for trans in [(false, false), (false, true), (true, false), (true, true)] {
        let matmul = Matmul::new(shape(trans, (m, n, k), false, false)).unwrap();
        let mut out = vec![0f32; m * n];
        matmul.run(&a, &b, &[], &mut out).unwrap();
        let ours = sgemm(trans, (m, n, k), &a, &b, 1).unwrap();
        close(&ours, &out, 0.0, &format!("float32 {trans:?}"));
    }
    let forward = Matmul::new(shape((false, false), (m, n, k), false, true)).unwrap();
    let mut out = vec![0f32; m * n];
    forward.run(&a, &b, &bias, &mut out).unwrap();
    let mut ours = sgemm((false, false), (m, n, k), &a, &b, 1).unwrap();
    bias_activation(Fused::Relu, &mut ours, &bias);
    assert!(
        ours.contains(&0.0) && ours.iter().any(|&v| v > 0.0),
        "ReLU both cuts and passes"
    );
    close(&ours, &out, 0.0, "float32 with bias and ReLU");
    // bf16: where oneDNN has a bf16 product, the primitive too, within one rounding of ours;
    // elsewhere both are unimplemented (status 3).
    let bf16 = Matmul::new(shape((false, false), (m, n, k), true, true));
    match bf16_support() {
        Ok(()) => {
            let (ab, bb) = (to_bf16_bits(&a), to_bf16_bits(&b));
            let mut out = vec![0u16; m * n];
            bf16.unwrap().run(&ab, &bb, &bias, &mut out).unwrap();
            let product = gemm_bf16((false, false), (m, n, k), &ab, &bb, 1).unwrap();
            let mut bits = vec![0u16; m * n];
            bias_activation_bits(Fused::Relu, &product, &bias, &mut bits);
            let widen = |v: &[u16]| v.iter().map(|&b| bf16_value(b)).collect::<Vec<_>>();
            close(
                &widen(&bits),
                &widen(&out),
                2f32.powi(-8),
                "bf16 with bias and ReLU",
            );
            let gradient = Matmul::new(shape((true, false), (m, n, k), true, false)).unwrap();
            let mut out = vec![0f32; m * n];
            let ab = to_bf16_bits(&values(k * m, 4));
            gradient.run(&ab, &bb, &[], &mut out).unwrap();
            let ours = gemm_bf16((true, false), (m, n, k), &ab, &bb, 1).unwrap();
            close(&ours, &out, 0.0, "bf16 weight gradient");
        }
        Err(status) => {
            assert_eq!(status.0, 3, "oneDNN's bf16 product is unimplemented here");
            assert_eq!(bf16.err(), Some(status), "and so is the bf16 primitive");
        }
    }
}
