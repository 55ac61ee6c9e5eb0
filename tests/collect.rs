//! `collect` end to end on small real runs: the dataset, `collect info`, skipping a finished
//! task, and an interrupted collection that resumes to exactly the uninterrupted result.

mod common;

use common::{project_copy, temp_dir};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

/// A project root with the real assets and models plus a longer smoke profile.
fn home_with_long_smoke() -> PathBuf {
    let home = project_copy("home");
    let smoke = std::fs::read_to_string(home.join("assets/profiles/smoke.toml")).unwrap();
    let long = smoke.replace(
        "schedule = \"600:3000:600\"",
        "schedule = \"600:12600:600\"",
    );
    assert_ne!(smoke, long);
    std::fs::write(home.join("assets/profiles/smoke-long.toml"), long).unwrap();
    home
}

fn collect(home: Option<&Path>, args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_collect"));
    cmd.args(args);
    if let Some(home) = home {
        cmd.env("COSTA_HOME", home);
    }
    cmd
}

fn arg_refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("collect runs")
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

#[test]
fn smoke_collection_writes_a_valid_dataset_and_skips_when_done() {
    let out = temp_dir("smoke");
    let dir = out.to_str().unwrap();
    let args = [
        "--env",
        "cheetah-walk",
        "--task",
        "0",
        "--profile",
        "smoke",
        "--seed",
        "3",
        "--out",
        dir,
    ];
    let first = run(&mut collect(None, &args));
    assert!(first.status.success(), "{}", text(&first.stderr));
    // Headless (stderr is a pipe): a plain line for the first and the last epoch.
    let progress = text(&first.stderr);
    assert!(progress.contains("cheetah-walk task 0: 1/4 "), "{progress}");
    assert!(progress.contains("cheetah-walk task 0: 4/4 "), "{progress}");
    assert!(progress.contains("| return "), "{progress}");
    assert!(
        text(&first.stdout).contains("8 trajectories (2400 transitions)"),
        "{}",
        text(&first.stdout)
    );
    let file = out.join("task0.hdf5");
    let info = run(&mut collect(None, &["info", file.to_str().unwrap()]));
    assert!(info.status.success(), "{}", text(&info.stdout));
    let report = text(&info.stdout);
    for line in [
        "trajectories: 8",
        "transitions: 2400",
        "dims: observation 21, action 6",
        "valid: yes",
        "env cheetah-walk task 0 budget 10",
    ] {
        assert!(report.contains(line), "`{line}` in:\n{report}");
    }
    let curve = std::fs::read_to_string(out.join("task0.progress.csv")).unwrap();
    assert_eq!(
        curve.lines().count(),
        1 + 4,
        "a header and one row per epoch:\n{curve}"
    );
    let again = run(&mut collect(None, &args));
    assert!(again.status.success());
    assert!(
        text(&again.stdout).contains("already complete"),
        "{}",
        text(&again.stdout)
    );
}

