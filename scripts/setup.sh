#!/usr/bin/env bash
# Creates .venv and installs gondola-rt into it (editable: the Rust core is built by maturin)
# with the extras named in $GONDOLA_EXTRAS (default: sim,robot,dev). Needs python3 >= 3.10 and cargo.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${GONDOLA_EXTRAS:-sim,robot,dev}"
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (https://rustup.rs) first" >&2; exit 1; }
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
echo "setup: installing gondola-rt[$extras] (builds the Rust core in release mode)"
.venv/bin/python -m pip install --quiet -e ".[$extras]"
echo "setup: done; the command is .venv/bin/gondola-rt"
