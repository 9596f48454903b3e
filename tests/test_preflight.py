"""Preflight on loopback: a dashboard stub, an RTDE listener, the RG6 emulator and software cameras."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from gondola_rt.cell import load_cell
from gondola_rt.drivers.preflight import CheckResult, all_ok, format_report, preflight
from peers.realsense_soft import SoftCameraSpec, SoftRig
from peers.rg6_server import RG6Server, free_port

CELL = load_cell("d435x3")
E_SERIES = {
    "PolyscopeVersion": "URSoftware 5.11.1.108318 (Nov 03 2021)",
    "is in remote control": "true",
    "robotmode": "Robotmode: RUNNING",
    "safetystatus": "Safetystatus: NORMAL",
}


class LineServer:
    """A loopback TCP server: `replies` maps a command line to its answer (None: accept, stay silent)."""

    def __init__(self, replies: dict[str, str] | None, greeting: str | None = "Connected: Universal Robots Dashboard Server") -> None:
        self.replies, self.greeting = replies, greeting
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.stop = threading.Event()
        self.commands: list[str] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(0.2)
        with conn:
            if self.replies is None:  # a silent peer
                self.stop.wait(3.0)
                return
            if self.greeting:
                conn.sendall((self.greeting + "\n").encode())
            buf = b""
            while not self.stop.is_set():
                try:
                    chunk = conn.recv(1024)
                except socket.timeout:
                    continue
                except OSError:
                    return
                if not chunk:
                    return
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    cmd = line.decode().strip()
                    self.commands.append(cmd)
                    conn.sendall((self.replies.get(cmd, f"could not understand: '{cmd}'") + "\n").encode())

    def close(self) -> None:
        self.stop.set()
        self.sock.close()
        self.thread.join(timeout=1.0)


@pytest.fixture
def rig():
    r = SoftRig([SoftCameraSpec(serial=c.serial, color_intrinsics=(c.fx, c.fy, c.cx, c.cy)) for c in CELL.cameras])
    yield r
    r.close()


@pytest.fixture
def gripper_server():
    with RG6Server() as srv:
        yield srv


@pytest.fixture
def robot():
    made = []

    def make(replies=E_SERIES):
        rtde, dash = LineServer({}, greeting=None), LineServer(replies)
        made.extend([rtde, dash])
        return rtde.port, dash.port, dash

    yield make
    for s in made:
        s.close()


def run(rtde_port, dash_port, gripper_server, rig=None, **kw) -> dict[str, CheckResult]:
    res = preflight(CELL, host="127.0.0.1", rtde_port=rtde_port, dashboard_port=dash_port,
                    gripper_host=gripper_server.host if gripper_server else "127.0.0.1",
                    gripper_port=gripper_server.port if gripper_server else free_port(),
                    rs_context=rig.context() if rig else None, timeout_s=0.5, **kw)
    names = [r.name for r in res]
    assert len(names) == len(set(names)), names
    return {r.name: r for r in res}


def test_a_ready_cell_passes_every_check(robot, gripper_server, rig):
    rtde, dash, stub = robot()
    res = run(rtde, dash, gripper_server, rig)
    assert list(res) == ["robot.rtde", "robot.dashboard", "robot.remote_control", "robot.mode", "robot.safety",
                         "gripper", "camera.front_left", "camera.front_right", "camera.overhead"]
    assert all_ok(res.values()), format_report(list(res.values()))
    assert "Remote Control" in res["robot.remote_control"].message
    assert "160.0 mm" in res["gripper"].message
    assert "USB 3.2" in res["camera.overhead"].message
    report = format_report(list(res.values()))
    assert report.splitlines()[-1] == "preflight: all 9 checks passed"
    assert len(report.splitlines()) == 10 and "fix:" not in report
    assert "is in remote control" in stub.commands


def test_an_unreachable_robot_says_so_with_the_fix(gripper_server, rig):
    closed = free_port()
    t0 = time.monotonic()
    res = run(closed, closed, gripper_server, rig)
    assert time.monotonic() - t0 < 5.0
    r = res["robot.rtde"]
    assert not r.ok and f"127.0.0.1:{closed} refused" in r.message and "robot.host" in r.fix
    assert not res["robot.dashboard"].ok and "29999" not in res["robot.dashboard"].message  # the port used
    assert "robot.mode" not in res  # nothing more is asked of a dashboard that is not there
    assert res["gripper"].ok and res["camera.front_left"].ok
    lines = format_report(list(res.values())).splitlines()
    assert lines[0].startswith("FAIL  robot.rtde") and " -> fix: " in lines[0]
    assert lines[-1] == "preflight: 2 of 6 checks failed"


def test_a_silent_dashboard_is_bounded(robot, gripper_server):
    rtde, _, _ = robot()
    silent = LineServer(None)
    try:
        t0 = time.monotonic()
        res = run(rtde, silent.port, gripper_server, cameras=False)
        assert time.monotonic() - t0 < 3.0
        assert res["robot.rtde"].ok
        assert not res["robot.dashboard"].ok and "did not answer" in res["robot.dashboard"].message
    finally:
        silent.close()


def test_local_mode_power_off_and_protective_stop_each_get_a_fix(robot, gripper_server):
    rtde, dash, _ = robot({**E_SERIES, "is in remote control": "false", "robotmode": "Robotmode: POWER_OFF",
                           "safetystatus": "Safetystatus: PROTECTIVE_STOP"})
    res = run(rtde, dash, gripper_server, cameras=False)
    assert res["robot.dashboard"].ok
    rc, mode, safety = res["robot.remote_control"], res["robot.mode"], res["robot.safety"]
    assert not rc.ok and "Local Control" in rc.message and "Remote Control" in rc.fix
    assert not mode.ok and "POWER_OFF" in mode.message and "brakes" in mode.fix
    assert not safety.ok and "PROTECTIVE_STOP" in safety.message and "protective stop" in safety.fix


def test_a_cb3_has_no_remote_mode_and_passes(robot, gripper_server):
    rtde, dash, stub = robot({**E_SERIES, "PolyscopeVersion": "URSoftware 3.15.7.106331 (Oct 18 2021)",
                              "safetystatus": "Safetystatus: NORMAL"})
    res = run(rtde, dash, gripper_server, cameras=False)
    assert res["robot.remote_control"].ok and "no local/remote mode" in res["robot.remote_control"].message
    assert "is in remote control" not in stub.commands
    emergency = robot({**E_SERIES, "safetystatus": "Safetystatus: ROBOT_EMERGENCY_STOP"})
    res = run(emergency[0], emergency[1], gripper_server, cameras=False)
    assert not res["robot.safety"].ok and "emergency stop button" in res["robot.safety"].fix


def test_gripper_unreachable_and_safety_error(robot):
    rtde, dash, _ = robot()
    res = run(rtde, dash, None, cameras=False)
    g = res["gripper"]
    assert not g.ok and "cannot connect to the RG6 Compute Box 127.0.0.1" in g.message and "192.168.1.1" in g.fix
    with RG6Server() as srv:
        srv.emulator.inject_safety_error()
        g = run(rtde, dash, srv, cameras=False)["gripper"]
        assert not g.ok and "safety" in g.message and "power-cycle" in g.fix


def test_cameras_missing_with_a_real_context(robot, gripper_server):
    """This host has no RealSense: the real rs.context() enumerates none."""
    rtde, dash, _ = robot()
    res = run(rtde, dash, gripper_server)
    for c in CELL.cameras:
        r = res[f"camera.{c.name}"]
        assert not r.ok and c.serial in r.message and "0 RealSense found" in r.message
        assert "USB 3" in r.fix and "cameras[" in r.fix


def test_a_wrong_serial_and_a_usb2_camera(robot, gripper_server):
    rtde, dash, _ = robot()
    c0, c1, c2 = CELL.cameras
    rig = SoftRig([SoftCameraSpec(serial="999999999999", color_intrinsics=(c0.fx, c0.fy, c0.cx, c0.cy)),
                   SoftCameraSpec(serial=c1.serial, color_intrinsics=(c1.fx, c1.fy, c1.cx, c1.cy), usb="2.1"),
                   SoftCameraSpec(serial=c2.serial, color_intrinsics=(c2.fx, c2.fy, c2.cx, c2.cy))])
    try:
        res = run(rtde, dash, gripper_server, rig, robot=False, gripper=False)
    finally:
        rig.close()
    assert list(res) == ["camera.front_left", "camera.front_right", "camera.overhead"]
    miss, usb2, fine = res.values()
    assert not miss.ok and "not in the cell file: 999999999999" in miss.message and "cameras[0].serial" in miss.fix
    assert not usb2.ok and "USB 2.1" in usb2.message and "USB 3 port" in usb2.fix
    assert fine.ok


def test_the_drivers_import_their_libraries_lazily():
    import subprocess
    import sys

    code = ("import sys, gondola_rt.drivers.preflight, gondola_rt.drivers.rg6, gondola_rt.drivers.realsense; "
            "print(sorted(m for m in ('pymodbus', 'pyrealsense2') if m in sys.modules))")
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True, cwd=root)
    assert out.stdout.strip() == "[]"
