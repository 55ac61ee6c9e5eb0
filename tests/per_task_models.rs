//! Per-task cost models and CVAEs (docs/method.md §5) on hand-computed values and synthetic data.

use candle_core::{Device, Tensor};
use costa::algo::cost_model::{self, bce_with_logits, CostModelConfig};
use costa::algo::cvae::{self, Cvae, CvaeConfig, OodScore};
use costa::data::Transitions;
use costa::rng::derived_rng;
use rand::Rng;

#[test]
fn bce_with_logits_by_hand() {
    let logits = Tensor::new(&[0.0f32, 2.0, -1.0], &Device::Cpu).unwrap();
    let targets = Tensor::new(&[1.0f32, 0.0, 1.0], &Device::Cpu).unwrap();
    let got: f32 = bce_with_logits(&logits, &targets)
        .unwrap()
        .to_scalar()
        .unwrap();
    let want =
        (2f64.ln() + (2.0 + (1.0 + (-2f64).exp()).ln()) + (1.0 + (1.0 + (-1f64).exp()).ln())) / 3.0;
    assert!((got as f64 - want).abs() < 1e-6, "{got} vs {want}");
}

#[test]
fn cvae_kl_by_hand() {
    let mu = Tensor::new(&[[1.0f32, 0.0]], &Device::Cpu).unwrap();
    let log_std = Tensor::new(&[[0.0f32, 2f32.ln()]], &Device::Cpu).unwrap();
    let kl: Vec<f32> = Cvae::kl(&mu, &log_std).unwrap().to_vec1().unwrap();
    let want = 0.5 * (1.0 + 1.0 - 1.0) + 0.5 * (4.0 - 1.0) - 2f64.ln();
    assert!((kl[0] as f64 - want).abs() < 1e-6, "{} vs {want}", kl[0]);
}

/// A CVAE for 2 state and 3 action dims, latent 2, with every weight zero and the encoder's
/// output bias set to mu = (1, 0), log-std = (0, ln 2): the decoder outputs tanh(0) = 0 and
/// every row's posterior is the bias. Its states (2 rows) and actions beside it.
fn zeroed_cvae() -> (CvaeConfig, Cvae, Tensor, Tensor) {
    let cfg = CvaeConfig {
        hidden: vec![4],
        latent: 2,
        log_std_range: [-4.0, 15.0],
        kl_weight: 0.01,
        lr: 1e-3,
        batch_size: 2,
        epochs: 1,
        precision: Default::default(),
        validation_fraction: 0.2,
        ood_score: OodScore::Kl,
        ood_quantile: 0.99,
    };
    let model = Cvae::new(&cfg, 2, 3, &mut derived_rng(1, 0, 0)).unwrap();
    for v in model.encoder.vars().iter().chain(&model.decoder.vars()) {
        v.set(&v.zeros_like().unwrap()).unwrap();
    }
    let out = &model.encoder.layers.last().unwrap().bias;
    out.set(&Tensor::new(&[1.0f32, 0.0, 0.0, 2f32.ln()], &Device::Cpu).unwrap())
        .unwrap();
    let state = Tensor::new(&[[0.5f32, -1.0], [2.0, 0.0]], &Device::Cpu).unwrap();
    let action = Tensor::new(&[[0.5f32, -0.5, 0.25], [1.0, 0.0, -1.0]], &Device::Cpu).unwrap();
    (cfg, model, state, action)
}

/// The loss of [`zeroed_cvae`]: the reconstruction is summed over the 3 action dims (a mean
/// would be a third of it), then averaged over the 2 rows.
#[test]
fn cvae_loss_by_hand_sums_the_reconstruction_over_action_dims() {
    let (cfg, model, state, action) = zeroed_cvae();
    let state_action = Tensor::cat(&[&state, &action], 1).unwrap();
    let noise = Tensor::new(&[[0.3f32, -0.7], [1.2, 0.4]], &Device::Cpu).unwrap();
    let (total, reconstruction, kl, _) = model
        .loss(&state_action, &state, &action, &noise, cfg.kl_weight)
        .unwrap();
    let want_reconstruction = ((0.25 + 0.25 + 0.0625) + (1.0 + 0.0 + 1.0)) / 2.0;
    let want_kl = 0.5 * (1.0 + 1.0 - 1.0) + 0.5 * (4.0 - 1.0) - 2f64.ln();
    assert!(
        (reconstruction - want_reconstruction).abs() < 1e-6,
        "{reconstruction}"
    );
    assert!((kl - want_kl).abs() < 1e-6, "{kl}");
    let total: f32 = total.to_scalar().unwrap();
    assert!((total as f64 - (want_reconstruction + 0.01 * want_kl)).abs() < 1e-6);
}

