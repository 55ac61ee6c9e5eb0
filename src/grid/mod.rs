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
pub mod local;
pub mod slurm;

use crate::adapt::{AdaptFile, Mode};
use crate::env::MetaEnv;
use crate::eval::EvalFile;
use crate::method::Method;
use crate::run::{Checkpoint, RunError, RunPaths, TrainSettings};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A grid file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridFile {
    /// Output root (relative to the working directory): `data/`, `runs/`, `reports/` and
    /// `logs/` go under it.
    pub root: PathBuf,
    /// A profile of `assets/profiles/`.
    pub profile: String,
    pub envs: Vec<String>,
    /// Methods of `assets/methods/`.
    pub methods: Vec<String>,
    pub seeds: Vec<u64>,
    /// Per method its adaptations: a mode (`sids`, `ts`, `avg`, `oracle`, `idaq`), `-notrunc`
    /// for the bank modes without truncation, `@unseen` for the env's unseen tasks (skipped on
    /// envs without any). A method not listed gets each of its modes once on the training
    /// tasks.
    #[serde(default)]
    pub adapt: BTreeMap<String, Vec<String>>,
    /// Method variants the grid defines, usable in `methods` and `adapt`: per name its
    /// `base` method and the algorithm sections it overrides (`encoder = { alpha_cc = 0.01 }`).
    /// The grid writes each as a method file under `<root>/methods/`, and the runs are named
    /// after it.
    #[serde(default)]
    pub variants: BTreeMap<String, toml::Table>,
}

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

/// Whether `name` can be one path component under a grid's root: letters, digits, `-`, `_`,
/// `.`, not empty and not starting with `.` (so neither `..` nor a hidden file).
fn safe_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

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
    Pending,
}

impl GridFile {
    /// Reads and checks a grid file (names of envs, methods, the profile, the modes).
    pub fn load(path: &Path) -> Result<GridFile, GridError> {
        let grid: GridFile =
            crate::config::load_toml(path).map_err(|e| invalid(path, "grid", e.to_string()))?;
        for (key, empty) in [
            ("envs", grid.envs.is_empty()),
            ("methods", grid.methods.is_empty()),
            ("seeds", grid.seeds.is_empty()),
        ] {
            if empty {
                return Err(invalid(path, key, "needs at least one entry"));
            }
        }
        // Names become directory and file names under the root: none may leave it.
        let names = grid
            .envs
            .iter()
            .map(|n| ("envs", n))
            .chain(grid.methods.iter().map(|n| ("methods", n)))
            .chain(grid.variants.keys().map(|n| ("variants", n)))
            .chain(std::iter::once(("profile", &grid.profile)));
        for (key, name) in names {
            if !safe_name(name) {
                return Err(invalid(
                    path,
                    key,
                    format!("`{name}` is not a name: use letters, digits, `-`, `_` and `.`, not starting with `.`"),
                ));
            }
        }
        crate::config::Profile::load(&grid.profile)
            .map_err(|e| invalid(path, "profile", e.to_string()))?;
        for env in &grid.envs {
            MetaEnv::load(env).map_err(|e| invalid(path, "envs", e.to_string()))?;
        }
        let assets = crate::config::toml_stems(&crate::config::assets_dir().join("methods"))
            .map_err(|e| invalid(path, "variants", e.to_string()))?;
        for name in grid.variants.keys() {
            let key = format!("variants.{name}");
            if assets.contains(name) {
                return Err(invalid(
                    path,
                    &key,
                    "is a method of assets/methods: give the variant another name",
                ));
            }
            grid.variant_text(name)
                .map_err(|m| invalid(path, &key, m))?;
        }
        for method in &grid.methods {
            let base = match grid.variants.get(method) {
                Some(_) => grid.variant_base(method).expect("checked above"),
                None => method.as_str(),
            };
            let m = Method::load(base).map_err(|e| invalid(path, "methods", e.to_string()))?;
            for entry in grid.adapt.get(method).into_iter().flatten() {
                let (mode, truncate, _) = parse_adaptation(entry)
                    .map_err(|e| invalid(path, &format!("adapt.{method}"), e))?;
                if !m.spec.modes.contains(&mode) {
                    return Err(invalid(
                        path,
                        &format!("adapt.{method}"),
                        format!("method `{method}` does not adapt with `{}`", mode.name()),
                    ));
                }
                if !truncate && !mode.uses_bank() {
                    return Err(invalid(
                        path,
                        &format!("adapt.{method}"),
                        format!("`-notrunc` applies to sids and avg, not `{entry}`"),
                    ));
                }
            }
        }
        if let Some(other) = grid.adapt.keys().find(|k| !grid.methods.contains(k)) {
            return Err(invalid(
                path,
                &format!("adapt.{other}"),
                "is not one of the grid's methods",
            ));
        }
        Ok(grid)
    }

