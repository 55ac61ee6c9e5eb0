//! `envs`: list the meta-environments, roll out simple policies, replay recorded actions, and
//! benchmark the environments against a bare MuJoCo loop (and the collection's rollout path
//! against the environments).

use clap::{Parser, Subcommand, ValueEnum};
use costa::collect::{CollectSettings, Learner};
use costa::env::rollout::{
    read_actions_csv, read_state_json, replay, run_episodes, step_csv_header, step_csv_row,
    Horizon, Policy, SimplePolicy, VecEnv,
};
use costa::env::{spec::env_names, EnvError, MetaEnv, State};
use costa::mujoco::Data;
use costa::outln;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

#[derive(Parser)]
#[command(name = "envs", about = "COSTA's MuJoCo meta-environments")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Table of env, number of tasks, observation dim, action dim, budget b.
    List,
    /// Roll out a simple policy; per-episode return, cost, length and a summary.
    Rollout {
        #[arg(long)]
        env: String,
        #[arg(long)]
        task: usize,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 10)]
        episodes: usize,
        #[arg(long, value_parser = costa::config::parse_seed, default_value_t = 0)]
        seed: u64,
        #[arg(long, value_enum, default_value_t = SimplePolicy::Random)]
        policy: SimplePolicy,
        /// Worker threads (default: the cores this process may use, its CPU affinity).
        #[arg(long, value_parser = costa::config::parse_positive)]
        threads: Option<usize>,
        /// Also write episode<k>_init.json, episode<k>_actions.csv and episode<k>_steps.csv
        /// (the format `replay` prints) into this directory.
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Replay actions from a state, without reset noise; per-step CSV on stdout.
    Replay {
        #[arg(long)]
        env: String,
        #[arg(long)]
        task: usize,
        /// JSON file {"qpos": [...], "qvel": [...]}.
        #[arg(long)]
        init: PathBuf,
        /// One action per line, comma-separated, no header.
        #[arg(long)]
        actions: PathBuf,
    },
    /// Env steps per second of our environment, of a bare mj_step loop on the same model, and of
    /// the collection's batched rollouts (random and initial CPO policy).
    Bench {
        #[arg(long, value_enum)]
        robot: Robot,
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 1)]
        threads: usize,
        /// Env steps per thread and round (default: 6000 for ant, 40000 for half-cheetah).
        #[arg(long, value_parser = costa::config::parse_positive)]
        steps: Option<usize>,
        /// Measurement rounds; medians are reported (this machine's speed drifts).
        #[arg(long, value_parser = costa::config::parse_positive, default_value_t = 5)]
        rounds: usize,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum Robot {
    Ant,
    HalfCheetah,
}

