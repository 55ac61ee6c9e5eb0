//! The experiment grid: a grid file (TOML) names envs, methods, their adaptations, seeds, a
//! profile and an output root; [`plan`] turns it into jobs with their dependencies, each a
//! command line of one of the project's binaries and a test of whether its outputs are
//! complete:
//!
//! dataset per (env, task) -> per-task models per (env, seed) -> `train` per (env, method,
//! seed) -> `adapt` per (run, mode, task set) -> `report` per env, and one over every env.
//!
//! `local` runs a plan on this machine (a job pool in dependency order); [`status`] reads the
//! jobs' logs and outputs.

pub mod estimate;
mod file;
pub mod local;
pub mod slurm;
mod state;

use file::parse_adaptation;
pub use file::GridFile;
pub use state::{
    process_alive, status, CHILD_MARK, EXIT_MARK, LOG_MARK, PID_MARK, RUN_MARK, SLURM_MARK,
};

use crate::adapt::{AdaptFile, Mode};
use crate::env::MetaEnv;
use crate::method::Method;
use crate::run::{Checkpoint, RunError, RunPaths, TrainSettings};
use std::path::{Path, PathBuf};

/// What a grid error names: the grid file and the key.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    #[error("{path}: key `{key}`: {message}")]
    Invalid {
        path: PathBuf,
        key: String,
        message: String,
    },
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
}

/// A grid error naming `key` of the grid file `path`.
pub(crate) fn invalid(path: &Path, key: &str, message: impl Into<String>) -> GridError {
    GridError::Invalid {
        path: path.to_path_buf(),
        key: key.to_string(),
        message: message.into(),
    }
}

/// The stages of a grid, in dependency order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Stage {
    Collect,
    PerTask,
    Train,
    Adapt,
    Report,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Stage; 5] = [
        Stage::Collect,
        Stage::PerTask,
        Stage::Train,
        Stage::Adapt,
        Stage::Report,
    ];

    /// The stage's name in job ids and tables.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Collect => "collect",
            Stage::PerTask => "per-task",
            Stage::Train => "train",
            Stage::Adapt => "adapt",
            Stage::Report => "report",
        }
    }
}

/// How a job's outputs are recognised as complete.
#[derive(Debug, Clone)]
enum Done {
    /// A dataset whose collection finished.
    Dataset(PathBuf),
    /// The per-task models of (env, data, seed) under the grid's profile.
    PerTask {
        env: String,
        data: PathBuf,
        seed: u64,
    },
    /// A run directory whose last CPQ epoch is `epochs`.
    Run { dir: PathBuf, epochs: usize },
    /// A result file.
    File(PathBuf),
    /// `table.md` in `out`, newer than every input.
    Report { out: PathBuf, inputs: Vec<PathBuf> },
}

/// One job: a binary of the project with its arguments.
#[derive(Debug, Clone)]
pub struct Job {
    /// Unique, file-name safe: `train-cheetah-walk-costa-seed0`.
    pub id: String,
    pub stage: Stage,
    /// The binary (`collect`, `train`, `adapt`, `report`).
    pub program: &'static str,
    pub args: Vec<String>,
    /// Whether the binary takes `--threads` (the runner gives each job its share).
    pub threaded: bool,
    /// Indices of the jobs it needs.
    pub deps: Vec<usize>,
    /// What it works on (none for reports).
    pub subject: Option<Subject>,
    done: Done,
}

/// What a job works on: its env, seed (0 for a collection), method and adaptation.
#[derive(Debug, Clone)]
pub struct Subject {
    pub env: String,
    pub seed: u64,
    pub method: String,
    pub mode: Option<Mode>,
    /// Whether an adaptation is to the env's unseen tasks.
    pub unseen: bool,
}

impl Subject {
    fn new(env: &str, seed: u64, method: &str) -> Subject {
        Subject {
            env: env.to_string(),
            seed,
            method: method.to_string(),
            mode: None,
            unseen: false,
        }
    }
}

/// The jobs of a grid file, dependencies before dependants.
#[derive(Debug, Clone)]
pub struct Plan {
    pub grid: GridFile,
    pub path: PathBuf,
    pub jobs: Vec<Job>,
    /// The variants' method files and their texts: written by [`Plan::write_variants`] before
    /// any job runs (planning writes nothing).
    pub variant_files: Vec<(PathBuf, String)>,
}

/// A job's state as `grid status` sees it.
#[derive(Debug, Clone, PartialEq)]
pub enum JobState {
    Done,
    /// Its log has no exit line and the process that wrote it is alive.
    Running,
    /// Its last run exited with this status; the last line of its own output.
    Failed {
        status: String,
        last_line: String,
    },
    /// Its log has no exit line and nothing is running it (an interrupted run).
    Interrupted,
    /// Never run by the grid; `found` says what is wrong with outputs already there (written
    /// outside the grid, or by older binaries).
    Pending {
        found: Option<String>,
    },
}

