"""Each fusion step of the Rust core against the numpy reference (docs/fusion.md, steps 1-8).

Exact equality where the semantics are exact (indices, labels, colours, counts, float64
back-projection cast once to float32); 1e-6 m for means. The first tests check the reference
itself on hand-worked cases, so they run without the Rust core.
"""

from __future__ import annotations

import fusion_reference as ref
import numpy as np
import pytest
from fusion_cases import cached_scene
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

STEP = settings(max_examples=30, deadline=None)
# The robot tests call parry through contains_exact, which can be slow on odd poses: no shrinking
# (the half-turn tests below are the minimal reproducers).
ROBOT_STEP = settings(max_examples=30, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
U64 = st.integers(0, 2**64 - 1)


def rotation(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1)


@st.composite
def rigid_poses(draw, reach: float = 0.5):
    pose = np.eye(4)
    pose[:3, :3] = rotation(draw(quaternions))
    pose[:3, 3] = draw(st.lists(st.floats(-reach, reach), min_size=3, max_size=3))
    return pose


# ============================================================================ reference self-checks


def test_splitmix64_matches_published_vectors():
    rng = ref.SplitMix64(1234567)
    assert [rng.next_u64() for _ in range(5)] == [
        6457827717110365317,
        3203168211198807973,
        9817491932198370423,
        4593380528125082431,
        16408922859458223821,
    ]


def test_reference_sampling_is_a_sorted_subset():
    idx = ref.sample_indices(100, 10, 3)
    assert idx.dtype == np.uint32 and len(np.unique(idx)) == 10 and np.all(np.diff(idx.astype(int)) > 0)
    np.testing.assert_array_equal(ref.sample_indices(7, 10, 3), np.arange(7))


def test_reference_voxel_rounding_priority_and_order():
    xyz = np.array([[0.015, 0, 0], [0.001, 0, 0], [0.012, 0, 0], [0.002, 0, 0]], np.float32)
    rgb = np.array([[1, 0, 255], [2, 0, 0], [2, 0, 255], [3, 3, 0]], np.uint8)
    label = np.array([1, 3, 0, 2], np.uint8)
    out_xyz, out_rgb, out_label = ref.voxel_downsample(xyz, rgb, label, 0.01, (0.0, 0.0, 0.0))
    # voxel x=1 comes first (its first point is point 0); (1+2+1)//2 = 2, (255+255+1)//2 = 255
    np.testing.assert_allclose(out_xyz[:, 0], [0.0135, 0.0015], atol=1e-7)
    np.testing.assert_array_equal(out_rgb, [[2, 0, 255], [3, 2, 0]])
    np.testing.assert_array_equal(out_label, [1, 2])  # 2 > 3 > 1 > 0


def test_reference_dbscan_core_border_noise_and_ratio():
    # spacing 8 mm, eps 2 cm: a point's neighbours are the points at most 2 steps away (no ties)
    row_a = [[0.008 * i, 0.0, 0.0] for i in range(6)]  # counts 3 4 5 5 4 3: 4 core, 2 border
    noise = [[0.5, 0.0, 0.0]]
    row_b = [[0.008 * i, 1.0, 0.0] for i in range(4)]  # counts 3 4 4 3: 2 core, 2 border
    xyz = np.array(row_a + noise + row_b, np.float32)
    label = np.full(len(xyz), 2, np.uint8)
    strict = ref.dbscan_clean(xyz, label, eps=0.02, min_points=4, keep_ratio=0.4)  # keep >= 4.4
    assert strict.tolist() == [2] * 6 + [0] + [0] * 4
    loose = ref.dbscan_clean(xyz, label, eps=0.02, min_points=4, keep_ratio=0.3)  # keep >= 3.3
    assert loose.tolist() == [2] * 6 + [0] + [2] * 4
    other = np.where(np.arange(len(xyz)) == 6, np.uint8(1), label)  # label 1 is never touched
    assert ref.dbscan_clean(xyz, other, 0.02, 4, 0.4)[6] == 1


# ============================================================================ step 1 + 3: back-projection


@pytest.mark.parametrize("layout", ["d435x3", "gembench4"])
@pytest.mark.parametrize("variant", [dict(), dict(holes=0.1, noise_m=0.003)])
def test_backproject_is_bit_identical(core, layout, variant):
    s = cached_scene(layout, 0, **variant)
    args = (s.depth, s.intrinsics, s.world_from_camera, s.labels, s.rgb, s.depth_scale)
    got, want = core.backproject(*args), ref.backproject(*args)
    assert [a.dtype for a in got] == [np.float32, np.uint8, np.uint8]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


@st.composite
def random_views(draw):
    k, h, w = draw(st.integers(1, 3)), draw(st.integers(1, 12)), draw(st.integers(1, 12))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    depth = rng.integers(0, 4000, (k, h, w)).astype(np.uint16)
    depth[rng.random(depth.shape) < 0.2] = 0
    intrinsics = np.column_stack([rng.uniform(50, 700, k), rng.uniform(50, 700, k), rng.uniform(0, w, k), rng.uniform(0, h, k)])
    poses = np.array([draw(rigid_poses(2.0)) for _ in range(k)])
    labels = rng.choice(np.array([0, 2, 3], np.uint8), (k, h, w))
    rgb = rng.integers(0, 256, (k, h, w, 3)).astype(np.uint8)
    scale = rng.uniform(1e-4, 2e-3, k)
    return depth, intrinsics, poses, labels, rgb, scale


@STEP
@given(random_views())
def test_backproject_random_views_bit_identical(core, views):
    got, want = core.backproject(*views), ref.backproject(*views)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)


