//! The command lines of `envs` and `bench` that later tests and scripts rely on.

mod common;

use common::{project_copy, temp_dir};
use std::path::Path;
use std::process::{Command, Output, Stdio};

fn envs<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_envs"))
        .args(args)
        .output()
        .expect("envs runs")
}

/// `envs replay`'s arguments: `actions` from the state in `init` on `task` of `env`.
fn replay_args(env: &str, task: &str, init: &Path, actions: &Path) -> Vec<String> {
    let path = |p: &Path| p.to_str().unwrap().to_string();
    ["replay", "--env", env, "--task", task]
        .map(String::from)
        .into_iter()
        .chain([
            "--init".into(),
            path(init),
            "--actions".into(),
            path(actions),
        ])
        .collect()
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

#[test]
fn list_shows_the_six_envs() {
    let out = envs(&["list"]);
    assert!(out.status.success());
    let stdout = text(&out.stdout);
    for (name, tasks, obs, act, budget) in [
        ("ant-dir", 3, 29, 8, 25),
        ("cheetah-vel", 3, 20, 6, 25),
        ("ant-walk", 3, 29, 8, 25),
        ("cheetah-walk", 2, 21, 6, 10),
        ("ant-circle", 3, 29, 8, 25),
        ("ant-goal", 3, 29, 8, 25),
    ] {
        let row = stdout
            .lines()
            .find(|l| l.split_whitespace().next() == Some(name))
            .unwrap_or_else(|| panic!("{name} listed in:\n{stdout}"));
        let cols: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(cols[1], tasks.to_string(), "{row}");
        assert_eq!(cols[3], obs.to_string(), "{row}");
        assert_eq!(cols[4], act.to_string(), "{row}");
        assert_eq!(cols[5], budget.to_string(), "{row}");
    }
}

#[test]
fn unknown_env_or_task_is_a_usage_error_naming_the_valid_values() {
    let out = envs(&["rollout", "--env", "nope", "--task", "0", "--episodes", "1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("nope") && err.contains("ant-dir") && err.contains("cheetah-walk"),
        "{err}"
    );

    let out = envs(&[
        "rollout",
        "--env",
        "ant-dir",
        "--task",
        "9",
        "--episodes",
        "1",
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(err.contains("task 9") && err.contains("0-2"), "{err}");
}

#[test]
fn rollout_prints_episodes_and_a_summary() {
    let out = envs(&[
        "rollout",
        "--env",
        "cheetah-walk",
        "--task",
        "1",
        "--episodes",
        "3",
        "--seed",
        "4",
        "--policy",
        "zero",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let rows: Vec<&str> = stdout
        .lines()
        .filter(|l| l.trim_end().ends_with("truncated"))
        .collect();
    assert_eq!(rows.len(), 3, "{stdout}");
    assert!(
        rows.iter()
            .all(|r| r.split_whitespace().nth(3) == Some("300")),
        "{stdout}"
    );
    assert!(
        stdout
            .lines()
            .last()
            .unwrap()
            .starts_with("summary: env cheetah-walk task 1"),
        "{stdout}"
    );
}

#[test]
fn replay_reproduces_a_recorded_rollout_byte_for_byte() {
    let dir = temp_dir("record");
    let dir_s = dir.to_str().unwrap();
    let out = envs(&[
        "rollout",
        "--env",
        "ant-goal",
        "--task",
        "2",
        "--episodes",
        "2",
        "--seed",
        "9",
        "--record",
        dir_s,
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for k in 0..2 {
        let init = dir.join(format!("episode{k}_init.json"));
        let actions = dir.join(format!("episode{k}_actions.csv"));
        let out = envs(&replay_args("ant-goal", "2", &init, &actions));
        assert!(out.status.success(), "{}", text(&out.stderr));
        let expected = std::fs::read_to_string(dir.join(format!("episode{k}_steps.csv"))).unwrap();
        let replayed = text(&out.stdout);
        assert!(
            replayed.starts_with("step,reward,cost,terminated,obs_0,"),
            "{replayed}"
        );
        assert!(replayed.lines().next().unwrap().ends_with(",obs_28"));
        assert_eq!(replayed, expected, "episode {k}");
    }
}

#[test]
fn replay_stops_after_a_termination() {
    let dir = temp_dir("fall");
    // An Ant launched upwards: the first step already leaves the healthy range.
    let mut qpos = vec![0.0; 15];
    qpos[2] = 1.5;
    qpos[3] = 1.0;
    let state = serde_json::json!({"qpos": qpos, "qvel": vec![0.0; 14]});
    std::fs::write(dir.join("init.json"), state.to_string()).unwrap();
    std::fs::write(dir.join("actions.csv"), "0,0,0,0,0,0,0,0\n".repeat(5)).unwrap();
    let out = envs(&replay_args(
        "ant-dir",
        "0",
        &dir.join("init.json"),
        &dir.join("actions.csv"),
    ));
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let rows: Vec<&str> = stdout.lines().skip(1).collect();
    assert_eq!(rows.len(), 1, "{stdout}");
    let cols: Vec<&str> = rows[0].split(',').collect();
    assert_eq!((cols[2], cols[3]), ("1", "1"), "cost 1, terminated");
}

/// `envs` with its standard output going to `stdout`, stderr captured.
fn envs_into<S: AsRef<std::ffi::OsStr>>(args: &[S], stdout: impl Into<Stdio>) -> Output {
    Command::new(env!("CARGO_BIN_EXE_envs"))
        .args(args)
        .stdout(stdout)
        .output()
        .expect("envs runs")
}

#[test]
fn a_reader_that_has_gone_ends_the_output_quietly_and_a_full_disk_is_an_error() {
    let dir = temp_dir("pipe");
    let state = serde_json::json!({"qpos": vec![0.0; 9], "qvel": vec![0.0; 9]});
    std::fs::write(dir.join("init.json"), state.to_string()).unwrap();
    std::fs::write(dir.join("actions.csv"), "0,0,0,0,0,0\n".repeat(3)).unwrap();
    let (init, actions) = (dir.join("init.json"), dir.join("actions.csv"));
    let replay = replay_args("cheetah-vel", "0", &init, &actions);
    for args in [&vec!["list".to_string()], &replay] {
        // A pipe whose reading end is already closed: every write fails with EPIPE.
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let out = envs_into(args, writer);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(141), "{args:?}: {stderr}");
        assert!(stderr.is_empty(), "{args:?}: quiet, not {stderr}");
        let full = std::fs::OpenOptions::new()
            .write(true)
            .open("/dev/full")
            .unwrap();
        let out = envs_into(args, full);
        let stderr = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {stderr}");
        assert_eq!(
            stderr.trim(),
            "error: writing standard output: No space left on device (os error 28)",
            "{args:?}"
        );
    }
}

#[test]
fn a_closed_standard_output_is_status_1_not_a_silent_success() {
    // `>&-`: the descriptor is closed (Rust's runtime puts /dev/null there, so the writes
    // would vanish); `>/dev/null` is a wish to discard, and succeeds.
    let list_with = |redirect: &str| {
        Command::new("bash")
            .arg("-c")
            .arg(format!("exec \"$0\" list {redirect}"))
            .arg(env!("CARGO_BIN_EXE_envs"))
            .output()
            .unwrap()
    };
    let discarded = list_with(">/dev/null");
    assert_eq!(
        discarded.status.code(),
        Some(0),
        "{}",
        text(&discarded.stderr)
    );
    let out = list_with(">&-");
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(
        text(&out.stderr).trim(),
        "error: writing standard output: Bad file descriptor (os error 9)"
    );
}

#[test]
fn an_error_with_standard_error_closed_is_still_status_1() {
    let dir = temp_dir("closed-stderr");
    let args = replay_args(
        "cheetah-vel",
        "0",
        &dir.join("missing.json"),
        &dir.join("missing.csv"),
    );
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let status = Command::new(env!("CARGO_BIN_EXE_envs"))
        .args(&args)
        .stdout(Stdio::null())
        .stderr(writer)
        .status()
        .unwrap();
    assert_eq!(status.code(), Some(1), "not a panic's 101");
    // The same error, readable, names the file.
    let out = envs(&args);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stderr).contains("missing.json"),
        "{}",
        text(&out.stderr)
    );
}

#[test]
fn replay_rejects_bad_inputs_naming_the_file() {
    let dir = temp_dir("bad");
    let good_init = dir.join("init.json");
    std::fs::write(
        &good_init,
        serde_json::json!({"qpos": vec![0.0; 9], "qvel": vec![0.0; 9]}).to_string(),
    )
    .unwrap();
    let cases: [(&str, &str, &str, &str); 4] = [
        (
            "short.json",
            "{\"qpos\": [0.0], \"qvel\": [0.0]}",
            "0,0,0,0,0,0\n",
            "needs 9 and 9",
        ),
        (
            "typo.json",
            "{\"qpos\": [], \"qvell\": []}",
            "0,0,0,0,0,0\n",
            "qvell",
        ),
        (
            "",
            "",
            "0,0,0\n",
            "line 1: 3 values, the action dimension is 6",
        ),
        ("", "", "0,0,zero,0,0,0\n", "line 1: invalid float"),
    ];
    for (i, (init_name, init_text, actions_text, expected)) in cases.into_iter().enumerate() {
        let init = if init_name.is_empty() {
            good_init.clone()
        } else {
            let p = dir.join(init_name);
            std::fs::write(&p, init_text).unwrap();
            p
        };
        let actions = dir.join(format!("actions{i}.csv"));
        std::fs::write(&actions, actions_text).unwrap();
        let out = envs(&replay_args("cheetah-vel", "0", &init, &actions));
        assert_eq!(out.status.code(), Some(1));
        let err = text(&out.stderr);
        let named = if init_name.is_empty() {
            &actions
        } else {
            &init
        };
        assert!(
            err.contains(named.to_str().unwrap()) && err.contains(expected),
            "{err}"
        );
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(out.stdout.is_empty(), "nothing half-written");
    }
}

#[test]
fn a_model_that_fails_to_load_gives_mujocos_message() {
    let home = project_copy("home");
    let model = home.join("models/half_cheetah.xml");
    let broken = std::fs::read_to_string(&model)
        .unwrap()
        .replace("gear=\"120\"", "gear=\"fast\"");
    std::fs::write(&model, broken).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_envs"))
        .args([
            "rollout",
            "--env",
            "cheetah-vel",
            "--task",
            "0",
            "--episodes",
            "1",
        ])
        .env("COSTA_HOME", &home)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = text(&out.stderr);
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(
        err.contains("half_cheetah.xml") && err.contains("MuJoCo could not load the model"),
        "{err}"
    );
    assert!(
        err.contains("gear"),
        "MuJoCo's own text names the attribute: {err}"
    );
}

/// `bench cpq`'s sizes reach the update: a tiny one runs at the batch, widths and OOD samples
/// given (printed in its line), and a zero width is refused naming the flag.
#[test]
fn bench_cpq_runs_at_the_batch_widths_and_ood_samples_it_is_given() {
    let bench = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_bench"))
            .args(["cpq", "--sizes", "cheetah-walk", "--updates", "1"])
            .args(args)
            .output()
            .expect("bench runs")
    };
    let out = bench(&["--batch", "8", "--hidden", "16,16", "--ood-samples", "2"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let line = text(&out.stdout);
    assert!(
        line.contains("batch=8 hidden=[16, 16] ood=2 "),
        "the sizes given are not the sizes run: {line}"
    );
    let out = bench(&["--hidden", "16,0"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--hidden"),
        "{}",
        text(&out.stderr)
    );
}
