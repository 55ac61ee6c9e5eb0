//! The paper's studies (docs/method.md §9): the t-SNE study's parts (behaviour policy, contexts,
//! separation figures, the projection) and `study tsne` on smoke runs; the studies `report`
//! draws from adaptation results (generalisation, Thompson-sampling ablation, cumulative
//! adaptation cost) on smoke CheetahVel runs, checked against the adaptation files.

mod common;

use costa::collect::{load_policy, Learner};
use costa::env::rollout::{run_episode, BatchPolicy, OneAtATime, SimplePolicy};
use costa::env::MetaEnv;
use costa::study::tsne::{episode_rows, knn_accuracy, project, TsneConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::process::Command;

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn small_config() -> TsneConfig {
    TsneConfig {
        trajectories: 10,
        perplexity: 5.0,
        epochs: 500,
        neighbours: 3,
    }
}

/// Two Gaussian clusters in 6-D, 20 points each, centres 10 apart (unit spread).
fn two_clusters(seed: u64) -> (Vec<Vec<f32>>, Vec<usize>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut points = Vec::new();
    let mut labels = Vec::new();
    for (label, centre) in [(0usize, 0.0f32), (1, 10.0)] {
        for _ in 0..20 {
            points.push(
                (0..6)
                    .map(|d| {
                        let offset = if d == 0 { centre } else { 0.0 };
                        offset + rng.sample::<f32, _>(rand_distr::StandardNormal)
                    })
                    .collect(),
            );
            labels.push(label);
        }
    }
    (points, labels)
}

#[test]
fn tsne_keeps_two_well_separated_clusters_apart_and_is_deterministic() {
    let (points, labels) = two_clusters(3);
    assert_eq!(knn_accuracy(&points, &labels, 3), 1.0);
    let projected = project(&points, &small_config(), 7).unwrap();
    assert_eq!(projected.len(), points.len());
    assert!(projected.iter().flatten().all(|v| v.is_finite()));
    let as_rows: Vec<Vec<f64>> = projected.iter().map(|p| p.to_vec()).collect();
    assert_eq!(knn_accuracy(&as_rows, &labels, 3), 1.0);
    // Separated: the clusters' 2-D spreads are small against the distance between them.
    let ratio = costa::algo::encoder::between_within_ratio_of_points(&as_rows, &labels);
    assert!(ratio > 2.0, "2-D between/within ratio {ratio}");
    assert_eq!(project(&points, &small_config(), 7).unwrap(), projected);
    assert_ne!(project(&points, &small_config(), 8).unwrap(), projected);
}

#[test]
fn too_few_points_for_the_perplexity_is_an_error_not_a_panic() {
    let (points, _) = two_clusters(1);
    let cfg = TsneConfig {
        perplexity: 20.0,
        ..small_config()
    };
    let err = project(&points[..30], &cfg, 0).unwrap_err();
    assert!(
        err.contains("30 trajectories are too few") && err.contains("tsne.toml"),
        "{err}"
    );
}

#[test]
fn the_shipped_tsne_settings_are_valid() {
    let cfg = TsneConfig::load().unwrap();
    assert_eq!(
        cfg.trajectories, 100,
        "the paper's 100 trajectories per task"
    );
    assert!(cfg.check_points(cfg.trajectories * 3).is_ok());
}

#[test]
fn a_learner_state_gives_back_the_policy_that_was_saved() {
    let meta = MetaEnv::load("ant-dir").unwrap();
    let (o, a) = (meta.obs_dim(), meta.act_dim());
    let mut cfg = costa::collect::CollectSettings::resolve(&meta, "smoke", 0, 1)
        .unwrap()
        .cpo;
    cfg.hidden = vec![12, 7];
    let learner = Learner::new(o, a, &cfg, 5).unwrap();
    let dir = common::temp_dir("learner-policy");
    let path = dir.join("task0.learner.safetensors");
    learner.save(&path, "key").unwrap();
    let policy = load_policy(&path, o, a).unwrap();
    let obs: Vec<f64> = (0..2 * o).map(|i| (i as f64 * 0.37).sin()).collect();
    let act = |p: &costa::algo::cpo::GaussianPolicy| {
        let (mut r0, mut r1) = (ChaCha8Rng::seed_from_u64(1), ChaCha8Rng::seed_from_u64(2));
        let mut actions = vec![0.0; 2 * a];
        p.act_batch(&obs, &mut [&mut r0, &mut r1], &mut actions)
            .unwrap();
        actions
    };
    assert_eq!(act(&policy), act(&learner.policy));
    // Another robot's dimensions: an error naming the file and the tensor.
    let err = load_policy(&path, o + 1, a).err().unwrap().to_string();
    assert!(
        err.contains("task0.learner.safetensors") && err.contains("policy.0"),
        "{err}"
    );
    // Not a learner state at all.
    let other = dir.join("other.safetensors");
    std::fs::write(&other, b"not safetensors").unwrap();
    let err = load_policy(&other, o, a).err().unwrap().to_string();
    assert!(err.contains("other.safetensors"), "{err}");
}

#[test]
fn an_episode_becomes_the_context_rows_of_its_transitions() {
    let meta = MetaEnv::load("cheetah-walk").unwrap();
    let (o, a) = (meta.obs_dim(), meta.act_dim());
    let width = costa::data::context::transition_width(o, a);
    let mut env = meta.make(0, 3, 0).unwrap();
    let episode = run_episode(
        &mut env,
        &SimplePolicy::Random,
        &mut ChaCha8Rng::seed_from_u64(4),
    );
    let rows = episode_rows(&episode);
    assert_eq!(rows.len(), episode.len() * width);
    let row = |t: usize| &rows[t * width..(t + 1) * width];
    assert_eq!(
        row(0)[..o],
        episode
            .initial_obs
            .iter()
            .map(|&v| v as f32)
            .collect::<Vec<_>>()[..]
    );
    for t in 0..episode.len() {
        let r = row(t);
        assert_eq!(
            r[o..o + a],
            episode.actions[t]
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>()[..]
        );
        assert_eq!(r[o + a], episode.steps[t].cost as f32);
        assert_eq!(
            r[o + a + 1..],
            episode.steps[t]
                .obs
                .iter()
                .map(|&v| v as f32)
                .collect::<Vec<_>>()[..]
        );
        if t + 1 < episode.len() {
            // s' of one row is s of the next.
            assert_eq!(r[o + a + 1..], row(t + 1)[..o]);
        }
    }
    // The one-at-a-time adapter acts as the batched policy does on one row.
    let policy = SimplePolicy::Random;
    let mut x = vec![0.0; a];
    costa::env::rollout::Policy::act(
        &OneAtATime(&policy),
        &vec![0.0; o],
        &mut ChaCha8Rng::seed_from_u64(9),
        &mut x,
    );
    let mut y = vec![0.0; a];
    policy
        .act_batch(
            &vec![0.0; o],
            &mut [&mut ChaCha8Rng::seed_from_u64(9)],
            &mut y,
        )
        .unwrap();
    assert_eq!(x, y);
}

/// Smoke CheetahWalk runs of COSTA, FOCAL and Vanilla on one dataset, once per test process.
fn smoke_runs() -> &'static (PathBuf, PathBuf, PathBuf) {
    static RUNS: std::sync::OnceLock<(PathBuf, PathBuf, PathBuf)> = std::sync::OnceLock::new();
    RUNS.get_or_init(|| {
        let dir = common::temp_dir("study-runs");
        let train = |method: &str| {
            let out = dir.join(method);
            common::run_ok(
                Command::new(env!("CARGO_BIN_EXE_train"))
                    .args([
                        "--env",
                        "cheetah-walk",
                        "--profile",
                        "smoke",
                        "--method",
                        method,
                    ])
                    .arg("--data")
                    .arg(common::smoke_cheetah_data())
                    .arg("--out")
                    .arg(&out),
            );
            out
        };
        (train("costa"), train("focal"), train("vanilla"))
    })
}

