"""The UR5 through ur_rtde (robot_io.md §1, §6); implements `Arm`.

    with UR5Arm(load_cell("d435x3")) as arm:          # host: the cell's robot.host
        ok = arm.move_to(pose_xyz_qxyzw, speed, accel)  # False, never an exception, when it did not complete
        if not ok:
            print(arm.last_error, arm.last_status.describe())

What it does, in order:

* **Connect**: a pure-Python probe of the dashboard (29999), RTDE (30004, protocol v2) and script
  (30003) ports first — ur_rtde's constructors hold the GIL and can block on a silent controller,
  so they are only called once the controller has answered; then the dashboard's remote-control
  state (PolyScope >= 5.6), robot mode and safety status; then `RTDEReceiveInterface` and
  `RTDEControlInterface` (which uploads ur_rtde's control script), and `setTcp(cell tcp_offset)`.
  A robot that is not ready (powered off, protective-stopped) connects read-only; `recover()` fixes it.
* **move_to**: the safety envelope (`SafetyEnvelope.from_cell`) checks the target, the commanded
  speed/acceleration and the step from the current TCP *before* anything is sent — a refused
  target returns False with `last_refusal` and no packet leaves the process. The key pose
  `[x y z qx qy qz qw]` becomes `[x y z rx ry rz]` (a rotation vector) and goes out as an
  asynchronous `moveL` with the cell's limits; then every cycle (8 ms) the driver kicks the
  watchdog and reads the safety mode, safety status bits, robot status, runtime state,
  `isProtectiveStopped`/`isEmergencyStopped`, the connection and the freshness of the state
  stream, until the async operation ends and the TCP is within `goal_tolerance` of the target.
* **Watchdog**: armed (`setWatchdog(watchdog_hz)`) when the first motion is sent, i.e. when a plan
  starts running, and kicked from then on — every cycle during a move, by a keep-alive between
  moves — until `close()`. If this process hangs, dies or loses the network for longer than
  1/watchdog_hz, the controller stops the program and the arm.
* **Stops**: a protective or emergency stop, a dropped connection, a stale state stream, a
  controller-side script error or a timeout make the move return False, record why in `last_error`
  and `fault` (with the safety status), and end the control script; later moves return False until
  `recover()`. Nothing recovers by itself.
* **recover()** (explicit only): emergency stop still pressed -> error saying so; protective stop ->
  wait until 5 s after it, `close safety popup`, `unlock protective stop`; power off -> `power on`,
  `brake release`; then re-upload the control script (`reuploadScript`, or reconnect after a lost
  connection), `setTcp` again and re-arm the watchdog with the next motion.
* **Ctrl-C / exceptions**: as a context manager, any exception stops the arm (`stopL`), ends the
  script (`stopScript`) and disconnects; `close()` does the same on a normal exit.
* **teach_mode()** (a context manager): free-drive for recording demonstrations by hand
  (`teachMode()`), with the watchdog armed and kicked, moves refused, and `endTeachMode()` on
  every exit (falling back to ending the control script, which ends free-drive too).
* **dry_run=True**: connects read-only (live state from `RTDEReceiveInterface`), checks every target
  exactly as above, and logs the commands it would send (`dry_run_log`) instead of moving. As
  the arm stays where it is, the step limit is checked from the last target it would have sent
  (from the live TCP for the first one), as it would be if the moves had run.

Every ur_rtde call runs on one worker thread (`RTDEControlInterface` is not thread-safe) and is
bounded by `call_timeout`: a call that does not return marks the driver faulted instead of hanging.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import socket
import struct
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.cell import kinematics as kin
from gondola_rt.loop.safety import SafetyEnvelope, Verdict
from gondola_rt.drivers.dashboard import DashboardClient, DashboardError

log = logging.getLogger(__name__)

DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT = 29999, 30004, 30003  # fixed by ur_rtde
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
SAFETY_BITS = ("normal", "reduced", "protective_stopped", "recovery", "safeguard_stopped", "system_emergency_stopped",
               "robot_emergency_stopped", "emergency_stopped", "violation", "fault", "stopped_due_to_safety")
RUNTIME_STATES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
RUNNING, POWER_OFF, IDLE = 7, 3, 5
ESTOP_MODES = {6, 7}
STOP_MODES = {3, 5, 6, 7, 8, 9, 12, 13}


class URError(RuntimeError):
    """Base class of the UR5 driver's errors."""


class URConnectionError(URError):
    """The controller cannot be reached or refused the connection; the message says how to fix it."""


class URTimeout(URError):
    """A ur_rtde call did not return in time (the driver is then faulted)."""


class URRecoveryError(URError):
    """`recover()` could not bring the robot back; the message says what a person must do."""


def _import_ur_rtde() -> tuple[Any, Any]:
    try:
        import rtde_control
        import rtde_receive
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("the UR5 driver needs ur_rtde: pip install ur-rtde (or gondola-rt[robot])") from e
    return rtde_control, rtde_receive


