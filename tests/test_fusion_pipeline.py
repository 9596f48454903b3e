"""The whole pipeline, `_core.Fuser.fuse`, against the numpy reference on both camera layouts.

Counts, labels, colours and sampled points are exact; means within 1e-5 m.
"""

from __future__ import annotations

import dataclasses

import fusion_reference as ref
import numpy as np
import pytest
from fusion_cases import cached_scene, default_params, reference_fuse

LAYOUTS = ["d435x3", "gembench4"]
NO_SAMPLING = 10**6


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("max_points", [4096, 700])
def test_fuse_matches_reference(rust_fuse, assert_clouds_equal, layout, max_points):
    s = cached_scene(layout)
    params = default_params(s, max_points=max_points)
    want = reference_fuse(s, params, seed=11)
    if max_points == 700:
        assert want["num_voxels"] > 700  # sampling really happens
    assert_clouds_equal(rust_fuse(s, params, seed=11), want)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_fuse_matches_reference_with_noise_holes_and_mask_errors(rust_fuse, assert_clouds_equal, layout):
    s = cached_scene(layout, 2, holes=0.15, noise_m=0.004, mask_errors=True)
    params = default_params(s, dbscan_min_points=6, dbscan_keep_ratio=0.4)
    want = reference_fuse(s, params)
    undenoised = ref.fuse_scene(s, dataclasses.replace(params, dbscan_min_points=1, dbscan_keep_ratio=0.0))
    assert np.sum(want["label"] >= 2) < np.sum(undenoised["label"] >= 2)  # DBSCAN had work to do
    assert_clouds_equal(rust_fuse(s, params), want)


def test_fuse_without_robot_matches_reference(rust_fuse, assert_clouds_equal):
    s = cached_scene("gembench4")
    params = default_params(s)
    want = reference_fuse(s, params, with_robot=False)
    assert not np.any(want["label"] == 1)
    assert_clouds_equal(rust_fuse(s, params, with_robot=False), want)


def test_fuse_output_contract(rust_fuse):
    s = cached_scene("gembench4")
    out = rust_fuse(s, default_params(s))
    n = len(out["xyz"])
    assert n > 0
    for key, dtype, shape in [
        ("xyz", np.float32, (n, 3)),
        ("rgb", np.uint8, (n, 3)),
        ("label", np.uint8, (n,)),
        ("features", np.float32, (n, 4)),
        ("centroid", np.float32, (3,)),
    ]:
        assert out[key].dtype == dtype and out[key].shape == shape, key
    assert set(np.unique(out["label"])) <= {0, 1, 2, 3}
    assert out["num_points"] >= out["num_voxels"] >= n
    assert set(out["timings_ms"]) == {"backproject", "voxel", "dbscan", "sample", "total"}
    assert all(t >= 0.0 for t in out["timings_ms"].values())
    np.testing.assert_allclose(out["features"][:, :3] + out["centroid"], out["xyz"], atol=1e-6)
    np.testing.assert_allclose(out["features"][:, 3], out["xyz"][:, 2] - s.table_height, atol=1e-6)


def _assert_identical(a: dict, b: dict) -> None:
    for key in ("xyz", "rgb", "label", "features", "centroid"):
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert (a["num_points"], a["num_voxels"]) == (b["num_points"], b["num_voxels"])


def test_fuse_is_deterministic_for_a_seed(core, rust_fuse):
    s = cached_scene("d435x3")
    params = default_params(s, max_points=500)
    fuser = core.Fuser(**params.fuser_kwargs(), num_threads=1, robot=core.RobotModel(**s.robot_arrays()))
    first = fuser.fuse(**s.fuse_inputs(), seed=3)
    _assert_identical(first, fuser.fuse(**s.fuse_inputs(), seed=3))  # same Fuser, reused buffers
    _assert_identical(first, rust_fuse(s, params, seed=3))  # a fresh Fuser


def test_seed_changes_the_sample_only_when_sampling(rust_fuse):
    s = cached_scene("gembench4")
    sampled = default_params(s, max_points=500)
    a, b = rust_fuse(s, sampled, seed=1), rust_fuse(s, sampled, seed=2)
    assert len(a["xyz"]) == len(b["xyz"]) == 500
    assert not np.array_equal(a["xyz"], b["xyz"])
    full = default_params(s, max_points=NO_SAMPLING)
    _assert_identical(rust_fuse(s, full, seed=1), rust_fuse(s, full, seed=2))