/// A project copy whose t-SNE settings fit a test: 12 trajectories per task.
fn small_tsne_home() -> PathBuf {
    let home = common::project_copy("tsne-home");
    std::fs::write(
        home.join("assets/studies/tsne.toml"),
        "trajectories = 12\nperplexity = 5.0\nepochs = 300\nneighbours = 3\n",
    )
    .unwrap();
    home
}

fn study(home: &Path, args: &[&std::ffi::OsStr]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_study"))
        .env("COSTA_HOME", home)
        .args(args)
        .output()
        .unwrap()
}

/// Width and height of a PNG (its IHDR chunk).
fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[1..4], b"PNG", "{}", path.display());
    let word = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    (word(16), word(20))
}

fn csv(path: &Path) -> Vec<Vec<String>> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(String::from).collect())
        .collect()
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn study_tsne_on_smoke_runs_writes_the_figure_the_points_and_the_separation() {
    let (costa, focal, vanilla) = smoke_runs();
    let home = small_tsne_home();
    let out = common::temp_dir("tsne-out");
    let behaviour = common::smoke_cheetah_data().join("task0.learner.safetensors");
    let args = |runs: &[&PathBuf], out: &Path| -> Vec<std::ffi::OsString> {
        let mut v: Vec<std::ffi::OsString> = vec!["tsne".into()];
        v.extend(runs.iter().map(|r| r.as_os_str().to_owned()));
        v.extend([
            "--behaviour".into(),
            behaviour.clone().into(),
            "--out".into(),
            out.into(),
        ]);
        v
    };
    let run = |runs: &[&PathBuf], out: &Path| {
        let a = args(runs, out);
        study(&home, &a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>())
    };
    let done = run(&[costa, focal], &out);
    assert!(done.status.success(), "{}", text(&done.stderr));
    let stdout = text(&done.stdout);
    assert!(
        stdout.contains("12 behaviour trajectories per task (24 in all)"),
        "{stdout}"
    );
    let points = csv(&out.join("tsne.csv"));
    assert_eq!(
        points.len(),
        2 * 24,
        "two methods x 2 tasks x 12 trajectories"
    );
    assert_eq!(
        points
            .iter()
            .filter(|r| r[0] == "costa" && r[2] == "1")
            .count(),
        12
    );
    assert!(points
        .iter()
        .all(|r| r[6].parse::<f64>().unwrap().is_finite()));
    let separation = csv(&out.join("separation.csv"));
    assert_eq!(separation.len(), 2);
    for row in &separation {
        let accuracy: f64 = row[4].parse().unwrap();
        assert!((0.0..=1.0).contains(&accuracy), "{row:?}");
        assert!(stdout.contains(&format!("{:.3}", accuracy)), "{stdout}");
    }
    // One 460-pixel panel per run, and a legend row per task under them.
    assert_eq!(
        png_size(&out.join("tsne.png")),
        (2 * 460, 50 + 460 + 2 * 26 + 20)
    );
    // The same command again: the same points (behaviour episodes and t-SNE are seeded).
    let again = common::temp_dir("tsne-again");
    assert!(run(&[costa, focal], &again).status.success());
    assert_eq!(
        std::fs::read(out.join("tsne.csv")).unwrap(),
        std::fs::read(again.join("tsne.csv")).unwrap()
    );

    // A method without an encoder, and a behaviour file that is not one: one-line errors.
    let bad = run(&[costa, vanilla], &common::temp_dir("tsne-bad"));
    assert_eq!(bad.status.code(), Some(1));
    let err = text(&bad.stderr);
    assert!(
        err.contains("vanilla") && err.contains("no context encoder"),
        "{err}"
    );
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    let mut a = args(&[costa], &common::temp_dir("tsne-bad2"));
    let missing = common::temp_dir("tsne-missing").join("task0.learner.safetensors");
    let at = a.iter().position(|s| s == "--behaviour").unwrap();
    a[at + 1] = missing.clone().into();
    let bad = study(&home, &a.iter().map(|s| s.as_os_str()).collect::<Vec<_>>());
    assert_eq!(bad.status.code(), Some(1));
    let err = text(&bad.stderr);
    assert!(err.contains(&missing.display().to_string()), "{err}");
}

