//! What a finished run directory holds for the report: its settings, training evaluation,
//! adaptations and CPQ learning curve, each checked to belong to the run.

use crate::adapt::AdaptFile;
use crate::eval::EvalFile;
use crate::fsio::{read_json, read_text};
use crate::run::{run_error, Checkpoint, RunError, RunPaths, TrainSettings};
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
