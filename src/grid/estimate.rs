//! `grid plan --rates FILE`: the core-hours of a plan's jobs, from each job's work (counted from
//! its resolved settings: CPO epochs, transition-epochs of the per-task models, encoder steps,
//! CPQ updates, policy-driven env steps) and a rates file of core-seconds (wall seconds x
//! threads) per unit of work measured on a machine (`assets/grids/rates.toml`: this 2-core
//! machine, each rate's measurement beside it). Upper bounds where the work depends on the run
//! (episodes at full length, datasets at their most transitions).

use super::{invalid, GridError, Job, Plan, Stage};
use crate::adapt::Mode;
use crate::collect::CollectSettings;
use crate::env::MetaEnv;
use crate::run::TrainSettings;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// Core-seconds (wall seconds x threads of the measurement) per unit of work of one robot's
/// envs.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotRates {
    /// One CPO epoch (rollouts and the policy and value updates).
    pub cpo_epoch: f64,
    /// One training epoch of the cost-model ensemble and the CVAE over one transition.
    pub per_task_transition_epoch: f64,
    /// One encoder training step.
    pub encoder_step: f64,
    /// One CPQ update (one task's batch).
    pub cpq_update: f64,
    /// One env step of an evaluation or adaptation episode, the policy acting.
    pub policy_env_step: f64,
}

/// A rates file: per robot (`ant`, `cheetah`) its rates.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RatesFile {
    pub robots: BTreeMap<String, RobotRates>,
}

/// One job's work, in the units of [`RobotRates`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Work {
    pub cpo_epochs: f64,
    pub per_task_transition_epochs: f64,
    pub encoder_steps: f64,
    pub cpq_updates: f64,
    pub policy_env_steps: f64,
}

impl Work {
    fn core_seconds(&self, r: &RobotRates) -> f64 {
        self.cpo_epochs * r.cpo_epoch
            + self.per_task_transition_epochs * r.per_task_transition_epoch
            + self.encoder_steps * r.encoder_step
            + self.cpq_updates * r.cpq_update
            + self.policy_env_steps * r.policy_env_step
    }
}

/// Per stage: its jobs, those not done, and their estimated core-hours summed.
#[derive(Debug, Clone, PartialEq)]
pub struct StageEstimate {
    pub stage: Stage,
    pub jobs: usize,
    pub todo: usize,
    pub core_hours: f64,
}

impl RatesFile {
    /// Reads a rates file; every rate must be positive and finite.
    pub fn load(path: &Path) -> Result<RatesFile, GridError> {
        let rates: RatesFile =
            crate::config::load_toml(path).map_err(|e| invalid(path, "rates", e.to_string()))?;
        for (robot, r) in &rates.robots {
            for (key, v) in [
                ("cpo_epoch", r.cpo_epoch),
                ("per_task_transition_epoch", r.per_task_transition_epoch),
                ("encoder_step", r.encoder_step),
                ("cpq_update", r.cpq_update),
                ("policy_env_step", r.policy_env_step),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(invalid(
                        path,
                        &format!("robots.{robot}.{key}"),
                        format!("must be a positive number of core-seconds, not {v}"),
                    ));
                }
            }
        }
        Ok(rates)
    }
}

/// Episodes an adaptation in `mode` runs per test task, its evaluations included: the bank
/// modes a rollout per bank entry, then the evaluation of z*; Thompson sampling its
/// exploration episodes with an evaluation after each (the curve; the last is z*'s); IDAQ the
/// same, then z*'s own evaluation; the oracle z*'s evaluation alone.
fn adaptation_episodes(mode: Mode, settings: &TrainSettings, train_tasks: usize) -> usize {
    let a = &settings.adapt;
    let exploring = a.exploration_episodes * (1 + a.eval_episodes);
    match mode {
        Mode::Sids | Mode::SidsBank | Mode::Avg => a.bank_per_task * train_tasks + a.eval_episodes,
        Mode::Ts => exploring,
        Mode::Idaq => exploring + a.eval_episodes,
        Mode::Oracle => a.eval_episodes,
    }
}

