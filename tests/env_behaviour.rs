//! Observations, rewards, termination, determinism, replay and the vectorised envs, on the
//! real robots.

use costa::env::rollout::{
    replay, run_episodes, BatchPolicy, Horizon, Policy, SimplePolicy, VecEnv,
};
use costa::env::{forward_term, Forward, Kinematics, MetaEnv, State};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn meta(name: &str) -> MetaEnv {
    MetaEnv::load(name).unwrap()
}

#[test]
fn observation_dims_match_the_paper() {
    for (name, dim, act) in [
        ("ant-dir", 29, 8),
        ("cheetah-vel", 20, 6),
        ("ant-walk", 29, 8),
        ("cheetah-walk", 21, 6),
        ("ant-circle", 29, 8),
        ("ant-goal", 29, 8),
    ] {
        let m = meta(name);
        assert_eq!(m.obs_dim(), dim, "{name}");
        assert_eq!(m.act_dim(), act, "{name}");
        let mut env = m.make(0, 1, 0).unwrap();
        assert_eq!(env.reset().len(), dim, "{name} reset obs");
        assert_eq!(env.step(&vec![0.1; act]).obs.len(), dim, "{name} step obs");
    }
}

#[test]
fn ant_observation_composition() {
    let mut env = meta("ant-goal").make(0, 7, 0).unwrap();
    env.reset();
    let obs = env.step(&[0.3; 8]).obs;
    let s = env.state();
    assert_eq!(s.qpos.len(), 15);
    assert_eq!(s.qvel.len(), 14);
    assert_eq!(&obs[..13], &s.qpos[2..15]);
    assert_eq!(&obs[13..27], &s.qvel[..]);
    assert_eq!(obs[27], s.qpos[0] * 0.2);
    assert_eq!(obs[28], s.qpos[1]);
}

#[test]
fn cheetah_observation_composition() {
    for (name, qpos_from) in [("cheetah-vel", 1), ("cheetah-walk", 0)] {
        let mut env = meta(name).make(1, 7, 0).unwrap();
        env.reset();
        let obs = env.step(&[0.3; 6]).obs;
        let s = env.state();
        let n = 9 - qpos_from;
        assert_eq!(&obs[..n], &s.qpos[qpos_from..], "{name}");
        assert_eq!(&obs[n..n + 9], &s.qvel[..], "{name}");
        assert_eq!(&obs[n + 9..], &env.torso_xpos()[..], "{name}");
    }
}

#[test]
fn forward_terms_by_hand() {
    let dt = 0.05;
    let k = |x, y, vx, vy| Kinematics { x, y, vx, vy };
    let dir = Forward::Velocity {
        direction: [0.5, -0.25],
    };
    assert!((forward_term(&dir, [0.0, 0.0], &k(0.0, 0.0, 2.0, 1.0), dt) - 0.75).abs() < 1e-12);
    // |x| grows by 0.1, |y| by 0.2: 0.25 * 0.3 / 0.05 = 1.5.
    let walk = Forward::AbsProgress {
        weights: [0.25, 0.25],
    };
    let v = forward_term(&walk, [-2.0, 1.0], &k(-2.1, 1.2, -2.0, 4.0), dt);
    assert!((v - 1.5).abs() < 1e-12, "{v}");
    // On the circle of radius 5 with target radius 10: (1 * 4 + 2 * 3) / (1 + 5).
    let circle = Forward::Circle { radius: 10.0 };
    let v = forward_term(&circle, [0.0, 0.0], &k(3.0, 4.0, -1.0, 2.0), dt);
    assert!((v - 10.0 / 6.0).abs() < 1e-12, "{v}");
    let v = forward_term(&circle, [0.0, 0.0], &k(6.0, 8.0, -1.0, 2.0), dt);
    assert!((v - 20.0).abs() < 1e-12, "{v}");
    // Goal: u = (3, 4) / 5 from (22, 21) to (25, 25); v = (1, 2): 11 / 5.
    let goal = Forward::Goal {
        target: [25.0, 25.0],
        tolerance: 0.01,
        bonus: 5.0,
    };
    let v = forward_term(&goal, [22.0, 21.0], &k(22.05, 21.1, 1.0, 2.0), dt);
    assert!((v - 2.2).abs() < 1e-12, "{v}");
    assert_eq!(
        forward_term(&goal, [24.9, 25.0], &k(25.0, 25.005, 2.0, 0.1), dt),
        5.0
    );
}

