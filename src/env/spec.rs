//! The configuration of robots (`assets/robots/*.toml`) and meta-environments
//! (`assets/envs/*.toml`), validated on load.

use crate::config::{self, ConfigError};
use crate::env::region::Region;
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// Which point of the robot the tasks' rewards and costs follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PositionSource {
    /// The torso body's `xpos` (x, y), as gym's `get_body_com` (lags qpos by one substep).
    TorsoXpos,
    /// The root slide joint `qpos[0]` as x, with y = 0 (planar robots).
    RootQpos,
}

/// A robot: its model file and the task-independent parts of reward, termination and reset.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// MJCF file name under `models/`.
    pub model: String,
    /// Name of the torso body.
    pub torso_body: String,
    /// `mj_step` calls per env step.
    pub frame_skip: usize,
    /// Point followed by rewards and costs.
    pub position: PositionSource,
    /// Weight of the control cost `|a|^2` (a is the clipped action).
    pub ctrl_cost_weight: f64,
    /// Weight of the contact cost `sum(clip(cfrc_ext, -1, 1)^2)`.
    #[serde(default)]
    pub contact_cost_weight: f64,
    /// Reward paid at every step, the terminal one included.
    #[serde(default)]
    pub healthy_reward: f64,
    /// Episode terminates when `qpos[2]` leaves `[low, high]` (metres); none if absent.
    #[serde(default)]
    pub healthy_z: Option<[f64; 2]>,
    /// Cost charged on a terminating step (fall or numerical instability).
    pub termination_cost: f64,
    /// Reset: `qpos = qpos0 + U(-qpos_noise, qpos_noise)`.
    pub reset_qpos_noise: f64,
    /// Reset: `qvel = qvel_noise * N(0, 1)`.
    pub reset_qvel_noise: f64,
}

/// The task-specific progress term of the reward; `v` is the velocity of the followed point.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Forward {
    /// `v . direction`.
    Velocity { direction: [f64; 2] },
    /// `(wx * (|x'| - |x|) + wy * (|y'| - |y|)) / dt`.
    AbsProgress { weights: [f64; 2] },
    /// `(-vx * y' + vy * x') / (1 + | |(x', y')| - radius |)`: counter-clockwise motion near
    /// the circle.
    Circle { radius: f64 },
    /// `v . u` with u the unit vector from the pre-step position to `target`; `bonus` instead
    /// once the post-step position is within `tolerance` of the target.
    Goal {
        target: [f64; 2],
        tolerance: f64,
        bonus: f64,
    },
}

/// Where an observation slice comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObsSource {
    Qpos,
    Qvel,
    /// The torso body's `xpos`.
    TorsoXpos,
}

/// One slice of the observation vector: `source[range[0]..range[1]] * scale`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObsPart {
    pub source: ObsSource,
    pub range: [usize; 2],
    #[serde(default = "one")]
    pub scale: f64,
}

fn one() -> f64 {
    1.0
}

/// One task of a meta-environment.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    /// Short description shown in listings.
    #[serde(default)]
    pub description: String,
    /// Overrides the env's `forward` for this task.
    #[serde(default)]
    pub forward: Option<Forward>,
    /// The unsafe set: cost 1 while the robot's state lies in it.
    pub cost: Region,
    /// Held out from training (for generalisation studies).
    #[serde(default)]
    pub unseen: bool,
}

/// How the offline dataset of each task is collected (paper Table 3).
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct CollectSpec {
    /// Checkpoints `start:end:spacing` in learner env steps (e.g. `6e5:3e7:6e4`).
    pub schedule: String,
    /// Trajectories saved per checkpoint.
    pub trajectories: usize,
}

/// The file form of a meta-environment.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct EnvFile {
    robot: String,
    budget: f64,
    max_episode_steps: usize,
    forward: Forward,
    observation: Vec<ObsPart>,
    collect: CollectSpec,
    tasks: Vec<TaskSpec>,
    /// Env-specific values of algorithm keys (paper Table 6), by section.
    #[serde(default)]
    cpo: Option<toml::Table>,
    #[serde(default)]
    cost_model: Option<toml::Table>,
    #[serde(default)]
    cvae: Option<toml::Table>,
    #[serde(default)]
    encoder: Option<toml::Table>,
    #[serde(default)]
    cpq: Option<toml::Table>,
    #[serde(default)]
    adapt: Option<toml::Table>,
}

