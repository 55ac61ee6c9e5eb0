//! The derived random streams: every random draw of every stage comes from
//! [`derived_rng`]`(seed, purpose, index)` with one named purpose below and the epoch, task or
//! episode as index, so a resumed stage continues exactly as an uninterrupted one would and one
//! seed gives bit-identical files on one machine.
//!
//! Env resets draw from their own streams (`Env::reseed(seed, stream)`); the first stream of
//! each purpose is named in [`reset`], and the seeds of independent evaluation episodes
//! (`run_episodes`) in [`episodes`]. The numbers are those earlier versions used, so existing
//! datasets and runs reproduce.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A deterministic RNG for one purpose and index under a run's seed.
pub fn derived_rng(seed: u64, purpose: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(index);
    rng
}

/// The seed of task `task`'s collection under the user's `seed`: every stream of a task's
/// CPO run (networks, resets, action noise) derives from it, so tasks never share draws.
pub fn collection_seed(seed: u64, task: usize) -> u64 {
    use rand::RngCore;
    derived_rng(seed, purpose::COLLECTION_TASK, task as u64).next_u64()
}

/// An RNG for networks whose values are overwritten from a file right after (blank shapes),
/// and for deterministic policies that draw nothing.
pub fn unused() -> ChaCha8Rng {
    derived_rng(0, 0, 0)
}

/// The purposes of [`derived_rng`] streams.
pub mod purpose {
    /// A task's collection seed (index: task; see [`super::collection_seed`]).
    pub const COLLECTION_TASK: u64 = 4;
    /// CPO's initial networks (index 0).
    pub const CPO_INIT: u64 = 1;
    /// CPO's action noise while training (index: epoch x envs + env).
    pub const CPO_TRAINING_NOISE: u64 = 2;
    /// CPO's action noise of the dataset trajectories (index: epoch x trajectories + k).
    pub const CPO_DATASET_NOISE: u64 = 3;
    /// Per-task models: cost-model ensemble, CVAE, their KL figures (index: task).
    pub const COST_MODEL: u64 = 100;
    pub const CVAE: u64 = 101;
    pub const KL_FIGURES: u64 = 102;
    /// The encoder stage: initial networks (0), meta-batches (epoch), figures (epoch).
    pub const ENCODER_INIT: u64 = 200;
    pub const ENCODER_EPOCH: u64 = 201;
    pub const ENCODER_FIGURES: u64 = 202;
    /// The CPQ stage: initial networks (0), batches and contexts (epoch), evaluation contexts
    /// (epoch x tasks + task).
    pub const CPQ_INIT: u64 = 300;
    pub const CPQ_EPOCH: u64 = 301;
    pub const CPQ_EVAL_CONTEXT: u64 = 302;
    /// Seeds the evaluation episodes of training (see [`super::episodes::training_eval`]).
    pub const CPQ_EVAL_EPISODES: u64 = 303;
    /// The embedding bank's contexts (index 0).
    pub const BANK: u64 = 400;
    /// Thompson-sampling exploration's action noise (index: task x episodes + episode).
    pub const ADAPT_THOMPSON: u64 = 500;
    /// The oracle's offline context of the test task (index: task).
    pub const ADAPT_ORACLE: u64 = 501;
    /// A probabilistic encoder's draws of z during Thompson sampling (PEARL), per task.
    pub const ADAPT_POSTERIOR: u64 = 502;
    /// The t-SNE study's initial 2-D embedding (index 0).
    pub const TSNE_INIT: u64 = 600;
}

/// The first env-reset stream of each purpose under a seed (`Env::reseed(seed, first + k)`).
pub mod reset {
    /// CPO's training envs: `TRAINING + epoch x envs + env`.
    pub const CPO_TRAINING: u64 = 2;
    /// CPO's dataset trajectories: `DATASET + epoch x trajectories + k`.
    pub const CPO_DATASET: u64 = 1_000_000_000;
    /// Adaptation's rollout with bank entry k: `BANK_ROLLOUT + k`.
    pub const BANK_ROLLOUT: u64 = 1000;
    /// Adaptation's exploration episode k: `EXPLORATION + k`.
    pub const EXPLORATION: u64 = 2000;
}

/// Seeds of independent episodes run by `run_episodes` (episode k: reset stream 2k, policy
/// stream 2k + 1 of that seed).
pub mod episodes {
    /// Training's evaluation episodes (the same reset states every epoch).
    pub fn training_eval(seed: u64) -> u64 {
        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ super::purpose::CPQ_EVAL_EPISODES
    }
    /// The evaluation episodes after adaptation.
    pub fn adapted_eval(seed: u64) -> u64 {
        seed.wrapping_add(77)
    }
    /// The t-SNE study's behaviour episodes in training task `task` (each task its own
    /// resets and action noise).
    pub fn tsne_behaviour(seed: u64, task: usize) -> u64 {
        (seed ^ 0x75_6E_65).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ task as u64
    }
}