impl Robot {
    /// The env whose task 0 stands for the robot in the benchmark.
    fn bench_env(self) -> &'static str {
        match self {
            Robot::Ant => "ant-dir",
            Robot::HalfCheetah => "cheetah-vel",
        }
    }
    fn default_steps(self) -> usize {
        match self {
            Robot::Ant => 6_000,
            Robot::HalfCheetah => 40_000,
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    costa::output::exit_code(run(cli.command), EnvError::is_usage)
}

fn run(command: Command) -> Result<(), EnvError> {
    match command {
        Command::List => list(),
        Command::Rollout {
            env,
            task,
            episodes,
            seed,
            policy,
            threads,
            record,
        } => {
            let threads = threads.unwrap_or_else(costa::config::available_cores);
            rollout(&env, task, episodes, seed, policy, threads, record)
        }
        Command::Replay {
            env,
            task,
            init,
            actions,
        } => replay_cmd(&env, task, &init, &actions),
        Command::Bench {
            robot,
            threads,
            steps,
            rounds,
        } => bench(
            robot,
            threads.max(1),
            steps.unwrap_or(robot.default_steps()),
            rounds.max(1),
        ),
    }
}

fn load(env: &str, task: usize) -> Result<MetaEnv, EnvError> {
    let meta = MetaEnv::load(env)?;
    meta.spec.check_task(task)?;
    Ok(meta)
}

fn list() -> Result<(), EnvError> {
    outln!(
        "{:<14} {:>6} {:>7} {:>8} {:>8} {:>7}  robot",
        "env",
        "tasks",
        "unseen",
        "obs_dim",
        "act_dim",
        "budget"
    );
    for name in env_names()? {
        let meta = MetaEnv::load(&name)?;
        let spec = &meta.spec;
        outln!(
            "{:<14} {:>6} {:>7} {:>8} {:>8} {:>7}  {}",
            name,
            spec.num_train_tasks(),
            spec.unseen_tasks().len(),
            meta.obs_dim(),
            meta.act_dim(),
            spec.budget,
            spec.robot_name
        );
    }
    Ok(())
}

fn write_file(path: &std::path::Path, text: &str) -> Result<(), EnvError> {
    std::fs::write(path, text).map_err(|e| EnvError::Input {
        path: path.to_path_buf(),
        message: format!("cannot write: {e}"),
    })
}

fn rollout(
    env: &str,
    task: usize,
    episodes: usize,
    seed: u64,
    policy: SimplePolicy,
    threads: usize,
    record: Option<PathBuf>,
) -> Result<(), EnvError> {
    let meta = load(env, task)?;
    let start = Instant::now();
    let results = run_episodes(&meta, task, seed, episodes, threads, &policy)?;
    let seconds = start.elapsed().as_secs_f64();
    outln!(
        "{:>7} {:>12} {:>7} {:>7}  end",
        "episode",
        "return",
        "cost",
        "length"
    );
    for (k, e) in results.iter().enumerate() {
        let end = if e.terminated() {
            "terminated"
        } else {
            "truncated"
        };
        outln!(
            "{k:>7} {:>12.3} {:>7} {:>7}  {end}",
            e.total_return(),
            e.total_cost(),
            e.len()
        );
    }
    let n = results.len().max(1) as f64;
    let returns: Vec<f64> = results.iter().map(|e| e.total_return()).collect();
    let mean_return = returns.iter().sum::<f64>() / n;
    let std_return = (returns
        .iter()
        .map(|r| (r - mean_return).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    let mean_cost = results.iter().map(|e| e.total_cost()).sum::<f64>() / n;
    let steps: usize = results.iter().map(|e| e.len()).sum();
    let terminated = results.iter().filter(|e| e.terminated()).count();
    outln!(
        "summary: env {env} task {task} policy {policy:?} seed {seed}: {} episodes, return {mean_return:.3} +- {std_return:.3}, cost {mean_cost:.2} (budget {}), length {:.1}, terminated {terminated}, {:.0} steps/s on {threads} threads",
        results.len(),
        meta.spec.budget,
        steps as f64 / n,
        steps as f64 / seconds
    );
    if let Some(dir) = record {
        std::fs::create_dir_all(&dir).map_err(|e| EnvError::Input {
            path: dir.clone(),
            message: format!("cannot create: {e}"),
        })?;
        for (k, e) in results.iter().enumerate() {
            let init = serde_json::to_string(&e.initial_state).expect("a state serialises");
            write_file(&dir.join(format!("episode{k}_init.json")), &init)?;
            let actions: String = e
                .actions
                .iter()
                .map(|a| {
                    let row: Vec<String> = a.iter().map(f64::to_string).collect();
                    row.join(",") + "\n"
                })
                .collect();
            write_file(&dir.join(format!("episode{k}_actions.csv")), &actions)?;
            let mut steps = step_csv_header(meta.obs_dim()) + "\n";
            for (i, s) in e.steps.iter().enumerate() {
                steps += &(step_csv_row(i, s) + "\n");
            }
            write_file(&dir.join(format!("episode{k}_steps.csv")), &steps)?;
        }
    }
    Ok(())
}

fn replay_cmd(
    env: &str,
    task: usize,
    init: &std::path::Path,
    actions: &std::path::Path,
) -> Result<(), EnvError> {
    let meta = load(env, task)?;
    let state = read_state_json(init, &meta)?;
    let actions = read_actions_csv(actions, meta.act_dim())?;
    let mut env = meta.make(task, 0, 0)?;
    let steps = replay(&mut env, &state, &actions)?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let mut emit = || -> std::io::Result<()> {
        writeln!(out, "{}", step_csv_header(meta.obs_dim()))?;
        for (i, s) in steps.iter().enumerate() {
            writeln!(out, "{}", step_csv_row(i, s))?;
        }
        out.flush()
    };
    if let Err(e) = emit() {
        costa::output::exit_on(e)
    }
    Ok(())
}

/// Steps/s of `threads` threads each running `work(thread index)`: (per thread, aggregate).
fn measure(threads: usize, steps: usize, work: impl Fn(usize) + Sync) -> (Vec<f64>, f64) {
    let start = Instant::now();
    let per_thread = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let work = &work;
                scope.spawn(move || {
                    let t0 = Instant::now();
                    work(t);
                    steps as f64 / t0.elapsed().as_secs_f64()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("bench thread"))
            .collect::<Vec<f64>>()
    });
    let aggregate = (threads * steps) as f64 / start.elapsed().as_secs_f64();
    (per_thread, aggregate)
}

/// What the physics of one env run did: per step, the state it was reset to (if any) before the
/// step, and the clipped control applied.
type PhysicsTrace = Vec<(Option<State>, Vec<f64>)>;

/// Our environment with the random policy, resetting (with noise) whenever an episode ends.
/// With `trace`, records the resets and controls so that [`bare_loop`] can redo the same physics.
fn env_loop(meta: &MetaEnv, seed: u64, steps: usize, mut trace: Option<&mut PhysicsTrace>) {
    let mut env = meta.make(0, seed, 0).expect("env for the bench");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1);
    let mut action = vec![0.0; meta.act_dim()];
    let mut obs = env.reset();
    let mut reset_state = Some(env.state());
    for _ in 0..steps {
        SimplePolicy::Random.act(&obs, &mut rng, &mut action);
        if let Some(trace) = trace.as_deref_mut() {
            let ctrl = action.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
            trace.push((reset_state.take(), ctrl));
        }
        let step = env.step(&action);
        obs = if step.terminated || step.truncated {
            let obs = env.reset();
            reset_state = Some(env.state());
            obs
        } else {
            step.obs
        };
    }
}

/// The bare loop: the same resets and controls as the env run that made `trace`, each step
/// `frame_skip` x mj_step + mj_rnePostConstraint, with nothing else.
fn bare_loop(meta: &MetaEnv, trace: &PhysicsTrace) {
    let mut data = Data::new(meta.model.clone()).expect("mjData for the bench");
    let frame_skip = meta.spec.robot.frame_skip;
    for (reset, ctrl) in trace {
        if let Some(state) = reset {
            data.reset_to(&state.qpos, &state.qvel).expect("reset");
        }
        data.bare_step(ctrl, frame_skip);
    }
}

fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn bench(robot: Robot, threads: usize, steps: usize, rounds: usize) -> Result<(), EnvError> {
    let meta = MetaEnv::load(robot.bench_env())?;
    outln!(
        "bench: robot {} (env {} task 0, random policy), {steps} env steps per thread per round, {rounds} rounds alternating bare/env, medians; one env step = {} x mj_step + mj_rnePostConstraint; the bare loop replays the env's resets and controls",
        meta.spec.robot_name,
        meta.spec.name,
        meta.spec.robot.frame_skip
    );
    // Untimed: record each thread's physics so both loops compute identical trajectories.
    let traces: Vec<PhysicsTrace> = (0..threads)
        .map(|t| {
            let mut trace = Vec::with_capacity(steps);
            env_loop(&meta, t as u64, steps, Some(&mut trace));
            trace
        })
        .collect();
    let mut counts = vec![1];
    if threads > 1 {
        counts.push(threads);
    }
    // Per thread count: bare and env aggregates, env/bare ratios, per-thread env figures.
    let mut bare = vec![Vec::new(); counts.len()];
    let mut ours = vec![Vec::new(); counts.len()];
    let mut ratios = vec![Vec::new(); counts.len()];
    let mut per_thread: Vec<Vec<Vec<f64>>> = counts.iter().map(|&k| vec![Vec::new(); k]).collect();
    let mut scaling = Vec::new();
    let mut collection = CollectionBench::new(&meta, threads, steps)?;
    let mut collection_rates = [Vec::new(), Vec::new()];
    let mut collection_ratios = [Vec::new(), Vec::new()];
    // Every round measures every configuration, so slow drifts of the machine cancel in ratios.
    for round in 0..rounds {
        for (c, &k) in counts.iter().enumerate() {
            let (_, b) = measure(k, steps, |t| bare_loop(&meta, &traces[t]));
            let (per, e) = measure(k, steps, |t| env_loop(&meta, t as u64, steps, None));
            per.iter()
                .zip(&mut per_thread[c])
                .for_each(|(v, all)| all.push(*v));
            bare[c].push(b);
            ours[c].push(e);
            ratios[c].push(e / b);
        }
        if counts.len() == 2 {
            scaling.push(ours[1].last().unwrap() / ours[0].last().unwrap());
        }
        let env_rate = *ours[counts.len() - 1].last().unwrap();
        for (i, rate) in collection.round(round as u64)?.into_iter().enumerate() {
            collection_rates[i].push(rate);
            collection_ratios[i].push(rate / env_rate);
        }
    }
    outln!(
        "{:>8} {:>14} {:>14} {:>9}   per-thread env steps/s",
        "threads",
        "bare steps/s",
        "env steps/s",
        "env/bare"
    );
    for (c, &k) in counts.iter().enumerate() {
        let per: Vec<String> = per_thread[c]
            .iter_mut()
            .map(|v| format!("{:.0}", median(v)))
            .collect();
        outln!(
            "{k:>8} {:>14.0} {:>14.0} {:>9.3}   {}",
            median(&mut bare[c]),
            median(&mut ours[c]),
            median(&mut ratios[c]),
            per.join(" ")
        );
    }
    if !scaling.is_empty() {
        outln!(
            "scaling: env aggregate with {threads} threads = {:.2}x one thread (median of per-round ratios)",
            median(&mut scaling)
        );
    }
    outln!(
        "collection rollouts ({} envs over {threads} threads, batched acting included), measured in the same rounds:",
        collection.num_envs
    );
    outln!("{:>18} {:>14} {:>9}", "policy", "steps/s", "vs env");
    for (i, name) in ["random", "cpo initial"].into_iter().enumerate() {
        outln!(
            "{name:>18} {:>14.0} {:>9.3}",
            median(&mut collection_rates[i]),
            median(&mut collection_ratios[i])
        );
    }
    Ok(())
}

/// The collection's rollout path (`VecEnv::rollout`: `num_envs` envs in one block per thread,
/// batched acting, acting included), with the random policy (the same physics as the env
/// loop) and with CPO's initial Gaussian policy (collect's actions at its first epoch; a
/// trained policy moves, and so costs, differently).
struct CollectionBench {
    policy: costa::algo::cpo::GaussianPolicy,
    venv: VecEnv,
    horizon: Horizon,
    num_envs: usize,
}

impl CollectionBench {
    /// `steps` env steps per thread per rollout, collect's paper-profile CPO sizes.
    fn new(meta: &MetaEnv, threads: usize, steps: usize) -> Result<Self, EnvError> {
        let input_error = |path: &str, message: String| EnvError::Input {
            path: path.into(),
            message,
        };
        let cfg = CollectSettings::resolve(meta, "paper", 0, threads)
            .map_err(|e| input_error("assets", e.to_string()))?
            .cpo;
        let policy = Learner::new(meta.obs_dim(), meta.act_dim(), &cfg, 0)
            .map_err(|e| input_error("assets/algos/cpo.toml", e.to_string()))?
            .policy;
        Ok(CollectionBench {
            policy,
            venv: VecEnv::new(meta, 0, cfg.num_envs, threads, 0)?,
            horizon: Horizon::Steps((steps * threads).div_ceil(cfg.num_envs)),
            num_envs: cfg.num_envs,
        })
    }

    /// Env steps/s of one rollout with the random and one with the CPO policy.
    fn round(&mut self, round: u64) -> Result<[f64; 2], EnvError> {
        let mut rngs: Vec<ChaCha8Rng> = (0..self.num_envs as u64)
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(round);
                rng.set_stream(i);
                rng
            })
            .collect();
        let random = match self
            .venv
            .rollout(&SimplePolicy::Random, &mut rngs, self.horizon)
        {
            Ok((_, clock)) => clock.steps_per_s(),
            Err(never) => match never {},
        };
        let (_, clock) = self
            .venv
            .rollout(&self.policy, &mut rngs, self.horizon)
            .map_err(|e| EnvError::Input {
                path: "<cpo policy>".into(),
                message: e.to_string(),
            })?;
        Ok([random, clock.steps_per_s()])
    }
}