def test_backproject_float_depth_skips_zero_and_non_finite(core):
    depth = np.array([[[0.5, 0.0, np.nan], [np.inf, -np.inf, 1.25]]], np.float32)
    intr = np.array([[100.0, 110.0, 1.0, 0.5]])
    pose = np.eye(4)[None]
    xyz, rgb, label = core.backproject(depth, intr, pose)
    want = ref.backproject(depth, intr, pose)[0]
    assert len(want) == 2
    np.testing.assert_array_equal(xyz, want)
    assert rgb.shape == (2, 3) and not rgb.any() and label.shape == (2,) and not label.any()


def test_backproject_names_the_view_with_a_bad_label(core):
    s = cached_scene("gembench4")
    labels = s.labels.copy()
    labels[1, 10, 10] = 1
    with pytest.raises(ValueError, match=r"labels.*\b1\b|\b1\b.*labels"):
        core.backproject(s.depth, s.intrinsics, s.world_from_camera, labels, s.rgb, s.depth_scale)


# ============================================================================ step 2: crop


def test_crop_mask_on_a_scene_cloud(core):
    s = cached_scene("d435x3")
    xyz = ref.backproject(s.depth, s.intrinsics, s.world_from_camera, depth_scale=s.depth_scale)[0]
    got = core.crop_mask(xyz, s.workspace_min, s.workspace_max, s.table_height)
    assert got.dtype == np.bool_
    np.testing.assert_array_equal(got, ref.crop_mask(xyz, s.workspace_min, s.workspace_max, s.table_height))


def test_crop_mask_is_half_open_and_strictly_above_the_table(core):
    lo, hi, table = (-0.5, -0.25, 0.0), (0.5, 0.25, 0.75), 0.125
    pts = np.array(
        [
            [-0.5, -0.25, 0.5],  # on min faces: kept
            [0.5, 0.0, 0.5],  # on max x: dropped
            [0.0, 0.25, 0.5],  # on max y: dropped
            [0.0, 0.0, 0.75],  # on max z: dropped
            [0.0, 0.0, 0.125],  # on the table: dropped
            [0.0, 0.0, np.nextafter(np.float32(0.125), np.float32(1))],  # just above: kept
            [np.nan, 0.0, 0.5],  # NaN: never inside
        ],
        np.float32,
    )
    got = core.crop_mask(pts, lo, hi, table)
    assert got.tolist() == [True, False, False, False, False, True, False]
    np.testing.assert_array_equal(got, ref.crop_mask(pts, lo, hi, table))


# Values on a coarse grid make points land exactly on (float32 images of) the box faces.
grid_coords = st.integers(-8, 8).map(lambda i: i * 0.0625) | st.floats(-0.625, 0.625, width=32)


