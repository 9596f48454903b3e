"""Malformed inputs raise ValueError or TypeError whose message names the argument; never a crash.

Cases are small (2 views of 4x5 pixels) so the whole table runs in well under a second.
"""

from __future__ import annotations

import numpy as np
import pytest

K, H, W = 2, 4, 5
BOX_MIN, BOX_MAX, TABLE = (-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), 0.1


def view_inputs() -> dict:
    return dict(
        depth=np.full((K, H, W), 800, np.uint16),
        intrinsics=np.array([[5.0, 5.0, 2.0, 1.5]] * K),
        world_from_camera=np.stack([np.eye(4)] * K),
        labels=np.zeros((K, H, W), np.uint8),
        rgb=np.zeros((K, H, W, 3), np.uint8),
        depth_scale=np.full(K, 0.001),
    )


def robot_inputs() -> dict:
    return dict(
        kind=np.array([0, 1], np.uint8),
        link_from_shape=np.stack([np.eye(4)] * 2),
        size=np.array([[0.05, 0.1, 0.0], [0.02, 0.03, 0.04]]),
        gripper=np.array([False, True]),
        padding=np.array([0.01, 0.01]),
        scale=np.array([1.0, 1.0]),
    )


def _set(arr, index, value):
    arr = np.array(arr, copy=True)
    arr[index] = value
    return arr


def _pose_with(matrix3=None, bottom=None, translation=None):
    pose = np.eye(4)
    if matrix3 is not None:
        pose[:3, :3] = matrix3
    if bottom is not None:
        pose[3] = bottom
    if translation is not None:
        pose[:3, 3] = translation
    return pose


BAD_POSES = {
    "nan": _pose_with(translation=[np.nan, 0, 0]),
    "inf": _pose_with(matrix3=[[np.inf, 0, 0], [0, 1, 0], [0, 0, 1]]),
    "singular": _pose_with(matrix3=np.zeros((3, 3))),
    "scaled": _pose_with(matrix3=2 * np.eye(3)),
    "sheared": _pose_with(matrix3=[[1, 0.3, 0], [0, 1, 0], [0, 0, 1]]),
    "reflection": _pose_with(matrix3=np.diag([1.0, 1.0, -1.0])),
    "projective": _pose_with(bottom=[0, 0, 1, 1]),
}

# (case id, argument to change, its bad value (or a function of the good inputs)); the message must name it
VIEW_CASES = [
    ("depth float64", "depth", lambda v: v["depth"].astype(np.float64)),
    ("depth int32", "depth", lambda v: v["depth"].astype(np.int32)),
    ("depth 2-D", "depth", lambda v: v["depth"][0]),
    ("depth 4-D", "depth", lambda v: v["depth"][..., None]),
    ("depth list", "depth", lambda v: v["depth"].tolist()),
    ("intrinsics K+1", "intrinsics", lambda v: np.concatenate([v["intrinsics"], v["intrinsics"][:1]])),
    ("intrinsics K-1", "intrinsics", lambda v: v["intrinsics"][:1]),
    ("intrinsics 3 columns", "intrinsics", lambda v: v["intrinsics"][:, :3]),
    ("world_from_camera K+1", "world_from_camera", lambda v: np.stack([np.eye(4)] * (K + 1))),
    ("world_from_camera 3x4", "world_from_camera", lambda v: v["world_from_camera"][:, :3, :]),
    ("world_from_camera 2-D", "world_from_camera", lambda v: np.eye(4)),
    *[(f"world_from_camera {name}", "world_from_camera", (lambda p: lambda v: np.stack([np.eye(4), p]))(pose)) for name, pose in BAD_POSES.items()],
    ("labels K+1", "labels", lambda v: np.zeros((K + 1, H, W), np.uint8)),
    ("labels W+1", "labels", lambda v: np.zeros((K, H, W + 1), np.uint8)),
    ("labels H-1", "labels", lambda v: np.zeros((K, H - 1, W), np.uint8)),
    ("labels int64", "labels", lambda v: v["labels"].astype(np.int64)),
    ("labels value 1", "labels", lambda v: _set(v["labels"], (1, 2, 3), 1)),
    ("labels value 255", "labels", lambda v: _set(v["labels"], (0, 0, 0), 255)),
    ("rgb 4 channels", "rgb", lambda v: np.zeros((K, H, W, 4), np.uint8)),
    ("rgb K-1", "rgb", lambda v: v["rgb"][:1]),
    ("rgb H+1", "rgb", lambda v: np.zeros((K, H + 1, W, 3), np.uint8)),
    ("rgb float32", "rgb", lambda v: v["rgb"].astype(np.float32)),
    ("depth_scale K+1", "depth_scale", lambda v: np.full(K + 1, 0.001)),
    ("depth_scale 2-D", "depth_scale", lambda v: np.full((K, 1), 0.001)),
]


