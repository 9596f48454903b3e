"""The pybullet stand-in: camera maths, ground-truth masks, arm reaching, gripper holding."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cell import kinematics as kin  # noqa: E402
from gondola_rt.cell import load_cell  # noqa: E402
from gondola_rt.interfaces import Observation  # noqa: E402
from gondola_rt.cell.robot_shapes import SHAPE_BOX  # noqa: E402
from gondola_rt.sim.arm import SimArm  # noqa: E402
from gondola_rt.sim.cameras import SimCameras, decode_segmentation  # noqa: E402
from gondola_rt.sim.gripper import SimGripper  # noqa: E402
from gondola_rt.sim.world import ArticulatedLink, Part, SimCell  # noqa: E402


@pytest.fixture(scope="module")
def d435() -> object:
    return load_cell("d435x3")


@pytest.fixture(scope="module")
def gem() -> object:
    return load_cell("gembench4")


@pytest.fixture
def sim(d435):
    s = SimCell(d435)
    yield s
    s.close()


def _yaw(a: float) -> list[float]:
    return [0.0, 0.0, float(np.sin(a / 2)), float(np.cos(a / 2))]


def _backproject(obs: Observation, i: int, mask: np.ndarray) -> np.ndarray:
    """World points of the masked pixels, by the OpenCV pinhole with the cell intrinsics."""
    fx, fy, cx, cy = obs.intrinsics[i]
    v, u = np.nonzero(mask)
    z = obs.depth[i][v, u].astype(np.float64)
    if obs.depth_scale is not None:
        z = z * obs.depth_scale[i]
    pc = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z, np.ones_like(z)], axis=1)
    return (obs.world_from_camera[i] @ pc.T).T[:, :3]


def _box_face_distance(pts: np.ndarray, size, position, quat) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the nearest face plane, inside-with-5mm flag) of points against a box."""
    local = (pts - np.asarray(position)) @ kin.matrix_from_quat(quat)
    half = np.asarray(size) / 2
    return np.abs(np.abs(local) - half).min(axis=1), np.all(np.abs(local) <= half + 0.005, axis=1)


# --- cameras --------------------------------------------------------------------------------------


