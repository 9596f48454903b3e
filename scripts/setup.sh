#!/usr/bin/env bash
# Creates .venv and installs gondola-rt into it (editable: the Rust core is built by maturin).
#   bash scripts/setup.sh                      extras sim,robot,dev (the runtime, the stand-in, the tests' tools)
#   bash scripts/setup.sh --extras LIST        e.g. sim,robot,export,dev (export = torch + the exporter's stack)
# $GONDOLA_EXTRAS sets the default list. Needs python3 >= 3.10 and cargo.
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${GONDOLA_EXTRAS:-sim,robot,dev}"
while [ $# -gt 0 ]; do
  case "$1" in
    --extras) extras="${2:?--extras needs a comma-separated list}"; shift 2 ;;
    --extras=*) extras="${1#--extras=}"; shift ;;
    *) echo "setup: unknown option $1 (use --extras LIST)" >&2; exit 2 ;;
  esac
done
command -v cargo >/dev/null || { echo "setup: cargo not found; install Rust (https://rustup.rs) first" >&2; exit 1; }

# System libraries that the extras' wheels load at import time (pip cannot install them):
# pyrealsense2 (robot) and open3d (bench) link libusb-1.0; open3d also needs libGL and libgomp.
has_lib() { { ldconfig -p 2>/dev/null || /sbin/ldconfig -p 2>/dev/null; } | grep -q "$1"; }
missing=()
case ",$extras," in *,robot,*|*,bench,*) has_lib 'libusb-1\.0\.so\.0' || missing+=(libusb-1.0-0) ;; esac
case ",$extras," in *,bench,*)
  has_lib 'libGL\.so\.1' || missing+=(libgl1)
  has_lib 'libgomp\.so\.1' || missing+=(libgomp1) ;;
esac
if [ ${#missing[@]} -gt 0 ]; then
  install=(apt-get install -y -qq "${missing[@]}")
  if command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
    echo "setup: installing system libraries: ${missing[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive "${install[@]}" >/dev/null
  elif command -v apt-get >/dev/null && command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
    echo "setup: installing system libraries with sudo: ${missing[*]}"
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive "${install[@]}" >/dev/null
  else
    echo "setup: the extras [$extras] need system libraries that are missing: ${missing[*]}" >&2
    echo "setup: install them, then run setup again: sudo apt-get install -y ${missing[*]}" >&2
    echo "setup: (other distributions: their libusb-1.0 / libGL / libgomp packages)" >&2
    exit 1
  fi
fi
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  python3 -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
echo "setup: installing gondola-rt[$extras] (builds the Rust core in release mode)"
.venv/bin/python -m pip install --quiet -e ".[$extras]"
case ",$extras," in
  *,export,*)
    # sam2 ships as an sdist whose build requires torch: build it against the torch just installed
    # (no isolation, so pip does not fetch a second torch) and skip its optional CUDA extension.
    if ! .venv/bin/python -c "import sam2" 2>/dev/null; then
      echo "setup: installing sam2 1.1.0 (export extra)"
      .venv/bin/python -m pip install --quiet "setuptools>=70" wheel
      SAM2_BUILD_CUDA=0 .venv/bin/python -m pip install --quiet --no-build-isolation "sam2==1.1.0"
    fi
    ;;
esac
echo "setup: done; the command is .venv/bin/gondola-rt"
