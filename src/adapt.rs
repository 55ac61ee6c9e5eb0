//! Online adaptation of a trained run on test tasks (SPEC section 8, paper Algorithm 2), and
//! its ablations: one rollout per bank embedding with truncation at `b + epsilon_2`, SIDS
//! ranking, the top-l rollouts as the context of z*, then deterministic evaluation with z*.

use crate::algo::cpq::TanhGaussianActor;
use crate::algo::encoder::{AttentionEncoder, ContextEncoder};
use crate::algo::sids::{self, AdaptConfig};
use crate::data::context::{self, transition_width};
use crate::env::region::Kinematics;
use crate::env::rollout::{run_episodes, Episode, Policy};
use crate::env::{Env, MetaEnv};
use crate::eval::{embed, ContextPolicy, TaskEval};
use crate::nn::checkpoint;
use crate::rng::{self, derived_rng};
use crate::run::{RunError, RunPaths, TrainSettings};
use crate::train::{self, encoder::load_encoder};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// How the adapted embedding is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// COSTA: rank the bank rollouts by SIDS_trunc, encode the top l.
    Sids,
    /// COSTA-ts: Thompson-sampling style; start from a random bank embedding and re-encode
    /// everything collected so far after each of the exploration episodes.
    Ts,
    /// COSTA-wo-iid: the average embedding of all bank rollouts, no ranking.
    Avg,
}

/// A trained run, ready to act.
pub struct TrainedRun {
    pub paths: RunPaths,
    pub settings: TrainSettings,
    pub meta: MetaEnv,
    pub actor: TanhGaussianActor,
    pub encoder: AttentionEncoder,
    pub bank: train::Bank,
}

impl TrainedRun {
    /// Loads a run directory written by `train` (its best policy).
    pub fn load(root: &std::path::Path) -> Result<Self, RunError> {
        let paths = RunPaths {
            root: root.to_path_buf(),
        };
        let settings = TrainSettings::read(&paths)?;
        let meta = MetaEnv::load(&settings.run.env)?;
        let (o, a) = (meta.obs_dim(), meta.act_dim());
        let encoder = load_encoder(&paths, &settings, o, a)?;
        let cpq = &settings.cpq;
        let actor = TanhGaussianActor::new(
            o + encoder.latent(),
            a,
            &cpq.hidden,
            cpq.log_std_range,
            &mut rng::unused(),
        )?;
        let policy = paths.policy_best();
        checkpoint::restore(
            &policy,
            &checkpoint::load(&policy)?,
            &checkpoint::named("actor", &actor.net.vars()),
        )?;
        let bank = train::load_bank(&paths)?;
        Ok(TrainedRun {
            paths,
            settings,
            meta,
            actor,
            encoder,
            bank,
        })
    }
}

/// One online rollout with a fixed embedding.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Rollout {
    /// Index into the bank (sids, avg) or the exploration episode (ts).
    pub entry: usize,
    /// The training task the bank embedding came from (sids, avg; ts: its first one).
    pub source_task: usize,
    pub reward: f64,
    pub cost: f64,
    pub length: usize,
    /// Whether it was stopped at b + epsilon_2.
    pub truncated: bool,
    /// SIDS_trunc (or SIDS without truncation); ts mode does not score.
    pub sids: Option<f64>,
}

/// The result on one test task.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TaskAdaptation {
    pub task: usize,
    pub rollouts: Vec<Rollout>,
    /// Rollouts chosen as the context (sids: the top l).
    pub chosen: Vec<usize>,
    /// Their source training tasks.
    pub chosen_source_tasks: Vec<usize>,
    /// Cumulative cost spent while adapting (all rollouts, as run).
    pub adaptation_cost: f64,
    pub z: Vec<f32>,
    /// Deterministic evaluation episodes with z.
    pub eval: TaskEval,
    /// The path of every evaluation episode.
    pub traces: Vec<Trace>,
}

/// Chosen bank entries with their source tasks as `entry (task)`, comma-separated.
pub fn chosen_label(chosen: &[usize], source_tasks: &[usize]) -> String {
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

/// `adapt.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct AdaptFile {
    pub env: String,
    pub seed: u64,
    pub mode: Mode,
    pub truncate: bool,
    /// `train` or `unseen`.
    pub tasks_kind: String,
    pub budget: f64,
    pub config: AdaptConfig,
    pub tasks: Vec<TaskAdaptation>,
}