fn data_rows(csv: &Path) -> usize {
    std::fs::read_to_string(csv)
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

#[test]
fn a_killed_collection_keeps_its_trajectories_and_resumes_to_the_same_result() {
    let home = home_with_long_smoke();
    let (killed, whole) = (temp_dir("killed"), temp_dir("whole"));
    let args = |dir: &Path| -> Vec<String> {
        [
            "--env",
            "cheetah-walk",
            "--task",
            "1",
            "--profile",
            "smoke-long",
            "--seed",
            "5",
            "--threads",
            "2",
            "--out",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain([dir.to_str().unwrap().to_string()])
        .collect()
    };

    let killed_args = args(&killed);
    let mut child = collect(Some(&home), &arg_refs(&killed_args))
        .spawn()
        .unwrap();
    let csv = killed.join("task1.progress.csv");
    let start = Instant::now();
    while data_rows(&csv) < 4 {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "collection did not progress"
        );
        if child.try_wait().unwrap().is_some() {
            panic!("the collection finished before it could be interrupted");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    // What is on disk is readable and holds whole trajectories only; `info` calls it
    // unfinished, and nothing else.
    let file = killed.join("task1.hdf5");
    let info = run(&mut collect(Some(&home), &["info", file.to_str().unwrap()]));
    let report = text(&info.stdout);
    assert_eq!(info.status.code(), Some(1), "{report}");
    assert!(
        report.contains("problem: an unfinished collection"),
        "{report}"
    );
    assert_eq!(report.matches("problem:").count(), 1, "{report}");
    let (partial, _) = costa::data::read(&file).unwrap();
    assert!(
        partial.len() >= 4 * 600 && partial.len() % 300 == 0,
        "{} transitions",
        partial.len()
    );
    assert!(partial.problems().is_empty());

    // Without --resume the unfinished run is not silently restarted or extended.
    let refused = run(&mut collect(Some(&home), &arg_refs(&killed_args)));
    assert_eq!(refused.status.code(), Some(1));
    assert!(
        text(&refused.stderr).contains("--resume"),
        "{}",
        text(&refused.stderr)
    );

    let mut resume_args = killed_args.clone();
    resume_args.push("--resume".into());
    let resumed = run(&mut collect(Some(&home), &arg_refs(&resume_args)));
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    let uninterrupted = run(&mut collect(Some(&home), &arg_refs(&args(&whole))));
    assert!(
        uninterrupted.status.success(),
        "{}",
        text(&uninterrupted.stderr)
    );

    let (a, _) = costa::data::read(&file).unwrap();
    let (b, _) = costa::data::read(&whole.join("task1.hdf5")).unwrap();
    assert_eq!(
        a.trajectories().len(),
        20 * 2,
        "20 checkpoints x 2 trajectories"
    );
    assert!(a == b, "resumed and uninterrupted datasets differ");
    let curve_a = std::fs::read_to_string(csv).unwrap();
    let curve_b = std::fs::read_to_string(whole.join("task1.progress.csv")).unwrap();
    let strip = |c: &str| -> Vec<String> {
        // Timing columns differ between runs; the learning columns must not.
        c.lines()
            .map(|l| l.split(',').take(12).collect::<Vec<_>>().join(","))
            .collect()
    };
    assert_eq!(strip(&curve_a), strip(&curve_b));
}

#[test]
fn bad_choices_are_named() {
    let out = temp_dir("bad");
    let dir = out.to_str().unwrap();
    let r = run(&mut collect(
        None,
        &["--env", "cheetah-walk", "--profile", "nope", "--out", dir],
    ));
    assert_eq!(r.status.code(), Some(1));
    let err = text(&r.stderr);
    assert!(
        err.contains("unknown profile `nope`") && err.contains("smoke") && err.contains("paper"),
        "{err}"
    );
    let r = run(&mut collect(
        None,
        &["--env", "cheetah-walk", "--task", "7", "--out", dir],
    ));
    assert_eq!(r.status.code(), Some(2));
    assert!(text(&r.stderr).contains("valid tasks: 0-1"));
    let r = run(&mut collect(None, &["info", "/nonexistent.hdf5"]));
    assert_eq!(r.status.code(), Some(1));
    assert_eq!(
        text(&r.stderr).trim(),
        "error: /nonexistent.hdf5: no such file"
    );
}

#[test]
fn the_paper_schedule_follows_the_authors_collector() {
    // SPEC section 4: saved after CPO epochs 1010, 1020, ..., 4990 (2990 for AntCircle), 10
    // trajectories each; CheetahWalk after every one of its 99 epochs, 5 each.
    for (env, line) in [
        (
            "ant-dir",
            "per task: 399 checkpoints x 10 trajectories = 3990 trajectories",
        ),
        (
            "ant-goal",
            "per task: 399 checkpoints x 10 trajectories = 3990 trajectories",
        ),
        (
            "ant-walk",
            "per task: 399 checkpoints x 10 trajectories = 3990 trajectories",
        ),
        (
            "cheetah-vel",
            "per task: 399 checkpoints x 10 trajectories = 3990 trajectories",
        ),
        (
            "ant-circle",
            "per task: 199 checkpoints x 10 trajectories = 1990 trajectories",
        ),
        (
            "cheetah-walk",
            "per task: 99 checkpoints x 5 trajectories = 495 trajectories",
        ),
    ] {
        let out = run(&mut collect(
            None,
            &["plan", "--env", env, "--profile", "paper"],
        ));
        let report = text(&out.stdout);
        assert!(
            out.status.success() && report.contains(line),
            "{env}: {report}"
        );
        if env != "cheetah-walk" {
            assert!(
                report.contains("checkpoints after epochs 1010, 1020, ..."),
                "{report}"
            );
        }
    }
}
