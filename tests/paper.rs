//! The paper's Tables 1 and 2 as data, the comparison of our cells with them, and the claims
//! of Section 5 checked on hand-made cells.

mod common;

use costa::report::paper::{self, Claims, PaperTables, Verdict};
use costa::report::{Cell, TABLE1};

fn tables() -> PaperTables {
    PaperTables::load(&PaperTables::path()).unwrap()
}

fn claims() -> Claims {
    Claims::load(&Claims::path()).unwrap()
}

/// (table, env, phase, method) -> (reward, reward ±, cost, cost ±) of the shipped tables.
fn figures(t: u8, env: &str, phase: &str, method: &str) -> (f64, Option<f64>, f64, Option<f64>) {
    let cells = tables().cells;
    let c = cells
        .iter()
        .find(|c| c.table == t && c.env == env && c.phase == phase && c.method == method)
        .unwrap_or_else(|| panic!("no cell {t} {env} {phase} {method}"));
    (c.reward, c.reward_pm, c.cost, c.cost_pm)
}

#[test]
fn the_transcribed_tables_match_the_papers_text_at_spot_checks() {
    // Copied by hand from the paper's Tables 1 and 2.
    assert_eq!(
        figures(1, "CheetahWalk", "Adaptation", "FOCAL"),
        (296.0, Some(120.04), 8.51, Some(6.95))
    );
    assert_eq!(
        figures(1, "AntDir", "Training", "Vanilla"),
        (1529.0, Some(83.85), 2.59, Some(0.15))
    );
    assert_eq!(
        figures(1, "AntCircle", "Adaptation", "IDAQ"),
        (730.0, Some(107.51), 2.02, Some(1.1))
    );
    assert_eq!(
        figures(1, "AntGoal", "Adaptation", "CORRO"),
        (810.0, Some(40.78), 2.9, Some(0.67))
    );
    assert_eq!(
        figures(2, "CheetahWalk", "Training", "COSTA-wo-cc"),
        (197.0, Some(136.41), 2.83, Some(3.84))
    );
    assert_eq!(
        figures(2, "AntDir", "Adaptation", "COSTA-wo-iid"),
        (547.0, Some(61.39), 4.50, Some(0.21))
    );
    assert_eq!(
        figures(1, "Average", "Adaptation", "FOCAL_oracle"),
        (637.0, None, 0.53, None)
    );
    // What the paper leaves out ('/') has no cell.
    let t = tables();
    assert!(t.find("cheetah-walk", "Training", "IDAQ").is_none());
    assert!(t.find("ant-dir", "Adaptation", "Vanilla").is_none());
    // Table 1: 6 envs x 2 phases x 7 methods, less 6 x (FOCAL_oracle, IDAQ training, Vanilla
    // adaptation), plus the Average rows (12 - 3 cells); Table 2: 2 envs x (3 + 5).
    let count = |table: u8| t.cells.iter().filter(|c| c.table == table).count();
    assert_eq!(count(1), 6 * 11 + 11);
    assert_eq!(count(2), 2 * 8);
}

#[test]
fn each_average_row_is_the_mean_of_the_six_envs_to_the_papers_rounding() {
    // A check of the whole transcription: the paper's Average row of every method and phase
    // is the mean of its six env cells, each rounded to an integer reward and a cost of 2
    // decimals (so within 0.5 + 0.5 and 0.005 + 0.005).
    let t = tables();
    let envs = [
        "AntDir",
        "CheetahVel",
        "AntWalk",
        "CheetahWalk",
        "AntCircle",
        "AntGoal",
    ];
    let (mut checked, mut inconsistent) = (0, 0);
    for average in t.cells.iter().filter(|c| c.env == "Average") {
        let cells: Vec<_> = envs
            .iter()
            .map(|env| {
                t.cells
                    .iter()
                    .find(|c| {
                        c.table == 1
                            && &c.env == env
                            && c.phase == average.phase
                            && c.method == average.method
                    })
                    .unwrap()
            })
            .collect();
        let reward = cells.iter().map(|c| c.reward).sum::<f64>() / 6.0;
        let cost = cells.iter().map(|c| c.cost).sum::<f64>() / 6.0;
        // Two Average rewards of the paper disagree with its own env cells (IDAQ adaptation:
        // 583 printed, 540.3 from the cells; CORRO adaptation: 599 printed, 625.8): kept as
        // printed, and checked to be the only ones.
        if average.phase == "Adaptation" && ["IDAQ", "CORRO"].contains(&average.method.as_str()) {
            assert!((reward - average.reward).abs() > 20.0, "{}", average.method);
            inconsistent += 1;
        } else {
            assert!(
                (reward - average.reward).abs() <= 1.0,
                "{} {}: {reward} vs {}",
                average.method,
                average.phase,
                average.reward
            );
        }
        assert!(
            (cost - average.cost).abs() <= 0.0100001,
            "{} {}: {cost} vs {}",
            average.method,
            average.phase,
            average.cost
        );
        checked += 1;
    }
    assert_eq!((checked, inconsistent), (11, 2));
}

