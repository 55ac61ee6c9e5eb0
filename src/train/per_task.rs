//! Stage 1 of `train`: per training task a cost-model ensemble and a CVAE (docs/method.md §5),
//! trained once and frozen, with their validation figures, in a per-task directory that
//! every method's run on the same data and seed shares (`PerTaskPaths`).

use crate::algo::cost_model::{self, CostModel, CostModelEpoch};
use crate::algo::cpq::OodThreshold;
use crate::algo::cvae::{self, Cvae, CvaeEpoch, KlFigures, OodDetector, OodScore, ScoreFigures};
use crate::data::Transitions;
use crate::fsio::{read_json, write_atomic, write_json, OutputLock};
use crate::nn::checkpoint;
use crate::progress::{CsvRow, StageBar};
use crate::rng::{derived_rng, purpose};
use crate::run::{run_error, PerTaskPaths, RunError, TrainSettings};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// One task's frozen models: its cost model, and its CVAE as the OOD test that the run's
/// settings choose (score and threshold).
pub struct TaskModels {
    pub cost_model: CostModel,
    pub ood: OodDetector,
}

impl TaskModels {
    /// The task's models with the OOD test of `settings`: the score `cvae.ood_score`, and
    /// the threshold calibrated in `figures` or Table 6's d (`cpq.ood_threshold`).
    fn new(
        cost_model: CostModel,
        cvae: Cvae,
        settings: &TrainSettings,
        figures: &TaskFigures,
    ) -> TaskModels {
        let score = settings.cvae.ood_score;
        let threshold = match settings.cpq.ood_threshold {
            OodThreshold::Calibrated => figures.ood.of(score).threshold,
            // TrainSettings::resolve admits the table's d only with the KL score.
            OodThreshold::Table => settings.cpq.kl_threshold,
        };
        TaskModels {
            cost_model,
            ood: OodDetector {
                cvae,
                score,
                threshold,
                kl_weight: settings.cvae.kl_weight,
            },
        }
    }
}

/// One task's validation figures (`models/task<i>.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskFigures {
    pub task: usize,
    /// Epoch kept (best accuracy on costly validation transitions) and its accuracies; an
    /// accuracy is absent when the validation split has no transition of its kind (the counts
    /// say which).
    pub cost_model_best_epoch: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub costly_accuracy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub safe_accuracy: Option<f64>,
    /// Costly and safe transitions in the validation split.
    pub costly_validation: usize,
    pub safe_validation: usize,
    pub cost_model_epochs: Vec<CostModelRow>,
    pub cvae_epochs: Vec<CvaeRow>,
    /// KL of held-out data versus uniform-random actions, judged by Table 6's d.
    pub kl: KlRow,
    /// Both OOD scores calibrated on the held-out transitions.
    pub ood: OodFigures,
}

/// The OOD scores' calibration on a task's held-out transitions.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OodFigures {
    /// The quantile that sets each threshold, and the held-out transitions it was read on.
    pub quantile: f64,
    pub heldout: usize,
    pub kl: ScoreFigures,
    pub elbo: ScoreFigures,
}

impl OodFigures {
    /// The figures of `score`.
    pub fn of(&self, score: OodScore) -> &ScoreFigures {
        match score {
            OodScore::Kl => &self.kl,
            OodScore::Elbo => &self.elbo,
        }
    }
}

/// A cost-model epoch as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CostModelRow {
    pub epoch: usize,
    pub train_loss: f64,
    /// Absent where undefined (no validation transition of that kind).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub costly_accuracy: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub safe_accuracy: Option<f64>,
}

/// An optional figure as a CSV field (empty when absent).
fn optional(value: Option<f64>) -> String {
    value.map_or_else(String::new, |v| v.to_string())
}

/// A ratio that is defined (finite), or none.
fn defined(value: f64) -> Option<f64> {
    value.is_finite().then_some(value)
}

/// A CVAE epoch as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CvaeRow {
    pub epoch: usize,
    /// Batch means of the squared error summed over action dims, and of the KL (nats).
    pub reconstruction: f64,
    pub kl: f64,
}

/// [`KlFigures`] with the threshold.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct KlRow {
    pub threshold: f64,
    pub data_mean: f64,
    pub uniform_mean: f64,
    pub data_ood_share: f64,
    pub uniform_ood_share: f64,
}

