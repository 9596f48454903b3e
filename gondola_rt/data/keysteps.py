"""Keysteps of a demonstration: the frames where the motion changes significantly.

As the prior work the paper cites (Hiveformer, PolarNet, RVT-2, GemBench's `keypoint_discovery`)
defines them on a dense trajectory: a frame is a keystep when the gripper's open state changes,
when the arm comes to rest (every joint velocity within `stop_velocity`, with the gripper state
steady around it and no other stop in the last `buffer` frames), and the last frame. Of two
keysteps on consecutive frames the first is dropped.

`detect_keysteps` takes a dense `Trajectory` (the stand-in's expert logs one with `TrajectoryLogger`
while it runs). A recorded episode (`gondola_rt.record`) only holds the frames the loop observed,
each with the arm at rest after a move; `keysteps_of_recording` keeps those where the arm moved
or the gripper changed since the previous keystep.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DatasetError

if TYPE_CHECKING:
    from gondola_rt.sim.world import SimCell

STOP_VELOCITY = 0.1  # rad/s: every joint slower than this is "at rest" (GemBench's stopping_delta)
STOP_BUFFER = 4  # frames after a stop during which another stop is not a keystep
MIN_MOTION = 1e-3  # rad: joint change that counts as motion between recorded frames


@dataclass(frozen=True)
class Trajectory:
    """A dense trajectory: time (T,) s, joints (T,6) rad, joint_velocities (T,6) rad/s,
    gripper_open (T,) bool (the commanded state)."""

    time: NDArray[np.float64]
    joints: NDArray[np.float64]
    joint_velocities: NDArray[np.float64]
    gripper_open: NDArray[np.bool_]

    def __post_init__(self) -> None:
        n = len(self.time)
        for name in ("joints", "joint_velocities", "gripper_open"):
            a = getattr(self, name)
            if len(a) != n:
                raise DatasetError(f"Trajectory.{name} has {len(a)} frames, time has {n}")

    def __len__(self) -> int:
        return len(self.time)


def detect_keysteps(traj: Trajectory, stop_velocity: float = STOP_VELOCITY, buffer: int = STOP_BUFFER) -> list[int]:
    """Frame indices of the keysteps of a dense trajectory (see the module docstring)."""
    n = len(traj)
    if n == 0:
        return []
    g = np.asarray(traj.gripper_open, bool)
    small = np.all(np.abs(np.asarray(traj.joint_velocities, np.float64)) <= stop_velocity, axis=1)
    # the gripper state is steady over frames i-2..i+1 (GemBench's gripper_state_no_change)
    steady = np.zeros(n, bool)
    if n >= 4:
        i = np.arange(2, n - 2)
        steady[i] = (g[i] == g[i + 1]) & (g[i] == g[i - 1]) & (g[i - 2] == g[i - 1])
    candidate = small & steady
    changed = np.zeros(n, bool)
    changed[1:] = g[1:] != g[:-1]
    keys: list[int] = []
    since = 0  # frames left in the stop buffer
    for i in range(n):  # the buffer makes this sequential; T is a few thousand frames
        stopped = bool(candidate[i]) and since <= 0 and i != n - 2
        since = buffer if stopped else since - 1
        if i != 0 and (changed[i] or stopped or i == n - 1):
            keys.append(i)
    if len(keys) > 1 and keys[-1] - 1 == keys[-2]:
        keys.pop(-2)
    return keys


def keysteps_at_rest(joints: NDArray[np.floating], gripper_open: Sequence[bool], min_motion: float = MIN_MOTION) -> list[int]:
    """Keysteps among frames that each show the arm at rest: frame 0, then each frame where the
    gripper state changed or some joint moved more than `min_motion` since the last keystep."""
    q = np.asarray(joints, np.float64)
    g = np.asarray(gripper_open, bool)
    if len(q) != len(g):
        raise DatasetError(f"keysteps_at_rest: {len(q)} joint frames but {len(g)} gripper states")
    if len(q) == 0:
        return []
    keys = [0]
    for i in range(1, len(q)):
        last = keys[-1]
        if g[i] != g[last] or float(np.max(np.abs(q[i] - q[last]))) > min_motion:
            keys.append(i)
    return keys


def keysteps_of_recording(directory: str | os.PathLike, min_motion: float = MIN_MOTION) -> list[int]:
    """Step indices of a recorded episode directory that are keysteps: each recorded step's
    observation is a frame at rest; its gripper state is the one the previous step's executed
    poses left (open at the start)."""
    from gondola_rt.record import load_episode

    ep = load_episode(directory)
    joints, states, index = [], [], []
    open_now = True
    for st in ep.steps:
        a = st.arrays()
        if "joints" not in a:
            raise DatasetError(f"{st.path or directory}: step {st.index} has no 'joints' array (record with "
                               "observations to find keysteps)")
        joints.append(a["joints"])
        states.append(open_now)
        index.append(st.index)
        ex = a.get("executed_poses")
        if ex is not None and len(ex):
            open_now = bool(ex[-1][7] >= 0.5)
    return [index[i] for i in keysteps_at_rest(np.array(joints).reshape(len(joints), -1), states, min_motion)]


class TrajectoryLogger:
    """Logs a dense trajectory from a `SimCell` step hook, every `every` physics steps.
    `gripper_open` is a callable giving the commanded gripper state."""

    def __init__(self, sim: "SimCell", gripper_open, every: int = 2) -> None:
        self.sim, self.gripper_open, self.every = sim, gripper_open, max(1, int(every))
        self._n = 0
        self._t: list[float] = []
        self._q: list[NDArray] = []
        self._v: list[NDArray] = []
        self._g: list[bool] = []
        sim.add_step_hook(self._hook)

    def _hook(self) -> None:
        if self._n % self.every == 0:
            self.sample()
        self._n += 1

    def sample(self) -> None:
        states = self.sim.p.getJointStates(self.sim.robot, self.sim.arm_joints, physicsClientId=self.sim.client)
        self._t.append(self.sim.sim_time)
        self._q.append(np.array([s[0] for s in states]))
        self._v.append(np.array([s[1] for s in states]))
        self._g.append(bool(self.gripper_open()))

    def close(self) -> None:
        self.sim.remove_step_hook(self._hook)

    def trajectory(self) -> Trajectory:
        return Trajectory(np.array(self._t, np.float64), np.array(self._q).reshape(-1, 6),
                          np.array(self._v).reshape(-1, 6), np.array(self._g, bool))
