//! The offline training pipeline behind `train`: three stages run in order, each writing
//! its results into the run directory and skipped when they are already there.
//!
//! 1. per-task models: a cost-model ensemble and a CVAE per training task (SPEC section 5);
//! 2. the cost-aware context encoder (SPEC section 6);
//! 3. context-conditioned CPQ with per-epoch evaluation (SPEC section 7).
//!
//! Every random draw comes from `derived_rng(seed, stream, index)` with a fixed stream per
//! purpose and the epoch (or task) as index, so a resumed stage continues exactly as an
//! uninterrupted one would, and one seed gives bit-identical files on one machine.

pub mod progress;

use crate::algo::adapt::AdaptConfig;
use crate::algo::cost_model::{self, CostModel, CostModelConfig, CostModelEpoch};
use crate::algo::cpq::{CpqBatch, CpqConfig, CpqLearner, CpqMetrics};
use crate::algo::cvae::{self, Cvae, CvaeConfig, CvaeEpoch, KlFigures};
use crate::algo::encoder::{
    self, AttentionEncoder, ContextEncoder, CostDecoder, EncoderConfig, MetaBatchShape,
};
use crate::config::{self, ConfigError, Profile};
use crate::data::context::{self, transition_width};
use crate::data::{self, Transitions};
use crate::env::rollout::{run_episodes, Policy};
use crate::env::{EnvError, MetaEnv};
use crate::nn::adam::Adam;
use crate::nn::checkpoint::{self, CheckpointError};
use crate::rng::{self, derived_rng, purpose as stream};
use candle_core::{Device, Tensor};
use progress::{ProgressCsv, StageBar};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Errors of a training run.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// A run-directory file that cannot be written or does not fit this run.
    #[error("{}: {message}", path.display())]
    Run { path: PathBuf, message: String },
    #[error("neural network: {0}")]
    Nn(#[from] candle_core::Error),
}

/// A run-directory error naming `path`.
pub fn run_error(path: &Path, message: impl std::fmt::Display) -> TrainError {
    TrainError::Run {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

/// What a run is: env, profile, seed and every resolved hyper-parameter. Saved as the run's
/// `config.toml`; a run directory only continues with the same settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSettings {
    pub run: RunRecord,
    pub cost_model: CostModelConfig,
    pub cvae: CvaeConfig,
    pub encoder: EncoderConfig,
    pub cpq: CpqConfig,
    /// The online adaptation's settings (the bank size m is fixed at training time).
    pub adapt: AdaptConfig,
}

/// The identity of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunRecord {
    pub env: String,
    pub method: String,
    pub profile: String,
    pub seed: u64,
    /// Transitions of each training task's dataset (identifies the data it was trained on).
    pub dataset_sizes: Vec<usize>,
}

impl TrainSettings {
    /// The settings a run directory was trained with (its `config.toml`).
    pub fn read(paths: &RunPaths) -> Result<Self, TrainError> {
        let config = paths.config();
        let text = read_text(&config, "not a run directory written by `train`")?;
        toml::from_str(&text).map_err(|e| run_error(&config, format!("malformed: {}", e.message())))
    }

    /// Resolves each algorithm file < the env file's section < the profile's section.
    pub fn resolve(meta: &MetaEnv, profile: &str, seed: u64) -> Result<Self, TrainError> {
        let profile = Profile::load(profile)?;
        fn section<T: serde::de::DeserializeOwned>(
            name: &str,
            meta: &MetaEnv,
            profile: &Profile,
            validate: impl Fn(&T) -> Result<(), (String, String)>,
        ) -> Result<T, ConfigError> {
            let (env_layer, profile_layer) = (meta.spec.overrides(name), profile.section(name));
            let (value, _): (T, _) = config::layered(
                name,
                &[(&meta.spec.path, env_layer), (&profile.path, profile_layer)],
            )?;
            validate(&value).map_err(|(key, message)| {
                let path = if profile_layer.is_some_and(|t| t.contains_key(&key)) {
                    profile.path.clone()
                } else if env_layer.is_some_and(|t| t.contains_key(&key)) {
                    meta.spec.path.clone()
                } else {
                    config::assets_dir().join(format!("algos/{name}.toml"))
                };
                ConfigError::invalid(&path, format!("{name}.{key}"), message)
            })?;
            Ok(value)
        }
        Ok(TrainSettings {
            run: RunRecord {
                env: meta.spec.name.clone(),
                method: "costa".into(),
                profile: profile.name.clone(),
                seed,
                dataset_sizes: Vec::new(),
            },
            cost_model: section("cost_model", meta, &profile, CostModelConfig::validate)?,
            cvae: section("cvae", meta, &profile, CvaeConfig::validate)?,
            encoder: section("encoder", meta, &profile, EncoderConfig::validate)?,
            cpq: section("cpq", meta, &profile, CpqConfig::validate)?,
            adapt: section("adapt", meta, &profile, AdaptConfig::validate)?,
        })
    }

    /// The TOML text of `config.toml`.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("settings serialise")
    }
}

/// The files of a run directory.
#[derive(Debug, Clone)]
pub struct RunPaths {
    pub root: PathBuf,
}

