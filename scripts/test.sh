#!/usr/bin/env bash
# The whole test suite, in release mode (debug builds are far too slow for the physics and the
# neural code), after installing what the build needs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo test --release --all-targets