@STEP
@given(
    st.lists(st.tuples(grid_coords, grid_coords, grid_coords), min_size=1, max_size=60),
    st.tuples(grid_coords, grid_coords, grid_coords),
    st.floats(0.01, 0.5),
    grid_coords,
)
def test_crop_mask_random_matches_reference(core, pts, lo, extent, table):
    xyz = np.array(pts, np.float32)
    hi = tuple(c + extent for c in lo)
    np.testing.assert_array_equal(core.crop_mask(xyz, lo, hi, table), ref.crop_mask(xyz, lo, hi, table))


# ============================================================================ step 4: robot self-filter


@st.composite
def robot_models(draw):
    n = draw(st.integers(1, 5))
    kind = np.array(draw(st.lists(st.sampled_from([0, 1]), min_size=n, max_size=n)), np.uint8)
    size = np.array(draw(st.lists(st.tuples(*[st.floats(0.005, 0.1)] * 3), min_size=n, max_size=n)))
    size[kind == 0, 2] = 0.0
    robot = dict(
        kind=kind,
        link_from_shape=np.array([draw(rigid_poses(0.1)) for _ in range(n)]),
        size=size,
        gripper=np.array(draw(st.lists(st.booleans(), min_size=n, max_size=n))),
        padding=np.array(draw(st.lists(st.floats(0.0, 0.02), min_size=n, max_size=n))),
        scale=np.array(draw(st.lists(st.floats(0.5, 1.5), min_size=n, max_size=n))),
    )
    world_from_link = np.array([draw(rigid_poses(0.15)) for _ in range(n)])
    return robot, world_from_link


def points_around(boxes, n_per_link, seed, margin=0.01):
    """Uniform points in each link's AABB grown by `margin`: many inside, many just outside."""
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(lo - margin, hi + margin, (n_per_link, 3)) for lo, hi in boxes]).astype(np.float32)


@ROBOT_STEP
@given(robot_models(), st.integers(0, 2**32 - 1))
def test_robot_classify_matches_reference(core, model, seed):
    robot, world_from_link = model
    rust = core.RobotModel(**robot)
    assert rust.num_links == len(robot["kind"])
    xyz = points_around(ref.world_aabbs(robot, world_from_link), 800, seed)
    got = rust.classify(xyz, world_from_link)
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got, ref.robot_classify(xyz, robot, world_from_link))


@ROBOT_STEP
@given(robot_models(), st.integers(0, 2**32 - 1))
def test_robot_contains_exact_matches_reference(core, model, seed):
    robot, world_from_link = model
    xyz = points_around(ref.world_aabbs(robot, world_from_link), 200, seed)
    got = core.RobotModel(**robot).contains_exact(xyz, world_from_link)
    np.testing.assert_array_equal(got, ref.robot_classify(xyz, robot, world_from_link))


def assert_aabbs_match(got, want):
    assert got.shape == want.shape
    # parry may loosen an AABB slightly; it must never cut into the shape (it culls points)
    assert np.all(got[:, 0] <= want[:, 0] + 1e-12) and np.all(got[:, 1] >= want[:, 1] - 1e-12)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


@ROBOT_STEP
@given(robot_models())
def test_robot_world_aabbs_match_reference(core, model):
    robot, world_from_link = model
    assert_aabbs_match(core.RobotModel(**robot).world_aabbs(world_from_link), ref.world_aabbs(robot, world_from_link))


def half_turn(axis) -> np.ndarray:
    """Rotation by exactly 180 degrees about `axis`: 2 n n^T - I (a symmetric matrix, trace -1)."""
    n = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    pose = np.eye(4)
    pose[:3, :3] = 2.0 * np.outer(n, n) - np.eye(3)
    return pose


HALF_TURN_AXES = {"y": (0.0, 1.0, 0.0), "tilted": (0.0, np.sin(np.radians(20)), np.cos(np.radians(20)))}


