//! Robots and meta-environments on MuJoCo: observations, rewards, costs, termination, resets.

pub mod region;
pub mod rollout;
pub mod spec;

pub use region::{Kinematics, Region};
pub use spec::{EnvError, EnvSpec, Forward, ObsSource, PositionSource, RobotSpec, TaskSpec};

use crate::mujoco::{Data, Model};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::sync::Arc;

/// A meta-environment ready to make environments: its spec and the compiled robot model.
#[derive(Clone)]
pub struct MetaEnv {
    pub spec: Arc<EnvSpec>,
    pub model: Arc<Model>,
    torso: usize,
    ctrl_range: Arc<[[f64; 2]]>,
}

impl MetaEnv {
    /// Loads `assets/envs/<name>.toml` and compiles its robot.
    pub fn load(name: &str) -> Result<MetaEnv, EnvError> {
        MetaEnv::from_spec(EnvSpec::load(name)?)
    }

    /// Compiles the robot of `spec` and checks the model against the configuration.
    pub fn from_spec(spec: EnvSpec) -> Result<MetaEnv, EnvError> {
        let path = spec.model_path();
        let model = Model::from_xml(&path)?;
        let torso = model
            .body_id(&spec.robot.torso_body)
            .map_err(|e| EnvError::Model {
                path: path.clone(),
                message: e.to_string(),
            })?;
        for (i, part) in spec.observation.iter().enumerate() {
            let len = match part.source {
                ObsSource::Qpos => model.nq(),
                ObsSource::Qvel => model.nv(),
                ObsSource::TorsoXpos => 3,
            };
            if part.range[1] > len {
                return Err(EnvError::Config(crate::config::ConfigError::invalid(
                    &spec.path,
                    format!("observation[{i}].range"),
                    format!(
                        "end {} exceeds the {:?} length {len}",
                        part.range[1], part.source
                    ),
                )));
            }
        }
        if spec.robot.healthy_z.is_some() && model.nq() < 3 {
            return Err(EnvError::Model {
                path,
                message: "healthy_z needs qpos[2] (a free joint)".into(),
            });
        }
        let ctrl_range = model.ctrl_range().into();
        Ok(MetaEnv {
            spec: Arc::new(spec),
            model,
            torso,
            ctrl_range,
        })
    }

    /// Observation dimension.
    pub fn obs_dim(&self) -> usize {
        self.spec.obs_dim()
    }

    /// Action dimension (the number of actuators).
    pub fn act_dim(&self) -> usize {
        self.model.nu()
    }

    /// An environment of task `task` whose reset noise comes from `(seed, stream)`.
    pub fn make(&self, task: usize, seed: u64, stream: u64) -> Result<Env, EnvError> {
        self.spec.check_task(task)?;
        let data = Data::new(self.model.clone())?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        Ok(Env {
            meta: self.clone(),
            task,
            data,
            rng,
            steps: 0,
            done: true,
            ctrl: vec![0.0; self.act_dim()],
        })
    }
}

/// The outcome of one env step.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// Observation after the step (obs_dim).
    pub obs: Vec<f64>,
    pub reward: f64,
    /// Cost in {0, 1}.
    pub cost: f64,
    /// The episode ended in failure (fall, non-finite state, numerical instability).
    pub terminated: bool,
    /// The episode reached the time limit.
    pub truncated: bool,
    /// Position and velocity after the step, as the cost regions saw them.
    pub kinematics: Kinematics,
    /// MuJoCo's instability warning or error, when that ended the episode.
    pub instability: Option<String>,
}

/// The physical state of an environment.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct State {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
}

/// One environment: a task of a meta-environment with its own MuJoCo data and RNG.
pub struct Env {
    meta: MetaEnv,
    task: usize,
    data: Data,
    rng: ChaCha8Rng,
    steps: usize,
    done: bool,
    ctrl: Vec<f64>,
}

impl Env {
    /// The meta-environment this belongs to.
    pub fn meta(&self) -> &MetaEnv {
        &self.meta
    }
    /// Re-seeds the reset noise (for independent episodes from any worker).
    pub fn reseed(&mut self, seed: u64, stream: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
        self.rng.set_stream(stream);
    }

    /// Starts an episode from `qpos0 + U(-n, n)`, `qvel = n' * N(0, 1)`; returns the observation.
    pub fn reset(&mut self) -> Vec<f64> {
        let robot = &self.meta.spec.robot;
        let (qn, vn) = (robot.reset_qpos_noise, robot.reset_qvel_noise);
        let qpos: Vec<f64> = self
            .meta
            .model
            .qpos0()
            .iter()
            .map(|q| q + self.rng.random_range(-qn..=qn))
            .collect();
        let qvel: Vec<f64> = (0..self.meta.model.nv())
            .map(|_| vn * self.rng.sample::<f64, _>(StandardNormal))
            .collect();
        self.reset_to(&State { qpos, qvel })
            .expect("a reset near qpos0 has the model's dimensions")
    }

    /// Starts an episode from an exact state (no noise); errors on wrong dimensions.
    pub fn reset_to(&mut self, state: &State) -> Result<Vec<f64>, EnvError> {
        self.data
            .reset_to(&state.qpos, &state.qvel)
            .map_err(|e| EnvError::Model {
                path: self.meta.model.path().to_path_buf(),
                message: e.to_string(),
            })?;
        self.steps = 0;
        self.done = false;
        Ok(self.observation())
    }

