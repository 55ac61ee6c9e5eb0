//! Parallel rollouts: independent episodes spread over worker threads, and a vectorised set of
//! environments split into one block per thread, each block acting in batches.

use super::{Env, EnvError, MetaEnv, State, Step};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::thread;

/// Something that chooses actions from observations.
pub trait Policy: Sync {
    /// Writes an action (act_dim) for `obs` into `action`, drawing any noise from `rng`.
    fn act(&self, obs: &[f64], rng: &mut ChaCha8Rng, action: &mut [f64]);
}

/// The two built-in policies of `envs rollout`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SimplePolicy {
    /// Uniform in [-1, 1] per action dimension.
    Random,
    /// All zeros.
    Zero,
}

impl Policy for SimplePolicy {
    fn act(&self, _obs: &[f64], rng: &mut ChaCha8Rng, action: &mut [f64]) {
        match self {
            SimplePolicy::Random => action
                .iter_mut()
                .for_each(|a| *a = rng.random_range(-1.0..=1.0)),
            SimplePolicy::Zero => action.fill(0.0),
        }
    }
}

impl BatchPolicy for SimplePolicy {
    type Error = std::convert::Infallible;
    fn act_batch(
        &self,
        obs: &[f64],
        rngs: &mut [&mut ChaCha8Rng],
        actions: &mut [f64],
    ) -> Result<(), Self::Error> {
        let (obs_dim, act_dim) = (obs.len() / rngs.len(), actions.len() / rngs.len());
        for ((row, o), rng) in actions
            .chunks_exact_mut(act_dim)
            .zip(obs.chunks_exact(obs_dim))
            .zip(rngs.iter_mut())
        {
            self.act(o, rng, row);
        }
        Ok(())
    }
}

/// One finished episode.
#[derive(Debug, Clone)]
pub struct Episode {
    /// The state right after the reset.
    pub initial_state: State,
    /// Observation after the reset.
    pub initial_obs: Vec<f64>,
    /// The actions taken, as the policy produced them (before clipping).
    pub actions: Vec<Vec<f64>>,
    /// The outcome of every step.
    pub steps: Vec<Step>,
}

impl Episode {
    /// Sum of rewards.
    pub fn total_return(&self) -> f64 {
        self.steps.iter().map(|s| s.reward).sum()
    }
    /// Sum of costs.
    pub fn total_cost(&self) -> f64 {
        self.steps.iter().map(|s| s.cost).sum()
    }
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.steps.len()
    }
    /// True for an episode with no steps.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }
    /// Whether it ended in a failure rather than the time limit.
    pub fn terminated(&self) -> bool {
        self.steps.last().is_some_and(|s| s.terminated)
    }
}

/// Runs one episode from a reset to its end.
pub fn run_episode(env: &mut Env, policy: &dyn Policy, rng: &mut ChaCha8Rng) -> Episode {
    let initial_obs = env.reset();
    let initial_state = env.state();
    let mut action = vec![0.0; env.meta().act_dim()];
    let mut obs = initial_obs.clone();
    let (mut actions, mut steps) = (Vec::new(), Vec::new());
    loop {
        policy.act(&obs, rng, &mut action);
        let step = env.step(&action);
        actions.push(action.clone());
        let done = step.terminated || step.truncated;
        obs = step.obs.clone();
        steps.push(step);
        if done {
            return Episode {
                initial_state,
                initial_obs,
                actions,
                steps,
            };
        }
    }
}

/// Runs `episodes` independent episodes of `task` on up to `threads` worker threads. Episode k
/// draws its reset noise from stream 2k and its policy noise from stream 2k+1 of `seed`, so the
/// result does not depend on the number of threads.
pub fn run_episodes(
    meta: &MetaEnv,
    task: usize,
    seed: u64,
    episodes: usize,
    threads: usize,
    policy: &dyn Policy,
) -> Result<Vec<Episode>, EnvError> {
    run_episodes_each(meta, task, seed, threads, &vec![policy; episodes])
}

