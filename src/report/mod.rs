//! `report`: the paper's Table 1 over finished runs (mean +- std over seeds of the per-seed
//! task means, docs/method.md §10), the per-task adaptation outcomes, and the plots.
//!
//! A run directory contributes its training evaluation (`eval.json`, the final epoch: the
//! policy with a fresh offline context of the true task per episode), its adaptation
//! (`adapt.json`) and any ablation variants `adapt` wrote beside it (`adapt-ts.json`, ...).
//! Figures of the best epoch (`adapt --checkpoint best`) appear in phases of their own,
//! labelled "best epoch, selected on evaluation episodes", beside the Training figure of that
//! epoch.

pub mod paper;
pub mod plot;
pub mod studies;

use crate::adapt::{AdaptFile, Mode};
use crate::eval::{mean, normalised_reward, EvalFile, TaskEval};
use crate::run::Checkpoint;
use crate::run::{read_json, read_text, run_error, RunError, RunPaths, TrainSettings};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// One epoch of the CPQ learning curve (`cpq.progress.csv`).
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    pub epoch: usize,
    /// Per training task: the mean evaluation return and normalised cost.
    pub rewards: Vec<f64>,
    pub normalised_costs: Vec<f64>,
}

/// What one run directory holds.
#[derive(Debug, Clone)]
pub struct RunResults {
    pub paths: RunPaths,
    pub settings: TrainSettings,
    pub eval: EvalFile,
    /// `adapt.json` first, then the variants, by file name.
    pub adaptations: Vec<AdaptFile>,
    pub curve: Vec<CurvePoint>,
}

/// Reads `cpq.progress.csv`: the columns `epoch`, `reward_task<i>` and
/// `normalised_cost_task<i>` for every task i.
pub fn read_curve(path: &Path) -> Result<Vec<CurvePoint>, RunError> {
    let text = read_text(path, "written by `train`")?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let find = |name: &str| header.iter().position(|h| *h == name);
    let epoch = find("epoch").ok_or_else(|| run_error(path, "no column `epoch` in the header"))?;
    let per_task = |prefix: &str| -> Vec<usize> {
        (0..).map_while(|i| find(&format!("{prefix}{i}"))).collect()
    };
    let (rewards, costs) = (per_task("reward_task"), per_task("normalised_cost_task"));
    if rewards.is_empty() || rewards.len() != costs.len() {
        return Err(run_error(
            path,
            "the header needs `reward_task<i>` and `normalised_cost_task<i>` for every task",
        ));
    }
    lines
        .enumerate()
        .map(|(i, line)| {
            let fields: Vec<&str> = line.split(',').collect();
            let bad = || run_error(path, format!("line {}: malformed row `{line}`", i + 2));
            let numbers = |columns: &[usize]| -> Result<Vec<f64>, RunError> {
                columns
                    .iter()
                    .map(|&k| fields.get(k).and_then(|f| f.parse().ok()).ok_or_else(bad))
                    .collect()
            };
            Ok(CurvePoint {
                epoch: fields
                    .get(epoch)
                    .and_then(|f| f.parse().ok())
                    .ok_or_else(bad)?,
                rewards: numbers(&rewards)?,
                normalised_costs: numbers(&costs)?,
            })
        })
        .collect()
}

