"""The simulated UR5: joint-position control with physics stepping; implements `Arm`.

`move_to` mirrors ur_rtde's moveL: a straight TCP line (position lerp, orientation slerp)
solved waypoint by waypoint with the analytic UR IK (so the sim picks the configuration the
real arm would, closest to where it is), timed by a trapezoidal profile under the cell's TCP
speed/acceleration limits, and streamed as joint targets every physics step. Like a real UR,
it refuses a line it cannot follow (unreachable, or a configuration jump at a singularity) and
stops when something blocks the arm (a "protective stop"); `last_error` says why. Link poses
come from the URDF kinematics of the measured joints, as the real robot would report them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gondola_rt.cell import kinematics as kin
from gondola_rt.sim.world import ARM_EFFORT_SCALE, SimCell


def _trapezoid(t: NDArray[np.float64], v: float, a: float) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """s(t), ds/dt for a unit path with peak speed v and acceleration a; also the duration."""
    if v * v / a >= 1.0:  # never reaches v: triangular profile
        ta = math.sqrt(1.0 / a)
        v = a * ta
        tc = 0.0
    else:
        ta = v / a
        tc = 1.0 / v - ta
    total = 2 * ta + tc
    t = np.clip(t, 0.0, total)
    s = np.where(
        t < ta, 0.5 * a * t * t,
        np.where(t < ta + tc, 0.5 * a * ta * ta + v * (t - ta), 1.0 - 0.5 * a * (total - t) ** 2),
    )
    sd = np.where(t < ta, a * t, np.where(t < ta + tc, v, a * (total - t)))
    return np.clip(s, 0.0, 1.0), sd, total


class SimArm:
    """UR5 stand-in on a SimCell. Poses are [x y z qx qy qz qw] of the TCP in the base frame."""

    def __init__(
        self,
        sim: SimCell,
        *,
        tracking_limit: float = 0.08,
        goal_tolerance: float = 0.003,
        settle_time: float = 1.0,
        position_gain: float = 0.6,
        velocity_gain: float = 1.0,
    ) -> None:
        self.sim = sim
        self.p = sim.p
        desc = sim.description
        self.flange_from_tcp = desc.fixed_transform("wrist_3_link", sim.cell.robot.tcp_link)
        joints = [desc.joint(n) for n in kin.JOINT_NAMES]
        self.lower = np.array([j.lower for j in joints])
        self.upper = np.array([j.upper for j in joints])
        self.max_velocity = np.array([j.velocity or 3.15 for j in joints])
        self.forces = [max(j.effort, 1.0) * ARM_EFFORT_SCALE for j in joints]
        self.limits = sim.cell.limits
        self.tracking_limit = tracking_limit  # rad; beyond it the arm is blocked: stop
        self.goal_tolerance = goal_tolerance  # m at the TCP for move_to to count as arrived
        self.settle_time = settle_time
        self.kp, self.kd = position_gain, velocity_gain
        self.last_error: str | None = None
        self._hold(sim.robot_joints())
        sim.add_reset_hook(lambda q, _w: self._hold(q))

    # --- state ------------------------------------------------------------------------------------
    def joints(self) -> NDArray[np.float64]:
        return self.sim.robot_joints()

    def tcp_matrix(self) -> NDArray[np.float64]:
        return kin.tcp_from_joints(self.joints(), self.flange_from_tcp)

    def tcp_pose(self) -> NDArray[np.float64]:
        return kin.pose_from_matrix(self.tcp_matrix())

    def link_poses(self) -> NDArray[np.float64]:
        """(L,4,4) world_from_link of the self-filter links, from the measured joints."""
        return self.sim.world_from_link()

    def ik(self, pose: ArrayLike, q_near: ArrayLike | None = None) -> NDArray[np.float64] | None:
        """Joints for a TCP pose, closest to q_near (default: now), or None if unreachable."""
        t = kin.matrix_from_pose(np.asarray(pose, dtype=np.float64))
        near = self.joints() if q_near is None else np.asarray(q_near, dtype=np.float64)
        return kin.ik(t, near, self.flange_from_tcp, self.lower, self.upper)

    # --- motion ------------------------------------------------------------------------------------
    def _hold(self, q: ArrayLike) -> None:
        self._command(np.asarray(q, dtype=np.float64), np.zeros(6))

    def command_joints(self, q: ArrayLike, qd: ArrayLike | None = None) -> None:
        """Set the joint motor targets (and feed-forward velocities) without stepping: for a
        driver outside this class that streams joints, e.g. `gondola_rt.sim.twin.TwinArm`."""
        q = np.asarray(q, dtype=np.float64)
        self._command(q, np.zeros(6) if qd is None else np.asarray(qd, dtype=np.float64))

    def _command(self, q: NDArray[np.float64], qd: NDArray[np.float64]) -> None:
        self.p.setJointMotorControlArray(
            self.sim.robot, self.sim.arm_joints, self.p.POSITION_CONTROL, targetPositions=q.tolist(),
            targetVelocities=qd.tolist(), forces=self.forces, positionGains=[self.kp] * 6,
            velocityGains=[self.kd] * 6, physicsClientId=self.sim.client,
        )

    def _fail(self, why: str) -> bool:
        self.last_error = why
        return False

    def move_to(self, pose: ArrayLike, speed: float | None = None, accel: float | None = None) -> bool:
        """Blocking straight-line TCP move (moveL). False when unreachable or blocked."""
        self.last_error = None
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            return self._fail(f"pose must be 7 finite numbers [x y z qx qy qz qw], got {pose!r}")
        v = min(float(speed or self.limits.tcp_speed), self.limits.tcp_speed)
        a = min(float(accel or self.limits.tcp_accel), self.limits.tcp_accel)
        w = self.limits.tcp_angular_speed
        q0 = self.joints()
        start = kin.tcp_from_joints(q0, self.flange_from_tcp)
        goal = kin.matrix_from_pose(pose)
        try:
            qpath = kin.line_ik_path(q0, start, goal, self.flange_from_tcp, pos_step=0.005, ang_step=0.02,
                                     max_jump=0.3, lower=self.lower, upper=self.upper)
        except kin.LineIKError as e:
            return self._fail(str(e))
        dist = float(np.linalg.norm(goal[:3, 3] - start[:3, 3]))
        ang = kin.quat_angle(kin.quat_from_matrix(start), kin.quat_from_matrix(goal))
        # unit-path speed and acceleration: the tightest of TCP, rotation and joint-speed limits
        seg = np.abs(np.diff(qpath, axis=0)).sum(axis=0)  # joint travel per joint
        vs = [v / dist if dist > 1e-6 else math.inf, w / ang if ang > 1e-6 else math.inf]
        as_ = [a / dist if dist > 1e-6 else math.inf, (a / v) * w / ang if ang > 1e-6 else math.inf]
        jt = seg.max()
        if jt > 1e-6:
            vs.append(0.9 * float(np.min(self.max_velocity)) / jt)
        vs_, as_min = min(vs), min(as_)
        if not math.isfinite(vs_):
            return True  # already there
        if not math.isfinite(as_min):
            as_min = 4.0 * vs_
        ok = self._follow(qpath, vs_, as_min)
        if not ok:
            return False
        return self._settle(qpath[-1], goal)

    def move_joints(self, q: ArrayLike, speed: float | None = None, accel: float | None = None) -> bool:
        """Blocking joint-space move (moveJ) with the cell's joint speed limits."""
        self.last_error = None
        q1 = np.asarray(q, dtype=np.float64)
        if q1.shape != (6,) or not np.all(np.isfinite(q1)):
            return self._fail(f"joints must be 6 finite numbers, got {q1!r}")
        if np.any(q1 < self.lower - 1e-9) or np.any(q1 > self.upper + 1e-9):
            return self._fail(f"joints {q1.round(3).tolist()} outside the limits")
        q0 = self.joints()
        span = float(np.abs(q1 - q0).max())
        if span < 1e-6:
            return True
        v = min(float(speed or self.limits.joint_speed), self.limits.joint_speed)
        a = min(float(accel or self.limits.joint_accel), self.limits.joint_accel)
        qpath = np.linspace(q0, q1, 2)
        if not self._follow(qpath, v / span, a / span):
            return False
        return self._settle(q1, None)

    def home(self) -> bool:
        return self.move_joints(self.sim.cell.robot.home_joints)

    def _follow(self, qpath: NDArray[np.float64], vs: float, as_: float) -> bool:
        """Stream the joint path (waypoints at equal path parameter) under a trapezoid in s."""
        dt = self.sim.time_step
        _, _, total = _trapezoid(np.zeros(1), vs, as_)
        steps = max(1, int(math.ceil(total / dt)))
        t = np.arange(1, steps + 1) * dt
        s, sd, _ = _trapezoid(t, vs, as_)
        m = len(qpath) - 1
        x = s * m
        idx = np.minimum(x.astype(int), m - 1)
        frac = (x - idx)[:, None]
        qs = qpath[idx] * (1 - frac) + qpath[idx + 1] * frac
        qds = (qpath[idx + 1] - qpath[idx]) * (sd * m)[:, None]
        for k in range(steps):
            self._command(qs[k], qds[k])
            self.sim.step()
            err = float(np.abs(self.joints() - qs[k]).max())
            if err > self.tracking_limit:
                self.stop()
                return self._fail(f"protective stop: the arm is blocked (tracking error {err:.3f} rad)")
        return True

    def _settle(self, q_goal: NDArray[np.float64], goal: NDArray[np.float64] | None) -> bool:
        self._hold(q_goal)
        steps = int(self.settle_time / self.sim.time_step)
        for _ in range(steps):
            if np.abs(self.joints() - q_goal).max() < 2e-4 and np.abs(self.sim.robot_joint_velocities()).max() < 1e-2:
                break
            self.sim.step()
        if goal is not None:
            err = float(np.linalg.norm(self.tcp_matrix()[:3, 3] - goal[:3, 3]))
            if err > self.goal_tolerance:
                return self._fail(f"stopped {1000 * err:.1f} mm short of the target")
        elif np.abs(self.joints() - q_goal).max() > 0.01:
            return self._fail("did not reach the joint target")
        return True

    def stop(self) -> None:
        """Hold where the arm is now (stopJ)."""
        self._hold(self.joints())

    def close(self) -> None:
        self.stop()
