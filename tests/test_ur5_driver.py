"""The UR5 driver through the REAL ur_rtde client libraries against the UR controller emulator.

`tests/peers/ur_emulator.py` runs as a subprocess on 127.0.0.1 (ur_rtde hard-codes 29999, 30003
and 30004, so a file lock makes emulators on this machine take turns) with the pybullet backend:
the arm the driver moves is the pybullet stand-in. The emulator records every RTDE packet, every
command the emulated control script executed, every dashboard line and every uploaded script, so
the tests check the wire, not just return values.

Nothing here skips: without ur_rtde, or when the ports cannot be had, the tests fail and say why.
Every test is bounded (a timer kills the emulator, which unblocks any client call, then SIGALRM
fails the test), and every driver is closed with bounded calls.
"""

from __future__ import annotations

import _thread
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import ur_emulator as emu_mod  # noqa: E402

from gondola_rt.cell import kinematics as kin  # noqa: E402
from gondola_rt.cell import load_cell  # noqa: E402

HOST = emu_mod.LOOPBACK
TEST_LIMIT_S = 25.0
UNLOCK_DELAY_S = 1.0  # the emulator's "5 s after the stop" rule, shortened for the tests


def _need_ur_rtde() -> None:
    try:
        import rtde_control  # noqa: F401
        import rtde_receive  # noqa: F401
    except ImportError as e:
        pytest.fail(f"the real ur_rtde client is required and is not importable ({e}); install it with "
                    "`pip install ur-rtde` (a binary wheel, e.g. ur_rtde-1.6.5 cp311 manylinux)", pytrace=False)


class _Emulator:
    """The module's emulator process; restarted if a hung test had it killed."""

    def __init__(self) -> None:
        self.proc: emu_mod.URControllerEmulatorProcess | None = None

    def ensure(self) -> emu_mod.URControllerEmulatorProcess:
        if self.proc is None or self.proc.proc is None or self.proc.proc.poll() is not None:
            if self.proc is not None:
                self.proc.stop()
            emu_mod.wait_ports_free(list(emu_mod.DEFAULT_PORTS.values()), timeout=15.0)
            self.proc = emu_mod.URControllerEmulatorProcess(backend="pybullet", unlock_delay=UNLOCK_DELAY_S).start()
        return self.proc

    def kill(self) -> None:
        if self.proc is not None and self.proc.proc is not None:
            self.proc.proc.kill()


@pytest.fixture(scope="module")
def emulator_owner():
    _need_ur_rtde()
    with emu_mod.fixed_ports_lock(timeout=120.0):
        owner = _Emulator()
        owner.ensure()
        try:
            yield owner
        finally:
            if owner.proc is not None:
                owner.proc.stop()


@pytest.fixture
def emu(emulator_owner):
    """A reset emulator for each test, and the test's time limit."""
    with emu_mod.bounded(emulator_owner.ensure(), TEST_LIMIT_S) as proc:
        yield proc


@pytest.fixture(scope="module")
def cell():
    return load_cell("d435x3")


@pytest.fixture
def make_arm(cell, emu):
    from gondola_rt.drivers.ur5 import UR5Arm

    arms = []

    def make(**kw):
        kw.setdefault("unlock_wait_s", UNLOCK_DELAY_S)
        a = UR5Arm(cell, host=HOST, **kw)
        arms.append(a)
        return a

    yield make
    for a in arms:
        t0 = time.monotonic()
        a.close()
        assert time.monotonic() - t0 < 12.0, "close() must be bounded"


def _commands(emu, since=0):
    return emu.log(since).get("commands", [])


def _names(emu, since=0):
    return [c["name"] for c in _commands(emu, since)]


def _target(arm, dx=0.0, dy=0.0, dz=0.0):
    p = arm.tcp_pose()
    p[:3] += (dx, dy, dz)
    return p


