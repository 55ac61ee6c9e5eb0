//! `train` end to end on smoke-size real runs: the run directory, bit-identical determinism,
//! skipping finished stages, a killed run that resumes to the uninterrupted result, and
//! one-line errors for bad inputs.

mod common;

use common::{csv_rows, deterministic_files, kill_after_rows, project_copy, temp_dir};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Instant;

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn smoke_data() -> &'static Path {
    common::smoke_cheetah_data()
}

fn train(home: Option<&Path>, data: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_train"));
    cmd.args([
        "--env",
        "cheetah-walk",
        "--profile",
        "smoke",
        "--threads",
        "2",
        "--data",
    ])
    .arg(data)
    .arg("--out")
    .arg(out)
    .arg("--per-task-dir")
    .arg(out.join("per-task"))
    .args(extra);
    if let Some(home) = home {
        cmd.env("COSTA_HOME", home);
    }
    // Files this test process writes while another test thread forks a child stay open (and
    // HDF5-locked) in that child for its life, so a reader must not wait for the lock.
    cmd.env("HDF5_USE_FILE_LOCKING", "FALSE");
    cmd
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("train runs")
}

/// The run's per-task models directory (`<run>/per-task/seed<S>-<key>/`).
fn per_task_dir(run: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(run.join("per-task"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

#[test]
fn smoke_train_writes_the_run_directory_and_skips_finished_stages() {
    let out = temp_dir("train-smoke").join("run");
    let clock = Instant::now();
    let first = run(&mut train(None, smoke_data(), &out, &["--seed", "3"]));
    let seconds = clock.elapsed().as_secs_f64();
    assert!(first.status.success(), "{}", text(&first.stderr));
    eprintln!("smoke train: {seconds:.1} s\n{}", text(&first.stdout));
    assert!(seconds < 60.0, "smoke train took {seconds:.1} s");
    // stderr is a pipe here, as in a batch job: plain progress lines, the last unit included.
    let progress = text(&first.stderr);
    for stage in ["per-task models: 2/2 ", "encoder: 2/2 ", "cpq: 2/2 "] {
        assert!(progress.contains(stage), "{stage}: {progress}");
    }
    assert!(progress.contains(" eta 0:00:00 dml "), "{progress}");
    let per_task = per_task_dir(&out);
    for name in [
        "per_task.json",
        "cost_model.progress.csv",
        "cvae.progress.csv",
        "models/task0.cost_model.safetensors",
        "models/task1.cvae.safetensors",
    ] {
        assert!(per_task.join(name).is_file(), "{name} missing");
    }
    for name in [
        "config.toml",
        "encoder.progress.csv",
        "encoder.safetensors",
        "cpq.progress.csv",
        "cpq.checkpoint.safetensors",
        "policy.latest.safetensors",
        "policy.best.safetensors",
        "eval.json",
    ] {
        assert!(out.join(name).is_file(), "{name} missing");
    }
    // The smoke profile: 2 encoder epochs, 2 CPQ epochs, 2 tasks x 2 cost-model epochs.
    assert_eq!(csv_rows(&out.join("encoder.progress.csv")), 2);
    assert_eq!(csv_rows(&out.join("cpq.progress.csv")), 2);
    assert_eq!(csv_rows(&per_task.join("cost_model.progress.csv")), 4);
    let config = std::fs::read_to_string(out.join("config.toml")).unwrap();
    let settings: costa::run::TrainSettings = toml::from_str(&config).unwrap();
    assert_eq!(settings.run.seed, 3);
    assert_eq!(settings.cpq.batch_size, 64);
    assert_eq!(settings.cpq.kl_threshold, 12.0, "CheetahWalk's d (Table 6)");
    assert_eq!(settings.encoder.alpha_cc, 0.1, "CheetahWalk's alpha_cc");
    let eval: costa::eval::EvalFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("eval.json")).unwrap()).unwrap();
    assert_eq!(eval.latest.epoch, 2);
    assert_eq!(eval.latest.tasks.len(), 2);
    for t in &eval.latest.tasks {
        assert_eq!(t.returns.len(), 2, "2 evaluation episodes");
        assert!((t.normalised_cost - t.cost / 10.0).abs() < 1e-12);
    }
    // What the report normalises with, and the final policy's OOD share per task.
    assert_eq!(eval.dataset_returns.len(), 2);
    assert!(
        eval.dataset_returns.iter().all(|r| r[0] < r[1]),
        "{:?}",
        eval.dataset_returns
    );
    assert_eq!(eval.policy_ood_shares.len(), 2);
    assert!(eval
        .policy_ood_shares
        .iter()
        .all(|s| (0.0..=1.0).contains(s)));

    // A second invocation finds every stage done and changes nothing.
    let before = deterministic_files(&out);
    let second = run(&mut train(None, smoke_data(), &out, &["--seed", "3"]));
    assert!(second.status.success(), "{}", text(&second.stderr));
    let report = text(&second.stdout);
    assert_eq!(
        report.matches("already done, skipped").count(),
        3,
        "{report}"
    );
    assert!(before == deterministic_files(&out));

    // The same directory with other settings is refused.
    let other = run(&mut train(None, smoke_data(), &out, &["--seed", "4"]));
    assert_eq!(other.status.code(), Some(1));
    let err = text(&other.stderr);
    assert!(
        err.contains("config.toml") && err.contains("other settings"),
        "{err}"
    );
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn one_seed_gives_bit_identical_runs_on_any_thread_count_and_another_seed_does_not() {
    let root = temp_dir("train-determinism");
    let (a, b, c, d) = (
        root.join("a"),
        root.join("b"),
        root.join("c"),
        root.join("d"),
    );
    // `train` passes --threads 2 first; a later --threads wins.
    for (dir, seed, threads) in [
        (&a, "7", "2"),
        (&b, "7", "2"),
        (&c, "8", "2"),
        (&d, "7", "1"),
    ] {
        let out = run(&mut train(
            None,
            smoke_data(),
            dir,
            &["--seed", seed, "--threads", threads],
        ));
        assert!(out.status.success(), "{}", text(&out.stderr));
    }
    let (fa, fb, fc, fd) = (
        deterministic_files(&a),
        deterministic_files(&b),
        deterministic_files(&c),
        deterministic_files(&d),
    );
    assert!(fa.len() >= 12, "{} files", fa.len());
    for ((name, x), (_, y)) in fa.iter().zip(&fb) {
        assert!(x == y, "{name} differs between two runs of seed 7");
    }
    assert_eq!(fa.len(), fd.len());
    for ((name, x), (_, y)) in fa.iter().zip(&fd) {
        assert!(x == y, "{name} differs between 2 threads and 1 thread");
    }
    let policy = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n == "policy.latest.safetensors")
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(policy(&fa), policy(&fc), "seed 8 trains another policy");
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn a_killed_run_resumes_to_the_uninterrupted_result() {
    let home = project_copy("train-home");
    let smoke = std::fs::read_to_string(home.join("assets/profiles/smoke.toml")).unwrap();
    let long = smoke.replace(
        "epochs = 2\nsteps_per_epoch = 5",
        "epochs = 10\nsteps_per_epoch = 20",
    );
    assert_ne!(smoke, long);
    std::fs::write(home.join("assets/profiles/smoke.toml"), long).unwrap();
    let root = temp_dir("train-kill");
    let (killed, whole) = (root.join("killed"), root.join("whole"));

    let csv = killed.join("cpq.progress.csv");
    kill_after_rows(&mut train(Some(&home), smoke_data(), &killed, &[]), &csv, 2);
    let done_before = csv_rows(&csv);
    assert!(done_before < 10, "killed after {done_before} epochs");

    let resumed = run(&mut train(Some(&home), smoke_data(), &killed, &[]));
    assert!(resumed.status.success(), "{}", text(&resumed.stderr));
    let report = text(&resumed.stdout);
    assert_eq!(
        report.matches("already done, skipped").count(),
        2,
        "{report}"
    );
    let uninterrupted = run(&mut train(Some(&home), smoke_data(), &whole, &[]));
    assert!(
        uninterrupted.status.success(),
        "{}",
        text(&uninterrupted.stderr)
    );

    common::assert_same_files(&killed, &whole, "resumed and uninterrupted runs differ");
    // Every epoch once, with the same learning figures (the timing column aside).
    let strip = |p: &Path| -> Vec<String> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| {
                l.split(',')
                    .enumerate()
                    .filter(|(i, _)| *i != 2)
                    .map(|(_, f)| f)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect()
    };
    let (a, b) = (strip(&csv), strip(&whole.join("cpq.progress.csv")));
    assert_eq!(a.len(), 11);
    assert_eq!(a, b);
}

#[test]
fn bad_inputs_give_one_line_errors() {
    let one_line = |out: &Output, needles: &[&str]| {
        let err = text(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(!err.contains("panicked"), "{err}");
        for n in needles {
            assert!(err.contains(n), "`{n}` not in: {err}");
        }
    };
    let root = temp_dir("train-bad");

    // A missing task file.
    let partial = root.join("partial");
    std::fs::create_dir_all(&partial).unwrap();
    std::fs::copy(smoke_data().join("task0.hdf5"), partial.join("task0.hdf5")).unwrap();
    let out = run(&mut train(None, &partial, &root.join("r1"), &[]));
    one_line(&out, &["task1.hdf5", "missing dataset of task 1"]);

    // Dataset dims that do not match the env: an AntDir-sized file in a CheetahWalk dir.
    let wrong = root.join("wrong");
    std::fs::create_dir_all(&wrong).unwrap();
    std::fs::copy(smoke_data().join("task0.hdf5"), wrong.join("task0.hdf5")).unwrap();
    let mut t = costa::data::Transitions::new(29, 8);
    for i in 0..4 {
        t.push(&[0.0; 29], &[0.0; 8], 1.0, 0.0, &[0.0; 29], false, i == 3);
    }
    let info = costa::data::DatasetInfo {
        obs_dim: 29,
        act_dim: 8,
        ..Default::default()
    };
    costa::data::write(&wrong.join("task1.hdf5"), &t, &info).unwrap();
    let out = run(&mut train(None, &wrong, &root.join("r2"), &[]));
    one_line(&out, &["task1.hdf5", "29", "21"]);

    // A config value out of range, named with its file and key.
    let home = project_copy("train-bad-home");
    let profile = home.join("assets/profiles/smoke.toml");
    let text_in = std::fs::read_to_string(&profile).unwrap();
    std::fs::write(
        &profile,
        text_in.replace("batch_size = 64", "batch_size = 0"),
    )
    .unwrap();
    let out = run(&mut train(Some(&home), smoke_data(), &root.join("r3"), &[]));
    one_line(&out, &["smoke.toml", "cpq.batch_size", ">= 1"]);

    // An unknown key in a profile.
    std::fs::write(
        &profile,
        text_in.replace("batch_size = 64", "batch_sise = 64"),
    )
    .unwrap();
    let out = run(&mut train(Some(&home), smoke_data(), &root.join("r4"), &[]));
    one_line(&out, &["smoke.toml", "cpq.batch_sise", "unknown key"]);

    // An unknown env is a usage error (exit 2).
    let out = run(Command::new(env!("CARGO_BIN_EXE_train")).args(["--env", "nope"]));
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("valid envs"));
}

#[test]
fn a_task_without_costly_validation_transitions_is_written_as_undefined_and_read_back() {
    // CheetahWalk-shaped data in which task 1 never pays a cost: its cost model's accuracy on
    // costly validation transitions is undefined (it was written as `null` and never read back).
    let root = temp_dir("train-undefined");
    let data = root.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let (o, a) = (21, 6);
    for task in 0..2u64 {
        let mut t = costa::data::Transitions::new(o, a);
        let mut rng = costa::rng::derived_rng(task, 9, 0);
        for i in 0..600 {
            use rand::Rng;
            let s: Vec<f32> = (0..o).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let u: Vec<f32> = (0..a).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let cost = if task == 0 && i % 5 == 0 { 1.0 } else { 0.0 };
            t.push(&s, &u, 1.0, cost, &s, false, i % 300 == 299);
        }
        let info = costa::data::DatasetInfo {
            env: "cheetah-walk".into(),
            task: task as usize,
            obs_dim: o,
            act_dim: a,
            ..Default::default()
        };
        costa::data::write(&data.join(format!("task{task}.hdf5")), &t, &info).unwrap();
    }
    let out = root.join("run");
    for attempt in ["first", "second"] {
        let result = run(&mut train(None, &data, &out, &[]));
        assert!(
            result.status.success(),
            "{attempt}: {}",
            text(&result.stderr)
        );
        let stdout = text(&result.stdout);
        let task1 = stdout
            .lines()
            .find(|l| l.contains("task 1: cost model"))
            .unwrap();
        assert!(
            task1.contains("accuracy costly undefined (0 validation transitions) safe 0."),
            "{stdout}"
        );
    }
    let figures: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(per_task_dir(&out).join("per_task.json")).unwrap(),
    )
    .unwrap();
    let task1 = &figures[1];
    assert!(task1.get("costly_accuracy").is_none(), "{task1}");
    assert_eq!(task1["costly_validation"], 0);
    assert!(task1["safe_validation"].as_u64().unwrap() > 0);
    assert!(task1["safe_accuracy"].as_f64().is_some());
    assert!(figures[0]["costly_accuracy"].as_f64().is_some());
}

#[test]
fn a_resumed_curve_keeps_the_rows_up_to_its_checkpoint_epoch() {
    use costa::progress::rows_through_epoch;
    let csv = "epoch,loss\n1,0.5\n2,0.4\n3,0.3\nnot a row\n10,0.1\n";
    assert_eq!(rows_through_epoch(csv, 2), "1,0.5\n2,0.4\n");
    // Epoch 10 is not a prefix match of epoch 1, and the header is never a row.
    assert_eq!(rows_through_epoch(csv, 9), "1,0.5\n2,0.4\n3,0.3\n");
    assert_eq!(rows_through_epoch(csv, 0), "");
    assert_eq!(rows_through_epoch("", 5), "");
}

#[test]
fn more_threads_than_the_updates_shards_are_named_once_and_more_shards_use_them() {
    let root = temp_dir("train-idle-threads");
    let notices = |dir: &Path, extra: &[&str]| -> Vec<String> {
        let out = run(&mut train(None, smoke_data(), dir, extra));
        let stderr = text(&out.stderr);
        assert!(out.status.success(), "{stderr}");
        stderr
            .lines()
            .filter(|l| l.starts_with("notice: CPQ"))
            .map(str::to_string)
            .collect()
    };
    let three = root.join("three-threads");
    assert_eq!(
        notices(&three, &["--threads", "3"]),
        [
            "notice: CPQ's updates use 2 of the 3 threads (cpq.shards = 2); --set cpq.shards=3 \
          uses them all, and changes the results by rounding"
        ]
    );
    // A finished run trains no CPQ again, so it has nothing to say.
    assert!(notices(&three, &["--threads", "3"]).is_empty());
    let matched = root.join("three-shards");
    assert!(notices(&matched, &["--threads", "3", "--set", "cpq.shards=3"]).is_empty());
    // As many threads as shards (the train helper's own 2): nothing either.
    assert!(notices(&root.join("two"), &[]).is_empty());
}
