#!/usr/bin/env bash
# The smoke pipeline and a digest of what it wrote, for checking that a refactor keeps every
# result bit for bit:
#
#   bash scripts/smoke-digest.sh BIN_DIR OUT_DIR [ISA] > digest.txt   (BIN_DIR: collect, train, adapt)
#   diff before.txt after.txt                                         (no output: identical)
#
# ISA is `compute.isa`: portable (the default, passed as nothing) or native. tests/golden.rs
# compares the default mode's digest with tests/golden/smoke-digest.txt.
#
# It collects CheetahWalk on the smoke profile, trains six methods, adapts three ways, then
# prints one sha256 per file: model, run and result files as they are; learning curves without
# their wall-time columns; datasets through `collect info` (their HDF5 timestamps differ).
set -euo pipefail
bin=$(cd "$1" && pwd)
out=$2
isa=${3:-portable}
set_isa=()
[ "$isa" = portable ] || set_isa=(--set "compute.isa=$isa")
rm -rf "$out"
mkdir -p "$out"
export RAYON_NUM_THREADS=1
"$bin/collect" --env cheetah-walk --profile smoke --seed 0 --out "$out/data" "${set_isa[@]}" > "$out/collect.log" 2>&1
for method in costa focal corro pearl vanilla costa-wo-cc; do
  "$bin/train" --env cheetah-walk --data "$out/data" --profile smoke --method "$method" --seed 0 \
    --out "$out/runs/$method" "${set_isa[@]}" > "$out/train-$method.log" 2>&1
done
"$bin/adapt" --run "$out/runs/costa" --mode sids > "$out/adapt-sids.log" 2>&1
"$bin/adapt" --run "$out/runs/costa" --mode ts > "$out/adapt-ts.log" 2>&1
"$bin/adapt" --run "$out/runs/focal" --mode idaq > "$out/adapt-idaq.log" 2>&1
cd "$out"
find runs data -type f | sort | while read -r f; do
  case "$f" in
    *.lock) ;;
    *.progress.csv)
      sum=$(awk -F, 'NR == 1 { for (i = 1; i <= NF; i++) drop[i] = ($i == "update_seconds" || $i == "seconds" || $i == "rollout_steps_per_s") }
        { line = ""; for (i = 1; i <= NF; i++) if (!drop[i]) line = line "," $i; print line }' "$f" | sha256sum | cut -c1-64)
      echo "$sum  $f" ;;
    *.hdf5)
      sum=$("$bin/collect" info "$f" | sed "s#$PWD##g" | sha256sum | cut -c1-64)
      echo "$sum  $f" ;;
    *) sha256sum "$f" ;;
  esac
done
