"""The shipped learned planner, models/gondola-nano, drives `gondola-rt --sim` through the runtime."""

from __future__ import annotations

import json
from pathlib import Path

from gondola_rt.cli import main

BUNDLE = Path(__file__).resolve().parents[1] / "models" / "gondola-nano"


def test_gondola_nano_completes_a_level1_episode(tmp_path, capsys):
    # pick_cube+0 seed 1000: one of the level-1 successes on unseen seeds measured in docs/results.md
    out = tmp_path / "results.json"
    code = main(["--sim", "--planner", str(BUNDLE), "--task", "pick_cube+0", "--seed", "1000", "--episodes", "1",
                 "--cell", "gembench4", "--ac", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"ONNX planner gondola-nano (shipped, {BUNDLE})" in err
    (ep,) = json.loads(out.read_text())["episodes"]
    assert ep["history"] == ["grasp the magenta cube", "move the grasped object up"], ep
    assert ep["success"] and ep["status"] == "success", ep
