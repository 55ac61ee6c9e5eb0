#!/usr/bin/env bash
# Runs a grid of many hours from a frozen copy of the binaries, assets and models, so that
# work on the checkout (builds, edits of assets/) neither slows nor changes it, and so that it
# lives outside the work tree. The first call builds and copies; later calls resume with the
# same copy (`grid run` skips what is done), whatever the checkout holds by then.
#
#   bash scripts/grid-frozen.sh GRID STATE_DIR [JOBS]    e.g. paper-cheetah-walk /root/costa-state 2
#
# STATE_DIR gets bin/, home/ (COSTA_HOME: assets/, models/, COMMIT) and the grid's root
# (relative to STATE_DIR); the runner's own lines go to STATE_DIR/GRID.out. It runs in the
# background and survives the shell that started it. `--refresh` as a fourth word copies the
# checkout's binaries and assets again first (results made before and after then come from two
# builds: delete what the new build must redo).
set -euo pipefail
grid=${1:?usage: scripts/grid-frozen.sh GRID STATE_DIR [JOBS] [--refresh]}
state=${2:?usage: scripts/grid-frozen.sh GRID STATE_DIR [JOBS] [--refresh]}
jobs=${3:-2}
cd "$(dirname "$0")/.."
if [ ! -x "$state/bin/grid" ] || [ "${4:-}" = --refresh ]; then
  bash scripts/setup.sh
  cargo build --release --bins
  mkdir -p "$state/bin" "$state/home"
  cp target/release/{grid,collect,train,adapt,report,study,envs,bench} "$state/bin/"
  rm -rf "$state/home/assets" "$state/home/models"
  cp -r assets models "$state/home/"
  git rev-parse HEAD > "$state/home/COMMIT"
fi
[ -f "$state/home/assets/grids/$grid.toml" ] || { echo "grid-frozen: no grid $grid in $state/home/assets/grids" >&2; exit 2; }
cd "$state"
COSTA_HOME="$state/home" nohup setsid "$state/bin/grid" run "$state/home/assets/grids/$grid.toml" \
  --jobs "$jobs" >> "$state/$grid.out" 2>&1 < /dev/null &
echo "grid-frozen: $grid running from $state (binaries of $(cat "$state/home/COMMIT")); log $state/$grid.out"
