"""Properties of `_core.Fuser.fuse` over random scenes, parameters and rigid motions (hypothesis).

Scenes are rendered per example, so example counts stay small; gembench4 (4x256x256) is the
cheap layout and d435x3 appears now and then.
"""

from __future__ import annotations

import fusion_reference as ref
import numpy as np
from fusion_cases import cached_scene, default_params, reference_fuse
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from gondola_rt.fusion.scenes import transform_scene

# No shrinking: scenes come from a small cached set, and shrinking re-fuses them for minutes.
PROPERTY = settings(max_examples=8, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
NO_SAMPLING = 10**6

layouts = st.sampled_from(["gembench4", "gembench4", "gembench4", "d435x3"])


@st.composite
def scenes(draw):
    return cached_scene(
        draw(layouts),
        draw(st.integers(0, 40)),
        holes=draw(st.sampled_from([0.0, 0.02, 0.2])),
        noise_m=draw(st.sampled_from([0.0, 0.003])),
        mask_errors=draw(st.booleans()),
    )


def nearest_distances(a: np.ndarray, b: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """For each point of a, the distance to the nearest point of b."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    out = np.empty(len(a))
    for s in range(0, len(a), chunk):
        d2 = ((a[s : s + chunk, None, :] - b[None, :, :]) ** 2).sum(axis=2)
        out[s : s + chunk] = np.sqrt(d2.min(axis=1))
    return out


# ---------------------------------------------------------------------------- crop


@PROPERTY
@given(scenes(), st.data())
def test_every_point_is_inside_the_box_and_above_the_table(rust_fuse, s, data):
    lo, hi = np.array(s.workspace_min), np.array(s.workspace_max)
    # a random sub-box and table height make the crop do real work
    a = data.draw(st.tuples(*[st.floats(0.0, 0.4)] * 3))
    b = data.draw(st.tuples(*[st.floats(0.6, 1.0)] * 3))
    box_min, box_max = lo + np.array(a) * (hi - lo), lo + np.array(b) * (hi - lo)
    table = data.draw(st.floats(0.0, 0.08))
    params = default_params(s, workspace_min=tuple(box_min), workspace_max=tuple(box_max), table_height=table)
    out = rust_fuse(s, params)
    xyz = out["xyz"].astype(np.float64)
    tol = 1e-6  # a mean of in-box points is in the box; its float32 rounding may touch a face
    assert np.all(xyz >= box_min - tol) and np.all(xyz <= box_max + tol)
    assert np.all(xyz[:, 2] > table - tol)


# ---------------------------------------------------------------------------- robot self-filter


@PROPERTY
@given(scenes(), st.floats(0.004, 0.03), st.floats(1.0, 1.3))
def test_no_point_is_left_inside_an_arm_link(core, s, padding, scale):
    robot = dict(s.robot_arrays(), padding=np.full(len(s.robot_kind), padding), scale=np.full(len(s.robot_kind), scale))
    # Step 6 off (every point a core point, every cluster kept): it may turn a mask label that
    # outranked a gripper point in its voxel into 0 (docs/fusion.md), which the gripper check
    # below does not model; the arm check holds either way.
    params = default_params(s, max_points=NO_SAMPLING, dbscan_min_points=1, dbscan_keep_ratio=0.0)
    fuser = core.Fuser(**params.fuser_kwargs(), num_threads=1, robot=core.RobotModel(**robot))
    out = fuser.fuse(**s.fuse_inputs())
    # Every *pixel* point inside an inflated arm link is removed; a voxel mean of outside points
    # can still sag into a link by at most chord^2 / (8 r) with chord <= sqrt(3) * voxel.
    arm = ~robot["gripper"]
    r_min = float(np.min(robot["size"][arm, 0] * scale + padding))
    sag = 3 * params.voxel_size**2 / (8 * r_min) + 1e-6
    deflated = dict(robot, padding=robot["padding"] - sag)
    inside = core.RobotModel(**deflated).contains_exact(out["xyz"], s.world_from_link)
    assert not np.any(inside == 2)
    assert not np.any(ref.robot_classify(out["xyz"], deflated, s.world_from_link) == 2)
    # gripper points keep label 1 unless a mask label outranks them in the voxel. The gripper has
    # boxes, whose edges let a voxel mean of outside points sag deeper than the capsule bound above;
    # a mean deeper than the voxel's diagonal inside a link has every point of its voxel inside too
    deep = dict(robot, padding=robot["padding"] - np.sqrt(3) * params.voxel_size - 1e-6)
    in_gripper = ref.robot_classify(out["xyz"], deep, s.world_from_link) == 1
    assert np.all(np.isin(out["label"][in_gripper], [1, 2, 3]))


# ---------------------------------------------------------------------------- rigid motions

QUARTER_TURNS = [
    np.eye(3),
    np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
    np.diag([-1.0, -1.0, 1.0]),
    np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
]
binary_offsets = st.integers(-64, 64).map(lambda i: i / 64.0)  # exact: the moved box stays exact


@PROPERTY
@given(scenes(), st.integers(0, 3), st.tuples(binary_offsets, binary_offsets, binary_offsets))
def test_quarter_turns_and_translations_commute_with_fusion(rust_fuse, s, turns, offset):
    """The moved box is the exact image of the box and its grid the image of the grid (box sides
    are whole voxels), so fusion commutes up to float rounding at voxel faces."""
    w = np.eye(4)
    w[:3, :3] = QUARTER_TURNS[turns]
    w[:3, 3] = offset
    moved = transform_scene(s, w)
    a = rust_fuse(s, default_params(s, max_points=NO_SAMPLING))
    b = rust_fuse(moved, default_params(moved, max_points=NO_SAMPLING))
    a_moved = a["xyz"].astype(np.float64) @ w[:3, :3].T + w[:3, 3]
    n = len(a_moved)
    assert abs(len(b["xyz"]) - n) <= max(3, 0.005 * n)
    d_ab, d_ba = nearest_distances(a_moved, b["xyz"]), nearest_distances(b["xyz"], a_moved)
    assert np.mean(d_ab < 1e-5) >= 0.99 and np.mean(d_ba < 1e-5) >= 0.99
    bound = 2 * np.sqrt(3) * 0.01  # a point's two voxel means are each within a voxel diagonal of it
    assert d_ab.max() <= bound and d_ba.max() <= bound
    ha, hb = np.bincount(a["label"], minlength=4), np.bincount(b["label"], minlength=4)
    assert np.abs(ha - hb).max() <= max(3, 0.01 * n)


@PROPERTY
@given(scenes(), st.floats(-np.pi, np.pi), st.tuples(*[st.floats(-1.0, 1.0)] * 2), st.floats(-0.5, 0.5))
def test_any_yaw_and_translation_commute_up_to_voxel_quantisation(rust_fuse, s, yaw, shift, lift):
    """Other yaws rotate the voxel grid, and the moved scene needs a larger (axis-aligned) box:
    compare the clouds away from the box faces, up to voxel quantisation (Chamfer <= 1 voxel)."""
    c, sn = np.cos(yaw), np.sin(yaw)
    w = np.eye(4)
    w[:3, :3] = [[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]
    w[:3, 3] = (shift[0], shift[1], lift)
    moved = transform_scene(s, w)
    voxel = 0.01
    a = rust_fuse(s, default_params(s, max_points=NO_SAMPLING))["xyz"].astype(np.float64)
    b_world2 = rust_fuse(moved, default_params(moved, max_points=NO_SAMPLING))["xyz"].astype(np.float64)
    b = (b_world2 - w[:3, 3]) @ w[:3, :3]  # back into the original world frame
    lo, hi = np.array(s.workspace_min) + 2 * voxel, np.array(s.workspace_max) - 2 * voxel
    lo[2] = max(lo[2], s.table_height + 2 * voxel)
    a_in = a[np.all((a >= lo) & (a <= hi), axis=1)]
    b_in = b[np.all((b >= lo) & (b <= hi), axis=1)]
    assert abs(len(a_in) - len(b_in)) <= 0.15 * len(a_in) + 10  # rotated grids count voxels differently
    d_ab, d_ba = nearest_distances(a_in, b), nearest_distances(b_in, a)
    chamfer = 0.5 * (d_ab.mean() + d_ba.mean())
    assert chamfer <= voxel, chamfer
    assert d_ab.max() <= 2 * np.sqrt(3) * voxel and d_ba.max() <= 2 * np.sqrt(3) * voxel


# ---------------------------------------------------------------------------- against the reference


@PROPERTY
@given(
    scenes(),
    st.sampled_from([0.01, 0.015, 0.02]),
    st.sampled_from([0.015, 0.02, 0.03]),
    st.integers(1, 8),
    st.floats(0.0, 0.8),
    st.sampled_from([300, 4096]),
    st.integers(0, 2**64 - 1),
)
def test_label_histograms_and_clouds_match_the_reference(
    rust_fuse, assert_clouds_equal, s, voxel, eps, min_points, keep_ratio, max_points, seed
):
    params = default_params(
        s, voxel_size=voxel, dbscan_eps=eps, dbscan_min_points=min_points, dbscan_keep_ratio=keep_ratio, max_points=max_points
    )
    got, want = rust_fuse(s, params, seed=seed), reference_fuse(s, params, seed=seed)
    np.testing.assert_array_equal(np.bincount(got["label"], minlength=4), np.bincount(want["label"], minlength=4))
    assert_clouds_equal(got, want)


# ---------------------------------------------------------------------------- malformed inputs

VIEW_ARGS = ("depth", "intrinsics", "world_from_camera", "labels", "rgb", "depth_scale", "world_from_link")
DTYPES = [np.uint8, np.uint16, np.int32, np.int64, np.float32, np.float64, np.bool_]


@st.composite
def junk_arrays(draw):
    dtype = draw(st.sampled_from(DTYPES))
    shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=4)))
    values = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).normal(0, 100, shape)
    if np.issubdtype(dtype, np.floating) and values.size and draw(st.booleans()):
        values.flat[0] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    with np.errstate(invalid="ignore"):
        return values.astype(dtype) if dtype is not np.bool_ else values > 0


def small_views(k=2, h=4, w=5) -> dict:
    return dict(
        depth=np.full((k, h, w), 700, np.uint16),
        intrinsics=np.array([[5.0, 5.0, 2.0, 1.5]] * k),
        world_from_camera=np.stack([np.eye(4)] * k),
        labels=np.zeros((k, h, w), np.uint8),
        rgb=np.zeros((k, h, w, 3), np.uint8),
        depth_scale=np.full(k, 0.001),
        world_from_link=np.stack([np.eye(4)] * 2),
    )


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(VIEW_ARGS), junk_arrays()), min_size=1, max_size=2))
def test_junk_inputs_raise_named_errors_or_fuse(core, corruptions):
    robot = core.RobotModel(
        kind=np.array([0, 1], np.uint8),
        link_from_shape=np.stack([np.eye(4)] * 2),
        size=np.array([[0.05, 0.1, 0.0], [0.02, 0.03, 0.04]]),
        gripper=np.array([False, True]),
        padding=np.full(2, 0.01),
        scale=np.ones(2),
    )
    fuser = core.Fuser((-1.0, -1.0, 0.0), (1.0, 1.0, 2.0), 0.1, robot=robot)
    inputs = small_views()
    inputs.update(dict(corruptions))
    try:
        out = fuser.fuse(**inputs)
    except (ValueError, TypeError) as err:
        # a K or H/W mismatch may be reported on either side of the mismatch
        assert any(name in str(err) for name in VIEW_ARGS), err
        return
    assert out["xyz"].dtype == np.float32 and out["xyz"].ndim == 2


finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-2.0, 2.0)


@settings(max_examples=100, deadline=None)
@given(
    st.tuples(finite_or_not, finite_or_not, finite_or_not),
    st.tuples(finite_or_not, finite_or_not, finite_or_not),
    finite_or_not,
    finite_or_not,
    finite_or_not,
    st.integers(0, 20),
    finite_or_not,
)
def test_random_fuser_parameters_are_accepted_or_named(core, lo, hi, table, voxel, eps, min_points, keep):
    names = ("workspace", "table_height", "voxel_size", "dbscan_eps", "dbscan_min_points", "dbscan_keep_ratio")
    try:
        fuser = core.Fuser(lo, hi, table, voxel_size=voxel, dbscan_eps=eps, dbscan_min_points=min_points, dbscan_keep_ratio=keep)
    except (ValueError, TypeError) as err:
        assert any(n in str(err) for n in names), err
        return
    # accepted parameters must give a valid (maybe empty) cloud
    inputs = small_views()
    inputs.pop("world_from_link")
    out = fuser.fuse(**inputs)
    assert out["xyz"].shape[1] == 3 and len(out["label"]) == len(out["xyz"])