@pytest.mark.parametrize("axis", HALF_TURN_AXES)
@pytest.mark.parametrize("where", ["link_from_shape", "world_from_link"])
def test_half_turn_poses_are_handled_exactly(core, where, axis):
    """Half turns are valid rigid poses (a tool flipped over, a link after a quarter-turn yaw)."""
    pose = half_turn(HALF_TURN_AXES[axis])
    robot = dict(
        kind=np.array([0], np.uint8),
        link_from_shape=(pose if where == "link_from_shape" else np.eye(4))[None],
        size=np.array([[0.05, 0.3, 0.0]]),
        gripper=np.array([False]),
        padding=np.array([0.0]),
        scale=np.array([1.0]),
    )
    world_from_link = (pose if where == "world_from_link" else np.eye(4))[None]
    rust = core.RobotModel(**robot)
    xyz = points_around(ref.world_aabbs(robot, world_from_link), 20_000, 1)
    want = ref.robot_classify(xyz, robot, world_from_link)
    assert (want == 2).sum() > 1000
    np.testing.assert_array_equal(rust.classify(xyz, world_from_link), want)
    np.testing.assert_array_equal(rust.contains_exact(xyz[:1000], world_from_link), want[:1000])
    assert_aabbs_match(rust.world_aabbs(world_from_link), ref.world_aabbs(robot, world_from_link))


def test_scene_robot_classification_matches_reference(core):
    s = cached_scene("d435x3")
    xyz = ref.backproject(s.depth, s.intrinsics, s.world_from_camera, depth_scale=s.depth_scale)[0]
    rust = core.RobotModel(**s.robot_arrays())
    want = ref.robot_classify(xyz, s.robot_arrays(), s.world_from_link)
    assert (want == 2).sum() > 10000 and (want == 1).sum() > 500
    np.testing.assert_array_equal(rust.classify(xyz, s.world_from_link), want)


def test_arm_wins_over_gripper(core):
    robot = dict(
        kind=np.array([1, 0], np.uint8),
        link_from_shape=np.stack([np.eye(4)] * 2),
        size=np.array([[0.05, 0.05, 0.05], [0.03, 0.1, 0.0]]),
        gripper=np.array([True, False]),
        padding=np.array([0.0, 0.01]),
        scale=np.array([1.0, 1.0]),
    )
    poses = np.stack([np.eye(4)] * 2)
    xyz = np.array([[0.0, 0.0, 0.0], [0.045, 0.045, 0.0], [0.0, 0.0, 0.135], [0.0, 0.0, 0.145]], np.float32)
    want = [2, 1, 2, 0]  # both, gripper box only, in the capsule cap (top at 0.1 + 0.04), above it
    assert ref.robot_classify(xyz, robot, poses).tolist() == want
    assert core.RobotModel(**robot).classify(xyz, poses).tolist() == want


# ============================================================================ step 5: voxels


@st.composite
def voxel_inputs(draw):
    n = draw(st.integers(0, 300))
    voxel = draw(st.sampled_from([0.005, 0.01, 0.02, 0.05]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    origin = tuple(draw(st.sampled_from([0.0, -0.3, 0.1234])) for _ in range(3))
    xyz = rng.uniform(-0.1, 0.1, (n, 3))
    on_grid = rng.random(n) < 0.3  # points on voxel faces probe the float64 key evaluation
    xyz[on_grid] = np.asarray(origin) + voxel * rng.integers(-10, 10, (on_grid.sum(), 3))
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    label = rng.choice(np.array([0, 1, 2, 3], np.uint8), n)
    return xyz.astype(np.float32), rgb, label, voxel, origin


@STEP
@given(voxel_inputs())
def test_voxel_downsample_matches_reference(core, inputs):
    got = core.voxel_downsample(*inputs)
    want = ref.voxel_downsample(*inputs)
    assert [a.dtype for a in got] == [np.float32, np.uint8, np.uint8]
    assert got[0].shape == want[0].shape
    np.testing.assert_array_equal(got[2], want[2])
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-6)


def test_voxel_downsample_on_a_scene_cloud(core):
    s = cached_scene("gembench4")
    xyz, rgb, label = ref.backproject(s.depth, s.intrinsics, s.world_from_camera, s.labels, s.rgb, s.depth_scale)
    keep = ref.crop_mask(xyz, s.workspace_min, s.workspace_max, s.table_height)
    args = (xyz[keep], rgb[keep], label[keep], 0.01, s.workspace_min)
    got, want = core.voxel_downsample(*args), ref.voxel_downsample(*args)
    assert len(want[0]) > 1000
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_array_equal(got[2], want[2])
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-6)