def test_importing_the_package_does_not_import_pybullet() -> None:
    code = ("import sys, gondola_rt, gondola_rt.cell, gondola_rt.cell.kinematics, gondola_rt.cell.robot_shapes, "
            "gondola_rt.sim; assert 'pybullet' not in sys.modules, 'pybullet imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_depth_back_projection_lands_on_the_box_faces(sim) -> None:
    size, pos, quat = (0.08, 0.06, 0.1), (0.55, 0.05, 0.05), _yaw(0.4)
    sim.add_box("blue box", size, pos, quat, color=(0.1, 0.2, 0.9, 1), fixed=True)
    cams = SimCameras(sim, names=["front_left", "overhead"])
    obs = cams.read()
    assert obs.rgb.shape == (2, 480, 640, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.dtype == np.float32 and obs.camera_names == ("front_left", "overhead")
    masks = cams.masks_for("blue box")
    for i in range(2):
        assert masks[i].sum() > 100
        pts = _backproject(obs, i, masks[i])
        dist, inside = _box_face_distance(pts, size, pos, quat)
        assert inside.all() and dist.max() < 0.005, (cams.names[i], dist.max())
        # the box's blue is what the camera sees there
        assert obs.rgb[i][masks[i]].mean(axis=0)[2] > 100
    # table pixels back-project onto the table plane z = table_height
    table = cams.masks_for("table")[0]
    z = _backproject(obs, 0, table)[:, 2]
    assert np.abs(z - sim.cell.table_height).max() < 0.005


def test_uint16_depth_matches_the_realsense_convention(sim) -> None:
    sim.add_box("red box", (0.05, 0.05, 0.05), (0.5, -0.1, 0.025), color=(0.9, 0.1, 0.1, 1), fixed=True)
    cams_f = SimCameras(sim, names=["front_right"])
    cams_u = SimCameras(sim, names=["front_right"], depth_format="uint16")
    f, u = cams_f.read(), cams_u.read()
    assert u.depth.dtype == np.uint16 and u.depth_scale is not None and u.depth_scale[0] == 0.001
    ok = f.depth > 0
    assert np.all((u.depth > 0) == ok)
    assert np.abs(u.depth[ok] * 0.001 - f.depth[ok]).max() <= 0.0005 + 1e-6
    pts = _backproject(u, 0, cams_u.masks_for("red box")[0])
    dist, inside = _box_face_distance(pts, (0.05, 0.05, 0.05), (0.5, -0.1, 0.025), [0, 0, 0, 1])
    assert inside.all() and dist.max() < 0.005


def test_wrist_camera_follows_its_link(gem) -> None:
    with SimCell(gem) as s:
        arm = SimArm(s)
        size, pos = (0.05, 0.05, 0.05), (0.5, 0.0, 0.025)
        s.add_box("green box", size, pos, color=(0.1, 0.8, 0.1, 1), fixed=True)
        assert arm.move_to(np.r_[0.5, 0.02, 0.3, arm.tcp_pose()[3:]]), arm.last_error
        cams = SimCameras(s, names=["wrist"])
        obs = cams.read()
        expected = s.link_pose("wrist_3_link") @ gem.camera("wrist").link_from_camera
        np.testing.assert_allclose(obs.world_from_camera[0], expected, atol=1e-9)
        m = cams.masks_for("green box")[0]
        assert m.sum() > 200
        dist, inside = _box_face_distance(_backproject(obs, 0, m), size, pos, [0, 0, 0, 1])
        assert inside.all() and dist.max() < 0.005


def test_masks_match_segmentation_ids(sim) -> None:
    a = sim.add_box("red cube", (0.04, 0.04, 0.04), (0.5, 0.1, 0.02), color=(0.9, 0.1, 0.1, 1))
    b = sim.add_cylinder("green can", 0.03, 0.1, (0.6, -0.15, 0.05), color=(0.1, 0.8, 0.1, 1))
    sim.add_button("yellow button", (0.45, -0.25, 0.0), color=(0.9, 0.8, 0.1, 1))
    sim.settle(0.1)
    cams = SimCameras(sim, names=["overhead"])
    cams.read()
    body, link = decode_segmentation(cams.last_segmentation)
    np.testing.assert_array_equal(cams.masks_for("red cube"), body == a)
    np.testing.assert_array_equal(cams.masks_for(["red cube", "green can"]), (body == a) | (body == b))
    whole, cap = cams.masks_for("yellow button"), cams.masks_for("yellow button/cap")
    assert cap.sum() > 20 and whole.sum() > cap.sum() and not (cap & ~whole).any()
    assert sim.name_of(a) == "red cube"
    uid, _ = sim.segmentation_ids("yellow button")
    assert sim.name_of(uid, 0) == "yellow button/cap"
    labels = cams.label_images(["red cube"], ["green can"])
    assert set(np.unique(labels)) == {0, 2, 3}
    assert cams.masks_for("robot").sum() > 100


def test_rendered_robot_lies_inside_the_self_filter_shapes(gem) -> None:
    with SimCell(gem) as s:
        cams = SimCameras(s, names=["front", "left_shoulder"])
        obs = cams.read()
        shapes, wfl = s.shapes, obs.world_from_link
        np.testing.assert_allclose(wfl, s.poser.world_from_link(s.robot_joints(), s.gripper_width()))
        inv_link = {v: k for k, v in s.link_index.items()}
        body, link = decode_segmentation(cams.last_segmentation)
        checked = 0
        for i in range(2):
            robot_px = body[i] == s.robot
            pts = _backproject(obs, i, robot_px)
            links = link[i][robot_px]
            for k, name in enumerate(shapes.link_names):
                sel = np.array([inv_link[int(l)] == name for l in links])
                if not sel.any():
                    continue
                shape_from_world = np.linalg.inv(wfl[k] @ shapes.link_from_shape[k])
                local = (shape_from_world[:3, :3] @ pts[sel].T).T + shape_from_world[:3, 3]
                tol = 0.004
                if shapes.kind[k] == SHAPE_BOX:
                    out = np.abs(local) > shapes.size[k] + tol
                    assert not out.any(), name
                else:
                    r, h = shapes.size[k][:2]
                    zc = np.clip(local[:, 2], -h, h)
                    d = np.linalg.norm(local - np.stack([0 * zc, 0 * zc, zc], 1), axis=1)
                    assert d.max() <= r + tol, (name, d.max())
                checked += int(sel.sum())
        assert checked > 1000


# --- arm ------------------------------------------------------------------------------------------


def test_arm_reaches_ik_targets_within_5mm(sim) -> None:
    arm = SimArm(sim)
    rng = np.random.default_rng(0)
    down = kin.quat_from_matrix(np.array([[-1, 0, 0], [0, 1, 0], [0, 0, -1.0]]))
    for _ in range(4):
        target = np.array([rng.uniform(0.35, 0.65), rng.uniform(-0.25, 0.25), rng.uniform(0.05, 0.3)])
        quat = kin.quat_multiply(_yaw(rng.uniform(-1.2, 1.2)), down)
        t0 = sim.sim_time
        assert arm.move_to(np.r_[target, quat]), arm.last_error
        pose = arm.tcp_pose()
        assert np.linalg.norm(pose[:3] - target) < 0.005
        assert kin.quat_angle(pose[3:], quat) < 0.01
        # the move respects the TCP speed limit (0.25 m/s)
        assert sim.sim_time - t0 >= np.linalg.norm(pose[:3] - target) / sim.cell.limits.tcp_speed
    # link poses agree with pybullet's own link states
    frames = arm.link_poses()
    for k, name in enumerate(sim.shapes.link_names):
        if name == "base_link":
            continue
        st = sim.p.getLinkState(sim.robot, sim.link_index[name], computeForwardKinematics=True,
                                physicsClientId=sim.client)
        np.testing.assert_allclose(frames[k][:3, 3], st[4], atol=1e-4)
    assert arm.home(), arm.last_error
    np.testing.assert_allclose(arm.joints(), sim.cell.robot.home_joints, atol=2e-3)


def test_arm_refuses_unreachable_targets(sim) -> None:
    arm = SimArm(sim)
    before = arm.joints()
    assert not arm.move_to(np.r_[1.4, 0.0, 0.3, arm.tcp_pose()[3:]])
    assert "no IK solution" in arm.last_error
    np.testing.assert_allclose(arm.joints(), before, atol=1e-3)


def test_arm_stops_when_blocked(sim) -> None:
    arm = SimArm(sim)
    sim.add_box("wall", (0.3, 0.3, 0.02), (0.45, 0.0, 0.15), fixed=True)
    ok = arm.move_to(np.r_[0.45, 0.0, 0.05, arm.tcp_pose()[3:]])
    assert not ok and ("protective stop" in arm.last_error or "short of the target" in arm.last_error)


# --- gripper --------------------------------------------------------------------------------------


def test_gripper_holds_a_cube_by_friction_when_lifted(sim) -> None:
    arm, grip = SimArm(sim), SimGripper(sim)
    cube = (0.55, 0.1, 0.02)
    sim.add_box("red cube", (0.04, 0.04, 0.04), cube, color=(0.9, 0.1, 0.1, 1), mass=0.1)
    sim.settle(0.2)
    down = arm.tcp_pose()[3:]
    constraints = sim.p.getNumConstraints(physicsClientId=sim.client)
    assert grip.open()
    assert arm.move_to(np.r_[cube[0], cube[1], 0.12, down]), arm.last_error
    assert arm.move_to(np.r_[cube[0], cube[1], 0.02, down]), arm.last_error
    assert grip.close_grip() and grip.holding()
    assert 0.035 < grip.width() < 0.042
    assert arm.move_to(np.r_[cube[0], cube[1], 0.12, down]), arm.last_error
    sim.settle(0.5)
    z = sim.object_pose("red cube")[2]
    assert z > 0.02 + 0.095  # lifted 10 cm with the gripper
    assert grip.holding()
    # it sits between the fingertips and nothing but contact holds it
    assert set(sim.contacts_with_robot("red cube")) == {"left_finger_link", "right_finger_link"}
    tcp = arm.tcp_pose()[:3]
    assert np.linalg.norm(sim.object_pose("red cube")[:3] - tcp) < 0.01
    assert sim.p.getNumConstraints(physicsClientId=sim.client) == constraints
    # opening drops it back onto the table
    assert grip.open() and not grip.holding()
    sim.settle(1.0)
    assert sim.object_pose("red cube")[2] == pytest.approx(0.02, abs=0.003)


def test_gripper_closing_on_nothing_is_not_holding(sim) -> None:
    grip = SimGripper(sim)
    assert grip.open()
    assert grip.width() == pytest.approx(sim.cell.gripper.width_max, abs=0.002)
    assert not grip.close_grip()
    assert not grip.holding() and grip.width() < 0.003


# --- articulated objects ----------------------------------------------------------------------------


def test_button_presses_and_springs_back(sim) -> None:
    arm, grip = SimArm(sim), SimGripper(sim)
    sim.add_button("red button", (0.5, 0.2, 0.0))
    sim.settle(0.2)
    assert not sim.button_pressed("red button")
    grip.close_grip()
    down = arm.tcp_pose()[3:]
    assert arm.move_to(np.r_[0.5, 0.2, 0.1, down])
    arm.move_to(np.r_[0.5, 0.2, 0.035 + 0.015 - 0.008, down], speed=0.05)  # fingertips 15 mm past the TCP
    assert sim.button_pressed("red button")
    assert arm.move_to(np.r_[0.5, 0.2, 0.1, down])
    sim.settle(0.5)
    assert not sim.button_pressed("red button")


def test_articulated_joint_limits_hold(sim) -> None:
    sim.add_drawer("drawer", (0.75, -0.2, 0.0))
    sim.add_articulated(
        "flap", [Part("box", (0.1, 0.1, 0.02), (0, 0, 0.01))],
        [ArticulatedLink("leaf", [Part("box", (0.1, 0.1, 0.01), (-0.05, 0, 0.005))], joint="revolute",
                         axis=(0, 1, 0), position=(0.05, 0, 0.02), limits=(0.0, 1.0))],
        (0.4, 0.3, 0.0),
    )
    p = sim.p
    body = sim.body_id("drawer")
    for _ in range(480):  # pull hard on the drawer for 2 s
        p.applyExternalForce(body, 0, [-30, 0, 0], [0, 0, 0], p.LINK_FRAME, physicsClientId=sim.client)
        sim.step()
    assert sim.joint_position("drawer", "drawer") == pytest.approx(0.2, abs=0.005)
    sim.set_joint_position("flap", "leaf", 0.5)
    sim.settle(1.0)
    assert 0.0 - 0.01 <= sim.joint_position("flap", "leaf") <= 0.5


def test_reset_clears_objects_and_homes_the_robot(sim) -> None:
    arm = SimArm(sim)
    sim.add_box("cube", (0.04, 0.04, 0.04), (0.5, 0.0, 0.02))
    sim.add_drawer("drawer", (0.75, -0.2, 0.0))
    assert arm.move_to(np.r_[0.5, 0.1, 0.2, arm.tcp_pose()[3:]])
    sim.reset()
    assert "cube" not in sim.objects and "drawer/handle" not in sim.objects and "table" in sim.objects
    np.testing.assert_allclose(arm.joints(), sim.cell.robot.home_joints, atol=1e-9)
    sim.settle(0.3)  # the drivers hold the reset pose
    np.testing.assert_allclose(arm.joints(), sim.cell.robot.home_joints, atol=2e-3)
    assert sim.gripper_width() == pytest.approx(sim.cell.gripper.width_max, abs=2e-3)
