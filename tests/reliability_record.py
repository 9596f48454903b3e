"""Counts from the reliability tests, one JSON file per row of docs/reliability.md, which
scripts/reliability_table.py turns into that table."""

from __future__ import annotations

import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def out_dir() -> Path:
    return Path(os.environ.get("GONDOLA_RELIABILITY_DIR", ROOT / "results" / "reliability"))


def record(row: str, *, tried: str, cases: int, outcome: str, failures: int, **extra) -> None:
    """Write one row's counts (overwrites the row's previous run)."""
    d = out_dir()
    d.mkdir(parents=True, exist_ok=True)
    data = {"row": row, "tried": tried, "cases": cases, "outcome": outcome, "failures": failures, **extra}
    (d / f"{row}.json").write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
