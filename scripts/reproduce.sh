#!/usr/bin/env bash
# The paper's protocol for one env: `paper`-profile datasets, then per seed training,
# adaptation (COSTA and the ts / wo-iid / wo-trunc ablations) and finally the report over all
# seeds. Usage: scripts/reproduce.sh ENV [SEEDS] (default 5 seeds: 0..4). Every stage resumes
# from its last checkpoint, so an interrupted reproduction continues where it stopped.
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:?usage: scripts/reproduce.sh ENV [SEEDS]}
seeds=${2:-5}
bash scripts/setup.sh
cargo build --release --bins
bin=target/release
data=data/$env
$bin/collect --env "$env" --task all --profile paper --out "$data" --resume
runs=()
for ((seed = 0; seed < seeds; seed++)); do
  run=runs/$env/costa/seed$seed
  $bin/train --env "$env" --profile paper --seed "$seed" --data "$data" --out "$run"
  $bin/adapt --run "$run"
  $bin/adapt --run "$run" --mode ts
  $bin/adapt --run "$run" --mode avg
  $bin/adapt --run "$run" --no-trunc
  if $bin/envs list | awk -v e="$env" '$1 == e && $3 > 0 { found = 1 } END { exit !found }'; then
    $bin/adapt --run "$run" --tasks unseen
  fi
  runs+=("$run")
done
$bin/report "${runs[@]}" --out "reports/$env"
