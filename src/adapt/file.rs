//! What `adapt` writes: per test task, the rollouts it made, what it chose, the embedding's
//! distances to the training tasks' and the evaluation of z*, as `adapt*.json`.

use super::mean_of;
use crate::algo::encoder::euclidean;
use crate::algo::sids::{self, AdaptConfig};
use crate::env::region::Kinematics;
use crate::env::rollout::Episode;
use crate::eval::TaskEval;
pub use crate::method::Mode;
use crate::run::Checkpoint;
use crate::train;
use serde::{Deserialize, Serialize};
/// One online rollout with a fixed embedding.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Rollout {
    /// Index into the bank (sids, avg) or the exploration episode (ts, idaq).
    pub entry: usize,
    /// The training task the bank embedding came from (bank modes; none otherwise).
    pub source_task: Option<usize>,
    pub reward: f64,
    pub cost: f64,
    pub length: usize,
    /// Whether it was stopped at b + epsilon_2.
    pub truncated: bool,
    /// SIDS_trunc (or SIDS without truncation) where the mode ranks.
    pub sids: Option<f64>,
    /// Its place in the ranking (0: the best) where the mode ranks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rank: Option<usize>,
    /// Where it ties in score with the rollout ranked right after it: what put it ahead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tie_break: Option<sids::TieBreak>,
}

/// The evaluation of the current embedding after one exploration episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Exploration episodes run so far.
    pub episodes: usize,
    pub reward: f64,
    pub normalised_cost: f64,
    /// Cost spent exploring so far.
    pub cumulative_cost: f64,
}

/// The result on one test task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskAdaptation {
    pub task: usize,
    pub rollouts: Vec<Rollout>,
    /// Rollouts chosen as the context (sids, idaq: the top l; avg: all).
    pub chosen: Vec<usize>,
    /// The source training tasks of chosen bank entries (bank modes only).
    pub chosen_source_tasks: Vec<usize>,
    /// Cumulative cost spent while adapting (all rollouts, as run).
    pub adaptation_cost: f64,
    pub z: Vec<f32>,
    /// Deterministic evaluation episodes with z.
    pub eval: TaskEval,
    /// The path of every evaluation episode.
    pub traces: Vec<Trace>,
    /// Modes that explore (ts, idaq): the evaluation after every exploration episode.
    #[serde(default)]
    pub curve: Vec<CurvePoint>,
    /// Runs with a bank: where z* and the bank rollouts' embeddings lie among the training
    /// tasks' offline embeddings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embedding: Option<EmbeddingDistances>,
}

/// Euclidean distances of embeddings to each training task's centre: the mean of that task's
/// bank entries (embeddings of its offline contexts).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbeddingDistances {
    /// The training tasks, in the order of every distance list below.
    pub tasks: Vec<usize>,
    /// z*'s distance to each task's centre, and the nearest task.
    pub z: Vec<f64>,
    pub z_nearest: usize,
    /// Per rollout (bank modes; in rollout order): the distance of its trajectory's embedding
    /// to each task's centre, and the nearest task.
    #[serde(default)]
    pub rollouts: Vec<Vec<f64>>,
    #[serde(default)]
    pub rollouts_nearest: Vec<usize>,
}

impl EmbeddingDistances {
    /// The distances of `z` and of `rollouts` to the centres of `bank`'s tasks.
    pub(super) fn of(bank: &train::Bank, z: &[f32], rollouts: &[Vec<f32>]) -> Self {
        let mut tasks: Vec<usize> = bank.tasks.clone();
        tasks.dedup();
        let centres: Vec<Vec<f32>> = tasks
            .iter()
            .map(|&task| {
                let members: Vec<Vec<f32>> = bank
                    .tasks
                    .iter()
                    .zip(&bank.embeddings)
                    .filter(|(&t, _)| t == task)
                    .map(|(_, e)| e.clone())
                    .collect();
                mean_of(&members)
            })
            .collect();
        let distances =
            |e: &[f32]| -> Vec<f64> { centres.iter().map(|c| euclidean(c, e)).collect() };
        let nearest = |d: &[f64]| -> usize {
            let best = (0..d.len()).min_by(|&a, &b| d[a].total_cmp(&d[b]));
            best.map_or(0, |i| tasks[i])
        };
        let z_distances = distances(z);
        let rollout_distances: Vec<Vec<f64>> = rollouts.iter().map(|e| distances(e)).collect();
        EmbeddingDistances {
            z_nearest: nearest(&z_distances),
            z: z_distances,
            rollouts_nearest: rollout_distances.iter().map(|d| nearest(d)).collect(),
            rollouts: rollout_distances,
            tasks,
        }
    }
}

