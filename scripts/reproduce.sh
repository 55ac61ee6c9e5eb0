#!/usr/bin/env bash
# The paper's protocol for one env: every method of Tables 1 and 2 on `paper`-profile datasets,
# 5 seeds by default, through scripts/compare.sh, then the studies of scripts/studies.sh (the
# t-SNE of embeddings; on AntDir the transfer to unseen task 3, in place of a zero-shot
# adaptation, which compare.sh's report keeps as an extra). Both resume every stage, so an
# interrupted reproduction continues where it stopped. Usage: scripts/reproduce.sh ENV [SEEDS].
set -euo pipefail
cd "$(dirname "$0")/.."
env=${1:?usage: scripts/reproduce.sh ENV [SEEDS]}
seeds=${2:-5}
bash scripts/compare.sh "$env" paper "$seeds"
exec bash scripts/studies.sh "$env" paper "$seeds"
