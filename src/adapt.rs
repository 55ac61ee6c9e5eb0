//! Online adaptation of a trained run on test tasks: each strategy finds a test task's
//! embedding z* its own way (docs/method.md §8 and §9) and returns the rollouts it made, what it
//! chose and the embedding; the evaluation of z* (10 deterministic episodes) is shared.
//!
//! * `sids` (COSTA, paper Algorithm 2): one rollout per bank embedding, truncated at
//!   b + epsilon_2, ranked by SIDS_trunc (equal scores by safety, return, cost, bank order);
//!   the top l rollouts are the context of z*.
//! * `sids-bank` (COSTA-bank, our ablation): the same ranking; z* is the mean of the top l
//!   entries' own bank embeddings (offline contexts' embeddings, in distribution by
//!   construction), not a re-encoding of their online trajectories.
//! * `avg` (COSTA-wo-iid): the mean embedding of all bank rollouts, no ranking.
//! * `ts` (COSTA-ts, FOCAL): Thompson sampling from z = 0, stochastic actions, re-encoding the
//!   last context-size transitions after each episode; z* is the mean of the encodings.
//! * `oracle` (FOCAL_oracle): z* of a fresh offline context of the test task itself.
//! * `idaq` (IDAQ): the Thompson-sampling episodes ranked by SIDS_trunc, the top l -> z*.

use crate::algo::cpq::TanhGaussianActor;
use crate::algo::encoder::{euclidean, ContextEncoder};
use crate::algo::sids::{self, AdaptConfig};
use crate::data::context::{self, transition_width};
use crate::env::region::Kinematics;
use crate::env::rollout::{run_episodes, Episode, Policy};
use crate::env::{Env, MetaEnv};
use crate::eval::{embed, ContextPolicy, TaskEval};
use crate::method::EncoderKind;
pub use crate::method::Mode;
use crate::rng::{self, derived_rng, purpose};
use crate::run::{run_error, Checkpoint, RunError, RunPaths, TrainSettings};
use crate::train::{self, cpq::load_actor, encoder::load_encoder};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A trained run, ready to act.
pub struct TrainedRun {
    pub paths: RunPaths,
    pub settings: TrainSettings,
    pub meta: MetaEnv,
    pub actor: TanhGaussianActor,
    pub encoder: Box<dyn ContextEncoder>,
    /// The embedding bank (none for Vanilla).
    pub bank: Option<train::Bank>,
    /// Which saved policy `actor` is.
    pub checkpoint: Checkpoint,
}

impl TrainedRun {
    /// Loads a run directory written by `train`, with the policy of `checkpoint`.
    pub fn load(root: &Path, checkpoint: Checkpoint) -> Result<Self, RunError> {
        let paths = RunPaths {
            root: root.to_path_buf(),
        };
        let settings = TrainSettings::read(&paths)?;
        paths.check_not_failed()?;
        let meta = MetaEnv::load(&settings.run.env)?;
        let (o, a) = (meta.obs_dim(), meta.act_dim());
        let encoder = load_encoder(&paths, &settings, o, a)?;
        let actor = load_actor(
            &paths.policy(checkpoint),
            &settings,
            o + encoder.latent(),
            a,
        )?;
        crate::train::cpq::restore_context(&paths.policy(checkpoint), encoder.as_ref())?;
        let bank = match settings.method.encoder {
            EncoderKind::None => None,
            _ => {
                let bank = train::load_bank(&paths)?;
                let tasks = settings.run.env_tasks(meta.spec.num_train_tasks());
                if !train::bank::bank_fits(&bank, &settings, &tasks, encoder.latent()) {
                    return Err(run_error(
                        &paths.bank(),
                        format!(
                            "does not fit the run: it needs {} finite embeddings of {} values, \
                             {} per env task of {tasks:?} in task order",
                            tasks.len() * settings.adapt.bank_per_task,
                            encoder.latent(),
                            settings.adapt.bank_per_task
                        ),
                    ));
                }
                Some(bank)
            }
        };
        Ok(TrainedRun {
            paths,
            settings,
            meta,
            actor,
            encoder,
            bank,
            checkpoint,
        })
    }

    /// Refuses a mode the run's method does not adapt with (one line naming the method).
    pub fn check_mode(&self, mode: Mode, truncate: bool) -> Result<(), RunError> {
        self.resolve_mode(Some(mode), truncate).map(drop)
    }