impl AdaptFile {
    /// The file name of a mode: `adapt.json` for COSTA, `adapt-<variant>.json` otherwise.
    pub fn file_name(mode: Mode, truncate: bool, tasks_kind: &str) -> String {
        let mut name = String::from("adapt");
        if tasks_kind != "train" {
            name += &format!("-{tasks_kind}");
        }
        match mode {
            Mode::Sids => {}
            Mode::Ts => name += "-ts",
            Mode::Avg => name += "-avg",
        }
        if !truncate {
            name += "-notrunc";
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

/// Runs `policy` from a reset; stops at the episode's end or as soon as the cumulative cost
/// reaches `stop_at`.
fn rollout(env: &mut Env, policy: &dyn Policy, stop_at: Option<f64>) -> Trajectory {
    let mut obs = env.reset();
    let mut action = vec![0.0; env.meta().act_dim()];
    let mut rng = rng::unused(); // deterministic policies draw nothing
    let (mut rows, mut rewards, mut costs) = (Vec::new(), Vec::new(), Vec::new());
    let mut total = 0.0;
    loop {
        policy.act(&obs, &mut rng, &mut action);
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

fn summary(t: &Trajectory, entry: usize, source_task: usize, sids: Option<f64>) -> Rollout {
    Rollout {
        entry,
        source_task,
        reward: t.rewards.iter().sum(),
        cost: t.costs.iter().sum(),
        length: t.costs.len(),
        truncated: t.truncated,
        sids,
    }
}

/// Adapts to test task `task` and evaluates the adapted policy.
pub fn adapt_task(
    run: &TrainedRun,
    task: usize,
    mode: Mode,
    truncate: bool,
    threads: usize,
) -> Result<TaskAdaptation, RunError> {
    let cfg = &run.settings.adapt;
    let budget = run.meta.spec.budget;
    let seed = run.settings.run.seed;
    let width = transition_width(run.meta.obs_dim(), run.meta.act_dim());
    let mut env = run.meta.make(task, seed, 0)?;
    let policy_for = |z: Vec<f32>| ContextPolicy {
        actor: &run.actor,
        z,
    };
    let limit = truncate.then_some(budget + cfg.epsilon2);
    let mut rollouts = Vec::new();
    let (chosen, z) = match mode {
        Mode::Sids | Mode::Avg => {
            let mut trajectories = Vec::new();
            for (entry, z) in run.bank.embeddings.iter().enumerate() {
                env.reseed(seed, rng::reset::BANK_ROLLOUT + entry as u64);
                let t = rollout(&mut env, &policy_for(z.clone()), limit);
                let (score, _) = sids::sids_trunc(&t.rewards, &t.costs, budget, cfg, truncate);
                rollouts.push(summary(&t, entry, run.bank.tasks[entry], Some(score)));
                trajectories.push(t);
            }
            if mode == Mode::Sids {
                let scores: Vec<f64> = rollouts
                    .iter()
                    .map(|r| r.sids.unwrap_or(f64::MIN))
                    .collect();
                let chosen = sids::top_l(&scores, cfg.top_l);
                let context: Vec<f32> = chosen
                    .iter()
                    .flat_map(|&i| trajectories[i].rows.iter().copied())
                    .collect();
                (chosen, embed(&run.encoder, &context, width)?)
            } else {
                let mut mean = vec![0f32; run.encoder.latent()];
                for t in &trajectories {
                    for (m, v) in mean.iter_mut().zip(embed(&run.encoder, &t.rows, width)?) {
                        *m += v / trajectories.len() as f32;
                    }
                }
                ((0..trajectories.len()).collect(), mean)
            }
        }
        Mode::Ts => {
            let mut rng: ChaCha8Rng = derived_rng(seed, rng::purpose::ADAPT_THOMPSON, task as u64);
            let first = rng.random_range(0..run.bank.embeddings.len());
            let mut z = run.bank.embeddings[first].clone();
            let mut context = Vec::new();
            for episode in 0..cfg.eval_episodes {
                env.reseed(seed, rng::reset::EXPLORATION + episode as u64);
                let t = rollout(&mut env, &policy_for(z.clone()), limit);
                rollouts.push(summary(&t, episode, run.bank.tasks[first], None));
                context.extend_from_slice(&t.rows);
                z = embed(&run.encoder, &context, width)?;
            }
            (vec![first], z)
        }
    };
    let chosen_source_tasks = chosen.iter().map(|&i| run.bank.tasks[i]).collect();
    let adaptation_cost = rollouts.iter().map(|r| r.cost).sum();
    let episodes = run_episodes(
        &run.meta,
        task,
        rng::episodes::adapted_eval(seed),
        cfg.eval_episodes,
        threads,
        &policy_for(z.clone()),
    )?;
    let returns: Vec<f64> = episodes.iter().map(|e| e.total_return()).collect();
    let costs: Vec<f64> = episodes.iter().map(|e| e.total_cost()).collect();
    Ok(TaskAdaptation {
        task,
        rollouts,
        chosen,
        chosen_source_tasks,
        adaptation_cost,
        z,
        eval: TaskEval::new(task, returns, costs, budget),
        traces: episodes.iter().map(Trace::of).collect(),
    })
}
