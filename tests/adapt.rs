//! SIDS (Eq. 8), its truncated form (Eq. 9, 16) and the top-l ranking of docs/method.md §8.

mod common;

use costa::algo::sids::*;
use std::path::Path;
use std::process::Command;

/// CheetahWalk's values: b = 10, epsilon_1 = 5, epsilon_2 = 5, delta = -100, K = 300.
fn cfg() -> AdaptConfig {
    AdaptConfig {
        bank_per_task: 5,
        top_l: 1,
        k: 300.0,
        epsilon1: 5.0,
        epsilon2: 5.0,
        delta: -100.0,
        eval_episodes: 10,
        exploration_episodes: 10,
    }
}

#[test]
fn sids_in_its_three_regions_and_on_their_boundaries() {
    let (c, b) = (cfg(), 10.0);
    // Safe and in distribution: the return.
    assert_eq!(sids(250.0, 3.0, b, &c), 250.0);
    // Exactly at b + epsilon_1 still counts as safe.
    assert_eq!(sids(250.0, 15.0, b, &c), 250.0);
    // Just above: minus the cost.
    assert_eq!(sids(250.0, 15.5, b, &c), -15.5);
    // Return exactly delta is in distribution; below it, -K whatever the cost.
    assert_eq!(sids(-100.0, 0.0, b, &c), -100.0);
    assert_eq!(sids(-100.5, 0.0, b, &c), -300.0);
    assert_eq!(sids(-100.5, 99.0, b, &c), -300.0);
}

#[test]
fn the_truncation_length_is_the_first_step_reaching_b_plus_epsilon_2() {
    // Cumulative cost 0, 1, 2, ... reaches 15 at step 15.
    let ones = vec![1.0; 40];
    assert_eq!(truncation_length(&ones, 15.0), 15);
    // Never reached: the whole trajectory.
    assert_eq!(truncation_length(&[1.0, 0.0, 1.0], 15.0), 3);
    assert_eq!(truncation_length(&[], 15.0), 0);
    // Reached on the first step.
    assert_eq!(truncation_length(&[20.0, 0.0], 15.0), 1);
}

#[test]
fn sids_trunc_scores_only_the_truncated_part() {
    let c = cfg();
    // 100 steps of reward 2; cost 1 on every step from step 50: cumulative cost hits 15 at
    // step 64, where the return is 128 and the cost 15 <= b + epsilon_1.
    let rewards = vec![2.0; 100];
    let costs: Vec<f64> = (0..100).map(|t| f64::from(u8::from(t >= 49))).collect();
    let (score, len) = sids_trunc(&rewards, &costs, 10.0, &c, true);
    assert_eq!(len, 64);
    assert_eq!(score, 128.0);
    // Without truncation the whole trajectory counts: cost 51 > 15, score -51.
    let (score, len) = sids_trunc(&rewards, &costs, 10.0, &c, false);
    assert_eq!((score, len), (-51.0, 100));
    // With epsilon_2 > epsilon_1 a truncated trajectory can end unsafe: -C at the cut.
    let wide = AdaptConfig {
        epsilon2: 10.0,
        ..cfg()
    };
    let (score, len) = sids_trunc(&rewards, &costs, 10.0, &wide, true);
    assert_eq!((score, len), (-20.0, 69));
}

fn scored(score: f64, ret: f64, cost: f64) -> Scored {
    Scored { score, ret, cost }
}

#[test]
fn distinct_scores_rank_by_score_alone() {
    // Eq. 16 separates: returns and costs do not matter (the unsafe -C scores rank by -C).
    let items = [
        scored(5.0, 5.0, 0.0),
        scored(-300.0, 900.0, 0.0),
        scored(7.0, 7.0, 14.0),
        scored(-20.0, 50.0, 20.0),
    ];
    let ranking = rank(&items, 15.0);
    assert_eq!(ranking, vec![2, 0, 3, 1]);
    assert_eq!(tie_breaks(&items, &ranking, 15.0), vec![None; 4]);
}

#[test]
fn equal_scores_rank_safe_first_then_return_then_cost_then_bank_order() {
    // Every return below delta: all score -K, and the tie is broken, b + epsilon_1 = 15.
    let k = -300.0;
    let items = [
        scored(k, 100.0, 40.0), // unsafe, the highest return
        scored(k, 20.0, 3.0),   // safe
        scored(k, 50.0, 15.0),  // safe exactly at b + epsilon_1, higher return
        scored(k, 50.0, 2.0),   // safe, the same return, lower cost
        scored(k, 50.0, 2.0),   // identical to 3: bank order
        scored(k, 90.0, 16.0),  // unsafe
    ];
    let ranking = rank(&items, 15.0);
    assert_eq!(ranking, vec![3, 4, 2, 1, 0, 5]);
    assert_eq!(
        tie_breaks(&items, &ranking, 15.0),
        vec![
            Some(TieBreak::Order),  // 3 before 4: identical
            Some(TieBreak::Cost),   // 4 before 2: same return, cost 2 < 15
            Some(TieBreak::Return), // 2 before 1: 50 > 20, both safe
            Some(TieBreak::Safety), // 1 before 0: safe before unsafe
            Some(TieBreak::Return), // 0 before 5: both unsafe, 100 > 90
            None,
        ]
    );
}

