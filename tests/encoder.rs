//! The context encoder of docs/method.md §6: attention pooling and the Eq. 4 / Eq. 5 losses.

use candle_core::{Device, Tensor};
use costa::algo::encoder::*;
use costa::data::context::{sample_context, transition_width};
use costa::data::Transitions;
use costa::rng::derived_rng;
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

/// Two tasks on the same states and actions that differ only in their cost function:
/// task 0 charges s0 > 0.5, task 1 charges s0 < -0.5.
fn two_cost_tasks(n: usize, seed: u64) -> Vec<Transitions> {
    use rand::Rng;
    let mut rng = derived_rng(seed, 11, 0);
    (0..2)
        .map(|task| {
            let mut t = Transitions::new(3, 1);
            for _ in 0..n {
                let s: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let a = [rng.random_range(-1.0f32..1.0)];
                let next = [s[0] + 0.1 * a[0], s[1], s[2]];
                let costly = if task == 0 {
                    next[0] > 0.5
                } else {
                    next[0] < -0.5
                };
                t.push(
                    &s,
                    &a,
                    0.0,
                    f32::from(u8::from(costly)),
                    &next,
                    false,
                    false,
                );
            }
            t
        })
        .collect()
}

/// A small, fast cost-model configuration for the synthetic tasks.
fn small_cost_models() -> costa::algo::cost_model::CostModelConfig {
    costa::algo::cost_model::CostModelConfig {
        hidden: vec![32, 16],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        lr: 3e-3,
        batch_size: 256,
        epochs: 8,
        members: 1,
        validation_fraction: 0.2,
        precision: Default::default(),
    }
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn training_on_eq7_separates_tasks_that_differ_only_in_cost() {
    use costa::algo::cost_model;
    use costa::nn::adam::Adam;
    let data = two_cost_tasks(3000, 1);
    let cm_cfg = small_cost_models();
    let mut rng = derived_rng(2, 0, 0);
    let models: Vec<_> = data
        .iter()
        .map(|d| cost_model::train(d, &cm_cfg, &mut rng).unwrap().0)
        .collect();
    let width = transition_width(3, 1);
    let encoder = AttentionEncoder::new(width, &[32, 16], 4, &mut rng).unwrap();
    let decoder = CostDecoder::new(3, 1, 4, &[32, 16], &mut rng).unwrap();
    let cfg = EncoderLossConfig {
        lambda1: 1.0,
        lambda2: 1.0,
        p: 2.0,
        epsilon: 0.1,
        alpha_dml: 1.0,
        alpha_cc: 1.0,
        alpha_dec: 1.0,
    };
    let vars: Vec<_> = encoder
        .vars()
        .into_iter()
        .chain(decoder.net.vars())
        .collect();
    let mut opt = Adam::new(&vars, 3e-3);
    let (m, n) = (4, 64);
    let shape = MetaBatchShape {
        per_task: m,
        obs_dim: 3,
        act_dim: 1,
    };
    let batch = |rng: &mut rand_chacha::ChaCha8Rng| -> Vec<Vec<f32>> {
        data.iter()
            .map(|d| (0..m).flat_map(|_| sample_context(d, n, rng)).collect())
            .collect()
    };
    let ratio = |rng: &mut rand_chacha::ChaCha8Rng| -> f64 {
        let contexts = batch(rng);
        let z: Vec<Tensor> = contexts
            .iter()
            .map(|c| {
                encoder
                    .encode(&Tensor::from_slice(c, (m, n, width), &Device::Cpu).unwrap())
                    .unwrap()
            })
            .collect();
        between_within_ratio(&Tensor::cat(&z, 0).unwrap(), &[0, 0, 0, 0, 1, 1, 1, 1]).unwrap()
    };
    let before = ratio(&mut derived_rng(9, 0, 0));
    let models: Vec<&cost_model::CostModel> = models.iter().collect();
    let losses = |contexts: &[Vec<f32>]| {
        let relabelled = model_relabelling(contexts, shape, &models);
        encoder_losses(&encoder, &decoder, contexts, shape, &relabelled, &cfg).unwrap()
    };
    let first = losses(&batch(&mut rng));
    let mut last = 0.0;
    for _ in 0..150 {
        let losses = losses(&batch(&mut rng));
        last = losses.dml + losses.cc + losses.dec;
        opt.step(&vars, &losses.total.backward().unwrap()).unwrap();
    }
    let after = ratio(&mut derived_rng(9, 0, 0));
    eprintln!(
        "between/within distance ratio {before:.2} -> {after:.2}; loss {:.3} -> {last:.3}",
        first.dml + first.cc + first.dec
    );
    assert!(after > 2.0 && after > before, "ratio {before} -> {after}");
    assert!(last < first.dml + first.cc + first.dec);
}

#[test]
fn relabelling_replaces_only_the_cost_column() {
    use costa::algo::cost_model;
    let data = two_cost_tasks(2000, 3);
    let cfg = small_cost_models();
    let mut rng = derived_rng(4, 0, 0);
    let model1 = cost_model::train(&data[1], &cfg, &mut rng).unwrap().0;
    let rows = sample_context(&data[0], 200, &mut rng);
    let relabelled = relabel(&rows, 3, 1, &model1).unwrap();
    let width = transition_width(3, 1);
    let mut agree = 0;
    for (a, b) in rows.chunks(width).zip(relabelled.chunks(width)) {
        assert_eq!(&a[..4], &b[..4]);
        assert_eq!(&a[5..], &b[5..]);
        // Task 1's rule on task 0's transition: cost iff s0' < -0.5.
        agree += usize::from((b[4] == 1.0) == (a[5] < -0.5));
    }
    assert!(
        agree >= 190,
        "{agree}/200 relabelled as task 1 would charge them"
    );
}

#[test]
fn the_shared_trunk_variant_pools_with_weights_summing_to_one_and_bounds_z() {
    let mut rng = derived_rng(8, 0, 0);
    let width = transition_width(3, 2);
    let encoder = AttentionEncoder::shared_trunk(width, &[16, 8], 4, &mut rng).unwrap();
    assert!(encoder.weight.is_none());
    // One trunk: [width, 16, 8, latent + 1] = 3 layers, 6 vars.
    assert_eq!(encoder.vars().len(), 6);
    let n = 10;
    let rows: Vec<f32> = (0..2 * n * width)
        .map(|i| ((i * 53) % 17) as f32 - 8.0)
        .collect();
    let contexts = context_tensor(&rows, 2, n, width);
    let weights: Vec<Vec<f32>> = encoder.attention(&contexts).unwrap().to_vec2().unwrap();
    for w in &weights {
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    let z: Vec<Vec<f32>> = encoder.encode(&contexts).unwrap().to_vec2().unwrap();
    assert_eq!(z.len(), 2);
    assert!(
        z.iter().flatten().all(|v| v.abs() < 1.0),
        "tanh bounds z: {z:?}"
    );
}
