//! Model files you can trust: every safetensors file carries a content checksum, verified on
//! read; a NaN weight, a bank that does not fit its run, and an episode that cannot be scored
//! are errors naming what is wrong.

mod common;

use common::one_line_error;

use candle_core::{DType, Device, Tensor};
use costa::env::rollout::{run_episodes, Policy};
use costa::env::MetaEnv;
use costa::nn::checkpoint;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// A smoke CheetahWalk run, trained once per test process.
fn trained_run() -> &'static Path {
    static RUN: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    RUN.get_or_init(|| {
        let run = common::temp_dir("model-files-run").join("run");
        common::smoke_cheetah_run(&run);
        run
    })
}

fn run_copy(name: &str) -> PathBuf {
    let dir = common::temp_dir(name).join("run");
    common::copy_dir(trained_run(), &dir);
    dir
}

fn adapt(run: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_adapt"))
        .arg("--run")
        .arg(run)
        .output()
        .unwrap()
}

#[test]
fn a_flipped_byte_a_missing_checksum_or_a_nan_weight_is_refused_naming_the_file() {
    let policy = trained_run().join("policy.latest.safetensors");
    let tensors = checkpoint::load(&policy).unwrap();
    assert!(!tensors.is_empty());

    // One flipped byte in the last tensor's data (the file's end): the checksum disagrees.
    let run = run_copy("model-files-flip");
    let path = run.join("policy.latest.safetensors");
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.len() - 3;
    bytes[at] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    one_line_error(
        &adapt(&run),
        &["policy.latest.safetensors", "corrupt", "checksum"],
    );

    // The same tensors written without the checksum (candle's own writer).
    let run = run_copy("model-files-no-checksum");
    let path = run.join("policy.latest.safetensors");
    candle_core::safetensors::save(&tensors, &path).unwrap();
    one_line_error(
        &adapt(&run),
        &["policy.latest.safetensors", "no content checksum"],
    );

    // A NaN in one weight, saved with a valid checksum: the value check names the tensor.
    let run = run_copy("model-files-nan");
    let path = run.join("policy.latest.safetensors");
    let mut poisoned = tensors.clone();
    let name = poisoned.keys().min().unwrap().clone();
    let t = &poisoned[&name];
    let mut values = t
        .to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap();
    values[0] = f64::NAN;
    let nan = Tensor::from_vec(values, t.shape(), &Device::Cpu)
        .unwrap()
        .to_dtype(t.dtype())
        .unwrap();
    poisoned.insert(name.clone(), nan);
    checkpoint::save(&path, &poisoned).unwrap();
    one_line_error(
        &adapt(&run),
        &[
            "policy.latest.safetensors",
            &format!("tensor `{name}` holds NaN"),
        ],
    );

    // An untouched copy adapts (the refusals above are the files', not the run's).
    let run = run_copy("model-files-intact");
    let out = adapt(&run);
    assert!(out.status.success(), "{}", text(&out.stderr));
}

#[test]
fn a_bank_that_does_not_fit_its_run_is_refused() {
    let run = run_copy("model-files-bank");
    let path = run.join("bank.safetensors");
    let mut tensors = checkpoint::load(&path).unwrap();
    // Source tasks out of the run's range (CheetahWalk trains on tasks 0 and 1).
    let tasks = tensors["tasks"].to_vec1::<f64>().unwrap();
    let shifted: Vec<f64> = tasks.iter().map(|t| t + 7.0).collect();
    tensors.insert(
        "tasks".into(),
        Tensor::from_vec(shifted, tasks.len(), &Device::Cpu).unwrap(),
    );
    checkpoint::save(&path, &tensors).unwrap();
    one_line_error(&adapt(&run), &["bank.safetensors", "does not fit the run"]);
}

/// A policy whose every action is NaN.
struct NanPolicy;

impl Policy for NanPolicy {
    fn act(&self, _obs: &[f64], _rng: &mut ChaCha8Rng, action: &mut [f64]) {
        action.fill(f64::NAN);
    }
}

#[test]
fn an_episode_that_cannot_be_scored_stops_the_evaluation() {
    let meta = MetaEnv::load("cheetah-walk").unwrap();
    let err = run_episodes(&meta, 1, 0, 2, 1, &NanPolicy)
        .map(|episodes| episodes.len())
        .expect_err("NaN actions cannot be scored")
        .to_string();
    assert!(
        err.contains("cheetah-walk task 1, episode 0") && err.contains("not a finite number"),
        "{err}"
    );
}
