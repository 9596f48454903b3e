"""The synthetic scenes (gondola_rt.fusion.scenes) and the numpy reference checked against exact geometry.

These run without the Rust core: they are what makes the reference trustworthy.
"""

from __future__ import annotations


import fusion_reference as ref
import numpy as np
import pytest
from fusion_cases import cached_scene, default_params, reference_fuse

from gondola_rt.fusion import scenes
from gondola_rt.fusion.scenes import make_scene, render_view, transform_scene

LAYOUTS = {"d435x3": (3, 480, 640), "gembench4": (4, 256, 256)}


def _local(points, pose):
    return (points - pose[:3, 3]) @ pose[:3, :3]


def box_sdf(points, pose, half):
    q = np.abs(_local(points, pose)) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def cylinder_sdf(points, pose, radius, half):
    q = _local(points, pose)
    d = np.stack([np.hypot(q[:, 0], q[:, 1]) - radius, np.abs(q[:, 2]) - half], axis=1)
    return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)


def solid_sdf(points, prim):
    if prim.kind == "box":
        return box_sdf(points, prim.world_from_local, prim.size)
    assert prim.kind == "cylinder"
    return cylinder_sdf(points, prim.world_from_local, prim.size[0], prim.size[1])


def prim_named(scene, name):
    return next(p for p in scene.primitives if p.name == name)


def pixel_points(scene):
    """Per-pixel float64 world points with their label (reference back-projection, no crop)."""
    p, views, pixels = ref.backproject_world(scene.depth, scene.intrinsics, scene.world_from_camera, scene.depth_scale)
    return p, scene.labels.reshape(scene.num_views, -1)[views, pixels]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_scene_arrays_follow_the_contract(layout):
    s = cached_scene(layout)
    k, h, w = LAYOUTS[layout]
    assert s.depth.shape == (k, h, w) and s.depth.dtype == np.uint16
    assert s.rgb.shape == (k, h, w, 3) and s.rgb.dtype == np.uint8
    assert s.labels.shape == (k, h, w) and s.labels.dtype == np.uint8
    assert s.intrinsics.shape == (k, 4) and s.intrinsics.dtype == np.float64
    assert s.depth_scale.shape == (k,) and np.all(s.depth_scale == 0.001)
    assert s.world_from_camera.shape == (k, 4, 4)
    for pose in np.concatenate([s.world_from_camera, s.world_from_link, s.robot_link_from_shape]):
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
        assert np.linalg.det(pose[:3, :3]) > 0 and np.array_equal(pose[3], [0, 0, 0, 1])
    num_links = len(s.robot_kind)
    assert s.world_from_link.shape == (num_links, 4, 4) and s.robot_size.shape == (num_links, 3)
    assert s.robot_gripper.dtype == bool and s.robot_gripper.sum() == 3 and (~s.robot_gripper).sum() == 6
    assert set(np.unique(s.labels)) == {0, 2, 3}
    assert all(lo < hi for lo, hi in zip(s.workspace_min, s.workspace_max))
    assert s.table_height > s.table_top


def test_d435x3_intrinsics_are_realsense_like():
    s = cached_scene("d435x3")
    np.testing.assert_allclose(s.intrinsics[:, :2], 612.0, atol=1.0)
    np.testing.assert_allclose(s.intrinsics[:, 2:], [[320.0, 240.0]] * 3, atol=1.0)
    distance = np.linalg.norm(s.world_from_camera[:, :3, 3] - np.array([-0.3, 0.0, 0.0]), axis=1)
    assert np.all((distance > 0.8) & (distance < 1.3))


def test_scenes_are_seeded():
    a, b, c = make_scene("gembench4", 3), make_scene("gembench4", 3), make_scene("gembench4", 4)
    for name in ("depth", "rgb", "labels"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.depth, c.depth)


def test_holes_and_noise():
    clean = make_scene("gembench4", 1, holes=0.0)
    holed = make_scene("gembench4", 1, holes=0.05)
    noisy = make_scene("gembench4", 1, holes=0.0, noise_m=0.002)
    hit = clean.depth > 0
    dropped = hit & (holed.depth == 0)
    assert abs(dropped.sum() / hit.sum() - 0.05) < 0.005
    np.testing.assert_array_equal(holed.depth[~dropped], clean.depth[~dropped])
    np.testing.assert_array_equal(noisy.labels, clean.labels)
    diff = noisy.depth[hit].astype(np.int64) - clean.depth[hit]
    assert 1.5 < diff.std() < 2.5  # millimetres


def test_mask_errors_bleed_and_add_blobs():
    clean = cached_scene("gembench4", 2)
    noisy = make_scene("gembench4", 2, mask_errors=True)
    np.testing.assert_array_equal(noisy.depth, clean.depth)
    changed = noisy.labels != clean.labels
    assert changed.any() and np.all(clean.labels[changed] == 0)  # only unlabelled pixels gain a label
    assert set(np.unique(noisy.labels)) == {0, 2, 3}