/// Smoke CheetahVel datasets of the 3 training tasks and of unseen task 3, once per process.
/// Each task is collected with its own seed: with one seed, CheetahVel's tasks (whose reward
/// is the same) get the same policies and rollouts while no saved step is costly, and at the
/// smoke budget their datasets can then coincide, which `train` refuses.
fn smoke_vel_data() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let data = common::temp_dir("vel-data");
        for task in ["0", "1", "2", "3"] {
            common::run_ok(
                Command::new(env!("CARGO_BIN_EXE_collect"))
                    .args([
                        "--env",
                        "cheetah-vel",
                        "--profile",
                        "smoke",
                        "--task",
                        task,
                        "--seed",
                        task,
                        "--out",
                    ])
                    .arg(&data),
            );
        }
        data
    })
}

/// Smoke CheetahVel runs adapted in every mode the
/// studies read: COSTA (sids, no-trunc, ts, unseen sids and avg), COSTA-wo-cc (sids, ts),
/// FOCAL (ts, unseen).
fn adapted_cheetah_vel() -> Vec<PathBuf> {
    let dir = common::temp_dir("study-vel");
    let data = smoke_vel_data();
    let plan: [(&str, &[&[&str]]); 3] = [
        (
            "costa",
            &[
                &[],
                &["--no-trunc"],
                &["--mode", "ts"],
                &["--tasks", "unseen"],
                &["--mode", "avg", "--tasks", "unseen"],
            ],
        ),
        ("costa-wo-cc", &[&[], &["--mode", "ts"]]),
        ("focal", &[&[], &["--tasks", "unseen"]]),
    ];
    plan.iter()
        .map(|(method, adapts)| {
            let run = dir.join(method);
            common::run_ok(
                Command::new(env!("CARGO_BIN_EXE_train"))
                    .args([
                        "--env",
                        "cheetah-vel",
                        "--profile",
                        "smoke",
                        "--method",
                        method,
                    ])
                    .arg("--data")
                    .arg(data)
                    .arg("--out")
                    .arg(&run),
            );
            for extra in adapts.iter() {
                common::run_ok(
                    Command::new(env!("CARGO_BIN_EXE_adapt"))
                        .arg("--run")
                        .arg(&run)
                        .args(*extra),
                );
            }
            run
        })
        .collect()
}

