#!/usr/bin/env bash
# The paper's protocol for one env: every method of Tables 1 and 2 on `paper`-profile datasets,
# 5 seeds by default, through scripts/compare.sh (which resumes every stage, so an interrupted
# reproduction continues where it stopped). Usage: scripts/reproduce.sh ENV [SEEDS].
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:?usage: scripts/reproduce.sh ENV [SEEDS]}
seeds=${2:-5}
exec bash scripts/compare.sh "$env" paper "$seeds"