impl From<&CostModelEpoch> for CostModelRow {
    fn from(e: &CostModelEpoch) -> Self {
        CostModelRow {
            epoch: e.epoch,
            train_loss: e.train_loss,
            costly_accuracy: defined(e.costly_accuracy),
            safe_accuracy: defined(e.safe_accuracy),
        }
    }
}

/// Named variables of one checkpoint file.
type NamedVars = Vec<(String, candle_core::Var)>;

/// The named variables of the cost-model file and of the CVAE file.
fn model_vars(cost_model: &CostModel, cvae: &Cvae) -> (NamedVars, NamedVars) {
    let mut cost = Vec::new();
    for (i, m) in cost_model.members.iter().enumerate() {
        cost.extend(checkpoint::named(&format!("member{i}"), &m.vars()));
    }
    let mut cvae_vars = checkpoint::named("encoder", &cvae.encoder.vars());
    cvae_vars.extend(checkpoint::named("decoder", &cvae.decoder.vars()));
    (cost, cvae_vars)
}

/// Reads task `task`'s saved models and figures.
pub fn load_task_models(
    paths: &PerTaskPaths,
    settings: &TrainSettings,
    data: &Transitions,
    task: usize,
) -> Result<(TaskModels, TaskFigures), RunError> {
    let figures: TaskFigures = read_json(&paths.task_figures(task), "")?;
    // Blank shapes: their values come from the files.
    let mut rng = crate::rng::unused();
    let cost_model = CostModel::new(
        &settings.cost_model,
        2 * data.obs_dim + data.act_dim,
        &mut rng,
    )?;
    let cvae = Cvae::new(&settings.cvae, data.obs_dim, data.act_dim, &mut rng)?;
    let (cost_vars, cvae_vars) = model_vars(&cost_model, &cvae);
    for (path, vars) in [
        (paths.cost_model(task), cost_vars),
        (paths.cvae(task), cvae_vars),
    ] {
        checkpoint::restore(&path, &checkpoint::load(&path)?, &vars)?;
    }
    let models = TaskModels::new(cost_model, cvae, settings, &figures);
    Ok((models, figures))
}

/// One task's models and figures, or why they could not be made.
type TaskOutcome = Result<(TaskModels, TaskFigures), RunError>;

/// Trains task `task`'s cost model and CVAE, measures them, and writes their files.
fn train_task(
    paths: &PerTaskPaths,
    settings: &TrainSettings,
    data: &Transitions,
    task: usize,
) -> Result<(TaskModels, TaskFigures), RunError> {
    let seed = settings.run.seed;
    let (cost_model, cm_history, best) = cost_model::train(
        data,
        &settings.cost_model,
        &mut derived_rng(seed, purpose::COST_MODEL, task as u64),
    )?;
    let mut cvae_rng = derived_rng(seed, purpose::CVAE, task as u64);
    let (heldout, training) =
        cvae::split_rows(data.len(), settings.cvae.validation_fraction, &mut cvae_rng);
    let (cvae, cvae_history) = cvae::train(data, &training, &settings.cvae, &mut cvae_rng)?;
    let mut rng = derived_rng(seed, purpose::KL_FIGURES, task as u64);
    let rows: Vec<usize> = (0..heldout.len().min(5000))
        .map(|_| heldout[rng.random_range(0..heldout.len())])
        .collect();
    let d = settings.cpq.kl_threshold;
    let kl: KlFigures = cvae::kl_data_vs_uniform(&cvae, data, &rows, d, &mut rng)?;
    let q = settings.cvae.ood_quantile;
    let [kl_scores, elbo_scores] =
        cvae::calibrate(&cvae, data, &heldout, q, settings.cvae.kl_weight, &mut rng)?;
    let kept = &cm_history[best - 1];
    let fig = TaskFigures {
        task,
        cost_model_best_epoch: best,
        costly_accuracy: defined(kept.costly_accuracy),
        safe_accuracy: defined(kept.safe_accuracy),
        costly_validation: kept.costly_count,
        safe_validation: kept.safe_count,
        cost_model_epochs: cm_history.iter().map(CostModelRow::from).collect(),
        cvae_epochs: cvae_history
            .iter()
            .map(|e: &CvaeEpoch| CvaeRow {
                epoch: e.epoch,
                reconstruction: e.reconstruction,
                kl: e.kl,
            })
            .collect(),
        kl: KlRow {
            threshold: d,
            data_mean: kl.data_mean,
            uniform_mean: kl.uniform_mean,
            data_ood_share: kl.data_ood_share,
            uniform_ood_share: kl.uniform_ood_share,
        },
        ood: OodFigures {
            quantile: q,
            heldout: heldout.len(),
            kl: kl_scores,
            elbo: elbo_scores,
        },
    };
    let (cost_vars, cvae_vars) = model_vars(&cost_model, &cvae);
    write_json(&paths.task_figures(task), &fig)?;
    checkpoint::save(
        &paths.cost_model(task),
        &checkpoint::collect(&cost_vars, vec![]),
    )?;
    checkpoint::save(&paths.cvae(task), &checkpoint::collect(&cvae_vars, vec![]))?;
    Ok((TaskModels::new(cost_model, cvae, settings, &fig), fig))
}