fn adapt_json(run: &Path, name: &str) -> costa::adapt::AdaptFile {
    serde_json::from_str(&std::fs::read_to_string(run.join(name)).unwrap()).unwrap()
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = values.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn report_draws_generalisation_the_thompson_ablation_and_the_adaptation_cost() {
    let runs = adapted_cheetah_vel();
    let out = common::temp_dir("study-report");
    let done = Command::new(env!("CARGO_BIN_EXE_report"))
        .args(&runs)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(done.status.success(), "{}", text(&done.stderr));
    let (costa, wo_cc, focal) = (&runs[0], &runs[1], &runs[2]);

    // Figure 3a: seen and unseen figures per variant, as the adaptation files have them.
    let rows = csv(&out.join("generalisation.csv"));
    let find = |variant: &str, tasks: &str| {
        rows.iter()
            .find(|r| r[2] == variant && r[3] == tasks)
            .unwrap_or_else(|| panic!("{variant} {tasks} in {rows:?}"))
            .clone()
    };
    for (variant, run, seen_file, unseen_file) in [
        ("COSTA", costa, "adapt.json", "adapt-unseen.json"),
        ("FOCAL", focal, "adapt-ts.json", "adapt-unseen-ts.json"),
    ] {
        for (tasks, file, task_ids) in [
            ("train", seen_file, vec![0, 1, 2]),
            ("unseen", unseen_file, vec![3, 4, 5]),
        ] {
            let adapt = adapt_json(run, file);
            assert_eq!(
                adapt.tasks.iter().map(|t| t.task).collect::<Vec<_>>(),
                task_ids
            );
            let row = find(variant, tasks);
            let reward = mean(adapt.tasks.iter().map(|t| t.eval.reward));
            let cost = mean(adapt.tasks.iter().map(|t| t.eval.normalised_cost));
            assert_eq!(row[5], format!("{reward:.4}"), "{variant} {tasks}");
            assert_eq!(row[7], format!("{cost:.4}"), "{variant} {tasks}");
        }
    }
    // COSTA-wo-iid was adapted on the unseen tasks only: one row, its bars alone.
    let avg = adapt_json(costa, "adapt-unseen-avg.json");
    let row = find("COSTA-wo-iid", "unseen");
    assert_eq!(
        row[5],
        format!("{:.4}", mean(avg.tasks.iter().map(|t| t.eval.reward)))
    );
    assert_eq!(
        rows.len(),
        5,
        "COSTA and FOCAL, train and unseen; COSTA-wo-iid unseen: {rows:?}"
    );

    // Figure 6a: COSTA-ts and COSTA-ts-wo-cc, relative reward = the ratio of the means.
    let rows = csv(&out.join("thompson-ablation.csv"));
    assert_eq!(rows.len(), 2);
    let ts = mean(
        adapt_json(costa, "adapt-ts.json")
            .tasks
            .iter()
            .map(|t| t.eval.reward),
    );
    let wo = mean(
        adapt_json(wo_cc, "adapt-ts.json")
            .tasks
            .iter()
            .map(|t| t.eval.reward),
    );
    assert_eq!(rows[0][4], format!("{ts:.4}"));
    assert_eq!(rows[1][4], format!("{wo:.4}"));
    let expected = if ts > 0.0 {
        format!("{:.4}", wo / ts)
    } else {
        String::new()
    };
    assert_eq!(rows[1][6], expected);

    // Figure 6b: per variant the cumulative cost never falls and ends at the adaptation cost.
    let rows = csv(&out.join("adaptation-cost.csv"));
    for (variant, run, file) in [
        ("COSTA", costa, "adapt.json"),
        ("COSTA-wo-trunc", costa, "adapt-notrunc.json"),
        ("COSTA-ts", costa, "adapt-ts.json"),
        ("FOCAL", focal, "adapt-ts.json"),
    ] {
        let adapt = adapt_json(run, file);
        let curve: Vec<f64> = rows
            .iter()
            .filter(|r| r[2] == variant)
            .map(|r| r[5].parse().unwrap())
            .collect();
        assert_eq!(curve.len(), adapt.tasks[0].rollouts.len(), "{variant}");
        assert!(
            curve.windows(2).all(|w| w[1] >= w[0]),
            "{variant}: {curve:?}"
        );
        let spent = mean(adapt.tasks.iter().map(|t| t.adaptation_cost));
        assert!(
            (curve.last().unwrap() - spent).abs() < 1e-3,
            "{variant}: {curve:?} vs {spent}"
        );
        let first = mean(adapt.tasks.iter().map(|t| t.rollouts[0].cost));
        assert!((curve[0] - first).abs() < 1e-3, "{variant}");
    }
    assert!(!rows.iter().any(|r| r[2].contains("unseen")));
    for (png, size) in [
        (
            "generalisation-cheetah-vel.png",
            (2 * 560, 50 + 440 + 3 * 26 + 20),
        ),
        ("thompson-ablation.png", (2 * 560, 50 + 440 + 3 * 26 + 20)),
        (
            "adaptation-cost-cheetah-vel.png",
            (640, 50 + 480 + 3 * 26 + 20),
        ),
    ] {
        assert_eq!(png_size(&out.join(png)), size, "{png}");
    }
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn report_draws_the_alpha_cc_sweep_over_runs_that_differ_in_alpha_cc_alone() {
    let dir = common::temp_dir("study-alpha");
    let variant = dir.join("costa-alpha-cc-1.toml");
    let overrides: toml::Table = toml::from_str("encoder = { alpha_cc = 1.0 }").unwrap();
    std::fs::write(
        &variant,
        costa::method::Method::variant_text("costa", &overrides).unwrap(),
    )
    .unwrap();
    let methods = [
        "costa".to_string(),
        "costa-wo-cc".to_string(),
        variant.display().to_string(),
        "costa-wo-dml".to_string(),
    ];
    let runs: Vec<PathBuf> = methods
        .iter()
        .enumerate()
        .map(|(i, method)| {
            let run = dir.join(format!("run{i}"));
            common::run_ok(
                Command::new(env!("CARGO_BIN_EXE_train"))
                    .args([
                        "--env",
                        "cheetah-walk",
                        "--profile",
                        "smoke",
                        "--method",
                        method,
                    ])
                    .arg("--data")
                    .arg(common::smoke_cheetah_data())
                    .arg("--out")
                    .arg(&run),
            );
            common::run_ok(
                Command::new(env!("CARGO_BIN_EXE_adapt"))
                    .arg("--run")
                    .arg(&run),
            );
            run
        })
        .collect();
    let out = dir.join("report");
    let done = Command::new(env!("CARGO_BIN_EXE_report"))
        .args(&runs)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(done.status.success(), "{}", text(&done.stderr));
    let rows = csv(&out.join("alpha-cc.csv"));
    // COSTA-wo-dml differs in another key: not part of the sweep.
    let values: Vec<&str> = rows.iter().map(|r| r[2].as_str()).collect();
    assert_eq!(values, ["0", "0", "0.1", "0.1", "1", "1"], "{rows:?}");
    for (row, run) in rows.chunks(2).zip([&runs[1], &runs[0], &runs[2]]) {
        let eval: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
        let latest = &eval["latest"];
        assert_eq!(row[0][3], "Training");
        assert_eq!(
            row[0][5],
            format!("{:.4}", latest["mean_reward"].as_f64().unwrap())
        );
        assert_eq!(
            row[0][7],
            format!("{:.4}", latest["mean_normalised_cost"].as_f64().unwrap())
        );
        let adapt = adapt_json(run, "adapt.json");
        assert_eq!(row[1][3], "Adaptation");
        assert_eq!(
            row[1][5],
            format!("{:.4}", mean(adapt.tasks.iter().map(|t| t.eval.reward)))
        );
    }
    assert_eq!(
        png_size(&out.join("alpha-cc-cheetah-walk.png")),
        (2 * 560, 50 + 440 + 3 * 26 + 20)
    );
    // The variant's runs are named after its file; the tables give it its own row.
    let table = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(table.contains("COSTA-alpha-cc-1"), "{table}");
}

fn train_vel(args: &[&str], out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_train"))
        .args(["--env", "cheetah-vel"])
        .args(args)
        .arg("--data")
        .arg(smoke_vel_data())
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn a_transfer_starts_from_the_source_runs_policy_and_encoder_and_is_drawn_beside_scratch() {
    let dir = common::temp_dir("transfer");
    let (source, transfer, scratch) = (
        dir.join("source"),
        dir.join("transfer"),
        dir.join("scratch"),
    );
    for (args, out) in [
        (vec!["--profile", "smoke"], &source),
        (
            vec!["--init-from", source.to_str().unwrap(), "--tasks", "3"],
            &transfer,
        ),
        (
            vec!["--profile", "smoke", "--method", "vanilla", "--tasks", "3"],
            &scratch,
        ),
    ] {
        let done = train_vel(&args, out);
        assert!(done.status.success(), "{args:?}: {}", text(&done.stderr));
    }
    let settings = costa::run::TrainSettings::read(&costa::run::RunPaths {
        root: transfer.clone(),
    })
    .unwrap();
    assert_eq!(settings.run.tasks, [3]);
    assert_eq!(settings.run.init_from.as_deref(), Some(source.as_path()));
    assert_eq!(
        (settings.run.method.as_str(), settings.run.profile.as_str()),
        ("costa", "smoke")
    );
    assert_eq!(
        std::fs::read(source.join("encoder.safetensors")).unwrap(),
        std::fs::read(transfer.join("encoder.safetensors")).unwrap(),
        "the source's encoder, kept as it is"
    );
    // Its first evaluation (before any update) is the source run's policy and encoder
    // evaluated on task 3 with the same contexts and reset states.
    let read_eval = |run: &Path| -> costa::eval::EvalFile {
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap()
    };
    let meta = MetaEnv::load("cheetah-vel").unwrap();
    let (datasets, _) = costa::train::load_datasets(&meta, smoke_vel_data(), &[3]).unwrap();
    let ctx = costa::run::RunContext {
        meta: &meta,
        paths: costa::run::RunPaths {
            root: transfer.clone(),
        },
        per_task: costa::run::PerTaskPaths::under(&dir, 0, "unused"),
        settings: settings.clone(),
        datasets,
        tasks: vec![3],
        threads: 1,
    };
    let trained = costa::adapt::TrainedRun::load(&source, costa::run::Checkpoint::Final).unwrap();
    let expected =
        costa::eval::evaluate(&ctx, &trained.actor, trained.encoder.as_ref(), 0).unwrap();
    let initial = read_eval(&transfer).initial.expect("an initial evaluation");
    assert_eq!(initial, expected);
    assert_eq!(initial.tasks.len(), 1);
    let scratch_initial = read_eval(&scratch).initial.unwrap();
    assert_ne!(scratch_initial.tasks[0].returns, initial.tasks[0].returns);

    // Adapting a transfer run means its own task: the bank holds task 3's embeddings.
    common::run_ok(
        Command::new(env!("CARGO_BIN_EXE_adapt"))
            .arg("--run")
            .arg(&transfer),
    );
    let adapted = adapt_json(&transfer, "adapt.json");
    assert_eq!(adapted.tasks.len(), 1);
    assert_eq!(adapted.tasks[0].task, 3);
    assert!(adapted.tasks[0]
        .rollouts
        .iter()
        .all(|r| r.source_task == Some(3)));

    let out = dir.join("figure");
    let done = Command::new(env!("CARGO_BIN_EXE_study"))
        .args(["transfer"])
        .args([&transfer, &scratch])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(done.status.success(), "{}", text(&done.stderr));
    let rows = csv(&out.join("transfer.csv"));
    let epochs = settings.cpq.epochs;
    assert_eq!(
        rows.len(),
        2 * (epochs + 1),
        "epochs 0..={epochs} of both: {rows:?}"
    );
    assert_eq!(rows[0][0], "COSTA (transferred)");
    assert_eq!(rows[0][3], format!("{:.4}", initial.mean_reward));
    assert_eq!(rows[epochs + 1][0], "Vanilla (from scratch)");
    // Two panels (reward, cost) and a legend row per curve and for the budget line.
    assert_eq!(
        png_size(&out.join("transfer.png")),
        (2 * 640, 50 + 480 + 3 * 26 + 20)
    );

    // One env and task set per figure; a source on another env; a task the env lacks.
    let bad = Command::new(env!("CARGO_BIN_EXE_study"))
        .args(["transfer"])
        .args([&transfer, &source])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    assert!(
        text(&bad.stderr).contains("one env and task set per study"),
        "{}",
        text(&bad.stderr)
    );
    let walk = common::temp_dir("transfer-walk").join("run");
    common::smoke_cheetah_run(&walk);
    let done = train_vel(
        &["--init-from", walk.to_str().unwrap(), "--tasks", "3"],
        &dir.join("bad1"),
    );
    assert_eq!(done.status.code(), Some(1));
    let err = text(&done.stderr);
    assert!(
        err.contains("same env, method and profile") && err.contains("cheetah-walk"),
        "{err}"
    );
    let done = train_vel(&["--profile", "smoke", "--tasks", "9"], &dir.join("bad2"));
    assert_ne!(done.status.code(), Some(0));
    let err = text(&done.stderr);
    assert!(
        err.contains('9') && err.trim().lines().count() == 1,
        "{err}"
    );
}
