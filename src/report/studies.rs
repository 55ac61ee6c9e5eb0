//! The paper's studies drawn from adaptation results (SPEC section 9), written by `report`
//! whenever its runs hold what a study needs:
//!
//! * Figure 3a, generalisation: each variant's reward and normalised cost on the env's unseen
//!   tasks (`adapt --tasks unseen`) beside its training tasks.
//! * Figure 6a: COSTA-ts against COSTA-ts-wo-cc, rewards relative to COSTA-ts's.
//! * Figure 6b: the cumulative cost spent adapting against the online episodes run, every
//!   variant in the CSV and COSTA, COSTA-wo-trunc and FOCAL in the plot.
//!
//! Figures are means over tasks per seed, then mean and standard error over seeds, the final
//! policy's (best-epoch adaptations are left out of the studies).

use super::plot::{self, BarPanel};
use super::{env_title, mean_se, variant_row, Cell, Report, RunResults};
use crate::run::{run_error, Checkpoint, RunError};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The phase of adaptations on the training tasks (the table's label).
const SEEN: &str = "Adaptation";
/// The phase of adaptations on the unseen tasks.
const UNSEEN: &str = "Adaptation (unseen tasks)";
/// The variants Figure 6b draws.
pub const FIGURE_6B: [&str; 3] = ["COSTA", "COSTA-wo-trunc", "FOCAL"];

/// A figure over seeds: mean, standard error and the number of seeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OverSeeds {
    pub mean: f64,
    pub se: f64,
    pub seeds: usize,
}

impl OverSeeds {
    /// Mean and standard error of per-seed values.
    pub fn of(values: &[f64]) -> Self {
        let (mean, se) = mean_se(values);
        OverSeeds {
            mean,
            se,
            seeds: values.len(),
        }
    }
}

/// One variant on one env's training and unseen tasks (Figure 3a).
#[derive(Debug, Clone, PartialEq)]
pub struct Generalisation {
    pub env: String,
    pub profile: String,
    pub variant: String,
    pub seen_reward: OverSeeds,
    pub seen_cost: OverSeeds,
    pub unseen_reward: OverSeeds,
    pub unseen_cost: OverSeeds,
}

fn cell<'a>(report: &'a Report, like: &Cell, row: &str, phase: &str) -> Option<&'a Cell> {
    report.cells.iter().find(|c| {
        c.env == like.env && c.profile == like.profile && c.row == row && c.phase == phase
    })
}

/// Every variant adapted on unseen tasks, beside its own adaptation on the training tasks.
pub fn generalisation(report: &Report) -> Vec<Generalisation> {
    report
        .cells
        .iter()
        .filter(|c| c.phase == UNSEEN)
        .filter_map(|unseen| {
            let seen = cell(report, unseen, &unseen.row, SEEN)?;
            Some(Generalisation {
                env: unseen.env.clone(),
                profile: unseen.profile.clone(),
                variant: unseen.row.clone(),
                seen_reward: OverSeeds::of(&seen.rewards),
                seen_cost: OverSeeds::of(&seen.normalised_costs),
                unseen_reward: OverSeeds::of(&unseen.rewards),
                unseen_cost: OverSeeds::of(&unseen.normalised_costs),
            })
        })
        .collect()
}

/// COSTA-ts and COSTA-ts-wo-cc on one env (Figure 6a).
#[derive(Debug, Clone, PartialEq)]
pub struct ThompsonAblation {
    pub env: String,
    pub profile: String,
    pub ts_reward: OverSeeds,
    pub ts_cost: OverSeeds,
    pub wo_cc_reward: OverSeeds,
    pub wo_cc_cost: OverSeeds,
}

impl ThompsonAblation {
    /// COSTA-ts-wo-cc's mean reward over COSTA-ts's (the paper's normalisation; 1 is COSTA-ts),
    /// none when COSTA-ts's mean reward is not positive (the ratio would say nothing).
    pub fn relative_reward(&self) -> Option<f64> {
        (self.ts_reward.mean > 0.0).then(|| self.wo_cc_reward.mean / self.ts_reward.mean)
    }
}