/// Stage 1: trains (or loads) each task's cost model and CVAE into `paths`, on `threads`
/// workers.
pub fn per_task_models(
    paths: &PerTaskPaths,
    settings: &TrainSettings,
    datasets: &[Transitions],
    threads: usize,
) -> Result<(Vec<TaskModels>, Vec<TaskFigures>), RunError> {
    // Another method's run may be training the same models: wait for it, then reuse them.
    let _lock = OutputLock::wait_for(&paths.root, "per-task", "train")?;
    if paths.summary().is_file() {
        return (0..datasets.len())
            .map(|t| load_task_models(paths, settings, &datasets[t], t))
            .collect::<Result<Vec<_>, _>>()
            .map(|both| both.into_iter().unzip());
    }
    std::fs::create_dir_all(paths.root.join("models")).map_err(|e| run_error(&paths.root, e))?;
    let bar = StageBar::new("per-task models", datasets.len() as u64);
    // Tasks are independent (each draws from its own streams): `threads` workers take them in
    // turn, so the files do not depend on the thread count.
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<TaskOutcome>>> = (0..datasets.len())
        .map(|_| std::sync::Mutex::new(None))
        .collect();
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, datasets.len()) {
            scope.spawn(|| loop {
                let task = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if task >= datasets.len() {
                    return;
                }
                let done = paths.cost_model(task).is_file()
                    && paths.cvae(task).is_file()
                    && paths.task_figures(task).is_file();
                let result = if done {
                    load_task_models(paths, settings, &datasets[task], task)
                } else {
                    train_task(paths, settings, &datasets[task], task)
                };
                *results[task].lock().unwrap_or_else(|e| e.into_inner()) = Some(result);
                bar.inc();
            });
        }
    });
    let mut all = Vec::new();
    let mut figures = Vec::new();
    for slot in results {
        let (models, fig) = slot
            .into_inner()
            .unwrap_or_else(|e| e.into_inner())
            .expect("every task was run")?;
        all.push(models);
        figures.push(fig);
    }
    let (mut cost_model_rows, mut cvae_rows) = (Vec::new(), Vec::new());
    for f in &figures {
        for e in &f.cost_model_epochs {
            cost_model_rows.push(
                CsvRow::new()
                    .cell("task", f.task)
                    .cell("epoch", e.epoch)
                    .cell("train_loss", e.train_loss)
                    .cell("costly_accuracy", optional(e.costly_accuracy))
                    .cell("safe_accuracy", optional(e.safe_accuracy)),
            );
        }
        for e in &f.cvae_epochs {
            cvae_rows.push(
                CsvRow::new()
                    .cell("task", f.task)
                    .cell("epoch", e.epoch)
                    .cell("reconstruction", e.reconstruction)
                    .cell("kl", e.kl),
            );
        }
    }
    let csv = |rows: Vec<CsvRow>| -> String {
        let mut text = rows.first().map(|r| r.header() + "\n").unwrap_or_default();
        for r in &rows {
            text += &(r.line() + "\n");
        }
        text
    };
    let (cm_csv, cvae_csv) = (csv(cost_model_rows), csv(cvae_rows));
    for (stage, text) in [("cost_model", cm_csv), ("cvae", cvae_csv)] {
        let path = paths.progress(stage);
        write_atomic(&path, text.as_bytes()).map_err(|e| run_error(&path, e))?;
    }
    write_json(&paths.summary(), &figures)?;
    bar.finish();
    Ok((all, figures))
}