# --- status -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class URStatus:
    """One reading of the robot's safety and program state (from RTDE, every cycle)."""

    connected: bool
    fresh: bool  # the RTDE state stream is advancing
    robot_mode: int
    safety_mode: int
    safety_status_bits: int
    robot_status_bits: int
    runtime_state: int
    program_running: bool
    protective_stop: bool
    emergency_stop: bool
    timestamp: float
    async_running: bool = False
    async_op_id: int = -1

    @property
    def robot_mode_name(self) -> str:
        return ROBOT_MODES.get(self.robot_mode, str(self.robot_mode))

    @property
    def safety_mode_name(self) -> str:
        return SAFETY_MODES.get(self.safety_mode, str(self.safety_mode))

    @property
    def safety_flags(self) -> tuple[str, ...]:
        return tuple(n for i, n in enumerate(SAFETY_BITS) if self.safety_status_bits >> i & 1)

    @property
    def stopped_by_safety(self) -> bool:
        return self.protective_stop or self.emergency_stop or self.safety_mode in STOP_MODES

    @property
    def ok(self) -> bool:
        """Connected, fresh, no safety stop, arm running and the control script playing."""
        return (self.connected and self.fresh and not self.stopped_by_safety and self.robot_mode == RUNNING
                and self.program_running)

    def describe(self) -> str:
        parts = []
        if not self.connected:
            parts.append("RTDE disconnected")
        elif not self.fresh:
            parts.append("RTDE state stream stale")
        parts.append(f"safety mode {self.safety_mode_name}")
        parts.append(f"safety status bits 0x{self.safety_status_bits:x} ({', '.join(self.safety_flags) or 'none'})")
        parts.append(f"robot mode {self.robot_mode_name}")
        parts.append(f"program {'running' if self.program_running else 'not running'}"
                     f" (runtime state {RUNTIME_STATES.get(self.runtime_state, self.runtime_state)})")
        return ", ".join(parts)


# --- probing without ur_rtde (bounded, no GIL held) ------------------------------------------------
def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("closed")
        buf += chunk
    return buf


def probe(host: str, timeout: float = 2.0) -> dict[str, Any]:
    """Check the three ports ur_rtde needs with plain sockets. Returns {"problems": [...], ...}."""
    out: dict[str, Any] = {"host": host, "problems": []}
    try:
        with DashboardClient(host, DASHBOARD_PORT, timeout) as db:
            out["polyscope"] = ".".join(map(str, db.polyscope_version()))
    except (DashboardError, OSError) as e:
        out["problems"].append(f"dashboard {host}:{DASHBOARD_PORT}: {e}")
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout) as s:
            s.settimeout(timeout)
            s.sendall(struct.pack(">HBH", 5, 86, 2))  # V: request protocol version 2
            size, typ = struct.unpack(">HB", _recv_exact(s, 3))
            body = _recv_exact(s, size - 3)
            if typ != 86 or not body or not body[0]:
                raise ConnectionError("the controller does not accept RTDE protocol version 2")
            s.sendall(struct.pack(">HB", 3, 118))  # v: controller version
            size, typ = struct.unpack(">HB", _recv_exact(s, 3))
            body = _recv_exact(s, size - 3)
            if typ == 118 and len(body) >= 16:
                out["controller"] = ".".join(str(x) for x in struct.unpack(">IIII", body[:16]))
    except (OSError, ConnectionError, struct.error) as e:
        out["problems"].append(f"RTDE {host}:{RTDE_PORT}: {getattr(e, 'strerror', None) or e}")
    try:
        with socket.create_connection((host, SCRIPT_PORT), timeout=timeout):
            pass
    except OSError as e:
        out["problems"].append(f"script port {host}:{SCRIPT_PORT}: {e.strerror or e}")
    return out


def check_ur5(host: str, timeout: float = 2.0) -> list[tuple[bool, str]]:
    """Preflight lines (ok, text) for `--check`: ports, PolyScope, remote control, modes, ur_rtde."""
    lines: list[tuple[bool, str]] = []
    p = probe(host, timeout)
    if p["problems"]:
        for msg in p["problems"]:
            lines.append((False, f"UR5: cannot reach {msg} - check the robot is on, the cable, and that "
                                 f"robot.host ({host}) is the robot's IP (pendant: Settings > System > Network)"))
    else:
        lines.append((True, f"UR5 at {host}: dashboard, RTDE (v2, controller {p.get('controller', '?')}) and script ports answer"))
    if "polyscope" in p:
        try:
            with DashboardClient(host, DASHBOARD_PORT, timeout) as db:
                remote = db.is_in_remote_control()
                if remote is False:
                    lines.append((False, "UR5: the robot is in Local control - switch to Remote Control on the "
                                         "pendant (top right: Local/Remote; enable it in Settings > System > Remote Control)"))
                else:
                    lines.append((True, "UR5: remote control " + ("on" if remote else "not needed (PolyScope "
                                                                      f"{p['polyscope']} has no local/remote mode)")))
                rm, sm = db.robot_mode(), db.safety_status()
                lines.append((rm == "RUNNING", f"UR5: robot mode {rm}" + ("" if rm == "RUNNING" else
                              " - power on and release the brakes on the pendant (or let `recover()` do it)")))
                lines.append((sm in ("NORMAL", "REDUCED"), f"UR5: safety {sm}" + ("" if sm in ("NORMAL", "REDUCED") else
                              " - clear it on the pendant (release the e-stop / unlock the protective stop)")))
        except (DashboardError, OSError) as e:
            lines.append((False, f"UR5: dashboard query failed: {e}"))
    try:
        import importlib.metadata as md

        _import_ur_rtde()
        lines.append((True, f"UR5: ur_rtde {md.version('ur-rtde')} installed"))
    except Exception as e:  # ImportError or metadata missing
        lines.append((False, f"UR5: {e}"))
    return lines


