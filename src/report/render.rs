//! The report's text: Table 1 and Table 2 as markdown and CSV beside the paper's figures, the
//! claims, and the per-task adaptation outcomes.

use super::{
    env_title, mean_se, mean_std, outside_mark, paper, paper_has_none, Report, TABLE1, TABLE2,
};
use std::fmt::Write as _;

impl Report {
    /// Envs in order of first appearance.
    fn envs(&self) -> Vec<String> {
        let mut envs: Vec<String> = Vec::new();
        for c in &self.cells {
            if !envs.contains(&c.env) {
                envs.push(c.env.clone());
            }
        }
        envs
    }

    /// One table as markdown: a row per env and phase, a column per method of `columns` that
    /// has a cell, each cell `reward / normalised cost` (mean ± standard error over seeds, n
    /// seeds);
    /// unsafe cells (mean cost > 1) are marked, '/' where the paper has no figure.
    fn method_table(&self, columns: &[&str], phases: &dyn Fn(&str) -> bool) -> String {
        let present: Vec<&str> = columns
            .iter()
            .copied()
            .filter(|m| self.cells.iter().any(|c| c.row == *m && phases(&c.phase)))
            .collect();
        if present.is_empty() {
            return String::new();
        }
        let envs = self.envs();
        let mut rows: Vec<(String, String, String)> = Vec::new();
        for env in &envs {
            for c in self
                .cells
                .iter()
                .filter(|c| &c.env == env && phases(&c.phase))
            {
                let key = (c.env.clone(), c.phase.clone(), c.profile.clone());
                if present.contains(&c.row.as_str()) && !rows.contains(&key) {
                    rows.push(key);
                }
            }
        }
        rows.sort_by_key(|(env, phase, profile)| {
            (
                envs.iter().position(|e| e == env),
                !phase.starts_with("Training"),
                phase.clone(),
                profile.clone(),
            )
        });
        let mut md = String::from("| Env | Phase |");
        for m in &present {
            let _ = write!(md, " {m} |");
        }
        md += "\n|---|---|";
        md += &"---:|".repeat(present.len());
        md += "\n";
        let several_profiles = self.profiles().len() > 1;
        for (env, phase, profile) in &rows {
            let env_label = if several_profiles {
                format!("{} [{profile}]", env_title(env))
            } else {
                env_title(env)
            };
            let _ = write!(md, "| {env_label} | {phase} |");
            for m in &present {
                let cell = self.cells.iter().find(|c| {
                    &c.env == env && c.row == *m && &c.phase == phase && &c.profile == profile
                });
                match cell {
                    Some(c) => {
                        let (r, rs) = mean_se(&c.rewards);
                        let (k, ks) = mean_se(&c.normalised_costs);
                        let mark = if c.safe() { "" } else { " (unsafe)" };
                        let _ = write!(
                            md,
                            " {r:.1} ± {rs:.1} / {k:.2} ± {ks:.2}{mark} (n={})",
                            c.seeds.len()
                        );
                        match self.paper.find(env, phase, m) {
                            Some(p) => {
                                let pm = |v: Option<f64>| {
                                    v.map_or(String::new(), |v| format!(" ± {v:.2}"))
                                };
                                let _ = write!(
                                    md,
                                    " \\| paper {}{} / {:.2}{}{} |",
                                    p.reward,
                                    pm(p.reward_pm),
                                    p.cost,
                                    pm(p.cost_pm),
                                    outside_mark(paper::against(c, p))
                                );
                            }
                            None => md += " |",
                        }
                    }
                    None if paper_has_none(m, phase) => md += " / |",
                    None => md += " – |",
                }
            }
            md += "\n";
        }
        md
    }

    /// Profiles of the cells, sorted.
    fn profiles(&self) -> Vec<&str> {
        let mut p: Vec<&str> = self.cells.iter().map(|c| c.profile.as_str()).collect();
        p.sort();
        p.dedup();
        p
    }

