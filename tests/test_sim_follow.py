"""The stand-in as a twin (`gondola_rt.sim.twin`): the sim arm follows the joints a driver reports
every control cycle, and says so when something in the sim blocks it. The driver here is a fake
that streams a moveL's joint path at the controller's 125 Hz, as UR5Arm's cycle hooks do."""

from __future__ import annotations

import time

import numpy as np
import pybullet  # noqa: F401 - required by the sim: fail, not skip, without it
import pytest

from gondola_rt.cell import kinematics as kin
from gondola_rt.cell import load_cell
from gondola_rt.sim.twin import TwinArm, TwinGripper
from gondola_rt.sim.world import SimCell

CELL = load_cell("gembench4")
FLANGE_FROM_TCP = kin.matrix_from_ur_pose(CELL.robot.tcp_offset)


class FakeUR:
    """joints / tcp_pose / add_cycle_hook / move_to like UR5Arm: a move streams q at 8 ms cycles
    (0.25 m/s along the TCP line) through the hooks; a hook's exception fails the move."""

    dry_run = False

    def __init__(self) -> None:
        self.q = np.asarray(CELL.robot.home_joints, dtype=np.float64)
        self.hooks = []
        self.last_error = None
        self.stops = 0
        self.moves = 0

    def joints(self):
        return self.q.copy()

    def tcp_pose(self):
        return kin.pose_from_matrix(kin.tcp_from_joints(self.q, FLANGE_FROM_TCP))

    def add_cycle_hook(self, fn):
        self.hooks.append(fn)

    def move_to(self, pose, speed=None, accel=None):
        self.moves += 1
        start = kin.tcp_from_joints(self.q, FLANGE_FROM_TCP)
        goal = kin.matrix_from_pose(np.asarray(pose, dtype=np.float64))
        path = kin.line_ik_path(self.q, start, goal, FLANGE_FROM_TCP, pos_step=0.002, ang_step=0.01, max_jump=0.3)
        try:
            for q in path:
                self.q = q
                for fn in self.hooks:
                    fn(q)
                time.sleep(0.008)
        except Exception as e:
            self.last_error = f"the move failed: {e}"
            self.stop()
            return False
        return True

    def stop(self):
        self.stops += 1
        for fn in self.hooks:
            fn(self.q)


class FakeRG6:
    dry_run = False

    def __init__(self):
        self.commands = []

    def width(self):
        return 0.16

    def open(self):
        self.commands.append("open")
        return True

    def close_grip(self):
        self.commands.append("close")
        return False


@pytest.fixture
def sim():
    s = SimCell(CELL)
    yield s
    s.close()


def test_the_sim_arm_follows_the_drivers_joints(sim):
    drv = FakeUR()
    drv.q = drv.q + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])  # the controller is not where the sim starts
    arm = TwinArm(sim, drv)
    assert np.abs(sim.robot_joints() - drv.q).max() < 1e-6  # synced at start
    target = drv.tcp_pose()
    target[:3] += [0.06, -0.08, -0.1]
    assert arm.move_to(target), arm.last_error
    assert arm.cycles > 40
    tcp = kin.tcp_from_joints(sim.robot_joints(), FLANGE_FROM_TCP)
    assert np.linalg.norm(tcp[:3, 3] - target[:3]) < 0.002 and arm.tracking_error() < 1e-3


def test_a_sim_obstacle_that_blocks_the_arm_fails_the_move_once(sim):
    drv = FakeUR()
    arm = TwinArm(sim, drv)
    tcp = drv.tcp_pose()
    sim.add_box("wall", (0.3, 0.3, 0.02), (tcp[0], tcp[1], tcp[2] - 0.12), fixed=True)
    target = tcp.copy()
    target[2] -= 0.25
    assert arm.move_to(target) is False
    # raised once: the driver's stop ran the hooks again without a second exception
    assert "the simulated arm is blocked" in arm.last_error and drv.stops == 1
    # the controller's arm is past the wall (moved by hand, say) while the sim's is stuck behind it:
    # the next move is refused before the driver sends anything
    drv.q = kin.ik(kin.matrix_from_pose(target), drv.q, FLANGE_FROM_TCP)
    assert arm.move_to(tcp) is False and "not moving: the simulated arm is" in arm.last_error
    assert drv.moves == 1
    sim.remove("wall")  # once the obstacle is gone the twin catches up and follows again
    assert arm.move_to(tcp), arm.last_error
    assert np.linalg.norm(kin.tcp_from_joints(sim.robot_joints(), FLANGE_FROM_TCP)[:3, 3] - tcp[:3]) < 0.002
    assert drv.moves == 2


def test_the_twin_gripper_commands_the_driver_then_the_sim(sim):
    drv = FakeRG6()
    grip = TwinGripper(sim, drv)
    assert grip.close_grip() is False and drv.commands == ["close"]
    assert sim.gripper_width() < 0.01  # the sim fingers closed too (nothing between them)
    assert grip.open() and drv.commands == ["close", "open"] and sim.gripper_width() > 0.15