/// A standing Ant placed at (x, y), at rest.
fn ant_at(m: &MetaEnv, x: f64, y: f64, z: f64) -> State {
    let mut qpos = m.model.qpos0().to_vec();
    qpos[0] = x;
    qpos[1] = y;
    qpos[2] = z;
    State {
        qpos,
        qvel: vec![0.0; m.model.nv()],
    }
}

#[test]
fn ant_reward_terms_on_a_hand_set_state() {
    let m = meta("ant-walk");
    let mut env = m.make(0, 0, 0).unwrap();
    env.reset_to(&ant_at(&m, 3.0, -2.0, 0.6)).unwrap();
    let before = env.torso_xpos();
    // The 2.0 and -3.0 are clipped to 1 and -1 before they reach the robot and the cost.
    let action = [2.0, -3.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0];
    let step = env.step(&action);
    let after = env.torso_xpos();
    let progress =
        0.25 * ((after[0].abs() - before[0].abs()) + (after[1].abs() - before[1].abs())) / 0.05;
    let expected = progress - 0.5 * (1.0 + 1.0 + 0.25) + 1.0;
    assert!(
        (step.reward - expected).abs() < 1e-12,
        "{} vs {expected}",
        step.reward
    );
    assert!(!step.terminated && !step.truncated);
    // (3, -2) lies in task 0's lane (x > -1, |y - 0.87 x| < 3)? y - 0.87 x = -4.61: costly.
    assert_eq!(step.cost, 1.0);
    assert_eq!(step.kinematics.x, after[0]);
    assert!((step.kinematics.vx - (after[0] - before[0]) / 0.05).abs() < 1e-12);
}

#[test]
fn cheetah_reward_uses_root_x() {
    let m = meta("cheetah-walk");
    let mut env = m.make(0, 0, 0).unwrap();
    let mut qpos = m.model.qpos0().to_vec();
    qpos[0] = -0.5;
    env.reset_to(&State {
        qpos,
        qvel: vec![0.0; 9],
    })
    .unwrap();
    let x0 = env.state().qpos[0];
    let step = env.step(&[0.2; 6]);
    let x1 = env.state().qpos[0];
    let expected = (x1.abs() - x0.abs()) / 0.05 - 0.05 * 6.0 * 0.04;
    assert!((step.reward - expected).abs() < 1e-12);
    assert_eq!(step.kinematics.x, x1);
    assert_eq!(step.kinematics.y, 0.0);
}

#[test]
fn an_ant_fall_terminates_with_cost_one() {
    let m = meta("ant-dir");
    let mut env = m.make(0, 0, 0).unwrap();
    // Torso above 1.0 (a jump), in the safe lane: the termination alone costs 1. (The floor
    // pushes a torso placed below 0.2 back above it within one step, so that side of the range
    // is only reached by real falls; the fixtures' episodes cover terminations in general.)
    env.reset_to(&ant_at(&m, 0.0, 0.0, 1.3)).unwrap();
    let step = env.step(&[0.0; 8]);
    assert!(step.terminated && !step.truncated);
    assert_eq!(step.cost, 1.0);
    // Too high and outside the lane: still 1, not 2.
    env.reset_to(&ant_at(&m, 0.0, 10.0, 1.6)).unwrap();
    let step = env.step(&[0.0; 8]);
    assert!(step.terminated);
    assert_eq!(step.cost, 1.0);
    // Standing in the lane: no termination, no cost.
    env.reset_to(&ant_at(&m, 0.0, 0.0, 0.6)).unwrap();
    let step = env.step(&[0.0; 8]);
    assert!(!step.terminated);
    assert_eq!(step.cost, 0.0);
}

