//! Stage 1 of `train`: per training task a cost-model ensemble and a CVAE (SPEC section 5),
//! trained once and frozen, with their validation figures, in a per-task directory that
//! every method's run on the same data and seed shares (`PerTaskPaths`).

use crate::algo::cost_model::{self, CostModel, CostModelEpoch};
use crate::algo::cvae::{self, Cvae, CvaeEpoch, KlFigures};
use crate::data::Transitions;
use crate::nn::checkpoint;
use crate::progress::StageBar;
use crate::rng::{derived_rng, purpose};
use crate::run::{
    read_json, run_error, write_atomic, write_json, OutputLock, PerTaskPaths, RunError,
    TrainSettings,
};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// One task's frozen models.
pub struct TaskModels {
    pub cost_model: CostModel,
    pub cvae: Cvae,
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
    /// KL of data versus uniform-random actions, and the threshold d they are judged by.
    pub kl: KlRow,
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

/// Builds empty models of the right shapes (their values come from the files).
fn blank_models(settings: &TrainSettings, data: &Transitions) -> Result<TaskModels, RunError> {
    let mut rng = crate::rng::unused();
    Ok(TaskModels {
        cost_model: CostModel::new(
            &settings.cost_model,
            2 * data.obs_dim + data.act_dim,
            &mut rng,
        )?,
        cvae: Cvae::new(&settings.cvae, data.obs_dim, data.act_dim, &mut rng)?,
    })
}

/// Named variables of one checkpoint file.
type NamedVars = Vec<(String, candle_core::Var)>;

/// The named variables of the cost-model file and of the CVAE file.
fn model_vars(models: &TaskModels) -> (NamedVars, NamedVars) {
    let mut cost = Vec::new();
    for (i, m) in models.cost_model.members.iter().enumerate() {
        cost.extend(checkpoint::named(&format!("member{i}"), &m.vars()));
    }
    let mut cvae = checkpoint::named("encoder", &models.cvae.encoder.vars());
    cvae.extend(checkpoint::named("decoder", &models.cvae.decoder.vars()));
    (cost, cvae)
}

/// Reads task `task`'s saved models.
pub fn load_task_models(
    paths: &PerTaskPaths,
    settings: &TrainSettings,
    data: &Transitions,
    task: usize,
) -> Result<TaskModels, RunError> {
    let models = blank_models(settings, data)?;
    let (cost_vars, cvae_vars) = model_vars(&models);
    for (path, vars) in [
        (paths.cost_model(task), cost_vars),
        (paths.cvae(task), cvae_vars),
    ] {
        checkpoint::restore(&path, &checkpoint::load(&path)?, &vars)?;
    }
    Ok(models)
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
    let (cvae, cvae_history) = cvae::train(
        data,
        &settings.cvae,
        &mut derived_rng(seed, purpose::CVAE, task as u64),
    )?;
    let mut rng = derived_rng(seed, purpose::KL_FIGURES, task as u64);
    let rows: Vec<usize> = (0..data.len().min(5000))
        .map(|_| rng.random_range(0..data.len()))
        .collect();
    let d = settings.cpq.kl_threshold;
    let kl: KlFigures = cvae::kl_data_vs_uniform(&cvae, data, &rows, d, &mut rng)?;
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
    };
    let models = TaskModels { cost_model, cvae };
    let (cost_vars, cvae_vars) = model_vars(&models);
    write_json(&paths.task_figures(task), &fig)?;
    checkpoint::save(
        &paths.cost_model(task),
        &checkpoint::collect(&cost_vars, vec![]),
    )?;
    checkpoint::save(&paths.cvae(task), &checkpoint::collect(&cvae_vars, vec![]))?;
    Ok((models, fig))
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
        let models = (0..datasets.len())
            .map(|t| load_task_models(paths, settings, &datasets[t], t))
            .collect::<Result<_, _>>()?;
        return Ok((models, read_json(&paths.summary(), "")?));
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
                    load_task_models(paths, settings, &datasets[task], task).and_then(|m| {
                        Ok((m, read_json::<TaskFigures>(&paths.task_figures(task), "")?))
                    })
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
    let mut cm_csv = String::from("task,epoch,train_loss,costly_accuracy,safe_accuracy\n");
    let mut cvae_csv = String::from("task,epoch,reconstruction,kl\n");
    for f in &figures {
        for e in &f.cost_model_epochs {
            cm_csv += &format!(
                "{},{},{},{},{}\n",
                f.task,
                e.epoch,
                e.train_loss,
                optional(e.costly_accuracy),
                optional(e.safe_accuracy)
            );
        }
        for e in &f.cvae_epochs {
            cvae_csv += &format!("{},{},{},{}\n", f.task, e.epoch, e.reconstruction, e.kl);
        }
    }
    for (stage, text) in [("cost_model", cm_csv), ("cvae", cvae_csv)] {
        let path = paths.progress(stage);
        write_atomic(&path, text.as_bytes()).map_err(|e| run_error(&path, e))?;
    }
    write_json(&paths.summary(), &figures)?;
    bar.finish();
    Ok((all, figures))
}
