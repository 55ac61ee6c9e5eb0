//! Finds Debian's MuJoCo 2.2 headers and library, generates the FFI with bindgen and links
//! `libmujoco`. Override the search with `MUJOCO_INCLUDE_DIR` (the directory holding
//! `mujoco/mujoco.h`) and `MUJOCO_LIB_DIR` (the directory holding `libmujoco.so`).

use std::env;
use std::path::{Path, PathBuf};

const APT_HINT: &str = "install Debian's package with `apt-get install -y libmujoco-dev` \
     (or point MUJOCO_INCLUDE_DIR / MUJOCO_LIB_DIR at a MuJoCo 2.2 installation)";

fn first_existing(override_var: &str, candidates: &[&str], file: &str) -> Option<PathBuf> {
    if let Ok(dir) = env::var(override_var) {
        let dir = PathBuf::from(dir);
        return dir.join(file).exists().then_some(dir);
    }
    candidates
        .iter()
        .map(PathBuf::from)
        .find(|dir| dir.join(file).exists())
}

fn fail(what: &str) -> ! {
    // Cargo shows a failing build script's stderr under the crate's name: one clear line.
    eprintln!("error: MuJoCo {what} not found; {APT_HINT}");
    std::process::exit(1);
}

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_INCLUDE_DIR");
    println!("cargo:rerun-if-env-changed=MUJOCO_LIB_DIR");
    println!("cargo:rerun-if-changed=build.rs");

    let include_dir = first_existing(
        "MUJOCO_INCLUDE_DIR",
        &["/usr/include", "/usr/local/include"],
        "mujoco/mujoco.h",
    )
    .unwrap_or_else(|| fail("headers (mujoco/mujoco.h)"));
    let lib_dir = first_existing(
        "MUJOCO_LIB_DIR",
        &[
            "/usr/lib/x86_64-linux-gnu",
            "/usr/lib/aarch64-linux-gnu",
            "/usr/lib",
            "/usr/local/lib",
        ],
        "libmujoco.so",
    )
    .unwrap_or_else(|| fail("library (libmujoco.so)"));

    let header = include_dir.join("mujoco/mujoco.h");
    println!("cargo:rerun-if-changed={}", header.display());
    println!("cargo:rustc-link-search=native={}", lib_dir.display());
    println!("cargo:rustc-link-lib=dylib=mujoco");

    let bindings = bindgen::Builder::default()
        .header(header.to_string_lossy())
        .clang_arg(format!("-I{}", include_dir.display()))
        .allowlist_function("mj_.*")
        .allowlist_function("mju_.*")
        .allowlist_var("mju_user_.*")
        .allowlist_var("mjVERSION_HEADER")
        .allowlist_type("mjModel_?")
        .allowlist_type("mjData_?")
        .allowlist_type("mjtWarning_?")
        .allowlist_type("mjtObj_?")
        // MuJoCo's error hook unwinds (see src/mujoco); calls into it must allow that.
        .override_abi(bindgen::Abi::CUnwind, "mju?_.*")
        .layout_tests(true)
        .generate()
        .unwrap_or_else(|e| panic!("bindgen failed on {}: {e}", header.display()));
    let out = PathBuf::from(env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    bindings
        .write_to_file(Path::new(&out).join("mujoco_bindings.rs"))
        .expect("write bindings");
}