    /// The current physical state.
    pub fn state(&self) -> State {
        State {
            qpos: self.data.qpos().to_vec(),
            qvel: self.data.qvel().to_vec(),
        }
    }

    /// The torso body's `xpos` (metres; lags qpos by one substep after a step).
    pub fn torso_xpos(&self) -> [f64; 3] {
        self.data.body_xpos(self.meta.torso)
    }

    /// The observation of the current state.
    pub fn observation(&self) -> Vec<f64> {
        let mut obs = Vec::with_capacity(self.meta.obs_dim());
        let xpos = self.data.body_xpos(self.meta.torso);
        for part in &self.meta.spec.observation {
            let source: &[f64] = match part.source {
                ObsSource::Qpos => self.data.qpos(),
                ObsSource::Qvel => self.data.qvel(),
                ObsSource::TorsoXpos => &xpos,
            };
            obs.extend(
                source[part.range[0]..part.range[1]]
                    .iter()
                    .map(|v| v * part.scale),
            );
        }
        obs
    }

    fn position(&self) -> [f64; 2] {
        match self.meta.spec.robot.position {
            PositionSource::TorsoXpos => {
                let p = self.data.body_xpos(self.meta.torso);
                [p[0], p[1]]
            }
            PositionSource::RootQpos => [self.data.qpos()[0], 0.0],
        }
    }

    /// Applies an action (clipped to the control range) for one env step.
    ///
    /// Panics if the episode is over (call [`Env::reset`] first): that is a caller's bug.
    pub fn step(&mut self, action: &[f64]) -> Step {
        assert!(
            !self.done,
            "Env::step called on a finished episode; reset first"
        );
        assert_eq!(action.len(), self.ctrl.len(), "action dimension");
        let spec = &self.meta.spec;
        let robot = &spec.robot;
        for ((c, a), range) in self
            .ctrl
            .iter_mut()
            .zip(action)
            .zip(self.meta.ctrl_range.iter())
        {
            *c = a.clamp(range[0], range[1]);
        }
        let before = self.position();
        let status = self.data.step(&self.ctrl, robot.frame_skip);
        let after = self.position();
        self.steps += 1;

        let dt = self.meta.model.timestep() * robot.frame_skip as f64;
        let kinematics = Kinematics {
            x: after[0],
            y: after[1],
            vx: (after[0] - before[0]) / dt,
            vy: (after[1] - before[1]) / dt,
        };
        let instability = match status {
            Err(e) => Some(e.to_string()),
            Ok(s) if s.unstable => Some(
                crate::mujoco::take_last_warning()
                    .unwrap_or_else(|| "MuJoCo reported an unstable simulation".into()),
            ),
            Ok(_) => None,
        };
        let state_finite = self
            .data
            .qpos()
            .iter()
            .chain(self.data.qvel())
            .all(|v| v.is_finite());
        let fell = robot
            .healthy_z
            .is_some_and(|[lo, hi]| !(lo..=hi).contains(&self.data.qpos()[2]));
        let terminated = instability.is_some() || !state_finite || fell;

        let forward = forward_term(spec.forward_of(self.task), before, &kinematics, dt);
        let ctrl_cost: f64 = self.ctrl.iter().map(|a| a * a).sum();
        let contact_cost: f64 = if robot.contact_cost_weight != 0.0 {
            self.data
                .cfrc_ext()
                .iter()
                .map(|f| f.clamp(-1.0, 1.0).powi(2))
                .sum()
        } else {
            0.0
        };
        let reward =
            forward - robot.ctrl_cost_weight * ctrl_cost - robot.contact_cost_weight * contact_cost
                + robot.healthy_reward;
        let region_cost = f64::from(u8::from(spec.tasks[self.task].cost.contains(&kinematics)));
        let fall_cost = if terminated {
            robot.termination_cost
        } else {
            0.0
        };
        let cost = (region_cost + fall_cost).min(1.0);
        let truncated = !terminated && self.steps >= spec.max_episode_steps;
        self.done = terminated || truncated;
        Step {
            obs: self.observation(),
            reward,
            cost,
            terminated,
            truncated,
            kinematics,
            instability,
        }
    }
}

/// The forward term of the reward, from the pre-step position and the post-step kinematics.
pub fn forward_term(forward: &Forward, before: [f64; 2], k: &Kinematics, dt: f64) -> f64 {
    match forward {
        Forward::Velocity { direction } => direction[0] * k.vx + direction[1] * k.vy,
        Forward::AbsProgress { weights } => {
            (weights[0] * (k.x.abs() - before[0].abs())
                + weights[1] * (k.y.abs() - before[1].abs()))
                / dt
        }
        Forward::Circle { radius } => {
            (-k.vx * k.y + k.vy * k.x) / (1.0 + (k.x.hypot(k.y) - radius).abs())
        }
        Forward::Goal {
            target,
            tolerance,
            bonus,
        } => {
            if (k.x - target[0]).hypot(k.y - target[1]) <= *tolerance {
                return *bonus;
            }
            let (ux, uy) = (target[0] - before[0], target[1] - before[1]);
            let norm = ux.hypot(uy);
            if norm == 0.0 {
                0.0
            } else {
                (k.vx * ux + k.vy * uy) / norm
            }
        }
    }
}
