//! The encoders that learn through the critics (PEARL, CORRO's aggregator): PEARL's product
//! of Gaussians and KL term by hand, CORRO's InfoNCE by hand, and the critics' gradient with
//! respect to the embedding against finite differences (the actor's loss left out).

mod common;

use candle_core::{DType, Device, Tensor, Var};
use costa::algo::cpq::{CpqBatch, CpqLearner};
use costa::algo::encoder::corro::info_nce;
use costa::algo::encoder::pearl::{kl_to_prior, product_of_gaussians, Posterior};
use costa::rng::derived_rng;
use std::path::Path;
use std::process::{Command, Output};

fn t3(v: &[f32], shape: (usize, usize, usize)) -> Tensor {
    Tensor::from_slice(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn close(a: &[f32], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((*x as f64 - y).abs() <= tol, "{a:?} against {b:?}");
    }
}

#[test]
fn the_product_of_two_and_three_gaussians_by_hand() {
    // One context of two transitions, latent 2: (mu, var) = (1, 1), (3, 1) in dim 0 and
    // (0, 0.5), (2, 2) in dim 1.
    let p = product_of_gaussians(
        &t3(&[1.0, 0.0, 3.0, 2.0], (1, 2, 2)),
        &t3(&[1.0, 0.5, 1.0, 2.0], (1, 2, 2)),
    )
    .unwrap();
    // dim 0: var = 1 / (1 + 1) = 0.5, mu = 0.5 (1 + 3) = 2; dim 1: var = 1 / (2 + 0.5) = 0.4,
    // mu = 0.4 (0 / 0.5 + 2 / 2) = 0.4.
    close(&values(&p.variance), &[0.5, 0.4], 1e-6);
    close(&values(&p.mean), &[2.0, 0.4], 1e-6);
    // Three factors, latent 1: (mu, var) = (1, 1), (2, 0.5), (-1, 0.25): precisions 1, 2, 4;
    // var = 1/7, mu = (1 + 4 - 4) / 7 = 1/7.
    let p = product_of_gaussians(
        &t3(&[1.0, 2.0, -1.0], (1, 3, 1)),
        &t3(&[1.0, 0.5, 0.25], (1, 3, 1)),
    )
    .unwrap();
    close(&values(&p.variance), &[1.0 / 7.0], 1e-6);
    close(&values(&p.mean), &[1.0 / 7.0], 1e-6);
}

#[test]
fn the_kl_to_the_prior_by_hand_and_the_reparameterised_sample() {
    let row = |v: &[f32]| Tensor::from_slice(v, (2, 2), &Device::Cpu).unwrap();
    let posterior = Posterior {
        mean: row(&[0.0, 1.0, 2.0, 0.0]),
        variance: row(&[1.0, 0.5, 2.0, 1.0]),
    };
    // Row 0: 0.5 [(1 + 0 - 1 - 0) + (0.5 + 1 - 1 - ln 0.5)] = 0.5 (0.5 + ln 2);
    // row 1: 0.5 [(2 + 4 - 1 - ln 2) + 0] = 0.5 (5 - ln 2); the mean of the rows.
    let ln2 = std::f64::consts::LN_2;
    let expected = 0.5 * (0.5 * (0.5 + ln2) + 0.5 * (5.0 - ln2));
    let kl = kl_to_prior(&posterior).unwrap().to_scalar::<f32>().unwrap() as f64;
    assert!((kl - expected).abs() < 1e-6, "{kl} against {expected}");
    // The prior itself has no divergence.
    let prior = Posterior {
        mean: row(&[0.0; 4]),
        variance: row(&[1.0; 4]),
    };
    assert!(
        kl_to_prior(&prior)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .abs()
            < 1e-7
    );
    // z = mean + sqrt(variance) * noise.
    let z = posterior.sample(&row(&[1.0, -2.0, 0.5, 3.0])).unwrap();
    let s = 0.5f64.sqrt();
    close(
        &values(&z),
        &[1.0, 1.0 - 2.0 * s, 2.0 + 0.5 * 2f64.sqrt(), 3.0],
        1e-6,
    );
}

#[test]
fn info_nce_by_hand_on_a_tiny_batch() {
    // Two anchors, latent 2, two negatives each, temperature 0.5.
    let m = |v: &[f32], r: usize, c: usize| Tensor::from_slice(v, (r, c), &Device::Cpu).unwrap();
    let anchors = m(&[1.0, 0.0, 0.0, 1.0], 2, 2);
    let positives = m(&[0.5, 0.5, 0.0, 2.0], 2, 2);
    let negatives = t3(&[-1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, -1.0], (2, 2, 2));
    // Scores / 0.5: anchor 0: positive 0.5 -> 1, negatives -1 -> -2 and 0 -> 0;
    // anchor 1: positive 2 -> 4, negatives 1 -> 2 and -1 -> -2.
    let row = |pos: f64, negs: [f64; 2]| (pos.exp() + negs[0].exp() + negs[1].exp()).ln() - pos;
    let expected = 0.5 * (row(1.0, [-2.0, 0.0]) + row(4.0, [2.0, -2.0]));
    let loss = info_nce(&anchors, &positives, &negatives, 0.5)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64;
    assert!((loss - expected).abs() < 1e-5, "{loss} against {expected}");
}

/// A small learner on 3 state dims, a 2-wide embedding and 2 actions whose actor and target
/// critics ignore the embedding (their weights from z are zero), so the critics' losses
/// depend on z only through the critics' own inputs.
fn learner(seed: u64) -> (CpqLearner, costa::algo::cvae::OodDetector) {
    let (learner, cvae) = common::small_learner(seed);
    let zero_rows = |weight: &Var, rows: std::ops::Range<usize>| {
        let mut w = weight.as_tensor().to_vec2::<f32>().unwrap();
        for r in rows {
            w[r].iter_mut().for_each(|x| *x = 0.0);
        }
        weight.set(&Tensor::new(w, &Device::Cpu).unwrap()).unwrap();
    };
    zero_rows(&learner.actor.net.layers[0].weight, 3..5);
    for target in learner.targets.iter() {
        zero_rows(&target.layers[0].weight, 3..5);
    }
    (learner, cvae)
}

fn batch(z: &[f32]) -> CpqBatch {
    let mut rng = derived_rng(5, 1, 0);
    use rand::Rng;
    let mut m = |r: usize, c: usize| -> Tensor {
        let v: Vec<f32> = (0..r * c).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        Tensor::from_vec(v, (r, c), &Device::Cpu).unwrap()
    };
    let n = 16;
    let (obs, obs_next) = (m(n, 3), m(n, 3));
    let leaf = Var::from_slice(z, (1, 2), &Device::Cpu).unwrap();
    let zs = leaf.as_tensor().broadcast_as((n, 2)).unwrap();
    CpqBatch {
        x: Tensor::cat(&[&obs, &zs], 1).unwrap(),
        x_next: Tensor::cat(&[&obs_next, &zs], 1).unwrap(),
        obs,
        actions: m(n, 2),
        rewards: m(n, 1),
        costs: m(n, 1).ge(0.6).unwrap().to_dtype(DType::F32).unwrap(),
        dones: m(n, 1).ge(0.9).unwrap().to_dtype(DType::F32).unwrap(),
        episode_ends: m(n, 1).ge(0.8).unwrap().to_dtype(DType::F32).unwrap(),
        z: Some(leaf),
    }
}

#[test]
fn the_critics_gradient_in_z_matches_finite_differences_and_leaves_the_actor_out() {
    let z = [0.3f32, -0.2];
    // The losses an update reports are those before its step: a fresh learner per point.
    let losses = |z: &[f32]| {
        let (mut l, cvae) = learner(3);
        let m = l
            .update(&batch(z), &cvae, &mut derived_rng(7, 0, 0))
            .unwrap();
        (m.reward_critic_loss + m.cost_critic_loss, m.actor_loss)
    };
    let (mut l, cvae) = learner(3);
    let (_, grad) = l
        .update_with_z_grad(&batch(&z), &cvae, &mut derived_rng(7, 0, 0))
        .unwrap();
    let grad = values(&grad.expect("a leaf z gives a gradient"));
    let h = 1e-3f32;
    for j in 0..2 {
        let (mut plus, mut minus) = (z, z);
        plus[j] += h;
        minus[j] -= h;
        let ((cp, ap), (cm, am)) = (losses(&plus), losses(&minus));
        let critics = (cp - cm) / (2.0 * h as f64);
        let actor = (ap - am) / (2.0 * h as f64);
        assert!(
            (grad[j] as f64 - critics).abs() <= 0.02 * critics.abs() + 2e-3,
            "dim {j}: gradient {} against finite differences {critics}",
            grad[j]
        );
        // The actor's loss does depend on z; its share is not in the gradient.
        assert!(actor.abs() > 1e-2, "dim {j}: {actor}");
        assert!(
            (grad[j] as f64 - (critics + actor)).abs() > 0.5 * actor.abs(),
            "dim {j}"
        );
    }
    // Without a leaf, no gradient.
    let mut constant = batch(&z);
    constant.z = None;
    let (mut l, cvae) = learner(3);
    assert!(l
        .update_with_z_grad(&constant, &cvae, &mut derived_rng(7, 0, 0))
        .unwrap()
        .1
        .is_none());
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn train(home: Option<&Path>, out: &Path, method: &str) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_train"));
    cmd.args(["--env", "cheetah-walk", "--profile", "smoke", "--seed", "4"])
        .args(["--threads", "2", "--method", method, "--data"])
        .arg(common::smoke_cheetah_data())
        .arg("--out")
        .arg(out)
        .arg("--per-task-dir")
        .arg(out.join("per-task"))
        .env("HDF5_USE_FILE_LOCKING", "FALSE");
    if let Some(home) = home {
        cmd.env("COSTA_HOME", home);
    }
    cmd
}

/// The tensors of a safetensors file, flattened, by name.
fn tensors(path: &Path) -> std::collections::HashMap<String, Vec<f32>> {
    costa::nn::checkpoint::load(path)
        .unwrap()
        .into_iter()
        .map(|(k, t)| (k, values(&t)))
        .collect()
}

fn var_values(vars: &[Var]) -> Vec<Vec<f32>> {
    vars.iter().map(|v| values(v.as_tensor())).collect()
}

#[test]
fn corro_and_pearl_train_their_encoders_through_the_critics_deterministically() {
    let dir = common::temp_dir("context-in-cpq");
    for method in ["corro", "pearl"] {
        let (a, b) = (
            dir.join(format!("{method}-a")),
            dir.join(format!("{method}-b")),
        );
        for out in [&a, &b] {
            let done = train(None, out, method).output().unwrap();
            assert!(done.status.success(), "{method}: {}", text(&done.stderr));
            let stdout = text(&done.stdout);
            assert_eq!(
                stdout.contains("posterior mean sigma^2 on offline contexts: "),
                method == "pearl",
                "{stdout}"
            );
        }
        common::assert_same_files(&a, &b, &format!("{method}: two runs of one seed differ"));
        // The encoder stage's file against the final policy's encoder: CPQ moved CORRO's
        // aggregator and PEARL's whole encoder, and left CORRO's transition network alone.
        let stage = tensors(&a.join("encoder.safetensors"));
        let run = costa::adapt::TrainedRun::load(&a, costa::run::Checkpoint::Final).unwrap();
        let all = run.encoder.vars();
        let in_cpq = run.encoder.cpq_vars();
        assert!(!in_cpq.is_empty());
        let frozen = all.len() - in_cpq.len();
        let final_values = var_values(&all);
        let moved = |i: usize| final_values[i] != stage[&format!("encoder.{i}")];
        assert!(
            (0..frozen).all(|i| !moved(i)),
            "{method}: the frozen part moved"
        );
        let trained: Vec<usize> = (frozen..all.len()).filter(|&i| moved(i)).collect();
        if method == "pearl" {
            assert_eq!(trained.len(), all.len(), "PEARL: every variable moves");
        } else {
            // The aggregator as a whole (a ReLU unit dead on every embedding keeps its bias).
            assert!(
                trained.len() * 2 > all.len() - frozen,
                "{method}: {trained:?}"
            );
        }
        assert_eq!(frozen, if method == "corro" { 12 } else { 0 });
        // Thompson sampling adapts with it.
        let out = Command::new(env!("CARGO_BIN_EXE_adapt"))
            .arg("--run")
            .arg(&a)
            .args(["--mode", "ts"])
            .output()
            .unwrap();
        assert!(out.status.success(), "{method}: {}", text(&out.stderr));
    }
    let out = Command::new(env!("CARGO_BIN_EXE_report"))
        .arg(dir.join("corro-a"))
        .arg(dir.join("pearl-a"))
        .arg("--out")
        .arg(dir.join("report"))
        .output()
        .unwrap();
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        stdout.contains("| Env | Phase | CORRO | PEARL |"),
        "{stdout}"
    );
}