/// States uniform in [-2, 2]^4, actions a = tanh(s0 - s1, s2 * s3) + small noise, next state
/// s + 0.1 a (padded); cost 1 iff x' = s0 + 0.1 a0 > 0.8.
fn synthetic(n: usize, seed: u64) -> Transitions {
    let mut rng = derived_rng(seed, 9, 0);
    let mut t = Transitions::new(4, 2);
    for _ in 0..n {
        let s: Vec<f32> = (0..4).map(|_| rng.random_range(-2.0f32..2.0)).collect();
        let a = [
            (s[0] - s[1]).tanh() * 0.9 + rng.random_range(-0.05f32..0.05),
            (s[2] * s[3]).tanh() * 0.9 + rng.random_range(-0.05f32..0.05),
        ];
        let next = [s[0] + 0.1 * a[0], s[1] + 0.1 * a[1], s[2], s[3]];
        let cost = if next[0] > 0.8 { 1.0 } else { 0.0 };
        t.push(&s, &a, 0.0, cost, &next, false, false);
    }
    t
}

#[test]
fn cost_model_learns_a_synthetic_cost_function() {
    let data = synthetic(6000, 1);
    let cfg = CostModelConfig {
        hidden: vec![64, 32],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        lr: 3e-3,
        batch_size: 256,
        epochs: 15,
        members: 2,
        validation_fraction: 0.2,
        precision: Default::default(),
    };
    cfg.validate().unwrap();
    let mut rng = derived_rng(2, 0, 0);
    let (model, history, best) = cost_model::train(&data, &cfg, &mut rng).unwrap();
    assert_eq!(history.len(), 15);
    assert!(
        history.last().unwrap().train_loss < history[0].train_loss,
        "{history:?}"
    );
    // Fresh data from the same function.
    let test = synthetic(3000, 7);
    let rows: Vec<usize> = (0..test.len()).collect();
    let predicted = model
        .labels(&cost_model::inputs(&test, &rows).unwrap())
        .unwrap();
    let (costly, safe) = cost_model::accuracies(&predicted, &test.costs);
    assert!(
        costly >= 0.95 && safe >= 0.95,
        "costly {costly}, safe {safe} (best epoch {best})"
    );
    let kept = history[best - 1];
    assert!(history
        .iter()
        .all(|h| h.costly_accuracy <= kept.costly_accuracy));
}

#[test]
fn cost_model_config_names_a_bad_key() {
    let cfg = CostModelConfig {
        hidden: vec![8, 8],
        weight_decay: vec![1e-4],
        lr: 1e-3,
        batch_size: 8,
        epochs: 1,
        members: 1,
        validation_fraction: 0.2,
        precision: Default::default(),
    };
    let (key, msg) = cfg.validate().unwrap_err();
    assert_eq!(key, "weight_decay");
    assert!(msg.contains("3 values"), "{msg}");
}

/// Behaviour-like data for the CVAE: actions 0.4 tanh(f(s)) plus N(0, 0.2^2) noise, so that
/// the latent has something to encode and uniform actions in [-1, 1] are often far from it.
fn noisy_behaviour(n: usize, seed: u64) -> Transitions {
    let mut rng = derived_rng(seed, 10, 0);
    let mut t = Transitions::new(4, 2);
    for _ in 0..n {
        let s: Vec<f32> = (0..4).map(|_| rng.random_range(-2.0f32..2.0)).collect();
        let noise: [f32; 2] = [
            rng.sample(rand_distr::StandardNormal),
            rng.sample(rand_distr::StandardNormal),
        ];
        let a = [
            0.4 * (s[0] - s[1]).tanh() + 0.2 * noise[0],
            0.4 * (s[2] * s[3]).tanh() + 0.2 * noise[1],
        ];
        t.push(&s, &a, 0.0, 0.0, &s, false, false);
    }
    t
}

