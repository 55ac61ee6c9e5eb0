//! The fused kernels of `nn::ops` against candle's own operations and libm.

use candle_core::{DType, Device, Tensor, Var};
use costa::nn::ops;

#[test]
fn rational_tanh_is_within_4e7_of_libm() {
    let mut worst = 0f64;
    for i in -200_000..=200_000 {
        let x = i as f32 * 1e-4; // [-20, 20]
        let err = (ops::tanh_f32(x) as f64 - (x as f64).tanh()).abs();
        worst = worst.max(err);
    }
    eprintln!("max |tanh_f32 - tanh| on [-20, 20]: {worst:e}");
    assert!(worst < 4e-7, "{worst}");
    assert_eq!(ops::tanh_f32(0.0), 0.0);
    assert_eq!(ops::tanh_f32(30.0), ops::tanh_f32(8.0));
}

#[test]
fn fast_tanh_gradient_is_one_minus_tanh_squared() {
    let x =
        Var::from_tensor(&Tensor::new(&[-1.5f64, 0.0, 0.3, 2.0], &Device::Cpu).unwrap()).unwrap();
    let grads = ops::tanh(x.as_tensor())
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g: Vec<f64> = grads.get(x.as_tensor()).unwrap().to_vec1().unwrap();
    for (gi, xi) in g.iter().zip([-1.5f64, 0.0, 0.3, 2.0]) {
        assert!((gi - (1.0 - xi.tanh().powi(2))).abs() < 1e-12);
    }
}