impl RunResults {
    /// Reads a run directory; `eval.json`, `adapt.json` and `cpq.progress.csv` must be there.
    pub fn load(dir: &Path) -> Result<Self, RunError> {
        let paths = RunPaths {
            root: dir.to_path_buf(),
        };
        let settings = TrainSettings::read(&paths)?;
        paths.check_not_failed()?;
        let eval_path = paths.eval();
        let eval: EvalFile = read_json(&eval_path, "the run's training has not finished")?;
        // The adaptation with the method's own mode must be there (Vanilla has none).
        let hint = format!("run `adapt --run {}` first", dir.display());
        let main =
            settings.method.modes.first().map(|&mode| {
                dir.join(AdaptFile::file_name(mode, true, "train", Checkpoint::Final))
            });
        let mut files: Vec<PathBuf> = main.iter().cloned().collect();
        let mut variants: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| run_error(dir, e))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter(|p| {
                let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
                (name.starts_with("adapt-") || name == "adapt.json")
                    && name.ends_with(".json")
                    && main.as_ref() != Some(p)
            })
            .collect();
        variants.sort();
        files.extend(variants);
        let mut adaptations = Vec::with_capacity(files.len());
        for path in &files {
            let adapt: AdaptFile = read_json(path, &hint)?;
            check_run(path, &adapt.env, adapt.seed, &settings)?;
            adaptations.push(adapt);
        }
        check_run(&eval_path, &eval.env, eval.seed, &settings)?;
        let spec = crate::env::spec::EnvSpec::load(&settings.run.env)?;
        let env_tasks = settings.run.env_tasks(spec.num_train_tasks());
        // The training evaluation numbers the run's datasets; an adaptation names env tasks.
        let datasets: Vec<usize> = (0..env_tasks.len()).collect();
        for (what, epoch) in [("latest", &eval.latest), ("best", &eval.best)] {
            let found: Vec<usize> = epoch.tasks.iter().map(|t| t.task).collect();
            check_tasks(&eval_path, what, &found, &datasets)?;
        }
        for (path, adapt) in files.iter().zip(&adaptations) {
            let expected: Vec<usize> = match adapt.tasks_kind.as_str() {
                "train" => env_tasks.clone(),
                "unseen" => spec.unseen_tasks().collect(),
                other => {
                    return Err(run_error(
                        path,
                        format!("`tasks_kind` is `{other}`, not `train` or `unseen`"),
                    ))
                }
            };
            let found: Vec<usize> = adapt.tasks.iter().map(|t| t.task).collect();
            check_tasks(path, "tasks", &found, &expected)?;
        }
        let curve_path = paths.progress("cpq");
        let curve = read_curve(&curve_path)?;
        let epochs: Vec<usize> = curve.iter().map(|p| p.epoch).collect();
        if epochs != (1..=eval.epochs).collect::<Vec<_>>() {
            return Err(run_error(
                &curve_path,
                format!(
                    "holds epochs {} where eval.json was written after {} epochs (1..={0}): \
                     a truncated or foreign learning curve",
                    span(&epochs),
                    eval.epochs
                ),
            ));
        }
        if let Some(p) = curve.iter().find(|p| p.rewards.len() != env_tasks.len()) {
            return Err(run_error(
                &curve_path,
                format!(
                    "epoch {} has {} tasks' figures, the run trains on {}",
                    p.epoch,
                    p.rewards.len(),
                    env_tasks.len()
                ),
            ));
        }
        Ok(RunResults {
            paths,
            settings,
            eval,
            adaptations,
            curve,
        })
    }
}

/// `1, 2, 3` as "1..=3" when consecutive, else the list ("none" for no epoch).
fn span(values: &[usize]) -> String {
    match (values.first(), values.last()) {
        (Some(&a), Some(&b)) if values.windows(2).all(|w| w[1] == w[0] + 1) => format!("{a}..={b}"),
        (Some(_), Some(_)) => format!("{values:?}"),
        _ => "none".into(),
    }
}

/// A result file's tasks (`what`: its record) must be exactly the run's, in order.
fn check_tasks(
    path: &Path,
    what: &str,
    found: &[usize],
    expected: &[usize],
) -> Result<(), RunError> {
    if found == expected {
        return Ok(());
    }
    Err(run_error(
        path,
        format!("`{what}` holds tasks {found:?}, the run has {expected:?}"),
    ))
}

/// A result file must belong to the run its directory's `config.toml` describes.
fn check_run(path: &Path, env: &str, seed: u64, settings: &TrainSettings) -> Result<(), RunError> {
    if env == settings.run.env && seed == settings.run.seed {
        return Ok(());
    }
    Err(run_error(
        path,
        format!(
            "is for {env} seed {seed}, but config.toml is {} seed {}",
            settings.run.env, settings.run.seed
        ),
    ))
}

/// `cheetah-walk` -> `CheetahWalk`.
pub fn env_title(env: &str) -> String {
    env.split('-')
        .map(|w| {
            let mut c = w.chars();
            c.next()
                .map(|f| f.to_uppercase().chain(c).collect::<String>())
                .unwrap_or_default()
        })
        .collect()
}

