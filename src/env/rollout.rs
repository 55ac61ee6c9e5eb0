//! Parallel rollouts: independent episodes spread over worker threads, and a vectorised set of
//! environments stepped in lock-step (for batched acting), each worker owning its MuJoCo data.

use super::{Env, EnvError, MetaEnv, State, Step};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc;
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
    meta.spec.check_task(task)?;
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
                        let episode = run_episode(&mut env, policy, &mut rng);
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

/// One environment's step in a [`VecEnv`]: when the episode ended, the env was reset and
/// `reset_obs` is the first observation of the next episode.
#[derive(Debug, Clone)]
pub struct VecStep {
    pub step: Step,
    pub reset_obs: Option<Vec<f64>>,
}

enum Command {
    Reset,
    /// Re-seed env i's reset noise with `(seed, first_stream + i)`.
    Reseed(u64, u64),
    /// Flattened actions of the worker's envs (n x act_dim).
    Step(Vec<f64>),
}

enum Reply {
    Reset(Vec<Vec<f64>>),
    Step(Vec<VecStep>),
}

struct Worker {
    commands: mpsc::Sender<Command>,
    replies: mpsc::Receiver<Reply>,
    handle: Option<thread::JoinHandle<()>>,
    num_envs: usize,
}

/// `num_envs` environments of one task stepped together over `threads` threads: the calling
/// thread steps the first block itself while persistent workers step the others (one wake-up
/// fewer per step, and the caller's core is not idle). Finished episodes reset
/// automatically. Env i draws its resets from stream i.
pub struct VecEnv {
    local: Vec<Env>,
    workers: Vec<Worker>,
    num_envs: usize,
    act_dim: usize,
}

impl VecEnv {
    /// Creates the envs in contiguous blocks per thread and starts the workers.
    pub fn new(
        meta: &MetaEnv,
        task: usize,
        num_envs: usize,
        threads: usize,
        seed: u64,
    ) -> Result<VecEnv, EnvError> {
        let threads = threads.clamp(1, num_envs.max(1));
        let block = |t: usize| num_envs / threads + usize::from(t < num_envs % threads);
        let make = |range: std::ops::Range<usize>| {
            range
                .map(|i| meta.make(task, seed, i as u64))
                .collect::<Result<Vec<_>, _>>()
        };
        let local = make(0..block(0))?;
        let mut workers = Vec::with_capacity(threads - 1);
        let mut first = block(0);
        for t in 1..threads {
            let count = block(t);
            let envs = make(first..first + count)?;
            let (commands, command_rx) = mpsc::channel();
            let (reply_tx, replies) = mpsc::channel();
            let offset = first;
            let handle = thread::spawn(move || worker_loop(envs, offset, command_rx, reply_tx));
            workers.push(Worker {
                commands,
                replies,
                handle: Some(handle),
                num_envs: count,
            });
            first += count;
        }
        Ok(VecEnv {
            local,
            workers,
            num_envs,
            act_dim: meta.act_dim(),
        })
    }

    /// Number of environments.
    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Re-seeds every env: env i draws its resets from stream `first_stream + i` of `seed`.
    pub fn reseed(&mut self, seed: u64, first_stream: u64) {
        for w in &self.workers {
            w.commands
                .send(Command::Reseed(seed, first_stream))
                .expect("worker alive");
        }
        handle(&mut self.local, 0, Command::Reseed(seed, first_stream));
    }

    /// Resets every env; returns their observations in env order.
    pub fn reset(&mut self) -> Vec<Vec<f64>> {
        for w in &self.workers {
            w.commands.send(Command::Reset).expect("worker alive");
        }
        let mut obs = match handle(&mut self.local, 0, Command::Reset) {
            Some(Reply::Reset(obs)) => obs,
            _ => unreachable!("a reset replies with observations"),
        };
        for w in &self.workers {
            match w.replies.recv().expect("worker alive") {
                Reply::Reset(more) => obs.extend(more),
                Reply::Step(_) => unreachable!("reply to a reset"),
            }
        }
        obs
    }

    /// Steps every env with its row of `actions` (num_envs x act_dim, row-major).
    pub fn step(&mut self, actions: &[f64]) -> Vec<VecStep> {
        assert_eq!(actions.len(), self.num_envs * self.act_dim, "actions shape");
        let mut offset = self.local.len() * self.act_dim;
        for w in &self.workers {
            let len = w.num_envs * self.act_dim;
            let chunk = actions[offset..offset + len].to_vec();
            offset += len;
            w.commands.send(Command::Step(chunk)).expect("worker alive");
        }
        let local_actions = actions[..self.local.len() * self.act_dim].to_vec();
        let mut steps = match handle(&mut self.local, 0, Command::Step(local_actions)) {
            Some(Reply::Step(steps)) => steps,
            _ => unreachable!("a step replies with steps"),
        };
        for w in &self.workers {
            match recv_spinning(&w.replies).expect("worker alive") {
                Reply::Step(more) => steps.extend(more),
                Reply::Reset(_) => unreachable!("reply to a step"),
            }
        }
        steps
    }
}

/// Runs one command on a block of envs whose first env has index `first_index`; a re-seed
/// has no reply.
fn handle(envs: &mut [Env], first_index: usize, command: Command) -> Option<Reply> {
    match command {
        Command::Reseed(seed, first_stream) => {
            for (i, env) in envs.iter_mut().enumerate() {
                env.reseed(seed, first_stream + (first_index + i) as u64);
            }
            None
        }
        Command::Reset => Some(Reply::Reset(envs.iter_mut().map(Env::reset).collect())),
        Command::Step(actions) => {
            let act_dim = actions.len() / envs.len().max(1);
            Some(Reply::Step(
                envs.iter_mut()
                    .zip(actions.chunks_exact(act_dim.max(1)))
                    .map(|(env, action)| {
                        let step = env.step(action);
                        let reset_obs = (step.terminated || step.truncated).then(|| env.reset());
                        VecStep { step, reset_obs }
                    })
                    .collect(),
            ))
        }
    }
}

/// Receives with a short busy wait first: the next command (or reply) usually arrives within
/// a fraction of a millisecond, and a futex wake-up costs tens of microseconds each way.
fn recv_spinning<T>(rx: &mpsc::Receiver<T>) -> Result<T, mpsc::RecvError> {
    let start = std::time::Instant::now();
    while start.elapsed() < std::time::Duration::from_micros(300) {
        match rx.try_recv() {
            Ok(v) => return Ok(v),
            Err(mpsc::TryRecvError::Disconnected) => return Err(mpsc::RecvError),
            Err(mpsc::TryRecvError::Empty) => std::hint::spin_loop(),
        }
    }
    rx.recv()
}

fn worker_loop(
    mut envs: Vec<Env>,
    first_index: usize,
    commands: mpsc::Receiver<Command>,
    replies: mpsc::Sender<Reply>,
) {
    while let Ok(command) = recv_spinning(&commands) {
        if let Some(reply) = handle(&mut envs, first_index, command) {
            if replies.send(reply).is_err() {
                return;
            }
        }
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        for w in &mut self.workers {
            // Closing the command channel ends the worker's loop.
            let (closed, _) = mpsc::channel();
            drop(std::mem::replace(&mut w.commands, closed));
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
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
            Ok(row)
        })
        .collect()
}
