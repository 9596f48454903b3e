"""The ONNX planner of an exported tiny bundle inside the runtime: `gondola-rt --sim --planner BUNDLE`
runs an episode to a clean safe stop (random weights write no valid plan), and planning imports
neither torch nor the onnx package."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from gondola_rt.cli import main

REPO = Path(__file__).resolve().parents[2]


def test_sim_with_the_onnx_planner_ends_in_a_safe_stop(tiny_bundle, tmp_path, capsys):
    bundle = tiny_bundle("tiny-a", "fp32")
    out = tmp_path / "results.json"
    code = main(["--sim", "--planner", str(bundle), "--task", "pick_cube+0", "--episodes", "1", "--cell", "gembench4",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"ONNX planner {bundle}" in err and "llm: CPUExecutionProvider" in err
    doc = json.loads(out.read_text())
    assert doc["config"]["planner"] == str(bundle)
    (ep,) = doc["episodes"]
    assert ep["status"] == "safe_stop" and not ep["success"], ep
    assert "2 planning attempts failed" in ep["reason"] and "plan parse failure" in ep["reason"]
    assert ep["num_steps"] == 1 and ep["failed_steps"] == 1
    assert ep["stage_ms"]["plan"] > 0 and ep["stage_ms"]["execute"] == 0


def test_planning_imports_no_torch(tiny_bundle):
    bundle = tiny_bundle("tiny-a", "fp32")
    code = f"""
import sys
import numpy as np
from gondola_rt.bundle import load_bundle
from gondola_rt.interfaces import Observation
from gondola_rt.loop.plan_text import PlanParseError
from gondola_rt.planner.onnx_planner import OnnxPlanner

load_bundle({str(bundle)!r}, num_threads=1)
p = OnnxPlanner({str(bundle)!r}, max_new_tokens=8, num_threads=1)
k, h, w = 3, 48, 64
rgb = np.random.default_rng(0).integers(0, 256, (k, h, w, 3), dtype=np.uint8)
obs = Observation(rgb=rgb, depth=np.zeros((k, h, w), np.float32), intrinsics=np.zeros((k, 4)),
                  world_from_camera=np.tile(np.eye(4), (k, 1, 1)), world_from_link=np.zeros((0, 4, 4)),
                  joints=np.zeros(6), gripper_width=0.0, timestamp=0.0)
try:
    p.plan("put the red cube in the blue bowl", [], obs)
except PlanParseError:
    pass
assert p.last_stats.new_tokens >= 1
masks = p.segment(rgb, np.ones((1, p.manifest.llm.hidden_size), np.float32))
assert masks.shape == (1, k, h, w)
bad = sorted(m for m in ("torch", "transformers", "sam2", "onnx", "torchvision") if m in sys.modules)
assert not bad, bad
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
