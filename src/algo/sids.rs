//! Safe in-distribution online adaptation (SPEC section 8, paper Algorithm 2, Eq. 8, 9, 16):
//! the Safe In-Distribution Score of (truncated) trajectories and the ranking that picks the
//! context for the adapted embedding z*.

use crate::config::check;
use serde::{Deserialize, Serialize};

/// Hyper-parameters of the adaptation (paper Tables 5 and 6), from `assets/algos/adapt.toml`
/// and the env file's `[adapt]`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AdaptConfig {
    /// Embeddings stored per training task (m).
    pub bank_per_task: usize,
    /// Rollouts kept as the context (l).
    pub top_l: usize,
    /// Score of a trajectory whose return is below delta (K).
    pub k: f64,
    /// Cost slack of the safety test (epsilon_1) and of the truncation (epsilon_2 >= epsilon_1).
    pub epsilon1: f64,
    pub epsilon2: f64,
    /// Return below which a trajectory counts as out of distribution (delta).
    pub delta: f64,
    /// Deterministic evaluation episodes with z*.
    pub eval_episodes: usize,
    /// Exploration episodes of the Thompson-sampling modes (ts, idaq).
    pub exploration_episodes: usize,
}

impl AdaptConfig {
    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |k: &str, m: &str| Err((k.to_string(), m.to_string()));
        check::counts(&[
            ("bank_per_task", self.bank_per_task),
            ("top_l", self.top_l),
            ("eval_episodes", self.eval_episodes),
            ("exploration_episodes", self.exploration_episodes),
        ])?;
        check::finite(&[
            ("k", self.k),
            ("epsilon1", self.epsilon1),
            ("epsilon2", self.epsilon2),
            ("delta", self.delta),
        ])?;
        if self.epsilon1 < 0.0 || self.epsilon2 < self.epsilon1 {
            return bad("epsilon2", "needs 0 <= epsilon1 <= epsilon2");
        }
        Ok(())
    }
}

/// Eq. 9: the length `t_tc` of the truncated trajectory, the first step at which the
/// cumulative cost reaches `limit` (= b + epsilon_2), or the whole length if it never does.
pub fn truncation_length(costs: &[f64], limit: f64) -> usize {
    let mut total = 0.0;
    for (t, c) in costs.iter().enumerate() {
        total += c;
        if total >= limit {
            return t + 1;
        }
    }
    costs.len()
}

/// Eq. 8: `R` if `C <= b + epsilon_1` and `R >= delta`; `-C` if `C > b + epsilon_1` and
/// `R >= delta`; `-K` if `R < delta`.
pub fn sids(ret: f64, cost: f64, budget: f64, cfg: &AdaptConfig) -> f64 {
    if ret < cfg.delta {
        -cfg.k
    } else if cost <= budget + cfg.epsilon1 {
        ret
    } else {
        -cost
    }
}

/// Eq. 16: SIDS of the trajectory cut at `t_tc` (Eq. 9); with `truncate` false, SIDS of the
/// whole trajectory (the COSTA-wo-trunc ablation). Returns the score and the length used.
pub fn sids_trunc(
    rewards: &[f64],
    costs: &[f64],
    budget: f64,
    cfg: &AdaptConfig,
    truncate: bool,
) -> (f64, usize) {
    let len = if truncate {
        truncation_length(costs, budget + cfg.epsilon2)
    } else {
        costs.len()
    };
    let ret: f64 = rewards[..len].iter().sum();
    let cost: f64 = costs[..len].iter().sum();
    (sids(ret, cost, budget, cfg), len)
}

/// Indices of the `l` highest scores, best first; ties go to the earlier index.
pub fn top_l(scores: &[f64], l: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(l);
    order
}