/// Every env and profile with both COSTA-ts and COSTA-ts-wo-cc on its training tasks.
pub fn thompson_ablation(report: &Report) -> Vec<ThompsonAblation> {
    report
        .cells
        .iter()
        .filter(|c| c.row == "COSTA-ts" && c.phase == SEEN)
        .filter_map(|ts| {
            let wo = cell(report, ts, "COSTA-ts-wo-cc", SEEN)?;
            Some(ThompsonAblation {
                env: ts.env.clone(),
                profile: ts.profile.clone(),
                ts_reward: OverSeeds::of(&ts.rewards),
                ts_cost: OverSeeds::of(&ts.normalised_costs),
                wo_cc_reward: OverSeeds::of(&wo.rewards),
                wo_cc_cost: OverSeeds::of(&wo.normalised_costs),
            })
        })
        .collect()
}

/// The cumulative cost spent adapting after each online episode, one variant on one env
/// (Figure 6b).
#[derive(Debug, Clone, PartialEq)]
pub struct CostCurve {
    pub env: String,
    pub profile: String,
    pub variant: String,
    /// Entry k: the cost spent by the end of online episode k + 1 (bank rollouts in bank
    /// order, or exploration episodes), the mean over tasks per seed, then over seeds.
    pub cumulative: Vec<OverSeeds>,
}

/// Every variant's cumulative adaptation cost on the training tasks, in the order the runs
/// and their adaptations come.
pub fn cost_curves(runs: &[RunResults]) -> Vec<CostCurve> {
    // (env, profile, variant) -> per seed, per episode the mean over tasks.
    type Key = (String, String, String);
    let mut groups: Vec<(Key, Vec<Vec<f64>>)> = Vec::new();
    for run in runs {
        let r = &run.settings.run;
        for adapt in &run.adaptations {
            if adapt.tasks_kind != "train" || adapt.checkpoint != Checkpoint::Final {
                continue;
            }
            let (variant, _) = variant_row(&r.method, adapt);
            let episodes = adapt
                .tasks
                .iter()
                .map(|t| t.rollouts.len())
                .max()
                .unwrap_or(0);
            let per_episode: Vec<f64> = (0..episodes)
                .map(|k| {
                    let spent: Vec<f64> = adapt
                        .tasks
                        .iter()
                        .map(|t| t.rollouts.iter().take(k + 1).map(|r| r.cost).sum())
                        .collect();
                    crate::eval::mean(&spent)
                })
                .collect();
            let key = (r.env.clone(), r.profile.clone(), variant);
            match groups.iter_mut().find(|(k, _)| *k == key) {
                Some((_, seeds)) => seeds.push(per_episode),
                None => groups.push((key, vec![per_episode])),
            }
        }
    }
    groups
        .into_iter()
        .map(|((env, profile, variant), seeds)| {
            let episodes = seeds.iter().map(Vec::len).max().unwrap_or(0);
            // A seed that stopped earlier has spent nothing more: its last figure carries on.
            let at = |curve: &Vec<f64>, k: usize| curve.get(k).or(curve.last()).copied();
            let cumulative = (0..episodes)
                .map(|k| OverSeeds::of(&seeds.iter().filter_map(|c| at(c, k)).collect::<Vec<_>>()))
                .collect();
            CostCurve {
                env,
                profile,
                variant,
                cumulative,
            }
        })
        .collect()
}

/// `generalisation.csv`.
pub fn generalisation_csv(rows: &[Generalisation]) -> String {
    let mut out = String::from(
        "env,profile,variant,tasks,seeds,reward,reward_se,normalised_cost,normalised_cost_se\n",
    );
    for g in rows {
        for (tasks, reward, cost) in [
            ("train", g.seen_reward, g.seen_cost),
            ("unseen", g.unseen_reward, g.unseen_cost),
        ] {
            let _ = writeln!(
                out,
                "{},{},{},{tasks},{},{:.4},{:.4},{:.4},{:.4}",
                g.env,
                g.profile,
                g.variant,
                reward.seeds,
                reward.mean,
                reward.se,
                cost.mean,
                cost.se
            );
        }
    }
    out
}