    /// A variant's base method, when its table names one.
    fn variant_base(&self, name: &str) -> Option<&str> {
        self.variants.get(name)?.get("base")?.as_str()
    }

    /// The method file text of variant `name`.
    fn variant_text(&self, name: &str) -> Result<String, String> {
        let table = &self.variants[name];
        let base = self
            .variant_base(name)
            .ok_or("needs `base = \"<method>\"`, the method it varies")?;
        let mut overrides = table.clone();
        overrides.remove("base");
        Method::variant_text(base, &overrides)
    }

    /// Where variant `name`'s method file goes.
    pub fn variant_file(&self, name: &str) -> PathBuf {
        self.root.join("methods").join(format!("{name}.toml"))
    }

    /// What `train --method` gets for one of the grid's methods: its name, or a variant's file.
    pub fn method_arg(&self, method: &str) -> String {
        match self.variants.contains_key(method) {
            true => self.variant_file(method).display().to_string(),
            false => method.to_string(),
        }
    }

    /// Every variant's method file and its text.
    fn variant_files(&self, grid_path: &Path) -> Result<Vec<(PathBuf, String)>, GridError> {
        self.variants
            .keys()
            .map(|name| {
                let text = self
                    .variant_text(name)
                    .map_err(|m| invalid(grid_path, &format!("variants.{name}"), m))?;
                Ok((self.variant_file(name), text))
            })
            .collect()
    }

    /// Where an env's datasets go.
    pub fn data_dir(&self, env: &str) -> PathBuf {
        self.root.join("data").join(&self.profile).join(env)
    }

    /// A run directory.
    pub fn run_dir(&self, env: &str, method: &str, seed: u64) -> PathBuf {
        self.root
            .join("runs")
            .join(&self.profile)
            .join(env)
            .join(method)
            .join(format!("seed{seed}"))
    }

    /// Where the job logs go.
    pub fn log_dir(&self) -> PathBuf {
        self.root.join("logs")
    }
}