impl RunPaths {
    /// The default run directory `runs/<env>/<method>/seed<S>/`.
    pub fn default_for(env: &str, method: &str, seed: u64) -> PathBuf {
        PathBuf::from("runs")
            .join(env)
            .join(method)
            .join(format!("seed{seed}"))
    }
    fn file(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }
    /// The resolved settings.
    pub fn config(&self) -> PathBuf {
        self.file("config.toml")
    }
    /// Task `i`'s cost-model ensemble.
    pub fn cost_model(&self, task: usize) -> PathBuf {
        self.file(&format!("models/task{task}.cost_model.safetensors"))
    }
    /// Task `i`'s CVAE.
    pub fn cvae(&self, task: usize) -> PathBuf {
        self.file(&format!("models/task{task}.cvae.safetensors"))
    }
    /// Task `i`'s validation figures (JSON).
    pub fn task_figures(&self, task: usize) -> PathBuf {
        self.file(&format!("models/task{task}.json"))
    }
    /// The per-task stage's summary; its presence marks the stage done.
    pub fn per_task(&self) -> PathBuf {
        self.file("per_task.json")
    }
    /// The trained encoder; its presence marks the stage done.
    pub fn encoder(&self) -> PathBuf {
        self.file("encoder.safetensors")
    }
    /// The encoder stage's resumable state.
    pub fn encoder_checkpoint(&self) -> PathBuf {
        self.file("encoder.checkpoint.safetensors")
    }
    /// The CPQ stage's resumable state (learner, optimisers, counters, evaluations).
    pub fn cpq_checkpoint(&self) -> PathBuf {
        self.file("cpq.checkpoint.safetensors")
    }
    /// The actor after the latest epoch and after the best one.
    pub fn policy_latest(&self) -> PathBuf {
        self.file("policy.latest.safetensors")
    }
    pub fn policy_best(&self) -> PathBuf {
        self.file("policy.best.safetensors")
    }
    /// Evaluation results of the latest and the best epoch.
    pub fn eval(&self) -> PathBuf {
        self.file("eval.json")
    }
    /// The embedding bank of the adaptation (m embeddings per training task).
    pub fn bank(&self) -> PathBuf {
        self.file("bank.safetensors")
    }
    /// The per-stage learning curves.
    pub fn progress(&self, stage: &str) -> PathBuf {
        self.file(&format!("{stage}.progress.csv"))
    }
}

/// Reads `<dir>/task<i>.hdf5` for every training task and checks it fits the env.
pub fn load_datasets(meta: &MetaEnv, dir: &Path) -> Result<Vec<Transitions>, TrainError> {
    (0..meta.spec.num_train_tasks())
        .map(|task| {
            let path = dir.join(format!("task{task}.hdf5"));
            if !path.is_file() {
                return Err(run_error(
                    &path,
                    format!(
                        "missing dataset of task {task} (`collect --env {} --task {task}` writes it)",
                        meta.spec.name
                    ),
                ));
            }
            let (data, info) = data::read(&path)?;
            if !info.env.is_empty() && info.env != meta.spec.name {
                return Err(run_error(
                    &path,
                    format!("a dataset of env `{}`, not `{}`", info.env, meta.spec.name),
                ));
            }
            if data.obs_dim != meta.obs_dim() || data.act_dim != meta.act_dim() {
                return Err(run_error(
                    &path,
                    format!(
                        "observations have {} values and actions {}; env {} needs {} and {}",
                        data.obs_dim,
                        data.act_dim,
                        meta.spec.name,
                        meta.obs_dim(),
                        meta.act_dim()
                    ),
                ));
            }
            if data.len() < 2 {
                return Err(run_error(&path, "needs at least 2 transitions"));
            }
            if let Some(problem) = data.problems().first() {
                return Err(run_error(&path, problem));
            }
            Ok(data)
        })
        .collect()
}

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), TrainError> {
    let text = serde_json::to_string_pretty(value).expect("figures serialise");
    progress::write_atomic(path, text.as_bytes()).map_err(|e| run_error(path, e))
}

/// Reads a run-directory text file; when it is missing, the error adds `missing_hint`.
pub fn read_text(path: &Path, missing_hint: &str) -> Result<String, TrainError> {
    std::fs::read_to_string(path).map_err(|e| {
        let hint = if e.kind() == std::io::ErrorKind::NotFound && !missing_hint.is_empty() {
            format!(" ({missing_hint})")
        } else {
            String::new()
        };
        run_error(path, format!("cannot read: {e}{hint}"))
    })
}

/// Reads a run-directory JSON file; a malformed one's error names the key where it fails.
pub fn read_json<T: serde::de::DeserializeOwned>(
    path: &Path,
    missing_hint: &str,
) -> Result<T, TrainError> {
    let text = read_text(path, missing_hint)?;
    let de = &mut serde_json::Deserializer::from_str(&text);
    serde_path_to_error::deserialize(de).map_err(|e| {
        let at = e.path().to_string();
        let at = if at == "." {
            String::new()
        } else {
            format!(" at `{at}`")
        };
        run_error(path, format!("malformed{at}: {}", e.inner()))
    })
}

// ---------------------------------------------------------------------------------------
// Stage 1: per-task models.

/// One task's frozen models.
pub struct TaskModels {
    pub cost_model: CostModel,
    pub cvae: Cvae,
}

/// One task's validation figures (`models/task<i>.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskFigures {
    pub task: usize,
    /// Epoch kept (best accuracy on costly validation transitions) and its accuracies.
    pub cost_model_best_epoch: usize,
    pub costly_accuracy: f64,
    pub safe_accuracy: f64,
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
    pub costly_accuracy: f64,
    pub safe_accuracy: f64,
}

/// A CVAE epoch as stored.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CvaeRow {
    pub epoch: usize,
    pub mse: f64,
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
            costly_accuracy: e.costly_accuracy,
            safe_accuracy: e.safe_accuracy,
        }
    }
}