/// [`run_episodes`] with a policy of its own for every episode (episode k acts with
/// `policies[k]`), e.g. one embedding of a fresh context per episode.
pub fn run_episodes_each(
    meta: &MetaEnv,
    task: usize,
    seed: u64,
    threads: usize,
    policies: &[&dyn Policy],
) -> Result<Vec<Episode>, EnvError> {
    meta.spec.check_task(task)?;
    let episodes = policies.len();
    let threads = threads.clamp(1, episodes.max(1));
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Episode>>> = Mutex::new(vec![None; episodes]);
    thread::scope(|scope| -> Result<(), EnvError> {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<(), EnvError> {
                    let mut env = meta.make(task, seed, 0)?;
                    loop {
                        let k = next.fetch_add(1, Ordering::Relaxed);
                        if k >= episodes {
                            return Ok(());
                        }
                        env.reseed(seed, 2 * k as u64);
                        let mut rng = ChaCha8Rng::seed_from_u64(seed);
                        rng.set_stream(2 * k as u64 + 1);
                        let episode = run_episode(&mut env, policies[k], &mut rng);
                        for (what, value) in [
                            ("return", episode.total_return()),
                            ("cost", episode.total_cost()),
                        ] {
                            if !value.is_finite() {
                                return Err(EnvError::NonFinite {
                                    env: meta.spec.name.clone(),
                                    task,
                                    episode: k,
                                    what,
                                    value,
                                });
                            }
                        }
                        results.lock().unwrap_or_else(|e| e.into_inner())[k] = Some(episode);
                    }
                })
            })
            .collect();
        workers
            .into_iter()
            .try_for_each(|w| w.join().unwrap_or_else(|p| std::panic::resume_unwind(p)))
    })?;
    Ok(results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|e| e.expect("every episode index was run"))
        .collect())
}

/// A stochastic policy that acts on a block of observations at once (batched inference), so
/// that worker threads can share it.
pub trait BatchPolicy: Sync {
    /// What acting can fail with.
    type Error: Send;
    /// Fills `actions` (n x act_dim, row-major) for `obs` (n x obs_dim, row-major), drawing
    /// row i's noise from `rngs[i]`.
    fn act_batch(
        &self,
        obs: &[f64],
        rngs: &mut [&mut ChaCha8Rng],
        actions: &mut [f64],
    ) -> Result<(), Self::Error>;
}

/// A [`BatchPolicy`] acting on one observation at a time, for the per-episode runners
/// ([`run_episodes`]); a policy that fails to act on an observation of its own width panics.
pub struct OneAtATime<'a, P>(pub &'a P);

impl<P: BatchPolicy> Policy for OneAtATime<'_, P>
where
    P::Error: std::fmt::Debug,
{
    fn act(&self, obs: &[f64], rng: &mut ChaCha8Rng, action: &mut [f64]) {
        self.0
            .act_batch(obs, &mut [rng], action)
            .expect("the policy's input width is fixed by construction");
    }
}

/// One step of one env in a [`VecEnv::rollout`]: the observation acted on, the action as the
/// policy produced it (before clipping), and the outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// (obs_dim)
    pub obs: Vec<f64>,
    /// (act_dim)
    pub action: Vec<f64>,
    pub step: Step,
}

/// How long each env of a [`VecEnv::rollout`] runs; every env starts from a reset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Horizon {
    /// Exactly this many steps per env, resetting whenever an episode ends.
    Steps(usize),
    /// One episode per env, from its reset to its end.
    OneEpisode,
}

/// Where the time of a rollout went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RolloutClock {
    /// Wall-clock seconds of the rollouts.
    pub wall: f64,
    /// Thread-seconds spent choosing actions (summed over threads).
    pub acting: f64,
    /// Thread-seconds spent stepping and resetting envs (summed over threads).
    pub stepping: f64,
    /// Env steps taken.
    pub steps: u64,
}

impl RolloutClock {
    /// Env steps per wall-clock second, acting included.
    pub fn steps_per_s(&self) -> f64 {
        self.steps as f64 / self.wall.max(1e-9)
    }
    /// Adds another rollout's figures.
    pub fn add(&mut self, other: &RolloutClock) {
        self.wall += other.wall;
        self.acting += other.acting;
        self.stepping += other.stepping;
        self.steps += other.steps;
    }
}

/// `num_envs` environments of one task, in one contiguous block per thread. A rollout runs
/// every block on its own thread (the first on the caller's), acting for the block in one
/// batch per step: the threads meet only when the rollout ends. Env i draws its resets from
/// stream i (see [`VecEnv::reseed`]); the result does not depend on the number of threads.
pub struct VecEnv {
    blocks: Vec<Vec<Env>>,
    num_envs: usize,
    obs_dim: usize,
    act_dim: usize,
}

