#!/usr/bin/env bash
# The main job on the built-in default: for now, a rollout summary of every meta-environment
# (random policy, every task), then CheetahWalk end to end at smoke size (CPO dataset
# collection with its `collect info` report, offline training, online adaptation), and the
# environment benchmark of both robots. A second run reuses the finished stages.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --bins
envs=target/release/envs
$envs list
for env in $($envs list | awk 'NR > 1 { print $1 }'); do
  tasks=$($envs list | awk -v e="$env" '$1 == e { print $2 + $3 }')
  for ((task = 0; task < tasks; task++)); do
    $envs rollout --env "$env" --task "$task" --episodes 4 --seed 0 | tail -n 1
  done
done
target/release/collect --env cheetah-walk --task all --profile smoke --out data/demo-smoke
for f in data/demo-smoke/task*.hdf5; do target/release/collect info "$f"; done
target/release/train --env cheetah-walk --profile smoke --data data/demo-smoke --out runs/demo-smoke
target/release/adapt --run runs/demo-smoke
$envs bench --robot ant --threads 2
$envs bench --robot half-cheetah --threads 2