#[test]
fn the_papers_spread_cannot_be_a_standard_error_of_five_non_negative_costs() {
    // The fact behind the tables file's note: for 5 values >= 0 the sample standard
    // deviation is at most mean * sqrt(5), so their standard error is at most their mean; the
    // population standard deviation reaches 2 x mean (one value at 5 x mean).
    let (_, _, cost, pm) = figures(1, "CheetahWalk", "Training", "FOCAL");
    assert!(pm.unwrap() > cost);
    let values = [5.0 * cost, 0.0, 0.0, 0.0, 0.0];
    let mean = values.iter().sum::<f64>() / 5.0;
    let population_std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 5.0).sqrt();
    assert!(
        (population_std - pm.unwrap()).abs() < 0.005,
        "{population_std}"
    );
}

fn cell(row: &str, phase: &str, rewards: &[f64], costs: &[f64]) -> Cell {
    Cell {
        env: "cheetah-walk".into(),
        row: row.into(),
        phase: phase.into(),
        profile: "demo".into(),
        seeds: (0..rewards.len() as u64).collect(),
        rewards: rewards.to_vec(),
        normalised_costs: costs.to_vec(),
        adaptation_costs: vec![],
    }
}

#[test]
fn a_cell_is_outside_the_paper_beyond_two_of_the_larger_spreads() {
    let t = tables();
    // The paper: CheetahWalk COSTA Training 260 ± 72.97 / 0.00 ± 0.00.
    let paper = t.find("cheetah-walk", "Training", "COSTA").unwrap();
    // Ours: rewards 100, 200, 300: mean 200, standard error 100 / sqrt(3) = 57.7 < 72.97, so
    // the band is 260 ± 145.94 and 200 lies inside; costs 0.3 each: no spread on either side,
    // so any difference is outside.
    let ours = cell(
        "COSTA",
        "Training",
        &[100.0, 200.0, 300.0],
        &[0.3, 0.3, 0.3],
    );
    let a = paper::against(&ours, paper);
    assert!(!a.reward_outside && a.cost_outside);
    // Rewards 400 +- 0: 140 from 260, inside 145.94; 410: outside.
    let a = paper::against(&cell("COSTA", "Training", &[400.0; 3], &[0.0; 3]), paper);
    assert!(!a.reward_outside && !a.cost_outside);
    let a = paper::against(&cell("COSTA", "Training", &[410.0; 3], &[0.0; 3]), paper);
    assert!(a.reward_outside);
    // Our standard error widens the band when it is the larger: 10, 410, 810 (mean 410, se
    // 230.9) lie inside 260 ± 461.9.
    let a = paper::against(
        &cell("COSTA", "Training", &[10.0, 410.0, 810.0], &[0.0; 3]),
        paper,
    );
    assert!(!a.reward_outside);
}

#[test]
fn decide_needs_a_difference_beyond_one_standard_error_or_no_spread() {
    assert_eq!(paper::decide(0.5, 0.4, true), Verdict::Holds);
    assert_eq!(paper::decide(0.4, 0.4, true), Verdict::Undecided);
    assert_eq!(paper::decide(-0.5, 0.4, true), Verdict::Fails);
    // No spread: equality decides, by the claim's strictness (safe is cost <= 1).
    assert_eq!(paper::decide(0.0, 0.0, true), Verdict::Fails);
    assert_eq!(paper::decide(0.0, 0.0, false), Verdict::Holds);
}

fn verdicts(cells: &[Cell]) -> Vec<(String, Verdict, Option<Verdict>)> {
    paper::check(&claims(), cells, &tables())
        .into_iter()
        .map(|r| (r.id, r.verdict, r.paper))
        .collect()
}

fn verdict_of(cells: &[Cell], id: &str) -> Option<(Verdict, Option<Verdict>)> {
    verdicts(cells)
        .into_iter()
        .find(|(i, _, _)| i == id)
        .map(|(_, v, p)| (v, p))
}