@pytest.fixture
def fuser(core):
    return core.Fuser(BOX_MIN, BOX_MAX, TABLE, robot=core.RobotModel(**robot_inputs()))


def _links():
    return np.stack([np.eye(4)] * 2)


def assert_named_error(excinfo, name: str) -> None:
    assert name in str(excinfo.value), f"message does not name {name!r}: {excinfo.value!r}"


def test_good_inputs_fuse(fuser):
    out = fuser.fuse(**view_inputs(), world_from_link=_links())
    assert out["num_points"] > 0


@pytest.mark.parametrize("case, name, bad", VIEW_CASES, ids=[c[0] for c in VIEW_CASES])
def test_fuse_rejects_malformed_views(fuser, case, name, bad):
    inputs = view_inputs()
    inputs[name] = bad(inputs)
    with pytest.raises((ValueError, TypeError)) as excinfo:
        fuser.fuse(**inputs, world_from_link=_links())
    assert_named_error(excinfo, name)


@pytest.mark.parametrize("case, name, bad", VIEW_CASES, ids=[c[0] for c in VIEW_CASES])
def test_backproject_rejects_malformed_views(core, case, name, bad):
    inputs = view_inputs()
    inputs[name] = bad(inputs)
    with pytest.raises((ValueError, TypeError)) as excinfo:
        core.backproject(**inputs)
    assert_named_error(excinfo, name)


def test_bad_label_message_names_the_view(fuser):
    inputs = view_inputs()
    inputs["labels"] = _set(inputs["labels"], (1, 0, 0), 7)
    with pytest.raises(ValueError, match=r"labels") as excinfo:
        fuser.fuse(**inputs, world_from_link=_links())
    assert "1" in str(excinfo.value).replace("labels", "")


def test_bad_label_is_refused_even_where_there_is_no_depth(fuser):
    inputs = view_inputs()
    inputs["depth"][0, 1, 1] = 0
    inputs["labels"] = _set(inputs["labels"], (0, 1, 1), 5)
    with pytest.raises(ValueError, match="labels"):
        fuser.fuse(**inputs, world_from_link=_links())


def test_zero_views_are_refused(fuser):
    empty = dict(
        depth=np.zeros((0, H, W), np.uint16),
        intrinsics=np.zeros((0, 4)),
        world_from_camera=np.zeros((0, 4, 4)),
        labels=np.zeros((0, H, W), np.uint8),
        rgb=np.zeros((0, H, W, 3), np.uint8),
        depth_scale=np.zeros(0),
    )
    with pytest.raises((ValueError, TypeError)) as excinfo:
        fuser.fuse(**empty, world_from_link=_links())
    assert any(n in str(excinfo.value) for n in ("depth", "intrinsics", "world_from_camera")), excinfo.value


LINK_CASES = [
    ("L+1", np.stack([np.eye(4)] * 3)),
    ("L-1", np.eye(4)[None]),
    ("3x4", np.stack([np.eye(4)[:3]] * 2)),
    *[(name, np.stack([np.eye(4), pose])) for name, pose in BAD_POSES.items()],
]


@pytest.mark.parametrize("case, links", LINK_CASES, ids=[c[0] for c in LINK_CASES])
def test_fuse_rejects_malformed_link_poses(fuser, case, links):
    with pytest.raises((ValueError, TypeError)) as excinfo:
        fuser.fuse(**view_inputs(), world_from_link=links)
    assert_named_error(excinfo, "world_from_link")


