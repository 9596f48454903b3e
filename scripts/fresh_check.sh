#!/usr/bin/env bash
# Proves the README's two commands on this machine as a newcomer would meet them: a fresh clone of
# HEAD in a temporary folder (a new .venv, a new Rust target directory, no pip cache), the system
# library check of scripts/setup.sh, then the main job and the whole test suite (.ci/run).
#   bash scripts/fresh_check.sh [--keep]     --keep leaves the clone for a look afterwards
set -euo pipefail
cd "$(dirname "$0")/.."
keep=0
[ "${1:-}" = "--keep" ] && keep=1
work=$(mktemp -d -t gondola-fresh-XXXXXX)
[ $keep = 1 ] || trap 'rm -rf "$work"' EXIT
git clone --quiet "$(pwd)" "$work/gondola-rt"
cd "$work/gondola-rt"
echo "fresh_check: clone of $(git rev-parse --short HEAD) in $work/gondola-rt"
unset CARGO_TARGET_DIR VIRTUAL_ENV
PIP_NO_CACHE_DIR=1 bash .ci/run
echo "fresh_check: both README commands passed on $(uname -m), $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)"