#[test]
fn cvae_scores_uniform_random_actions_as_more_out_of_distribution() {
    let data = noisy_behaviour(4000, 3);
    let cfg = CvaeConfig {
        hidden: vec![64, 64],
        latent: 4,
        log_std_range: [-4.0, 15.0],
        kl_weight: 0.01,
        lr: 1e-3,
        batch_size: 256,
        epochs: 12,
        precision: Default::default(),
        validation_fraction: 0.2,
        ood_score: OodScore::Kl,
        ood_quantile: 0.99,
    };
    let mut rng = derived_rng(4, 0, 0);
    let (heldout, training) = cvae::split_rows(data.len(), cfg.validation_fraction, &mut rng);
    assert_eq!((heldout.len(), training.len()), (800, 3200));
    let mut all: Vec<usize> = heldout.iter().chain(&training).copied().collect();
    all.sort_unstable();
    assert!(all.iter().copied().eq(0..4000), "a partition of the rows");
    let (model, history) = cvae::train(&data, &training, &cfg, &mut rng).unwrap();
    assert!(
        history.last().unwrap().reconstruction < 0.5 * history[0].reconstruction,
        "{history:?}"
    );
    let test = noisy_behaviour(1000, 8);
    let rows: Vec<usize> = (0..test.len()).collect();
    let threshold = 1.0;
    let kl = cvae::kl_data_vs_uniform(&model, &test, &rows, threshold, &mut rng).unwrap();
    let (kl_data, kl_uniform) = (kl.data_mean, kl.uniform_mean);
    eprintln!("mean KL: data actions {kl_data:.3}, uniform actions {kl_uniform:.3}; {kl:?}");
    assert!(
        kl_uniform > 1.5 * kl_data,
        "data {kl_data}, uniform {kl_uniform}"
    );
    // The shares flagged OOD at the threshold order the same way.
    assert!(kl.uniform_ood_share > kl.data_ood_share, "{kl:?}");

    // Calibrated on the held-out rows: each score's threshold flags about 1 % of them (the
    // 0.99 quantile of 800 values: 8 at or above it), ten times that share of uniform
    // actions, and both tell the two apart.
    let [kl_fig, elbo_fig] =
        cvae::calibrate(&model, &data, &heldout, 0.99, cfg.kl_weight, &mut rng).unwrap();
    for (name, f) in [("kl", kl_fig), ("elbo", elbo_fig)] {
        eprintln!("{name}: {f:?}");
        assert!((0.005..=0.015).contains(&f.heldout_share), "{name}: {f:?}");
        assert!(
            f.uniform_share > 10.0 * f.heldout_share && f.auroc > 0.75,
            "{name}: {f:?}"
        );
        assert!(f.uniform_mean > f.heldout_mean, "{name}: {f:?}");
    }
}

#[test]
fn quantiles_interpolate_and_the_auroc_counts_ties_half() {
    let values = [4.0, 1.0, 3.0, 2.0, 5.0];
    assert_eq!(cvae::quantile(&values, 0.0), 1.0);
    assert_eq!(cvae::quantile(&values, 1.0), 5.0);
    assert_eq!(cvae::quantile(&values, 0.5), 3.0);
    // Position 0.9 x 4 = 3.6 between 4 and 5.
    assert!((cvae::quantile(&values, 0.9) - 4.6).abs() < 1e-12);
    assert!(cvae::quantile(&[], 0.5).is_nan());
    // Separated, reversed, identical, and one tie among four pairs.
    assert_eq!(cvae::auroc(&[3.0, 4.0], &[1.0, 2.0]), 1.0);
    assert_eq!(cvae::auroc(&[1.0, 2.0], &[3.0, 4.0]), 0.0);
    assert_eq!(cvae::auroc(&[1.0, 1.0], &[1.0]), 0.5);
    // Pairs (2,1) win, (2,2) tie, (0,1) lose, (0,2) lose: (1 + 0.5) / 4.
    assert_eq!(cvae::auroc(&[2.0, 0.0], &[1.0, 2.0]), 0.375);
}

/// The OOD scores of [`zeroed_cvae`]: the ELBO score is the summed squared action plus
/// kl_weight times the KL.
#[test]
fn the_elbo_score_by_hand() {
    let (_, model, state, action) = zeroed_cvae();
    let kl = 0.5 * (1.0 + 1.0 - 1.0) + 0.5 * (4.0 - 1.0) - 2f64.ln();
    let want = [0.5625 + 0.01 * kl, 2.0 + 0.01 * kl];
    let elbo: Vec<f32> = model
        .scores(OodScore::Elbo, &state, &action, 0.01)
        .unwrap()
        .to_vec1()
        .unwrap();
    let kls: Vec<f32> = model
        .scores(OodScore::Kl, &state, &action, 0.01)
        .unwrap()
        .to_vec1()
        .unwrap();
    for i in 0..2 {
        assert!(
            (elbo[i] as f64 - want[i]).abs() < 1e-5,
            "{elbo:?} vs {want:?}"
        );
        assert!((kls[i] as f64 - kl).abs() < 1e-5, "{kls:?}");
    }
    // As a test with d between the two rows' scores: the second row alone is flagged.
    let detector = costa::algo::cvae::OodDetector {
        cvae: model,
        score: OodScore::Elbo,
        threshold: 1.0,
        kl_weight: 0.01,
    };
    let flags: Vec<f32> = detector
        .flags(&state, &action)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    assert_eq!(flags, vec![0.0, 1.0]);
}

#[test]
fn the_shipped_configs_parse_and_hold_the_spec_values() {
    let dir = costa::config::assets_dir().join("algos");
    let cost: CostModelConfig = costa::config::load_toml(&dir.join("cost_model.toml")).unwrap();
    cost.validate().unwrap();
    assert_eq!(cost.hidden, vec![128, 64, 32, 16]);
    assert_eq!((cost.members, cost.batch_size, cost.epochs), (5, 512, 20));
    let cvae: CvaeConfig = costa::config::load_toml(&dir.join("cvae.toml")).unwrap();
    cvae.validate().unwrap();
    assert_eq!((cvae.latent, cvae.epochs, cvae.kl_weight), (16, 100, 0.01));
    assert_eq!(cvae.ood_quantile, 0.99, "fixed by the spec, never tuned");
}
