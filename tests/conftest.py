"""Shared fixtures for the fusion tests: cached scenes, the Rust core, runners."""

from __future__ import annotations

import pathlib
import sys

import numpy as np
import pytest

_HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE))  # fusion_reference
# Appended, not prepended: an installed gondola_rt (with the built _core) must win over the tree.
sys.path.append(str(_HERE.parent))

import fusion_reference as ref  # noqa: E402
from fusion_cases import cached_scene, default_params, reference_fuse  # noqa: E402


@pytest.fixture(scope="session")
def core():
    """The Rust extension (built by `pip install -e .`; a missing build is an error, not a skip)."""
    import gondola_rt._core as core

    return core


def _int4_kernel_paths() -> list[str]:
    """The int4 kernel paths this CPU can run: the portable one everywhere, AVX-512 VNNI where present."""
    import gondola_rt._core as core

    core.set_portable_kernels(False)
    return (["avx512-vnni"] if core.q4_fast_path() else []) + ["portable"]


@pytest.fixture(params=_int4_kernel_paths())
def int4_kernel_path(request):
    """Runs the test once per int4 kernel path of this CPU, the portable one always (so a machine
    with AVX-512 VNNI also tests what every other machine runs)."""
    import gondola_rt._core as core

    core.set_portable_kernels(request.param == "portable")
    try:
        yield request.param
    finally:
        core.set_portable_kernels(False)


@pytest.fixture(scope="session")
def scene():
    return cached_scene


@pytest.fixture(scope="session")
def ref_fuse():
    return reference_fuse


@pytest.fixture(scope="session")
def params_for():
    return default_params


@pytest.fixture(scope="session")
def rust_fuse(core):
    """rust_fuse(scene, params, seed=0, threads=1, with_robot=True, **input_overrides) -> dict."""

    def run(scene, params: ref.FuseParams, seed: int = 0, threads: int = 1, with_robot: bool = True, **inputs):
        robot = core.RobotModel(**scene.robot_arrays()) if with_robot else None
        fuser = core.Fuser(**params.fuser_kwargs(), num_threads=threads, robot=robot)
        args = scene.fuse_inputs()
        if not with_robot:
            args["world_from_link"] = None
        args.update(inputs)
        return fuser.fuse(**args, seed=seed)

    return run


@pytest.fixture(scope="session")
def assert_clouds_equal():
    return _assert_clouds_equal


def _assert_clouds_equal(got: dict, want: dict, atol: float = 1e-5) -> None:
    """Exact for counts, labels and colours; `atol` metres for the float outputs (means)."""
    assert got["num_points"] == want["num_points"]
    assert got["num_voxels"] == want["num_voxels"]
    assert got["xyz"].shape == want["xyz"].shape, (got["xyz"].shape, want["xyz"].shape)
    np.testing.assert_array_equal(got["label"], want["label"])
    np.testing.assert_array_equal(got["rgb"], want["rgb"])
    np.testing.assert_allclose(got["xyz"], want["xyz"], rtol=0, atol=atol)
    np.testing.assert_allclose(got["features"], want["features"], rtol=0, atol=atol)
    np.testing.assert_allclose(got["centroid"], want["centroid"], rtol=0, atol=atol)