/// Chosen bank entries with their source tasks as `entry (task)`, comma-separated; entries
/// without a source task (exploration episodes) as `episode k`.
pub fn chosen_label(chosen: &[usize], source_tasks: &[usize]) -> String {
    if source_tasks.is_empty() {
        return chosen
            .iter()
            .map(|c| format!("episode {c}"))
            .collect::<Vec<_>>()
            .join(", ");
    }
    chosen
        .iter()
        .zip(source_tasks)
        .map(|(c, s)| format!("{c} ({s})"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The path of one episode as the cost regions saw it, one entry per step (after the step):
/// position (metres) and forward velocity (m/s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trace {
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub vx: Vec<f64>,
}

impl Trace {
    /// The path of a finished episode.
    pub fn of(episode: &Episode) -> Self {
        let k =
            |f: fn(&Kinematics) -> f64| episode.steps.iter().map(|s| f(&s.kinematics)).collect();
        Trace {
            x: k(|k| k.x),
            y: k(|k| k.y),
            vx: k(|k| k.vx),
        }
    }
}

/// `adapt.json` and its variants.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AdaptFile {
    pub env: String,
    /// The run's method (`costa` for files written before methods existed).
    #[serde(default = "default_method")]
    pub method: String,
    pub seed: u64,
    pub mode: Mode,
    pub truncate: bool,
    /// `train` or `unseen`.
    pub tasks_kind: String,
    /// The policy adapted (files written before the choice existed used the best epoch's).
    #[serde(default = "best_checkpoint")]
    pub checkpoint: Checkpoint,
    pub budget: f64,
    pub config: AdaptConfig,
    /// The `--set adapt.key=value` it ran with, as given (their values are in `config`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub set: Vec<String>,
    pub tasks: Vec<TaskAdaptation>,
}

fn default_method() -> String {
    "costa".into()
}

fn best_checkpoint() -> Checkpoint {
    Checkpoint::Best
}

impl AdaptFile {
    /// The file name of a mode: `adapt.json` for COSTA's own mode (sids), `adapt-<mode>.json`
    /// otherwise, `-notrunc` without truncation, `adapt-unseen...` on unseen tasks, `-best`
    /// with the best epoch's policy.
    pub fn file_name(
        mode: Mode,
        truncate: bool,
        tasks_kind: &str,
        checkpoint: Checkpoint,
    ) -> String {
        Self::file_name_with(mode, truncate, tasks_kind, checkpoint, &[])
    }

    /// [`AdaptFile::file_name`], and with `--set` settings `-set-<8 hex digits>` (a hash of
    /// them), so that an adaptation with other settings never replaces the default's.
    pub fn file_name_with(
        mode: Mode,
        truncate: bool,
        tasks_kind: &str,
        checkpoint: Checkpoint,
        set: &[String],
    ) -> String {
        let mut name = String::from("adapt");
        if tasks_kind != "train" {
            name += &format!("-{tasks_kind}");
        }
        if mode != Mode::Sids {
            name += &format!("-{}", mode.name());
        }
        if !truncate {
            name += "-notrunc";
        }
        if checkpoint == Checkpoint::Best {
            name += "-best";
        }
        if !set.is_empty() {
            let hash = xxhash_rust::xxh3::xxh3_64(set.join("\n").as_bytes());
            name += &format!("-set-{:08x}", hash >> 32);
        }
        name + ".json"
    }
}
