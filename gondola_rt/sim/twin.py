"""The stand-in cell as a digital twin of arm and gripper drivers that talk to a controller.

`TwinArm` and `TwinGripper` implement `Arm` and `Gripper` by delegating every command to a real
driver (`gondola_rt.drivers.ur5.UR5Arm` over ur_rtde, `gondola_rt.drivers.rg6.RG6Gripper` over
Modbus) and making the pybullet robot of a `SimCell` follow what the controller reports:

* the arm: `UR5Arm.add_cycle_hook` hands over the measured joints (`getActualQ`) every control
  cycle of a move; the twin streams them to the sim's joint motors (interpolated over the physics
  steps that fit in the wall time since the last cycle) and steps the physics, so the simulated
  arm follows the controller's path in real time and pushes or carries objects through contact;
  after the move it settles on the final joints. If the simulated arm cannot follow (blocked by
  a simulated object the controller does not know about), the hook raises `TwinBlocked`, which the
  driver treats like any fault: the arm is stopped and the control script ended. Before each move
  the sim arm settles on the controller's joints; one that cannot get there (still blocked) makes
  the move fail before the driver sends anything.
* the gripper: the command goes to the driver first (the real protocol, busy polling, faults);
  then the simulated fingers move to the same commanded width. Objects are held by contact in
  the sim, so `close_grip()` answers with the sim's grip detection (the driver's is logged when
  the two disagree).

In dry-run mode (drivers with `dry_run=True`) nothing moves, so the twin does not move either.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.errors import SimError
from gondola_rt.sim.arm import SimArm
from gondola_rt.sim.gripper import SimGripper
from gondola_rt.sim.world import SimCell

log = logging.getLogger(__name__)


class TwinBlocked(SimError):
    """The simulated arm fell too far behind the controller's joints: something blocks it in the sim."""