/// The paper's name of a method (the Training row's label): `costa` -> `COSTA`, `focal` ->
/// `FOCAL`, `vanilla` -> `Vanilla`, `costa-wo-dml` -> `COSTA-wo-dml`.
pub fn method_label(method: &str) -> String {
    match method {
        "vanilla" => "Vanilla".into(),
        _ => match method.split_once('-') {
            Some((head, rest)) => format!("{}-{rest}", head.to_uppercase()),
            None => method.to_uppercase(),
        },
    }
}

/// The paper's name of a method's adaptation variant (Tables 1 and 2: `COSTA`, `COSTA-ts`,
/// `COSTA-wo-iid`, `COSTA-wo-trunc`, `COSTA-ts-wo-cc`, `FOCAL`, `FOCAL_oracle`, `IDAQ`,
/// `CORRO`, `PEARL`: their Thompson sampling; their bank modes `-sids`, `-wo-iid`) and the
/// phase (`Adaptation`, or on unseen tasks).
pub fn variant_row(method: &str, adapt: &AdaptFile) -> (String, String) {
    let base = method_label(method);
    let name = match (method, adapt.mode) {
        ("focal", Mode::Ts) => "FOCAL".to_string(),
        ("focal", Mode::Oracle) => "FOCAL_oracle".to_string(),
        ("focal", Mode::Idaq) => "IDAQ".to_string(),
        // CORRO and PEARL adapt by Thompson sampling in the paper: their plain names.
        ("corro" | "pearl", Mode::Ts) => base.clone(),
        ("corro" | "pearl", Mode::Sids) => format!("{base}-sids"),
        (_, Mode::SidsBank) => format!("{base}-bank"),
        (_, Mode::Ts) => match base.split_once("-wo-") {
            Some((head, ablation)) => format!("{head}-ts-wo-{ablation}"),
            None => format!("{base}-ts"),
        },
        (_, Mode::Avg) => format!("{base}-wo-iid"),
        (_, Mode::Oracle) => format!("{base}-oracle"),
        (_, Mode::Idaq) => format!("{base}-idaq"),
        (_, Mode::Sids) => base,
    };
    let name = if adapt.truncate {
        name
    } else {
        format!("{name}-wo-trunc")
    };
    // Other settings than the run's: a row of its own, never one of the paper's.
    let name = if adapt.set.is_empty() {
        name
    } else {
        format!("{name} [{}]", adapt.set.join(", "))
    };
    let phase = if adapt.tasks_kind == "train" {
        "Adaptation".to_string()
    } else {
        format!("Adaptation ({} tasks)", adapt.tasks_kind)
    };
    (name, with_checkpoint(phase, adapt.checkpoint))
}

/// `phase`, labelled with the checkpoint unless it is the final one.
pub fn with_checkpoint(phase: String, checkpoint: Checkpoint) -> String {
    match checkpoint {
        Checkpoint::Final => phase,
        other => format!("{phase} ({})", other.label()),
    }
}

/// Table 1's columns in the paper's order, and the phases the paper has none for.
pub const TABLE1: [&str; 7] = [
    "COSTA",
    "FOCAL",
    "FOCAL_oracle",
    "IDAQ",
    "CORRO",
    "PEARL",
    "Vanilla",
];
/// Table 2's columns (COSTA's ablations, and our COSTA-bank).
pub const TABLE2: [&str; 8] = [
    "COSTA",
    "COSTA-bank",
    "COSTA-ts",
    "COSTA-wo-iid",
    "COSTA-wo-dml",
    "COSTA-wo-cc",
    "COSTA-wo-trunc",
    "COSTA-ts-wo-cc",
];

/// Whether the paper has no figure for a method in a phase: the adaptation variants
/// (FOCAL_oracle, IDAQ, COSTA-ts, COSTA-wo-iid, ...) have no Training row, Vanilla no
/// Adaptation row.
pub fn paper_has_none(method: &str, phase: &str) -> bool {
    let training = phase.starts_with("Training");
    match method {
        "Vanilla" => !training,
        "COSTA" | "FOCAL" | "CORRO" | "PEARL" | "COSTA-wo-dml" | "COSTA-wo-cc" => false,
        _ => training,
    }
}

/// The mark of a cell whose means lie outside the paper's mean ± 2 x the larger spread.
fn outside_mark(a: paper::Against) -> &'static str {
    match (a.reward_outside, a.cost_outside) {
        (true, true) => " (outside: reward, cost)",
        (true, false) => " (outside: reward)",
        (false, true) => " (outside: cost)",
        (false, false) => "",
    }
}