def _wait_still(emu, timeout=2.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        st = emu.state()
        if not st["moving"] and np.abs(st["qd"]).max() < 1e-3:
            return st
        time.sleep(0.05)
    raise AssertionError(f"the emulated arm did not come to rest: {emu.state()['motion']}")


# --- connect, state, move ---------------------------------------------------------------------------
def test_connect_reads_state_and_sets_the_cell_tcp(make_arm, emu, cell):
    arm = make_arm()
    st = emu.state()
    assert st["program_running"] and st["program"] == "rtde_control"  # ur_rtde uploaded its control script
    assert np.allclose(st["tcp_offset"], cell.robot.tcp_offset)  # setTcp(cell tcp_offset)
    assert np.allclose(arm.joints(), st["joints"], atol=1e-3)
    pose = arm.tcp_pose()
    assert pose.shape == (7,) and abs(np.linalg.norm(pose[3:]) - 1) < 1e-9
    assert np.allclose(pose[:3], st["tcp_pose"][:3], atol=1e-3)
    # the TCP is the flange plus the cell's offset, in the controller's convention
    flange = kin.matrix_from_ur_pose(st["flange_pose"])
    assert np.allclose((flange @ kin.matrix_from_ur_pose(cell.robot.tcp_offset))[:3, 3], pose[:3], atol=1e-3)
    assert arm.link_poses().shape[1:] == (4, 4)
    status = arm.status()
    assert status.ok and status.safety_mode_name == "NORMAL" and status.robot_mode_name == "RUNNING"
    log = emu.log()
    recipes = log["recipes"]
    outputs = [r for r in recipes if r["direction"] == "output"]
    assert any("actual_TCP_pose" in r["names"] for r in outputs)  # RTDEReceiveInterface's recipe
    assert any("output_int_register_0" in r["names"] for r in outputs)  # RTDEControlInterface's recipe
    assert all(r["id"] > 0 for r in recipes), "every recipe the real client asked for was accepted"
    assert "PolyscopeVersion" in [d["line"] for d in log["dashboard"]]
    assert [c["name"] for c in log["commands"]] == ["SET_TCP"]


def test_move_reaches_the_target_with_the_cell_limits_and_the_watchdog(make_arm, emu, cell):
    arm = make_arm()
    seen = []
    arm.add_cycle_hook(seen.append)  # e.g. a digital twin following the arm
    target = _target(arm, dx=0.08, dy=-0.05, dz=-0.06)
    t0 = time.monotonic()
    assert arm.move_to(target, cell.limits.tcp_speed, cell.limits.tcp_accel), arm.last_error
    assert time.monotonic() - t0 < 5.0
    assert len(seen) > 20 and np.allclose(seen[-1], arm.joints(), atol=0.02)
    st = _wait_still(emu)
    got = np.asarray(st["tcp_pose"])  # the pybullet arm, measured
    assert np.linalg.norm(got[:3] - target[:3]) < 0.003
    assert kin.quat_angle(kin.quat_from_rotvec(got[3:]), target[3:]) < 0.01
    cmds = _commands(emu)
    # the watchdog is strict while the arm moves and slower once it stands still
    assert [c["name"] for c in cmds] == ["SET_TCP", "SET_WATCHDOG", "MOVEL", "SET_WATCHDOG"]
    assert cmds[1]["args"]["min_frequency"] == pytest.approx(10.0)
    assert cmds[3]["args"]["min_frequency"] == pytest.approx(2.0)
    assert emu.state()["watchdog"]["min_frequency"] == pytest.approx(2.0)
    mv = cmds[2]["args"]
    assert mv["speed"] == pytest.approx(cell.limits.tcp_speed) and mv["acceleration"] == pytest.approx(cell.limits.tcp_accel)
    assert mv["async"] is True
    # the pose went out as [x y z rx ry rz] with a rotation vector
    assert np.allclose(mv["target"][:3], target[:3], atol=1e-9)
    assert kin.quat_angle(kin.quat_from_rotvec(mv["target"][3:]), target[3:]) < 1e-9
    # the watchdog is kicked during the move (NO_CMD packets), and between moves
    kicks = [p for p in emu.log()["packets"] if p["values"] == {"input_int_register_0": 0}]
    assert len(kicks) > 10
    n0 = len(kicks)
    time.sleep(0.5)
    kicks = [p for p in emu.log()["packets"] if p["values"] == {"input_int_register_0": 0}]
    assert len(kicks) - n0 >= 5, "the keep-alive kicks the armed watchdog between moves"
    assert emu.state()["program_running"], "the watchdog did not fire"
    # a second move: strict again for its duration, then slow
    assert arm.move_to(_target(arm, dz=0.05)), arm.last_error
    rates = [c["args"]["min_frequency"] for c in _commands(emu) if c["name"] == "SET_WATCHDOG"]
    assert rates == pytest.approx([10.0, 2.0, 10.0, 2.0])
    assert _names(emu)[-3:] == ["SET_WATCHDOG", "MOVEL", "SET_WATCHDOG"]


def test_a_busy_process_between_moves_does_not_end_the_script(make_arm, emu):
    """Between moves the arm stands still and the process does its heavy work (cameras, planning):
    kicks that pause for longer than a move's 1/watchdog_hz leave the script running."""
    arm = make_arm()
    assert arm.move_to(_target(arm, dx=0.04)), arm.last_error
    arm._worker.call("hold", time.sleep, 0.3, timeout=2.0)  # no kick for 0.3 s, three times 1/10 Hz
    assert emu.state()["program_running"], [e for e in emu.log()["events"] if e["event"] == "watchdog"]
    assert arm.move_to(_target(arm, dx=-0.04)), arm.last_error


def test_a_target_outside_the_envelope_is_refused_before_any_packet(make_arm, emu, cell):
    arm = make_arm()
    time.sleep(0.1)
    before = emu.counters()
    bad = _target(arm)
    bad[2] = cell.table_height - 0.05  # below the table
    assert arm.move_to(bad) is False
    assert arm.last_refusal is not None and arm.last_refusal.limit == "workspace"
    assert "refused by the safety envelope" in arm.last_error
    too_fast = _target(arm, dx=0.02)
    assert arm.move_to(too_fast, speed=cell.limits.tcp_speed * 2) is False
    assert arm.last_refusal.limit == "tcp_speed"
    far = _target(arm, dx=2.0)
    assert arm.move_to(far) is False
    time.sleep(0.2)
    after = emu.counters()
    assert after.get("packets", 0) == before.get("packets", 0), "no RTDE packet may leave for a refused target"
    assert after.get("commands", 0) == before.get("commands", 0)
    assert emu.state()["joints"] == pytest.approx(emu.state()["joints_cmd"], abs=1e-3)
    # after a move (watchdog armed, kicks flowing) a refusal still sends no command
    assert arm.move_to(_target(arm, dx=0.03)), arm.last_error
    seq = emu.counters()["seq"]
    assert arm.move_to(bad) is False
    time.sleep(0.2)
    new = emu.log(seq)
    assert not new.get("commands")
    assert all(p["values"] == {"input_int_register_0": 0} for p in new.get("packets", [])), "only watchdog kicks"


# --- faults -------------------------------------------------------------------------------------------
def test_protective_stop_mid_move_returns_false_reports_and_stops_cleanly(make_arm, emu):
    arm = make_arm()
    target = _target(arm, dx=0.12)
    emu.inject("protective_stop", at_fraction=0.4)
    t0 = time.monotonic()
    assert arm.move_to(target) is False
    assert time.monotonic() - t0 < 3.0
    assert "protective stop during the move" in arm.last_error
    assert "PROTECTIVE_STOP" in arm.last_error and "protective_stopped" in arm.last_error  # the safety status
    assert arm.last_status is not None and arm.last_status.protective_stop
    assert arm.fault is not None
    st = _wait_still(emu)
    assert st["safety_mode"] == "PROTECTIVE_STOP" and not st["program_running"]
    assert np.linalg.norm(np.asarray(st["tcp_pose"][:3]) - target[:3]) > 0.03, "stopped short of the target"
    # further moves return False at once and send nothing
    seq = emu.counters()["seq"]
    assert arm.move_to(target) is False and "faulted" in arm.last_error
    assert not emu.log(seq).get("commands")
    # recovery only on request: popup, unlock (not before the delay), re-upload, setTcp
    stop_t = [e["t"] for e in emu.log()["events"] if e["event"] == "protective_stop"][0]
    status = arm.recover()
    assert status.ok, status.describe()
    dash = [d for d in emu.log()["dashboard"] if d["line"] in ("close safety popup", "unlock protective stop")]
    assert [d["line"] for d in dash][:2] == ["close safety popup", "unlock protective stop"]
    unlock = [d for d in dash if d["line"] == "unlock protective stop"]
    assert unlock[-1]["reply"] == "Protective stop releasing"
    assert all(d["t"] >= stop_t + UNLOCK_DELAY_S - 0.05 for d in unlock)
    assert [s["name"] for s in emu.log()["scripts"]].count("rtde_control") == 2  # re-uploaded
    assert arm.move_to(target), arm.last_error
    assert np.linalg.norm(np.asarray(_wait_still(emu)["tcp_pose"][:3]) - target[:3]) < 0.003


def test_emergency_stop_mid_move(make_arm, emu):
    from gondola_rt.drivers.ur5 import URRecoveryError

    arm = make_arm()
    target = _target(arm, dy=0.1)
    emu.inject("emergency_stop", at_fraction=0.3)
    assert arm.move_to(target) is False
    assert "emergency stop during the move" in arm.last_error and "ROBOT_EMERGENCY_STOP" in arm.last_error
    assert arm.last_status.emergency_stop
    st = _wait_still(emu)
    assert not st["program_running"] and st["robot_mode"] == "POWER_OFF"
    with pytest.raises(URRecoveryError, match="release the e-stop"):
        arm.recover()
    emu.release_estop()
    assert arm.recover().ok
    lines = [d["line"] for d in emu.log()["dashboard"]]
    assert "power on" in lines and "brake release" in lines
    assert arm.move_to(target), arm.last_error


def test_dropped_connection_ends_in_a_safe_stop_with_a_clear_message(make_arm, emu):
    arm = make_arm()
    target = _target(arm, dx=0.12)
    emu.inject("drop_connection", at_fraction=0.4)
    t0 = time.monotonic()
    assert arm.move_to(target) is False
    assert time.monotonic() - t0 < 3.0
    assert "connection to the UR controller" in arm.last_error and "lost during the move" in arm.last_error
    assert arm.fault is not None and not arm.connected
    st = _wait_still(emu)
    events = [e["event"] for e in emu.log()["events"]]
    assert "watchdog" in events, "the controller's watchdog stopped the program"
    assert not st["program_running"]
    assert np.linalg.norm(np.asarray(st["tcp_pose"][:3]) - target[:3]) > 0.02, "the arm stopped short"
    assert arm.move_to(target) is False  # no hang, no exception
    t0 = time.monotonic()
    arm.close()
    assert time.monotonic() - t0 < 8.0


def test_recover_after_a_dropped_connection_reconnects(make_arm, emu):
    arm = make_arm()
    target = _target(arm, dx=0.1)
    emu.inject("drop_connection", at_fraction=0.3, refuse_s=0.5)
    assert arm.move_to(target) is False
    time.sleep(0.7)
    assert arm.recover().ok
    assert arm.connected and arm.fault is None
    assert arm.move_to(target), arm.last_error


def test_ctrl_c_in_a_move_stops_the_arm_and_ends_the_script(make_arm, emu):
    arm = make_arm()
    target = _target(arm, dx=0.15)
    seen: dict = {}

    def ctrl_c():  # what the main thread was doing when the interrupt was sent, for a failure message
        seen.update(at_s=time.monotonic() - t0, handler=signal.getsignal(signal.SIGINT))
        _thread.interrupt_main()

    timer = threading.Timer(0.4, ctrl_c)
    # Python started in the background of a non-interactive shell (`cmd &`, nohup) inherits SIGINT
    # ignored, and interrupt_main() then does nothing: give the test the handler a terminal run has
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    t0 = time.monotonic()
    try:
        with arm:
            timer.start()
            seen["move_to"] = arm.move_to(target)
            seen["move_s"] = time.monotonic() - t0
            time.sleep(5)  # not reached in a passing run
    except KeyboardInterrupt:
        pass
    else:
        pytest.fail(f"no KeyboardInterrupt reached the caller: {seen}")
    finally:
        timer.cancel()
        signal.signal(signal.SIGINT, handler)
    assert "move_to" not in seen, f"the interrupt came after the move ({seen})"
    names = _names(emu)
    assert "STOPL" in names and names[-1] == "STOP_SCRIPT"
    st = _wait_still(emu)
    assert not st["program_running"]
    assert np.linalg.norm(np.asarray(st["tcp_pose"][:3]) - target[:3]) > 0.02


def test_an_exception_in_the_with_block_stops_and_disconnects(make_arm, emu):
    arm = make_arm()
    with pytest.raises(RuntimeError, match="boom"):
        with arm:
            assert arm.move_to(_target(arm, dz=0.03))
            raise RuntimeError("boom")
    assert _names(emu)[-1] == "STOP_SCRIPT"
    assert not emu.state()["program_running"]
    assert arm._receive is None and arm._control is None  # disconnected
    n = emu.counters().get("connections", 0)
    time.sleep(0.6)
    assert emu.counters().get("connections", 0) == n, "nothing reconnects after close()"


def test_dry_run_logs_the_commands_and_moves_nothing(make_arm, emu):
    arm = make_arm(dry_run=True)
    q0 = emu.state()["joints"]
    target = _target(arm, dx=0.05)
    assert arm.move_to(target)
    assert arm.dry_run_log[0].startswith("setTcp([0.0000, 0.0000, 0.2000")
    assert arm.dry_run_log[-1].startswith("moveL([") and arm.dry_run_log[-1].endswith("0.2500, 0.5000, True)")
    bad = target.copy()
    bad[2] = -1.0
    assert arm.move_to(bad) is False and arm.last_refusal is not None
    time.sleep(0.2)
    log = emu.log()
    assert not log.get("scripts") and not log.get("commands") and not log.get("packets")
    assert emu.state()["joints"] == pytest.approx(q0, abs=1e-4)


# --- the dashboard client and the preflight ----------------------------------------------------------
def test_dashboard_client_speaks_the_line_protocol(emu):
    from gondola_rt.drivers.dashboard import DashboardClient, DashboardError

    with DashboardClient(HOST, emu.ports["dashboard"], timeout=2.0) as db:
        assert db.greeting.startswith("Connected: Universal Robots Dashboard Server")
        assert db.polyscope_version()[:2] == (3, 15)
        assert db.robot_mode() == "RUNNING" and db.safety_status() == "NORMAL"
        assert db.is_in_remote_control() is None  # CB3: no local/remote mode
        with pytest.raises(DashboardError, match="Cannot unlock"):
            db.unlock_protective_stop()
        with pytest.raises(DashboardError, match="Failed to execute: stop"):
            db.stop()  # nothing running
        with pytest.raises(DashboardError, match="Failed to execute: play"):
            db.play()  # nothing uploaded
        assert db.program_state().startswith("STOPPED") and db.running() is False
        assert db.close_safety_popup() == "closing safety popup"
        emu.inject("protective_stop")
        assert db.safety_status() == "PROTECTIVE_STOP"
        with pytest.raises(DashboardError, match="5s"):
            db.unlock_protective_stop()  # too early
        time.sleep(UNLOCK_DELAY_S + 0.1)
        assert db.unlock_protective_stop() == "Protective stop releasing"
        assert db.safety_status() == "NORMAL"


def test_preflight_and_an_unreachable_robot(cell, emu):
    from gondola_rt.drivers.ur5 import URConnectionError, UR5Arm, check_ur5

    lines = check_ur5(HOST, timeout=1.0)
    assert all(ok for ok, _ in lines), lines
    assert any("ur_rtde" in text for _, text in lines)
    emu.inject("drop_connection")  # nothing listens now
    time.sleep(0.2)
    lines = check_ur5(HOST, timeout=0.5)
    bad = [text for ok, text in lines if not ok]
    assert bad and all("robot.host" in t for t in bad if "cannot reach" in t)
    t0 = time.monotonic()
    with pytest.raises(URConnectionError, match="cannot reach the UR controller"):
        UR5Arm(cell, host=HOST, probe_timeout=0.5)
    assert time.monotonic() - t0 < 5.0


# --- the emulator itself, through the real client and raw RTDE ----------------------------------------
def _bounded(fn, *args, timeout=5.0):
    """Run a direct ur_rtde call on a thread (it releases the GIL) and fail if it does not return."""
    out = {}

    def run():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # handed to the test
            out["error"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    if t.is_alive():
        pytest.fail(f"{getattr(fn, '__name__', fn)}{args} did not return within {timeout} s")
    if "error" in out:
        raise out["error"]
    return out["value"]


def _rtde_msg(sock, typ, payload=b""):
    import struct

    sock.sendall(struct.pack(">HB", len(payload) + 3, typ) + payload)
    size, rtyp = struct.unpack(">HB", emu_mod._recv_exact(sock, 3))
    return rtyp, emu_mod._recv_exact(sock, size - 3)


def test_emulator_speaks_rtde_v2_and_runs_movej_stopj_for_the_real_client(emu, cell):
    import socket
    import struct

    import rtde_control
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(HOST)
    c = rtde_control.RTDEControlInterface(HOST)
    try:
        # data packages at the requested rate (CB3: 125 Hz)
        t0, ts0 = time.monotonic(), r.getTimestamp()
        time.sleep(0.5)
        rate = (r.getTimestamp() - ts0) / (time.monotonic() - t0)
        assert 0.8 < rate < 1.2, "controller time advances in step with wall time"
        # moveJ (sync) reaches the joint target; FK/IK answered by the emulated script
        q1 = np.asarray(r.getActualQ()) + np.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.2])
        assert _bounded(c.moveJ, q1.tolist(), 1.0, 1.4)
        assert np.allclose(r.getActualQ(), q1, atol=2e-3)
        # (ur_rtde 1.6.5's getForwardKinematics(q, tcp) packs 12 doubles into a 7-field recipe, which the
        # emulator, like a controller, drops; the no-argument form is consistent)
        fk = _bounded(c.getForwardKinematics)
        assert np.allclose(kin.matrix_from_ur_pose(fk), kin.flange_from_joints(r.getActualQ()), atol=1e-3)
        # an async moveJ stopped with stopJ ends short of its target
        q2 = q1 - 0.6
        assert _bounded(c.moveJ, q2.tolist(), 0.5, 1.0, True)
        time.sleep(0.3)
        _bounded(c.stopJ, 2.0)
        time.sleep(0.2)
        q_now = np.asarray(r.getActualQ())
        assert np.abs(q_now - q2).max() > 0.2 and np.abs(np.asarray(r.getActualQd())).max() < 1e-3
        names = _names(emu)
        assert names[-4:] == ["MOVEJ", "GET_FORWARD_KINEMATICS_DEFAULT", "MOVEJ", "STOPJ"]
        # raw RTDE: protocol versions, NOT_FOUND outputs, IN_USE inputs (input_int_register_0 is ur_rtde's)
        with socket.create_connection((HOST, emu.ports["rtde"]), timeout=2.0) as s:
            assert _rtde_msg(s, 86, struct.pack(">H", 3)) == (86, b"\x00")  # v3 refused
            assert _rtde_msg(s, 86, struct.pack(">H", 2)) == (86, b"\x01")
            typ, body = _rtde_msg(s, 118)
            assert struct.unpack(">IIII", body)[:2] == (3, 15)
            typ, body = _rtde_msg(s, 79, struct.pack(">d", 125.0) + b"actual_q,no_such_field")
            assert body[0] == 0 and body[1:].decode() == "VECTOR6D,NOT_FOUND"
            typ, body = _rtde_msg(s, 73, b"input_int_register_0,input_double_register_40")
            assert body[0] == 0 and body[1:].decode() == "IN_USE,DOUBLE"
            typ, body = _rtde_msg(s, 73, b"input_double_register_40")
            assert body[0] == 1 and body[1:].decode() == "DOUBLE"
    finally:
        _bounded(c.stopScript)
        _bounded(c.disconnect)
        _bounded(r.disconnect)


def test_local_control_mode_is_refused_with_the_fix(cell, emu):
    from gondola_rt.drivers.ur5 import URConnectionError, UR5Arm, check_ur5

    emu.call("set", polyscope="5.11.1.108318", remote_control=False)  # e-Series in Local control
    with pytest.raises(URConnectionError, match="switch it to Remote Control on the teach pendant"):
        UR5Arm(cell, host=HOST)
    assert not emu.log().get("scripts"), "nothing was uploaded"
    lines = check_ur5(HOST, timeout=1.0)
    assert any("Local control" in text and "Remote Control" in text and not ok for ok, text in lines), lines