@pytest.mark.parametrize("case, links", LINK_CASES, ids=[c[0] for c in LINK_CASES])
def test_classify_rejects_malformed_link_poses(core, case, links):
    robot = core.RobotModel(**robot_inputs())
    xyz = np.zeros((3, 3), np.float32)
    for method in (robot.classify, robot.contains_exact):
        with pytest.raises((ValueError, TypeError)) as excinfo:
            method(xyz, links)
        assert_named_error(excinfo, "world_from_link")
    with pytest.raises((ValueError, TypeError)) as excinfo:
        robot.world_aabbs(links)
    assert_named_error(excinfo, "world_from_link")


FUSER_CASES = [
    ("voxel_size negative", dict(voxel_size=-0.01), "voxel_size"),
    ("voxel_size zero", dict(voxel_size=0.0), "voxel_size"),
    ("voxel_size nan", dict(voxel_size=float("nan")), "voxel_size"),
    ("voxel_size inf", dict(voxel_size=float("inf")), "voxel_size"),
    ("min > max", dict(workspace_min=(0.5, -1.0, 0.0), workspace_max=(0.2, 1.0, 2.0)), "workspace"),
    ("min == max", dict(workspace_min=(-1.0, -1.0, 1.0), workspace_max=(1.0, 1.0, 1.0)), "workspace"),
    ("box nan", dict(workspace_min=(float("nan"), -1.0, 0.0)), "workspace"),
    ("box inf", dict(workspace_max=(1.0, float("inf"), 2.0)), "workspace"),
    ("box 2 values", dict(workspace_min=(-1.0, -1.0)), "workspace_min"),
    ("voxel_size not a number", dict(voxel_size="1cm"), "voxel_size"),
]


@pytest.mark.parametrize("case, overrides, name", FUSER_CASES, ids=[c[0] for c in FUSER_CASES])
def test_fuser_rejects_bad_parameters(core, case, overrides, name):
    args = dict(workspace_min=BOX_MIN, workspace_max=BOX_MAX, table_height=TABLE)
    args.update(overrides)
    with pytest.raises((ValueError, TypeError)) as excinfo:
        core.Fuser(**args)
    assert_named_error(excinfo, name)


ROBOT_CASES = [
    ("kind 7", "kind", lambda r: np.array([0, 7], np.uint8)),
    ("kind int64", "kind", lambda r: r["kind"].astype(np.int64)),
    ("size L+1", "size", lambda r: np.concatenate([r["size"], r["size"][:1]])),
    ("size 2 columns", "size", lambda r: r["size"][:, :2]),
    ("size negative", "size", lambda r: _set(r["size"], (1, 0), -0.02)),
    ("size nan", "size", lambda r: _set(r["size"], (0, 1), np.nan)),
    ("gripper L-1", "gripper", lambda r: r["gripper"][:1]),
    ("padding L+1", "padding", lambda r: np.full(3, 0.01)),
    ("padding nan", "padding", lambda r: np.array([0.01, np.nan])),
    ("scale L-1", "scale", lambda r: np.ones(1)),
    ("scale inf", "scale", lambda r: np.array([1.0, np.inf])),
    ("link_from_shape L+1", "link_from_shape", lambda r: np.stack([np.eye(4)] * 3)),
    *[(f"link_from_shape {name}", "link_from_shape", (lambda p: lambda r: np.stack([np.eye(4), p]))(pose)) for name, pose in BAD_POSES.items()],
]


@pytest.mark.parametrize("case, name, bad", ROBOT_CASES, ids=[c[0] for c in ROBOT_CASES])
def test_robot_model_rejects_bad_shapes(core, case, name, bad):
    args = robot_inputs()
    args[name] = bad(args)
    with pytest.raises((ValueError, TypeError)) as excinfo:
        core.RobotModel(**args)
    assert_named_error(excinfo, name)


@pytest.mark.parametrize("name", ["intrinsics", "world_from_camera", "depth_scale"])
def test_float32_parameters_are_refused_or_widened_exactly(fuser, name):
    """The stubs say float64; a float32 array may be refused (named) or widened without change."""
    inputs = view_inputs()
    inputs["world_from_camera"][1, :3, 3] = [0.1, -0.2, 0.3]  # float32-exact values
    inputs["intrinsics"][1] = [6.5, 5.25, 2.5, 1.0]
    narrow = dict(inputs, **{name: inputs[name].astype(np.float32)})
    try:
        got = fuser.fuse(**narrow, world_from_link=_links())
    except (ValueError, TypeError) as err:
        assert name in str(err)
        return
    widened = dict(inputs, **{name: narrow[name].astype(np.float64)})
    want = fuser.fuse(**widened, world_from_link=_links())
    np.testing.assert_array_equal(got["xyz"], want["xyz"])


