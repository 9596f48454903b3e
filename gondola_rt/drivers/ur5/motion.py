"""UR5Arm's motion commands: the safety check of a target, the move, and how a move ends."""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from numpy.typing import ArrayLike

from gondola_rt.cell import kinematics as kin
from gondola_rt.loop.safety import Verdict


from gondola_rt.drivers.ur5.status import ESTOP_MODES, URStatus

log = logging.getLogger("gondola_rt.drivers.ur5")  # one logger for the driver's parts


class MotionMixin:
    """Part of `UR5Arm`: checked moves (state lives on the arm)."""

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
            # the status now, not the one read before the move (a stuck call reads as disconnected)
            return self._fail(f"the move failed: {e}", self._status(), fault=True)

    def _move(self, target: list[float], v: float, a: float) -> bool:
        st = self._status()
        if not st.ok:
            if st.stopped_by_safety or not st.connected or not st.fresh or not st.program_running:
                return self._stopped(self._settle(st), "before the move")
            return self._fail(f"not moving: the robot is not ready (robot mode {st.robot_mode_name})", st, fault=True)
        if not self._set_watchdog(self.watchdog_hz):
            return self._stopped(self._settle(self._status()), "when the watchdog was set")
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
        if not self._set_watchdog(self.idle_watchdog_hz):  # the arm is still: a missed kick is no danger
            log.warning("UR5 %s: setWatchdog(%g) after the move was refused; it stays at %g Hz", self.host,
                        self.idle_watchdog_hz, self._watchdog_hz_now)
        reached = self.ur_tcp_pose()
        err = float(np.linalg.norm(reached[:3] - np.asarray(target[:3])))
        aerr = kin.quat_angle(kin.quat_from_rotvec(reached[3:]), kin.quat_from_rotvec(target[3:]))
        if err > self.goal_tolerance or aerr > self.angle_tolerance:
            return self._fail(f"the move ended {1000 * err:.1f} mm / {math.degrees(aerr):.1f} deg from the target", st)
        return True

    def _set_watchdog(self, hz: float) -> bool:
        """Set the controller's RTDE watchdog to hz (<= 0: leave it) unless it is there already."""
        if hz <= 0 or hz == self._watchdog_hz_now:
            return True
        if not self._send("setWatchdog", hz):
            return False
        self._watchdog_hz_now = hz
        self._last_kick = time.monotonic()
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
