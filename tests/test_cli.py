"""`gondola-rt --sim`: a tiny run writes valid JSON; bad options are one clear error each."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gondola_rt.cli import main


def _error(capsys, argv):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


def test_help_describes_what_exists(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--sim", "--task", "--level", "--episodes", "--seed", "--planner", "--policy", "--ac", "--cams",
                "--cell", "--device", "--record", "--out", "--overwrite", "--resume", "--jobs", "--version",
                "fusion-demo"):
        assert opt in out
    for opt in ("--robot", "--check", "--dry-run", "--sim-cell", "--instruction", "--gripper-port"):
        assert opt in out
    # the real cell's planner is named as what it is: a bundle from export/to_onnx.py
    assert "--planner BUNDLE" in out and "export/to_onnx.py" in out


def test_help_needs_no_pybullet():
    code = ("import sys; from gondola_rt.cli import main\n"
            "try: main(['--help'])\nexcept SystemExit: pass\n"
            "assert 'pybullet' not in sys.modules and 'gondola_rt._core' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--task", "pick_cube+0"], "--task needs --sim"),
        (["--episodes", "3"], "--episodes needs --sim"),
        (["--policy", "geometric", "--seed", "4"], "--seed needs --sim"),
        (["--planner", "oracle"], "--planner needs --sim"),
        (["--sim", "--task", "pick_cub+0"], "--task: unknown task(s) 'pick_cub+0' (did you mean 'pick_cube+0'"),
        (["--sim", "--task", "pick_cube+0,nope"], "unknown task(s) 'nope'"),
        (["--sim", "--level", "5"], "--level '5': levels are 1, 2, 3, 4"),
        (["--sim", "--ac", "3"], "--ac '3': the action chunk is 1"),
        (["--sim", "--ac", "1,x"], "--ac 'x'"),
        (["--sim", "--planner", "bundles/gondola-2b"], "--planner 'bundles/gondola-2b': neither 'nano', 'oracle' nor a model bundle directory"),
        (["--sim", "--policy", "policy.onnx"], "--policy 'policy.onnx': the learned ONNX policy"),
        (["--sim", "--cell", "d435x4"], "--cell 'd435x4': unknown cell 'd435x4'"),
        (["--sim", "--episodes", "0"], "argument --episodes: expected a positive integer, got 0"),
        (["--sim", "--jobs", "two"], "argument --jobs: expected a positive integer, got 'two'"),
        (["--sim", "fusion-demo"], "--sim cannot be combined with the 'fusion-demo' subcommand"),
    ],
)
def test_bad_options_are_clear_errors(capsys, argv, message):
    assert message in _error(capsys, argv)


def test_out_must_not_be_a_directory(capsys, tmp_path):
    assert f"--out {str(tmp_path)!r} is a directory" in _error(capsys, ["--sim", "--out", str(tmp_path)])


def test_record_refuses_to_overwrite(capsys, tmp_path):
    ep = tmp_path / "push_button+0" / "seed0002_ac1"
    ep.mkdir(parents=True)
    (ep / "episode.jsonl").write_text("{}\n")
    msg = _error(capsys, ["--sim", "--task", "push_button+0", "--seed", "2", "--record", str(tmp_path)])
    assert "already holds a recording of push_button+0 seed 2 AC=1" in msg


def test_list_tasks(capsys):
    assert main(["--sim", "--list-tasks"]) == 0
    out = capsys.readouterr().out
    assert "L1  pick_cube+0" in out and "L1  open_drawer+0" in out


def test_tiny_run_writes_valid_json(capsys, tmp_path):
    import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
    import gondola_rt._core  # noqa: F401  (a missing extra is a failure, not a skip)
    out = tmp_path / "r" / "results.json"
    rc = main(["--sim", "--task", "push_button+0", "--cell", "gembench4", "--ac", "1,5", "--seed", "3",
               "--planner", "oracle", "--out", str(out)])
    assert rc == 0
    captured = capsys.readouterr()
    assert "push_button+0 seed 3 AC=1: SUCCESS" in captured.err and "AC=5" in captured.err
    assert "level 1 (1 task)" in captured.out and "observe" in captured.out
    doc = json.loads(out.read_text())
    assert doc["format"] == "gondola-rt-sim-results/2" and not doc["interrupted"]
    assert doc["config"]["tasks"] == ["push_button+0"] and doc["config"]["action_chunks"] == [1, 5]
    assert doc["config"]["cell_option"] == "gembench4" and doc["config"]["planner"] == "oracle"
    assert [(e["seed"], e["action_chunk"], e["success"]) for e in doc["episodes"]] == [(3, 1, True), (3, 5, True)]
    assert set(doc["summary"]) == {"1", "5"}
    assert doc["summary"]["1"]["levels"]["1"]["success_rate"] == 1.0
    assert set(doc["summary"]["5"]["all"]["step_ms"]) == {"observe", "plan", "fuse", "policy", "execute"}


def test_demo_runs_one_episode_per_level(capsys, tmp_path):
    """What CI runs: `gondola-rt --sim` with no task or level (here on the faster camera layout)."""
    import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
    import gondola_rt._core  # noqa: F401  (a missing extra is a failure, not a skip)
    from gondola_rt.sim.tasks import all_tasks

    from gondola_rt.models import SHIPPED, models_dir

    out = tmp_path / "demo.json"
    assert main(["--sim", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "demo (no --task or --level given)" in captured.err
    assert "ONNX planner gondola-nano (shipped" in captured.err
    doc = json.loads(out.read_text())
    levels = sorted({t.level for t in all_tasks().values()})
    assert doc["config"]["demo"] and sorted(doc["config"]["levels"].values()) == levels
    assert doc["config"]["action_chunks"] == [1, 5]
    # the default planner is the shipped bundle, on the cell it was trained on
    nano = SHIPPED["nano"]
    assert Path(doc["config"]["planner"]).resolve() == (models_dir() / nano.folder).resolve()
    assert doc["config"]["cell_option"] == nano.cell
    assert len(doc["episodes"]) == 2 * len(levels) and all(e["status"] != "error" for e in doc["episodes"])
    # the oracle ran the same episodes beside it, and the comparison table says so
    ref = doc["oracle_reference"]
    key = [(e["task"], e["seed"], e["action_chunk"]) for e in doc["episodes"]]
    assert [(e["task"], e["seed"], e["action_chunk"]) for e in ref["episodes"]] == key
    assert ref["summary"]["1"]["all"]["episodes"] == len(levels)
    assert "oracle (same episodes)" in captured.out and "gondola-nano" in captured.out


def test_robot_check_reports_every_part_and_fails(capsys):
    # Loopback only: nothing listens on these ports, and no RealSense is attached.
    rc = main(["--robot", "ur5", "--cams", "3", "--check", "--host", "127.0.0.1", "--gripper-host", "127.0.0.1"])
    out = capsys.readouterr().out
    assert rc == 1
    for name in ("robot.rtde", "robot.dashboard", "gripper", "camera.front_left", "camera.overhead"):
        assert f"FAIL  {name}" in out
    assert out.strip().splitlines()[-1].startswith("preflight: ")


@pytest.mark.parametrize("extra", [[], ["--dry-run"], ["--instruction", "pick up the cube"]])
def test_robot_run_without_a_bundle_refuses_before_touching_a_device(capsys, extra):
    # 127.0.0.1 with nothing listening: a connection attempt would fail differently
    assert main(["--robot", "ur5", "--host", "127.0.0.1", "--gripper-host", "127.0.0.1", *extra]) == 2
    out = capsys.readouterr().out
    assert "needs the Gondola planner from a model bundle: --planner BUNDLE" in out
    assert "export/to_onnx.py" in out


@pytest.mark.parametrize("argv, message", [
    (["--robot", "ur5", "--cams", "7"], "has 3 cameras"),
    (["--robot", "kuka"], "only 'ur5'"),
    (["--check"], "--check needs --robot"),
    (["--robot", "ur5", "--sim"], "exclusive"),
    (["--dry-run"], "--dry-run needs --robot"),
    (["--sim-cell", "--task", "pick_cube+0"], "--sim-cell needs --robot"),
    (["--robot", "ur5", "--host", "127.0.0.1", "--task", "pick_cube+0"], "--task with --robot needs --sim-cell"),
    (["--robot", "ur5", "--host", "127.0.0.1", "--sim-cell"], "--sim-cell runs one task: give --task NAME"),
    (["--robot", "ur5", "--sim-cell", "--task", "nope"], "--task 'nope': unknown task"),
    (["--robot", "ur5", "--host", "127.0.0.1", "--planner", "/nonexistent/bundle"], "no such bundle directory"),
    (["--robot", "ur5", "--host", "127.0.0.1", "--planner", "."], "--planner '.': "),  # not a bundle: no manifest
    (["--robot", "ur5", "--host", "127.0.0.1", "--ac", "1,5"], "--ac with --robot takes one value"),
    (["--robot", "ur5", "--host", "127.0.0.1", "--episodes", "3"], "--episodes is a --sim option"),
])
def test_robot_option_errors(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