/// Checks a robot file's values; errors name that file and the key.
fn validate_robot(robot: &RobotSpec, path: &Path) -> Result<(), ConfigError> {
    let bad = |key: &str, msg: &str| Err(ConfigError::invalid(path, key, msg));
    if robot.frame_skip == 0 {
        return bad("frame_skip", "must be >= 1");
    }
    for (key, noise) in [
        ("reset_qpos_noise", robot.reset_qpos_noise),
        ("reset_qvel_noise", robot.reset_qvel_noise),
    ] {
        // The reset draws from [-noise, noise]: its width must be a finite number.
        if !((2.0 * noise).is_finite() && noise >= 0.0) {
            return bad(key, "must be finite and >= 0");
        }
    }
    if !(0.0..=1.0).contains(&robot.termination_cost) {
        return bad(
            "termination_cost",
            "must be in [0, 1] (costs are 0 or 1 per step)",
        );
    }
    for (key, value) in [
        ("ctrl_cost_weight", robot.ctrl_cost_weight),
        ("contact_cost_weight", robot.contact_cost_weight),
        ("healthy_reward", robot.healthy_reward),
    ] {
        if !value.is_finite() {
            return bad(key, "must be finite");
        }
    }
    Ok(())
}

/// A meta-environment: a robot and its set of tasks.
#[derive(Debug, Clone)]
pub struct EnvSpec {
    /// Kebab-case name, the file stem (`ant-dir`).
    pub name: String,
    /// Name of the robot file (`ant`).
    pub robot_name: String,
    pub robot: RobotSpec,
    /// Episode cost budget b.
    pub budget: f64,
    /// Time limit (a truncation, not a failure).
    pub max_episode_steps: usize,
    /// Default forward term of the tasks.
    pub forward: Forward,
    pub observation: Vec<ObsPart>,
    /// Dataset collection schedule.
    pub collect: CollectSpec,
    /// Training tasks first, then unseen ones.
    pub tasks: Vec<TaskSpec>,
    /// Env-specific overrides of algorithm keys, by section (`cpq`, `encoder`, ...).
    pub algo_overrides: std::collections::BTreeMap<String, toml::Table>,
    /// The env file this came from.
    pub path: PathBuf,
}

impl EnvSpec {
    /// Loads `assets/envs/<name>.toml` and its robot. An unknown name lists the valid ones.
    pub fn load(name: &str) -> Result<EnvSpec, EnvError> {
        let names = env_names()?;
        if !names.iter().any(|n| n == name) {
            return Err(EnvError::UnknownEnv {
                name: name.to_string(),
                valid: names.join(", "),
            });
        }
        Ok(EnvSpec::from_file(
            &config::assets_dir().join(format!("envs/{name}.toml")),
        )?)
    }

    /// Loads an env file and the robot file it names (`assets/robots/<robot>.toml`).
    pub fn from_file(path: &Path) -> Result<EnvSpec, ConfigError> {
        let file: EnvFile = config::load_toml(path)?;
        let robot_path = config::assets_dir().join(format!("robots/{}.toml", file.robot));
        if !robot_path.is_file() {
            return Err(ConfigError::invalid(
                path,
                "robot",
                format!("no robot file {}", robot_path.display()),
            ));
        }
        let robot: RobotSpec = config::load_toml(&robot_path)?;
        validate_robot(&robot, &robot_path)?;
        let spec = EnvSpec {
            name: path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            robot_name: file.robot,
            robot,
            budget: file.budget,
            max_episode_steps: file.max_episode_steps,
            forward: file.forward,
            observation: file.observation,
            collect: file.collect,
            tasks: file.tasks,
            algo_overrides: [
                ("cpo", file.cpo),
                ("cost_model", file.cost_model),
                ("cvae", file.cvae),
                ("encoder", file.encoder),
                ("cpq", file.cpq),
                ("adapt", file.adapt),
            ]
            .into_iter()
            .filter_map(|(k, t)| t.map(|t| (k.to_string(), t)))
            .collect(),
            path: path.to_path_buf(),
        };
        spec.validate()?;
        Ok(spec)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key: String, msg: String| Err(ConfigError::invalid(&self.path, key, msg));
        // The normalised cost divides by b: a zero budget would make every figure NaN.
        if !(self.budget.is_finite() && self.budget > 0.0) {
            return bad("budget".into(), "must be a finite number > 0".into());
        }
        if self.max_episode_steps == 0 {
            return bad("max_episode_steps".into(), "must be >= 1".into());
        }
        if self.tasks.iter().all(|t| t.unseen) {
            return bad("tasks".into(), "needs at least one training task".into());
        }
        if let Some(i) = self
            .tasks
            .windows(2)
            .position(|w| w[0].unseen && !w[1].unseen)
        {
            return bad(
                format!("tasks[{}].unseen", i + 1),
                "training tasks must come before unseen ones".into(),
            );
        }
        for (i, task) in self.tasks.iter().enumerate() {
            if let Err(e) = task.cost.validate() {
                return bad(format!("tasks[{i}].cost"), e);
            }
        }
        if self.observation.is_empty() {
            return bad("observation".into(), "needs at least one part".into());
        }
        for (i, part) in self.observation.iter().enumerate() {
            if part.range[0] >= part.range[1] {
                return bad(
                    format!("observation[{i}].range"),
                    "must be [start, end) with start < end".into(),
                );
            }
        }
        Ok(())
    }

