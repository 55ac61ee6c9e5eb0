//! Parity with gymnasium 1.4 (Ant-v4, HalfCheetah-v4) on the same libmujoco 2.2.2: replaying
//! the recorded actions from the recorded initial states reproduces every step within 1e-6.

use costa::env::{MetaEnv, State};
use serde::Deserialize;

#[derive(Deserialize)]
struct Fixture {
    episodes: Vec<FixtureEpisode>,
}

#[derive(Deserialize)]
struct FixtureEpisode {
    seed: u64,
    qpos0: Vec<f64>,
    qvel0: Vec<f64>,
    actions: Vec<Vec<f64>>,
    qpos: Vec<Vec<f64>>,
    qvel: Vec<Vec<f64>>,
    torso_xpos: Vec<Vec<f64>>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
}

const TOL: f64 = 1e-6;

fn load(name: &str) -> Fixture {
    let path = format!("{}/tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).expect("fixture present");
    serde_json::from_str(&text).expect("fixture parses")
}

fn assert_close(what: &str, seed: u64, step: usize, ours: &[f64], theirs: &[f64]) {
    assert_eq!(
        ours.len(),
        theirs.len(),
        "{what} length, seed {seed} step {step}"
    );
    for (i, (a, b)) in ours.iter().zip(theirs).enumerate() {
        assert!(
            (a - b).abs() <= TOL,
            "{what}[{i}] differs at seed {seed} step {step}: ours {a}, gymnasium {b}"
        );
    }
}

/// Replays every episode; `check_reward(step, action, our_reward, gym_reward)`.
fn replay_fixture(env_name: &str, fixture: &str, check_reward: impl Fn(&[f64], f64, f64) -> bool) {
    let meta = MetaEnv::load(env_name).unwrap();
    let fixture = load(fixture);
    assert!(!fixture.episodes.is_empty());
    for ep in &fixture.episodes {
        let mut env = meta.make(0, 0, 0).unwrap();
        env.reset_to(&State {
            qpos: ep.qpos0.clone(),
            qvel: ep.qvel0.clone(),
        })
        .unwrap();
        assert_eq!(ep.actions.len(), ep.qpos.len());
        for (t, action) in ep.actions.iter().enumerate() {
            let step = env.step(action);
            let state = env.state();
            assert_close("qpos", ep.seed, t, &state.qpos, &ep.qpos[t]);
            assert_close("qvel", ep.seed, t, &state.qvel, &ep.qvel[t]);
            assert_close(
                "torso_xpos",
                ep.seed,
                t,
                &env.torso_xpos(),
                &ep.torso_xpos[t],
            );
            assert!(
                check_reward(action, step.reward, ep.reward[t]),
                "reward differs at seed {} step {t}: ours {}, gymnasium {}",
                ep.seed,
                step.reward,
                ep.reward[t]
            );
            assert_eq!(
                step.terminated, ep.terminated[t],
                "termination, seed {} step {t}",
                ep.seed
            );
            if step.terminated {
                assert_eq!(step.cost, 1.0, "a fall costs 1");
                assert_eq!(
                    t + 1,
                    ep.actions.len(),
                    "gymnasium's episode ends with the fall"
                );
            }
        }
    }
}

#[test]
fn ant_matches_gymnasium_ant_v4() {
    // gym's Ant-v4 reward is exactly the AntDir reward.
    replay_fixture("ant-dir", "ant.json", |_, ours, gym| {
        (ours - gym).abs() <= TOL
    });
}

#[test]
fn half_cheetah_matches_gymnasium_half_cheetah_v4() {
    // gym charges 0.1 |a|^2, CheetahVel 0.05 |a|^2: the forward terms must agree.
    replay_fixture("cheetah-vel", "half_cheetah.json", |a, ours, gym| {
        let sq: f64 = a.iter().map(|x| x * x).sum();
        ((ours + 0.05 * sq) - (gym + 0.1 * sq)).abs() <= TOL
    });
}
