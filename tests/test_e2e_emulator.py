"""End to end: `gondola-rt --robot ur5 --sim-cell` runs an L1 task with the arm driven through the
REAL ur_rtde client against the UR controller emulator and the gripper through the RG6 Modbus
driver against the RG6 emulator; the pybullet cell follows them, its cameras and the oracle
planner close the loop, and the episode is recorded.

Loopback only: every run passes 127.0.0.1 hosts (and --sim-cell refuses anything else). The
emulator (tests/peers/ur_emulator.py, kinematic backend) runs as a subprocess on the fixed UR ports,
taken in turn through its file lock. Nothing skips: without ur_rtde, pybullet or the Rust core the
tests fail. Each test is bounded (a timer kills the emulator, which unblocks any client call, then
SIGALRM fails the test).
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import ur_emulator as emu_mod  # noqa: E402
from rg6_server import RG6Server  # noqa: E402

from gondola_rt.cell import kinematics as kin  # noqa: E402
from gondola_rt.cell import load_cell  # noqa: E402
from gondola_rt.cli import main  # noqa: E402
from gondola_rt.record import load_episode  # noqa: E402

HOST = emu_mod.LOOPBACK
TASK, CELL, AC = "pick_cube+0", "gembench4", "5"  # the quickest grasp task: 2 loop steps at AC=5
CUBE_MM = 40.0
TEST_LIMIT_S = 60.0


def _need_clients() -> None:
    try:
        import pybullet  # noqa: F401
        import rtde_control  # noqa: F401
        import rtde_receive  # noqa: F401

        from gondola_rt import _core  # noqa: F401
    except ImportError as e:
        pytest.fail(f"the end-to-end run needs ur_rtde, pybullet and the built Rust core ({e})", pytrace=False)


@pytest.fixture(scope="module")
def emulator():
    _need_clients()
    with emu_mod.started_emulator(cell=CELL) as proc:
        yield proc


@pytest.fixture
def emu(emulator):
    with emu_mod.bounded(emulator, TEST_LIMIT_S) as e:
        yield e


@pytest.fixture
def gripper():
    with RG6Server(object_width_mm=CUBE_MM) as srv:  # the cube's width: the box detects the grip too
        yield srv


def _argv(gripper, *extra):
    return ["--robot", "ur5", "--host", HOST, "--gripper-host", HOST, "--gripper-port", str(gripper.port),
            "--cell", CELL, "--sim-cell", "--task", TASK, "--ac", AC, *extra]


def _commands(emu):
    return emu.log().get("commands", [])


def _episode_dir(root: Path) -> Path:
    return root / TASK / f"seed0000_ac{AC}"


def test_an_l1_task_completes_with_the_arm_driven_through_ur_rtde(emu, gripper, tmp_path, capsys):
    rc = main(_argv(gripper, "--record", str(tmp_path)))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert f"ur5 --sim-cell {TASK} seed 0 AC={AC}: SUCCESS" in out

    # the moves went through the real client: the emulated control script ran each moveL
    cmds = _commands(emu)
    names = [c["name"] for c in cmds]
    moves = [c for c in cmds if c["name"] == "MOVEL"]
    assert names[:2] == ["SET_TCP", "SET_WATCHDOG"] and names[-2:] == ["STOPL", "STOP_SCRIPT"], names
    assert len(moves) >= 3
    assert f"moveL sent through ur_rtde: {len(moves)}" in out
    scripts = [s["name"] for s in emu.log()["scripts"]]
    assert scripts == ["rtde_control"]  # ur_rtde uploaded its control script once
    st = emu.state()
    assert not st["program_running"] and not st["moving"]  # the script ended on close

    # the recording: complete, successful, and its executed key poses are the moveL targets
    ep = load_episode(_episode_dir(tmp_path))
    assert ep.complete and ep.end["status"] == "success" and len(ep.steps) == 2
    assert ep.begin["instruction"] and ep.steps[0].info["action"] == "grasp"
    assert (ep.meta["task"], ep.meta["seed"], ep.meta["cell"], ep.meta["dry_run"]) == (TASK, 0, load_cell(CELL).name, False)
    executed = np.concatenate([s.arrays()["executed_poses"] for s in ep.steps])
    assert len(executed) == len(moves)
    for pose, mv in zip(executed, moves):
        target = np.asarray(mv["args"]["target"])
        assert np.allclose(target[:3], pose[:3], atol=1e-6)
        assert kin.quat_angle(kin.quat_from_rotvec(target[3:]), pose[3:7]) < 1e-6
        assert mv["args"]["speed"] == pytest.approx(0.25) and mv["args"]["async"] is True
    arrays = ep.steps[0].arrays()
    assert arrays["rgb"].shape == (4, 256, 256, 3) and arrays["cloud_label"].size > 0
    # step 1 observed the sim arm where the controller had moved it: the twin followed ur_rtde's arm
    q1 = ep.steps[1].arrays()["joints"]
    tcp1 = kin.flange_from_joints(q1) @ kin.matrix_from_ur_pose(load_cell(CELL).robot.tcp_offset)
    assert np.linalg.norm(tcp1[:3, 3] - ep.steps[0].arrays()["executed_poses"][-1][:3]) < 0.003
    assert not np.allclose(arrays["joints"], q1, atol=1e-2)

    # the gripper went over Modbus: one open and one close write, and the box saw the grip
    accepted = gripper.emulator.commands
    assert [w for _, w, c in accepted] == [1600, 0] and all(c == 16 for _, _, c in accepted)
    assert gripper.emulator.s.grip


def test_a_protective_stop_mid_run_ends_in_a_safe_stop(emu, gripper, tmp_path, capsys):
    run_over = threading.Event()  # a run that ends early must not leave the poller to a later test

    def inject_on_the_second_move():
        while not run_over.wait(0.02):
            if sum(c["name"] == "MOVEL" for c in _commands(emu)) >= 2:
                emu.inject("protective_stop", at_fraction=0.5)
                return

    injector = threading.Thread(target=inject_on_the_second_move, daemon=True)
    injector.start()
    t0 = time.monotonic()
    try:
        rc = main(_argv(gripper, "--record", str(tmp_path)))
    finally:
        run_over.set()
        injector.join(1.0)
    assert time.monotonic() - t0 < 30.0
    out = capsys.readouterr().out
    assert rc == 1, out
    assert "SAFE STOP: step 0: pose 1: the arm did not complete the move (protective stop during the move" in out
    assert "PROTECTIVE_STOP" in out and "the control script ended" in out

    # the arm is stopped short of the target, the script ended, nothing was sent after the stop
    st = emu.state()
    assert st["safety_mode"] == "PROTECTIVE_STOP" and not st["program_running"] and not st["moving"]
    assert np.abs(st["qd"]).max() < 1e-6
    moves = [c for c in _commands(emu) if c["name"] == "MOVEL"]
    assert len(moves) == 2
    assert np.linalg.norm(np.asarray(st["tcp_pose"][:3]) - np.asarray(moves[-1]["args"]["target"][:3])) > 0.01

    # the recording is flushed and closed with the reason
    ep = load_episode(_episode_dir(tmp_path))
    assert ep.complete and not ep.truncated
    assert ep.end["status"] == "safe_stop" and "protective stop" in ep.end["reason"]
    assert len(ep.steps) == 1 and ep.steps[0].info["failure"].startswith("pose 1: the arm did not complete")


def test_dry_run_logs_every_command_and_sends_none(emu, gripper, capsys):
    q0 = emu.state()["joints"]
    rc = main(_argv(gripper, "--dry-run", "--max-steps", "2"))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "moveL logged (dry run): " in out
    lines = [ln.strip() for ln in out.splitlines() if ln.strip().startswith("moveL([")]
    assert len(lines) >= 3
    # each logged moveL carries the pose [x y z rx ry rz] it would have sent, inside the workspace
    ws = load_cell(CELL).workspace
    for ln in lines:
        pose = [float(x) for x in ln[len("moveL(["):ln.index("]")].split(",")]
        assert len(pose) == 6 and ws.contains(np.asarray(pose[:3]))
    assert "write_registers(0, [400, 0, 16])" in out  # the grip it would have commanded
    time.sleep(0.2)
    log = emu.log()
    assert not log.get("commands") and not log.get("scripts") and not log.get("packets")
    assert emu.state()["joints"] == pytest.approx(q0, abs=1e-6)
    assert gripper.emulator.writes == []


def test_sim_cell_refuses_hosts_other_than_loopback(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--robot", "ur5", "--host", "192.168.1.10", "--sim-cell", "--task", TASK])
    assert e.value.code == 2
    assert "--sim-cell drives the emulators on 127.0.0.1 only, not --host 192.168.1.10" in capsys.readouterr().err


def test_live_dry_run_on_realsense_frames_logs_the_poses_and_sends_nothing(emu, gripper, tmp_path, capsys, monkeypatch):
    """`--robot ur5 --cams 3 --dry-run --planner BUNDLE`: the live loop with the RealSense driver on
    software devices (the real pyrealsense2 filters and alignment), the UR5 read-only through
    ur_rtde, the RG6 read-only over Modbus; the bundle's planner is stood in for by the scene's
    ground-truth object labels (the ONNX planner is another part)."""
    from dataclasses import replace

    from test_realsense_driver import make_rig, world

    from gondola_rt.commands import robot as robot_command
    from gondola_rt.cell import save_cell
    from gondola_rt.interfaces import Plan
    from gondola_rt.fusion.scenes import make_scene

    cell, _ = world()  # the scene's three cameras, serials of the software devices
    # the scene's objects lie at -x; the cell's robot faces +x: turn the scene's world by 180 deg
    # about z (the images stay what they are, the camera poses move with the world)
    yaw180 = np.diag([-1.0, -1.0, 1.0, 1.0])
    cell = replace(cell, path=None, cameras=tuple(replace(c, world_from_camera=yaw180 @ c.world_from_camera)
                                                  for c in cell.cameras))
    cell_file = save_cell(cell, tmp_path / "cell.json")
    labels = make_scene("d435x3", 0).labels
    calls = []

    class LabelPlanner:
        def plan(self, instruction, history, obs):
            calls.append(obs)
            return Plan("grasp", "red cube", None, "grasp <p> red cube </p>[SEG].", object_masks=labels == 2)

    bundle = tmp_path / "bundle"
    bundle.mkdir()
    monkeypatch.setattr(robot_command, "check_bundle", lambda b: None)  # an empty stand-in directory
    monkeypatch.setattr(robot_command, "load_planner", lambda b, device=None: LabelPlanner() if b == bundle else None)
    rig = make_rig()
    from gondola_rt.drivers.realsense import RealSenseCameras

    monkeypatch.setattr(robot_command, "open_cameras", lambda r, arm, grip: RealSenseCameras(
        r.cell, names=r.cameras, arm=arm, gripper=grip, source=rig, warmup_frames=1))
    q0 = emu.state()["joints"]
    try:
        rc = main(["--robot", "ur5", "--cams", "3", "--dry-run", "--host", HOST, "--gripper-host", HOST,
                   "--gripper-port", str(gripper.port), "--cell", str(cell_file), "--planner", str(bundle),
                   "--instruction", "pick up the red cube", "--ac", "5", "--max-steps", "1"])
    finally:
        rig.close()
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "ur5 'pick up the red cube' (dry run): MAX_STEPS in 1 steps" in out
    assert len(calls) == 1
    obs = calls[0]
    assert obs.rgb.shape == (3, 480, 640, 3) and obs.depth.dtype == np.uint16  # aligned RealSense frames
    assert np.allclose(obs.joints, q0, atol=1e-4) and obs.world_from_link.shape[1:] == (4, 4)  # live robot state
    assert abs(obs.gripper_width - 0.16) < 1e-3  # from the RG6 over Modbus
    moves = [ln for ln in out.splitlines() if ln.strip().startswith("moveL([")]
    assert len(moves) >= 2  # the grasp's key poses, with the poses it would have sent
    time.sleep(0.2)
    log = emu.log()
    assert not log.get("commands") and not log.get("scripts") and not log.get("packets")
    assert emu.state()["joints"] == pytest.approx(q0, abs=1e-6) and gripper.emulator.writes == []
