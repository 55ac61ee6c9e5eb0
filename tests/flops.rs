//! The count of the products' floating-point operations that `bench cpq` reports per update
//! (its own test binary: the count is the process's, and no other test may add to it).

use candle_core::{DType, Device, Tensor, Var};
use costa::nn::dnnl::{product_flops, sgemm, sgemm_staggered};
use costa::nn::{Activation, Mlp};
use rand_chacha::rand_core::SeedableRng;

#[test]
fn every_product_counts_2_m_n_k_operations() {
    let start = product_flops();
    let counted = |since: u64| product_flops() - since;
    sgemm((false, false), (3, 5, 7), &[0.5; 21], &[0.25; 35], 1).unwrap();
    assert_eq!(counted(start), 2 * 3 * 5 * 7);
    let before = product_flops();
    sgemm_staggered((true, false), (4, 2, 6), &[1.0; 24], &[1.0; 12], 1).unwrap();
    assert_eq!(counted(before), 2 * 4 * 2 * 6);
    // An empty product forms nothing.
    let before = product_flops();
    sgemm((false, false), (3, 0, 7), &[0.5; 21], &[], 1).unwrap();
    assert_eq!(counted(before), 0);

    // A trained [4, 6, 5] network over 9 rows: forward, weight gradients, input gradients of
    // both layers (the input is a variable), each 2 x 9 x (4 x 6 + 6 x 5); the first layer's
    // input gradient is not formed for a constant input.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let net = Mlp::new(&[4, 6, 5], Activation::Relu, &mut rng, DType::F32).unwrap();
    let values: Vec<f32> = (0..36).map(|i| i as f32 / 36.0 - 0.4).collect();
    let x = Tensor::from_vec(values, (9, 4), &Device::Cpu).unwrap();
    let per_pass = 2 * 9 * (4 * 6 + 6 * 5);
    for (input, expected) in [
        (
            Var::from_tensor(&x).unwrap().as_tensor().clone(),
            3 * per_pass,
        ),
        (x.clone(), 3 * per_pass - 2 * 9 * 4 * 6),
    ] {
        let before = product_flops();
        let (out, weight_grads) = net.forward_whole(&input, true).unwrap();
        let mut grads = out.sum_all().unwrap().backward().unwrap();
        weight_grads.add_into(&net.vars(), &mut grads).unwrap();
        assert_eq!(counted(before), expected);
    }
}