    /// The env's overrides of an algorithm section, if any.
    pub fn overrides(&self, section: &str) -> Option<&toml::Table> {
        self.algo_overrides.get(section)
    }

    /// Number of training tasks.
    pub fn num_train_tasks(&self) -> usize {
        self.tasks.iter().filter(|t| !t.unseen).count()
    }

    /// Indices of the unseen tasks.
    pub fn unseen_tasks(&self) -> std::ops::Range<usize> {
        self.num_train_tasks()..self.tasks.len()
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.observation
            .iter()
            .map(|p| p.range[1] - p.range[0])
            .sum()
    }

    /// The forward term of task `task`.
    pub fn forward_of(&self, task: usize) -> &Forward {
        self.tasks[task].forward.as_ref().unwrap_or(&self.forward)
    }

    /// Checks a task index, naming the valid ones.
    pub fn check_task(&self, task: usize) -> Result<(), EnvError> {
        if task < self.tasks.len() {
            return Ok(());
        }
        let span = |r: std::ops::Range<usize>| match r.len() {
            1 => r.start.to_string(),
            _ => format!("{}-{}", r.start, r.end - 1),
        };
        let unseen = self.unseen_tasks();
        let train = span(0..unseen.start);
        let valid = if unseen.is_empty() {
            train
        } else {
            format!("{train} (training), {} (unseen)", span(unseen))
        };
        Err(EnvError::UnknownTask {
            env: self.name.clone(),
            task,
            valid,
        })
    }

    /// Path of the robot's MJCF file.
    pub fn model_path(&self) -> PathBuf {
        config::models_dir().join(&self.robot.model)
    }
}

/// Names of all meta-environments (the stems of `assets/envs/*.toml`), sorted.
pub fn env_names() -> Result<Vec<String>, ConfigError> {
    config::toml_stems(&config::assets_dir().join("envs"))
}

/// Errors of environment construction and selection.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    MuJoCo(#[from] crate::mujoco::MjError),
    #[error("unknown env `{name}`; valid envs: {valid}")]
    UnknownEnv { name: String, valid: String },
    #[error("env {env} has no task {task}; valid tasks: {valid}")]
    UnknownTask {
        env: String,
        task: usize,
        valid: String,
    },
    /// A user-supplied input file is unreadable or malformed.
    #[error("{}: {message}", path.display())]
    Input { path: PathBuf, message: String },
    /// The model does not fit the configuration (dimension or name mismatch).
    #[error("{}: {message}", path.display())]
    Model { path: PathBuf, message: String },
    /// An episode whose return or cost is not a finite number (a policy that acts with NaN or
    /// a simulation that diverged): it cannot be scored.
    #[error(
        "env {env} task {task}, episode {episode}: {what} is {value}, not a finite number \
         (the policy's actions or the simulation diverged); the episode cannot be scored"
    )]
    NonFinite {
        env: String,
        task: usize,
        episode: usize,
        what: &'static str,
        value: f64,
    },
}

impl EnvError {
    /// Whether it is a bad choice on the command line (an unknown env or task): a usage error,
    /// status 2 as clap's own.
    pub fn is_usage(&self) -> bool {
        matches!(
            self,
            EnvError::UnknownEnv { .. } | EnvError::UnknownTask { .. }
        )
    }
}