/// The work of job `job` of `plan`, on `meta`, the env of its subject.
pub fn work(plan: &Plan, job: &Job, meta: &MetaEnv) -> Result<Work, GridError> {
    let Some(w) = &job.subject else {
        return Ok(Work::default());
    };
    let spec = &meta.spec;
    let steps = spec.max_episode_steps as f64;
    let train_tasks = spec.num_train_tasks();
    let profile = &plan.grid.profile;
    let settings = |method: &str| plan.train_settings(meta, method, w.seed);
    Ok(match job.stage {
        Stage::Collect => {
            let c = CollectSettings::resolve(meta, profile, w.seed, 1)
                .map_err(|e| invalid(&plan.path, "profile", e.to_string()))?;
            Work {
                cpo_epochs: c.epochs() as f64,
                ..Work::default()
            }
        }
        Stage::PerTask => {
            let c = CollectSettings::resolve(meta, profile, w.seed, 1)
                .map_err(|e| invalid(&plan.path, "profile", e.to_string()))?;
            let transitions = c.schedule.num_checkpoints(c.cpo.steps_per_epoch as u64) as f64
                * c.trajectories as f64
                * steps;
            let s = settings("costa")?;
            Work {
                per_task_transition_epochs: train_tasks as f64
                    * transitions
                    * (s.cost_model.epochs + s.cvae.epochs) as f64,
                ..Work::default()
            }
        }
        Stage::Train => {
            let s = settings(&w.method)?;
            let cpq_epochs = s.cpq.epochs as f64;
            Work {
                encoder_steps: (s.encoder.epochs * s.encoder.steps_per_epoch) as f64,
                cpq_updates: cpq_epochs * s.cpq.steps_per_epoch as f64 * train_tasks as f64,
                policy_env_steps: cpq_epochs
                    * s.cpq.eval_episodes as f64
                    * train_tasks as f64
                    * steps,
                ..Work::default()
            }
        }
        Stage::Adapt => {
            let s = settings(&w.method)?;
            let mode = w.mode.expect("an adapt job has a mode");
            let tasks = if w.unseen {
                spec.unseen_tasks().len()
            } else {
                train_tasks
            };
            Work {
                policy_env_steps: (adaptation_episodes(mode, &s, train_tasks) * tasks) as f64
                    * steps,
                ..Work::default()
            }
        }
        Stage::Report => Work::default(),
    })
}

/// The robot key of an env in a rates file (`ant`, `cheetah`).
fn robot_key(meta: &MetaEnv) -> String {
    let name = meta.spec.robot_name.to_lowercase();
    if name.contains("cheetah") {
        "cheetah".into()
    } else {
        name
    }
}

/// The estimate of every stage of `plan` (jobs `done` count for nothing).
pub fn estimate(
    plan: &Plan,
    done: &[bool],
    rates: &RatesFile,
    rates_path: &Path,
) -> Result<Vec<StageEstimate>, GridError> {
    let mut out: Vec<StageEstimate> = Stage::ALL
        .iter()
        .map(|&stage| StageEstimate {
            stage,
            jobs: 0,
            todo: 0,
            core_hours: 0.0,
        })
        .collect();
    // Each env loaded once (its model is compiled), not once per job.
    let mut envs: BTreeMap<&str, MetaEnv> = BTreeMap::new();
    for (i, job) in plan.jobs.iter().enumerate() {
        let row = &mut out[Stage::ALL
            .iter()
            .position(|&s| s == job.stage)
            .expect("a stage")];
        row.jobs += 1;
        if done[i] {
            continue;
        }
        row.todo += 1;
        let Some(w) = &job.subject else { continue };
        if !envs.contains_key(w.env.as_str()) {
            let meta =
                MetaEnv::load(&w.env).map_err(|e| invalid(&plan.path, "envs", e.to_string()))?;
            envs.insert(&w.env, meta);
        }
        let meta = &envs[w.env.as_str()];
        let robot = robot_key(meta);
        let r = rates.robots.get(&robot).ok_or_else(|| {
            invalid(
                rates_path,
                "robots",
                format!("has no rates for robot `{robot}` (env {})", w.env),
            )
        })?;
        row.core_hours += work(plan, job, meta)?.core_seconds(r) / 3600.0;
    }
    Ok(out)
}