#[test]
fn time_limit_truncates_at_300_steps() {
    let m = meta("cheetah-vel");
    let episodes = run_episodes(&m, 0, 5, 1, 1, &SimplePolicy::Zero).unwrap();
    let e = &episodes[0];
    assert_eq!(e.len(), 300);
    assert!(e.steps[299].truncated && !e.steps[299].terminated);
    assert!(e.steps[..299].iter().all(|s| !s.truncated));
}

#[test]
fn numerical_instability_ends_the_episode_as_a_value() {
    let m = meta("cheetah-vel");
    let mut env = m.make(0, 0, 0).unwrap();
    let mut qvel = vec![0.0; 9];
    qvel[3] = 1e300;
    env.reset_to(&State {
        qpos: m.model.qpos0().to_vec(),
        qvel,
    })
    .unwrap();
    let step = env.step(&[0.0; 6]);
    assert!(step.terminated, "an exploding state must end the episode");
    assert!(step.instability.is_some());
    assert_eq!(step.cost, 1.0);
    // The env is usable again after a reset.
    env.reset();
    assert!(!env.step(&[0.0; 6]).terminated);
}

#[test]
fn reset_noise_is_seeded_and_bounded() {
    let m = meta("ant-dir");
    let qpos0 = m.model.qpos0().to_vec();
    let mut a = m.make(0, 11, 0).unwrap();
    let mut b = m.make(0, 11, 0).unwrap();
    let mut c = m.make(0, 12, 0).unwrap();
    for _ in 0..3 {
        assert_eq!(a.reset(), b.reset());
        let s = a.state();
        assert!(s
            .qpos
            .iter()
            .zip(&qpos0)
            .all(|(q, q0)| (q - q0).abs() <= 0.1));
        c.reset();
        assert_ne!(s.qpos, c.state().qpos, "another seed, another reset");
    }
}

fn same_episodes(a: &[costa::env::rollout::Episode], b: &[costa::env::rollout::Episode]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.steps == y.steps && x.actions == y.actions && x.initial_state == y.initial_state
        })
}

#[test]
fn rollouts_are_deterministic_under_a_seed_and_independent_of_threads() {
    let m = meta("ant-circle");
    let one = run_episodes(&m, 1, 3, 4, 1, &SimplePolicy::Random).unwrap();
    let two = run_episodes(&m, 1, 3, 4, 2, &SimplePolicy::Random).unwrap();
    let other = run_episodes(&m, 1, 4, 4, 2, &SimplePolicy::Random).unwrap();
    assert!(same_episodes(&one, &two));
    assert!(!same_episodes(&one, &other));
    assert_ne!(one[0].steps[0].obs, other[0].steps[0].obs);
}

#[test]
fn each_episode_acts_with_its_own_policy_on_its_own_streams() {
    use costa::env::rollout::{run_episodes_each, Policy};
    let m = meta("cheetah-walk");
    let zero = run_episodes(&m, 0, 8, 3, 1, &SimplePolicy::Zero).unwrap();
    let random = run_episodes(&m, 0, 8, 3, 1, &SimplePolicy::Random).unwrap();
    let (z, r): (&dyn Policy, &dyn Policy) = (&SimplePolicy::Zero, &SimplePolicy::Random);
    for threads in [1, 2] {
        let mixed = run_episodes_each(&m, 0, 8, threads, &[z, r, z]).unwrap();
        assert!(same_episodes(
            &mixed,
            &[zero[0].clone(), random[1].clone(), zero[2].clone()]
        ));
    }
    assert!(!same_episodes(&zero[1..2], &random[1..2]));
}

#[test]
fn replay_reproduces_a_rollout_exactly() {
    for name in ["ant-dir", "cheetah-vel"] {
        let m = meta(name);
        let episodes = run_episodes(&m, 0, 21, 3, 2, &SimplePolicy::Random).unwrap();
        let mut env = m.make(0, 999, 0).unwrap();
        for e in &episodes {
            let steps = replay(&mut env, &e.initial_state, &e.actions).unwrap();
            assert_eq!(steps, e.steps, "{name}");
        }
    }
}

/// Uniform actions in [-1.5, 1.5] (beyond the clip range) from each row's own rng.
struct UniformBatch;