# --- one worker thread for every ur_rtde call -------------------------------------------------------
class _Worker:
    """Runs calls one at a time on its own thread, each bounded by a timeout; `idle` runs when due."""

    def __init__(self, name: str, idle: Callable[[], None] | None = None, idle_period: float = 0.025) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.idle = idle
        self.idle_period = idle_period
        self.stuck: str | None = None  # the call that did not return
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    def _run(self) -> None:
        next_idle = time.monotonic() + self.idle_period
        while True:
            try:
                item = self._q.get(timeout=max(0.0, next_idle - time.monotonic()))
            except queue.Empty:
                item = False
            if item is None:
                return
            if item:
                fn, args, fut = item
                if fut.set_running_or_notify_cancel():
                    try:
                        fut.set_result(fn(*args))
                    except BaseException as e:  # handed to the caller
                        fut.set_exception(e)
            if time.monotonic() >= next_idle:
                next_idle = time.monotonic() + self.idle_period
                if self.idle is not None:
                    try:
                        self.idle()
                    except Exception:
                        log.debug("UR5 keep-alive failed", exc_info=True)

    def call(self, what: str, fn: Callable[..., Any], *args: Any, timeout: float) -> Any:
        if self._closed:
            raise URError(f"the UR5 driver is closed (call {what})")
        if self.stuck is not None:
            raise URTimeout(f"ur_rtde call {self.stuck} never returned; not calling {what}")
        fut: Future = Future()
        self._q.put((fn, args, fut))
        try:
            return fut.result(timeout)
        except TimeoutError:
            self.stuck = what
            raise URTimeout(f"ur_rtde call {what} did not return within {timeout:.1f} s") from None

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, timeout: float = 2.0) -> None:
        if not self._closed:
            self._closed = True
            self._q.put(None)
            self._thread.join(timeout)


