"""Keystep detection: synthetic trajectories with known stops and gripper changes, the expert's
dense trajectory, and a recorded episode directory."""

from __future__ import annotations

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.data.keysteps import Trajectory, detect_keysteps, keysteps_at_rest, keysteps_of_recording


def synthetic(segments):
    """segments: (frames, moving, gripper_open); a moving frame has 0.5 rad/s on joint 0."""
    v, g = [], []
    for n, moving, open_ in segments:
        v += [[0.5 if moving else 0.0] + [0.0] * 5] * n
        g += [open_] * n
    t = np.arange(len(v)) * 0.05
    v = np.array(v)
    return Trajectory(t, np.cumsum(v, axis=0) * 0.05, v, np.array(g))


def test_stops_and_gripper_changes_are_keysteps():
    # move 10, rest 6 (a stop), move 10, rest 3 + close (gripper change), rest 5, move 10, rest 6
    traj = synthetic([(10, True, True), (6, False, True), (10, True, True), (3, False, True),
                      (5, False, False), (10, True, False), (6, False, False)])
    keys = detect_keysteps(traj)
    close = 10 + 6 + 10 + 3  # the first closed frame
    assert close in keys
    assert 10 in keys  # the first frame at rest after the first move
    assert 26 in keys  # at rest after the second move
    assert keys[-1] == len(traj) - 1
    # no second stop within the buffer (4 frames): a long rest is a keystep every 5th frame
    assert not set(keys) & {11, 12, 13, 14} and 15 in keys


def test_moving_without_stops_has_only_the_last_frame():
    traj = synthetic([(40, True, True)])
    assert detect_keysteps(traj) == [39]


def test_stop_velocity_threshold():
    traj = synthetic([(10, True, True), (10, False, True), (10, True, True)])
    slow = Trajectory(traj.time, traj.joints, traj.joint_velocities * 0.1, traj.gripper_open)  # 0.05 rad/s
    assert len(detect_keysteps(slow)) > len(detect_keysteps(traj))  # everything looks at rest


def test_keysteps_at_rest():
    q = np.array([[0.0] * 6, [0.0] * 6, [0.2] + [0.0] * 5, [0.2] + [0.0] * 5, [0.2] + [0.0] * 5])
    g = [True, True, True, False, False]
    assert keysteps_at_rest(q, g) == [0, 2, 3]
    with pytest.raises(ValueError, match="gripper states"):
        keysteps_at_rest(q, g[:2])


def test_expert_demo_keysteps_include_the_grasp():
    from gondola_rt.data.expert import run_demo
    from gondola_rt.sim.runner import SimContext
    from gondola_rt.sim.tasks import training_tasks

    ctx = SimContext("gembench4")
    demo = run_demo(ctx, training_tasks()["pick_cube+0"], "pick_cube+0", 0)
    assert demo.success
    tr = demo.trajectory
    closes = [i for i in range(1, len(tr)) if tr.gripper_open[i - 1] and not tr.gripper_open[i]]
    assert closes and closes[0] in demo.keysteps
    assert len(demo.keysteps) < len(tr) / 4  # keysteps, not every frame
    # kept frames: the first, with plans in order, and the gripper closed after the grasp
    assert demo.frames[0].time <= demo.frames[-1].time
    assert [f.plan_index for f in demo.frames] == sorted(f.plan_index for f in demo.frames)
    assert demo.frames[0].gripper_open and not demo.frames[-1].gripper_open


def test_keysteps_of_a_recorded_episode(tmp_path):
    from gondola_rt.record import load_episode
    from gondola_rt.sim.runner import EpisodeSpec, SimContext

    ctx = SimContext("gembench4")
    out = ctx.run(EpisodeSpec("pick_cube+0", 0), record_root=str(tmp_path))
    assert out.success
    keys = keysteps_of_recording(out.record_dir)
    ep = load_episode(out.record_dir)
    assert keys[0] == 0 and set(keys) <= {s.index for s in ep.steps}
    # the step after the grasp closed the gripper is a keystep
    closed_after = [s.index + 1 for s in ep.steps
                    if "executed_poses" in s.arrays() and s.arrays()["executed_poses"][-1][7] < 0.5]
    assert closed_after and closed_after[0] in keys


def test_keep_frames_matches_keysteps_to_the_frames_at_rest():
    from gondola_rt.data.expert import keep_frames

    t = np.arange(0, 3.0, 0.05)
    traj = Trajectory(t, np.zeros((len(t), 6)), np.zeros((len(t), 6)), np.ones(len(t), bool))
    frames = [0.3, 1.0, 2.0, 2.6]
    at = lambda s: int(np.argmin(np.abs(t - s)))  # noqa: E731
    # a gripper change logged just after the frame read before it; a stop mid-way between frames;
    # no keystep near 2.6
    keys = [at(1.05), at(1.5)]
    assert keep_frames(frames, traj, keys) == [0, 1, 2]
    assert keep_frames(frames, traj, []) == [0]
    assert keep_frames([], traj, keys) == []