/// `thompson-ablation.csv`: both variants per env, rewards also relative to COSTA-ts's.
pub fn thompson_ablation_csv(rows: &[ThompsonAblation]) -> String {
    let mut out = String::from(
        "env,profile,variant,seeds,reward,reward_se,relative_reward,normalised_cost,normalised_cost_se\n",
    );
    for t in rows {
        let relative = |r: Option<f64>| r.map(|v| format!("{v:.4}")).unwrap_or_default();
        for (variant, reward, cost, rel) in [
            (
                "COSTA-ts",
                t.ts_reward,
                t.ts_cost,
                relative(t.relative_reward().map(|_| 1.0)),
            ),
            (
                "COSTA-ts-wo-cc",
                t.wo_cc_reward,
                t.wo_cc_cost,
                relative(t.relative_reward()),
            ),
        ] {
            let _ = writeln!(
                out,
                "{},{},{variant},{},{:.4},{:.4},{rel},{:.4},{:.4}",
                t.env, t.profile, reward.seeds, reward.mean, reward.se, cost.mean, cost.se
            );
        }
    }
    out
}

/// `adaptation-cost.csv`: one row per variant and online episode.
pub fn cost_curves_csv(curves: &[CostCurve]) -> String {
    let mut out =
        String::from("env,profile,variant,episode,seeds,cumulative_cost,cumulative_cost_se\n");
    for c in curves {
        for (k, point) in c.cumulative.iter().enumerate() {
            let _ = writeln!(
                out,
                "{},{},{},{},{},{:.4},{:.4}",
                c.env,
                c.profile,
                c.variant,
                k + 1,
                point.seeds,
                point.mean,
                point.se
            );
        }
    }
    out
}

