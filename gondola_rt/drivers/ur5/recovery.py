"""UR5Arm's stops, teach mode and recovery from a protective stop or a lost connection."""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from typing import Callable, Iterator

from gondola_rt.drivers.dashboard import DashboardClient, DashboardError
from gondola_rt.drivers.ur5.status import (
    DASHBOARD_PORT, IDLE, POWER_OFF, RUNNING, URError, URRecoveryError, URStatus,
)

log = logging.getLogger("gondola_rt.drivers.ur5")  # one logger for the driver's parts


class RecoveryMixin:
    """Part of `UR5Arm`: safe stops, free-drive and recovery (state lives on the arm)."""

    def _end_script(self) -> None:
        if self.dry_run or self._control is None or self._lost:
            return
        try:
            self._call("stopScript", self._control.stopScript, timeout=3.0)
        except Exception as e:
            log.warning("UR5 %s: stopScript failed: %s", self.host, e)
        self._watchdog_hz_now = 0.0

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

    @property
    def teaching(self) -> bool:
        return self._teaching

    @contextlib.contextmanager
    def teach_mode(self, watchdog_hz: float = 2.0) -> Iterator["UR5Arm"]:
        """Free-drive for hand guiding (ur_rtde `teachMode()`), always left on exit (`endTeachMode()`),
        on Ctrl-C and on errors too. The watchdog is armed first (at `watchdog_hz`: a recorder's
        camera work can hold this process for longer than a move's 1/watchdog_hz), so a hung or
        dead process makes the controller stop the program, which ends free-drive. Moves are
        refused meanwhile; afterwards the watchdog is at the driver's rate between moves."""
        if self.dry_run:
            raise URError("teach mode needs a live connection: not in a dry run")
        if self.fault is not None or self._control is None:
            raise URError(f"cannot enter teach mode: {self.fault or 'the control interface is not connected'}; "
                          "call recover() or check the robot on the pendant")
        st = self._status()
        if not st.ok:
            raise URError(f"cannot enter teach mode: the robot is not ready [{st.describe()}]")
        hz = min(float(watchdog_hz), self.watchdog_hz) if self.watchdog_hz > 0 else float(watchdog_hz)
        if hz > 0 and not self._set_watchdog(hz):
            raise URError(f"setWatchdog({hz:g}) was refused [{self._status().describe()}]")
        self._teaching = True
        try:
            if not self._send("teachMode"):
                raise URError(f"teachMode() was refused by the controller [{self._status().describe()}]")
            log.warning("UR5 %s: teach mode (free-drive) on: the arm can be moved by hand", self.host)
            yield self
        finally:
            self._end_teach_mode()
            if hz > 0 and self.idle_watchdog_hz > 0 and self.fault is None:
                try:
                    self._set_watchdog(self.idle_watchdog_hz)
                except Exception as e:
                    log.warning("UR5 %s: setting the watchdog back to %g Hz failed: %s", self.host,
                                self.idle_watchdog_hz, e)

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
        self._watchdog_hz_now = 0.0
        self.fault, self.last_error = None, None
        st = self._status()
        log.info("UR5 %s: recovered: %s", self.host, st.describe())
        return st

    def _wait(self, cond: Callable[[], bool], deadline: float, what: str) -> None:
        while not cond():
            if time.monotonic() > deadline:
                raise URRecoveryError(f"timed out waiting for {what}")
            time.sleep(0.05)