fn strings(items: &[&str]) -> Vec<String> {
    items.iter().map(|s| s.to_string()).collect()
}

/// Grid method `method`: a method file of `assets/methods`, or a variant (from its text in
/// `variant_files`, written or not).
fn grid_method(
    grid: &GridFile,
    variant_files: &[(PathBuf, String)],
    method: &str,
    path: &Path,
) -> Result<Method, GridError> {
    let file = grid.variant_file(method);
    match variant_files.iter().find(|(f, _)| *f == file) {
        Some((file, text)) => Method::parse(file, method, text),
        None => Method::load(method),
    }
    .map_err(|e| invalid(path, "methods", e.to_string()))
}

/// The settings a train job of `method` resolves (no `--set` in a grid).
fn train_settings(
    meta: &MetaEnv,
    grid: &GridFile,
    method: &Method,
    seed: u64,
) -> Result<TrainSettings, GridError> {
    let none = crate::config::CommandLineSettings::default();
    Ok(TrainSettings::resolve_method(
        meta,
        &grid.profile,
        method,
        seed,
        &none,
    )?)
}

/// The jobs of `grid`, read from `path`.
pub fn plan(path: &Path) -> Result<Plan, GridError> {
    let grid = GridFile::load(path)?;
    let variant_files = grid.variant_files(path)?;
    let mut jobs: Vec<Job> = Vec::new();
    let mut env_reports: Vec<usize> = Vec::new();
    let mut all_runs: Vec<PathBuf> = Vec::new();
    let mut all_inputs: Vec<PathBuf> = Vec::new();
    for env in &grid.envs {
        let meta = MetaEnv::load(env).map_err(|e| invalid(path, "envs", e.to_string()))?;
        let data = grid.data_dir(env);
        let data_arg = data.display().to_string();
        let mut collects = Vec::new();
        for task in 0..meta.spec.num_train_tasks() {
            collects.push(jobs.len());
            jobs.push(Job {
                id: format!("collect-{env}-task{task}"),
                stage: Stage::Collect,
                program: "collect",
                args: strings(&[
                    "--env",
                    env,
                    "--task",
                    &task.to_string(),
                    "--profile",
                    &grid.profile,
                    "--out",
                    &data_arg,
                    "--resume",
                ]),
                threaded: true,
                deps: vec![],
                subject: Some(Subject::new(env, 0, "")),
                done: Done::Dataset(data.join(format!("task{task}.hdf5"))),
            });
        }
        let mut report_deps = Vec::new();
        let mut runs = Vec::new();
        let mut inputs = Vec::new();
        for &seed in &grid.seeds {
            // What the per-task job and every method's train share.
            let train_args = strings(&[
                "--env",
                env,
                "--profile",
                &grid.profile,
                "--seed",
                &seed.to_string(),
                "--data",
                &data_arg,
            ]);
            let per_task = jobs.len();
            jobs.push(Job {
                id: format!("per-task-{env}-seed{seed}"),
                stage: Stage::PerTask,
                program: "train",
                args: [train_args.clone(), strings(&["--per-task-only"])].concat(),
                threaded: true,
                deps: collects.clone(),
                subject: Some(Subject::new(env, seed, "costa")),
                done: Done::PerTask {
                    env: env.clone(),
                    data: data.clone(),
                    seed,
                },
            });
            for method in &grid.methods {
                let method_arg = grid.method_arg(method);
                let m = grid_method(&grid, &variant_files, method, path)?;
                let settings = train_settings(&meta, &grid, &m, seed)?;
                let dir = grid.run_dir(env, method, seed);
                let dir_arg = dir.display().to_string();
                let train = jobs.len();
                jobs.push(Job {
                    id: format!("train-{env}-{method}-seed{seed}"),
                    stage: Stage::Train,
                    program: "train",
                    args: [
                        train_args.clone(),
                        strings(&["--method", &method_arg, "--out", &dir_arg]),
                    ]
                    .concat(),
                    threaded: true,
                    deps: vec![per_task],
                    subject: Some(Subject::new(env, seed, method)),
                    done: Done::Run {
                        dir: dir.clone(),
                        epochs: settings.cpq.epochs,
                    },
                });
                report_deps.push(train);
                inputs.push(RunPaths { root: dir.clone() }.eval());
                let entries: Vec<String> = match grid.adapt.get(method) {
                    Some(list) => list.clone(),
                    None => m.spec.modes.iter().map(|m| m.name().to_string()).collect(),
                };
                for entry in entries {
                    let (mode, truncate, unseen) = parse_adaptation(&entry)
                        .map_err(|e| invalid(path, &format!("adapt.{method}"), e))?;
                    if unseen && meta.spec.unseen_tasks().is_empty() {
                        continue;
                    }
                    let kind = if unseen { "unseen" } else { "train" };
                    let file = dir.join(AdaptFile::file_name(
                        mode,
                        truncate,
                        kind,
                        Checkpoint::Final,
                    ));
                    let mut args = strings(&[
                        "--run",
                        &dir_arg,
                        "--mode",
                        mode.name(),
                        "--tasks",
                        kind,
                        "--data",
                        &data_arg,
                    ]);
                    if !truncate {
                        args.push("--no-trunc".into());
                    }
                    report_deps.push(jobs.len());
                    inputs.push(file.clone());
                    jobs.push(Job {
                        id: format!(
                            "adapt-{env}-{method}-seed{seed}-{}",
                            entry.replace('@', "-")
                        ),
                        stage: Stage::Adapt,
                        program: "adapt",
                        args,
                        threaded: true,
                        deps: vec![train],
                        subject: Some(Subject {
                            mode: Some(mode),
                            unseen,
                            ..Subject::new(env, seed, method)
                        }),
                        done: Done::File(file),
                    });
                }
                runs.push(dir);
            }
        }
        let out = grid
            .root
            .join("reports")
            .join(format!("{}-{env}", grid.profile));
        env_reports.push(jobs.len());
        jobs.push(report_job(
            &format!("report-{env}"),
            &runs,
            &out,
            report_deps,
            &inputs,
        ));
        all_runs.extend(runs);
        all_inputs.extend(inputs);
    }
    if grid.envs.len() > 1 {
        let deps: Vec<usize> = jobs
            .iter()
            .enumerate()
            .filter(|(_, j)| matches!(j.stage, Stage::Train | Stage::Adapt))
            .map(|(i, _)| i)
            .collect();
        let out = grid
            .root
            .join("reports")
            .join(format!("{}-all", grid.profile));
        jobs.push(report_job("report-all", &all_runs, &out, deps, &all_inputs));
    }
    Ok(Plan {
        grid,
        path: path.to_path_buf(),
        jobs,
        variant_files,
    })
}

