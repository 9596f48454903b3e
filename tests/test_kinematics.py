"""UR5 kinematics: FK against pybullet's reading of the URDF, analytic IK, rotation helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gondola_rt.cell import kinematics as kin
from gondola_rt.cell import robot_dir
from gondola_rt.cell.robot_shapes import FINGER_JOINTS, RobotPoser, parse_urdf, robot_shapes

URDF = robot_dir() / "ur5_rg6.urdf"


def _random_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# --- forward kinematics ---------------------------------------------------------------------------


def test_zero_pose_matches_the_ur5_dh_table() -> None:
    # UR5 CB3 at all-zero joints: the flange is stretched along -x (known from the DH table)
    t = kin.flange_from_joints(np.zeros(6))
    np.testing.assert_allclose(t[:3, 3], [kin.A2 + kin.A3, -(kin.D4 + kin.D6), kin.D1 - kin.D5], atol=1e-12)
    np.testing.assert_allclose(t[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)


def test_link_frames_end_at_the_flange_and_tcp() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 6)
        np.testing.assert_allclose(kin.link_frames(q)[-1], kin.flange_from_joints(q), atol=1e-12)
        tcp = kin.tcp_from_joints(q)
        np.testing.assert_allclose(tcp[:3, 3], kin.flange_from_joints(q)[:3, 3] + 0.2 * tcp[:3, 2], atol=1e-12)


def test_urdf_tree_matches_dh_kinematics() -> None:
    desc = parse_urdf(URDF)
    poser = RobotPoser(desc, kin.LINK_NAMES + ("tcp",))
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.uniform(-2 * math.pi, 2 * math.pi, 6)
        frames = poser.world_from_link(q, 0.08)
        np.testing.assert_allclose(frames[:7], kin.link_frames(q), atol=1e-9)
        np.testing.assert_allclose(frames[7], kin.tcp_from_joints(q), atol=1e-9)
    np.testing.assert_allclose(desc.fixed_transform("wrist_3_link", "tcp"), kin.FLANGE_FROM_TCP, atol=1e-12)


def test_fk_matches_pybullet_link_states() -> None:
    import pybullet as p
    desc = parse_urdf(URDF)
    shapes = robot_shapes(desc)
    names = shapes.link_names + ("tcp",)
    poser = RobotPoser(desc, names)
    cid = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(str(URDF), useFixedBase=True, physicsClientId=cid)
        index = {p.getJointInfo(robot, j, physicsClientId=cid)[12].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=cid))}
        joint = {p.getJointInfo(robot, j, physicsClientId=cid)[1].decode(): j
                 for j in range(p.getNumJoints(robot, physicsClientId=cid))}
        rng = np.random.default_rng(2)
        for _ in range(25):
            q = rng.uniform(-math.pi, math.pi, 6)
            width = float(rng.uniform(0.0, 0.16))
            for n, v in zip(kin.JOINT_NAMES, q):
                p.resetJointState(robot, joint[n], float(v), physicsClientId=cid)
            for n in FINGER_JOINTS:
                p.resetJointState(robot, joint[n], width / 2, physicsClientId=cid)
            ours = poser.world_from_link(q, width)
            dh = kin.link_frames(q)
            for k, name in enumerate(names):
                if name == "base_link":
                    continue
                st = p.getLinkState(robot, index[name], computeForwardKinematics=True, physicsClientId=cid)
                pos, rot = np.array(st[4]), np.array(p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
                np.testing.assert_allclose(ours[k][:3, 3], pos, atol=1e-5, err_msg=name)
                np.testing.assert_allclose(ours[k][:3, :3], rot, atol=1e-5, err_msg=name)
                if name in kin.LINK_NAMES:
                    np.testing.assert_allclose(dh[kin.LINK_NAMES.index(name)][:3, 3], pos, atol=1e-5)
            tcp = p.getLinkState(robot, index["tcp"], computeForwardKinematics=True, physicsClientId=cid)
            np.testing.assert_allclose(kin.tcp_from_joints(q)[:3, 3], tcp[4], atol=1e-5)
    finally:
        p.disconnect(physicsClientId=cid)


# --- inverse kinematics ---------------------------------------------------------------------------


def test_ik_round_trips_random_configurations() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.uniform(-math.pi, math.pi, 6)
        t = kin.tcp_from_joints(q)
        sols = kin.ik_all(t, q)
        assert 1 <= len(sols) <= 8
        for s in sols:  # every solution reaches the pose
            np.testing.assert_allclose(kin.tcp_from_joints(s), t, atol=1e-7)
        np.testing.assert_allclose(sols[0], q, atol=1e-6)  # the closest one is where we came from


def test_ik_picks_the_branch_closest_to_the_current_joints() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        if abs(math.sin(q[2])) < 0.1 or abs(math.sin(q[4])) < 0.1:
            continue  # near the elbow / wrist singularity two branches are equally close
        t = kin.tcp_from_joints(q)
        near = q + rng.normal(scale=0.05, size=6)
        s = kin.ik(t, near)
        assert s is not None
        np.testing.assert_allclose(s, q, atol=1e-6)


def test_ik_unwraps_to_the_turn_nearest_the_seed_within_limits() -> None:
    q = np.array([2.9, -1.6, 1.2, -1.1, -1.57, 1.3])
    t = kin.tcp_from_joints(q)
    seed = q + np.array([-2 * math.pi, 0, 0, 2 * math.pi, 0, -2 * math.pi])
    s = kin.ik(t, seed)
    np.testing.assert_allclose(s, seed, atol=1e-6)
    # with that turn of the base outside narrowed limits the answer respects them
    lower = np.full(6, -2 * math.pi)
    lower[0] = -3.0
    s2 = kin.ik(t, seed, lower=lower)
    assert s2 is not None and s2[0] >= -3.0
    np.testing.assert_allclose(kin.tcp_from_joints(s2), t, atol=1e-7)


def test_ik_of_reachable_tcp_poses_in_the_workspace() -> None:
    rng = np.random.default_rng(5)
    down = np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1.0]])
    home = np.array([2.8966, -1.5999, 1.1564, -1.1273, -1.5708, 1.3258])
    for _ in range(100):
        t = np.eye(4)
        yaw = rng.uniform(-math.pi / 2, math.pi / 2)
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        t[:3, :3] = rz @ down
        # where tasks put things: the RG6 pointing down reaches ~0.7 m from the base at table level
        t[:3, 3] = [rng.uniform(0.3, 0.65), rng.uniform(-0.3, 0.3), rng.uniform(0.02, 0.35)]
        s = kin.ik(t, home)
        assert s is not None, t[:3, 3]
        np.testing.assert_allclose(kin.tcp_from_joints(s), t, atol=1e-7)
        # the same arm configuration as home: base, shoulder and elbow stay on home's branch
        assert abs(s[0] - home[0]) < 1.2 and abs(s[2] - home[2]) < 1.5 and s[2] > 0


def test_ik_unreachable_returns_none() -> None:
    t = np.eye(4)
    t[:3, 3] = [1.5, 0.0, 0.3]
    assert kin.ik(t) is None
    assert kin.ik_all(t).shape == (0, 6)


# --- rotations ----------------------------------------------------------------------------------


def test_quaternion_matrix_round_trip() -> None:
    rng = np.random.default_rng(6)
    for q in _random_quats(rng, 200):
        r = kin.matrix_from_quat(q)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        q2 = kin.quat_from_matrix(r)
        assert abs(abs(np.dot(q, q2)) - 1) < 1e-12  # same rotation (q and -q)
        assert q2[3] >= 0


def test_rotvec_conversions() -> None:
    np.testing.assert_allclose(kin.rotvec_from_quat([0, 0, 0, 1]), 0.0)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(kin.rotvec_from_quat([0, 0, s, s]), [0, 0, math.pi / 2], atol=1e-12)
    # angle pi: UR reports e.g. the TCP pointing straight down as rx = pi
    np.testing.assert_allclose(kin.rotvec_from_quat([1, 0, 0, 0]), [math.pi, 0, 0], atol=1e-12)
    # -q is the same rotation: the rotation vector keeps the angle in [0, pi]
    np.testing.assert_allclose(kin.rotvec_from_quat([0, 0, -s, -s]), [0, 0, math.pi / 2], atol=1e-12)
    rng = np.random.default_rng(7)
    for q in _random_quats(rng, 200):
        rv = kin.rotvec_from_quat(q)
        assert np.linalg.norm(rv) <= math.pi + 1e-12
        np.testing.assert_allclose(kin.matrix_from_rotvec(rv), kin.matrix_from_quat(q), atol=1e-12)
        q2 = kin.quat_from_rotvec(rv)
        assert abs(abs(np.dot(q, q2)) - 1) < 1e-12
        np.testing.assert_allclose(kin.rotvec_from_matrix(kin.matrix_from_quat(q)), rv, atol=1e-9)


def test_ur_pose_round_trip() -> None:
    rng = np.random.default_rng(8)
    for _ in range(50):
        q = rng.uniform(-math.pi, math.pi, 6)
        t = kin.tcp_from_joints(q)
        ur = kin.ur_pose_from_matrix(t)
        np.testing.assert_allclose(kin.matrix_from_ur_pose(ur), t, atol=1e-9)
        np.testing.assert_allclose(kin.matrix_from_pose(kin.pose_from_matrix(t)), t, atol=1e-12)


def test_slerp_and_angle() -> None:
    a = np.array([0, 0, 0, 1.0])
    b = kin.quat_from_rotvec([0, 0, 1.2])
    m = kin.quat_slerp(a, b, 0.5)
    np.testing.assert_allclose(kin.rotvec_from_quat(m), [0, 0, 0.6], atol=1e-12)
    assert kin.quat_angle(a, b) == pytest.approx(1.2)
    assert kin.quat_angle(b, -b) == pytest.approx(0.0, abs=1e-7)


def test_is_rigid() -> None:
    assert kin.is_rigid(np.eye(4))[0]
    bad = np.eye(4)
    bad[:3, :3] *= 0.67
    ok, why = kin.is_rigid(bad)
    assert not ok and why.startswith("det 0.3")
