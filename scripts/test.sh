#!/usr/bin/env bash
# The whole test suite, in release mode (debug builds are far too slow for the physics and the
# neural code), after installing what the build and the grid's Slurm test need (that test starts
# its own one-node cluster on localhost and stops it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --slurm
# The tests that need Slurm are #[ignore]d, so that a plain `cargo test` passes without it;
# this script installs Slurm and runs them too.
cargo test --release --all-targets -- --include-ignored