impl VecEnv {
    /// Creates the envs, `threads` blocks of as equal a size as they can be.
    pub fn new(
        meta: &MetaEnv,
        task: usize,
        num_envs: usize,
        threads: usize,
        seed: u64,
    ) -> Result<VecEnv, EnvError> {
        let threads = threads.clamp(1, num_envs.max(1));
        let mut blocks = Vec::with_capacity(threads);
        let mut first = 0;
        for t in 0..threads {
            let count = num_envs / threads + usize::from(t < num_envs % threads);
            blocks.push(
                (first..first + count)
                    .map(|i| meta.make(task, seed, i as u64))
                    .collect::<Result<Vec<_>, _>>()?,
            );
            first += count;
        }
        Ok(VecEnv {
            blocks,
            num_envs,
            obs_dim: meta.obs_dim(),
            act_dim: meta.act_dim(),
        })
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Re-seeds every env: env i draws its resets from stream `first_stream + i` of `seed`.
    pub fn reseed(&mut self, seed: u64, first_stream: u64) {
        for (i, env) in self.blocks.iter_mut().flatten().enumerate() {
            env.reseed(seed, first_stream + i as u64);
        }
    }

    /// Resets every env and runs it for `horizon` with `policy`, env i's action noise from
    /// `rngs[i]`; returns every env's transitions in env order, and the time taken.
    pub fn rollout<P: BatchPolicy>(
        &mut self,
        policy: &P,
        rngs: &mut [ChaCha8Rng],
        horizon: Horizon,
    ) -> Result<(Vec<Vec<Transition>>, RolloutClock), P::Error> {
        assert_eq!(rngs.len(), self.num_envs, "one rng per env");
        let start = std::time::Instant::now();
        let (obs_dim, act_dim) = (self.obs_dim, self.act_dim);
        let mut rng_blocks = Vec::with_capacity(self.blocks.len());
        let mut rest = rngs;
        for block in &self.blocks {
            let (head, tail) = rest.split_at_mut(block.len());
            rng_blocks.push(head);
            rest = tail;
        }
        let run = |(envs, rngs): (&mut Vec<Env>, &mut [ChaCha8Rng])| {
            run_block(envs, rngs, policy, horizon, obs_dim, act_dim)
        };
        let mut jobs = self.blocks.iter_mut().zip(rng_blocks);
        let first = jobs.next().expect("at least one block");
        let results = thread::scope(|scope| {
            let others: Vec<_> = jobs.map(|job| scope.spawn(move || run(job))).collect();
            let mut results = vec![run(first)];
            results.extend(
                others
                    .into_iter()
                    .map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))),
            );
            results
        });
        let mut clock = RolloutClock::default();
        let mut transitions = Vec::with_capacity(self.num_envs);
        for result in results {
            let (block, block_clock) = result?;
            clock.add(&block_clock);
            transitions.extend(block);
        }
        clock.wall = start.elapsed().as_secs_f64();
        Ok((transitions, clock))
    }
}

