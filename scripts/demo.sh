#!/usr/bin/env bash
# The main job on the built-in default: CheetahWalk end to end on the `demo` budget (CPO dataset
# collection, offline training, online adaptation with the sids-bank, ts and no-trunc
# ablations beside COSTA, report), about 12 minutes on 2 cores after a 5-minute build.
# Every stage resumes where it stopped and a finished stage is skipped, so a second run takes
# seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
cargo build --release --bins
bin=target/release
data=data/demo/cheetah-walk
run=runs/demo/cheetah-walk/costa/seed0
start=$SECONDS
$bin/envs list
$bin/collect --env cheetah-walk --task all --profile demo --out "$data" --resume
for f in "$data"/task*.hdf5; do $bin/collect info "$f"; done
$bin/train --env cheetah-walk --profile demo --data "$data" --out "$run"
$bin/adapt --run "$run"
$bin/adapt --run "$run" --mode sids-bank
$bin/adapt --run "$run" --mode ts
$bin/adapt --run "$run" --no-trunc
$bin/report "$run" --out reports/demo
echo "demo: $((SECONDS - start)) s after the build"
