#!/usr/bin/env bash
# One CPQ update, ours (`bench cpq`) against PyTorch's (`../shared/bench/cpq_torch.py`), in
# float32 and bf16, alternating, twice each, for 1 and 2 threads at AntDir and CheetahWalk
# sizes, with the paper's and the demo's batch, widths and OOD samples; then CPO's value fitting (`bench value-fit` against cpq_torch.py's `valuefit`) and the
# encoder step (`bench encoder` against bench/encoder_torch.py).
# Comparison only: PyTorch is not part of the product. PyTorch picks its kernels by the CPU,
# so ours run with `--isa native` too (the default, portable, holds oneDNN to AVX2).
# Usage: scripts/bench-vs-torch.sh PYTHON [UPDATES]   (PYTHON: an interpreter with torch)
# DTYPES="fp32" measures float32 alone (on a CPU without bf16 instructions ours runs bf16 as
# float32 and PyTorch emulates it).
set -euo pipefail
cd "$(dirname "$0")/.."
python=${1:?usage: scripts/bench-vs-torch.sh PYTHON [UPDATES]}
updates=${2:-30}
dtypes=${DTYPES:-fp32 bf16}
torch_script=${TORCH_SCRIPT:-../shared/bench/cpq_torch.py}
cargo build --release --bin bench
bench=target/release/bench
# The paper's update (batch 1024, [256, 256, 256], 10 OOD samples), then the demo's (batch 256,
# [256, 256], 4 OOD samples), at AntDir's and CheetahWalk's sizes.
for shape in paper demo; do
  torch_shape=() ours_shape=()
  if [ "$shape" = demo ]; then
    torch_shape=(--batch 256 --hidden 256 256 --ood-samples 4)
    ours_shape=(--batch 256 --hidden 256,256 --ood-samples 4)
  fi
  for sizes in ant-dir cheetah-walk; do
    for threads in 1 2; do
      for round in 1 2; do
        for dtype in $dtypes; do
          echo "round $round: $("$python" "$torch_script" --workloads cpq --threads "$threads" \
            --sizes "$sizes" --dtype "$dtype" --updates "$updates" "${torch_shape[@]}" | sed 's/^/torch /')"
          echo "round $round: $($bench --isa native cpq --threads "$threads" --sizes "$sizes" --precision "$dtype" \
            --updates "$updates" "${ours_shape[@]}" | sed 's/^/ours  /')"
        done
      done
    done
  done
done
for threads in 1 2; do
  for round in 1 2; do
    for dtype in $dtypes; do
      echo "round $round: $("$python" "$torch_script" --workloads valuefit --threads "$threads" \
        --dtype "$dtype" | sed 's/^/torch /')"
      echo "round $round: $($bench --isa native value-fit --threads "$threads" --precision "$dtype" \
        | sed 's/^/ours  /')"
    done
  done
done
for sizes in ant-dir cheetah-walk; do
  for threads in 1 2; do
    for round in 1 2; do
      for dtype in $dtypes; do
        echo "round $round: $("$python" bench/encoder_torch.py --sizes "$sizes" --threads "$threads" \
          --dtype "$dtype" | sed 's/^/torch /')"
        echo "round $round: $($bench --isa native encoder --sizes "$sizes" --threads "$threads" --precision "$dtype" \
          | sed 's/^/ours  /')"
      done
    done
  done
done
