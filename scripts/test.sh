#!/usr/bin/env bash
# The test suite in release mode (debug builds are far too slow for the physics and the neural
# code), after installing what the build needs.
#
#   bash scripts/test.sh          every test: the first tier and the #[ignore]d second one (the
#                                 long end-to-end runs and the grid's Slurm test, which starts
#                                 its own one-node cluster on localhost and stops it); what CI runs
#   bash scripts/test.sh --quick  the first tier alone (`cargo test`: no Slurm, no long runs)
set -euo pipefail
cd "$(dirname "$0")/.."
case "${1:-}" in
  --quick)
    bash scripts/setup.sh
    cargo test --release --all-targets
    ;;
  "")
    bash scripts/setup.sh --slurm
    cargo test --release --all-targets -- --include-ignored
    ;;
  *)
    echo "usage: bash scripts/test.sh [--quick]" >&2
    exit 2
    ;;
esac
