//! The kept float32 buffers that a network's large layer outputs and gradients reuse (its own
//! test binary: the buffers are the process's, and no other test may take or give them).

use candle_core::{DType, Device, Tensor, Var};
use costa::nn::buffers::{give, kept_values, take, Pooled, KEPT_AT_MOST, SMALLEST};
use costa::nn::{Activation, Mlp};
use rand_chacha::rand_core::SeedableRng;
use std::sync::Mutex;

/// Held by each test: the kept buffers are shared, and each test counts them.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

#[test]
fn a_given_buffer_comes_back_only_for_a_size_it_fits_and_what_is_kept_is_bounded() {
    let _alone = ONE_AT_A_TIME.lock().unwrap();
    // The other test may have left buffers of its own sizes, which none of these fit.
    let start = kept_values();
    let capacity = SMALLEST + 1000;
    let mut buffer = Vec::<f32>::with_capacity(capacity);
    buffer.extend([1.0, 2.0, 3.0]);
    let address = buffer.as_ptr();
    give(buffer);
    assert_eq!(kept_values(), start + capacity);

    // Asked for much less than it holds, or for more: another buffer.
    let smaller = take(capacity / 2);
    assert_ne!(smaller.as_ptr(), address);
    let larger = take(capacity + 1);
    assert_ne!(larger.as_ptr(), address);
    assert!(larger.capacity() > capacity);
    assert_eq!(kept_values(), start + capacity);

    // Asked for a little less than it holds (within an eighth): it, emptied.
    let again = take(capacity - 100);
    assert_eq!(again.as_ptr(), address);
    assert!(again.is_empty() && again.capacity() >= capacity);
    assert_eq!(kept_values(), start);

    // A dropped `Pooled` is given back; one turned into a plain vector is not.
    drop(Pooled::from(again));
    assert_eq!(kept_values(), start + capacity);
    let plain = Pooled::from(take(capacity)).into_vec();
    assert_eq!(plain.as_ptr(), address);
    assert_eq!(kept_values(), start);
    drop(plain);
    assert_eq!(kept_values(), start);

    // Small buffers are the allocator's.
    give(Vec::with_capacity(SMALLEST - 1));
    assert_eq!(kept_values(), start);

    // Past the bound, the oldest go: (untouched capacity costs no memory.)
    let each = KEPT_AT_MOST / 3;
    let first = Vec::<f32>::with_capacity(each);
    let first_address = first.as_ptr();
    give(first);
    for _ in 0..3 {
        give(Vec::with_capacity(each));
    }
    assert!(kept_values() <= KEPT_AT_MOST && kept_values() >= 3 * each);
    let taken = take(each);
    assert_ne!(taken.as_ptr(), first_address);
}

#[test]
fn a_network_pass_gives_its_buffers_back_and_reusing_them_changes_no_bit() {
    let _alone = ONE_AT_A_TIME.lock().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let net = Mlp::new(&[12, 256, 256, 1], Activation::Relu, &mut rng, DType::F32).unwrap();
    // 2000 rows: each hidden layer's (2000, 256) output is above the smallest kept size.
    let rows = 2000;
    let values: Vec<f32> = (0..rows * 12)
        .map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0)
        .collect();
    let x = Var::from_tensor(&Tensor::from_vec(values, (rows, 12), &Device::Cpu).unwrap()).unwrap();
    let pass = || {
        let (out, weight_grads) = net.forward_whole(x.as_tensor(), true).unwrap();
        let mut grads = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        weight_grads.add_into(&net.vars(), &mut grads).unwrap();
        let bits: Vec<Vec<u32>> = vec![out.flatten_all().unwrap().to_vec1::<f32>().unwrap()]
            .into_iter()
            .chain(net.vars().iter().chain([&x]).map(|v| {
                grads
                    .get(v)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
            }))
            .map(|v| v.iter().map(|f| f.to_bits()).collect())
            .collect();
        bits
    };
    let before = kept_values();
    let first = pass();
    let kept = kept_values();
    assert!(
        kept >= before + 2 * rows * 256,
        "kept {kept} values after the pass, {before} before"
    );
    // The second pass takes the first's buffers (what is kept does not grow) and gives
    // the same bits.
    assert_eq!(pass(), first);
    assert_eq!(kept_values(), kept);
}