def test_fuser_reused_across_scenes_matches_fresh_fusers(core, rust_fuse):
    a, b = cached_scene("gembench4", 0), cached_scene("gembench4", 5, holes=0.3)
    params = default_params(a)
    fuser = core.Fuser(**params.fuser_kwargs(), num_threads=2, robot=core.RobotModel(**a.robot_arrays()))
    results = [fuser.fuse(**sc.fuse_inputs(), seed=0) for sc in (a, b, a)]
    _assert_identical(results[0], rust_fuse(a, params))
    _assert_identical(results[1], rust_fuse(b, params))
    _assert_identical(results[2], results[0])


@pytest.mark.parametrize("layout", LAYOUTS)
def test_one_and_two_threads_give_identical_results(rust_fuse, layout):
    s = cached_scene(layout, 1)
    params = default_params(s, max_points=2000)
    _assert_identical(rust_fuse(s, params, seed=4, threads=1), rust_fuse(s, params, seed=4, threads=2))


def test_empty_box_gives_an_empty_cloud(core, rust_fuse):
    s = cached_scene("gembench4")
    params = default_params(s, workspace_min=(5.0, 5.0, 5.0), workspace_max=(6.0, 6.0, 6.0))
    out = rust_fuse(s, params)
    assert out["xyz"].shape == (0, 3) and out["xyz"].dtype == np.float32
    assert out["rgb"].shape == (0, 3) and out["rgb"].dtype == np.uint8
    assert out["label"].shape == (0,) and out["label"].dtype == np.uint8
    assert out["features"].shape == (0, 4) and out["features"].dtype == np.float32
    assert out["centroid"].dtype == np.float32 and np.array_equal(out["centroid"], np.zeros(3))
    assert out["num_points"] == 0 and out["num_voxels"] == 0


def test_labels_and_rgb_are_optional(rust_fuse, assert_clouds_equal):
    s = cached_scene("gembench4")
    params = default_params(s)
    got = rust_fuse(s, params, labels=None, rgb=None)
    assert not np.any(got["rgb"]) and set(np.unique(got["label"])) <= {0, 1}
    inputs = dict(s.fuse_inputs(), labels=None, rgb=None)
    assert_clouds_equal(got, ref.fuse(**inputs, params=params, robot=s.robot_arrays()))


def test_float32_depth_is_the_same_cloud_exactly(rust_fuse):
    # depth_scale 2**-10: d * scale is exact in float32 and float64, so both inputs mean the same metres
    s = cached_scene("d435x3")
    scale = np.full(s.num_views, 2.0**-10)
    metres = s.depth.astype(np.float32) * np.float32(2.0**-10)
    metres[(s.depth == 0) & (np.arange(s.depth.shape[2]) % 2 == 0)] = np.nan  # NaN = no reading, too
    params = default_params(s, max_points=1500)
    a = rust_fuse(s, params, seed=9, depth_scale=scale)
    b = rust_fuse(s, params, seed=9, depth=metres, depth_scale=None)
    _assert_identical(a, b)


def test_float32_depth_matches_uint16_times_scale(rust_fuse):
    # with 0.001 the float32 metres differ from d * 0.001 (float64) by < 1e-7 relative: a few
    # points change voxel, nothing else
    s = cached_scene("gembench4")
    params = default_params(s, max_points=NO_SAMPLING)
    a = rust_fuse(s, params)
    b = rust_fuse(s, params, depth=(s.depth * 0.001).astype(np.float32), depth_scale=None)
    assert abs(a["num_points"] - b["num_points"]) <= 5
    assert abs(a["num_voxels"] - b["num_voxels"]) <= 5
    d = np.linalg.norm(a["xyz"][:, None, :] - b["xyz"][None, :, :], axis=2).min(axis=1)
    assert np.quantile(d, 0.99) < 1e-6 and d.max() < 0.01


@pytest.mark.parametrize("layout", LAYOUTS)
def test_portable_pass_gives_the_same_bits_as_the_widest(core, rust_fuse, assert_clouds_equal, layout):
    """The pixel pass runs compiled for AVX-512F / AVX2 where the CPU has them; the baseline build
    must give the same bits (and so must every thread count), and both must match the reference."""
    s = cached_scene(layout, 3, holes=0.1, noise_m=0.002)
    params = default_params(s)
    widest = core.fusion_isa()
    fast = rust_fuse(s, params, seed=5, threads=2)
    core.set_portable_fusion(True)
    try:
        assert core.fusion_isa() == "portable"
        portable = rust_fuse(s, params, seed=5)
    finally:
        core.set_portable_fusion(False)
    assert core.fusion_isa() == widest
    for key in ("xyz", "rgb", "label", "features", "centroid"):
        np.testing.assert_array_equal(fast[key], portable[key], err_msg=f"{key} ({widest} vs portable)")
    assert (fast["num_points"], fast["num_voxels"]) == (portable["num_points"], portable["num_voxels"])
    assert_clouds_equal(portable, reference_fuse(s, params, seed=5))
