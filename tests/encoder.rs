//! The context encoder of SPEC section 6: attention pooling and the Eq. 4 / Eq. 5 losses.

use candle_core::{Device, Tensor};
use costa::algo::cpo::derived_rng;
use costa::algo::encoder::*;
use costa::data::Transitions;
use rand::seq::SliceRandom;

fn context_tensor(rows: &[f32], b: usize, n: usize, width: usize) -> Tensor {
    Tensor::from_slice(rows, (b, n, width), &Device::Cpu).unwrap()
}

#[test]
fn attention_pooling_is_permutation_invariant_and_weights_sum_to_one() {
    let mut rng = derived_rng(5, 0, 0);
    let width = transition_width(3, 2);
    let encoder = AttentionEncoder::new(width, &[16, 8], 4, &mut rng).unwrap();
    let n = 12;
    let rows: Vec<f32> = (0..n * width)
        .map(|i| ((i * 37) % 11) as f32 / 5.0 - 1.0)
        .collect();
    let z = encoder.encode(&context_tensor(&rows, 1, n, width)).unwrap();
    assert_eq!(z.dims(), &[1, 4]);
    let weights: Vec<Vec<f32>> = encoder
        .attention(&context_tensor(&rows, 1, n, width))
        .unwrap()
        .to_vec2()
        .unwrap();
    let total: f32 = weights[0].iter().sum();
    assert!(
        (total - 1.0).abs() < 1e-6 && weights[0].iter().all(|w| *w > 0.0),
        "{weights:?}"
    );
    // Shuffle the transitions.
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let shuffled: Vec<f32> = order
        .iter()
        .flat_map(|&r| rows[r * width..(r + 1) * width].to_vec())
        .collect();
    let z2 = encoder
        .encode(&context_tensor(&shuffled, 1, n, width))
        .unwrap();
    let (a, b): (Vec<f32>, Vec<f32>) = (
        z.flatten_all().unwrap().to_vec1().unwrap(),
        z2.flatten_all().unwrap().to_vec1().unwrap(),
    );
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
    }
    // A batch of two contexts encodes each on its own.
    let both: Vec<f32> = rows.iter().chain(&shuffled).copied().collect();
    let zb: Vec<Vec<f32>> = encoder
        .encode(&context_tensor(&both, 2, n, width))
        .unwrap()
        .to_vec2()
        .unwrap();
    for (x, y) in zb[1].iter().zip(&a) {
        assert!((x - y).abs() < 1e-5);
    }
}

#[test]
fn dml_loss_by_hand() {
    // z0 = (0, 0), z1 = (3, 4) (same task), z2 = (1, 0) (another task).
    let z = Tensor::new(&[[0.0f32, 0.0], [3.0, 4.0], [1.0, 0.0]], &Device::Cpu).unwrap();
    let loss: f32 = dml_loss(&z, &[0, 0, 1], 1.0, 2.0, 0.1)
        .unwrap()
        .to_scalar()
        .unwrap();
    // Pairs: (0,1) same: 25; (0,2) different: 1 / (1 + 0.1); (1,2) different: 1 / (20 + 0.1).
    let want = (25.0 + 1.0 / 1.1 + 1.0 / 20.1) / 3.0;
    assert!((loss as f64 - want).abs() < 1e-5, "{loss} vs {want}");
    // lambda1 scales only the repulsive terms.
    let loss2: f32 = dml_loss(&z, &[0, 0, 1], 2.0, 2.0, 0.1)
        .unwrap()
        .to_scalar()
        .unwrap();
    let want2 = (25.0 + 2.0 / 1.1 + 2.0 / 20.1) / 3.0;
    assert!((loss2 as f64 - want2).abs() < 1e-5);
}

#[test]
fn cc_loss_by_hand() {
    let z = Tensor::new(&[[1.0f32, 1.0]], &Device::Cpu).unwrap();
    let pos = Tensor::new(&[[1.0f32, 2.0]], &Device::Cpu).unwrap();
    let neg = Tensor::new(&[[4.0f32, 5.0]], &Device::Cpu).unwrap();
    let loss: f32 = cc_loss(&z, &pos, &neg, 1.0, 2.0, 0.1)
        .unwrap()
        .to_scalar()
        .unwrap();
    let want = 1.0 + 1.0 / (25.0 + 0.1);
    assert!((loss as f64 - want).abs() < 1e-6, "{loss} vs {want}");
}

#[test]
fn contexts_are_iid_rows_of_s_a_c_next_s() {
    let mut t = Transitions::new(2, 1);
    for i in 0..5 {
        let f = i as f32;
        t.push(
            &[f, f + 0.5],
            &[-f],
            10.0 + f,
            (i % 2) as f32,
            &[f + 1.0, f + 1.5],
            false,
            i == 4,
        );
    }
    let mut rng = derived_rng(1, 0, 0);
    let rows = sample_context(&t, 300, &mut rng);
    let width = transition_width(2, 1);
    assert_eq!(width, 6);
    assert_eq!(rows.len(), 300 * width);
    let mut seen = [0usize; 5];
    for row in rows.chunks(width) {
        let i = row[0] as usize;
        assert_eq!(
            row,
            &[
                i as f32,
                i as f32 + 0.5,
                -(i as f32),
                (i % 2) as f32,
                i as f32 + 1.0,
                i as f32 + 1.5
            ]
        );
        seen[i] += 1;
    }
    assert!(
        seen.iter().all(|&c| c > 30),
        "drawn with replacement from all rows: {seen:?}"
    );
}
