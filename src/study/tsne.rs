//! Figure 4 (docs/method.md §9): do a method's task embeddings separate tasks that differ in cost
//! alone? One behaviour policy (a collection's final CPO policy, the same for every method)
//! rolls out trajectories in every training task; each trajectory is one context `[s, a, c, s']`;
//! every method's encoder embeds them; t-SNE (the `bhtsne` crate) projects each method's
//! embeddings to 2-D. Two figures that do not depend on the picture sit beside it: the
//! leave-one-out k-nearest-neighbour task accuracy and the between/within distance ratio of the
//! embeddings themselves ([`crate::algo::encoder::between_within_ratio_of_points`]), and the
//! accuracy of the 2-D projection.

use crate::algo::encoder::ContextEncoder;
use crate::config::{self, check, ConfigError, Invalid};
use crate::data::context;
use crate::env::rollout::{run_episodes, Episode, Policy};
use crate::env::{EnvError, MetaEnv};
use crate::eval::embed;
use crate::rng::{self, episodes};
use rand::Rng;
use serde::Deserialize;

/// The study's settings, `assets/studies/tsne.toml`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TsneConfig {
    /// Behaviour trajectories per training task.
    pub trajectories: usize,
    /// t-SNE's perplexity (effective neighbours per point).
    pub perplexity: f64,
    /// t-SNE's gradient epochs.
    pub epochs: usize,
    /// k of the k-nearest-neighbour task accuracy.
    pub neighbours: usize,
}

impl TsneConfig {
    /// The settings file, `assets/studies/tsne.toml`.
    pub fn path() -> std::path::PathBuf {
        config::assets_dir().join("studies/tsne.toml")
    }

    /// Reads and checks `assets/studies/tsne.toml`.
    pub fn load() -> Result<Self, ConfigError> {
        let path = Self::path();
        let cfg: TsneConfig = config::load_toml(&path)?;
        cfg.validate()
            .map_err(|(key, message)| ConfigError::invalid(&path, key, message))?;
        Ok(cfg)
    }

    /// Range checks; the error names the key.
    pub fn validate(&self) -> Result<(), Invalid> {
        check::counts(&[
            ("trajectories", self.trajectories),
            ("epochs", self.epochs),
            ("neighbours", self.neighbours),
        ])?;
        check::positive(&[("perplexity", self.perplexity)])
    }

    /// Why `points` points are too few for this perplexity and k (t-SNE needs more than
    /// 3 x perplexity neighbours per point; the vote needs k of them).
    pub fn check_points(&self, points: usize) -> Result<(), String> {
        let needed = (3.0 * self.perplexity).ceil() as usize + 1;
        if points < needed.max(self.neighbours + 1) {
            return Err(format!(
                "{points} trajectories are too few for perplexity {} and {} neighbours \
                 (at least {}: raise `trajectories` or lower `perplexity` in assets/studies/tsne.toml)",
                self.perplexity,
                self.neighbours,
                needed.max(self.neighbours + 1)
            ));
        }
        Ok(())
    }
}

/// The behaviour trajectories, every training task's in task order; trajectory i is a context
/// of `rows[i].len() / width` transitions from task `task[i]`.
#[derive(Debug, Clone, PartialEq)]
pub struct BehaviourContexts {
    pub task: Vec<usize>,
    pub rows: Vec<Vec<f32>>,
    /// Episode return and cost.
    pub reward: Vec<f64>,
    pub cost: Vec<f64>,
}

/// An episode as a context: rows `[s, a, c, s']`, one per step, with the actions as the policy
/// produced them (as the datasets store them).
pub fn episode_rows(episode: &Episode) -> Vec<f32> {
    let mut rows = Vec::new();
    let mut obs = &episode.initial_obs;
    for (action, step) in episode.actions.iter().zip(&episode.steps) {
        context::push_row(&mut rows, obs, action, step.cost, &step.obs);
        obs = &step.obs;
    }
    rows
}

/// `per_task` episodes of `policy` in every training task of `meta`, on up to `threads` threads;
/// the same for any number of threads.
pub fn behaviour_contexts(
    meta: &MetaEnv,
    policy: &dyn Policy,
    per_task: usize,
    seed: u64,
    threads: usize,
) -> Result<BehaviourContexts, EnvError> {
    let mut out = BehaviourContexts {
        task: Vec::new(),
        rows: Vec::new(),
        reward: Vec::new(),
        cost: Vec::new(),
    };
    for task in 0..meta.spec.num_train_tasks() {
        let seed = episodes::tsne_behaviour(seed, task);
        for episode in run_episodes(meta, task, seed, per_task, threads, policy)? {
            out.task.push(task);
            out.rows.push(episode_rows(&episode));
            out.reward.push(episode.total_return());
            out.cost.push(episode.total_cost());
        }
    }
    Ok(out)
}