    /// Table 1 (methods), Table 2 (COSTA's ablations, adaptation) and any other variant, as
    /// markdown, then the per-task outcomes.
    pub fn markdown(&self) -> String {
        let mut md = String::new();
        let _ = writeln!(
            md,
            "Each cell: reward / normalised cost (episode cost / b; safe iff <= 1), mean ± \
             standard error (sample std / sqrt(n)) over n seeds of the mean over tasks and \
             evaluation episodes; '/' where the \
             paper has no figure, '–' where no run gave one. Beside ours, `paper`: the paper's \
             mean ± its spread (a population std over its 5 seeds at its own budget, \
             assets/paper/tables.toml); \"outside\" marks a mean of ours beyond the paper's \
             mean ± 2 x the larger of our standard error and the paper's spread. \
             Profile{} {}.\n",
            if self.profiles().len() > 1 { "s" } else { "" },
            self.profiles().join(", ")
        );
        let table1 = self.method_table(&TABLE1, &|_| true);
        if !table1.is_empty() {
            md += "Table 1: methods.\n\n";
            md += &table1;
        }
        let table2 = self.method_table(&TABLE2, &|_| true);
        if !table2.is_empty() {
            md += "\nTable 2: COSTA's ablations.\n\n";
            md += &table2;
        }
        let others: Vec<&str> = {
            let mut o: Vec<&str> = self
                .cells
                .iter()
                .map(|c| c.row.as_str())
                .filter(|r| !TABLE1.contains(r) && !TABLE2.contains(r))
                .collect();
            o.sort();
            o.dedup();
            o
        };
        if !others.is_empty() {
            md += "\nOther variants.\n\n";
            md += &self.method_table(&others, &|_| true);
        }
        md += "\nPer task and seed: the chosen bank entries (their source training task), the \
               training task whose offline embeddings (the mean of its bank entries) lie \
               nearest to the deployed z*, the cost spent while adapting, the evaluation \
               (reward, the DSRL normalised reward against the task's offline data, \
               normalised cost) and the share of safe evaluation episodes (cost <= b).\n\n";
        md += "| Env | Method | Phase | Seed | Task | Chosen (source task) | True task chosen | \
               Nearest task to z* | Adaptation cost | Reward | Normalised reward | \
               Normalised cost | Safe episodes |\n\
               |---|---|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|\n";
        let or_dash = |v: Option<String>| v.unwrap_or_else(|| "–".into());
        for t in &self.tasks {
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {} | {:.2}{} | {:.2} |",
                env_title(&t.env),
                t.row,
                t.phase,
                t.seed,
                t.task,
                or_dash(
                    (!t.chosen.is_empty())
                        .then(|| crate::adapt::chosen_label(&t.chosen, &t.chosen_source_tasks))
                ),
                match t.true_task_chosen {
                    Some(true) => "yes",
                    Some(false) => "no",
                    None => "–",
                },
                or_dash(t.nearest_task.map(|n| n.to_string())),
                or_dash(t.adaptation_cost.map(|c| format!("{c:.1}"))),
                t.reward,
                or_dash(t.normalised_reward.map(|r| format!("{r:.2}"))),
                t.normalised_cost,
                if t.normalised_cost <= 1.0 {
                    ""
                } else {
                    " (unsafe)"
                },
                t.safe_share
            );
        }
        md
    }

    /// Table 1 as CSV, one line per cell.
    pub fn table_csv(&self) -> String {
        let mut csv = String::from(
            "env,method,phase,profile,seeds,reward_mean,reward_std,reward_se,\
             normalised_cost_mean,normalised_cost_std,normalised_cost_se,safe,\
             adaptation_cost_mean,paper_reward,paper_reward_pm,paper_cost,paper_cost_pm,\
             reward_outside_paper,cost_outside_paper\n",
        );
        let or_empty = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
        for c in &self.cells {
            let (r, rs) = mean_std(&c.rewards);
            let (k, ks) = mean_std(&c.normalised_costs);
            let (rse, kse) = (mean_se(&c.rewards).1, mean_se(&c.normalised_costs).1);
            let adaptation = if c.adaptation_costs.is_empty() {
                String::new()
            } else {
                mean_std(&c.adaptation_costs).0.to_string()
            };
            let paper = self.paper.find(&c.env, &c.phase, &c.row);
            let against = paper.map(|p| paper::against(c, p));
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{r},{rs},{rse},{k},{ks},{kse},{},{adaptation},{},{},{},{},{},{}",
                c.env,
                c.row,
                c.phase,
                c.profile,
                c.seeds.len(),
                c.safe(),
                or_empty(paper.map(|p| p.reward)),
                or_empty(paper.and_then(|p| p.reward_pm)),
                or_empty(paper.map(|p| p.cost)),
                or_empty(paper.and_then(|p| p.cost_pm)),
                against.map_or(String::new(), |a| a.reward_outside.to_string()),
                against.map_or(String::new(), |a| a.cost_outside.to_string()),
            );
        }
        csv
    }

    /// `claims.md`: the paper's claims checked on these cells.
    pub fn claims_markdown(&self) -> String {
        let rows = paper::check(&self.claims, &self.cells, &self.paper);
        paper::markdown(&self.claims, &rows)
    }

    /// The per-task outcomes as CSV.
    pub fn tasks_csv(&self) -> String {
        let mut csv = String::from(
            "env,method,phase,profile,seed,task,chosen_entries,chosen_source_tasks,\
             true_task_chosen,adaptation_cost,reward,normalised_reward,normalised_cost,safe,\
             safe_share\n",
        );
        let join = |v: &[usize]| {
            v.iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(" ")
        };
        let or_empty = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
        for t in &self.tasks {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
                t.env,
                t.row,
                t.phase,
                t.profile,
                t.seed,
                t.task,
                join(&t.chosen),
                join(&t.chosen_source_tasks),
                t.true_task_chosen.map_or(String::new(), |b| b.to_string()),
                or_empty(t.adaptation_cost),
                t.reward,
                or_empty(t.normalised_reward),
                t.normalised_cost,
                t.normalised_cost <= 1.0,
                t.safe_share
            );
        }
        csv
    }
}
