//! Bad configuration and bad models become error values that name the file and the key.

use costa::env::EnvSpec;
use costa::mujoco::{Data, MjError, Model};
use std::path::PathBuf;

fn temp_file(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("costa-errors-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

/// The real CheetahWalk file with one line replaced.
fn cheetah_walk_with(from: &str, to: &str) -> String {
    let path = costa::config::assets_dir().join("envs/cheetah-walk.toml");
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "fixture line `{from}` present");
    text.replacen(from, to, 1)
}

#[test]
fn the_real_file_loads() {
    let path = temp_file(
        "ok.toml",
        &cheetah_walk_with("budget = 10.0", "budget = 10.0"),
    );
    assert_eq!(EnvSpec::from_file(&path).unwrap().budget, 10.0);
}

#[test]
fn unknown_key_is_named() {
    let path = temp_file(
        "unknown.toml",
        &cheetah_walk_with("budget = 10.0", "budget = 10.0\nbudgett = 3"),
    );
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("unknown.toml"), "{err}");
    assert!(err.contains("budgett"), "{err}");
    assert!(!err.contains('\n'), "one line: {err}");
}

#[test]
fn unknown_key_inside_a_region_is_named_with_its_path() {
    let path = temp_file(
        "region-key.toml",
        &cheetah_walk_with(
            "normal = [1.0, 0.0], offset = 1.0",
            "normal = [1.0, 0.0], ofset = 1.0",
        ),
    );
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("tasks[1].cost"), "{err}");
    assert!(err.contains("ofset"), "{err}");
}

#[test]
fn wrong_type_is_named() {
    let path = temp_file(
        "type.toml",
        &cheetah_walk_with("budget = 10.0", "budget = \"ten\""),
    );
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("type.toml"), "{err}");
    assert!(err.contains("key `budget`"), "{err}");
    assert!(err.contains("invalid type"), "{err}");
}

#[test]
fn out_of_range_value_is_named() {
    let path = temp_file(
        "range.toml",
        &cheetah_walk_with("budget = 10.0", "budget = -1.0"),
    );
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("key `budget`") && err.contains("> 0"), "{err}");
    // A zero budget, which would make every normalised cost NaN, is refused too.
    let path = temp_file(
        "zero.toml",
        &cheetah_walk_with("budget = 10.0", "budget = 0.0"),
    );
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(
        err.contains("zero.toml") && err.contains("key `budget`"),
        "{err}"
    );
    let path = temp_file(
        "obs.toml",
        &cheetah_walk_with("range = [0, 9] },", "range = [0, 12] },"),
    );
    let err = costa::env::MetaEnv::from_spec(EnvSpec::from_file(&path).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("observation[0].range") && err.contains("12"),
        "{err}"
    );
}

#[test]
fn missing_file_is_named() {
    let path = PathBuf::from("/nonexistent/costa/env.toml");
    let err = EnvSpec::from_file(&path).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/costa/env.toml"), "{err}");
    let err = EnvSpec::from_file(&temp_file(
        "robot.toml",
        &cheetah_walk_with("robot = \"half-cheetah\"", "robot = \"spider\""),
    ))
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("key `robot`") && err.contains("spider"),
        "{err}"
    );
}

#[test]
fn unknown_env_and_task_list_the_valid_ones() {
    let err = EnvSpec::load("nope").unwrap_err().to_string();
    assert!(
        err.contains("nope") && err.contains("cheetah-walk") && err.contains("ant-dir"),
        "{err}"
    );
    let spec = EnvSpec::load("cheetah-vel").unwrap();
    let err = spec.check_task(9).unwrap_err().to_string();
    assert!(err.contains("0-2") && err.contains("3-5"), "{err}");
}

#[test]
fn a_broken_model_gives_mujocos_message() {
    let path = temp_file(
        "broken.xml",
        "<mujoco><worldbody><geom type=\"sphere\" size=\"x\"/></worldbody></mujoco>",
    );
    match Model::from_xml(&path) {
        Err(MjError::Load { path: p, message }) => {
            assert_eq!(p, path);
            assert!(message.contains("size"), "MuJoCo's own text: {message}");
        }
        other => panic!("expected a load error, got {:?}", other.map(|_| ())),
    }
    let path = temp_file("not-xml.xml", "this is not a model");
    let err = Model::from_xml(&path).err().unwrap().to_string();
    assert!(
        err.contains("not-xml.xml") && err.contains("MuJoCo"),
        "{err}"
    );
    let err = Model::from_xml(&PathBuf::from("/nonexistent.xml"))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("/nonexistent.xml"), "{err}");
}

#[test]
fn an_engine_error_while_compiling_is_a_load_error() {
    // A stack far too small for the model: the compiler's mj_forward overflows it.
    let path = temp_file(
        "tiny-stack.xml",
        r#"<mujoco><size nstack="50"/><worldbody><geom type="plane" size="1 1 1"/>
           <body pos="0 0 1"><freejoint/><geom type="sphere" size="0.1"/></body>
           </worldbody></mujoco>"#,
    );
    let err = Model::from_xml(&path).err().unwrap().to_string();
    assert!(
        err.contains("tiny-stack.xml") && err.contains("Stack overflow"),
        "{err}"
    );
}

#[test]
fn mju_error_becomes_a_value_on_every_thread() {
    let err = costa::mujoco::raise_error("synthetic failure").unwrap_err();
    assert!(
        matches!(&err, MjError::Runtime(m) if m == "synthetic failure"),
        "{err}"
    );
    let from_thread = std::thread::spawn(|| costa::mujoco::raise_error("on a worker"))
        .join()
        .expect("the worker did not die");
    assert!(matches!(from_thread, Err(MjError::Runtime(m)) if m == "on a worker"));
    // MuJoCo still works afterwards.
    let model = costa::env::MetaEnv::load("cheetah-vel").unwrap().model;
    assert!(Data::new(model).is_ok());
}

#[test]
fn the_table_threshold_with_the_elbo_score_is_refused_naming_the_file_that_set_it() {
    let method = temp_file(
        "table-elbo.toml",
        "[method]\nencoder = \"costa\"\nmodes = [\"sids\"]\n[cpq]\nood_threshold = \"table\"\n[cvae]\nood_score = \"elbo\"\n",
    );
    let meta = costa::env::MetaEnv::load("cheetah-walk").unwrap();
    let err = costa::run::TrainSettings::resolve(&meta, "smoke", method.to_str().unwrap(), 0)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("table-elbo.toml") && err.contains("cpq.ood_threshold"),
        "{err}"
    );
}