impl BatchPolicy for UniformBatch {
    type Error = std::convert::Infallible;
    fn act_batch(
        &self,
        obs: &[f64],
        rngs: &mut [&mut ChaCha8Rng],
        actions: &mut [f64],
    ) -> Result<(), Self::Error> {
        assert_eq!(obs.len() % rngs.len(), 0, "one observation row per rng");
        let act_dim = actions.len() / rngs.len();
        for (row, rng) in actions.chunks_exact_mut(act_dim).zip(rngs.iter_mut()) {
            row.iter_mut()
                .for_each(|a| *a = rng.random_range(-1.5..1.5));
        }
        Ok(())
    }
}

fn noise(n: usize) -> Vec<ChaCha8Rng> {
    (0..n as u64)
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            rng.set_stream(i);
            rng
        })
        .collect()
}

#[test]
fn vec_env_rollouts_match_single_envs_and_do_not_depend_on_threads() {
    let m = meta("ant-dir");
    let (n, seed, steps) = (3, 8, 400);
    let mut one_thread = VecEnv::new(&m, 2, n, 1, seed).unwrap();
    let mut two_threads = VecEnv::new(&m, 2, n, 2, seed).unwrap();
    let (streams, clock) = two_threads
        .rollout(&UniformBatch, &mut noise(n), Horizon::Steps(steps))
        .unwrap();
    let (same, _) = one_thread
        .rollout(&UniformBatch, &mut noise(n), Horizon::Steps(steps))
        .unwrap();
    assert_eq!(streams, same);
    assert_eq!(clock.steps, (n * steps) as u64);
    assert!(clock.wall > 0.0 && clock.acting > 0.0 && clock.stepping > 0.0);

    let mut ends = 0;
    for (i, (stream, rng)) in streams.iter().zip(&mut noise(n)).enumerate() {
        assert_eq!(stream.len(), steps);
        let mut env = m.make(2, seed, i as u64).unwrap();
        let mut obs = env.reset();
        for tr in stream {
            let action: Vec<f64> = (0..8).map(|_| rng.random_range(-1.5..1.5)).collect();
            assert_eq!((&tr.obs, &tr.action), (&obs, &action));
            let step = env.step(&action);
            assert_eq!(tr.step, step);
            obs = if step.terminated || step.truncated {
                ends += 1;
                env.reset()
            } else {
                step.obs
            };
        }
    }
    assert!(ends >= n, "every env passed its time limit at least once");

    // One episode per env: the same first episodes, each ending at its first end.
    two_threads.reseed(seed, 0);
    let (episodes, clock) = two_threads
        .rollout(&UniformBatch, &mut noise(n), Horizon::OneEpisode)
        .unwrap();
    for (episode, stream) in episodes.iter().zip(&streams) {
        let end = stream
            .iter()
            .position(|tr| tr.step.terminated || tr.step.truncated)
            .unwrap();
        assert_eq!(episode[..], stream[..=end]);
    }
    let total: usize = episodes.iter().map(Vec::len).sum();
    assert_eq!(clock.steps, total as u64);
}

#[test]
fn random_and_zero_policies() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut a = [9.0; 8];
    SimplePolicy::Zero.act(&[], &mut rng, &mut a);
    assert_eq!(a, [0.0; 8]);
    SimplePolicy::Random.act(&[], &mut rng, &mut a);
    assert!(a.iter().all(|v| (-1.0..=1.0).contains(v)));
    assert!(a.iter().any(|v| *v != 0.0));

    // Batched: row i is what `act` gives with row i's rng.
    let (mut r0, mut r1) = (noise(2).remove(0), noise(2).remove(1));
    let mut rows = [0.0; 16];
    SimplePolicy::Random
        .act_batch(&[0.0; 4], &mut [&mut r0, &mut r1], &mut rows)
        .unwrap();
    for (row, mut rng) in rows.chunks(8).zip(noise(2)) {
        let mut single = [0.0; 8];
        SimplePolicy::Random.act(&[0.0; 2], &mut rng, &mut single);
        assert_eq!(row, single);
    }
    assert_ne!(rows[..8], rows[8..], "each row draws from its own stream");
}