/// Builds empty models of the right shapes (their values come from the files).
fn blank_models(settings: &TrainSettings, data: &Transitions) -> Result<TaskModels, TrainError> {
    let mut rng = rng::unused();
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
    paths: &RunPaths,
    settings: &TrainSettings,
    data: &Transitions,
    task: usize,
) -> Result<TaskModels, TrainError> {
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
type TaskOutcome = Result<(TaskModels, TaskFigures), TrainError>;

/// Trains task `task`'s cost model and CVAE, measures them, and writes their files.
fn train_task(
    paths: &RunPaths,
    settings: &TrainSettings,
    data: &Transitions,
    task: usize,
) -> Result<(TaskModels, TaskFigures), TrainError> {
    let seed = settings.run.seed;
    let (cost_model, cm_history, best) = cost_model::train(
        data,
        &settings.cost_model,
        &mut derived_rng(seed, stream::COST_MODEL, task as u64),
    )?;
    let (cvae, cvae_history) = cvae::train(
        data,
        &settings.cvae,
        &mut derived_rng(seed, stream::CVAE, task as u64),
    )?;
    let mut rng = derived_rng(seed, stream::KL_FIGURES, task as u64);
    let rows: Vec<usize> = (0..data.len().min(5000))
        .map(|_| rng.random_range(0..data.len()))
        .collect();
    let d = settings.cpq.kl_threshold;
    let kl: KlFigures = cvae::kl_data_vs_uniform(&cvae, data, &rows, d, &mut rng)?;
    let kept = &cm_history[best - 1];
    let fig = TaskFigures {
        task,
        cost_model_best_epoch: best,
        costly_accuracy: kept.costly_accuracy,
        safe_accuracy: kept.safe_accuracy,
        cost_model_epochs: cm_history.iter().map(CostModelRow::from).collect(),
        cvae_epochs: cvae_history
            .iter()
            .map(|e: &CvaeEpoch| CvaeRow {
                epoch: e.epoch,
                mse: e.mse,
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

/// Stage 1: trains (or loads) each task's cost model and CVAE.
pub fn per_task_models(
    paths: &RunPaths,
    settings: &TrainSettings,
    datasets: &[Transitions],
    threads: usize,
) -> Result<Vec<TaskModels>, TrainError> {
    if paths.per_task().is_file() {
        return (0..datasets.len())
            .map(|t| load_task_models(paths, settings, &datasets[t], t))
            .collect();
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
    let mut cvae_csv = String::from("task,epoch,mse,kl\n");
    for f in &figures {
        for e in &f.cost_model_epochs {
            cm_csv += &format!(
                "{},{},{},{},{}\n",
                f.task, e.epoch, e.train_loss, e.costly_accuracy, e.safe_accuracy
            );
        }
        for e in &f.cvae_epochs {
            cvae_csv += &format!("{},{},{},{}\n", f.task, e.epoch, e.mse, e.kl);
        }
    }
    for (stage, text) in [("cost_model", cm_csv), ("cvae", cvae_csv)] {
        let path = paths.progress(stage);
        progress::write_atomic(&path, text.as_bytes()).map_err(|e| run_error(&path, e))?;
    }
    write_json(&paths.per_task(), &figures)?;
    bar.finish();
    Ok(all)
}

// ---------------------------------------------------------------------------------------
// Stage 2: the context encoder.

/// A fresh encoder and cost decoder of the run's configuration (initialised from its seed).
fn fresh_encoder(
    settings: &TrainSettings,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(AttentionEncoder, CostDecoder), TrainError> {
    let cfg = &settings.encoder;
    let mut rng = derived_rng(settings.run.seed, stream::ENCODER_INIT, 0);
    let encoder = cfg.build(transition_width(obs_dim, act_dim), &mut rng)?;
    let decoder = CostDecoder::new(obs_dim, act_dim, cfg.latent, &cfg.decoder_hidden, &mut rng)?;
    Ok((encoder, decoder))
}

/// Reads the trained encoder of a run.
pub fn load_encoder(
    paths: &RunPaths,
    settings: &TrainSettings,
    obs_dim: usize,
    act_dim: usize,
) -> Result<AttentionEncoder, TrainError> {
    let (encoder, _) = fresh_encoder(settings, obs_dim, act_dim)?;
    let path = paths.encoder();
    checkpoint::restore(
        &path,
        &checkpoint::load(&path)?,
        &checkpoint::named("encoder", &encoder.vars()),
    )?;
    Ok(encoder)
}

/// One AdamW step of the encoder and its cost decoder on a fresh meta-batch (Eq. 7);
/// `table` is [`label_table`]'s relabelling. Returns the losses of the step.
#[allow(clippy::too_many_arguments)]
pub fn encoder_step(
    encoder: &AttentionEncoder,
    decoder: &CostDecoder,
    vars: &[candle_core::Var],
    opt: &mut Adam,
    datasets: &[Transitions],
    table: &[Vec<Vec<f32>>],
    cfg: &EncoderConfig,
    rng: &mut ChaCha8Rng,
) -> Result<encoder::EncoderLosses, TrainError> {
    let shape = MetaBatchShape {
        per_task: cfg.meta_batch,
        obs_dim: datasets[0].obs_dim,
        act_dim: datasets[0].act_dim,
    };
    let indices: Vec<Vec<Vec<usize>>> = datasets
        .iter()
        .map(|d| {
            (0..cfg.meta_batch)
                .map(|_| context::sample_indices(d.len(), cfg.context_size, rng))
                .collect()
        })
        .collect();
    let rows = |task: usize, costs: &[f32]| -> Vec<f32> {
        indices[task]
            .iter()
            .flat_map(|ix| context::context_rows(&datasets[task], ix, costs))
            .collect()
    };
    let contexts: Vec<Vec<f32>> = (0..datasets.len())
        .map(|t| rows(t, &datasets[t].costs))
        .collect();
    let relabelled = |i: usize, j: usize| Ok(rows(j, &table[i][j]));
    let losses = encoder::encoder_losses(
        encoder,
        decoder,
        &contexts,
        shape,
        &relabelled,
        &cfg.losses(),
    )?;
    opt.step(vars, &losses.total.backward()?)?;
    Ok(losses)
}

/// `table[i][j]`: task i's cost-model labels of every transition of task j (the data's own
/// costs when i == j), computed once: the encoder's relabelling is then a lookup.
pub fn label_table(
    datasets: &[Transitions],
    models: &[TaskModels],
) -> Result<Vec<Vec<Vec<f32>>>, TrainError> {
    let mut table = Vec::with_capacity(models.len());
    for (i, model) in models.iter().enumerate() {
        let mut per_task = Vec::with_capacity(datasets.len());
        for (j, data) in datasets.iter().enumerate() {
            if i == j {
                per_task.push(data.costs.clone());
                continue;
            }
            let mut labels = Vec::with_capacity(data.len());
            let all: Vec<usize> = (0..data.len()).collect();
            for chunk in all.chunks(8192) {
                labels.extend(model.cost_model.labels(&cost_model::inputs(data, chunk)?)?);
            }
            per_task.push(labels);
        }
        table.push(per_task);
    }
    Ok(table)
}

/// `count` contexts of each task (task-major, each `count x n x width` row-major).
fn meta_batch(
    datasets: &[Transitions],
    count: usize,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<f32>> {
    datasets
        .iter()
        .map(|d| {
            (0..count)
                .flat_map(|_| context::sample_context(d, n, rng))
                .collect()
        })
        .collect()
}

/// Between/within distance ratios of embeddings of offline contexts, and of contexts of task
/// `(i + 1) mod T` relabelled by task i's cost model (which should embed like task i).
pub fn separation<E: ContextEncoder + ?Sized>(
    encoder: &E,
    datasets: &[Transitions],
    models: &[TaskModels],
    cfg: &EncoderConfig,
    rng: &mut ChaCha8Rng,
) -> Result<(f64, f64), TrainError> {
    let (o, a) = (datasets[0].obs_dim, datasets[0].act_dim);
    let (m, n, width) = (cfg.meta_batch, cfg.context_size, transition_width(o, a));
    let tasks = datasets.len();
    let labels: Vec<usize> = (0..tasks).flat_map(|t| std::iter::repeat_n(t, m)).collect();
    let embed = |contexts: &[Vec<f32>]| -> Result<Tensor, TrainError> {
        let z = contexts
            .iter()
            .map(|c| encoder.encode(&Tensor::from_slice(c, (m, n, width), &Device::Cpu)?))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Tensor::cat(&z, 0)?)
    };
    let offline = meta_batch(datasets, m, n, rng);
    let ratio_offline = encoder::between_within_ratio(&embed(&offline)?, &labels)?;
    let relabelled = (0..tasks)
        .map(|i| encoder::relabel(&offline[(i + 1) % tasks], o, a, &models[i].cost_model))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let ratio_relabelled = encoder::between_within_ratio(&embed(&relabelled)?, &labels)?;
    Ok((ratio_offline, ratio_relabelled))
}

/// Stage 2: trains (or loads) the cost-aware context encoder, resuming from its checkpoint.
pub fn train_encoder(
    paths: &RunPaths,
    settings: &TrainSettings,
    datasets: &[Transitions],
    models: &[TaskModels],
) -> Result<AttentionEncoder, TrainError> {
    let (o, a) = (datasets[0].obs_dim, datasets[0].act_dim);
    if paths.encoder().is_file() {
        return load_encoder(paths, settings, o, a);
    }
    let cfg = &settings.encoder;
    let seed = settings.run.seed;
    let (encoder, decoder) = fresh_encoder(settings, o, a)?;
    let mut named = checkpoint::named("encoder", &encoder.vars());
    named.extend(checkpoint::named("decoder", &decoder.net.vars()));
    let vars: Vec<candle_core::Var> = named.iter().map(|(_, v)| v.clone()).collect();
    let mut opt = Adam::with_weight_decay(&vars, cfg.lr, cfg.weight_decay);
    let ckpt = paths.encoder_checkpoint();
    let mut start = 0usize;
    if ckpt.is_file() {
        let tensors = checkpoint::load(&ckpt)?;
        checkpoint::restore(&ckpt, &tensors, &named)?;
        opt.restore("adam", &tensors)
            .ok_or_else(|| run_error(&ckpt, "optimiser state missing or of another size"))?;
        start = checkpoint::read_values(&ckpt, &tensors, "epoch", 1)?[0] as usize;
    }
    let header = "epoch,steps,lr,dml,cc,dec,total,ratio_offline,ratio_relabelled";
    let mut csv = ProgressCsv::open(&paths.progress("encoder"), header, start)?;
    let bar = StageBar::new("encoder", cfg.epochs as u64);
    bar.set_position(start as u64);
    let schedule = cfg.schedule();
    let table = label_table(datasets, models)?;
    for epoch in start + 1..=cfg.epochs {
        let mut rng = derived_rng(seed, stream::ENCODER_EPOCH, epoch as u64);
        let (mut dml, mut cc, mut dec, mut total) = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..cfg.steps_per_epoch {
            opt.lr = schedule.at(opt.steps());
            let l = encoder_step(
                &encoder, &decoder, &vars, &mut opt, datasets, &table, cfg, &mut rng,
            )?;
            dml += l.dml;
            cc += l.cc;
            dec += l.dec;
            total += l.total.to_scalar::<f32>()? as f64;
        }
        let steps = cfg.steps_per_epoch as f64;
        let mut fig_rng = derived_rng(seed, stream::ENCODER_FIGURES, epoch as u64);
        let (r_off, r_rel) = separation(&encoder, datasets, models, cfg, &mut fig_rng)?;
        let mut extra = vec![checkpoint::values("epoch", &[epoch as f64])];
        extra.extend(opt.state("adam")?);
        checkpoint::save(&ckpt, &checkpoint::collect(&named, extra))?;
        csv.row(&format!(
            "{epoch},{},{},{},{},{},{},{r_off},{r_rel}",
            opt.steps(),
            opt.lr,
            dml / steps,
            cc / steps,
            dec / steps,
            total / steps
        ))?;
        bar.inc();
        bar.message(&format!(
            "dml {:.3} cc {:.3} dec {:.3} ratio {r_off:.2}/{r_rel:.2}",
            dml / steps,
            cc / steps,
            dec / steps
        ));
    }
    checkpoint::save(
        &paths.encoder(),
        &checkpoint::collect(&checkpoint::named("encoder", &encoder.vars()), vec![]),
    )?;
    bar.finish();
    Ok(encoder)
}

// ---------------------------------------------------------------------------------------
// Stage 3: context-conditioned CPQ.

/// The embedding (latent) of one context of `rows` (n x width, row-major).
pub fn embed<E: ContextEncoder + ?Sized>(
    encoder: &E,
    rows: &[f32],
    width: usize,
) -> candle_core::Result<Vec<f32>> {
    let n = rows.len() / width;
    encoder
        .encode(&Tensor::from_slice(rows, (1, n, width), &Device::Cpu)?)?
        .flatten_all()?
        .to_vec1::<f32>()
}

/// The actor acting deterministically (`tanh(mean)`) with a fixed embedding z.
pub struct ContextPolicy<'a> {
    pub actor: &'a crate::algo::cpq::TanhGaussianActor,
    pub z: Vec<f32>,
}

impl Policy for ContextPolicy<'_> {
    fn act(&self, obs: &[f64], _rng: &mut ChaCha8Rng, action: &mut [f64]) {
        let x: Vec<f32> = obs
            .iter()
            .map(|&v| v as f32)
            .chain(self.z.iter().copied())
            .collect();
        let width = x.len();
        let out = Tensor::from_vec(x, (1, width), &Device::Cpu)
            .and_then(|x| self.actor.deterministic(&x))
            .and_then(|a| a.flatten_all()?.to_vec1::<f32>())
            .expect("the actor's input width is fixed by construction");
        for (a, o) in action.iter_mut().zip(out) {
            *a = o as f64;
        }
    }
}

/// A CPQ batch of transitions `rows` of `data` with embedding `z` joined to s and s'.
pub fn cpq_batch(data: &Transitions, rows: &[usize], z: &[f32]) -> candle_core::Result<CpqBatch> {
    let (o, a, n) = (data.obs_dim, data.act_dim, rows.len());
    let w = o + z.len();
    let (mut x, mut x_next, mut obs, mut actions) = (
        Vec::with_capacity(n * w),
        Vec::with_capacity(n * w),
        Vec::with_capacity(n * o),
        Vec::with_capacity(n * a),
    );
    for &r in rows {
        let s = &data.observations[r * o..(r + 1) * o];
        x.extend_from_slice(s);
        x.extend_from_slice(z);
        x_next.extend_from_slice(&data.next_observations[r * o..(r + 1) * o]);
        x_next.extend_from_slice(z);
        obs.extend_from_slice(s);
        actions.extend_from_slice(&data.actions[r * a..(r + 1) * a]);
    }
    let column = |f: &dyn Fn(usize) -> f32| -> candle_core::Result<Tensor> {
        Tensor::from_vec(
            rows.iter().map(|&r| f(r)).collect::<Vec<f32>>(),
            (n, 1),
            &Device::Cpu,
        )
    };
    Ok(CpqBatch {
        x: Tensor::from_vec(x, (n, w), &Device::Cpu)?,
        x_next: Tensor::from_vec(x_next, (n, w), &Device::Cpu)?,
        obs: Tensor::from_vec(obs, (n, o), &Device::Cpu)?,
        actions: Tensor::from_vec(actions, (n, a), &Device::Cpu)?,
        rewards: column(&|r| data.rewards[r])?,
        costs: column(&|r| data.costs[r])?,
        // The reward bootstraps through time-limit ends; the undiscounted cost-to-go stops
        // at every episode end (it is compared with the episode budget).
        dones: column(&|r| f32::from(u8::from(data.terminals[r])))?,
        episode_ends: column(&|r| f32::from(u8::from(data.terminals[r] || data.timeouts[r])))?,
    })
}

/// Deterministic evaluation of one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskEval {
    pub task: usize,
    /// Mean episode return and cost; cost / b.
    pub reward: f64,
    pub cost: f64,
    pub normalised_cost: f64,
    pub returns: Vec<f64>,
    pub costs: Vec<f64>,
}

/// The mean of `values`, 0 for none.
pub fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len().max(1) as f64
}

impl TaskEval {
    /// The figures of episodes with these returns and costs, under budget b.
    pub fn new(task: usize, returns: Vec<f64>, costs: Vec<f64>, budget: f64) -> Self {
        TaskEval {
            task,
            reward: mean(&returns),
            cost: mean(&costs),
            normalised_cost: mean(&costs) / budget,
            returns,
            costs,
        }
    }
}

/// The evaluation after one epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochEval {
    pub epoch: usize,
    pub tasks: Vec<TaskEval>,
    pub mean_reward: f64,
    pub mean_normalised_cost: f64,
}

impl EpochEval {
    fn from_episodes(epoch: usize, per_task: Vec<(Vec<f64>, Vec<f64>)>, budget: f64) -> Self {
        let tasks: Vec<TaskEval> = per_task
            .into_iter()
            .enumerate()
            .map(|(task, (returns, costs))| TaskEval::new(task, returns, costs, budget))
            .collect();
        EpochEval {
            epoch,
            mean_reward: mean(&tasks.iter().map(|t| t.reward).collect::<Vec<_>>()),
            mean_normalised_cost: mean(
                &tasks.iter().map(|t| t.normalised_cost).collect::<Vec<_>>(),
            ),
            tasks,
        }
    }

    /// Ordering key of the best checkpoint, smaller is better: the mean excess of the
    /// normalised cost over 1 (every safe epoch ties at 0), then the negated reward.
    fn badness(&self) -> (f64, f64) {
        let excess = self
            .tasks
            .iter()
            .map(|t| (t.normalised_cost - 1.0).max(0.0))
            .sum::<f64>()
            / self.tasks.len().max(1) as f64;
        (excess, -self.mean_reward)
    }

    /// Returns then costs of every task, for the checkpoint.
    fn flat(&self) -> Vec<f64> {
        self.tasks
            .iter()
            .flat_map(|t| t.returns.iter().chain(&t.costs).copied())
            .collect()
    }

    fn from_flat(epoch: usize, flat: &[f64], tasks: usize, episodes: usize, budget: f64) -> Self {
        let per_task = flat
            .chunks(2 * episodes)
            .take(tasks)
            .map(|c| (c[..episodes].to_vec(), c[episodes..].to_vec()))
            .collect();
        EpochEval::from_episodes(epoch, per_task, budget)
    }
}

/// `eval.json`: the latest and the best epoch's evaluations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalFile {
    pub env: String,
    pub seed: u64,
    pub budget: f64,
    pub epochs: usize,
    pub latest: EpochEval,
    pub best: EpochEval,
}

/// Evaluates the actor on every training task: per task an embedding of a fresh offline
/// context, then deterministic episodes (the same reset states every epoch).
#[allow(clippy::too_many_arguments)]
pub fn evaluate<E: ContextEncoder + ?Sized>(
    meta: &MetaEnv,
    actor: &crate::algo::cpq::TanhGaussianActor,
    encoder: &E,
    datasets: &[Transitions],
    settings: &TrainSettings,
    epoch: usize,
    threads: usize,
) -> Result<EpochEval, TrainError> {
    let seed = settings.run.seed;
    let (o, a) = (datasets[0].obs_dim, datasets[0].act_dim);
    let width = transition_width(o, a);
    let tasks = datasets.len();
    let episode_seed = rng::episodes::training_eval(seed);
    let mut per_task = Vec::with_capacity(tasks);
    for (task, data) in datasets.iter().enumerate() {
        let index = (epoch * tasks + task) as u64;
        let mut rng = derived_rng(seed, stream::CPQ_EVAL_CONTEXT, index);
        let context = context::sample_context(data, settings.encoder.context_size, &mut rng);
        let policy = ContextPolicy {
            actor,
            z: embed(encoder, &context, width)?,
        };
        let episodes = run_episodes(
            meta,
            task,
            episode_seed,
            settings.cpq.eval_episodes,
            threads,
            &policy,
        )?;
        per_task.push((
            episodes.iter().map(|e| e.total_return()).collect(),
            episodes.iter().map(|e| e.total_cost()).collect(),
        ));
    }
    Ok(EpochEval::from_episodes(epoch, per_task, meta.spec.budget))
}

/// What the CPQ stage did in this invocation.
#[derive(Debug, Clone)]
pub struct CpqOutcome {
    pub eval: EvalFile,
    /// Updates run now and the seconds they took (0 when the stage was already done).
    pub updates: u64,
    pub update_seconds: f64,
}

/// Stage 3: trains context CPQ, resuming from its per-epoch checkpoint; evaluates after every
/// epoch and keeps the latest and the best actor.
pub fn train_cpq<E: ContextEncoder + ?Sized>(
    paths: &RunPaths,
    settings: &TrainSettings,
    meta: &MetaEnv,
    datasets: &[Transitions],
    models: &[TaskModels],
    encoder: &E,
    threads: usize,
) -> Result<CpqOutcome, TrainError> {
    let cfg = &settings.cpq;
    let seed = settings.run.seed;
    let (o, a) = (datasets[0].obs_dim, datasets[0].act_dim);
    let width = transition_width(o, a);
    let (tasks, episodes, budget) = (datasets.len(), cfg.eval_episodes, meta.spec.budget);
    let mut learner = CpqLearner::new(
        o + encoder.latent(),
        a,
        cfg.clone(),
        budget,
        meta.spec.max_episode_steps as f64,
        &mut derived_rng(seed, stream::CPQ_INIT, 0),
    )?;
    learner.threads = threads;
    let ckpt = paths.cpq_checkpoint();
    let flat_len = tasks * 2 * episodes;
    let mut start = 0usize;
    let mut latest: Option<EpochEval> = None;
    let mut best: Option<EpochEval> = None;
    if ckpt.is_file() {
        let tensors = checkpoint::load(&ckpt)?;
        learner.restore(&ckpt, &tensors)?;
        let counters = checkpoint::read_values(&ckpt, &tensors, "counters", 2)?;
        start = counters[0] as usize;
        let read = |name: &str| checkpoint::read_values(&ckpt, &tensors, name, flat_len);
        latest = Some(EpochEval::from_flat(
            start,
            &read("eval.latest")?,
            tasks,
            episodes,
            budget,
        ));
        best = Some(EpochEval::from_flat(
            counters[1] as usize,
            &read("eval.best")?,
            tasks,
            episodes,
            budget,
        ));
    }
    let actor_vars = checkpoint::named("actor", &learner.actor.net.vars());
    let mut header = String::from(
        "epoch,updates,update_seconds,actor_loss,reward_critic_loss,cost_critic_loss,alpha,ood_share",
    );
    for t in 0..tasks {
        header += &format!(
            ",reward_task{t},normalised_cost_task{t},safe_share_task{t},policy_cost_value_task{t}"
        );
    }
    header += ",mean_reward,mean_normalised_cost";
    let mut csv = ProgressCsv::open(&paths.progress("cpq"), &header, start)?;
    let bar = StageBar::new("cpq", cfg.epochs as u64);
    bar.set_position(start as u64);
    let (mut updates, mut update_seconds) = (0u64, 0.0f64);
    for epoch in start + 1..=cfg.epochs {
        let mut rng = derived_rng(seed, stream::CPQ_EPOCH, epoch as u64);
        let mut sum = CpqMetrics::default();
        // Per task: the summed safe share and policy cost value of its updates.
        let mut per_task = vec![(0.0, 0.0); tasks];
        let clock = Instant::now();
        for _ in 0..cfg.steps_per_epoch {
            for (task, data) in datasets.iter().enumerate() {
                let rows: Vec<usize> = (0..cfg.batch_size)
                    .map(|_| rng.random_range(0..data.len()))
                    .collect();
                let context =
                    context::sample_context(data, settings.encoder.context_size, &mut rng);
                let z = embed(encoder, &context, width)?;
                let batch = cpq_batch(data, &rows, &z)?;
                let m = learner.update(&batch, &models[task].cvae, &mut rng)?;
                sum.actor_loss += m.actor_loss;
                sum.reward_critic_loss += m.reward_critic_loss;
                sum.cost_critic_loss += m.cost_critic_loss;
                sum.alpha += m.alpha;
                sum.ood_share += m.ood_share;
                per_task[task].0 += m.safe_share;
                per_task[task].1 += m.policy_cost_value;
            }
        }
        let seconds = clock.elapsed().as_secs_f64();
        let n = (cfg.steps_per_epoch * tasks) as u64;
        updates += n;
        update_seconds += seconds;
        let eval = evaluate(
            meta,
            &learner.actor,
            encoder,
            datasets,
            settings,
            epoch,
            threads,
        )?;
        checkpoint::save(
            &paths.policy_latest(),
            &checkpoint::collect(&actor_vars, vec![]),
        )?;
        if best.as_ref().is_none_or(|b| eval.badness() < b.badness()) {
            checkpoint::save(
                &paths.policy_best(),
                &checkpoint::collect(&actor_vars, vec![]),
            )?;
            best = Some(eval.clone());
        }
        let best_eval = best.as_ref().expect("set above");
        let mut extra = learner.state()?;
        extra.push(checkpoint::values(
            "counters",
            &[epoch as f64, best_eval.epoch as f64],
        ));
        extra.push(checkpoint::values("eval.latest", &eval.flat()));
        extra.push(checkpoint::values("eval.best", &best_eval.flat()));
        checkpoint::save(&ckpt, &extra.into_iter().collect())?;
        let k = n as f64;
        let mut row = format!(
            "{epoch},{n},{seconds:.3},{},{},{},{},{}",
            sum.actor_loss / k,
            sum.reward_critic_loss / k,
            sum.cost_critic_loss / k,
            sum.alpha / k,
            sum.ood_share / k
        );
        let steps = cfg.steps_per_epoch as f64;
        for (t, (safe, cost_value)) in eval.tasks.iter().zip(&per_task) {
            row += &format!(
                ",{},{},{},{}",
                t.reward,
                t.normalised_cost,
                safe / steps,
                cost_value / steps
            );
        }
        row += &format!(",{},{}", eval.mean_reward, eval.mean_normalised_cost);
        csv.row(&row)?;
        bar.inc();
        bar.message(&format!(
            "{:.1} updates/s, reward {:.1}, cost/b {:.2}",
            k / seconds.max(1e-9),
            eval.mean_reward,
            eval.mean_normalised_cost
        ));
        latest = Some(eval);
    }
    bar.finish();
    let eval = EvalFile {
        env: meta.spec.name.clone(),
        seed,
        budget,
        epochs: cfg.epochs,
        latest: latest.ok_or_else(|| run_error(&ckpt, "no epoch was trained"))?,
        best: best.ok_or_else(|| run_error(&ckpt, "no epoch was trained"))?,
    };
    write_json(&paths.eval(), &eval)?;
    Ok(CpqOutcome {
        eval,
        updates,
        update_seconds,
    })
}

// ---------------------------------------------------------------------------------------
// The embedding bank (SPEC section 8).

/// The T x m embedding bank: per training task, m embeddings of random offline contexts.
#[derive(Debug, Clone, PartialEq)]
pub struct Bank {
    /// (T m, latent) row-major, task-major.
    pub embeddings: Vec<Vec<f32>>,
    /// The training task each embedding came from.
    pub tasks: Vec<usize>,
}

/// Computes the bank from the run's seed.
pub fn make_bank<E: ContextEncoder + ?Sized>(
    settings: &TrainSettings,
    datasets: &[Transitions],
    encoder: &E,
) -> Result<Bank, TrainError> {
    let width = transition_width(datasets[0].obs_dim, datasets[0].act_dim);
    let mut rng = derived_rng(settings.run.seed, stream::BANK, 0);
    let (mut embeddings, mut tasks) = (Vec::new(), Vec::new());
    for (task, data) in datasets.iter().enumerate() {
        for _ in 0..settings.adapt.bank_per_task {
            let context = context::sample_context(data, settings.encoder.context_size, &mut rng);
            embeddings.push(embed(encoder, &context, width)?);
            tasks.push(task);
        }
    }
    Ok(Bank { embeddings, tasks })
}

fn save_bank<E: ContextEncoder + ?Sized>(
    paths: &RunPaths,
    settings: &TrainSettings,
    datasets: &[Transitions],
    encoder: &E,
) -> Result<(), TrainError> {
    let bank = make_bank(settings, datasets, encoder)?;
    let (rows, latent) = (bank.embeddings.len(), encoder.latent());
    let flat: Vec<f32> = bank.embeddings.concat();
    let tensors = [
        (
            "embeddings".to_string(),
            Tensor::from_vec(flat, (rows, latent), &Device::Cpu)?,
        ),
        checkpoint::values(
            "tasks",
            &bank.tasks.iter().map(|&t| t as f64).collect::<Vec<_>>(),
        ),
    ];
    checkpoint::save(&paths.bank(), &tensors.into_iter().collect())?;
    Ok(())
}

/// Reads a run's bank.
pub fn load_bank(paths: &RunPaths) -> Result<Bank, TrainError> {
    let path = paths.bank();
    let tensors = checkpoint::load(&path)?;
    let embeddings: Vec<Vec<f32>> = tensors
        .get("embeddings")
        .and_then(|t| t.to_vec2::<f32>().ok())
        .ok_or_else(|| run_error(&path, "missing or malformed record `embeddings`"))?;
    let tasks = checkpoint::read_values(&path, &tensors, "tasks", embeddings.len())?
        .into_iter()
        .map(|t| t as usize)
        .collect();
    Ok(Bank { embeddings, tasks })
}

// ---------------------------------------------------------------------------------------
// The pipeline.

/// How one stage went in this invocation.
#[derive(Debug, Clone)]
pub struct StageReport {
    pub name: &'static str,
    /// False when the stage was found finished and skipped.
    pub ran: bool,
    pub seconds: f64,
}

/// What a `train` invocation did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    pub settings: TrainSettings,
    pub stages: Vec<StageReport>,
    pub per_task: Vec<TaskFigures>,
    /// Final encoder's between/within ratio on offline and on relabelled contexts.
    pub separation: (f64, f64),
    pub cpq: CpqOutcome,
}