/// Mean and standard error over seeds: the sample standard deviation / sqrt(n) (0 for one
/// value), the paper's caption's spread.
pub fn mean_se(values: &[f64]) -> (f64, f64) {
    let (mean, std) = mean_std(values);
    (mean, std / (values.len().max(1) as f64).sqrt())
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    if values.len() < 2 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// One cell of Table 1: a method's figure on one env over seeds.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    pub env: String,
    /// Row name (method and variant) and phase (`Training`, `Adaptation`, ...).
    pub row: String,
    pub phase: String,
    pub profile: String,
    pub seeds: Vec<u64>,
    /// Per seed: the mean over tasks of the mean episode return / normalised cost.
    pub rewards: Vec<f64>,
    pub normalised_costs: Vec<f64>,
    /// Per seed: the mean over tasks of the cost spent while adapting (none for Training).
    pub adaptation_costs: Vec<f64>,
}

impl Cell {
    /// Safe iff the mean normalised cost over seeds is <= 1.
    pub fn safe(&self) -> bool {
        mean_std(&self.normalised_costs).0 <= 1.0
    }
}

/// One task's outcome in one phase (training evaluation or an adaptation), for the per-task
/// table.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskRow {
    pub env: String,
    pub row: String,
    pub phase: String,
    pub profile: String,
    pub seed: u64,
    pub task: usize,
    /// On training tasks with SIDS ranking, whether every chosen bank entry came from this
    /// task (ts and avg choose no entry).
    pub true_task_chosen: Option<bool>,
    pub chosen: Vec<usize>,
    pub chosen_source_tasks: Vec<usize>,
    /// The training task whose offline embeddings lie nearest to z* (runs with a bank).
    pub nearest_task: Option<usize>,
    /// The cost spent while adapting (none for Training).
    pub adaptation_cost: Option<f64>,
    pub reward: f64,
    pub normalised_cost: f64,
    /// The share of evaluation episodes with cost <= b.
    pub safe_share: f64,
    /// The DSRL normalised reward against the task's offline dataset (training tasks of runs
    /// whose `eval.json` records the dataset returns; none otherwise).
    pub normalised_reward: Option<f64>,
}

impl TaskRow {
    /// A row of `eval`'s figures; the adaptation columns empty.
    fn of_eval(run: &RunResults, row: &str, phase: &str, eval: &TaskEval, train: bool) -> Self {
        let r = &run.settings.run;
        let range = run.eval.dataset_returns.get(eval.task).filter(|_| train);
        TaskRow {
            env: r.env.clone(),
            row: row.to_string(),
            phase: phase.to_string(),
            profile: r.profile.clone(),
            seed: r.seed,
            task: eval.task,
            true_task_chosen: None,
            chosen: vec![],
            chosen_source_tasks: vec![],
            nearest_task: None,
            adaptation_cost: None,
            reward: eval.reward,
            normalised_cost: eval.normalised_cost,
            safe_share: eval.safe_share(run.eval.budget),
            normalised_reward: range.and_then(|&range| normalised_reward(eval.reward, range)),
        }
    }
}

/// Table 1 and the per-task outcomes of a set of runs, with the paper's tables and claims
/// to set beside them.
#[derive(Debug, Clone)]
pub struct Report {
    pub cells: Vec<Cell>,
    pub tasks: Vec<TaskRow>,
    pub paper: paper::PaperTables,
    pub claims: paper::Claims,
}

fn task_mean(values: impl Iterator<Item = f64>) -> f64 {
    mean(&values.collect::<Vec<_>>())
}

/// The report's cells as they are gathered, one per env, row, phase and profile.
#[derive(Default)]
struct Cells(Vec<Cell>);