/// The embedding of every context (one row each) by `encoder`.
pub fn embed_contexts<E: ContextEncoder + ?Sized>(
    encoder: &E,
    contexts: &BehaviourContexts,
    width: usize,
) -> candle_core::Result<Vec<Vec<f32>>> {
    contexts
        .rows
        .iter()
        .map(|rows| embed(encoder, rows, width))
        .collect()
}

fn squared_distance<T: Copy + Into<f64>>(a: &[T], b: &[T]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x.into() - y.into()).powi(2))
        .sum()
}

/// Leave-one-out k-nearest-neighbour accuracy: the share of points whose `k` nearest other
/// points (Euclidean) vote for their own label; a tied vote goes to the label of the nearest
/// point among the tied labels.
pub fn knn_accuracy<T: Copy + Into<f64>>(points: &[Vec<T>], labels: &[usize], k: usize) -> f64 {
    let n = points.len();
    let correct = (0..n)
        .filter(|&i| {
            let mut others: Vec<(f64, usize)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (squared_distance(&points[i], &points[j]), labels[j]))
                .collect();
            others.sort_by(|a, b| a.0.total_cmp(&b.0));
            let nearest = &others[..k.min(others.len())];
            let votes = |label: usize| nearest.iter().filter(|(_, l)| *l == label).count();
            let most = nearest.iter().map(|&(_, l)| votes(l)).max().unwrap_or(0);
            // `nearest` is sorted by distance: the first label with the most votes wins ties.
            nearest
                .iter()
                .find(|&&(_, l)| votes(l) == most)
                .map(|&(_, l)| l)
                == Some(labels[i])
        })
        .count();
    correct as f64 / n.max(1) as f64
}

/// The 2-D t-SNE projection of `points` (exact t-SNE on squared Euclidean distances, started
/// from N(0, 1e-4 I) drawn from `seed`, on one thread so that the result is the same on every
/// machine with the same floating point). Checks the number of points first.
pub fn project(points: &[Vec<f32>], cfg: &TsneConfig, seed: u64) -> Result<Vec<[f64; 2]>, String> {
    cfg.check_points(points.len())?;
    let mut rng = rng::derived_rng(seed, rng::purpose::TSNE_INIT, 0);
    let initial: Vec<f64> = (0..2 * points.len())
        .map(|_| 1e-2 * rng.sample::<f64, _>(rand_distr::StandardNormal))
        .collect();
    let samples: Vec<&[f32]> = points.iter().map(Vec::as_slice).collect();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| format!("t-SNE thread pool: {e}"))?;
    let flat = pool.install(|| {
        bhtsne::tSNE::<f64, &[f32], 2>::new(&samples)
            .perplexity(cfg.perplexity)
            .epochs(cfg.epochs)
            .initial_embedding(initial)
            .exact(|a, b| squared_distance(a, b))
            .embedding()
    });
    Ok(flat.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_votes_and_ties() {
        // Label 0 at 0, 0.2, 0.4; label 1 at 0.5, 3, 3.2.
        let points: Vec<Vec<f64>> = [0.0, 0.2, 0.4, 0.5, 3.0, 3.2]
            .iter()
            .map(|&x| vec![x])
            .collect();
        let labels = [0, 0, 0, 1, 1, 1];
        // k = 1: 0.4's nearest is 0.5 (label 1) and 0.5's is 0.4 (label 0): 4 of 6.
        assert!((knn_accuracy(&points, &labels, 1) - 4.0 / 6.0).abs() < 1e-12);
        // k = 3: 0.4 -> {0.5, 0.2, 0.0} votes 0 (right); 0.5 -> {0.4, 0.2, 0.0} (wrong): 5 of 6.
        assert!((knn_accuracy(&points, &labels, 3) - 5.0 / 6.0).abs() < 1e-12);
        // k = 2, a tie: 0.5 -> {0.4 (0), 0.2 (0)} wrong; 3.0 -> {3.2 (1), 0.5 (1)} right;
        // 0.4 -> {0.5 (1), 0.2 (0)}: tied, the nearest (label 1) wins: wrong.
        assert!((knn_accuracy(&points, &labels, 2) - 4.0 / 6.0).abs() < 1e-12);
    }

    #[test]
    fn ratio_by_hand() {
        let points = vec![vec![0.0f32], vec![1.0], vec![10.0], vec![11.0]];
        // within: |0-1| = |10-11| = 1; between: 10, 11, 9, 10 -> 10.
        let ratio = crate::algo::encoder::between_within_ratio_of_points(&points, &[0, 0, 1, 1]);
        assert!((ratio - 10.0).abs() < 1e-12);
    }
}
