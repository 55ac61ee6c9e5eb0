//! `grid slurm`: a plan's jobs as one Slurm batch script per stage, a job array over the
//! stage's jobs that are not done. Each job is submitted on its own, as its task of its
//! stage's array (`--array=K`), with `--dependency=afterok` on exactly the jobs it needs that
//! are not done: a job starts as soon as its own inputs are ready, as under `grid run`, and a
//! failed job cancels its dependants only. A task runs exactly the command `grid run` would,
//! into the same log, between the same marker lines.

use super::{GridError, Plan, Stage, EXIT_MARK, LOG_MARK, PID_MARK, SLURM_MARK};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;

/// What every batch script asks Slurm for.
#[derive(Debug, Clone)]
pub struct SlurmOptions {
    /// `--partition`, or the cluster's default.
    pub partition: Option<String>,
    /// `--time` (HH:MM:SS, or any form sbatch takes), or the partition's default.
    pub time: Option<String>,
    /// `--cpus-per-task` of each job, also its `--threads`.
    pub cpus_per_job: usize,
}

/// One stage's batch script and the plan's jobs it runs (array task k runs `jobs[k]`).
#[derive(Debug, Clone)]
pub struct StageScript {
    pub stage: Stage,
    pub path: PathBuf,
    pub jobs: Vec<usize>,
}

/// Where the batch scripts go: `<root>/slurm/`.
pub fn script_dir(plan: &Plan) -> PathBuf {
    plan.grid.root.join("slurm")
}

/// `text` as one single-quoted shell word.
fn quoted(text: &str) -> String {
    format!("'{}'", text.replace('\'', r"'\''"))
}

/// `text` in double quotes: a path for an `#SBATCH` directive (sbatch's own quoting; a path
/// holding a double quote or a newline cannot be written there: [`write_scripts`] refuses it),
/// or a shell word whose `$variables` must expand.
fn directive_quoted(text: &str) -> String {
    format!("\"{text}\"")
}

/// A dry run's line for one submission, ready to paste into a shell: `<variable>=$(sbatch
/// ...)`, every word shell-quoted but the dependency, whose `$<variable>`s must expand (they
/// are letters, digits and `_` only).
pub fn dry_run_line(plan: &Plan, scripts: &[StageScript], sub: &Submission) -> String {
    let after: Vec<String> = sub
        .after
        .iter()
        .map(|&d| format!("${}", variable(plan, d)))
        .collect();
    let words: Vec<String> = sbatch_args(&scripts[sub.script].path, sub.task, &after)
        .iter()
        .map(|w| {
            if w.starts_with("--dependency=") {
                directive_quoted(w)
            } else {
                quoted(w)
            }
        })
        .collect();
    format!("{}=$(sbatch {})", variable(plan, sub.job), words.join(" "))
}