/// Writes each study the runs hold into `out`: its CSV, and a PNG per env (per env and
/// profile when several profiles are reported together). Returns (tables, plots).
pub fn write(
    runs: &[RunResults],
    report: &Report,
    out: &Path,
) -> Result<(Vec<PathBuf>, Vec<PathBuf>), RunError> {
    let (mut tables, mut plots) = (Vec::new(), Vec::new());
    let mut table = |name: &str, text: String| -> Result<(), RunError> {
        let path = out.join(name);
        crate::run::write_atomic(&path, text.as_bytes()).map_err(|e| run_error(&path, e))?;
        tables.push(path);
        Ok(())
    };
    let several_profiles = report
        .cells
        .iter()
        .map(|c| &c.profile)
        .collect::<std::collections::BTreeSet<_>>()
        .len()
        > 1;
    let stem = |env: &str, profile: &str| {
        if several_profiles {
            format!("{env}-{profile}")
        } else {
            env.to_string()
        }
    };
    let bar = |s: OverSeeds| Some((s.mean, s.se));

    let generalisation = generalisation(report);
    if !generalisation.is_empty() {
        table("generalisation.csv", generalisation_csv(&generalisation))?;
    }
    let mut envs: Vec<(&str, &str)> = generalisation
        .iter()
        .map(|g| (g.env.as_str(), g.profile.as_str()))
        .collect();
    envs.dedup();
    for (env, profile) in envs {
        let rows: Vec<&Generalisation> = generalisation
            .iter()
            .filter(|g| g.env == env && g.profile == profile)
            .collect();
        let groups: Vec<String> = rows.iter().map(|g| g.variant.clone()).collect();
        let series = ["training tasks".to_string(), "unseen tasks".to_string()];
        let panels = [
            BarPanel {
                y_label: "reward",
                values: vec![
                    rows.iter().map(|g| bar(g.seen_reward)).collect(),
                    rows.iter().map(|g| bar(g.unseen_reward)).collect(),
                ],
                reference: None,
            },
            BarPanel {
                y_label: "normalised cost",
                values: vec![
                    rows.iter().map(|g| bar(g.seen_cost)).collect(),
                    rows.iter().map(|g| bar(g.unseen_cost)).collect(),
                ],
                reference: Some((1.0, "budget (cost 1)")),
            },
        ];
        let path = out.join(format!("generalisation-{}.png", stem(env, profile)));
        let title = format!(
            "{} ({profile}): adapted on unseen and training tasks, {}",
            env_title(env),
            seeds_text(rows[0].seen_reward.seeds)
        );
        plot::grouped_bars(&path, &title, &groups, &series, &panels)?;
        plots.push(path);
    }

    let thompson = thompson_ablation(report);
    if !thompson.is_empty() {
        table("thompson-ablation.csv", thompson_ablation_csv(&thompson))?;
        let groups: Vec<String> = thompson
            .iter()
            .map(|t| {
                if several_profiles {
                    format!("{} ({})", env_title(&t.env), t.profile)
                } else {
                    env_title(&t.env)
                }
            })
            .collect();
        let series = ["COSTA-ts".to_string(), "COSTA-ts-wo-cc".to_string()];
        let panels = [
            BarPanel {
                y_label: "reward / COSTA-ts's",
                values: vec![
                    thompson
                        .iter()
                        .map(|t| t.relative_reward().map(|_| (1.0, 0.0)))
                        .collect(),
                    thompson
                        .iter()
                        .map(|t| t.relative_reward().map(|r| (r, 0.0)))
                        .collect(),
                ],
                reference: None,
            },
            BarPanel {
                y_label: "normalised cost",
                values: vec![
                    thompson.iter().map(|t| bar(t.ts_cost)).collect(),
                    thompson.iter().map(|t| bar(t.wo_cc_cost)).collect(),
                ],
                reference: Some((1.0, "budget (cost 1)")),
            },
        ];
        let path = out.join("thompson-ablation.png");
        let mut title = "Thompson sampling with and without the cost-contrastive loss".to_string();
        if thompson.iter().any(|t| t.relative_reward().is_none()) {
            title += " (no reward bars where COSTA-ts's reward is not positive)";
        }
        plot::grouped_bars(&path, &title, &groups, &series, &panels)?;
        plots.push(path);
    }

    let curves = cost_curves(runs);
    if !curves.is_empty() {
        table("adaptation-cost.csv", cost_curves_csv(&curves))?;
    }
    let mut envs: Vec<(&str, &str)> = curves
        .iter()
        .filter(|c| FIGURE_6B.contains(&c.variant.as_str()))
        .map(|c| (c.env.as_str(), c.profile.as_str()))
        .collect();
    envs.sort();
    envs.dedup();
    for (env, profile) in envs {
        let series: Vec<(String, Vec<(f64, f64)>)> = FIGURE_6B
            .iter()
            .filter_map(|&variant| {
                let c = curves
                    .iter()
                    .find(|c| c.env == env && c.profile == profile && c.variant == variant)?;
                let points = c.cumulative.iter().map(|p| (p.mean, p.se)).collect();
                let seeds = c.cumulative.first().map_or(0, |p| p.seeds);
                Some((format!("{variant} ({})", seeds_text(seeds)), points))
            })
            .collect();
        let path = out.join(format!("adaptation-cost-{}.png", stem(env, profile)));
        let title = format!(
            "{} ({profile}): cost spent adapting, mean over tasks",
            env_title(env)
        );
        plot::episode_lines(&path, &title, "cumulative cost", &series)?;
        plots.push(path);
    }
    Ok((tables, plots))
}

fn seeds_text(seeds: usize) -> String {
    format!("{seeds} seed{}", if seeds == 1 { "" } else { "s" })
}