#[test]
#[ignore = "long end-to-end run (second tier): scripts/test.sh runs it"]
fn corro_and_pearl_resume_after_kill_to_the_uninterrupted_result() {
    let home = common::project_copy("context-kill-home");
    let smoke = std::fs::read_to_string(home.join("assets/profiles/smoke.toml")).unwrap();
    let long = smoke.replace(
        "epochs = 2\nsteps_per_epoch = 5",
        "epochs = 10\nsteps_per_epoch = 20",
    );
    assert_ne!(smoke, long);
    std::fs::write(home.join("assets/profiles/smoke.toml"), long).unwrap();
    let root = common::temp_dir("context-kill");
    for method in ["corro", "pearl"] {
        let (killed, whole) = (
            root.join(format!("{method}-killed")),
            root.join(format!("{method}-whole")),
        );
        let csv = killed.join("cpq.progress.csv");
        common::kill_after_rows(&mut train(Some(&home), &killed, method), &csv, 2);
        assert!(common::csv_rows(&csv) < 10, "{method}: killed too late");
        let resumed: Output = train(Some(&home), &killed, method).output().unwrap();
        assert!(
            resumed.status.success(),
            "{method}: {}",
            text(&resumed.stderr)
        );
        let uninterrupted = train(Some(&home), &whole, method).output().unwrap();
        assert!(
            uninterrupted.status.success(),
            "{}",
            text(&uninterrupted.stderr)
        );
        let what = format!("{method}: resumed and uninterrupted runs differ");
        common::assert_same_files(&killed, &whole, &what);
    }
}