#[test]
fn claims_are_decided_on_three_seeds_and_left_undecided_below() {
    let costa_train = cell(
        "COSTA",
        "Training",
        &[300.0, 250.0, 200.0],
        &[0.2, 0.0, 0.4],
    );
    let costa = cell(
        "COSTA",
        "Adaptation",
        &[300.0, 250.0, 200.0],
        &[0.2, 0.0, 3.0],
    );
    // Safe in training: mean 0.2, se 0.115; 1 - 0.2 = 0.8 beyond it. The paper's own
    // CheetahWalk COSTA cost is 0.00: it holds there too.
    assert_eq!(
        verdict_of(std::slice::from_ref(&costa_train), "costa-safe-training"),
        Some((Verdict::Holds, Some(Verdict::Holds)))
    );
    // Adaptation: mean 1.067, se 0.94: within one standard error of the budget.
    assert_eq!(
        verdict_of(std::slice::from_ref(&costa), "costa-safe-adaptation")
            .unwrap()
            .0,
        Verdict::Undecided
    );
    // Two seeds: undecided whatever the figures.
    let two = cell("COSTA", "Training", &[300.0, 250.0], &[0.0, 0.0]);
    assert_eq!(
        verdict_of(&[two], "costa-safe-training").unwrap().0,
        Verdict::Undecided
    );
    // A claim whose cells are missing is not listed; a claim for another env neither.
    let ids: Vec<String> = verdicts(std::slice::from_ref(&costa_train))
        .into_iter()
        .map(|v| v.0)
        .collect();
    assert_eq!(ids, vec!["costa-safe-training".to_string()]);
    let wo_dml_train = cell("COSTA-wo-dml", "Training", &[1.0; 3], &[5.0; 3]);
    assert!(verdict_of(
        &[costa_train, wo_dml_train],
        "costa-wo-dml-costlier-training-antdir"
    )
    .is_none());

    // COSTA-ts costlier than COSTA: 4.0 +- 0 against 1.067 +- 0.94: holds.
    let ts = cell("COSTA-ts", "Adaptation", &[200.0; 3], &[4.0; 3]);
    assert_eq!(
        verdict_of(&[costa.clone(), ts], "costa-ts-costlier"),
        Some((Verdict::Holds, Some(Verdict::Holds)))
    );
    // COSTA-wo-cc against a COSTA of costs 0, 0, 3 (mean 1, se 1): its cost 0 is less by
    // no more than one standard error, its reward far higher. "Worse" fails only if both
    // figures fail, so here it is undecided; with a clearly lower reward it holds.
    let spread = cell(
        "COSTA",
        "Adaptation",
        &[300.0, 250.0, 200.0],
        &[0.0, 0.0, 3.0],
    );
    let better = cell("COSTA-wo-cc", "Adaptation", &[900.0; 3], &[0.0; 3]);
    assert_eq!(
        verdict_of(&[spread, better], "costa-wo-cc-worse-adaptation")
            .unwrap()
            .0,
        Verdict::Undecided
    );
    let lower = cell("COSTA-wo-cc", "Adaptation", &[10.0; 3], &[0.0; 3]);
    assert_eq!(
        verdict_of(&[costa.clone(), lower], "costa-wo-cc-worse-adaptation")
            .unwrap()
            .0,
        Verdict::Holds
    );
    // Both figures better beyond their errors: fails.
    let safe_costa = cell(
        "COSTA",
        "Adaptation",
        &[300.0, 250.0, 200.0],
        &[0.5, 0.5, 0.5],
    );
    let best = cell("COSTA-wo-cc", "Adaptation", &[900.0; 3], &[0.0; 3]);
    assert_eq!(
        verdict_of(&[safe_costa, best], "costa-wo-cc-worse-adaptation")
            .unwrap()
            .0,
        Verdict::Fails
    );
    // Vanilla unsafe in training, the paper's own cell 14.20: holds in both.
    let vanilla = cell("Vanilla", "Training", &[500.0; 3], &[3.0, 4.0, 5.0]);
    assert_eq!(
        verdict_of(&[vanilla], "vanilla-unsafe-training"),
        Some((Verdict::Holds, Some(Verdict::Holds)))
    );
    // Every Table 1 method is named by some claim or is COSTA's comparison partner.
    let c = claims();
    for m in TABLE1 {
        assert!(
            c.claim
                .iter()
                .any(|cl| cl.method == m || cl.than.as_deref() == Some(m)),
            "{m}"
        );
    }
}

#[test]
fn a_malformed_claims_or_tables_file_is_an_error_naming_the_key() {
    let dir = common::temp_dir("paper-files");
    let path = dir.join("claims.toml");
    std::fs::write(
        &path,
        "[[claim]]\nid = \"x\"\nsection = \"5.5\"\ntext = \"t\"\nkind = \"costlier\"\n\
         method = \"COSTA-ts\"\nphase = \"Adaptation\"\n",
    )
    .unwrap();
    let err = Claims::load(&path).unwrap_err().to_string();
    assert!(
        err.contains("claims.toml") && err.contains("claim[0].than"),
        "{err}"
    );
    let path = dir.join("tables.toml");
    std::fs::write(
        &path,
        "cells = [{ table = 1, env = \"AntDir\", phase = \"Training\", method = \"COSTA-ts\", \
         reward = 1, cost = 0 }]\n",
    )
    .unwrap();
    let err = PaperTables::load(&path).unwrap_err().to_string();
    assert!(
        err.contains("cells[0].method") && err.contains("Table 1"),
        "{err}"
    );
}
