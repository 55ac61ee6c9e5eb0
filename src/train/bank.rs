//! The embedding bank of the adaptation (docs/method.md §8): m embeddings per training task,
//! each of a random offline context, saved by `train` and read by `adapt`.

use crate::algo::encoder::ContextEncoder;
use crate::data::context::{self, transition_width};
use crate::data::Transitions;
use crate::eval::embed;
use crate::nn::checkpoint;
use crate::rng::{derived_rng, purpose};
use crate::run::{run_error, RunContext, RunError, RunPaths, TrainSettings};
use candle_core::{Device, Tensor};

/// The T x m embedding bank: per training task, m embeddings of random offline contexts.
#[derive(Debug, Clone, PartialEq)]
pub struct Bank {
    /// (T m, latent) row-major, task-major.
    pub embeddings: Vec<Vec<f32>>,
    /// The env task each embedding came from (a training task, or a transfer's task).
    pub tasks: Vec<usize>,
}

/// Computes the bank from the run's seed; `env_tasks` names each dataset's env task.
pub fn make_bank<E: ContextEncoder + ?Sized>(
    settings: &TrainSettings,
    datasets: &[Transitions],
    env_tasks: &[usize],
    encoder: &E,
) -> Result<Bank, RunError> {
    let width = transition_width(datasets[0].obs_dim, datasets[0].act_dim);
    let mut rng = derived_rng(settings.run.seed, purpose::BANK, 0);
    let (mut embeddings, mut tasks) = (Vec::new(), Vec::new());
    for (&task, data) in env_tasks.iter().zip(datasets) {
        for _ in 0..settings.adapt.bank_per_task {
            let context = context::sample_context(data, settings.encoder.context_size, &mut rng);
            embeddings.push(embed(encoder, &context, width)?);
            tasks.push(task);
        }
    }
    Ok(Bank { embeddings, tasks })
}

/// Computes the bank and writes it to the run's `bank.safetensors`.
pub fn save_bank<E: ContextEncoder + ?Sized>(
    ctx: &RunContext,
    encoder: &E,
) -> Result<(), RunError> {
    let paths = &ctx.paths;
    let bank = make_bank(&ctx.settings, &ctx.datasets, &ctx.tasks, encoder)?;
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
pub fn load_bank(paths: &RunPaths) -> Result<Bank, RunError> {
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

/// Whether `bank` is what the run's settings make: m embeddings of `latent` values for each
/// of the run's env tasks, finite, task-major.
pub fn bank_fits(
    bank: &Bank,
    settings: &TrainSettings,
    env_tasks: &[usize],
    latent: usize,
) -> bool {
    let m = settings.adapt.bank_per_task;
    bank.embeddings.len() == env_tasks.len() * m
        && bank.tasks
            == env_tasks
                .iter()
                .flat_map(|&t| std::iter::repeat_n(t, m))
                .collect::<Vec<_>>()
        && bank
            .embeddings
            .iter()
            .all(|z| z.len() == latent && z.iter().all(|v| v.is_finite()))
}