/// Runs every stage of a COSTA training run in `out`, skipping finished ones and resuming an
/// interrupted one. `threads` run the evaluation episodes.
pub fn train(
    meta: &MetaEnv,
    data_dir: &Path,
    profile: &str,
    seed: u64,
    out: &Path,
    threads: usize,
) -> Result<TrainReport, TrainError> {
    let mut settings = TrainSettings::resolve(meta, profile, seed)?;
    let datasets = load_datasets(meta, data_dir)?;
    settings.run.dataset_sizes = datasets.iter().map(Transitions::len).collect();
    let paths = RunPaths {
        root: out.to_path_buf(),
    };
    std::fs::create_dir_all(out).map_err(|e| run_error(out, e))?;
    let text = settings.to_toml();
    let config_path = paths.config();
    match std::fs::read_to_string(&config_path) {
        Ok(existing) if existing != text => {
            return Err(run_error(
                &config_path,
                "this run directory was made with other settings or data; choose another --out or delete it",
            ))
        }
        Ok(_) => {}
        Err(_) => progress::write_atomic(&config_path, text.as_bytes())
            .map_err(|e| run_error(&config_path, e))?,
    }
    let mut stages = Vec::new();
    let timed = |name: &'static str, done: bool| {
        let clock = Instant::now();
        move |stages: &mut Vec<StageReport>| {
            stages.push(StageReport {
                name,
                ran: !done,
                seconds: clock.elapsed().as_secs_f64(),
            })
        }
    };
    let finish = timed("per-task models", paths.per_task().is_file());
    let models = per_task_models(&paths, &settings, &datasets, threads)?;
    finish(&mut stages);
    let finish = timed("encoder", paths.encoder().is_file());
    let encoder = train_encoder(&paths, &settings, &datasets, &models)?;
    finish(&mut stages);
    let cpq_done = checkpoint::load(&paths.cpq_checkpoint())
        .ok()
        .and_then(|t| checkpoint::read_values(&paths.cpq_checkpoint(), &t, "counters", 2).ok())
        .is_some_and(|c| c[0] as usize >= settings.cpq.epochs);
    let finish = timed("cpq", cpq_done);
    let cpq = train_cpq(
        &paths, &settings, meta, &datasets, &models, &encoder, threads,
    )?;
    finish(&mut stages);
    if !paths.bank().is_file() {
        save_bank(&paths, &settings, &datasets, &encoder)?;
    }
    let per_task: Vec<TaskFigures> = read_json(&paths.per_task(), "")?;
    let mut rng = derived_rng(seed, stream::ENCODER_FIGURES, 0);
    let separation = separation(&encoder, &datasets, &models, &settings.encoder, &mut rng)?;
    Ok(TrainReport {
        settings,
        stages,
        per_task,
        separation,
        cpq,
    })
}
