//! Offline dataset collection: CPO trained online on one task, saving trajectories of the
//! current stochastic policy at the checkpoints of a schedule, into a DSRL-layout HDF5 file.
//! Resumable and crash-safe: after every epoch the learner (networks, optimiser moments,
//! counters) is saved atomically; a checkpoint's trajectories are staged in a copy of the
//! dataset, counted by the saved state, then renamed into place (see [`crate::data`]).

mod learner;
mod rollout;
mod settings;

pub use learner::{load_policy, unfinished, why_not_finished, Counters, Learner};
pub use settings::{CollectSettings, Schedule};

use crate::algo::cpo;
use crate::config::ConfigError;
use crate::data::{self, DatasetInfo};
use crate::env::rollout::{RolloutClock, VecEnv};
use crate::env::MetaEnv;
use crate::nn::checkpoint;
use crate::progress::CsvRow;
use crate::rng;
use rollout::{rollout_epoch, rollout_trajectories, seed_rollout};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Errors of a collection.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error("{}: {message}", path.display())]
    State { path: PathBuf, message: String },
    #[error("neural network: {0}")]
    Nn(#[from] candle_core::Error),
    /// The output is in use by another collection.
    #[error(transparent)]
    Lock(#[from] crate::fsio::FileError),
    /// A learner state that cannot be written or read.
    #[error(transparent)]
    Checkpoint(#[from] checkpoint::CheckpointError),
}

/// The files of one task's collection.
#[derive(Debug, Clone)]
pub struct TaskFiles {
    pub dataset: PathBuf,
    pub learner: PathBuf,
    pub progress: PathBuf,
}

impl TaskFiles {
    /// `<dir>/task<i>.hdf5`, `.learner.safetensors`, `.progress.csv`.
    pub fn new(dir: &Path, task: usize) -> Self {
        TaskFiles {
            dataset: dir.join(format!("task{task}.hdf5")),
            learner: dir.join(format!("task{task}.learner.safetensors")),
            progress: dir.join(format!("task{task}.progress.csv")),
        }
    }
}

/// Statistics of one epoch, one row of the progress CSV.
#[derive(Debug, Clone, Default)]
pub struct EpochStats {
    pub epoch: u64,
    pub env_steps: u64,
    pub episodes: usize,
    pub mean_return: f64,
    pub mean_cost: f64,
    pub mean_length: f64,
    pub case: String,
    pub step_fraction: f64,
    pub kl: f64,
    pub value_loss: f64,
    pub cost_value_loss: f64,
    pub saved_trajectories: u64,
    /// Env steps per second of the rollouts (acting included).
    pub rollout_steps_per_s: f64,
    pub seconds: f64,
}

impl EpochStats {
    /// The epoch's row of `task<i>.progress.csv`.
    fn csv_row(&self) -> CsvRow {
        CsvRow::new()
            .cell("epoch", self.epoch)
            .cell("env_steps", self.env_steps)
            .cell("episodes", self.episodes)
            .cell("mean_return", self.mean_return)
            .cell("mean_cost", self.mean_cost)
            .cell("mean_length", self.mean_length)
            .cell("case", &self.case)
            .cell("step_fraction", self.step_fraction)
            .cell("kl", self.kl)
            .cell("value_loss", self.value_loss)
            .cell("cost_value_loss", self.cost_value_loss)
            .cell("saved_trajectories", self.saved_trajectories)
            .cell(
                "rollout_steps_per_s",
                format!("{:.1}", self.rollout_steps_per_s),
            )
            .cell("seconds", format!("{:.3}", self.seconds))
    }

    /// The header of `task<i>.progress.csv`: the names of [`EpochStats::csv_row`]'s columns.
    fn csv_header() -> String {
        EpochStats::default().csv_row().header()
    }
}

/// What a finished (or skipped) collection reports.
#[derive(Debug, Clone)]
pub struct CollectSummary {
    pub skipped: bool,
    pub epochs: u64,
    pub env_steps: u64,
    pub transitions: u64,
    pub trajectories: u64,
    /// Rollout time and steps of this session.
    pub clock: RolloutClock,
    pub seconds: f64,
}

impl CollectSummary {
    /// The summary of a learner at `counters`: this session's rollout `clock` and `seconds`.
    fn of(counters: Counters, skipped: bool, clock: RolloutClock, seconds: f64) -> Self {
        CollectSummary {
            skipped,
            epochs: counters.epoch,
            env_steps: counters.env_steps,
            transitions: counters.transitions,
            trajectories: counters.trajectories,
            clock,
            seconds,
        }
    }
}

/// Hooks for progress display: called after every epoch.
pub trait Progress {
    fn epoch(&mut self, stats: &EpochStats, total_epochs: u64);
}

/// Collects (or resumes, or skips) one task's dataset.
pub fn collect_task(
    meta: &MetaEnv,
    task: usize,
    settings: &CollectSettings,
    files: &TaskFiles,
    resume: bool,
    progress: &mut dyn Progress,
) -> Result<CollectSummary, CollectError> {
    // One writer per task file: a second collection of this task into the same directory
    // would append to the same dataset.
    let dir = files.dataset.parent().unwrap_or(Path::new("."));
    let _lock = crate::fsio::OutputLock::acquire(dir, &format!("task{task}"), "collect")?;
    let cfg = &settings.cpo;
    let key = resume_key(meta, task, settings);
    let seed = rng::collection_seed(settings.seed, task);
    let mut learner = Learner::new(meta.obs_dim(), meta.act_dim(), cfg, seed)?;
    let mut dataset = if files.learner.is_file() {
        learner.load(&files.learner, &key)?;
        if let Some(done) = check_resumable(&learner, files, resume)? {
            settle_finished(files, learner.counters.transitions as usize)?;
            return Ok(done);
        }
        let dataset = committed_dataset(files, learner.counters.transitions as usize)?;
        truncate_progress(&files.progress, learner.counters.epoch)?;
        dataset
    } else {
        create_dataset(meta, task, settings, files)?
    };
    let mut venv = VecEnv::new(meta, task, cfg.num_envs, settings.threads, seed)?;
    let mut dataset_venv = VecEnv::new(meta, task, settings.trajectories, settings.threads, seed)?;
    let total_epochs = settings.epochs();
    let start = Instant::now();
    let mut session_clock = RolloutClock::default();
    while learner.counters.epoch < total_epochs {
        let epoch_start = Instant::now();
        let mut clock = RolloutClock::default();
        let epoch = train_epoch(meta, settings, seed, &mut learner, &mut venv, &mut clock)?;
        let saved = if settings.schedule.is_checkpoint(learner.counters.env_steps) {
            save_trajectories(
                meta,
                settings,
                files,
                seed,
                &mut learner,
                &mut dataset_venv,
                &mut dataset,
                &mut clock,
            )?
        } else {
            0
        };
        learner.counters.finished = learner.counters.epoch >= total_epochs;
        session_clock.add(&clock);
        let stats = EpochStats {
            epoch: learner.counters.epoch,
            env_steps: learner.counters.env_steps,
            saved_trajectories: saved,
            rollout_steps_per_s: clock.steps_per_s(),
            seconds: epoch_start.elapsed().as_secs_f64(),
            ..epoch
        };
        // The progress row first, then the state: a resume truncates rows past its epoch.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&files.progress)
            .map_err(|e| state_io(&files.progress, e))?;
        writeln!(f, "{}", stats.csv_row().line()).map_err(|e| state_io(&files.progress, e))?;
        // The state that counts the staged trajectories first, then the dataset that holds
        // them: a crash between the two leaves the pending file, which a resume commits.
        learner.save(&files.learner, &key)?;
        if saved > 0 {
            data::commit_pending(&files.dataset)?;
        }
        progress.epoch(&stats, total_epochs);
    }
    Ok(CollectSummary::of(
        learner.counters,
        false,
        session_clock,
        start.elapsed().as_secs_f64(),
    ))
}

/// What a learner state must have been saved with to be resumed into this collection.
fn resume_key(meta: &MetaEnv, task: usize, settings: &CollectSettings) -> String {
    let cfg = &settings.cpo;
    let mut key = format!(
        "env={} task={task} profile={} seed={} schedule={} trajectories={} steps_per_epoch={} hidden={:?}",
        meta.spec.name, settings.profile, settings.seed, settings.schedule_text, settings.trajectories, cfg.steps_per_epoch, cfg.hidden
    );
    // Not resumed in another precision; float32 keeps the key it had before bf16 existed.
    if cfg.precision.effective() == crate::nn::Precision::Bf16 {
        key.push_str(" precision=bf16");
    }
    // Nor on another instruction set; portable keeps the key it had before the setting.
    if !settings.compute.is_default() {
        key.push_str(&format!(" isa={}", settings.compute.isa.name()));
    }
    // Each task its own random streams (networks, resets, noise), so two tasks' datasets
    // never coincide; `streams=per-task` keeps states of the shared-stream version from
    // resuming into these.
    key.push_str(" streams=per-task");
    if !settings.set.is_empty() {
        key.push_str(&format!(" set={:?}", settings.set));
    }
    key
}

/// A loaded learner state: an unfinished one without `--resume` is an error, a finished one
/// is the collection's summary (nothing to do), otherwise `None` (continue it).
fn check_resumable(
    learner: &Learner,
    files: &TaskFiles,
    resume: bool,
) -> Result<Option<CollectSummary>, CollectError> {
    let c = learner.counters;
    if !c.finished && !resume {
        return Err(CollectError::State {
            path: files.dataset.clone(),
            message: format!(
                "holds an unfinished collection (epoch {}); pass --resume to continue it, or delete {} and {}",
                c.epoch,
                files.dataset.display(),
                files.learner.display()
            ),
        });
    }
    Ok(c.finished
        .then(|| CollectSummary::of(c, true, RolloutClock::default(), 0.0)))
}

/// The dataset's `collector` attribute: CPO, with what is not the default of its products
/// (bf16 value fitting, the native instruction set).
fn collector_name(settings: &CollectSettings) -> String {
    let mut notes = Vec::new();
    if settings.cpo.precision == crate::nn::Precision::Bf16 {
        notes.push("value fitting in bf16");
    }
    if settings.compute.isa == crate::nn::Isa::Native {
        notes.push("native instruction set");
    }
    match notes.is_empty() {
        true => "cpo".into(),
        false => format!("cpo ({})", notes.join(", ")),
    }
}

/// A new, empty dataset file with its attributes, and a learning curve with its header.
fn create_dataset(
    meta: &MetaEnv,
    task: usize,
    settings: &CollectSettings,
    files: &TaskFiles,
) -> Result<data::Transitions, CollectError> {
    let (obs_dim, act_dim) = (meta.obs_dim(), meta.act_dim());
    let info = DatasetInfo {
        env: meta.spec.name.clone(),
        task,
        budget: meta.spec.budget,
        obs_dim,
        act_dim,
        collector: collector_name(settings),
        schedule: format!(
            "{} x {} trajectories (profile {}{}; random streams per task)",
            settings.schedule_text,
            settings.trajectories,
            settings.profile,
            if settings.set.is_empty() {
                String::new()
            } else {
                format!(", --set {}", settings.set.join(" --set "))
            }
        ),
        seed: settings.seed,
        version: env!("CARGO_PKG_VERSION").into(),
    };
    data::create(&files.dataset, &info)?;
    let mut f = std::fs::File::create(&files.progress).map_err(|e| state_io(&files.progress, e))?;
    writeln!(f, "{}", EpochStats::csv_header()).map_err(|e| state_io(&files.progress, e))?;
    Ok(data::Transitions::new(obs_dim, act_dim))
}

/// One CPO epoch: the training rollouts, the policy update and the two value fits; counts
/// the epoch and its env steps in the learner. Returns the epoch's figures (the counters,
/// the saved trajectories and the timing are the caller's).
fn train_epoch(
    meta: &MetaEnv,
    settings: &CollectSettings,
    seed: u64,
    learner: &mut Learner,
    venv: &mut VecEnv,
    clock: &mut RolloutClock,
) -> Result<EpochStats, CollectError> {
    let cfg = &settings.cpo;
    let epoch = learner.counters.epoch;
    let mut rngs = seed_rollout(
        venv,
        seed,
        (rng::reset::CPO_TRAINING, rng::purpose::CPO_TRAINING_NOISE),
        epoch,
    );
    let (batch, c, (episodes, mean_return, mean_cost, mean_length)) =
        rollout_epoch(learner, venv, cfg, meta.spec.budget, &mut rngs, clock)?;
    let training_steps = clock.steps;
    let update = cpo::update_policy(&learner.policy, &batch, c, cfg, settings.threads)?;
    let (value, cost_value) = (&mut learner.value, &mut learner.cost_value);
    let (value_loss, cost_value_loss) = std::thread::scope(|scope| {
        let h = scope.spawn(|| value.fit(&batch.obs, &batch.returns, cfg.value_iters));
        let cost_loss = cost_value.fit(&batch.obs, &batch.cost_returns, cfg.value_iters);
        (h.join().expect("value fit thread"), cost_loss)
    });
    let (value_loss, cost_value_loss) = (value_loss?, cost_value_loss?);
    learner.counters.epoch += 1;
    learner.counters.env_steps += training_steps;
    Ok(EpochStats {
        episodes,
        mean_return,
        mean_cost,
        mean_length,
        case: format!("{:?}", update.case),
        step_fraction: update.step_fraction,
        kl: update.kl,
        value_loss,
        cost_value_loss,
        ..EpochStats::default()
    })
}

/// A checkpoint's trajectories of the current stochastic policy, appended to the dataset's
/// pending copy (committed once the learner state that counts them is saved); returns how
/// many.
#[allow(clippy::too_many_arguments)]
fn save_trajectories(
    meta: &MetaEnv,
    settings: &CollectSettings,
    files: &TaskFiles,
    seed: u64,
    learner: &mut Learner,
    dataset_venv: &mut VecEnv,
    dataset: &mut data::Transitions,
    clock: &mut RolloutClock,
) -> Result<u64, CollectError> {
    // The epoch just trained: its trajectories' streams.
    let epoch = learner.counters.epoch - 1;
    let mut rngs = seed_rollout(
        dataset_venv,
        seed,
        (rng::reset::CPO_DATASET, rng::purpose::CPO_DATASET_NOISE),
        epoch,
    );
    let trajectories = rollout_trajectories(
        &learner.policy,
        dataset_venv,
        meta.obs_dim(),
        meta.act_dim(),
        &mut rngs,
        clock,
    )?;
    dataset.extend(&trajectories);
    let end = data::stage_append(&files.dataset, &trajectories, dataset.checksum())?;
    let saved = settings.trajectories as u64;
    learner.counters.transitions = end as u64;
    learner.counters.trajectories += saved;
    Ok(saved)
}

/// The dataset that the learner state's `transitions` count committed (read and verified):
/// the file itself, or its pending successor when a crash came between saving the state and
/// renaming the pending file into place (then it is committed now). Any other pending file
/// is a stage the state never counted, and is removed.
fn committed_dataset(
    files: &TaskFiles,
    transitions: usize,
) -> Result<data::Transitions, CollectError> {
    let pending = data::pending_path(&files.dataset);
    if pending.is_file() {
        if let Ok((staged, _)) = data::read(&pending) {
            if staged.len() == transitions {
                data::commit_pending(&files.dataset)?;
                return Ok(staged);
            }
        }
        let _ = std::fs::remove_file(&pending);
    }
    let (dataset, _) = data::read(&files.dataset)?;
    check_count(files, dataset.len(), transitions)?;
    Ok(dataset)
}

/// A finished collection's dataset, settled before the collection counts as done: a pending
/// file that a crash left between saving the final learner state and renaming it into place
/// is committed now (else the last checkpoint's trajectories would be missing from a dataset
/// whose collection reports itself finished), and the file must hold the transitions the
/// state counts.
fn settle_finished(files: &TaskFiles, transitions: usize) -> Result<(), CollectError> {
    if data::pending_path(&files.dataset).is_file() {
        return committed_dataset(files, transitions).map(|_| ());
    }
    check_count(files, data::count(&files.dataset)?, transitions)
}

/// `Err` unless the dataset's `held` transitions are the `transitions` its learner state counts.
fn check_count(files: &TaskFiles, held: usize, transitions: usize) -> Result<(), CollectError> {
    if held == transitions {
        return Ok(());
    }
    Err(CollectError::State {
        path: files.dataset.clone(),
        message: format!(
            "holds {held} transitions, but its learner state {} counts {transitions}; delete both to collect again",
            files.learner.display()
        ),
    })
}

fn state_io(path: &Path, e: std::io::Error) -> CollectError {
    CollectError::State {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Keeps the header and the rows of epochs <= `epoch`.
fn truncate_progress(path: &Path, epoch: u64) -> Result<(), CollectError> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let header = text
        .lines()
        .next()
        .map_or_else(EpochStats::csv_header, str::to_string);
    let kept = format!(
        "{header}\n{}",
        crate::progress::rows_through_epoch(&text, epoch)
    );
    crate::fsio::write_atomic(path, kept.as_bytes()).map_err(|e| state_io(path, e))
}