/// One thread's part of [`VecEnv::rollout`]: its envs stepped together, one batch of acting
/// per step for the envs still running.
fn run_block<P: BatchPolicy>(
    envs: &mut [Env],
    rngs: &mut [ChaCha8Rng],
    policy: &P,
    horizon: Horizon,
    obs_dim: usize,
    act_dim: usize,
) -> Result<(Vec<Vec<Transition>>, RolloutClock), P::Error> {
    let mut clock = RolloutClock::default();
    let t = std::time::Instant::now();
    let mut obs: Vec<Vec<f64>> = envs.iter_mut().map(Env::reset).collect();
    clock.stepping += t.elapsed().as_secs_f64();
    let mut out: Vec<Vec<Transition>> = vec![Vec::new(); envs.len()];
    let mut running = vec![true; envs.len()];
    let mut step_index = 0;
    loop {
        if let Horizon::Steps(steps) = horizon {
            running.fill(step_index < steps);
        }
        let active: Vec<usize> = (0..envs.len()).filter(|&i| running[i]).collect();
        if active.is_empty() {
            return Ok((out, clock));
        }
        let t = std::time::Instant::now();
        let flat: Vec<f64> = active
            .iter()
            .flat_map(|&i| obs[i].iter().copied())
            .collect();
        debug_assert_eq!(flat.len(), active.len() * obs_dim);
        let mut active_rngs: Vec<&mut ChaCha8Rng> = rngs
            .iter_mut()
            .enumerate()
            .filter(|(i, _)| running[*i])
            .map(|(_, r)| r)
            .collect();
        let mut actions = vec![0.0; active.len() * act_dim];
        policy.act_batch(&flat, &mut active_rngs, &mut actions)?;
        let t_step = std::time::Instant::now();
        clock.acting += (t_step - t).as_secs_f64();
        for (&i, action) in active.iter().zip(actions.chunks_exact(act_dim)) {
            let step = envs[i].step(action);
            let ended = step.terminated || step.truncated;
            let next = if !ended {
                step.obs.clone()
            } else if horizon == Horizon::OneEpisode {
                running[i] = false;
                Vec::new()
            } else {
                envs[i].reset()
            };
            out[i].push(Transition {
                obs: std::mem::replace(&mut obs[i], next),
                action: action.to_vec(),
                step,
            });
        }
        clock.stepping += t_step.elapsed().as_secs_f64();
        clock.steps += active.len() as u64;
        step_index += 1;
    }
}

/// Header of the per-step CSV of `envs replay` and `envs rollout --record`.
pub fn step_csv_header(obs_dim: usize) -> String {
    let mut header = String::from("step,reward,cost,terminated");
    for i in 0..obs_dim {
        header.push_str(&format!(",obs_{i}"));
    }
    header
}

/// One row of the per-step CSV; floats in shortest round-trip form, so rows compare exactly.
pub fn step_csv_row(index: usize, step: &Step) -> String {
    let mut row = format!(
        "{index},{},{},{}",
        step.reward,
        step.cost,
        u8::from(step.terminated)
    );
    for v in &step.obs {
        row.push_str(&format!(",{v}"));
    }
    row
}

/// Replays `actions` from `state` (no reset noise), stopping after a termination.
pub fn replay(env: &mut Env, state: &State, actions: &[Vec<f64>]) -> Result<Vec<Step>, EnvError> {
    env.reset_to(state)?;
    let mut steps = Vec::with_capacity(actions.len());
    for action in actions {
        let step = env.step(action);
        let end = step.terminated || step.truncated;
        steps.push(step);
        if end {
            break;
        }
    }
    Ok(steps)
}

fn input_error(path: &std::path::Path, message: impl Into<String>) -> EnvError {
    EnvError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Reads `{"qpos": [...], "qvel": [...]}` and checks its lengths against the model.
pub fn read_state_json(path: &std::path::Path, meta: &MetaEnv) -> Result<State, EnvError> {
    let text = std::fs::read_to_string(path).map_err(|e| input_error(path, e.to_string()))?;
    let state: State = serde_json::from_str(&text).map_err(|e| input_error(path, e.to_string()))?;
    let (nq, nv) = (meta.model.nq(), meta.model.nv());
    if state.qpos.len() != nq || state.qvel.len() != nv {
        return Err(input_error(
            path,
            format!(
                "qpos has {} values and qvel {}; the {} robot needs {nq} and {nv}",
                state.qpos.len(),
                state.qvel.len(),
                meta.spec.robot_name
            ),
        ));
    }
    Ok(state)
}

/// Reads one action per line (comma-separated floats, no header), each of `act_dim` values.
pub fn read_actions_csv(path: &std::path::Path, act_dim: usize) -> Result<Vec<Vec<f64>>, EnvError> {
    let text = std::fs::read_to_string(path).map_err(|e| input_error(path, e.to_string()))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            let row = line
                .split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<Result<Vec<f64>, _>>()
                .map_err(|e| input_error(path, format!("line {}: {e}", i + 1)))?;
            if row.len() != act_dim {
                return Err(input_error(
                    path,
                    format!(
                        "line {}: {} values, the action dimension is {act_dim}",
                        i + 1,
                        row.len()
                    ),
                ));
            }
            if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                return Err(input_error(
                    path,
                    format!("line {}: value {} is not a finite number", i + 1, k + 1),
                ));
            }
            Ok(row)
        })
        .collect()
}