# --- the driver -------------------------------------------------------------------------------------------
class UR5Arm:
    """A UR5 behind `Arm`: TCP poses are [x y z qx qy qz qw] in the robot base frame (metres)."""

    def __init__(
        self,
        cell: Any,
        *,
        host: str | None = None,
        dry_run: bool = False,
        connect: bool = True,
        frequency: float = -1.0,
        watchdog_hz: float = 10.0,
        cycle_s: float = 0.008,
        goal_tolerance: float = 0.005,
        angle_tolerance: float = 0.02,
        call_timeout: float = 5.0,
        stale_after: float = 0.5,
        stop_accel: float = 2.0,
        unlock_wait_s: float = 5.0,
        probe_timeout: float = 2.0,
        envelope: SafetyEnvelope | None = None,
        gripper_width: Callable[[], float] | None = None,
    ) -> None:
        self.cell = cell
        self.host = host or cell.robot.host
        self.dry_run = bool(dry_run)
        self.frequency = float(frequency)
        self.watchdog_hz = float(watchdog_hz)
        self.cycle_s = float(cycle_s)
        self.goal_tolerance = float(goal_tolerance)
        self.angle_tolerance = float(angle_tolerance)
        self.call_timeout = float(call_timeout)
        self.stale_after = float(stale_after)
        self.stop_accel = float(stop_accel)
        self.unlock_wait_s = float(unlock_wait_s)
        self.probe_timeout = float(probe_timeout)
        self.limits = cell.limits
        self.envelope = envelope or SafetyEnvelope.from_cell(cell)
        self.tcp_offset = [float(x) for x in np.asarray(cell.robot.tcp_offset, dtype=np.float64)]
        self._gripper_width = gripper_width
        self._poser: Any = None
        self._flange_from_tcp = kin.matrix_from_ur_pose(np.asarray(self.tcp_offset))
        self._cycle_hooks: list[Callable[[NDArray[np.float64]], None]] = []

        self.last_error: str | None = None
        self.last_refusal: Verdict | None = None
        self.last_status: URStatus | None = None
        self.fault: str | None = None  # set by a stop/loss; cleared by recover()
        self.dry_run_log: list[str] = []
        self._dry_pose: NDArray[np.float64] | None = None  # dry run: the last target it would have sent
        self.command_counts: dict[str, int] = {}  # control commands sent (logged, in dry run) by name

        self._control: Any = None
        self._receive: Any = None
        self._zombies: list[Any] = []  # interfaces a stuck call may still use: never destroyed
        self._lost = False
        self._watchdog_armed = False
        self._last_kick = 0.0
        self._kick_period = 1.0 / (4.0 * self.watchdog_hz) if self.watchdog_hz > 0 else math.inf
        self._last_ts: float | None = None
        self._last_ts_change = time.monotonic()
        self._stop_seen_at: float | None = None
        self._closed = False
        self._teaching = False  # inside teach_mode(): free-drive, no moves
        self._worker = _Worker("ur5-rtde", idle=self._keepalive, idle_period=min(self._kick_period, 0.05))
        if connect:
            self.connect()

    # --- connection -----------------------------------------------------------------------------
    def connect(self) -> None:
        """Probe, check the dashboard, connect RTDE receive (+ control unless dry-run), setTcp.

        On failure everything this call opened is closed again and URConnectionError says why."""
        if self._worker.closed:
            self._worker = _Worker("ur5-rtde", idle=self._keepalive, idle_period=min(self._kick_period, 0.05))
        self._closed = False
        try:
            self._connect()
        except BaseException:
            self._disconnect_interfaces()
            raise

    def _connect(self) -> None:
        rtde_control, rtde_receive = _import_ur_rtde()
        p = probe(self.host, self.probe_timeout)
        if p["problems"]:
            raise URConnectionError(
                f"cannot reach the UR controller at {self.host}: {'; '.join(p['problems'])}. Check that the robot is "
                f"on, the network cable, and that the cell's robot.host ({self.host}) is the robot's IP")
        try:
            with DashboardClient(self.host, DASHBOARD_PORT, self.probe_timeout) as db:
                remote = db.is_in_remote_control()
                rm, sm = db.robot_mode(), db.safety_status()
        except DashboardError as e:
            raise URConnectionError(f"the UR dashboard server at {self.host} failed: {e}") from e
        if remote is False and not self.dry_run:
            raise URConnectionError(
                "the robot is in Local control: switch it to Remote Control on the teach pendant (ur_rtde needs it "
                "to upload its control script)")
        try:
            self._receive = rtde_receive.RTDEReceiveInterface(self.host, self.frequency)
        except Exception as e:
            raise URConnectionError(f"RTDEReceiveInterface({self.host}) failed: {e}") from e
        self._lost = False
        self._last_ts, self._last_ts_change = None, time.monotonic()
        if self.dry_run:
            log.info("UR5 %s: dry run, read-only (PolyScope %s, robot %s, safety %s)", self.host, p.get("polyscope"), rm, sm)
            self._send("setTcp", self.tcp_offset)
            return
        if rm != "RUNNING" or sm not in ("NORMAL", "REDUCED"):
            self.fault = (f"the robot is not ready (robot mode {rm}, safety {sm}): fix it on the pendant or call "
                          "recover(); connected read-only")
            self.last_error = self.fault
            log.error("UR5 %s: %s", self.host, self.fault)
            return
        self._connect_control(rtde_control)
        log.info("UR5 %s: connected (PolyScope %s, controller %s), TCP %s", self.host, p.get("polyscope"),
                 p.get("controller"), self.tcp_offset)

    def _connect_control(self, rtde_control: Any = None) -> None:
        if rtde_control is None:
            rtde_control, _ = _import_ur_rtde()
        try:
            self._control = rtde_control.RTDEControlInterface(self.host, self.frequency)
        except Exception as e:
            raise URConnectionError(f"RTDEControlInterface({self.host}) failed: {e}") from e
        self._watchdog_armed = False
        if not self._call("setTcp", self._control.setTcp, self.tcp_offset):
            raise URConnectionError(f"setTcp({self.tcp_offset}) was refused by the controller: {self._status().describe()}")
        self._wait_new_state()

    def _wait_new_state(self, packets: int = 3, timeout: float = 1.0) -> None:
        """Let the receive stream catch up (e.g. report the TCP after setTcp): `packets` new timestamps."""
        r = self._receive
        if r is None:
            return
        deadline = time.monotonic() + timeout
        last, seen = r.getTimestamp(), 0
        while seen < packets and time.monotonic() < deadline:
            time.sleep(0.002)
            ts = r.getTimestamp()
            if ts != last:
                last, seen = ts, seen + 1

    @property
    def connected(self) -> bool:
        return self._receive is not None and not self._lost

    def _call(self, what: str, fn: Callable[..., Any], *args: Any, timeout: float | None = None) -> Any:
        return self._worker.call(what, fn, *args, timeout=self.call_timeout if timeout is None else timeout)

    def _send(self, name: str, *args: Any, timeout: float | None = None) -> Any:
        """A control command: logged instead of sent in dry-run mode."""
        self.command_counts[name] = self.command_counts.get(name, 0) + 1
        if self.dry_run:
            text = f"{name}({', '.join(_fmt_arg(a) for a in args)})"
            self.dry_run_log.append(text)
            log.info("UR5 dry run: would send %s", text)
            return True
        if self._control is None:
            raise URError(f"{name}: the control interface is not connected ({self.fault or 'not connected'})")
        return self._call(name, getattr(self._control, name), *args, timeout=timeout)

    def _keepalive(self) -> None:
        """Worker idle hook: kick the armed watchdog between moves."""
        if (self._watchdog_armed and self._control is not None and not self._lost and self.fault is None
                and time.monotonic() - self._last_kick >= self._kick_period):
            self._control.kickWatchdog()
            self._last_kick = time.monotonic()

    # --- state --------------------------------------------------------------------------------
    def _require_receive(self) -> Any:
        if self._receive is None:
            raise URError(f"the UR5 at {self.host} is not connected")
        return self._receive

    def joints(self) -> NDArray[np.float64]:
        return np.asarray(self._require_receive().getActualQ(), dtype=np.float64)

    def joint_velocities(self) -> NDArray[np.float64]:
        """getActualQd: rad/s."""
        return np.asarray(self._require_receive().getActualQd(), dtype=np.float64)

    def ur_tcp_pose(self) -> NDArray[np.float64]:
        """getActualTCPPose: [x y z rx ry rz] with the cell's TCP offset.

        In dry-run mode no setTcp is sent, so the TCP is computed from the actual joints and the
        cell's offset (the controller's installed TCP may differ)."""
        if self.dry_run:
            return kin.ur_pose_from_matrix(kin.flange_from_joints(self.joints()) @ self._flange_from_tcp)
        return np.asarray(self._require_receive().getActualTCPPose(), dtype=np.float64)

    def tcp_pose(self) -> NDArray[np.float64]:
        p = self.ur_tcp_pose()
        return np.concatenate([p[:3], kin.quat_from_rotvec(p[3:])])

    def link_poses(self) -> NDArray[np.float64]:
        if self._poser is None:
            from gondola_rt.cell.robot_shapes import shapes_for_cell

            self._poser = shapes_for_cell(self.cell)[1]
        width = self._gripper_width() if self._gripper_width is not None else self.cell.gripper.width_max
        return self._poser.world_from_link(self.joints(), width)

    def add_cycle_hook(self, fn: Callable[[NDArray[np.float64]], None]) -> None:
        """Call fn(actual joints) every control cycle while a move or a stop is supervised (e.g. a
        digital twin that follows the arm). An exception in fn stops the move safely."""
        self._cycle_hooks.append(fn)

    def _run_cycle_hooks(self) -> None:
        if self._cycle_hooks:
            q = self.joints()
            for fn in self._cycle_hooks:
                fn(q)

    def set_gripper_width_source(self, fn: Callable[[], float]) -> None:
        """Where link_poses() gets the finger opening (e.g. the RG6 driver's width)."""
        self._gripper_width = fn

    def _status_job(self, kick: bool) -> dict[str, Any]:
        c, r = self._control, self._receive
        if kick and c is not None:
            c.kickWatchdog()
            self._last_kick = time.monotonic()
        d: dict[str, Any] = {
            "connected": bool(r.isConnected()) and (c is None or bool(c.isConnected())),
            "timestamp": float(r.getTimestamp()), "safety_mode": int(r.getSafetyMode()),
            "safety_status_bits": int(r.getSafetyStatusBits()), "robot_mode": int(r.getRobotMode()),
            "runtime_state": int(r.getRuntimeState()), "protective_stop": bool(r.isProtectiveStopped()),
            "emergency_stop": bool(r.isEmergencyStopped()),
        }
        if c is not None:
            d["robot_status_bits"] = int(c.getRobotStatus())  # in sync with script uploads (ur_rtde header)
            d["program_running"] = bool(c.isProgramRunning())
            a = c.getAsyncOperationProgressEx()
            d["async_running"], d["async_op_id"] = bool(a.isAsyncOperationRunning()), int(a.operationId())
        else:
            d["robot_status_bits"] = int(r.getRobotStatus())
            d["program_running"] = d["runtime_state"] == 2
        return d

    def _status(self, kick: bool = False) -> URStatus:
        """Read the safety/program state (every cycle during a move). Never raises."""
        if self._receive is None or self._lost:
            st = URStatus(False, False, 0, 0, 0, 0, 1, False, False, False, 0.0)
        else:
            try:
                d = self._call("status", self._status_job, kick, timeout=min(self.call_timeout, 2.0))
            except Exception as e:
                log.warning("UR5 %s: reading the status failed: %s", self.host, e)
                st = URStatus(False, False, 0, 0, 0, 0, 1, False, False, False, 0.0)
            else:
                now = time.monotonic()
                if d["timestamp"] != self._last_ts:
                    self._last_ts, self._last_ts_change = d["timestamp"], now
                st = URStatus(fresh=now - self._last_ts_change < self.stale_after, **d)
        self.last_status = st
        if st.stopped_by_safety and self._stop_seen_at is None:
            self._stop_seen_at = time.monotonic()
        return st

    def status(self) -> URStatus:
        """The robot's safety status now (safety mode, bits, robot mode, program, connection)."""
        return self._status()

    # --- motion -------------------------------------------------------------------------------
    def check(self, pose: ArrayLike, speed: float | None = None, accel: float | None = None) -> Verdict:
        """The envelope's verdict for a target from the current TCP (nothing is sent)."""
        v = self.limits.tcp_speed if speed is None else float(speed)
        a = self.limits.tcp_accel if accel is None else float(accel)
        try:
            current = self._dry_pose if self.dry_run and self._dry_pose is not None else self.tcp_pose()
        except Exception as e:  # no state: refuse rather than skip the step check
            return Verdict(False, f"cannot read the current TCP pose: {e}", "state")
        return self.envelope.check(pose, current, speed=v, accel=a)

    def _fail(self, why: str, status: URStatus | None = None, *, fault: bool = False) -> bool:
        st = status or self.last_status
        self.last_error = why if st is None else f"{why} [{st.describe()}]"
        if fault:
            self.fault = self.last_error
            log.error("UR5 %s: %s", self.host, self.last_error)
        else:
            log.warning("UR5 %s: %s", self.host, self.last_error)
        return False

    def move_to(self, pose: ArrayLike, speed: float | None = None, accel: float | None = None) -> bool:
        """Blocking straight-line TCP move (async moveL + a supervised wait). False when it did not complete."""
        self.last_error, self.last_refusal = None, None
        p = np.asarray(pose, dtype=np.float64).ravel()
        if p.shape == (9,):
            p = p[:7]
        v = self.limits.tcp_speed if speed is None else float(speed)
        a = self.limits.tcp_accel if accel is None else float(accel)
        verdict = self.check(p, v, a)
        if not verdict.ok:  # refused before anything is sent
            self.last_refusal = verdict
            self.last_error = f"refused by the safety envelope ({verdict.limit}): {verdict.reason}"
            log.warning("UR5 %s: %s", self.host, self.last_error)
            return False
        target = [*map(float, p[:3]), *map(float, kin.rotvec_from_quat(p[3:7]))]
        if self.dry_run:
            self._send("moveL", target, v, a, True)
            self._dry_pose = p[:7].copy()
            return True
        if self.fault is not None:
            return self._fail(f"not moving: the arm is faulted ({self.fault}); call recover()")
        if self._teaching:
            return self._fail("not moving: the arm is in teach mode (free-drive); leave teach_mode() first")
        try:
            return self._move(target, v, a)
        except KeyboardInterrupt:
            self._safe_stop("interrupted (Ctrl-C) during a move")
            raise
        except Exception as e:  # moves return False rather than raise
            self._safe_stop(f"error during a move: {e}")
            return self._fail(f"the move failed: {e}", fault=True)

    def _move(self, target: list[float], v: float, a: float) -> bool:
        st = self._status()
        if not st.ok:
            if st.stopped_by_safety or not st.connected or not st.fresh or not st.program_running:
                return self._stopped(self._settle(st), "before the move")
            return self._fail(f"not moving: the robot is not ready (robot mode {st.robot_mode_name})", st, fault=True)
        if not self._watchdog_armed and self.watchdog_hz > 0:
            if not self._send("setWatchdog", self.watchdog_hz):
                return self._stopped(self._settle(self._status()), "when the watchdog was set")
            self._watchdog_armed = True
            self._last_kick = time.monotonic()
        op0 = st.async_op_id
        current = self.ur_tcp_pose()
        dist = float(np.linalg.norm(np.asarray(target[:3]) - current[:3]))
        ang = kin.quat_angle(kin.quat_from_rotvec(target[3:]), kin.quat_from_rotvec(current[3:]))
        budget = 1.5 * (max(dist / v, ang / max(self.limits.tcp_angular_speed, 1e-3)) + v / a) + 2.0
        if not self._send("moveL", target, v, a, True):
            return self._stopped(self._settle(self._status()), "when moveL was sent")
        t0 = time.monotonic()
        started = False
        while True:
            t_cycle = time.monotonic()
            st = self._status(kick=True)
            self._run_cycle_hooks()
            if st.stopped_by_safety or not st.connected or not st.fresh:
                return self._stopped(st, "during the move")
            if not st.program_running:
                return self._stopped(self._settle(st), "during the move")
            started = started or st.async_op_id != op0 or st.async_running
            if started and not st.async_running:
                break
            if time.monotonic() - t0 > budget:
                self._safe_stop("move timed out")
                return self._fail(f"the move did not finish within {budget:.1f} s; stopped", st, fault=True)
            time.sleep(max(0.0, self.cycle_s - (time.monotonic() - t_cycle)))
        reached = self.ur_tcp_pose()
        err = float(np.linalg.norm(reached[:3] - np.asarray(target[:3])))
        aerr = kin.quat_angle(kin.quat_from_rotvec(reached[3:]), kin.quat_from_rotvec(target[3:]))
        if err > self.goal_tolerance or aerr > self.angle_tolerance:
            return self._fail(f"the move ended {1000 * err:.1f} mm / {math.degrees(aerr):.1f} deg from the target", st)
        return True

    def _settle(self, st: URStatus, timeout: float = 0.5) -> URStatus:
        """The control stream saw the program stop; the receive stream (safety mode) can lag a few
        packets behind. Re-read until both agree, so a protective stop is reported as one."""
        deadline = time.monotonic() + timeout
        while st.connected and st.runtime_state == 2 and not st.stopped_by_safety and time.monotonic() < deadline:
            time.sleep(self.cycle_s)
            st = self._status()
        return st

    def _stopped(self, st: URStatus, when: str) -> bool:
        """A safety stop or a lost connection: report it with the status, end the script, fault."""
        if not st.connected or not st.fresh:
            self._lost = True
            self._dashboard_stop()
            return self._fail(
                f"connection to the UR controller at {self.host} lost {when} "
                f"({'disconnected' if not st.connected else f'no state for {self.stale_after:.1f} s'}); the "
                f"controller's RTDE watchdog ({self.watchdog_hz:g} Hz) stops the program and the arm. Check the "
                "network, then call recover()", st, fault=True)
        if st.emergency_stop or st.safety_mode in ESTOP_MODES:
            kind = "emergency stop"
        elif st.protective_stop or st.safety_mode == 3:
            kind = "protective stop"
        elif st.stopped_by_safety:
            kind = f"safety stop ({st.safety_mode_name})"
        else:
            self._end_script()
            return self._fail(
                f"the control script is not running ({when}): a controller-side error (e.g. no inverse kinematics "
                "solution for the target, see the pendant's log) or the watchdog ended it; call recover()", st, fault=True)
        self._end_script()
        return self._fail(f"{kind} {when}; the arm is stopped and the control script ended; call recover() "
                          "after checking the cell", st, fault=True)

    def _end_script(self) -> None:
        if self.dry_run or self._control is None or self._lost:
            return
        try:
            self._call("stopScript", self._control.stopScript, timeout=3.0)
        except Exception as e:
            log.warning("UR5 %s: stopScript failed: %s", self.host, e)
        self._watchdog_armed = False

    def _dashboard_stop(self) -> None:
        """Best effort after a lost RTDE connection: `stop` on a fresh dashboard socket."""
        try:
            with DashboardClient(self.host, DASHBOARD_PORT, timeout=1.0) as db:
                log.warning("UR5 %s: dashboard stop: %s", self.host, db.send("stop"))
        except (DashboardError, OSError) as e:
            log.warning("UR5 %s: dashboard stop not possible (%s); the watchdog stops the arm", self.host, e)

    def _stop_motion(self) -> None:
        """stopL as an async operation, supervised like a move: the watchdog is kicked while the arm
        decelerates (a blocking stopL longer than 1/watchdog_hz would let the watchdog end the script)."""
        c = self._control
        st = self._status()
        if not st.program_running or not st.connected:
            return
        op0 = st.async_op_id
        self._call("stopL", c.stopL, self.stop_accel, True, timeout=3.0)
        deadline = time.monotonic() + 2.0 + self.limits.tcp_speed / max(self.stop_accel, 1e-3)
        started = False
        while time.monotonic() < deadline:
            t_cycle = time.monotonic()
            st = self._status(kick=True)
            try:
                self._run_cycle_hooks()
            except Exception:
                log.exception("UR5 %s: a cycle hook failed while stopping", self.host)
            if not st.program_running or not st.connected or not st.fresh:
                return
            started = started or st.async_op_id != op0 or st.async_running
            if started and not st.async_running:
                return
            time.sleep(max(0.0, self.cycle_s - (time.monotonic() - t_cycle)))
        log.warning("UR5 %s: the stop did not finish in time", self.host)

    def _safe_stop(self, why: str) -> None:
        """Stop the arm and end the control script; never raises."""
        log.warning("UR5 %s: safe stop: %s", self.host, why)
        self.stop()
        if self.dry_run:
            self._send("stopScript")
        elif self._control is not None and not self._lost and not self._worker.stuck:
            self._end_script()

    def stop(self) -> None:
        """Stop the arm where it is (stopL); the control script keeps running. Never raises."""
        if self.dry_run:
            self._send("stopL", self.stop_accel)
            return
        if self._control is None or self._lost or self._worker.stuck:
            if self._lost:
                self._dashboard_stop()
            return
        try:
            self._stop_motion()
        except Exception as e:
            log.warning("UR5 %s: stop failed: %s", self.host, e)

    # --- free-drive -----------------------------------------------------------------------------
    @property
    def teaching(self) -> bool:
        return self._teaching

    @contextlib.contextmanager
    def teach_mode(self, watchdog_hz: float = 2.0) -> Iterator["UR5Arm"]:
        """Free-drive for hand guiding (ur_rtde `teachMode()`), always left on exit (`endTeachMode()`),
        on Ctrl-C and on errors too. The watchdog is armed first (at `watchdog_hz`: a recorder's
        camera work can hold this process for longer than a move's 1/watchdog_hz), so a hung or
        dead process makes the controller stop the program, which ends free-drive. Moves are
        refused meanwhile; afterwards the watchdog is back at the driver's rate."""
        if self.dry_run:
            raise URError("teach mode needs a live connection: not in a dry run")
        if self.fault is not None or self._control is None:
            raise URError(f"cannot enter teach mode: {self.fault or 'the control interface is not connected'}; "
                          "call recover() or check the robot on the pendant")
        st = self._status()
        if not st.ok:
            raise URError(f"cannot enter teach mode: the robot is not ready [{st.describe()}]")
        hz = min(float(watchdog_hz), self.watchdog_hz) if self.watchdog_hz > 0 else float(watchdog_hz)
        if hz > 0:
            if not self._send("setWatchdog", hz):
                raise URError(f"setWatchdog({hz:g}) was refused [{self._status().describe()}]")
            self._watchdog_armed = True
            self._last_kick = time.monotonic()
        self._teaching = True
        try:
            if not self._send("teachMode"):
                raise URError(f"teachMode() was refused by the controller [{self._status().describe()}]")
            log.warning("UR5 %s: teach mode (free-drive) on: the arm can be moved by hand", self.host)
            yield self
        finally:
            self._end_teach_mode()
            if hz > 0 and self.watchdog_hz > 0 and self.fault is None:
                try:
                    self._send("setWatchdog", self.watchdog_hz)
                except Exception as e:
                    log.warning("UR5 %s: setting the watchdog back to %g Hz failed: %s", self.host, self.watchdog_hz, e)

    def _end_teach_mode(self) -> None:
        """endTeachMode(); when that fails, end the control script (which ends free-drive); when
        ur_rtde cannot be used, the dashboard's `stop`. Never raises; a second Ctrl-C does not
        skip the fallbacks."""
        ended = False
        for attempt in range(2):
            try:
                if self._control is not None and not self._lost and self._worker.stuck is None:
                    ended = bool(self._call("endTeachMode", self._control.endTeachMode, timeout=3.0))
                break
            except KeyboardInterrupt:
                log.warning("UR5 %s: Ctrl-C while leaving teach mode; still leaving it", self.host)
            except Exception as e:
                log.warning("UR5 %s: endTeachMode failed: %s", self.host, e)
                break
        self._teaching = False
        if ended:
            log.warning("UR5 %s: teach mode off", self.host)
            return
        log.error("UR5 %s: endTeachMode did not complete; ending the control script to end free-drive", self.host)
        if self._control is not None and not self._lost and self._worker.stuck is None:
            self._end_script()
        else:
            self._dashboard_stop()
        self.fault = self.fault or "teach mode could not be left normally; the control script was ended: call recover()"

    # --- recovery -----------------------------------------------------------------------------
    def recover(self, timeout: float = 30.0) -> URStatus:
        """The documented recovery path, only when asked: popup, unlock (>= 5 s), power, re-upload, setTcp."""
        if self.dry_run:
            for cmd in ("close safety popup", "unlock protective stop", "reuploadScript"):
                self.dry_run_log.append(cmd)
                log.info("UR5 dry run: would send %s", cmd)
            return self._status()
        deadline = time.monotonic() + timeout
        db = DashboardClient(self.host, DASHBOARD_PORT, self.probe_timeout)
        try:
            try:
                db.connect()
                sm = db.safety_status()
            except DashboardError as e:
                raise URRecoveryError(f"cannot reach the dashboard at {self.host}: {e}; check the network") from e
            if "EMERGENCY" in sm:
                raise URRecoveryError(f"the emergency stop is engaged ({sm}): release the e-stop button, check the "
                                      "cell, then call recover() again")
            if sm == "PROTECTIVE_STOP":
                since = self._stop_seen_at or time.monotonic()
                wait = self.unlock_wait_s - (time.monotonic() - since)
                if wait > 0:
                    log.info("UR5 %s: waiting %.1f s before unlocking the protective stop", self.host, wait)
                    time.sleep(min(wait, max(0.0, deadline - time.monotonic())))
                db.close_safety_popup()
                while True:
                    try:
                        db.unlock_protective_stop()
                        break
                    except DashboardError as e:
                        if time.monotonic() > deadline:
                            raise URRecoveryError(f"could not unlock the protective stop: {e}") from e
                        time.sleep(0.5)
                self._wait(lambda: db.safety_status() in ("NORMAL", "REDUCED"), deadline, "the safety mode to return to NORMAL")
            db.close_safety_popup()
            if db.robot_mode() in ("POWER_OFF", "POWER_ON", "IDLE"):
                if db.robot_mode() == "POWER_OFF":
                    db.power_on()
                    self._wait(lambda: db.robot_mode() in ("IDLE", "RUNNING"), deadline, "the arm to power on")
                db.brake_release()
                self._wait(lambda: db.robot_mode() == "RUNNING", deadline, "the brakes to release")
            sm, rm = db.safety_status(), db.robot_mode()
            if sm not in ("NORMAL", "REDUCED") or rm != "RUNNING":
                raise URRecoveryError(f"the robot is still not ready (safety {sm}, robot mode {rm}); fix it on the pendant")
        except DashboardError as e:
            raise URRecoveryError(f"recovery failed: {e}") from e
        finally:
            db.close()
        self._stop_seen_at = None
        if self._lost or self._control is None or self._worker.stuck:
            self._reconnect()
        else:
            if not self._call("reuploadScript", self._control.reuploadScript, timeout=10.0):
                raise URRecoveryError("re-uploading the control script failed")
            self._wait(lambda: self._call("isProgramRunning", self._control.isProgramRunning), deadline,
                       "the control script to run")
            if not self._call("setTcp", self._control.setTcp, self.tcp_offset):
                raise URRecoveryError("setTcp after the re-upload was refused")
            self._wait_new_state()
        self._watchdog_armed = False
        self.fault, self.last_error = None, None
        st = self._status()
        log.info("UR5 %s: recovered: %s", self.host, st.describe())
        return st

    def _wait(self, cond: Callable[[], bool], deadline: float, what: str) -> None:
        while not cond():
            if time.monotonic() > deadline:
                raise URRecoveryError(f"timed out waiting for {what}")
            time.sleep(0.05)

    def _reconnect(self) -> None:
        self._disconnect_interfaces()
        self._worker = _Worker("ur5-rtde", idle=self._keepalive, idle_period=min(self._kick_period, 0.05))
        self.fault = None
        try:
            self.connect()
        except URConnectionError as e:
            raise URRecoveryError(f"reconnecting failed: {e}") from e
        if self.fault is not None:
            raise URRecoveryError(self.fault)

    # --- shutdown -------------------------------------------------------------------------------
    def _disconnect_interfaces(self) -> None:
        w = self._worker
        for name, obj in (("control", self._control), ("receive", self._receive)):
            if obj is None:
                continue
            try:
                if w.stuck is None and not w.closed:
                    w.call(f"{name}.disconnect", obj.disconnect, timeout=5.0)
            except Exception as e:
                log.warning("UR5 %s: %s disconnect: %s", self.host, name, e)
        if w.stuck is not None:
            # a C++ call is still running on these objects: destroying them could crash the process
            self._zombies.append((self._control, self._receive))
        else:
            w.close()
        self._control = self._receive = None

    def close(self) -> None:
        """Stop the arm, end the control script and disconnect (idempotent, never raises)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._teaching:
                self._end_teach_mode()
            if self._control is not None and not self._lost and self._worker.stuck is None:
                try:
                    if self._call("isProgramRunning", self._control.isProgramRunning, timeout=2.0):
                        self._stop_motion()
                        self._call("stopScript", self._control.stopScript, timeout=3.0)
                except Exception as e:
                    log.warning("UR5 %s: stopping on close failed: %s", self.host, e)
            elif self.dry_run:
                self._send("stopScript")
        finally:
            self._watchdog_armed = False
            self._disconnect_interfaces()

    def __enter__(self) -> "UR5Arm":
        if self._receive is None:
            self.connect()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            log.warning("UR5 %s: %s: stopping the arm and ending the script", self.host,
                        "interrupted" if exc_type is KeyboardInterrupt else f"exception {exc_type.__name__}: {exc}")
            if not self.dry_run and self._control is not None and not self._lost:
                self._safe_stop(repr(exc))
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            if not self._closed and self._control is not None:
                log.warning("UR5Arm was not closed; closing it now")
                self.close()
        except Exception:
            pass


def _fmt_arg(a: Any) -> str:
    if isinstance(a, (list, tuple, np.ndarray)):
        return "[" + ", ".join(f"{float(x):.4f}" for x in a) + "]"
    if isinstance(a, float):
        return f"{a:.4f}"
    return repr(a)
