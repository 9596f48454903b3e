"""The simulated RG6: two position-driven fingers coupled by a gear constraint; implements `Gripper`.

Like the real gripper (`rg_grip(width, force)`), a command moves the fingers towards a width
with a bounded force and stops where an object blocks them; "grip detected" is the fingers
stopping short of the commanded width while both pads touch the same object. Objects are held
only through contact forces and pad friction: nothing is attached or teleported.
"""

from __future__ import annotations

from gondola_rt.sim.world import SimCell


class SimGripper:
    def __init__(self, sim: SimCell, force: float | None = None, timeout: float = 2.0) -> None:
        self.sim = sim
        self.p = sim.p
        self.spec = sim.cell.gripper
        self.force = self.spec.clamp_force(force if force is not None else self.spec.default_force)
        self.timeout = timeout
        self._target = sim.gripper_width()
        left, right = sim.finger_joints
        # RG6 fingers share one motor: keep them symmetric (left = right)
        self._gear = self.p.createConstraint(
            sim.robot, left, sim.robot, right, jointType=self.p.JOINT_GEAR, jointAxis=[0, 1, 0],
            parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0], physicsClientId=sim.client,
        )
        self.p.changeConstraint(self._gear, gearRatio=-1, erp=0.2, maxForce=200, physicsClientId=sim.client)
        for j in sim.finger_joints:
            self.p.changeDynamics(sim.robot, j, lateralFriction=1.5, spinningFriction=0.01,
                                  physicsClientId=sim.client)
        self._drive(self._target, self.force)
        sim.add_reset_hook(self._on_reset)

    def _on_reset(self, _q, width) -> None:
        if width is not None:
            self._target = float(width)
            self._drive(self._target, self.force)

    def _drive(self, width: float, force: float) -> None:
        half = width / 2.0
        for j in self.sim.finger_joints:  # each finger at half the RG6's width speed
            self.p.setJointMotorControl2(
                self.sim.robot, j, self.p.POSITION_CONTROL, targetPosition=half, force=force,
                maxVelocity=self.spec.speed / 2.0, positionGain=0.3, velocityGain=1.0,
                physicsClientId=self.sim.client,
            )

    def move(self, width: float, force: float | None = None) -> bool:
        """rg_grip: go to `width` (m) with `force` (N), blocking until the fingers stop.
        True when the width was reached or an object was gripped on the way."""
        w = self.spec.clamp_width(width)
        f = self.spec.clamp_force(self.force if force is None else force)
        self._target = w
        self._drive(w, f)
        dt = self.sim.time_step
        still = 0
        prev = self.width()
        for k in range(int(self.timeout / dt)):
            self.sim.step()
            cur = self.width()
            if abs(cur - w) < 5e-4:
                break
            # slower than ~5 mm/s after the start: stalled on something (or at a limit)
            still = still + 1 if k > 10 and abs(cur - prev) < 2e-5 else 0
            prev = cur
            if still >= 12:
                break
        return abs(self.width() - w) < 2e-3 or self.holding()

    def open(self) -> bool:
        return self.move(self.spec.width_max)

    def close_grip(self, force: float | None = None) -> bool:
        """Close with the configured force; True when an object is held (grip detected)."""
        self.move(self.spec.width_min, force)
        return self.holding()

    def width(self) -> float:
        return self.sim.gripper_width()

    def holding(self) -> bool:
        """Grip detected: closing, stopped short of the target, both pads on the same body."""
        if self.width() < self._target + 2e-3:
            return False
        robot = self.sim.robot
        touching = []
        for j in self.sim.finger_joints:
            pts = self.p.getContactPoints(bodyA=robot, linkIndexA=j, physicsClientId=self.sim.client)
            touching.append({pt[2] for pt in pts if pt[2] != robot})
        return bool(touching[0] & touching[1])

    def set_force(self, force: float) -> None:
        self.force = self.spec.clamp_force(force)

    def close(self) -> None:
        pass
