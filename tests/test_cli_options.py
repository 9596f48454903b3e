"""The command line's rough edges: --cell/--cams, results files that are never overwritten or lost,
--resume after a real interruption, provenance, --version and did-you-mean, counts, --device.

Episodes are short: push_button+0 on the gembench4 cell with a low --max-steps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gondola_rt.cli import main

REPO = Path(__file__).resolve().parents[1]
CHEAP = ["--sim", "--task", "push_button+0", "--cell", "gembench4", "--max-steps", "3", "--planner", "oracle"]


def _error(capsys, argv) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


# --- --cell and --cams ------------------------------------------------------------------------------


def test_sim_takes_its_cell_from_cell_and_its_cameras_from_cams(capsys, tmp_path):
    import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
    from gondola_rt.record import find_episodes, load_episode

    out = tmp_path / "r.json"
    assert main([*CHEAP, "--cams", "2", "--record", str(tmp_path / "rec"), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["config"]["cell"].endswith("cell_gembench4.json") and doc["config"]["cell_option"] == "gembench4"
    assert doc["config"]["cameras"] == ["front", "left_shoulder"]
    (ep_dir,) = find_episodes(tmp_path / "rec")
    depth = load_episode(ep_dir).steps[0].arrays()["depth"]
    assert depth.shape == (2, 256, 256)  # two of gembench4's four 256x256 views were rendered


@pytest.mark.parametrize("argv, message", [
    (["--sim", "--cams", "gembench4"], "argument --cams: 'gembench4' is a cell, not a camera count: use --cell gembench4"),
    (["--sim", "--cams", "robot/cell_d435x3.json"], "use --cell robot/cell_d435x3.json"),
    (["--sim", "--cell", "gembench4", "--cams", "5"], "--cams 5 disagrees with --cell gembench4: that cell has 4 cameras"),
    (["--robot", "ur5", "--cell", "gembench4", "--cams", "5"], "--cams 5 disagrees with --cell gembench4"),
    (["--sim", "--cell", "d435x4"], "--cell 'd435x4': unknown cell 'd435x4'"),
    (["--cell", "gembench4"], "--cell needs --sim or --robot"),
    (["--cams", "2"], "--cams needs --sim or --robot"),
    (["--cell", "gembench4", "fusion-demo"], "--cell has no effect with the 'fusion-demo' subcommand"),
    (["--cell", "gembench4", "calibrate"], "'calibrate' has its own: put it after the subcommand"),
    (["--sim", "--list-tasks", "--task", "pick_cube+0"], "--task has no effect with it"),
    (["--sim", "--resume", "--overwrite"], "--resume and --overwrite contradict each other"),
    (["--robot", "ur5", "--resume"], "--resume is a --sim option"),
])
def test_option_combinations_without_effect_are_errors(capsys, argv, message):
    assert message in _error(capsys, argv)


# --- results files -------------------------------------------------------------------------------------


def test_unwritable_out_or_record_fails_before_the_first_episode(capsys, tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for opt, value in (("--out", blocker / "r.json"), ("--record", blocker / "rec")):
        msg = _error(capsys, [*CHEAP, opt, str(value)])
        assert f"{opt} " in msg and "cannot write into" in msg and str(blocker) in msg
    assert "[1/1]" not in capsys.readouterr().err


def test_an_existing_results_file_needs_overwrite(capsys, tmp_path):
    out = tmp_path / "r.json"
    out.write_text("{}")
    msg = _error(capsys, [*CHEAP, "--out", str(out)])
    assert f"--out {str(out)!r} exists; pass --overwrite" in msg
    assert out.read_text() == "{}"
    assert main([*CHEAP, "--out", str(out), "--overwrite"]) == 0
    assert len(json.loads(out.read_text())["episodes"]) == 1


def test_the_default_results_file_is_never_overwritten(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(CHEAP) == 0
    assert main(CHEAP) == 0
    err = capsys.readouterr().err
    assert "results/sim_results.json exists: writing the results to results/sim_results_2.json" in err
    assert sorted(p.name for p in (tmp_path / "results").glob("*.json")) == ["sim_results.json", "sim_results_2.json"]


def _episode_lines(log: Path) -> list[dict]:
    if not log.exists():
        return []
    lines = []
    for raw in log.read_text().splitlines():
        try:
            obj = json.loads(raw)
        except json.JSONDecodeError:  # being written
            continue
        if "episode" in obj:
            lines.append(obj["episode"])
    return lines


def test_ctrl_c_during_jobs_keeps_the_finished_episodes_and_resume_runs_only_the_rest(capsys, tmp_path):
    out = tmp_path / "r.json"
    log = tmp_path / "r.episodes.jsonl"
    argv = [*CHEAP, "--episodes", "4", "--ac", "1,5", "--jobs", "2", "--out", str(out)]  # 8 episodes
    proc = subprocess.Popen([sys.executable, "-m", "gondola_rt.cli", *argv], cwd=REPO, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        while not _episode_lines(log) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C: the whole process group, workers included
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    finished = [e for e in _episode_lines(log) if e["status"] != "error"]
    assert 1 <= len(finished) < 8, err
    doc = json.loads(out.read_text())
    assert doc["interrupted"] and len([e for e in doc["episodes"] if e["status"] != "error"]) == len(finished)

    assert main([*argv, "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"{len(finished)} of 8 episodes finished, running the other {8 - len(finished)}" in err
    assert err.count(": SUCCESS in ") == 8 - len(finished)  # only the rest ran
    doc = json.loads(out.read_text())
    keys = [(e["seed"], e["action_chunk"]) for e in doc["episodes"]]
    assert sorted(keys) == sorted((s, ac) for s in range(4) for ac in (1, 5))
    assert len(set(keys)) == 8 and not doc["interrupted"] and doc["resumed_episodes"] == len(finished)


def test_resume_refuses_other_settings_and_names_them(capsys, tmp_path):
    out = tmp_path / "r.json"
    assert main([*CHEAP, "--out", str(out)]) == 0
    msg = _error(capsys, [*CHEAP, "--max-steps", "4", "--out", str(out), "--resume"])
    assert "--resume:" in msg and "max_steps: 3 in the log, 4 now" in msg and "--overwrite" in msg
    msg = _error(capsys, [*CHEAP, "--cams", "1", "--out", str(out), "--resume"])
    assert "cameras: ['front', 'left_shoulder', 'right_shoulder', 'wrist'] in the log, ['front'] now" in msg
    # the same settings: nothing left to run, the results are rebuilt from the log
    assert main([*CHEAP, "--out", str(out), "--resume"]) == 0
    assert "1 of 1 episodes finished, running the other 0" in capsys.readouterr().err


def test_a_torn_last_log_line_is_dropped(tmp_path):
    from gondola_rt.util.results_log import ResultsLog, read_log

    log = ResultsLog(tmp_path / "x.episodes.jsonl", {"max_steps": 3}, fresh=True)
    log.append({"task": "t", "seed": 1, "action_chunk": 1, "status": "success"})
    log.close()
    with open(tmp_path / "x.episodes.jsonl", "a") as f:
        f.write('{"episode": {"task": "t", "se')
    settings, episodes = read_log(tmp_path / "x.episodes.jsonl")
    assert settings == {"max_steps": 3} and list(episodes) == [("t", 1, 1)]


# --- provenance ---------------------------------------------------------------------------------------


def test_results_carry_their_provenance(capsys, tmp_path):
    import onnxruntime as ort

    import gondola_rt

    out = tmp_path / "r.json"
    argv = [*CHEAP, "--out", str(out)]
    assert main(argv) == 0
    p = json.loads(out.read_text())["provenance"]
    assert p["gondola_rt"]["version"] == gondola_rt.__version__
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    assert p["gondola_rt"]["commit"] == head and isinstance(p["gondola_rt"]["dirty"], bool)
    assert p["command"] == ["gondola-rt", *argv]
    assert set(p["cpu"]["simd"]) == {"avx2", "fma", "avx512f", "avx512_vnni", "amx"}
    assert all(isinstance(v, bool) for v in p["cpu"]["simd"].values()) and p["cpu"]["model"]
    assert isinstance(p["cpu"]["int4_kernels_fast_path"], bool)
    assert p["threads"]["jobs"] == 1 and p["threads"]["fusion_threads_per_worker"] >= 1
    assert p["python"]["version"] == ".".join(map(str, sys.version_info[:3]))
    assert p["onnxruntime"]["version"] == ort.__version__ and p["bundles"] == {}


def test_git_state_outside_a_checkout_is_none(tmp_path):
    from gondola_rt.util.provenance import git_state

    assert git_state(tmp_path) == {"commit": None, "dirty": None}


# --- --version, did-you-mean ------------------------------------------------------------------------------


def test_version(capsys):
    import gondola_rt

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.startswith(f"gondola-rt {gondola_rt.__version__}")


@pytest.mark.parametrize("argv, message", [
    (["--sim", "--tsk", "pick_cube+0"], "unknown option --tsk (did you mean --task?)"),
    (["--sim", "--task", "pick_cube+0", "--epsiodes=2"], "unknown option --epsiodes (did you mean --episodes?)"),
    (["calibrate", "--posess", "3"], "did you mean --poses?"),
    (["fusion-dem"], "(did you mean 'fusion-demo'?)"),
    (["--sim", "--task", "pick_cub"], "unknown task(s) 'pick_cub' (did you mean 'pick_cube+0'?)"),
    (["--sim", "--level", "L2"], "--level 'L2': levels are 1, 2, 3, 4 (did you mean '2'?)"),
    (["--sim", "--planner", "oracel"], "(did you mean 'oracle'?)"),
    (["--robot", "ur", "--check"], "only 'ur5' is supported (did you mean 'ur5'?)"),
    (["--robot", "ur5", "--sim-cell", "--task", "push_buton+0"], "(did you mean 'push_button+0'"),
])
def test_did_you_mean(capsys, argv, message):
    assert message in _error(capsys, argv)


# --- counts ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["fusion-demo", "--threads", "-3"], "argument --threads: expected 0 (all cores) or 1.."),
    (["fusion-demo", "--threads", "2000"], "got 2000"),
    (["fusion-demo", "--threads", "two"], "argument --threads: expected an integer, got 'two'"),
    (["--sim", "--jobs", "2000"], "argument --jobs: expected 1.."),
    (["--robot", "ur5", "--gripper-port", "70000"], "expected a TCP port 1..65535"),
])
def test_counts_are_checked(capsys, argv, message):
    assert message in _error(capsys, argv)


def test_fusion_params_reject_bad_thread_counts():
    from gondola_rt.util.counts import max_count
    from gondola_rt.fusion import FusionParams

    box = ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), 0.0)
    for bad in (-1, max_count() + 1, 257, 2.5, True):
        with pytest.raises(ValueError, match="FusionParams.num_threads: expected 0 \\(all cores\\) or 1.."):
            FusionParams(*box, num_threads=bad)
    with pytest.raises(ValueError, match="FusionParams.max_points: expected a positive integer"):
        FusionParams(*box, max_points=0)
    assert FusionParams(*box, num_threads=max_count()).num_threads == max_count()


# --- --device -----------------------------------------------------------------------------------------------


@pytest.fixture
def synth(tmp_path):
    sys.path.insert(0, str(REPO / "tests"))
    try:
        import synthetic_bundle as sb
    finally:
        sys.path.remove(str(REPO / "tests"))
    return sb.build(tmp_path / "b")


def _missing_device() -> tuple[str, str]:
    import onnxruntime as ort

    from gondola_rt.bundle.providers import DEVICES

    have = ort.get_available_providers()
    missing = [(d, pkg) for d, (ep, pkg) in DEVICES.items() if d in ("cuda", "openvino", "directml") and ep not in have]
    assert missing, f"this onnxruntime build has CUDA, OpenVINO and DirectML ({have})"
    return missing[0]


def test_device_that_this_build_lacks_names_the_package(capsys, synth, tmp_path):
    device, package = _missing_device()
    for argv in (["--sim", "--planner", str(synth.root), "--task", "push_button+0", "--out", str(tmp_path / "r.json")],
                 ["--robot", "ur5", "--host", "127.0.0.1", "--planner", str(synth.root), "--instruction", "x"]):
        msg = _error(capsys, [*argv, "--device", device])
        assert f"--device {device}:" in msg and "is not available in this onnxruntime build" in msg
        assert f"pip install {package.split()[0]}" in msg
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("argv, message", [
    (["--sim", "--planner", "oracle", "--device", "cpu"], "--device cpu has no effect: the oracle planner and the geometric policy"),
    (["--robot", "ur5", "--device", "cpu"], "--device cpu has no effect without --planner BUNDLE"),
    (["--robot", "ur5", "--device", "cpu", "--check"], "--device cpu has no effect with --check"),
])
def test_device_without_a_model_is_an_error(capsys, argv, message):
    assert message in _error(capsys, argv)


def test_device_reaches_the_sessions_and_the_provenance(capsys, synth, tmp_path):
    from gondola_rt.util.provenance import bundle_sha256

    out = tmp_path / "r.json"
    assert main(["--sim", "--planner", str(synth.root), "--device", "cpu", "--task", "push_button+0", "--cell",
                 "gembench4", "--max-steps", "1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "execution providers (argument: CPUExecutionProvider)" in err and "--device cpu" in err
    doc = json.loads(out.read_text())
    p = doc["provenance"]
    assert p["device"] == "cpu" and doc["config"]["device"] == "cpu"
    assert p["onnxruntime"]["used"]["llm"] == ["CPUExecutionProvider"]
    assert set(p["onnxruntime"]["used"]) >= {"vision", "llm", "sam2_encoder", "sam2_decoder"}
    assert p["bundles"]["planner"] == {"path": str(synth.root), "sha256": bundle_sha256(synth.root)}
    assert len(p["bundles"]["planner"]["sha256"]) == 64
    assert doc["episodes"][0]["providers"]["llm"] == ["CPUExecutionProvider"]


@pytest.mark.parametrize("value", ["2000", "-3", "many"])
def test_a_bad_thread_count_in_the_environment_is_a_clear_error(capsys, monkeypatch, value):
    monkeypatch.setenv("RAYON_NUM_THREADS", value)
    assert f"environment variable RAYON_NUM_THREADS={value}: expected 0 (the Rust core's default) or 1.." in _error(
        capsys, ["fusion-demo"])


def test_onnx_session_thread_counts_are_checked():
    from gondola_rt.bundle import session_options
    from gondola_rt.util.counts import max_count

    assert session_options(max_count()).intra_op_num_threads == max_count()
    for bad in (0, -3, max_count() + 1):
        with pytest.raises(ValueError, match=r"num_threads \(onnxruntime intra-op threads\): expected 1\.\."):
            session_options(bad)


def test_resume_with_record_runs_the_missing_episodes_and_refuses_a_partial_recording(capsys, tmp_path):
    rec = tmp_path / "rec"
    assert main([*CHEAP, "--record", str(rec)]) == 0  # seed 0; results in rec/results.json
    partial = rec / "push_button+0" / "seed0001_ac1"
    partial.mkdir(parents=True)
    (partial / "episode.jsonl").write_text('{"type": "begin"}\n')  # seed 1 was cut off while recording
    msg = _error(capsys, [*CHEAP, "--episodes", "2", "--record", str(rec), "--resume"])
    assert f"{partial} holds a recording of push_button+0 seed 1 AC=1, an episode --resume runs again" in msg
    assert f"remove {partial} to run it again" in msg
    (partial / "episode.jsonl").unlink()
    partial.rmdir()
    assert main([*CHEAP, "--episodes", "2", "--record", str(rec), "--resume"]) == 0
    err = capsys.readouterr().err
    assert "1 of 2 episodes finished, running the other 1" in err and "[2/2] push_button+0 seed 1" in err
    doc = json.loads((rec / "results.json").read_text())
    assert [e["seed"] for e in doc["episodes"]] == [0, 1] and doc["resumed_episodes"] == 1


def test_a_missing_shipped_planner_is_a_clear_error(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("GONDOLA_MODELS", str(tmp_path))
    msg = _error(capsys, ["--sim", "--out", str(tmp_path / "r.json")])
    assert "--planner nano (the default): the shipped planner 'nano' is not in $GONDOLA_MODELS" in msg
    assert f"{tmp_path / 'gondola-nano'} has no manifest.json" in msg and "--planner oracle" in msg
    assert not (tmp_path / "r.json").exists()


def test_the_shipped_planner_on_another_cell_says_it_was_trained_elsewhere(capsys, tmp_path):
    from gondola_rt.models import SHIPPED

    out = tmp_path / "r.json"
    assert main(["--sim", "--planner", "nano", "--cell", "d435x3", "--task", "push_button+0", "--max-steps", "1",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"was trained on the {SHIPPED['nano'].cell} cell's cameras only; on --cell d435x3" in err
    assert json.loads(out.read_text())["config"]["cell_option"] == "d435x3"


def test_the_shipped_policy_by_name(capsys, tmp_path):
    from gondola_rt.models import SHIPPED, models_dir

    out = tmp_path / "r.json"
    assert main(["--sim", "--planner", "oracle", "--policy", "lotus", "--task", "push_button+0", "--max-steps", "1",
                 "--out", str(out)]) == 0
    assert "ONNX policy lotus-nano (shipped" in capsys.readouterr().err
    config = json.loads(out.read_text())["config"]
    lotus = SHIPPED["lotus"]
    assert Path(config["policy"]).resolve() == (models_dir() / lotus.folder).resolve()
    assert config["cell_option"] == lotus.cell  # its training cell, as for the shipped planner