def test_unknown_layout_is_refused():
    with pytest.raises(ValueError, match="layout"):
        make_scene("kinect9")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_labelled_pixels_lie_on_their_solid(layout):
    s = cached_scene(layout)
    p, label = pixel_points(s)
    for value, name in ((2, "object"), (3, "target")):
        on = p[label == value]
        assert len(on) > 100
        # uint16 millimetre depth: each point is within 0.5 mm * |ray| of the true surface
        assert np.abs(solid_sdf(on, prim_named(s, name))).max() < 1e-3


def test_robot_pixels_are_inside_the_inflated_robot():
    s = cached_scene("d435x3")
    robot_ids = {i: p for i, p in enumerate(s.primitives) if p.name.startswith(("arm", "palm", "finger"))}
    depth_m, ids = render_view(s.primitives, s.intrinsics[2], s.world_from_camera[2], 480, 640)
    view = ref.backproject_world(s.depth[2:3], s.intrinsics[2:3], s.world_from_camera[2:3], s.depth_scale[2:3])
    points, pixels = view[0], view[2]
    hit_ids = ids.reshape(-1)[pixels]
    cls = ref.robot_classify(points, s.robot_arrays(), s.world_from_link)
    arm = np.isin(hit_ids, [i for i, p in robot_ids.items() if p.kind == "capsule"])
    gripper = np.isin(hit_ids, [i for i, p in robot_ids.items() if p.kind == "box"])
    assert arm.sum() > 5000 and gripper.sum() > 200  # the top camera sees both
    assert np.all(cls[arm] == 2)
    assert np.all(cls[gripper] >= 1)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_reference_fused_cloud_matches_the_geometry(layout):
    s = cached_scene(layout)
    params = default_params(s)
    out = reference_fuse(s, params)
    xyz, label = out["xyz"].astype(np.float64), out["label"]
    assert out["xyz"].dtype == np.float32 and out["features"].shape == (len(xyz), 4)
    assert np.all(xyz >= np.array(s.workspace_min) - 1e-6) and np.all(xyz <= np.array(s.workspace_max) + 1e-6)
    assert np.all(xyz[:, 2] > s.table_height - 1e-6)
    counts = np.bincount(label, minlength=4)
    assert np.all(counts[1:] > 20), counts  # gripper, object and target all survive
    # a voxel mean is an average of surface points: inside the solid (+1 mm) and near its surface
    for value, name in ((2, "object"), (3, "target")):
        sdf = solid_sdf(xyz[label == value], prim_named(s, name))
        assert sdf.max() < 1e-3 and sdf.min() > -np.sqrt(3) * params.voxel_size
    # nothing left inside the arm: allow the voxel-averaging sag (< 1 mm) below the inflated surface
    deflated = dict(s.robot_arrays(), padding=s.robot_padding - 1e-3)
    assert not np.any(ref.robot_classify(xyz, deflated, s.world_from_link) == 2)
    gripper_pts = xyz[label == 1]
    assert np.all(ref.robot_classify(gripper_pts, s.robot_arrays(), s.world_from_link) == 1)


def test_transform_scene_moves_poses_not_images():
    s = cached_scene("gembench4")
    w = np.eye(4)
    w[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # yaw 90 degrees
    w[:3, 3] = [0.3, -0.2, 0.05]
    m = transform_scene(s, w)
    assert m.depth is s.depth and m.labels is s.labels
    np.testing.assert_array_equal(m.world_from_camera, w @ s.world_from_camera)
    np.testing.assert_array_equal(m.world_from_link, w @ s.world_from_link)
    # x' = -y + 0.3, y' = x - 0.2: the box maps exactly
    np.testing.assert_allclose(m.workspace_min, (-0.54 + 0.3, -0.60 - 0.2, 0.05), atol=1e-15)
    np.testing.assert_allclose(m.workspace_max, (0.54 + 0.3, 0.20 - 0.2, 0.80), atol=1e-15)
    assert m.table_height == pytest.approx(s.table_height + 0.05)


@pytest.mark.parametrize("bad", [np.diag([1.0, 1.0, 2.0, 1.0]), scenes.look_at((0, 0, 0), (1, 0, -1))])
def test_transform_scene_refuses_non_yaw_motion(bad):
    with pytest.raises(ValueError, match="world2_from_world"):
        transform_scene(cached_scene("gembench4"), bad)


def test_reference_fusion_commutes_with_a_quarter_turn():
    s = cached_scene("gembench4")
    w = np.eye(4)
    w[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    w[:3, 3] = [1.0, 0.25, -0.125]  # binary fractions: the moved box corners are exact
    m = transform_scene(s, w)
    a = ref.fuse_scene(s, default_params(s, max_points=10**6))
    b = ref.fuse_scene(m, default_params(m, max_points=10**6))
    moved = a["xyz"].astype(np.float64) @ w[:3, :3].T + w[:3, 3]
    assert abs(len(b["xyz"]) - len(moved)) <= 0.01 * len(moved)
    d = np.linalg.norm(moved[:, None, :] - b["xyz"][None, :, :].astype(np.float64), axis=2).min(axis=1)
    assert np.quantile(d, 0.99) < 1e-5 and d.max() < 2 * np.sqrt(3) * 0.01