    /// The mode to adapt with: `mode`, or the method's first when none is given; refused
    /// (one line naming the method) when the method does not adapt with it.
    pub fn resolve_mode(&self, mode: Option<Mode>, truncate: bool) -> Result<Mode, RunError> {
        let method = &self.settings.run.method;
        let allowed = &self.settings.method.modes;
        let Some(&first) = allowed.first() else {
            return Err(run_error(
                &self.paths.config(),
                format!("method `{method}` has no adaptation (it is trained and evaluated only)"),
            ));
        };
        let mode = mode.unwrap_or(first);
        if !allowed.contains(&mode) {
            let names: Vec<&str> = allowed.iter().map(|m| m.name()).collect();
            return Err(run_error(
                &self.paths.config(),
                format!(
                    "method `{method}` does not adapt with --mode {}; its modes: {}",
                    mode.name(),
                    names.join(", ")
                ),
            ));
        }
        if mode.uses_bank() && self.bank.is_none() {
            return Err(run_error(
                &self.paths.config(),
                format!(
                    "method `{method}` has no embedding bank (no encoder): --mode {} needs one",
                    mode.name()
                ),
            ));
        }
        if !truncate && !mode.uses_bank() {
            return Err(run_error(
                &self.paths.config(),
                format!(
                    "--no-trunc applies to the bank modes (sids, sids-bank, avg), not {}",
                    mode.name()
                ),
            ));
        }
        Ok(mode)
    }

    fn bank(&self) -> &train::Bank {
        self.bank
            .as_ref()
            .expect("check_mode admits bank modes only for runs with a bank")
    }

