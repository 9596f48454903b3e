"""The UR5 driver: the RTDE connection, the robot state, the dry run; moves and recovery come from its parts."""

from __future__ import annotations

import logging
import math
import time
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from gondola_rt.cell import kinematics as kin
from gondola_rt.drivers.dashboard import DashboardClient, DashboardError
from gondola_rt.drivers.ur5.motion import MotionMixin
from gondola_rt.drivers.ur5.probe import probe
from gondola_rt.drivers.ur5.recovery import RecoveryMixin
from gondola_rt.drivers.ur5.status import (
    DASHBOARD_PORT, _import_ur_rtde, RUNNING, URConnectionError, URError, URRecoveryError, URStatus,
)
from gondola_rt.drivers.ur5.worker import _Worker
from gondola_rt.loop.safety import SafetyEnvelope, Verdict

log = logging.getLogger("gondola_rt.drivers.ur5")  # one logger for the driver's parts


class UR5Arm(MotionMixin, RecoveryMixin):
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
        idle_watchdog_hz: float = 2.0,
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
        # between moves (perception, planning, the gripper) the arm stands still: a slower watchdog
        # there keeps a busy process from ending the script, and a dead one is still caught
        self.idle_watchdog_hz = min(float(idle_watchdog_hz), self.watchdog_hz)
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
        self._watchdog_hz_now = 0.0  # the rate the controller's watchdog is set to; 0: not armed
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
        self._watchdog_hz_now = 0.0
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
        # half the period: a status kick just before an idle tick would otherwise double the gap
        if (self._watchdog_hz_now > 0 and self._control is not None and not self._lost and self.fault is None
                and time.monotonic() - self._last_kick >= 0.5 * self._kick_period):
            self._control.kickWatchdog()
            self._last_kick = time.monotonic()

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
            self._watchdog_hz_now = 0.0
            lost = self._lost and not self.dry_run
            self._disconnect_interfaces()
            if lost:
                # ur_rtde reconnects on its own after a broken stream and uploads its control script
                # again (without the watchdog); the dashboard's stop ends whatever program that left
                self._dashboard_stop()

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
