"""The fault matrix of the real-cell loop: each fault injected through the real client libraries
(ur_rtde, pymodbus, pyrealsense2) against the loopback peers, at several points of an episode.

The episode is tests/fault_cell.py's: `run_episode` with `UR5Arm` against the UR controller
emulator (kinematic backend), `RG6Gripper` against the RG6 Modbus server, `RealSenseCameras` on
software D435s, and a recorder; the planner, fusion and policy are scripted stand-ins, so a fault
can be put where a model would make it. Every row checks, on what the peers received:

* the arm's final state: not moving, and the control script ended once the devices are closed;
* no motion command after the fault: no MOVEL/MOVEJ executed by the emulated control script and no
  RTDE packet carrying a motion command id, no gripper write but a stop;
* the message: what the loop, the driver or the raised error says names the fault;
* the recording: `load_episode` reads it, every recorded step's arrays load, and it holds the
  steps up to the fault (with its end line, except after SIGKILL, where nothing can write one).

`test_random_poses_outside_the_envelope_never_reach_the_socket` throws random targets at
`UR5Arm.move_to` (a tight envelope around the TCP, so about half are near a face) and checks every
moveL target the emulator received against the envelope. GONDOLA_FAULT_POSES sets the count (the
normal suite: 1000; the documented long run: 100000).

The normal suite runs one point per fault; GONDOLA_FAULT_MATRIX=full adds the others (the arm at
rest and at 30 % of the first move, camera faults before the first frame, the gripper faulting
before the close, unparsable text from the first plan, NaN in the first pose, a target under the
table, signals before the first move). Nothing skips; each test is bounded by `ur_emulator.bounded`. The counts go to
results/reliability/fault_matrix.json and random_poses.json (scripts/reliability_table.py);
fault_matrix.json only from a run of the whole matrix, not one narrowed by -k or node ids.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import fault_cell as fc  # noqa: E402
import ur_emulator as emu_mod  # noqa: E402
from reliability_record import record as record_row  # noqa: E402
from rg6_server import RG6Server  # noqa: E402

from gondola_rt.cell import kinematics as kin  # noqa: E402
from gondola_rt.record import load_episode  # noqa: E402

TEST_LIMIT_S = 40.0
MOTION_IDS = {1, 2, 3, 4}  # MOVEJ, MOVEJ_IK, MOVEL, MOVEL_FK (ur_rtde's rtde.h)
MOTION_NAMES = {"MOVEJ", "MOVEJ_IK", "MOVEL", "MOVEL_FK"}
POSES = int(os.environ.get("GONDOLA_FAULT_POSES", "1000"))
POSE_BUDGET_S = 0.02  # the random-pose test's time limit per pose, on top of TEST_LIMIT_S
RANDOM_POSES_TEST = "test_random_poses_outside_the_envelope_never_reach_the_socket"
CELL = fc.soft_cell()
SERIALS = [c.serial for c in CELL.cameras]
_passed: list[str] = []
_started: list[str] = []  # the test functions that began (one entry per parametrized case)


# --- fixtures -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def emulator(request):
    try:
        import rtde_control  # noqa: F401
    except ImportError as e:
        pytest.fail(f"the fault matrix needs the real ur_rtde client ({e})", pytrace=False)
    with emu_mod.started_emulator(cell="d435x3") as proc:
        yield proc
    selected = [i.originalname for i in request.session.items if Path(i.path) == Path(__file__)]
    _write_rows(selected)


@pytest.fixture
def emu(emulator, request):
    _started.append(request.node.originalname)
    # the random-pose property's time grows with GONDOLA_FAULT_POSES (about 4.5 ms a pose here)
    limit = TEST_LIMIT_S + (POSE_BUDGET_S * POSES if request.node.originalname == RANDOM_POSES_TEST else 0.0)
    with emu_mod.bounded(emulator, limit) as e:
        yield e


@pytest.fixture
def rg6():
    with RG6Server(object_width_mm=fc.CUBE_MM, speed_mm_s=1000.0) as srv:
        yield srv


@pytest.fixture
def rig():
    r = fc.soft_rig()
    yield r
    r.close()


# --- what every row checks ------------------------------------------------------------------------------
@dataclass
class Fault:
    """Where a fault went in: the emulator's log position and the gripper's write count then."""

    seq: int | None = None
    gripper_writes: int = 0


def _mark(emu, rg6, fault: Fault) -> None:
    fault.seq = emu.counters()["seq"]
    fault.gripper_writes = len(rg6.emulator.writes)


def _inject(emu, rg6, fault: Fault, name: str, at_fraction: float | None = None, **kw) -> Callable[[], None]:
    def go() -> None:
        _mark(emu, rg6, fault)
        emu.inject(name, at_fraction=at_fraction, **kw)
    return go


def _event_seq(emu, event: str) -> int:
    seqs = [e["seq"] for e in emu.log().get("events", []) if e["event"] == event]
    assert seqs, f"the emulator logged no {event!r} event; its events: {emu.log().get('events', [])}"
    return seqs[0]


def assert_nothing_after(emu, rg6, seq: int, gripper_writes: int, *, inert_packets: bool = False) -> int:
    """No motion executed and no gripper write but a stop after `seq`; returns the motion packets
    that reached the socket anyway. Those are allowed only with `inert_packets`: a fault injected
    while the arm rests can beat the state stream (one 8 ms RTDE period) to the driver's pre-move
    check, and the moveL then reaches a controller whose control script has already ended."""
    log = emu.log(seq)
    moves = [c for c in log.get("commands", []) if c["name"] in MOTION_NAMES]
    assert not moves, f"motion commands executed after the fault: {moves}"
    sent = [p for p in log.get("packets", []) if p.get("values", {}).get("input_int_register_0") in MOTION_IDS]
    if sent:
        assert inert_packets, f"RTDE packets with a motion command after the fault: {sent[:3]}"
        restarted = [e for e in log.get("events", []) if e["event"] in ("program_started", "motion_started")]
        assert not restarted and len(sent) == 1, (sent, restarted)
    late = rg6.emulator.writes[gripper_writes:]
    assert all(addr == 2 and vals == [8] for _, addr, vals in late), f"gripper writes after the fault: {late}"
    return len(sent)


def assert_stopped(emu) -> dict:
    st = emu.state()
    assert not st["moving"] and np.abs(st["qd"]).max() < 1e-6, st["motion"]
    assert not st["program_running"], "the control script still runs after the devices were closed"
    return st


def assert_recording(path: Path, *, status: str | None, steps: int | tuple[int, ...]) -> Any:
    ep = load_episode(path)
    want = (steps,) if isinstance(steps, int) else steps
    assert len(ep.steps) in want, [s.info for s in ep.steps]
    for s in ep.steps:
        if s.path is not None:  # a step whose observation never came has no arrays
            a = s.arrays()
            assert a["rgb"].shape[0] == 3 and a["joints"].shape == (6,)
    if status is None:
        assert not ep.complete
    else:
        assert ep.complete and ep.status == status, ep.end
    return ep


def _moves(emu, since: int = 0) -> list[dict]:
    return [c for c in emu.log(since).get("commands", []) if c["name"] == "MOVEL"]


def _run(emu, rg6, rig, tmp_path, **kw) -> fc.CellRun:
    with fc.devices(CELL, rig, rg6.port) as (arm, gripper, cameras):
        return fc.run_cell_episode(arm, gripper, cameras, CELL, tmp_path / "ep", **kw)


_inert: list[str] = []


def _passed_row(name: str, inert_packets: int = 0) -> None:
    _passed.append(name)
    if inert_packets:
        _inert.append(name)


# --- the arm: safety stops and the RTDE link ----------------------------------------------------------
# the normal suite runs one point of each fault; GONDOLA_FAULT_MATRIX=full runs every point
FULL = os.environ.get("GONDOLA_FAULT_MATRIX") == "full"
ARM_POINTS = {"move1@70%": (1, 0.7), **({"move0@30%": (0, 0.3), "idle": (None, None)} if FULL else {})}
LOST = "connection to the UR controller at 127.0.0.1 lost"
# a link that breaks while the arm rests can still look alive to the pre-move check (the state goes
# stale only after stale_after, 0.5 s); the moveL call then hangs in ur_rtde and times out
HUNG = "ur_rtde call moveL did not return within 2.0 s [RTDE disconnected"
ARM_FAULTS = {
    "protective_stop": ("protective_stop", ("protective stop",)),
    "emergency_stop": ("emergency_stop", ("emergency stop",)),
    "rtde_dropped": ("drop_connection", (LOST, HUNG)),
}
# rtde_truncated runs in a child process (test_child_fault): ur_rtde can crash the process on it


@pytest.mark.parametrize("point", list(ARM_POINTS))
@pytest.mark.parametrize("row", list(ARM_FAULTS))
def test_arm_fault(emu, rg6, rig, tmp_path, row, point):
    event, words = ARM_FAULTS[row]
    move, frac = ARM_POINTS[point]
    fault = Fault()
    kw = {"refuse_s": 3.0} if event == "drop_connection" else {}
    if move is None:  # the arm at rest, between step 0 and step 1: injected when step 1 plans
        planner = fc.ScriptedPlanner(on_call=lambda i: _inject(emu, rg6, fault, event, **kw)() if i == 1 else None)
        run = _run(emu, rg6, rig, tmp_path, planner=planner)
    else:
        run = _run(emu, rg6, rig, tmp_path, move_hooks={move: _inject(emu, rg6, fault, event, frac, **kw)})
    assert run.error is None and run.result.status == "safe_stop", run.message
    assert any(w in run.result.reason for w in words) and "the arm did not complete the move" in run.result.reason
    ev = {"protective_stop": "protective_stop", "emergency_stop": "emergency_stop", "drop_connection": "drop_connection",
          "rtde_truncated": "rtde_sent_truncated"}[event]
    seq = _event_seq(emu, ev)
    inert = assert_nothing_after(emu, rg6, seq, fault.gripper_writes, inert_packets=move is None)
    st = assert_stopped(emu)
    moves = _moves(emu)
    if move is not None:
        assert len(moves) == move + 1
        if event in ("protective_stop", "emergency_stop"):  # stopped within 50 ms, short of the target
            assert np.linalg.norm(np.subtract(st["tcp_pose"][:3], moves[-1]["args"]["target"][:3])) > 0.002
        # (a broken link is stopped by the controller's watchdog, 0.1 s later: a 2 cm move may finish first)
    else:
        assert len(moves) == 2  # step 0's two moves, none of step 1's
    if event in ("protective_stop", "emergency_stop"):
        assert st["safety_mode"] == {"protective_stop": "PROTECTIVE_STOP", "emergency_stop": "ROBOT_EMERGENCY_STOP"}[event]
    assert_recording(tmp_path / "ep", status="safe_stop", steps=1 if move is not None else 2)
    _passed_row(f"arm:{row}:{point}", inert)


def test_rtde_malformed_packets_are_dropped_and_the_episode_goes_on(emu, rg6, rig, tmp_path):
    """ur_rtde drops a data package shorter than its recipe and one of an unknown type; the state
    stream goes on, so the moves complete where they were sent (nothing stops, nothing is lost)."""
    fault = Fault()
    run = _run(emu, rg6, rig, tmp_path, move_hooks={1: _inject(emu, rg6, fault, "rtde_malformed", 0.5)})
    assert run.error is None and run.result.status == "max_steps", run.message
    assert _event_seq(emu, "rtde_sent_malformed")
    assert [s.executed for s in run.result.steps] == [2, 2]
    assert len(_moves(emu)) == 4
    assert_stopped(emu)
    assert_recording(tmp_path / "ep", status="max_steps", steps=2)
    _passed_row("arm:rtde_malformed:move1@50%")


def test_rtde_refused_at_connect_and_on_recovery(emu, rg6, rig, tmp_path):
    from gondola_rt.drivers.ur5 import URConnectionError, URRecoveryError, UR5Arm

    emu.inject("drop_connection", refuse_s=None)
    time.sleep(0.1)
    with pytest.raises(URConnectionError, match=r"cannot reach the UR controller at 127\.0\.0\.1: dashboard .*refused"):
        UR5Arm(CELL, host=fc.LOOPBACK)
    assert not emu.log().get("scripts") and not emu.log().get("commands")
    _passed_row("arm:rtde_refused:connect")

    emu.reset()
    fault = Fault()
    with fc.devices(CELL, rig, rg6.port) as (arm, gripper, cameras):
        run = fc.run_cell_episode(arm, gripper, cameras, CELL, tmp_path / "ep", move_hooks={
            1: _inject(emu, rg6, fault, "drop_connection", 0.5, refuse_s=30.0)})
        assert run.result.status == "safe_stop" and "lost during the move" in run.result.reason
        with pytest.raises(URRecoveryError, match=r"cannot reach the dashboard at 127\.0\.0\.1.*refused"):
            arm.recover(timeout=3.0)
    assert_nothing_after(emu, rg6, _event_seq(emu, "drop_connection"), fault.gripper_writes)
    assert not emu.state()["moving"]
    assert_recording(tmp_path / "ep", status="safe_stop", steps=1)
    _passed_row("arm:rtde_refused:recover")


def test_dashboard_silent_at_connect_and_on_recovery(emu, rg6, rig, tmp_path):
    from gondola_rt.drivers.ur5 import URConnectionError, URRecoveryError, UR5Arm

    emu.call("set", dashboard_silent=True)
    t0 = time.monotonic()
    with pytest.raises(URConnectionError, match=r"dashboard 127\.0\.0\.1:29999: .*did not answer in 2\.0 s"):
        UR5Arm(CELL, host=fc.LOOPBACK)
    assert time.monotonic() - t0 < 8.0
    assert not emu.log().get("scripts"), "ur_rtde was started against a silent dashboard"
    _passed_row("arm:dashboard_silent:connect")

    emu.reset()
    fault = Fault()

    def stop_then_silence() -> None:
        _inject(emu, rg6, fault, "protective_stop", 0.5)()
        emu.call("set", dashboard_silent=True)

    with fc.devices(CELL, rig, rg6.port) as (arm, gripper, cameras):
        run = fc.run_cell_episode(arm, gripper, cameras, CELL, tmp_path / "ep", move_hooks={1: stop_then_silence})
        assert run.result.status == "safe_stop" and "protective stop" in run.result.reason
        with pytest.raises(URRecoveryError, match=r"dashboard at 127\.0\.0\.1.*did not answer"):
            arm.recover(timeout=3.0)
    assert_nothing_after(emu, rg6, _event_seq(emu, "protective_stop"), fault.gripper_writes)
    st = assert_stopped(emu)
    assert st["safety_mode"] == "PROTECTIVE_STOP"  # nothing unlocked it
    assert_recording(tmp_path / "ep", status="safe_stop", steps=1)
    _passed_row("arm:dashboard_silent:recover")


# --- the cameras -----------------------------------------------------------------------------------------
CAMERA_FAULTS = {
    "timeout": (lambda rig: rig[SERIALS[1]].stall(), "camera 'front_right' gave no frame within"),
    "unplugged": (lambda rig: rig.unplug(SERIALS[1]), "camera 'front_right' gave no frame within"),
    "out_of_sync": (lambda rig: setattr(rig[SERIALS[2]].spec, "time_offset_ms", 2000.0), "gave no frame within"),
}


@pytest.mark.parametrize("point", ["after_step0", "start"] if FULL else ["after_step0"])
@pytest.mark.parametrize("row", list(CAMERA_FAULTS))
def test_camera_fault(emu, rg6, rig, tmp_path, row, point):
    """A camera fault is a FrameTimeout naming the camera: one fresh observation is tried, then the
    loop stops the arm (cameras are read between moves, so "mid-move" means the next step)."""
    act, words = CAMERA_FAULTS[row]
    fault = Fault()
    with fc.devices(CELL, rig, rg6.port) as (arm, gripper, cameras):
        def go() -> None:
            _mark(emu, rg6, fault)
            act(rig)
        hooks = {}
        if point == "start":
            go()
        else:  # at step 0's last command (the close); step 1's observation fails
            hooks = {"close": go}
        run = fc.run_cell_episode(arm, gripper, cameras, CELL, tmp_path / "ep", gripper_hooks=hooks)
        last_error = cameras.last_error
    time.sleep(0.06)
    assert run.error is None and run.result.status == "safe_stop", run.message
    assert "2 planning attempts failed" in run.result.reason and "camera failure" in run.result.reason
    assert words in run.result.reason
    if row == "out_of_sync":  # "never came within 20 ms of the others" or "no new frame", naming it
        assert "'top' (817612070002)" in last_error
    if row == "unplugged":
        assert "disconnected" in last_error
    moves = _moves(emu)
    assert len(moves) == (0 if point == "start" else 2)
    assert_nothing_after(emu, rg6, fault.seq, fault.gripper_writes + (point != "start"))
    assert_stopped(emu)
    steps = 1 if point == "start" else 2
    ep = assert_recording(tmp_path / "ep", status="safe_stop", steps=steps)
    assert ep.steps[-1].info["executed"] == 0 and ep.steps[-1].path is None  # no frame: nothing to save
    _passed_row(f"camera:{row}:{point}")


# --- the gripper -----------------------------------------------------------------------------------------
def _gripper_fault(kind: str, rg6) -> Callable[[], None]:
    e = rg6.emulator
    return {"stuck": e.stay_busy, "jam": e.jam_next_command, "safety": e.inject_safety_error,
            "safety_mid_close": lambda: threading.Timer(0.03, e.inject_safety_error).start()}[kind]


GRIPPER_ROWS = {
    "stuck:jams_on_close": ("jam", "still busy"),
    "safety_error:mid_close": ("safety_mid_close", "safety error"),
    **({"stuck:before_close": ("stuck", "still busy"), "safety_error:before_close": ("safety", "safety error")}
       if FULL else {}),
}


@pytest.mark.parametrize("row", list(GRIPPER_ROWS))
def test_gripper_fault(emu, rig, tmp_path, row):
    """The RG6 driver raises RG6Fault; the loop stops the arm, closes the recording and re-raises."""
    from gondola_rt.drivers.rg6 import RG6Fault

    kind, words = GRIPPER_ROWS[row]
    with RG6Server(object_width_mm=fc.CUBE_MM, speed_mm_s=150.0) as rg6:
        fault = Fault()

        def go() -> None:
            _mark(emu, rg6, fault)
            _gripper_fault(kind, rg6)()

        run = _run(emu, rg6, rig, tmp_path, gripper_hooks={"close": go})
        assert isinstance(run.error, RG6Fault), run.message
        assert words in str(run.error) and "RG6 Compute Box 127.0.0.1" in str(run.error)
        assert_nothing_after(emu, rg6, fault.seq, fault.gripper_writes + (kind != "safety"))
    assert_stopped(emu)
    assert len(_moves(emu)) == 2  # the grasp's two moves, then the close failed
    ep = assert_recording(tmp_path / "ep", status="error", steps=0)
    assert "RG6Fault" in ep.end["reason"]
    _passed_row(f"gripper:{row}")


# --- the planner and the policy -------------------------------------------------------------------------
BAD_TEXT = "Grasp the <p> red cube [SEG"


@pytest.mark.parametrize("point", ["step1", "once", "step0"] if FULL else ["step1", "once"])
def test_planner_unparsable_text(emu, rg6, rig, tmp_path, point):
    fault = Fault()
    bad_from = {"step0": 0, "step1": 1, "once": 0}[point]

    def texts(i: int) -> str:
        if i == bad_from and fault.seq is None:
            _mark(emu, rg6, fault)
        if point == "once":
            return BAD_TEXT if i == 0 else fc.GRASP
        return BAD_TEXT if i >= bad_from else fc.GRASP

    run = _run(emu, rg6, rig, tmp_path, planner=fc.ScriptedPlanner(texts))
    assert run.error is None, run.message
    if point == "once":  # the one re-plan gets a good text: the episode goes on
        assert run.result.status == "max_steps" and [s.executed for s in run.result.steps] == [2, 2]
        assert "plan parse failure" in run.result.steps[0].events[0]
        assert_recording(tmp_path / "ep", status="max_steps", steps=2)
    else:
        assert run.result.status == "safe_stop", run.message
        assert "2 planning attempts failed" in run.result.reason and "plan parse failure" in run.result.reason
        assert repr(BAD_TEXT) in run.result.reason
        assert len(_moves(emu)) == 2 * bad_from
        assert_nothing_after(emu, rg6, fault.seq, fault.gripper_writes)
        assert_recording(tmp_path / "ep", status="safe_stop", steps=bad_from + 1)
    assert_stopped(emu)
    _passed_row(f"planner:unparsable:{point}")


REFUSALS = {
    "planner_grounds_outside:step0": ({"follow_cloud": True}, (2.0, 0.0, 0.3), 0, "outside the workspace box"),
    "policy_nan:pose1": ({"bad": {(0, 1): "nan"}}, None, 1, "non-finite values"),
    **({"policy_nan:pose0": ({"bad": {(0, 0): "nan"}}, None, 0, "non-finite values"),
        "policy_outside:step1": ({"bad": {(1, 0): "outside"}}, None, 2, "z=-0.500 not in")} if FULL else {}),
}


@pytest.mark.parametrize("row", list(REFUSALS))
def test_pose_refused_by_the_envelope(emu, rg6, rig, tmp_path, row):
    """A target outside the envelope (NaN, under the table, where the planner grounded a far object)
    is refused before anything is sent: that step fails, the arm stays where it is, the episode goes on."""
    policy_kw, object_at, sent_before, words = REFUSALS[row]
    run = _run(emu, rg6, rig, tmp_path, policy_kw=policy_kw, object_at=object_at)
    assert run.error is None and run.result.status == "max_steps", run.message
    refused = [s for s in run.result.steps if s.refused]
    assert refused and all(words in s.refused for s in refused), [s.refused for s in run.result.steps]
    assert "refused by the safety envelope" in refused[0].failure
    moves = _moves(emu)
    if row.startswith("planner"):
        assert not moves
    else:
        executed = sum(s.executed for s in run.result.steps)
        assert len(moves) == executed and executed >= sent_before
    for m in moves:
        assert np.all(np.isfinite(m["args"]["target"])) and m["args"]["target"][2] > CELL.table_height
    assert_stopped(emu)
    ep = assert_recording(tmp_path / "ep", status="max_steps", steps=2)
    assert ep.steps[0].info["refused"] or ep.steps[1].info["refused"]
    _passed_row(f"envelope:{row}")


# --- the process: SIGINT and SIGKILL ---------------------------------------------------------------------
CHILD_FAULTS = {"SIGINT": ["move2", *(["before_move0"] if FULL else [])],
                "SIGKILL": ["move2", *(["before_move0"] if FULL else [])], "rtde_truncated": ["move2"]}


@pytest.mark.parametrize("sig,point", [(f, p) for f, ps in CHILD_FAULTS.items() for p in ps])
def test_child_fault(emu, rg6, tmp_path, sig, point):
    """The loop in a child process (tests/fault_cell.py). SIGINT: the arm is stopped, the script
    ended, the recording closed as interrupted, exit 130. SIGKILL: the controller's RTDE watchdog
    stops the program and the arm, the recording keeps every finished step. A truncated RTDE package:
    a safe stop naming the lost connection, or (ur_rtde 1.6) a crash of the process, which the
    watchdog then handles as a SIGKILL; either way the arm stops and nothing more is sent. When the
    driver's dashboard stop came first, ur_rtde can reconnect and upload its script again before it
    crashes: that script has no watchdog and stays loaded, idle, until the next connect replaces it."""
    child = subprocess.Popen([sys.executable, "-u", str(Path(fc.__file__)), "--record", str(tmp_path / "ep"),
                              "--gripper-port", str(rg6.port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    out: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in child.stdout:
            out.append(line)
            if line.startswith("FAULT-CELL READY"):
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    try:
        assert ready.wait(20.0), "".join(out)
        if point == "before_move0":  # the episode has begun: observing or planning step 0
            deadline = time.monotonic() + 10.0
            jsonl = tmp_path / "ep" / "episode.jsonl"
            while not (jsonl.exists() and jsonl.stat().st_size) and time.monotonic() < deadline:
                time.sleep(0.005)
        else:
            deadline = time.monotonic() + 15.0
            while len(_moves(emu)) < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.1)  # step 1's first move is under way
        seq = emu.counters()["seq"]
        writes = len(rg6.emulator.writes)
        moves_before = len(_moves(emu))
        if sig == "rtde_truncated":
            emu.inject("rtde_truncated")
        else:
            os.kill(child.pid, getattr(signal, sig))
        rc = child.wait(20.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(5.0)
    time.sleep(0.1)
    text = "".join(out)
    crashed = rc == -signal.SIGSEGV
    idle_script = False
    if sig == "SIGINT":
        assert rc == 130, text
        assert "interrupted: the arm was stopped" in text
    elif sig == "rtde_truncated":
        assert rc == 0 or crashed, (rc, text)
        if rc == 0:
            assert f"FAULT-CELL END step 1: pose 0: the arm did not complete the move ({LOST}" in text, text
    else:
        assert rc == -signal.SIGKILL
    if sig == "SIGKILL" or crashed:
        deadline = time.monotonic() + 3.0
        while (emu.state()["program_running"] or emu.state()["moving"]) and time.monotonic() < deadline:
            time.sleep(0.02)
        if moves_before:
            # the program that ran the move has ended: by the controller's watchdog, or by the driver's
            # dashboard stop when it saw the broken stream before ur_rtde crashed the process
            events = emu.log(seq).get("events", [])
            ends = [e for e in events if e["event"] == "program_stopped"]
            assert any(e["why"].startswith("RTDE watchdog") or e["why"] == "dashboard stop" for e in ends), events
            if emu.state()["program_running"]:
                # ur_rtde reconnected on its own and uploaded its script again after that stop, then the
                # process died: the script is idle (no motion after the fault, checked below)
                assert [e for e in events if e["event"] == "program_started" and e["seq"] > ends[0]["seq"]], events
                assert not emu.state()["moving"] and not emu.state()["watchdog"], emu.state()
                idle_script = True
        else:  # the watchdog is armed with the first move: before it, ur_rtde's script stays loaded, idle
            assert emu.state()["program_running"] and not emu.state()["watchdog"]
            emu.reset()
    assert_nothing_after(emu, rg6, seq, writes)
    assert len(_moves(emu)) == moves_before
    if idle_script:
        st = emu.state()
        assert not st["moving"] and np.abs(st["qd"]).max() < 1e-6, st["motion"]
        emu.reset()
    else:
        assert_stopped(emu)
    ep = load_episode(tmp_path / "ep")
    for s in ep.steps:
        s.arrays()
    # step 0 ended before the fault; a safe stop also records the step it stopped, and a crash can come
    # before, during or after that write or after the end record (a step file is written under .tmp and renamed when whole)
    if crashed:
        assert len(ep.steps) in (1, 2), [s.info for s in ep.steps]
    else:
        assert len(ep.steps) == (0 if point == "before_move0" else 2 if sig == "rtde_truncated" else 1)
    if sig == "SIGINT":
        assert ep.complete and ep.status == "interrupted" and "KeyboardInterrupt" in ep.end["reason"]
    elif crashed and ep.complete:  # the crash came after the safe stop had closed the recording
        assert ep.status == "safe_stop" and len(ep.steps) == 2
    elif sig == "SIGKILL" or crashed:
        assert not ep.complete and ep.begin is not None
        partial = list((tmp_path / "ep").glob("*.tmp"))
        if sig == "SIGKILL":
            assert not partial
        else:
            assert len(partial) <= 1 and all(not p.with_suffix("").exists() for p in partial), partial
    else:
        assert ep.complete and ep.status == "safe_stop"
    _passed_row(f"process:{sig}:{point}" + (":crashed" if crashed else ""))


# --- random poses at the socket ----------------------------------------------------------------------------
def _random_targets(rng: np.random.Generator, n: int, tcp: np.ndarray, box: tuple[np.ndarray, np.ndarray]) -> list:
    """n targets around the box (lo, hi) the envelope allows: a quarter within 2 mm of one of its faces
    (both sides), far draws, non-unit quaternions, non-finite entries, wrong shapes, a few small steps."""
    lo, hi = box
    q0 = tcp[3:7]
    out: list[Any] = []
    for _ in range(n):
        r = rng.random()
        p = np.concatenate([rng.uniform(lo - 0.002, hi + 0.002), q0])
        if r < 0.25:  # on a face, within +-2 mm across it
            axis, side = rng.integers(3), rng.integers(2)
            p[axis] = (lo, hi)[side][axis] + rng.uniform(-0.002, 0.002)
        elif r < 0.45:
            p[:3] = tcp[:3] + rng.normal(0.0, 0.5, 3)
        elif r < 0.6:
            q = rng.normal(size=4)
            p[3:7] = q * rng.choice([1.01, 0.98, 10.0, 0.0]) / np.linalg.norm(q)
        elif r < 0.75:
            p[rng.integers(7)] = rng.choice([np.nan, np.inf, -np.inf, 1e300, -1e300])
        elif r < 0.85:
            p = [p[: rng.integers(0, 7)], np.concatenate([p, [1.0]]), np.stack([p, p]), None][rng.integers(4)]
        elif r < 0.99:
            p[:3] = rng.uniform(lo - 0.05, hi + 0.05)
        else:
            p[:3] = tcp[:3] + rng.uniform(-0.002, 0.002, 3)  # a small valid step
        out.append(p)
    return out


def test_random_poses_outside_the_envelope_never_reach_the_socket(emu):
    from gondola_rt.drivers.ur5 import UR5Arm
    from gondola_rt.loop.safety import SafetyEnvelope

    rng = np.random.default_rng(23)
    # fast limits (the property does not depend on them) keep the accepted moves short
    cell = replace(CELL, limits=replace(CELL.limits, tcp_speed=1.0, tcp_accel=5.0))
    probe = SafetyEnvelope.from_cell(cell)
    with UR5Arm(cell, host=fc.LOOPBACK) as arm:
        tcp = arm.tcp_pose()
        m = probe.limits.margin
        inner_lo, inner_hi = tcp[:3] - 0.004, tcp[:3] + 0.004  # a tight box (after the margin) around the TCP
        env = SafetyEnvelope.from_cell(cell, workspace_min=tuple(inner_lo - m), workspace_max=tuple(inner_hi + m),
                                       table_height=float(tcp[2] - 0.003 - probe.limits.min_clearance))
        arm.envelope = env
        targets = _random_targets(rng, POSES, tcp, (inner_lo, inner_hi))
        accepted, moved_ok, seen, since, ended = [], 0, [], 0, 0
        for i, p in enumerate(targets):
            current = arm.tcp_pose()
            ok = env.check(p, current, speed=cell.limits.tcp_speed, accel=cell.limits.tcp_accel).ok
            moved = arm.move_to(p)
            # an allowed move can still fail when the controller has ended the script (its RTDE watchdog, on a
            # loaded machine): recover as an operator would and go on; that move may or may not have been sent
            script_ended = ok and not moved and bool(arm.last_error) and "ended" in arm.last_error
            assert moved == ok or script_ended, (i, p, arm.last_error, emu.stderr_tail())
            if ok:
                accepted.append((np.asarray(p, float), current))
                moved_ok += bool(moved)
            if script_ended:
                ended += 1
                arm.recover()
            if i % 500 == 499 or i == len(targets) - 1:  # drain the emulator's bounded log
                log = emu.log(since)
                since = emu.counters()["seq"]
                seen += [c for c in log.get("commands", []) if c["name"] in MOTION_NAMES]
    assert moved_ok <= len(seen) <= len(accepted), (moved_ok, len(seen), len(accepted))
    lim = env.limits
    # every executed target is one the envelope allowed, in the order they were sent
    j = 0
    for cmd in seen:
        t = np.asarray(cmd["args"]["target"], float)
        q = kin.quat_from_rotvec(t[3:])
        while j < len(accepted) and not np.allclose(t[:3], accepted[j][0][:3], atol=1e-9):
            j += 1
        assert j < len(accepted), ("an executed target matches no allowed move", t)
        p, current = accepted[j]
        j += 1
        assert kin.quat_angle(q, p[3:7] / np.linalg.norm(p[3:7])) < 1e-6
        assert np.all(t[:3] >= np.asarray(lim.workspace_min) + lim.margin - 1e-12)
        assert np.all(t[:3] <= np.asarray(lim.workspace_max) - lim.margin + 1e-12)
        assert t[2] >= lim.table_height + lim.min_clearance - 1e-12
        assert env.check(np.concatenate([t[:3], q]), current).ok
    refused = POSES - len(accepted)
    assert refused > POSES // 2 and len(accepted) > POSES // 40  # both sides of the faces were drawn
    record_row("random_poses", tried="random targets to UR5Arm.move_to through ur_rtde (seeded numpy RNG): a "
               "quarter within 2 mm of a face of a tight workspace box or its table floor, far draws, non-unit "
               "quaternions, NaN/inf/1e300 entries, short arrays, small valid steps; every moveL target the "
               "emulator executed checked against the envelope", cases=POSES,
               outcome=f"{refused} refused before any packet, {len(accepted)} allowed; the emulator executed "
               f"{len(seen)} moveL, every one inside the envelope, none outside"
               + (f" ({ended} times the controller had ended the script, then recover())" if ended else ""),
               failures=0)


# the fault_matrix rows a test function adds when it passes: 1, except these
ROWS_PER_TEST = {"test_rtde_refused_at_connect_and_on_recovery": 2, "test_dashboard_silent_at_connect_and_on_recovery": 2,
                 "test_random_poses_outside_the_envelope_never_reach_the_socket": 0}


def _rows(tests: list[str]) -> int:
    return sum(ROWS_PER_TEST.get(t, 1) for t in tests)


def _expected() -> int:
    return (len(ARM_FAULTS) * len(ARM_POINTS) + 5 + len(CAMERA_FAULTS) * (2 if FULL else 1) + len(GRIPPER_ROWS)
            + (3 if FULL else 2) + len(REFUSALS) + sum(len(p) for p in CHILD_FAULTS.values()))


def _write_rows(selected: list[str]) -> None:
    """The fault_matrix row, written only when every case of the matrix was selected: a run narrowed
    by -k or node ids leaves the file as it was (a row from part of the matrix would read as the
    whole). Failures are the rows of the cases that began and did not pass; cases that never began
    (a run stopped by -x or Ctrl-C) are counted apart as not run."""
    if _rows(selected) != _expected():
        warnings.warn(f"fault_matrix.json not written: {_rows(selected)} of the matrix's {_expected()} rows were "
                      "selected (the row is written by a run of the whole module)", stacklevel=1)
        return
    failures = _rows(_started) - len(_passed)
    not_run = _expected() - _rows(_started)
    kinds: dict[str, int] = {}
    for name in _passed:
        kinds[name.split(":")[0]] = kinds.get(name.split(":")[0], 0) + 1
    record_row("fault_matrix", tried="faults injected through ur_rtde, pymodbus and pyrealsense2 against the "
               "loopback peers at several points of an episode: protective stop, e-stop, RTDE dropped, refused "
               "and truncated/malformed packets, dashboard silent, camera timeout/unplugged/out of sync, gripper "
               "stuck/jammed/safety error, unparsable plan text, targets outside the envelope (planner grounding, "
               "policy NaN/outside), SIGINT and SIGKILL", cases=len(_passed),
               outcome=", ".join(f"{k} {v}" for k, v in kinds.items()) + ": arm stopped, no motion command and no "
               "gripper write but a stop after the fault, the message names it, the recording loads up to it"
               + (f"; in {len(_inert)} faults at rest a moveL packet sent within one RTDE period of the stop reached "
                  "the controller, whose script had ended: not executed" if _inert else "")
               + (f"; {not_run} not run (the run stopped early)" if not_run else ""),
               failures=failures, not_run=not_run, rows=sorted(_passed), inert_moveL_packets=sorted(_inert))