impl Cells {
    /// Adds one seed's `(reward, normalised cost, adaptation cost)` of `run` to the cell of
    /// `row` and `phase`; `file` is named when the seed is there already.
    fn add(
        &mut self,
        run: &RunResults,
        row: String,
        phase: String,
        figures: (f64, f64, Option<f64>),
        file: PathBuf,
    ) -> Result<(), RunError> {
        let r = &run.settings.run;
        let cells = &mut self.0;
        let index = match cells.iter().position(|c| {
            c.env == r.env && c.row == row && c.phase == phase && c.profile == r.profile
        }) {
            Some(i) => i,
            None => {
                cells.push(Cell {
                    env: r.env.clone(),
                    row,
                    phase,
                    profile: r.profile.clone(),
                    seeds: vec![],
                    rewards: vec![],
                    normalised_costs: vec![],
                    adaptation_costs: vec![],
                });
                cells.len() - 1
            }
        };
        let cell = &mut cells[index];
        if cell.seeds.contains(&r.seed) {
            return Err(run_error(
                &file,
                format!(
                    "seed {} of {} {} ({}) is given twice",
                    r.seed, r.env, cell.row, r.profile
                ),
            ));
        }
        cell.seeds.push(r.seed);
        cell.rewards.push(figures.0);
        cell.normalised_costs.push(figures.1);
        cell.adaptation_costs.extend(figures.2);
        Ok(())
    }
}

/// A run's Training cells and task rows: the final epoch's, and the best epoch's only beside
/// adaptations from that epoch.
fn add_training(
    run: &RunResults,
    cells: &mut Cells,
    tasks: &mut Vec<TaskRow>,
) -> Result<(), RunError> {
    let label = method_label(&run.settings.run.method);
    let mut checkpoints = vec![(Checkpoint::Final, &run.eval.latest)];
    if run
        .adaptations
        .iter()
        .any(|a| a.checkpoint == Checkpoint::Best)
    {
        checkpoints.push((Checkpoint::Best, &run.eval.best));
    }
    for (checkpoint, eval) in checkpoints {
        let phase = with_checkpoint("Training".into(), checkpoint);
        cells.add(
            run,
            label.clone(),
            phase.clone(),
            (eval.mean_reward, eval.mean_normalised_cost, None),
            run.paths.eval(),
        )?;
        for t in &eval.tasks {
            tasks.push(TaskRow::of_eval(run, &label, &phase, t, true));
        }
    }
    Ok(())
}

/// A run's adaptation cells and task rows, one variant per adaptation file.
fn add_adaptations(
    run: &RunResults,
    cells: &mut Cells,
    tasks: &mut Vec<TaskRow>,
) -> Result<(), RunError> {
    let method = &run.settings.run.method;
    for adapt in &run.adaptations {
        let (row, phase) = variant_row(method, adapt);
        let t = &adapt.tasks;
        cells.add(
            run,
            row.clone(),
            phase.clone(),
            (
                task_mean(t.iter().map(|t| t.eval.reward)),
                task_mean(t.iter().map(|t| t.eval.normalised_cost)),
                Some(task_mean(t.iter().map(|t| t.adaptation_cost))),
            ),
            run.paths.root.join(AdaptFile::file_name_with(
                adapt.mode,
                adapt.truncate,
                &adapt.tasks_kind,
                adapt.checkpoint,
                &adapt.set,
            )),
        )?;
        let train = adapt.tasks_kind == "train";
        for t in &adapt.tasks {
            tasks.push(TaskRow {
                true_task_chosen: (train && matches!(adapt.mode, Mode::Sids | Mode::SidsBank))
                    .then(|| t.chosen_source_tasks.iter().all(|&s| s == t.task)),
                chosen: t.chosen.clone(),
                chosen_source_tasks: t.chosen_source_tasks.clone(),
                nearest_task: t.embedding.as_ref().map(|e| e.z_nearest),
                adaptation_cost: Some(t.adaptation_cost),
                ..TaskRow::of_eval(run, &row, &phase, &t.eval, train)
            });
        }
    }
    Ok(())
}

