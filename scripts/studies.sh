#!/usr/bin/env bash
# The studies beyond Tables 1 and 2 (docs/method.md §9) on the runs scripts/compare.sh made for
# ENV and PROFILE: the t-SNE of every method's embeddings (Figure 4; the behaviour policy is
# the collection's final CPO policy of task 0) and, on AntDir, the transfer to unseen task 3
# (Figure 3b-c: CPQ continued from each seed's COSTA run against CPQ from scratch, on task 3's
# offline data collected like the others). Figures 3a, 6a, 6b and 7 come with compare.sh's
# report (they need adaptation results only). Every stage resumes or is skipped when done.
# Usage: scripts/studies.sh ENV PROFILE SEEDS, e.g. scripts/studies.sh ant-dir demo 1.
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:?usage: scripts/studies.sh ENV PROFILE SEEDS}
profile=${2:?usage: scripts/studies.sh ENV PROFILE SEEDS}
seeds=${3:?usage: scripts/studies.sh ENV PROFILE SEEDS}
cargo build --release --bins
bin=target/release
data=data/$profile/$env
root=runs/$profile/$env
out=reports/studies-$profile-$env
start=$SECONDS
runs=()
for method in costa focal corro pearl; do
  if [ -f "$root/$method/seed0/eval.json" ]; then runs+=("$root/$method/seed0"); fi
done
if [ ${#runs[@]} -eq 0 ]; then
  echo "error: no trained runs under $root (run scripts/compare.sh $env $profile $seeds first)" >&2
  exit 1
fi
$bin/study tsne "${runs[@]}" --behaviour "$data/task0.learner.safetensors" --out "$out/tsne"
if [ "$env" = ant-dir ]; then
  $bin/collect --env ant-dir --task 3 --profile "$profile" --out "$data" --resume
  transfer=()
  for ((seed = 0; seed < seeds; seed++)); do
    $bin/train --env ant-dir --init-from "$root/costa/seed$seed" --tasks 3 --seed "$seed" \
      --data "$data" --out "$root/costa-transfer-task3/seed$seed"
    $bin/train --env ant-dir --profile "$profile" --method vanilla --tasks 3 --seed "$seed" \
      --data "$data" --out "$root/vanilla-task3/seed$seed"
    transfer+=("$root/costa-transfer-task3/seed$seed" "$root/vanilla-task3/seed$seed")
  done
  $bin/study transfer "${transfer[@]}" --out "$out/transfer"
fi
echo "studies: $((SECONDS - start)) s after the build"