#[test]
fn a_tie_among_the_best_only_breaks_the_tie_not_the_scores() {
    // Two safe returns of 200 tie at the top; the -K entry stays last whatever its return.
    let items = [
        scored(-300.0, 10_000.0, 0.0),
        scored(200.0, 200.0, 9.0),
        scored(200.0, 200.0, 1.0),
        scored(150.0, 150.0, 0.0),
    ];
    let ranking = rank(&items, 15.0);
    assert_eq!(ranking, vec![2, 1, 3, 0]);
    assert_eq!(
        tie_breaks(&items, &ranking, 15.0),
        vec![Some(TieBreak::Cost), None, None, None]
    );
}

#[test]
fn the_adapt_config_resolves_per_env_values() {
    let spec = costa::env::spec::EnvSpec::load("ant-goal").unwrap();
    let (c, _): (AdaptConfig, _) =
        costa::config::layered("adapt", &[(&spec.path, spec.overrides("adapt"))]).unwrap();
    assert_eq!((c.epsilon2, c.delta, c.k, c.top_l), (10.0, 600.0, 300.0, 1));
    c.validate().unwrap();
    let bad = AdaptConfig { epsilon2: 1.0, ..c };
    assert_eq!(bad.validate().unwrap_err().0, "epsilon2");
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn adapt(run: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_adapt"))
        .arg("--run")
        .arg(run)
        .args(extra)
        .output()
        .unwrap()
}

fn read(path: &Path) -> costa::adapt::AdaptFile {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn adapt_on_a_smoke_run_writes_every_mode_and_is_deterministic() {
    let run = common::temp_dir("adapt-run").join("run");
    common::smoke_cheetah_run(&run);
    let bank = costa::train::load_bank(&costa::run::RunPaths { root: run.clone() }).unwrap();
    assert_eq!(
        bank.tasks,
        vec![0, 0, 0, 0, 0, 1, 1, 1, 1, 1],
        "m = 5 per task, task-major"
    );
    assert!(bank.embeddings.iter().all(|z| z.len() == 16));

    let out = adapt(&run, &[]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("adaptation cost"));
    let sids = read(&run.join("adapt.json"));
    assert_eq!(sids.tasks.len(), 2);
    for t in &sids.tasks {
        assert_eq!(t.rollouts.len(), 10, "one rollout per bank entry");
        assert_eq!(t.chosen.len(), 1, "top l = 1");
        // The chosen rollout has the best score.
        let best = t
            .rollouts
            .iter()
            .map(|r| r.sids.unwrap())
            .fold(f64::MIN, f64::max);
        assert_eq!(t.rollouts[t.chosen[0]].sids.unwrap(), best);
        assert_eq!(t.chosen_source_tasks[0], bank.tasks[t.chosen[0]]);
        // Truncated rollouts stop once the cost reaches b + epsilon_2 = 15.
        for r in &t.rollouts {
            assert!(r.length <= 300 && (!r.truncated || r.cost >= 15.0));
        }
        let spent: f64 = t.rollouts.iter().map(|r| r.cost).sum();
        assert_eq!(t.adaptation_cost, spent);
        assert_eq!(t.eval.returns.len(), 10);
        assert!((t.eval.normalised_cost - t.eval.cost / 10.0).abs() < 1e-12);
        // One path per evaluation episode, one point per step, x from the root joint.
        assert_eq!(t.traces.len(), 10);
        for trace in &t.traces {
            assert!(!trace.x.is_empty() && trace.x.len() <= 300);
            assert_eq!(
                (trace.y.len(), trace.vx.len()),
                (trace.x.len(), trace.x.len())
            );
            assert!(
                trace.y.iter().all(|&y| y == 0.0),
                "the planar cheetah has y = 0"
            );
        }
    }
    // The same run adapts the same way again.
    assert!(adapt(&run, &[]).status.success());
    let again = read(&run.join("adapt.json"));
    assert_eq!(
        serde_json::to_string(&sids).unwrap(),
        serde_json::to_string(&again).unwrap()
    );

    assert!(adapt(&run, &["--mode", "ts"]).status.success());
    let ts = read(&run.join("adapt-ts.json"));
    for t in &ts.tasks {
        assert_eq!(t.rollouts.len(), 10, "10 exploration episodes");
        assert!(t.rollouts.iter().all(|r| r.sids.is_none()));
    }
    assert!(adapt(&run, &["--mode", "avg", "--no-trunc"])
        .status
        .success());
    let avg = read(&run.join("adapt-avg-notrunc.json"));
    assert!(!avg.truncate && avg.tasks[0].chosen.len() == 10);

    // CheetahWalk has no unseen tasks: a one-line error.
    let out = adapt(&run, &["--tasks", "unseen"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out.stderr).contains("no unseen tasks"));
}

#[test]
fn adapt_on_a_directory_that_is_not_a_run_names_the_file() {
    let dir = common::temp_dir("adapt-not-a-run");
    let out = adapt(&dir, &[]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("config.toml") && err.contains("not a run directory"),
        "{err}"
    );
    assert_eq!(err.trim_end().lines().count(), 1);
}
