"""The whole Gondola system learned: the shipped planner (models/gondola-nano) feeding the shipped
3D-LOTUS++ policy (models/lotus-nano), both chosen by name as a user of a fresh clone would."""

from __future__ import annotations

import json
from pathlib import Path

from gondola_rt.cli import main
from gondola_rt.models import SHIPPED, models_dir


def test_the_shipped_planner_and_policy_complete_a_level1_episode(tmp_path, capsys):
    # pick_cube+0 seed 1000 at AC=1: one of the learned system's level-1 successes on unseen seeds
    # in docs/results.md (the planner names the cube, the policy grasps and lifts it)
    out = tmp_path / "results.json"
    code = main(["--sim", "--policy", "lotus", "--task", "pick_cube+0", "--seed", "1000", "--episodes", "1",
                 "--ac", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "ONNX planner gondola-nano (shipped" in err and "ONNX policy lotus-nano (shipped" in err, err
    doc = json.loads(out.read_text())
    for what, name in (("planner", "nano"), ("policy", "lotus")):
        assert Path(doc["config"][what]).resolve() == (models_dir() / SHIPPED[name].folder).resolve(), doc["config"]
    (ep,) = doc["episodes"]
    assert ep["history"] == ["grasp the magenta cube", "move the grasped object up"], ep
    assert ep["success"] and ep["status"] == "success", ep
    assert ep["providers"]["policy"] == ["CPUExecutionProvider"], ep