class TwinArm:
    """`Arm`: a driver (UR5Arm) moves, the SimCell's arm follows its measured joints."""

    def __init__(
        self,
        sim: SimCell,
        driver: Any,
        *,
        tracking_limit: float = 0.08,
        settle_time: float = 1.0,
        max_substeps: int = 24,
        sync: bool = True,
    ) -> None:
        self.sim = sim
        self.driver = driver
        self.sim_arm = SimArm(sim, tracking_limit=tracking_limit, settle_time=settle_time)
        self.tracking_limit = float(tracking_limit)
        self.settle_time = float(settle_time)
        self.max_substeps = int(max_substeps)
        self.cycles = 0  # controller cycles the twin followed
        self._error: str | None = None
        self._q_last: NDArray[np.float64] | None = None
        self._t_last: float | None = None
        self._closed = False
        self._blocked = False  # raised once per move: the driver's stop runs the hooks again
        if sync:  # start where the controller's arm is
            q = np.asarray(driver.joints(), dtype=np.float64)
            if np.abs(q - sim.robot_joints()).max() > 1e-4:
                sim.reset_robot(q)
        driver.add_cycle_hook(self._follow)

    @property
    def last_error(self) -> str | None:
        return self._error or getattr(self.driver, "last_error", None)

    # --- state: the controller's --------------------------------------------------------------
    def joints(self) -> NDArray[np.float64]:
        return np.asarray(self.driver.joints(), dtype=np.float64)

    def tcp_pose(self) -> NDArray[np.float64]:
        return np.asarray(self.driver.tcp_pose(), dtype=np.float64)

    def link_poses(self) -> NDArray[np.float64]:
        return self.sim.world_from_link()

    def tracking_error(self, q: ArrayLike | None = None) -> float:
        """max |sim joints - controller joints| (rad)."""
        ref = self.joints() if q is None else np.asarray(q, dtype=np.float64)
        return float(np.abs(self.sim.robot_joints() - ref).max())

    # --- following ----------------------------------------------------------------------------
    def _follow(self, q: NDArray[np.float64]) -> None:
        """Cycle hook: stream the controller's joints into the sim for the wall time that passed."""
        if self._closed:  # the driver outlives the twin (it stops the arm on close)
            return
        now = time.monotonic()
        ts = self.sim.time_step
        q = np.asarray(q, dtype=np.float64)
        q_prev = self.sim.robot_joints() if self._q_last is None else self._q_last
        # the physics time that passed on the controller since the last cycle (bounded: a starved
        # process catches up over the next cycles and in the settle after the move)
        dt = ts if self._t_last is None else now - self._t_last
        n = int(min(max(round(dt / ts), 1), self.max_substeps))
        qd = (q - q_prev) / (n * ts)
        for k in range(1, n + 1):
            self.sim_arm.command_joints(q_prev + (q - q_prev) * (k / n), qd)
            self.sim.step()
        self._q_last, self._t_last = q, now
        self.cycles += 1
        err = self.tracking_error(q)
        if err > self.tracking_limit and not self._blocked:
            self._blocked = True
            raise TwinBlocked(f"the simulated arm is blocked: {err:.3f} rad behind the controller's joints "
                              f"(limit {self.tracking_limit:g} rad)")

    def _settle(self, q: NDArray[np.float64]) -> float:
        self.sim_arm.command_joints(q)
        for _ in range(int(self.settle_time / self.sim.time_step)):
            if self.tracking_error(q) < 2e-4 and np.abs(self.sim.robot_joint_velocities()).max() < 1e-2:
                break
            self.sim.step()
        self._q_last, self._t_last = q, None
        return self.tracking_error(q)

    # --- motion -------------------------------------------------------------------------------
    def move_to(self, pose: ArrayLike, speed: float | None = None, accel: float | None = None) -> bool:
        self._error, self._blocked = None, False
        dry = bool(getattr(self.driver, "dry_run", False))
        if not dry:  # start from the controller's joints; a sim arm still blocked there must not move
            err = self._settle(self.joints())
            if err > self.tracking_limit:
                self._error = (f"not moving: the simulated arm is {err:.3f} rad from the controller's joints "
                               "(blocked in the simulation)")
                return False
        ok = bool(self.driver.move_to(pose, speed, accel))
        if dry:
            return ok
        try:
            q = self.joints()
        except Exception as e:  # the connection is gone: hold the sim where it is
            self.sim_arm.stop()
            if ok:
                self._error = f"cannot read the controller's joints after the move: {e}"
            return False
        err = self._settle(q)
        if ok and err > 0.01:
            self._error = (f"the simulated arm did not reach the controller's joints ({err:.3f} rad off): "
                           "it is blocked in the simulation")
            return False
        return ok

    def stop(self) -> None:
        try:
            self.driver.stop()
        finally:
            self.sim_arm.stop()

    def close(self) -> None:
        """Hold the sim and stop following (close the twin before the SimCell); the driver is
        closed by whoever opened it."""
        if not self._closed:
            self._closed = True
            self.sim_arm.stop()


class TwinGripper:
    """`Gripper`: a driver (RG6Gripper) is commanded, the SimCell's fingers do the same."""

    def __init__(self, sim: SimCell, driver: Any, *, sync: bool = True) -> None:
        self.sim = sim
        self.driver = driver
        self.sim_gripper = SimGripper(sim)
        self.dry_run = bool(getattr(driver, "dry_run", False))
        self.last_driver_grip: bool | None = None
        if sync and not self.dry_run:
            self.sim_gripper.move(float(driver.width()))

    def open(self) -> bool:
        ok = bool(self.driver.open())
        if not self.dry_run:
            self.sim_gripper.open()
        return ok

    def close_grip(self) -> bool:
        detected = bool(self.driver.close_grip())
        self.last_driver_grip = detected
        if self.dry_run:
            return detected
        held = self.sim_gripper.close_grip()
        if held != detected:
            log.info("twin gripper: the driver reports %s, the simulation %s",
                     "a grip" if detected else "no grip", "holds the object" if held else "holds nothing")
        return held

    def width(self) -> float:
        return float(self.driver.width())

    def holding(self) -> bool:
        return self.sim_gripper.holding() if not self.dry_run else bool(self.driver.holding())

    def close(self) -> None:
        """Nothing to release here; the driver is closed by whoever opened it."""