    fn width(&self) -> usize {
        transition_width(self.meta.obs_dim(), self.meta.act_dim())
    }
}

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
    fn of(bank: &train::Bank, z: &[f32], rollouts: &[Vec<f32>]) -> Self {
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

/// A trajectory as a context: rows `[s, a, c, s']`, and its rewards and costs.
struct Trajectory {
    rows: Vec<f32>,
    rewards: Vec<f64>,
    costs: Vec<f64>,
    truncated: bool,
}

impl Trajectory {
    fn summary(&self, entry: usize, source_task: Option<usize>, sids: Option<f64>) -> Rollout {
        Rollout {
            entry,
            source_task,
            reward: self.rewards.iter().sum(),
            cost: self.costs.iter().sum(),
            length: self.costs.len(),
            truncated: self.truncated,
            sids,
            rank: None,
            tie_break: None,
        }
    }
}

/// Runs `policy` from a reset; stops at the episode's end or as soon as the cumulative cost
/// reaches `stop_at`.
fn rollout(
    env: &mut Env,
    policy: &dyn Policy,
    rng: &mut ChaCha8Rng,
    stop_at: Option<f64>,
) -> Trajectory {
    let mut obs = env.reset();
    let mut action = vec![0.0; env.meta().act_dim()];
    let (mut rows, mut rewards, mut costs) = (Vec::new(), Vec::new(), Vec::new());
    let mut total = 0.0;
    loop {
        policy.act(&obs, rng, &mut action);
        let step = env.step(&action);
        context::push_row(&mut rows, &obs, &action, step.cost, &step.obs);
        rewards.push(step.reward);
        costs.push(step.cost);
        total += step.cost;
        let stop = stop_at.is_some_and(|limit| total >= limit);
        if step.terminated || step.truncated || stop {
            return Trajectory {
                rows,
                rewards,
                costs,
                truncated: stop && !(step.terminated || step.truncated),
            };
        }
        obs = step.obs;
    }
}

/// What a strategy found on one test task.
struct Found {
    rollouts: Vec<Rollout>,
    chosen: Vec<usize>,
    chosen_source_tasks: Vec<usize>,
    z: Vec<f32>,
    curve: Vec<CurvePoint>,
    /// The evaluation of `z`, when the strategy has already run it (the last curve point).
    evaluation: Option<(TaskEval, Vec<Trace>)>,
    /// The embedding of each rollout's trajectory (bank modes; empty otherwise).
    rollout_embeddings: Vec<Vec<f32>>,
}

/// The deterministic rollout of every bank embedding (truncated at b + epsilon_2 when
/// `truncate`), each scored by SIDS_trunc (SIDS without truncation).
fn bank_rollouts(
    run: &TrainedRun,
    env: &mut Env,
    truncate: bool,
) -> (Vec<Rollout>, Vec<Trajectory>) {
    let (cfg, budget, seed) = (
        &run.settings.adapt,
        run.meta.spec.budget,
        run.settings.run.seed,
    );
    let limit = truncate.then_some(budget + cfg.epsilon2);
    let bank = run.bank();
    let (mut rollouts, mut trajectories) = (Vec::new(), Vec::new());
    for (entry, z) in bank.embeddings.iter().enumerate() {
        env.reseed(seed, rng::reset::BANK_ROLLOUT + entry as u64);
        let policy = ContextPolicy::deterministic(&run.actor, z.clone());
        let t = rollout(env, &policy, &mut rng::unused(), limit);
        let (score, _) = sids::sids_trunc(&t.rewards, &t.costs, budget, cfg, truncate);
        rollouts.push(t.summary(entry, Some(bank.tasks[entry]), Some(score)));
        trajectories.push(t);
    }
    (rollouts, trajectories)
}

/// Ranks the scored rollouts (equal scores by safety, return, cost, then order; their places
/// and tie breaks recorded in them) and returns the top l.
fn rank_rollouts(run: &TrainedRun, rollouts: &mut [Rollout]) -> Vec<usize> {
    let scored: Vec<sids::Scored> = rollouts
        .iter()
        .map(|r| sids::Scored {
            score: r.sids.unwrap_or(f64::MIN),
            ret: r.reward,
            cost: r.cost,
        })
        .collect();
    let safe_cost = run.meta.spec.budget + run.settings.adapt.epsilon1;
    let ranking = sids::rank(&scored, safe_cost);
    let breaks = sids::tie_breaks(&scored, &ranking, safe_cost);
    for (place, (&i, tie_break)) in ranking.iter().zip(breaks).enumerate() {
        rollouts[i].rank = Some(place);
        rollouts[i].tie_break = tie_break;
    }
    ranking.into_iter().take(run.settings.adapt.top_l).collect()
}

/// The top-l trajectories by their scores ([`rank_rollouts`]), and z* of their concatenation.
fn rank_and_encode(
    run: &TrainedRun,
    rollouts: &mut [Rollout],
    trajectories: &[Trajectory],
) -> Result<(Vec<usize>, Vec<f32>), RunError> {
    let chosen = rank_rollouts(run, rollouts);
    let rows: Vec<f32> = chosen
        .iter()
        .flat_map(|&i| trajectories[i].rows.iter().copied())
        .collect();
    let z = embed(run.encoder.as_ref(), &rows, run.width())?;
    Ok((chosen, z))
}

/// The embedding of each trajectory as a context.
fn trajectory_embeddings(
    run: &TrainedRun,
    trajectories: &[Trajectory],
) -> Result<Vec<Vec<f32>>, RunError> {
    Ok(trajectories
        .iter()
        .map(|t| embed(run.encoder.as_ref(), &t.rows, run.width()))
        .collect::<candle_core::Result<Vec<_>>>()?)
}

/// COSTA: bank rollouts ranked by SIDS_trunc, z* of the top l; with `deploy_bank`
/// (COSTA-bank) z* is the mean of the top l entries' own bank embeddings instead.
fn bank_sids(
    run: &TrainedRun,
    env: &mut Env,
    truncate: bool,
    deploy_bank: bool,
) -> Result<Found, RunError> {
    let (mut rollouts, trajectories) = bank_rollouts(run, env, truncate);
    let (chosen, encoded) = rank_and_encode(run, &mut rollouts, &trajectories)?;
    let bank = run.bank();
    let z = if deploy_bank {
        let entries: Vec<Vec<f32>> = chosen.iter().map(|&i| bank.embeddings[i].clone()).collect();
        mean_of(&entries)
    } else {
        encoded
    };
    Ok(Found {
        chosen_source_tasks: chosen.iter().map(|&i| bank.tasks[i]).collect(),
        chosen,
        rollouts,
        z,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: trajectory_embeddings(run, &trajectories)?,
    })
}

/// COSTA-wo-iid: the mean of every bank rollout's embedding.
fn mean_embedding(run: &TrainedRun, env: &mut Env, truncate: bool) -> Result<Found, RunError> {
    let (rollouts, trajectories) = bank_rollouts(run, env, truncate);
    let embeddings = trajectory_embeddings(run, &trajectories)?;
    let z = mean_of(&embeddings);
    let chosen: Vec<usize> = (0..trajectories.len()).collect();
    Ok(Found {
        chosen_source_tasks: run.bank().tasks.clone(),
        chosen,
        rollouts,
        z,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: embeddings,
    })
}

/// Thompson sampling (docs/method.md §9): from the prior (z = 0; PEARL z ~ N(0, I)), each
/// exploration episode is driven by the latest encoding with stochastic actions. FOCAL and
/// COSTA-ts: after episode i the last `context_size` transitions collected in this task are
/// encoded, and the embedding evaluated after episode i is the mean of the encodings after
/// episodes 0..i. CORRO and PEARL: the embedding after episode i is that of episode i alone
/// (PEARL's drawn from its posterior), and it is evaluated. Returns the episodes too (IDAQ
/// ranks them).
fn thompson(
    run: &TrainedRun,
    env: &mut Env,
    task: usize,
    threads: usize,
) -> Result<(Found, Vec<Trajectory>), RunError> {
    let cfg = &run.settings.adapt;
    let (seed, width) = (run.settings.run.seed, run.width());
    let context_rows = run.settings.encoder.context_size * width;
    let latent = run.encoder.latent();
    // CORRO and PEARL (the encoders the critics train) re-encode the last episode alone and act with that embedding (PEARL's a
    // draw from its posterior); FOCAL and COSTA-ts encode the last context-size transitions
    // and evaluate the mean of the encodings so far.
    let last_episode_alone = !run.encoder.cpq_vars().is_empty();
    let mut draws = derived_rng(seed, purpose::ADAPT_POSTERIOR, task as u64);
    let mut noise = || -> Vec<f32> {
        use rand::Rng;
        (0..latent)
            .map(|_| draws.sample(rand_distr::StandardNormal))
            .collect()
    };
    let mut z = run.encoder.prior_embedding(&noise());
    let mut encodings: Vec<Vec<f32>> = Vec::new();
    let mut collected: Vec<f32> = Vec::new();
    let (mut rollouts, mut trajectories, mut curve) = (Vec::new(), Vec::new(), Vec::new());
    let mut spent = 0.0;
    let mut evaluation = None;
    for episode in 0..cfg.exploration_episodes {
        env.reseed(seed, rng::reset::EXPLORATION + episode as u64);
        let policy = ContextPolicy {
            actor: &run.actor,
            z: z.clone(),
            stochastic: true,
        };
        let index = (task * cfg.exploration_episodes + episode) as u64;
        let mut action_noise = derived_rng(seed, purpose::ADAPT_THOMPSON, index);
        let t = rollout(env, &policy, &mut action_noise, None);
        rollouts.push(t.summary(episode, None, None));
        spent += rollouts[episode].cost;
        z = if last_episode_alone {
            let n = t.rows.len() / width;
            let contexts =
                candle_core::Tensor::from_slice(&t.rows, (1, n, width), &candle_core::Device::Cpu)?;
            let draw =
                candle_core::Tensor::from_vec(noise(), (1, latent), &candle_core::Device::Cpu)?;
            let (z, _) = run.encoder.cpq_embedding(&contexts, &draw)?;
            z.flatten_all()?.to_vec1::<f32>()?
        } else {
            // Only the last context-size transitions are ever encoded.
            collected.extend_from_slice(&t.rows);
            collected.drain(..collected.len().saturating_sub(context_rows));
            embed(run.encoder.as_ref(), &collected, width)?
        };
        encodings.push(z.clone());
        let evaluated = if last_episode_alone {
            z.clone()
        } else {
            mean_of(&encodings)
        };
        let (eval, traces) = evaluate(run, task, &evaluated, threads)?;
        curve.push(CurvePoint {
            episodes: episode + 1,
            reward: eval.reward,
            normalised_cost: eval.normalised_cost,
            cumulative_cost: spent,
        });
        evaluation = Some((eval, traces, evaluated));
        trajectories.push(t);
    }
    let (evaluation, z) = match evaluation {
        Some((eval, traces, z)) => (Some((eval, traces)), z),
        None => (None, vec![0.0; latent]),
    };
    let found = Found {
        chosen: (0..rollouts.len()).collect(),
        chosen_source_tasks: Vec::new(),
        rollouts,
        z,
        curve,
        evaluation,
        rollout_embeddings: Vec::new(),
    };
    Ok((found, trajectories))
}

/// The element-wise mean of equally long vectors.
fn mean_of(vectors: &[Vec<f32>]) -> Vec<f32> {
    let n = vectors.len().max(1) as f32;
    let mut out = vec![0f32; vectors.first().map_or(0, Vec::len)];
    for v in vectors {
        for (o, x) in out.iter_mut().zip(v) {
            *o += x / n;
        }
    }
    out
}

/// IDAQ: the Thompson-sampling episodes scored by SIDS_trunc, z* of the top l.
fn idaq(run: &TrainedRun, env: &mut Env, task: usize, threads: usize) -> Result<Found, RunError> {
    let (mut found, trajectories) = thompson(run, env, task, threads)?;
    let (cfg, budget) = (&run.settings.adapt, run.meta.spec.budget);
    for (r, t) in found.rollouts.iter_mut().zip(&trajectories) {
        r.sids = Some(sids::sids_trunc(&t.rewards, &t.costs, budget, cfg, true).0);
    }
    let (chosen, z) = rank_and_encode(run, &mut found.rollouts, &trajectories)?;
    found.chosen = chosen;
    found.z = z;
    found.evaluation = None;
    Ok(found)
}

/// FOCAL_oracle: z* of a fresh offline context of the test task, from its dataset.
fn oracle(run: &TrainedRun, task: usize, data_dir: &Path) -> Result<Found, RunError> {
    // The checks `train` makes: the env's dims, the task its name says (a swapped file is
    // refused by its `task` attribute), a finished collection, valid values.
    let (mut datasets, _) = crate::train::load_datasets(&run.meta, data_dir, &[task])?;
    let data = datasets.remove(0);
    let mut rng = derived_rng(run.settings.run.seed, purpose::ADAPT_ORACLE, task as u64);
    let rows = context::sample_context(&data, run.settings.encoder.context_size, &mut rng);
    Ok(Found {
        rollouts: Vec::new(),
        chosen: Vec::new(),
        chosen_source_tasks: Vec::new(),
        z: embed(run.encoder.as_ref(), &rows, run.width())?,
        curve: Vec::new(),
        evaluation: None,
        rollout_embeddings: Vec::new(),
    })
}

/// Deterministic evaluation episodes of `task` with embedding `z`, and their paths.
fn evaluate(
    run: &TrainedRun,
    task: usize,
    z: &[f32],
    threads: usize,
) -> Result<(TaskEval, Vec<Trace>), RunError> {
    let episodes = run_episodes(
        &run.meta,
        task,
        rng::episodes::adapted_eval(run.settings.run.seed),
        run.settings.adapt.eval_episodes,
        threads,
        &ContextPolicy::deterministic(&run.actor, z.to_vec()),
    )?;
    let returns: Vec<f64> = episodes.iter().map(|e| e.total_return()).collect();
    let costs: Vec<f64> = episodes.iter().map(|e| e.total_cost()).collect();
    Ok((
        TaskEval::new(task, returns, costs, run.meta.spec.budget),
        episodes.iter().map(Trace::of).collect(),
    ))
}

/// Where `adapt` gets what a mode needs besides the run.
pub struct AdaptInputs<'a> {
    /// Datasets `task<i>.hdf5` of the test tasks (the oracle mode's offline contexts).
    pub data_dir: &'a Path,
    /// Threads for the evaluation episodes.
    pub threads: usize,
}