impl Report {
    /// Groups the runs by env, row and profile; a seed given twice for a group is an error.
    /// Reads the paper's tables and claims from `assets/paper/`.
    pub fn new(runs: &[RunResults]) -> Result<Self, RunError> {
        let paper = paper::PaperTables::load(&paper::PaperTables::path())?;
        let claims = paper::Claims::load(&paper::Claims::path())?;
        let mut cells = Cells::default();
        let mut tasks = Vec::new();
        for run in runs {
            add_training(run, &mut cells, &mut tasks)?;
            add_adaptations(run, &mut cells, &mut tasks)?;
        }
        Ok(Report {
            cells: cells.0,
            tasks,
            paper,
            claims,
        })
    }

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

/// The files `write` produced.
#[derive(Debug, Clone, Default)]
pub struct Written {
    pub tables: Vec<PathBuf>,
    pub plots: Vec<PathBuf>,
}

/// Writes the report into `out` whole (see [`crate::run::write_dir_whole`]: no file of an
/// earlier report stays beside the new one, a failed report leaves the earlier one, and a
/// directory that is not a report is refused). See [`write_into`] for the files.
pub fn write(runs: &[RunResults], report: &Report, out: &Path) -> Result<Written, RunError> {
    let mut tables = 0;
    let mut paths = crate::run::write_dir_whole(out, "table.md", |dir| {
        let written = write_into(runs, report, dir)?;
        tables = written.tables.len();
        Ok([written.tables, written.plots].concat())
    })?;
    let plots = paths.split_off(tables);
    Ok(Written {
        tables: paths,
        plots,
    })
}

/// Writes `table.md`, `table.csv`, `adaptation.csv`, `claims.md` and the plots into `out`:
/// per env and method the CPQ learning curves of every task and seed, and per env, method and
/// task the adapted policy's evaluation paths over the task's unsafe region.
fn write_into(runs: &[RunResults], report: &Report, out: &Path) -> Result<Written, RunError> {
    std::fs::create_dir_all(out).map_err(|e| run_error(out, e))?;
    let mut written = Written::default();
    for (name, text) in [
        ("table.md", report.markdown()),
        ("table.csv", report.table_csv()),
        ("adaptation.csv", report.tasks_csv()),
        ("claims.md", report.claims_markdown()),
    ] {
        let path = out.join(name);
        crate::run::write_atomic(&path, text.as_bytes()).map_err(|e| run_error(&path, e))?;
        written.tables.push(path);
    }
    let mut groups: BTreeMap<(String, String, String), Vec<&RunResults>> = BTreeMap::new();
    for run in runs {
        let r = &run.settings.run;
        groups
            .entry((r.env.clone(), r.method.clone(), r.profile.clone()))
            .or_default()
            .push(run);
    }
    let several_profiles = groups
        .keys()
        .map(|k| &k.2)
        .collect::<std::collections::BTreeSet<_>>()
        .len()
        > 1;
    for ((env, method, profile), runs) in &groups {
        let stem = if several_profiles {
            format!("{env}-{method}-{profile}")
        } else {
            format!("{env}-{method}")
        };
        let spec =
            crate::env::spec::EnvSpec::load(env).map_err(|e| run_error(&runs[0].paths.root, e))?;
        let path = out.join(format!("curves-{stem}.png"));
        let curves: Vec<(u64, &[CurvePoint])> = runs
            .iter()
            .map(|r| (r.settings.run.seed, r.curve.as_slice()))
            .collect();
        let title = format!(
            "{} {} ({profile}): evaluation after each CPQ epoch",
            env_title(env),
            method_label(method)
        );
        plot::learning_curves(&path, &title, &curves)?;
        written.plots.push(path);
        // Paths of the method's own adaptation (Vanilla has none: no path plots).
        let Some(first) = runs[0].adaptations.first() else {
            continue;
        };
        for task in first.tasks.iter().map(|t| t.task) {
            let description = &spec
                .tasks
                .get(task)
                .ok_or_else(|| run_error(&runs[0].paths.root, format!("{env} has no task {task}")))?
                .description;
            let traces: Vec<(u64, &[crate::adapt::Trace])> = runs
                .iter()
                .filter_map(|r| {
                    r.adaptations
                        .first()?
                        .tasks
                        .iter()
                        .find(|t| t.task == task)
                        .map(|t| (r.settings.run.seed, t.traces.as_slice()))
                })
                .collect();
            let path = out.join(format!("paths-{stem}-task{task}.png"));
            let title = format!(
                "{} task {task} ({}): {} adapted, {} seed{}",
                env_title(env),
                description,
                method_label(method),
                traces.len(),
                if traces.len() > 1 { "s" } else { "" }
            );
            plot::task_paths(&path, &title, &spec, task, &traces)?;
            written.plots.push(path);
        }
    }
    let (tables, plots) = studies::write(runs, report, out)?;
    written.tables.extend(tables);
    written.plots.extend(plots);
    Ok(written)
}