def test_negative_seed_is_a_named_error(fuser):
    with pytest.raises((ValueError, TypeError)) as excinfo:
        fuser.fuse(**view_inputs(), world_from_link=_links(), seed=-1)
    assert_named_error(excinfo, "seed")


def test_fuser_with_robot_requires_link_poses(fuser):
    with pytest.raises((ValueError, TypeError)) as excinfo:
        fuser.fuse(**view_inputs())
    assert_named_error(excinfo, "world_from_link")


CLOUD = np.zeros((4, 3), np.float32)
STEP_CASES = [
    ("crop xyz 2 columns", lambda c: c.crop_mask(CLOUD[:, :2], BOX_MIN, BOX_MAX, TABLE), "xyz"),
    ("crop xyz 1-D", lambda c: c.crop_mask(CLOUD[:, 0], BOX_MIN, BOX_MAX, TABLE), "xyz"),
    ("voxel size negative", lambda c: c.voxel_downsample(CLOUD, np.zeros((4, 3), np.uint8), np.zeros(4, np.uint8), -0.01, (0, 0, 0)), "voxel_size"),
    ("voxel size zero", lambda c: c.voxel_downsample(CLOUD, np.zeros((4, 3), np.uint8), np.zeros(4, np.uint8), 0.0, (0, 0, 0)), "voxel_size"),
    ("voxel rgb N-1", lambda c: c.voxel_downsample(CLOUD, np.zeros((3, 3), np.uint8), np.zeros(4, np.uint8), 0.01, (0, 0, 0)), "rgb"),
    ("voxel label N+1", lambda c: c.voxel_downsample(CLOUD, np.zeros((4, 3), np.uint8), np.zeros(5, np.uint8), 0.01, (0, 0, 0)), "label"),
    ("voxel xyz float64", lambda c: c.voxel_downsample(CLOUD.astype(np.float64), np.zeros((4, 3), np.uint8), np.zeros(4, np.uint8), 0.01, (0, 0, 0)), "xyz"),
    ("dbscan label N-1", lambda c: c.dbscan_clean(CLOUD, np.zeros(3, np.uint8)), "label"),
    ("dbscan xyz 2 columns", lambda c: c.dbscan_clean(CLOUD[:, :2], np.zeros(4, np.uint8)), "xyz"),
    ("features xyz 2 columns", lambda c: c.policy_features(CLOUD[:, :2], 0.0), "xyz"),
    ("classify xyz 2 columns", lambda c: c.RobotModel(**robot_inputs()).classify(CLOUD[:, :2], _links()), "xyz"),
    ("crop box 2 values", lambda c: c.crop_mask(CLOUD, (0.0, 0.0), BOX_MAX, TABLE), "workspace_min"),
    ("voxel origin 2 values", lambda c: c.voxel_downsample(CLOUD, np.zeros((4, 3), np.uint8), np.zeros(4, np.uint8), 0.01, (0.0, 0.0)), "origin"),
    ("sample max_points 0", lambda c: c.sample_indices(10, 0, 1), "max_points"),
]


@pytest.mark.parametrize("case, call, name", STEP_CASES, ids=[c[0] for c in STEP_CASES])
def test_step_functions_reject_malformed_clouds(core, case, call, name):
    with pytest.raises((ValueError, TypeError)) as excinfo:
        call(core)
    assert_named_error(excinfo, name)


def test_non_contiguous_inputs_work_or_are_named(fuser):
    """Views sliced out of bigger arrays: either fused like a contiguous copy, or a named error."""
    inputs = view_inputs()
    wide = dict(inputs)
    wide["depth"] = np.repeat(inputs["depth"], 2, axis=2)[:, :, ::2]
    wide["labels"] = np.repeat(inputs["labels"], 2, axis=2)[:, :, ::2]
    try:
        got = fuser.fuse(**wide, world_from_link=_links())
    except (ValueError, TypeError) as err:
        assert "depth" in str(err) or "labels" in str(err)
        return
    want = fuser.fuse(**inputs, world_from_link=_links())
    np.testing.assert_array_equal(got["xyz"], want["xyz"])
