#!/usr/bin/env bash
# Prints the N-th ```bash block of README.md (1: the main job, 2: the test suite), so CI and
# scripts/fresh_check.sh run the README's commands as written, never a copy of them.
set -euo pipefail
cd "$(dirname "$0")/.."
n="${1:?usage: readme_command.sh N}"
cmd=$(awk -v n="$n" '/^```bash$/ { k++; inb = 1; next } /^```/ { inb = 0; next } inb && k == n' README.md)
[ -n "$cmd" ] || { echo "readme_command: README.md has no bash block $n" >&2; exit 1; }
printf '%s\n' "$cmd"
