//! The golden digest: the smoke pipeline (`scripts/smoke-digest.sh`: CheetahWalk collected,
//! six methods trained, three adaptations) in the default mode, `compute.isa = "portable"`,
//! must give exactly the digests of `tests/golden/smoke-digest.txt`, on any x86-64 machine
//! with AVX2. A change that moves a number fails here; if it is meant to, it updates the file
//! in the same commit (the command below) and says why in the commit message.

use std::path::Path;
use std::process::Command;

mod common;

#[test]
fn smoke_pipeline_reproduces_the_golden_digest() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bin = Path::new(env!("CARGO_BIN_EXE_collect")).parent().unwrap();
    let out = common::temp_dir("golden");
    let digest = Command::new("bash")
        .arg(root.join("scripts/smoke-digest.sh"))
        .arg(bin)
        .arg(out.join("smoke"))
        // oneDNN's own limit must not matter in the default mode (it sets its own).
        .env_remove("ONEDNN_MAX_CPU_ISA")
        .output()
        .unwrap();
    assert!(
        digest.status.success(),
        "smoke-digest.sh failed: {}",
        String::from_utf8_lossy(&digest.stderr)
    );
    let golden_path = root.join("tests/golden/smoke-digest.txt");
    let golden = std::fs::read_to_string(&golden_path).unwrap();
    let now = String::from_utf8(digest.stdout).unwrap();
    let (golden_lines, now_lines): (Vec<&str>, Vec<&str>) =
        (golden.lines().collect(), now.lines().collect());
    let moved: Vec<(&str, &str)> = golden_lines
        .iter()
        .zip(&now_lines)
        .filter(|(g, n)| g != n)
        .map(|(g, n)| (*g, *n))
        .collect();
    assert!(
        moved.is_empty() && golden_lines.len() == now_lines.len(),
        "{} of {} digest lines differ from {} ({} lines now; first: `{}` became `{}`); if the \
         change is meant to move numbers, write the file anew with `bash \
         scripts/smoke-digest.sh target/release /tmp/smoke > tests/golden/smoke-digest.txt` \
         and give the reason in the commit message",
        moved.len(),
        golden_lines.len(),
        golden_path.display(),
        now_lines.len(),
        moved.first().map_or("", |m| m.0),
        moved.first().map_or("", |m| m.1),
    );
    let _ = std::fs::remove_dir_all(&out);
}