fn report_job(id: &str, runs: &[PathBuf], out: &Path, deps: Vec<usize>, inputs: &[PathBuf]) -> Job {
    let mut args: Vec<String> = runs.iter().map(|r| r.display().to_string()).collect();
    args.extend(strings(&["--out", &out.display().to_string()]));
    Job {
        id: id.to_string(),
        stage: Stage::Report,
        program: "report",
        args,
        threaded: false,
        deps,
        subject: None,
        done: Done::Report {
            out: out.to_path_buf(),
            inputs: inputs.to_vec(),
        },
    }
}

impl Plan {
    /// The settings of grid method `method`'s train job for `seed` (a variant's from its text:
    /// planning needs no file written).
    pub fn train_settings(
        &self,
        meta: &MetaEnv,
        method: &str,
        seed: u64,
    ) -> Result<TrainSettings, GridError> {
        let m = grid_method(&self.grid, &self.variant_files, method, &self.path)?;
        train_settings(meta, &self.grid, &m, seed)
    }

    /// Writes every variant's method file (unchanged files are left alone): what the jobs of a
    /// variant read, so the runners call it before any job starts.
    pub fn write_variants(&self) -> Result<(), GridError> {
        for (file, text) in &self.variant_files {
            if std::fs::read_to_string(file).is_ok_and(|t| t == *text) {
                continue;
            }
            let io = |e: std::io::Error| GridError::Io {
                path: file.clone(),
                message: e.to_string(),
            };
            std::fs::create_dir_all(file.parent().expect("under the root")).map_err(io)?;
            crate::fsio::write_atomic(file, text.as_bytes()).map_err(io)?;
        }
        Ok(())
    }

    /// The log file of job `i`.
    pub fn log(&self, i: usize) -> PathBuf {
        self.grid.log_dir().join(format!("{}.log", self.jobs[i].id))
    }

    /// Job `i`'s command line for a binary in `bin_dir`, with `--threads` where it takes them
    /// and `threads` is given.
    pub fn command(&self, i: usize, bin_dir: &Path, threads: Option<usize>) -> Vec<String> {
        let job = &self.jobs[i];
        let mut line = vec![bin_dir.join(job.program).display().to_string()];
        line.extend(job.args.iter().cloned());
        if let Some(threads) = threads.filter(|_| job.threaded) {
            line.extend(["--threads".to_string(), threads.max(1).to_string()]);
        }
        line
    }
}