fn io(path: &Path, e: std::io::Error) -> GridError {
    GridError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Writes a batch script per stage with jobs not `done` (stages without any get none), for
/// the binaries in `bin_dir`, run from `work_dir` (the grid file's relative paths resolve
/// there, as for `grid run`). Returns the scripts in stage order.
pub fn write_scripts(
    plan: &Plan,
    done: &[bool],
    options: &SlurmOptions,
    bin_dir: &Path,
    work_dir: &Path,
) -> Result<Vec<StageScript>, GridError> {
    plan.write_variants()?;
    let dir = script_dir(plan);
    let slurm_logs = work_dir.join(plan.grid.log_dir()).join("slurm");
    // An #SBATCH value is quoted in double quotes, which cannot hold these.
    if let Some(bad) = [work_dir, slurm_logs.as_path()]
        .into_iter()
        .find(|p| p.to_string_lossy().contains(['"', '\n']))
    {
        return Err(GridError::Io {
            path: bad.to_path_buf(),
            message: "holds a double quote or a newline, which an #SBATCH line cannot quote".into(),
        });
    }
    for d in [&dir, &slurm_logs] {
        std::fs::create_dir_all(d).map_err(|e| io(d, e))?;
    }
    let mut scripts = Vec::new();
    for stage in Stage::ALL {
        let jobs: Vec<usize> = (0..plan.jobs.len())
            .filter(|&i| plan.jobs[i].stage == stage && !done[i])
            .collect();
        if jobs.is_empty() {
            continue;
        }
        let path = dir.join(format!("{}.sbatch", stage.name()));
        let text = script(plan, stage, &jobs, options, bin_dir, work_dir, &slurm_logs);
        crate::fsio::write_atomic(&path, text.as_bytes()).map_err(|e| io(&path, e))?;
        scripts.push(StageScript { stage, path, jobs });
    }
    Ok(scripts)
}

fn script(
    plan: &Plan,
    stage: Stage,
    jobs: &[usize],
    options: &SlurmOptions,
    bin_dir: &Path,
    work_dir: &Path,
    slurm_logs: &Path,
) -> String {
    let name = stage.name();
    let mut s = format!(
        "#!/bin/bash\n# grid {}: stage {name}, {} jobs (written by `grid slurm`: the commands of `grid run`)\n",
        plan.path.display(),
        jobs.len()
    );
    let mut directive = |line: String| {
        let _ = writeln!(s, "#SBATCH {line}");
    };
    directive(format!("--job-name=costa-{name}"));
    directive(format!("--array=0-{}", jobs.len() - 1));
    directive("--ntasks=1".into());
    directive(format!("--cpus-per-task={}", options.cpus_per_job));
    // sbatch splits a directive's value at blanks unless it is in double quotes.
    directive(format!(
        "--chdir={}",
        directive_quoted(&work_dir.display().to_string())
    ));
    directive(format!(
        "--output={}",
        directive_quoted(
            &slurm_logs
                .join(format!("{name}-%A_%a.out"))
                .display()
                .to_string()
        )
    ));
    if let Some(p) = &options.partition {
        directive(format!("--partition={p}"));
    }
    if let Some(t) = &options.time {
        directive(format!("--time={t}"));
    }
    s.push_str("set -u\ncase \"$SLURM_ARRAY_TASK_ID\" in\n");
    for (k, &i) in jobs.iter().enumerate() {
        let words: Vec<String> = plan
            .command(i, bin_dir, Some(options.cpus_per_job))
            .iter()
            .map(|w| quoted(w))
            .collect();
        let _ = writeln!(
            s,
            "  {k}) log={}\n     set -- {} ;;",
            quoted(&plan.log(i).display().to_string()),
            words.join(" ")
        );
    }
    let _ = write!(
        s,
        r#"  *) echo "grid: no job $SLURM_ARRAY_TASK_ID in this array" >&2; exit 2 ;;
esac
printf '%s\n' "{LOG_MARK}run $*" "{PID_MARK}$$" "{SLURM_MARK}${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}" >>"$log"
"$@" >>"$log" 2>&1 </dev/null
status=$?
printf '%s\n' "{EXIT_MARK}$status" >>"$log"
exit "$status"
"#
    );
    s
}

/// One job's submission: task `task` of `scripts[script]`'s array, after the plan's jobs
/// `after` (the ones it needs that are not done).
#[derive(Debug, Clone)]
pub struct Submission {
    /// The plan's job.
    pub job: usize,
    /// Its stage's script, an index into the scripts.
    pub script: usize,
    /// Its task in that script's array.
    pub task: usize,
    /// The plan's jobs it waits for.
    pub after: Vec<usize>,
}

/// Every job of `scripts` as its own submission, in plan order (a job's dependencies come
/// before it in the plan, so they are submitted first).
pub fn submissions(plan: &Plan, done: &[bool], scripts: &[StageScript]) -> Vec<Submission> {
    let mut out: Vec<Submission> = scripts
        .iter()
        .enumerate()
        .flat_map(|(script, s)| {
            s.jobs
                .iter()
                .enumerate()
                .map(move |(task, &job)| Submission {
                    job,
                    script,
                    task,
                    after: plan.jobs[job]
                        .deps
                        .iter()
                        .copied()
                        .filter(|&d| !done[d])
                        .collect(),
                })
        })
        .collect();
    out.sort_by_key(|s| s.job);
    out
}

/// The `sbatch` arguments that submit task `task` of `script` after the jobs `after` (their
/// Slurm job ids, or shell variables standing for them).
pub fn sbatch_args(script: &Path, task: usize, after: &[String]) -> Vec<String> {
    let mut args = vec!["--parsable".to_string(), format!("--array={task}")];
    if !after.is_empty() {
        args.push(format!("--dependency=afterok:{}", after.join(":")));
        args.push("--kill-on-invalid-dep=yes".into());
    }
    args.push(script.display().to_string());
    args
}

/// `job`'s id as a shell variable name (for a dry run's lines).
pub fn variable(plan: &Plan, job: usize) -> String {
    plan.jobs[job]
        .id
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect()
}

/// Submits `submissions` in order; returns their Slurm job ids, in the same order.
pub fn submit(
    scripts: &[StageScript],
    submissions: &[Submission],
) -> Result<Vec<String>, GridError> {
    let mut ids: Vec<String> = Vec::with_capacity(submissions.len());
    let mut id_of: std::collections::HashMap<usize, usize> = Default::default();
    for sub in submissions {
        let path = &scripts[sub.script].path;
        let after = sub
            .after
            .iter()
            .map(|d| {
                id_of
                    .get(d)
                    .map(|&k| ids[k].clone())
                    .ok_or_else(|| GridError::Io {
                        path: path.clone(),
                        message: format!("job {} needs job {d}, not submitted before it", sub.job),
                    })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let args = sbatch_args(path, sub.task, &after);
        let out = Command::new("sbatch")
            .args(&args)
            .output()
            .map_err(|e| GridError::Io {
                path: "sbatch".into(),
                message: format!("cannot run (is Slurm installed?): {e}"),
            })?;
        if !out.status.success() {
            return Err(GridError::Io {
                path: path.clone(),
                message: format!(
                    "sbatch failed ({}) for task {}: {}{}",
                    out.status,
                    sub.task,
                    String::from_utf8_lossy(&out.stderr).trim(),
                    if ids.is_empty() {
                        String::new()
                    } else {
                        format!("; jobs already submitted: {}", ids.join(", "))
                    }
                ),
            });
        }
        let text = String::from_utf8_lossy(&out.stdout);
        // `--parsable` prints `jobid` or `jobid;cluster`.
        let id = text.trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
            return Err(GridError::Io {
                path: path.clone(),
                message: format!("sbatch printed no job id: `{}`", text.trim()),
            });
        }
        id_of.insert(sub.job, ids.len());
        ids.push(id);
    }
    Ok(ids)
}