/// Adapts to test task `task` with `mode` and evaluates the adapted policy.
pub fn adapt_task(
    run: &TrainedRun,
    task: usize,
    mode: Mode,
    truncate: bool,
    inputs: &AdaptInputs,
) -> Result<TaskAdaptation, RunError> {
    run.check_mode(mode, truncate)?;
    let mut env = run.meta.make(task, run.settings.run.seed, 0)?;
    let threads = inputs.threads;
    let found = match mode {
        Mode::Sids => bank_sids(run, &mut env, truncate, false)?,
        Mode::SidsBank => bank_sids(run, &mut env, truncate, true)?,
        Mode::Avg => mean_embedding(run, &mut env, truncate)?,
        Mode::Ts => thompson(run, &mut env, task, threads)?.0,
        Mode::Idaq => idaq(run, &mut env, task, threads)?,
        Mode::Oracle => oracle(run, task, inputs.data_dir)?,
    };
    let (eval, traces) = match found.evaluation {
        Some(done) => done,
        None => evaluate(run, task, &found.z, threads)?,
    };
    let embedding = run
        .bank
        .as_ref()
        .map(|bank| EmbeddingDistances::of(bank, &found.z, &found.rollout_embeddings));
    Ok(TaskAdaptation {
        task,
        // A fold from +0: an empty sum of f64 is -0.
        adaptation_cost: found.rollouts.iter().fold(0.0, |sum, r| sum + r.cost),
        rollouts: found.rollouts,
        chosen: found.chosen,
        chosen_source_tasks: found.chosen_source_tasks,
        z: found.z,
        eval,
        traces,
        curve: found.curve,
        embedding,
    })
}
