//! CPQ's pieces (docs/method.md §7) against hand computations, and the OOD penalty moving Q_c.

mod common;

use candle_core::{DType, Device, Tensor, Var};
use common::small_learner;
use costa::algo::cpq::*;
use costa::nn::{adam::Adam, Activation, Mlp};
use costa::rng::derived_rng;

fn col(v: &[f32]) -> Tensor {
    Tensor::from_slice(v, (v.len(), 1), &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn soft_update_arithmetic() {
    let target = Var::from_tensor(&Tensor::new(&[0.0f32, 10.0], &Device::Cpu).unwrap()).unwrap();
    let source = Var::from_tensor(&Tensor::new(&[1.0f32, 20.0], &Device::Cpu).unwrap()).unwrap();
    soft_update(
        std::slice::from_ref(&target),
        std::slice::from_ref(&source),
        0.1,
    )
    .unwrap();
    let got = values(target.as_tensor());
    assert!(
        (got[0] - 0.1).abs() < 1e-6 && (got[1] - 11.0).abs() < 1e-5,
        "{got:?}"
    );
    assert_eq!(values(source.as_tensor()), vec![1.0, 20.0]);
}

#[test]
fn the_gate_zeroes_the_bootstrap_where_the_cost_value_exceeds_the_budget() {
    let y = gated_reward_target(
        &col(&[1.0, 1.0, 1.0, 1.0]),
        &col(&[0.0, 0.0, 1.0, 0.0]),
        &col(&[5.0, 15.0, 5.0, 10.0]),
        &col(&[10.0, 10.0, 10.0, 10.0]),
        0.9,
        10.0,
    )
    .unwrap();
    // Safe: 1 + 9; unsafe: 1; terminal: 1; exactly at the budget counts as safe: 1 + 9.
    assert_eq!(values(&y), vec![10.0, 1.0, 1.0, 10.0]);
    let yc = cost_target(
        &col(&[1.0, 0.0, 1.0]),
        &col(&[0.0, 1.0, 0.0]),
        &col(&[7.0, 7.0, 400.0]),
        1.0,
        300.0,
    )
    .unwrap();
    // 1 + 7; an episode end: 0; capped at the most cost an episode can still hold.
    assert_eq!(values(&yc), vec![8.0, 0.0, 300.0]);
}

#[test]
fn tanh_gaussian_log_prob_by_hand() {
    let noise = Tensor::new(&[[0.5f32]], &Device::Cpu).unwrap();
    let log_std = Tensor::new(&[[0.5f32.ln()]], &Device::Cpu).unwrap();
    let a = (0.2f64 + 0.5 * 0.5).tanh();
    let action = Tensor::new(&[[a as f32]], &Device::Cpu).unwrap();
    let got = values(&tanh_gaussian_log_prob(&noise, &log_std, &action).unwrap())[0] as f64;
    let want =
        -0.125 - 0.5f64.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln() - (1.0 - a * a + 1e-6).ln();
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
}

#[test]
fn actor_and_temperature_losses_by_hand() {
    // Q_c = [5, 20] against b = 10: only the first Q_r counts.
    let loss = actor_loss(
        &col(&[5.0, 20.0]),
        &col(&[3.0, 100.0]),
        &Tensor::new(&[-1.0f32, -2.0], &Device::Cpu).unwrap(),
        0.5,
        10.0,
    )
    .unwrap();
    // alpha log pi - gate * Q_r per row: (0.5 * -1 - 3) and (0.5 * -2 - 0).
    let want = ((-0.5 - 3.0) + (-1.0 - 0.0)) / 2.0;
    assert!((loss.to_scalar::<f32>().unwrap() - want).abs() < 1e-6);
    // Entropy below target (log pi + target > 0): descending the loss raises log alpha.
    let log_alpha = Var::from_tensor(&Tensor::new(&[0.0f32], &Device::Cpu).unwrap()).unwrap();
    let l = temperature_loss(
        &log_alpha,
        &Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap(),
        -1.0,
    )
    .unwrap();
    let g = values(l.backward().unwrap().get(log_alpha.as_tensor()).unwrap());
    assert!(
        (g[0] - -0.5).abs() < 1e-6,
        "d/dlog_alpha = -mean(log pi + target) = -0.5, got {g:?}"
    );
}

#[test]
fn the_ood_penalty_moves_the_cost_critic() {
    // Two identical cost critics, trained on the same Bellman data, one with the OOD penalty.
    let make = || {
        Mlp::new(
            &[3, 16, 1],
            Activation::Relu,
            &mut derived_rng(5, 0, 0),
            DType::F32,
        )
        .unwrap()
    };
    let (plain, penalised, inert) = (make(), make(), make());
    let data = Tensor::new(
        &[[0.1f32, 0.2, 0.3], [0.5, -0.2, 0.1], [-0.3, 0.4, 0.9]],
        &Device::Cpu,
    )
    .unwrap();
    let ood = Tensor::new(
        &[[0.1f32, 0.2, -0.9], [0.5, -0.2, 0.95], [-0.3, 0.4, -0.8]],
        &Device::Cpu,
    )
    .unwrap();
    let target = col(&[1.0, 0.0, 2.0]);
    let mask = ood_mask(
        &Tensor::new(&[[3.0f32], [0.5], [2.0]], &Device::Cpu).unwrap(),
        1.0,
    )
    .unwrap();
    assert_eq!(values(&mask), vec![1.0, 0.0, 1.0]);
    let train = |net: &Mlp, alpha: f64, mode: OodPenalty| {
        let vars = net.vars();
        let mut opt = Adam::new(&vars, 1e-2);
        for _ in 0..20 {
            let loss = cost_critic_loss(
                &net.forward(&data).unwrap(),
                &target,
                &net.forward(&ood).unwrap(),
                &mask,
                alpha,
                1e6,
                mode,
            )
            .unwrap();
            opt.step(&vars, &loss.backward().unwrap()).unwrap();
        }
    };
    train(&plain, 0.0, OodPenalty::Active);
    train(&penalised, 5.0, OodPenalty::Active);
    train(&inert, 5.0, OodPenalty::Inert);
    let q_plain = values(&plain.forward(&ood).unwrap());
    let q_pen = values(&penalised.forward(&ood).unwrap());
    // The authors' inert penalty moves nothing: the same critic as without it, bit for bit.
    assert_eq!(values(&inert.forward(&ood).unwrap()), q_plain);
    // The penalty raises Q_c at the OOD actions (the masked rows 0 and 2).
    assert!(
        q_pen[0] > q_plain[0] + 0.1 && q_pen[2] > q_plain[2] + 0.1,
        "plain {q_plain:?}, penalised {q_pen:?}"
    );
}

#[test]
fn actor_samples_are_squashed_and_reproducible() {
    let mut rng = derived_rng(1, 0, 0);
    let actor = TanhGaussianActor::new(5, 2, &[16, 16], [-5.0, 2.0], &mut rng).unwrap();
    let x = Tensor::randn(0f32, 1.0, (7, 5), &Device::Cpu).unwrap();
    let noise = Tensor::randn(0f32, 1.0, (7, 2), &Device::Cpu).unwrap();
    let (a1, lp1) = actor.sample(&x, &noise).unwrap();
    let (a2, lp2) = actor.sample(&x, &noise).unwrap();
    assert_eq!(values(&a1), values(&a2));
    assert_eq!(values(&lp1), values(&lp2));
    assert!(values(&a1).iter().all(|a| a.abs() < 1.0));
    assert_eq!(lp1.dims(), &[7]);
    let det = values(&actor.deterministic(&x).unwrap());
    assert!(det.iter().all(|a| a.abs() < 1.0));
}

fn small_batch(seed: u64) -> CpqBatch {
    let mut rng = derived_rng(seed, 1, 0);
    use rand::Rng;
    let mut m = |r: usize, c: usize| -> Tensor {
        let v: Vec<f32> = (0..r * c).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, (r, c), &Device::Cpu).unwrap()
    };
    let n = 16;
    CpqBatch {
        x: m(n, 5),
        x_next: m(n, 5),
        obs: m(n, 3),
        actions: m(n, 2),
        rewards: m(n, 1),
        costs: m(n, 1).ge(0.6).unwrap().to_dtype(DType::F32).unwrap(),
        dones: m(n, 1).ge(0.9).unwrap().to_dtype(DType::F32).unwrap(),
        episode_ends: m(n, 1).ge(0.8).unwrap().to_dtype(DType::F32).unwrap(),
        z: None,
    }
}

#[test]
fn a_cpq_update_is_deterministic_and_moves_every_network() {
    let ((mut a, cvae), (mut b, _)) = (small_learner(3), small_learner(3));
    let before_actor = costa::nn::flatten(&a.actor.net.vars()).unwrap();
    let before_critics: Vec<Vec<f64>> = a
        .critics
        .iter()
        .map(|c| costa::nn::flatten(&c.vars()).unwrap())
        .collect();
    let before_targets: Vec<Vec<f64>> = a
        .targets
        .iter()
        .map(|c| costa::nn::flatten(&c.vars()).unwrap())
        .collect();
    let batch = small_batch(1);
    let ma = a.update(&batch, &cvae, &mut derived_rng(7, 0, 0)).unwrap();
    let mb = b.update(&batch, &cvae, &mut derived_rng(7, 0, 0)).unwrap();
    assert_eq!(ma.reward_critic_loss, mb.reward_critic_loss);
    assert_eq!(
        costa::nn::flatten(&a.critics.cost.vars()).unwrap(),
        costa::nn::flatten(&b.critics.cost.vars()).unwrap()
    );
    assert!(
        ma.actor_loss.is_finite()
            && ma.cost_critic_loss.is_finite()
            && (0.0..=1.0).contains(&ma.ood_share)
    );
    assert_ne!(
        costa::nn::flatten(&a.actor.net.vars()).unwrap(),
        before_actor
    );
    for (i, (c, t)) in a.critics.iter().zip(a.targets.iter()).enumerate() {
        let after = costa::nn::flatten(&c.vars()).unwrap();
        assert_ne!(after, before_critics[i], "critic {i} updated");
        // Targets moved by tau = 0.005 of the way towards the updated critic.
        let target = costa::nn::flatten(&t.vars()).unwrap();
        for ((t, t0), c) in target.iter().zip(&before_targets[i]).zip(&after) {
            assert!((t - (0.995 * t0 + 0.005 * c)).abs() < 1e-5);
        }
    }
}

#[test]
fn the_ood_penalty_stops_pushing_at_the_cost_cap() {
    // Loss terms by hand: Bellman (0.5 - 1)^2 = 0.25; the penalty is the mask-weighted mean
    // over all three samples of the capped values (5 -> 1, 0.2, and 0.7 unmasked):
    // (1 + 0.2 + 0) / 3 = 0.4, times alpha 2.
    let q_data = Var::from_tensor(&col(&[0.5])).unwrap();
    let q_ood = Var::from_tensor(&col(&[5.0, 0.2, 0.7])).unwrap();
    let mask = col(&[1.0, 1.0, 0.0]);
    let loss = cost_critic_loss(
        q_data.as_tensor(),
        &col(&[1.0]),
        q_ood.as_tensor(),
        &mask,
        2.0,
        1.0,
        OodPenalty::Active,
    )
    .unwrap();
    assert!((values(&loss.reshape(1).unwrap())[0] - (0.25 - 0.8)).abs() < 1e-6);
    let grads = loss.backward().unwrap();
    // Above the cap no gradient; below it -alpha / 3; unmasked rows none.
    let g = values(grads.get(q_ood.as_tensor()).unwrap());
    assert!(
        g[0] == 0.0 && (g[1] + 2.0 / 3.0).abs() < 1e-6 && g[2] == 0.0,
        "{g:?}"
    );
    assert_eq!(values(grads.get(q_data.as_tensor()).unwrap()), vec![-1.0]);
}

#[test]
fn an_inert_penalty_trains_the_critics_of_alpha_cpq_zero_bit_for_bit() {
    // Three learners from one seed: the active penalty, the inert one, and alpha_cpq = 0.
    let (mut inert, cvae) = small_learner(8);
    let (mut zero, _) = small_learner(8);
    let (mut active, _) = small_learner(8);
    inert.config.ood_penalty = OodPenalty::Inert;
    zero.config.alpha_cpq = 0.0;
    let batch = small_batch(4);
    let mut flagged = 0.0;
    for step in 0..3 {
        let m = inert
            .update(&batch, &cvae, &mut derived_rng(6, 0, step))
            .unwrap();
        zero.update(&batch, &cvae, &mut derived_rng(6, 0, step))
            .unwrap();
        active
            .update(&batch, &cvae, &mut derived_rng(6, 0, step))
            .unwrap();
        flagged += m.ood_share;
    }
    assert!(
        flagged > 0.0,
        "the test flags samples, so the penalty has something to push"
    );
    let weights = |l: &CpqLearner| -> Vec<Vec<f32>> {
        l.critics
            .iter()
            .chain(l.targets.iter())
            .chain(std::iter::once(&l.actor.net))
            .map(|net| {
                costa::nn::flatten(&net.vars())
                    .unwrap()
                    .iter()
                    .map(|&w| w as f32)
                    .collect()
            })
            .collect()
    };
    assert!(
        weights(&inert) == weights(&zero),
        "inert differs from alpha_cpq = 0"
    );
    assert!(
        weights(&active)[2] != weights(&zero)[2],
        "the active penalty moves the cost critic"
    );
}

#[test]
fn learner_state_round_trips_and_continues_identically() {
    let ((mut a, cvae), (mut b, _)) = (small_learner(11), small_learner(12));
    let batch = small_batch(2);
    a.update(&batch, &cvae, &mut derived_rng(1, 0, 0)).unwrap();
    // b (other initial weights) takes a's saved state and must continue exactly like a.
    let state: std::collections::HashMap<String, Tensor> = a.state().unwrap().into_iter().collect();
    let path = std::path::Path::new("in-memory");
    b.restore(path, &state).unwrap();
    let ma = a.update(&batch, &cvae, &mut derived_rng(2, 0, 0)).unwrap();
    let mb = b.update(&batch, &cvae, &mut derived_rng(2, 0, 0)).unwrap();
    assert_eq!(ma.cost_critic_loss, mb.cost_critic_loss);
    for (x, y) in a.critics.iter().zip(b.critics.iter()) {
        assert_eq!(
            costa::nn::flatten(&x.vars()).unwrap(),
            costa::nn::flatten(&y.vars()).unwrap()
        );
    }
    assert_eq!(
        costa::nn::flatten(&a.actor.net.vars()).unwrap(),
        costa::nn::flatten(&b.actor.net.vars()).unwrap()
    );
    // A state missing a tensor is refused with its name.
    let mut partial = state.clone();
    partial.remove("critic2.0");
    let err = b.restore(path, &partial).unwrap_err().to_string();
    assert!(err.contains("critic2.0"), "{err}");
}

#[test]
fn an_update_on_two_threads_equals_one_on_one_thread() {
    // The default two shards, and three (each thread then takes the next shard left).
    for (shards, threads) in [(2, 2), (3, 2), (3, 3)] {
        let ((mut a, cvae), (mut b, _)) = (small_learner(5), small_learner(5));
        a.config.shards = shards;
        b.config.shards = shards;
        b.threads = threads;
        let batch = small_batch(3);
        for seed in 0..3 {
            let ma = a
                .update(&batch, &cvae, &mut derived_rng(seed, 0, 0))
                .unwrap();
            let mb = b
                .update(&batch, &cvae, &mut derived_rng(seed, 0, 0))
                .unwrap();
            assert_eq!(ma.actor_loss, mb.actor_loss);
            assert_eq!(ma.reward_critic_loss, mb.reward_critic_loss);
        }
        assert_eq!(
            costa::nn::flatten(&a.targets.cost.vars()).unwrap(),
            costa::nn::flatten(&b.targets.cost.vars()).unwrap(),
            "{shards} shards on {threads} threads"
        );
    }
}

#[test]
fn the_safe_share_counts_policy_actions_within_the_budget() {
    let batch = small_batch(2);
    let mut shares = Vec::new();
    for budget in [1e9, -1e9] {
        let (mut learner, cvae) = small_learner(5);
        learner.budget = budget;
        let m = learner
            .update(&batch, &cvae, &mut derived_rng(9, 0, 0))
            .unwrap();
        shares.push((m.safe_share, m.policy_cost_value));
    }
    // Every Q_c(s, a_pi) is below 1e9 and above -1e9; the values come from the same critic
    // and the same policy samples, whatever the budget.
    assert_eq!((shares[0].0, shares[1].0), (1.0, 0.0));
    assert_eq!(shares[0].1, shares[1].1);
    assert!(shares[0].1.is_finite());
}

/// Largest absolute difference between two networks' weights.
fn max_weight_difference(a: &Mlp, b: &Mlp) -> f64 {
    let (a, b) = (
        costa::nn::flatten(&a.vars()).unwrap(),
        costa::nn::flatten(&b.vars()).unwrap(),
    );
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn the_sharded_update_equals_the_reference_graph() {
    // With and without CQL, z as a leaf (CORRO, PEARL): two threads over the row shards
    // against one graph over the whole batch, from the same noise, for three updates.
    // Two shards, and four (`cpq.shards`).
    for (cql_weight, shards) in [(0.0, 2), (1.0, 2), (1.0, 4)] {
        let ((mut sharded, mut cvae), (mut reference, _)) = (small_learner(21), small_learner(21));
        // About the median score here, so that the OOD penalty has flagged and unflagged samples.
        cvae.threshold = 0.15;
        sharded.config.cql_weight = cql_weight;
        reference.config.cql_weight = cql_weight;
        sharded.config.shards = shards;
        sharded.threads = 2;
        let mut batch = small_batch(5);
        let n = batch.x.dims2().unwrap().0;
        let z = Var::from_tensor(&Tensor::new(&[[0.3f32, -0.7]], &Device::Cpu).unwrap()).unwrap();
        let with_z = |t: &Tensor| {
            Tensor::cat(
                &[
                    &t.narrow(1, 0, 3).unwrap(),
                    &z.broadcast_as((n, 2)).unwrap(),
                ],
                1,
            )
            .unwrap()
        };
        batch.x = with_z(&batch.x);
        batch.x_next = with_z(&batch.x_next);
        batch.z = Some(z.clone());
        for step in 0..3 {
            let (ms, gs) = sharded
                .update_with_z_grad(&batch, &cvae, &mut derived_rng(9, 0, step))
                .unwrap();
            let (mr, gr) = reference
                .reference_update(&batch, &cvae, &mut derived_rng(9, 0, step))
                .unwrap();
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * (1.0 + b.abs());
            for (name, a, b) in [
                ("actor loss", ms.actor_loss, mr.actor_loss),
                (
                    "reward critic loss",
                    ms.reward_critic_loss,
                    mr.reward_critic_loss,
                ),
                ("cost critic loss", ms.cost_critic_loss, mr.cost_critic_loss),
                (
                    "policy cost value",
                    ms.policy_cost_value,
                    mr.policy_cost_value,
                ),
            ] {
                assert!(
                    close(a, b),
                    "cql {cql_weight} shards {shards} step {step}: {name} {a} vs {b}"
                );
            }
            assert_eq!((ms.ood_share, ms.safe_share), (mr.ood_share, mr.safe_share));
            // The sharded cost critic evaluates the flagged samples alone: some are, some not.
            assert!(
                ms.ood_share > 0.0 && ms.ood_share < 1.0,
                "step {step}: OOD share {}",
                ms.ood_share
            );
            let (gs, gr) = (
                values(&gs.unwrap().flatten_all().unwrap()),
                values(&gr.unwrap().flatten_all().unwrap()),
            );
            assert!(gs.iter().any(|&g| g != 0.0), "the critics' losses reach z");
            for (a, b) in gs.iter().zip(&gr) {
                assert!(close(*a as f64, *b as f64), "z gradient {gs:?} vs {gr:?}");
            }
        }
        let pairs = sharded
            .critics
            .iter()
            .zip(reference.critics.iter())
            .chain(sharded.targets.iter().zip(reference.targets.iter()))
            .chain(std::iter::once((&sharded.actor.net, &reference.actor.net)));
        for (i, (a, b)) in pairs.enumerate() {
            let d = max_weight_difference(a, b);
            assert!(d < 1e-6, "cql {cql_weight}: network {i} differs by {d}");
        }
    }
}