# ============================================================================ step 6: DBSCAN


@st.composite
def dbscan_inputs(draw):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    blobs = [rng.normal(rng.uniform(-0.2, 0.2, 3), rng.uniform(0.003, 0.03), (rng.integers(1, 60), 3)) for _ in range(rng.integers(1, 5))]
    noise = rng.uniform(-0.3, 0.3, (rng.integers(0, 20), 3))
    xyz = np.concatenate(blobs + [noise]).astype(np.float32)
    order = rng.permutation(len(xyz))
    label = rng.choice(np.array([0, 1, 2, 2, 3, 3], np.uint8), len(xyz))
    eps = draw(st.sampled_from([0.01, 0.02, 0.03]))
    return xyz[order], label, eps, draw(st.integers(1, 8)), draw(st.floats(0.0, 1.0))


@STEP
@given(dbscan_inputs())
def test_dbscan_clean_matches_reference(core, inputs):
    xyz, label, eps, min_points, keep_ratio = inputs
    got = core.dbscan_clean(xyz, label, eps, min_points, keep_ratio)
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got, ref.dbscan_clean(xyz, label, eps, min_points, keep_ratio))


def test_dbscan_neighbours_at_exactly_eps_count(core):
    # binary fractions: distances are exactly eps, so "<= eps" decides
    xyz = np.array([[0.25 * i, 0.0, 0.0] for i in range(4)] + [[5.0, 0.0, 0.0]], np.float32)
    label = np.full(5, 3, np.uint8)
    want = ref.dbscan_clean(xyz, label, eps=0.25, min_points=3, keep_ratio=0.5)
    assert want.tolist() == [3, 3, 3, 3, 0]
    np.testing.assert_array_equal(core.dbscan_clean(xyz, label, 0.25, 3, 0.5), want)


def test_dbscan_border_point_joins_lowest_index_core_neighbour(core):
    # rows A (8 points) and B (4 points) 3 cm apart, all core; one border point midway, within
    # eps of A0 and B0 only. With 13 points and keep_ratio 0.5 only A's cluster survives, so the
    # border point survives exactly when its lowest-index core neighbour is in A.
    a = [[0.005 * i, 0.0, 0.0] for i in range(8)]
    b = [[0.005 * i, 0.03, 0.0] for i in range(4)]
    border = [[0.0, 0.015, 0.0]]
    for first, second, border_label in ((a, b, 2), (b, a, 0)):
        xyz = np.array(first + second + border, np.float32)
        label = np.full(len(xyz), 2, np.uint8)
        want = ref.dbscan_clean(xyz, label, eps=0.0151, min_points=4, keep_ratio=0.5)
        assert want[-1] == border_label and want.sum() == 2 * (8 + (border_label == 2))
        np.testing.assert_array_equal(core.dbscan_clean(xyz, label, 0.0151, 4, 0.5), want)


# ============================================================================ step 7: sampling


@STEP
@given(st.integers(0, 5000), st.integers(1, 6000), U64)
def test_sample_indices_matches_reference(core, n, max_points, seed):
    got = core.sample_indices(n, max_points, seed)
    assert got.dtype == np.uint32
    np.testing.assert_array_equal(got, ref.sample_indices(n, max_points, seed))


# ============================================================================ step 8: features


@STEP
@given(st.integers(0, 200), st.floats(-1.0, 1.0), st.integers(0, 2**32 - 1))
def test_policy_features_match_reference(core, n, table_height, seed):
    xyz = np.random.default_rng(seed).uniform(-1, 1, (n, 3)).astype(np.float32)
    features, centroid = core.policy_features(xyz, table_height)
    want_features, want_centroid = ref.policy_features(xyz, table_height)
    assert features.dtype == np.float32 and features.shape == (n, 4) and centroid.shape == (3,)
    np.testing.assert_allclose(centroid, want_centroid, rtol=0, atol=1e-6)
    np.testing.assert_allclose(features, want_features, rtol=0, atol=1e-6)