/// Forward values and gradients of `loss(op(x, b))` with the fused op and with candle's
/// broadcast add (+ relu), for a weighted sum as the loss so every gradient entry differs.
fn compare(relu: bool) {
    let (rows, cols) = (7, 5);
    let xv: Vec<f64> = (0..rows * cols)
        .map(|i| ((i * 37 % 23) as f64 - 11.0) / 7.0)
        .collect();
    // No pre-activation is exactly 0, where the two ReLU subgradients (0 here, as in PyTorch;
    // 1 in candle) differ.
    let bv: Vec<f64> = (0..cols).map(|i| (i as f64 - 2.0) / 3.0 + 0.05).collect();
    let weights = Tensor::from_vec(
        (0..rows * cols)
            .map(|i| 1.0 + i as f64 / 10.0)
            .collect::<Vec<_>>(),
        (rows, cols),
        &Device::Cpu,
    )
    .unwrap();
    let run = |fused: bool| -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let x =
            Var::from_tensor(&Tensor::from_vec(xv.clone(), (rows, cols), &Device::Cpu).unwrap())
                .unwrap();
        let b =
            Var::from_tensor(&Tensor::from_vec(bv.clone(), cols, &Device::Cpu).unwrap()).unwrap();
        let y = match (fused, relu) {
            (true, true) => ops::bias_relu(x.as_tensor(), b.as_tensor()).unwrap(),
            (true, false) => ops::bias_add(x.as_tensor(), b.as_tensor()).unwrap(),
            (false, true) => x
                .as_tensor()
                .broadcast_add(b.as_tensor())
                .unwrap()
                .relu()
                .unwrap(),
            (false, false) => x.as_tensor().broadcast_add(b.as_tensor()).unwrap(),
        };
        let grads = (&y * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        (
            y.flatten_all().unwrap().to_vec1().unwrap(),
            grads
                .get(x.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap(),
            grads.get(b.as_tensor()).unwrap().to_vec1().unwrap(),
        )
    };
    let (fused, reference) = (run(true), run(false));
    assert_eq!(fused.0, reference.0, "values");
    assert_eq!(fused.1, reference.1, "input gradient");
    for (f, r) in fused.2.iter().zip(&reference.2) {
        assert!((f - r).abs() < 1e-12, "bias gradient {f} vs {r}");
    }
    if relu {
        assert!(fused.0.contains(&0.0) && fused.0.iter().any(|&v| v > 0.0));
    }
}

#[test]
fn fused_bias_add_matches_broadcast_add_forward_and_backward() {
    compare(false);
}

#[test]
fn fused_bias_relu_matches_broadcast_add_and_relu_forward_and_backward() {
    compare(true);
}

#[test]
fn bias_ops_reject_a_bias_of_the_wrong_width() {
    let x = Tensor::zeros((3, 4), DType::F32, &Device::Cpu).unwrap();
    let b = Tensor::zeros(5, DType::F32, &Device::Cpu).unwrap();
    let err = ops::bias_add(&x, &b).unwrap_err().to_string();
    assert!(err.contains("bias must be (4)"), "{err}");
}

/// The whole-network node against the layer-by-layer graph: the same output and the same
/// gradients for input, weights and biases, exactly (the same products in the same order),
/// for ReLU and tanh, float32 and bf16, odd widths, a frozen pass. Except bf16 tanh's
/// gradients: the node keeps a hidden layer's output as the bf16 bits the next product takes,
/// so tanh's slope `1 - y^2` comes from the rounded output, within 2^-7 of the exact one.
#[test]
fn the_whole_mlp_node_equals_the_layer_by_layer_graph() {
    use costa::nn::{Activation, Mlp, Precision};
    use rand::Rng;
    use rand_chacha::rand_core::SeedableRng;
    let bf16 = Precision::Bf16;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for (activation, precision, sizes, rows) in [
        (Activation::Relu, Precision::Fp32, vec![53, 64, 37, 1], 300),
        (Activation::Tanh, Precision::Fp32, vec![21, 32, 32, 5], 1),
        (Activation::Relu, bf16, vec![43, 64, 64, 1], 517),
        (Activation::Tanh, bf16, vec![29, 16, 1], 64),
        // CPO's value net at Ant sizes, one epoch's states.
        (
            Activation::Tanh,
            Precision::Fp32,
            vec![29, 256, 256, 1],
            6000,
        ),
    ] {
        let mut net = Mlp::new(&sizes, activation, &mut rng, DType::F32).unwrap();
        net.precision = precision;
        let what = format!("{activation:?} {precision:?} {sizes:?} x{rows}");
        let values: Vec<f32> = (0..rows * sizes[0])
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let x =
            Var::from_tensor(&Tensor::from_vec(values, (rows, sizes[0]), &Device::Cpu).unwrap())
                .unwrap();
        let out = sizes[sizes.len() - 1];
        let r: Vec<f32> = (0..rows * out)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        let r = Tensor::from_vec(r, (rows, out), &Device::Cpu).unwrap();
        let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        for train in [true, false] {
            let plain = match train {
                true => net.forward(x.as_tensor()).unwrap(),
                false => net.forward_frozen(x.as_tensor()).unwrap(),
            };
            let (whole, weight_grads) = net.forward_whole(x.as_tensor(), train).unwrap();
            assert_eq!(flat(&plain), flat(&whole), "{what}: outputs");
            let plain_grads = (&plain * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let mut whole_grads = (&whole * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            weight_grads
                .add_into(&net.vars(), &mut whole_grads)
                .unwrap();
            let rounded_slope = precision == Precision::Bf16 && activation == Activation::Tanh;
            let same = |whole: Vec<f32>, plain: Vec<f32>, what: &str| {
                if !rounded_slope {
                    return assert_eq!(plain, whole, "{what}");
                }
                let scale = plain.iter().fold(0f32, |m, v| m.max(v.abs()));
                for (w, p) in whole.iter().zip(&plain) {
                    assert!((w - p).abs() <= scale / 128.0, "{what}: {w} against {p}");
                }
            };
            same(
                flat(whole_grads.get(&x).unwrap()),
                flat(plain_grads.get(&x).unwrap()),
                &format!("{what}: input gradient (train {train})"),
            );
            for (i, var) in net.vars().iter().enumerate() {
                match train {
                    true => same(
                        flat(whole_grads.get(var).expect("a weight gradient")),
                        flat(plain_grads.get(var).unwrap()),
                        &format!("{what}: gradient of var {i}"),
                    ),
                    false => assert!(whole_grads.get(var).is_none(), "{what}: frozen var {i}"),
                }
            }
        }
    }
}

/// Rows that share their states against the same rows written out: the output and the
/// gradients of states, weights and biases equal up to float rounding (the first layer's state
/// part is summed once per state), for ReLU and tanh, blocks of 1 and several rows per state
/// and of counts per state (some none, or none at all), float32 and bf16, and a frozen pass;
/// moving actions and blocks of other lengths are refused.
#[test]
fn rows_sharing_their_states_give_the_written_out_rows_values_and_gradients() {
    use costa::nn::whole::StateRows;
    use costa::nn::{Activation, Mlp, Precision};
    use rand::Rng;
    use rand_chacha::rand_core::SeedableRng;
    let bf16 = Precision::Bf16;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut random = |rows: usize, cols: usize| {
        let v: Vec<f32> = (0..rows * cols)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect();
        Tensor::from_vec(v, (rows, cols), &Device::Cpu).unwrap()
    };
    // Per block, its rows per state: k each, or counts per state (a subset, such as the
    // flagged OOD samples: some states none, or no rows at all).
    enum Block {
        Each(usize),
        Counts(Vec<usize>),
    }
    use Block::{Counts, Each};
    let some = |n: usize| Counts((0..n).map(|s| (s * 7 + 3) % 4).collect());
    // (activation, precision, tolerance, states, state width, action width, blocks)
    let cases = [
        (
            Activation::Relu,
            Precision::Fp32,
            2e-5,
            37,
            29,
            8,
            vec![Each(1), Each(10), Each(10), Each(10)],
        ),
        (
            Activation::Relu,
            Precision::Fp32,
            2e-5,
            37,
            29,
            8,
            vec![Each(1), some(37)],
        ),
        (
            Activation::Relu,
            Precision::Fp32,
            2e-5,
            6,
            5,
            2,
            vec![Each(1), Counts(vec![0; 6])],
        ),
        (
            Activation::Tanh,
            Precision::Fp32,
            2e-5,
            5,
            3,
            2,
            vec![Each(4), Each(1)],
        ),
        (
            Activation::Relu,
            bf16,
            3e-2,
            64,
            21,
            6,
            vec![Each(1), Each(4), some(64)],
        ),
    ];
    for (activation, precision, tolerance, n, width, act, spec) in cases {
        let mut net = Mlp::new(
            &[width + act, 32, 16, 1],
            activation,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(n as u64),
            DType::F32,
        )
        .unwrap();
        net.precision = precision;
        let states = Var::from_tensor(&random(n, width)).unwrap();
        let counts: Vec<Vec<usize>> = spec
            .iter()
            .map(|b| match b {
                Each(k) => vec![*k; n],
                Counts(c) => c.clone(),
            })
            .collect();
        let actions: Vec<Tensor> = counts.iter().map(|c| random(c.iter().sum(), act)).collect();
        let blocks: Vec<(&Tensor, StateRows)> = actions
            .iter()
            .zip(&spec)
            .map(|(a, b)| match b {
                Each(k) => (a, StateRows::Each(*k)),
                Counts(c) => (a, StateRows::Counts(c)),
            })
            .collect();
        // Each block's rows written out: state s's row counts[s] times, then its actions.
        let written_out = Tensor::cat(
            &actions
                .iter()
                .zip(&counts)
                .map(|(a, c)| {
                    let index: Vec<u32> = (0..n as u32)
                        .flat_map(|s| std::iter::repeat_n(s, c[s as usize]))
                        .collect();
                    let index = Tensor::new(index.as_slice(), &Device::Cpu).unwrap();
                    let s = states.as_tensor().index_select(&index, 0).unwrap();
                    Tensor::cat(&[&s, a], 1).unwrap()
                })
                .collect::<Vec<_>>(),
            0,
        )
        .unwrap();
        let rows = written_out.dim(0).unwrap();
        let r = random(rows, 1);
        let what = format!("{activation:?} {precision:?} {n} states, rows per state {counts:?}");
        let flat = |t: &Tensor| -> Vec<f32> { t.flatten_all().unwrap().to_vec1().unwrap() };
        let close = |a: &[f32], b: &[f32], what: &str| {
            assert_eq!(a.len(), b.len(), "{what}");
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            for (x, y) in a.iter().zip(b) {
                assert!(
                    (x - y).abs() <= tolerance * (1.0 + scale),
                    "{what}: {x} against {y}"
                );
            }
        };
        for train in [true, false] {
            let run = |out: (Tensor, costa::nn::whole::WeightGrads)| {
                let mut grads = (&out.0 * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                out.1.add_into(&net.vars(), &mut grads).unwrap();
                (flat(&out.0), grads)
            };
            let (plain, plain_grads) = run(net.forward_whole(&written_out, train).unwrap());
            let (shared, shared_grads) = run(net
                .forward_whole_shared(states.as_tensor(), &blocks, train)
                .unwrap());
            assert_ne!(plain, vec![0.0; rows], "{what}: a real output");
            close(&shared, &plain, &format!("{what}: outputs"));
            close(
                &flat(shared_grads.get(&states).expect("a state gradient")),
                &flat(plain_grads.get(&states).unwrap()),
                &format!("{what}: state gradient (train {train})"),
            );
            for (i, var) in net.vars().iter().enumerate() {
                match train {
                    true => close(
                        &flat(shared_grads.get(var).expect("a weight gradient")),
                        &flat(plain_grads.get(var).unwrap()),
                        &format!("{what}: gradient of var {i}"),
                    ),
                    false => assert!(shared_grads.get(var).is_none(), "{what}: frozen var {i}"),
                }
            }
        }
    }
    let net = Mlp::new(
        &[5, 8, 1],
        Activation::Relu,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        DType::F32,
    )
    .unwrap();
    let states = random(2, 3);
    let moving = Var::from_tensor(&random(4, 2)).unwrap();
    let err = net
        .forward_whole_shared(&states, &[(moving.as_tensor(), StateRows::Each(2))], true)
        .err()
        .expect("moving actions are refused")
        .to_string();
    assert!(err.contains("must be constants"), "{err}");
    let err = net
        .forward_whole_shared(&states, &[(&random(3, 2), StateRows::Each(2))], true)
        .err()
        .expect("a block of the wrong length is refused")
        .to_string();
    assert!(err.contains("3 actions for 4 rows of 2 states"), "{err}");
    let err = net
        .forward_whole_shared(
            &states,
            &[(&random(3, 2), StateRows::Counts(&[1, 1]))],
            true,
        )
        .err()
        .expect("counts of other rows are refused")
        .to_string();
    assert!(err.contains("3 actions for 2 rows of 2 states"), "{err}");
    let err = net
        .forward_whole_shared(&states, &[(&random(3, 2), StateRows::Counts(&[3]))], true)
        .err()
        .expect("counts for other states are refused")
        .to_string();
    assert!(err.contains("1 row counts for 2 states"), "{err}");
}

/// Eq. 3's pooling as candle's graph: x (groups n, d + 1) -> (groups, d).
fn graph_attention_pool(x: &Tensor, groups: usize) -> Tensor {
    let (rows, cols) = x.dims2().unwrap();
    let (n, d) = (rows / groups, cols - 1);
    let values = x.narrow(1, 0, d).unwrap().reshape((groups, n, d)).unwrap();
    let logits = x.narrow(1, d, 1).unwrap().reshape((groups, n)).unwrap();
    let weights = candle_nn::ops::softmax(&logits, 1)
        .unwrap()
        .unsqueeze(2)
        .unwrap();
    values.broadcast_mul(&weights).unwrap().sum(1).unwrap()
}

#[test]
fn fused_attention_pooling_matches_the_graph_and_its_boundary_cases() {
    let dev = &Device::Cpu;
    // 3 groups of 5 rows of 4 values and a logit; one logit of 80 (exp overflows without the
    // max shift) makes its group's weight one-hot.
    let (groups, n, d) = (3, 5, 4);
    let mut data: Vec<f32> = (0..groups * n * (d + 1))
        .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
        .collect();
    data[2 * n * (d + 1) + 2 * (d + 1) + d] = 80.0;
    let x = Var::from_tensor(&Tensor::from_vec(data, (groups * n, d + 1), dev).unwrap()).unwrap();
    // A weighting of the outputs, so that every output's gradient differs.
    let mix = Tensor::from_vec(
        (0..groups * d)
            .map(|i| 0.5 + i as f32 / 3.0)
            .collect::<Vec<_>>(),
        (groups, d),
        dev,
    )
    .unwrap();
    let run = |pool: &dyn Fn(&Tensor) -> Tensor| {
        let z = pool(x.as_tensor());
        let grads = (&z * &mix).unwrap().sum_all().unwrap().backward().unwrap();
        let g = grads.get(x.as_tensor()).unwrap().flatten_all().unwrap();
        (
            z.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            g.to_vec1::<f32>().unwrap(),
        )
    };
    let (fused, fused_grad) = run(&|x| ops::attention_pool(x, groups).unwrap());
    let (graph, graph_grad) = run(&|x| graph_attention_pool(x, groups));
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(a, b)| (a - b).abs() <= 1e-5);
    assert!(close(&fused, &graph), "{fused:?}\n{graph:?}");
    assert!(
        close(&fused_grad, &graph_grad),
        "{fused_grad:?}\n{graph_grad:?}"
    );
    // The one-hot group is its row's value, and only that row's values get gradient.
    let row = |r: usize| {
        x.as_tensor()
            .get(2 * n + r)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert_eq!(&fused[2 * d..], &row(2)[..d]);
    let group2 = &fused_grad[2 * n * (d + 1)..];
    for r in 0..n {
        let g = &group2[r * (d + 1)..(r + 1) * (d + 1)];
        if r == 2 {
            assert_eq!(&g[..d], &mix.get(2).unwrap().to_vec1::<f32>().unwrap()[..]);
        } else {
            assert!(g.iter().all(|v| v.abs() < 1e-12), "row {r}: {g:?}");
        }
    }

    // One row per group: the value itself, and no gradient for its logit.
    let single =
        Var::from_tensor(&Tensor::new(&[[1.0f32, -2.0, 7.0], [3.0, 4.0, -1.0]], dev).unwrap())
            .unwrap();
    let z = ops::attention_pool(single.as_tensor(), 2).unwrap();
    assert_eq!(z.to_vec2::<f32>().unwrap(), [[1.0, -2.0], [3.0, 4.0]]);
    let g = z.sum_all().unwrap().backward().unwrap();
    assert_eq!(
        g.get(single.as_tensor()).unwrap().to_vec2::<f32>().unwrap(),
        [[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]
    );
    // Equal logits: the mean.
    let equal = Tensor::new(&[[1.0f32, 0.5], [3.0, 0.5]], dev).unwrap();
    assert_eq!(
        ops::attention_pool(&equal, 1)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap(),
        [[2.0]]
    );
    // Rows that do not form the groups.
    let err = ops::attention_pool(&Tensor::zeros((7, 5), DType::F32, dev).unwrap(), 2)
        .unwrap_err()
        .to_string();
    assert!(err.contains("7 x 5 rows do not form 2 groups"), "{err}");
}