/// `mode[-notrunc][@unseen]` -> (mode, truncate, unseen).
fn parse_adaptation(entry: &str) -> Result<(Mode, bool, bool), String> {
    let (rest, unseen) = match entry.strip_suffix("@unseen") {
        Some(r) => (r, true),
        None => (entry, false),
    };
    let (name, truncate) = match rest.strip_suffix("-notrunc") {
        Some(r) => (r, false),
        None => (rest, true),
    };
    let mode = <Mode as clap::ValueEnum>::from_str(name, false).map_err(|_| {
        format!("`{entry}`: not mode[-notrunc][@unseen] with mode sids, ts, avg, oracle or idaq")
    })?;
    Ok((mode, truncate, unseen))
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

fn modified(path: &Path) -> Option<std::time::SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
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
            crate::run::write_atomic(file, text.as_bytes()).map_err(io)?;
        }
        Ok(())
    }

    /// Whether job `i`'s outputs are complete (then running it again changes nothing).
    pub fn is_done(&self, i: usize) -> bool {
        self.complete(i, &|d| self.is_done(d))
    }

    /// [`Plan::is_done`] of every job, each checked once (dependencies first, so a per-task
    /// job reuses its datasets' answers and reads the datasets only when they are complete).
    pub fn done(&self) -> Vec<bool> {
        let mut done = Vec::with_capacity(self.jobs.len());
        for i in 0..self.jobs.len() {
            let complete = self.complete(i, &|d| done[d]);
            done.push(complete);
        }
        done
    }

    /// Whether job `i`'s outputs are complete, `deps_done` answering for its dependencies.
    fn complete(&self, i: usize, deps_done: &dyn Fn(usize) -> bool) -> bool {
        match &self.jobs[i].done {
            // Done means verified: the dataset reads back whole (its checksum) and the
            // collection that wrote it says it finished.
            Done::Dataset(file) => {
                file.is_file() && crate::collect::finished(file) && crate::data::read(file).is_ok()
            }
            Done::PerTask { env, data, seed } => {
                let datasets_done = self.jobs[i].deps.iter().all(|&d| deps_done(d));
                datasets_done && self.per_task_done(env, data, *seed)
            }
            Done::Run { dir, epochs } => {
                let paths = RunPaths { root: dir.clone() };
                !paths.failed().exists()
                    && crate::run::read_json::<EvalFile>(&paths.eval(), "")
                        .is_ok_and(|e| e.latest.epoch >= *epochs)
                    && crate::nn::checkpoint::load(&paths.policy(Checkpoint::Final)).is_ok()
            }
            Done::File(file) => crate::run::read_json::<AdaptFile>(file, "").is_ok(),
            Done::Report { out, inputs } => {
                let Some(table) = modified(&out.join("table.md")) else {
                    return false;
                };
                inputs
                    .iter()
                    .all(|input| modified(input).is_some_and(|t| t <= table))
            }
        }
    }

    fn per_task_done(&self, env: &str, data: &Path, seed: u64) -> bool {
        let Ok(meta) = MetaEnv::load(env) else {
            return false;
        };
        let request = crate::train::TrainRequest {
            meta: &meta,
            data,
            profile: &self.grid.profile,
            method: "costa",
            seed,
            out: data,
            per_task_dir: None,
            precision: None,
            tasks: &[],
            init_from: None,
            set: &crate::config::CommandLineSettings::default(),
        };
        crate::train::resolve(&request).is_ok_and(|r| r.per_task.summary().is_file())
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

    /// The state of job `i` from whether its outputs are `done` and from its log.
    fn state(&self, i: usize, done: bool) -> JobState {
        if done {
            return JobState::Done;
        }
        let Ok(text) = std::fs::read_to_string(self.log(i)) else {
            return JobState::Pending;
        };
        // Only the last run counts (a log keeps every run of its job).
        let lines: Vec<&str> = text.lines().collect();
        let start = lines
            .iter()
            .rposition(|l| l.starts_with(RUN_MARK))
            .unwrap_or(0);
        let last_run = &lines[start..];
        let marked = |mark: &str| last_run.iter().rev().find_map(|l| l.strip_prefix(mark));
        let last_line = last_run
            .iter()
            .rev()
            .find(|l| !l.starts_with(LOG_MARK))
            .map_or(String::new(), |l| l.trim().to_string());
        match marked(EXIT_MARK).map(str::trim) {
            Some("0") => JobState::Failed {
                status: "0, but its outputs are incomplete".into(),
                last_line,
            },
            Some(status) => JobState::Failed {
                status: status.to_string(),
                last_line,
            },
            None => {
                let alive = match marked(SLURM_MARK) {
                    // On a cluster the process may be on another node: ask Slurm.
                    Some(job) => slurm_job_alive(job.trim()),
                    // The runner, or the job's own process (it may outlive a runner killed
                    // before it could stop it, and holds the job's output locks).
                    None => [PID_MARK, CHILD_MARK].iter().any(|&mark| {
                        marked(mark)
                            .and_then(|p| p.trim().parse::<u32>().ok())
                            .is_some_and(process_alive)
                    }),
                };
                if alive {
                    JobState::Running
                } else {
                    JobState::Interrupted
                }
            }
        }
    }

    /// Jobs per stage, and how many of them are `done` (from [`Plan::done`]).
    pub fn counts(&self, done: &[bool]) -> Vec<(Stage, usize, usize)> {
        Stage::ALL
            .iter()
            .map(|&stage| {
                let of = || (0..self.jobs.len()).filter(|&i| self.jobs[i].stage == stage);
                (stage, of().count(), of().filter(|&i| done[i]).count())
            })
            .collect()
    }
}

/// Every line the grid writes into a job's log starts with this.
pub const LOG_MARK: &str = "grid: ";
/// The line that names the process running a job: `grid: pid <pid>`.
pub const PID_MARK: &str = "grid: pid ";
/// The line that names a job's own process, started by `grid run`: `grid: child <pid>`.
pub const CHILD_MARK: &str = "grid: child ";
/// The line written when a job ends: `grid: exit <status>`.
pub const EXIT_MARK: &str = "grid: exit ";
/// The line that names the Slurm job running a job: `grid: slurm <array job>_<task>`.
pub const SLURM_MARK: &str = "grid: slurm ";
/// The line that starts each run of a job: `grid: run <command line>`.
pub const RUN_MARK: &str = "grid: run ";

/// Whether process `pid` exists and has not ended: a zombie (ended, not yet reaped by its
/// parent, which for an orphan may never happen in a container) counts as ended.
pub fn process_alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|stat| {
        // The state follows the command name, which is in parentheses and may hold blanks.
        let state = stat.rsplit(')').next().unwrap_or("").trim_start();
        !state.starts_with('Z') && !state.starts_with('X')
    })
}

/// Whether Slurm still knows the job `id` as pending or running (`squeue` prints its state);
/// without `squeue`, or when it has forgotten the job, it is not alive.
fn slurm_job_alive(id: &str) -> bool {
    std::process::Command::new("squeue")
        .args(["-h", "-o", "%T", "-j", id])
        .output()
        .is_ok_and(|out| out.status.success() && !out.stdout.trim_ascii().is_empty())
}

/// The states of every job of `plan`.
pub fn status(plan: &Plan) -> Vec<JobState> {
    let done = plan.done();
    (0..plan.jobs.len())
        .map(|i| plan.state(i, done[i]))
        .collect()
}
