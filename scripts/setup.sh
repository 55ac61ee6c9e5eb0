#!/usr/bin/env bash
# Installs the Debian packages the build and report's plot font need, when missing (idempotent;
# a no-op when present). `--slurm` adds Slurm and munge (the grid's Slurm test, and
# scripts/slurm-local.sh).
set -euo pipefail
packages=(libmujoco-dev libdnnl-dev libclang-dev libhdf5-dev pkg-config fonts-dejavu-core)
[ "${1:-}" = "--slurm" ] && packages+=(slurm-wlm munge)
missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}" >&2
  sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (rustup) first" >&2; exit 1; }
