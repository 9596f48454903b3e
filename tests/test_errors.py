"""gondola_rt.errors: one root, the ValueError/RuntimeError compatibility of each class, and the
Rust extension raising these classes (not exceptions of its own)."""

from __future__ import annotations

import numpy as np
import pytest

from gondola_rt import errors

CLASSES = [errors.FusionError, errors.BundleError, errors.PlannerError, errors.PolicyError,
           errors.SafetyError, errors.DriverError, errors.KernelError]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_class_is_a_gondola_error_and_a_builtin_one(cls):
    assert issubclass(cls, errors.GondolaError)
    assert issubclass(cls, RuntimeError if cls is errors.DriverError else ValueError)


def test_core_fusion_error_is_the_errors_class():
    from gondola_rt import _core

    assert _core.FusionError is errors.FusionError


def test_fusion_bad_input_raises_fusion_error_naming_the_array():
    from gondola_rt import _core

    depth = np.zeros((1, 4, 4), np.uint16)
    with pytest.raises(errors.FusionError, match=r"intrinsics: expected \(1,4\)") as info:
        _core.backproject(depth, np.zeros((2, 4)), np.tile(np.eye(4), (1, 1, 1)))
    assert isinstance(info.value, ValueError)
    with pytest.raises(errors.FusionError, match="dbscan_min_points"):
        _core.Fuser((0, 0, 0), (1, 1, 1), 0.0, dbscan_min_points=0)


def test_ptv3_bad_input_raises_policy_error():
    from gondola_rt import _core

    with pytest.raises(errors.PolicyError, match="at least one point"):
        _core.ptv3_indices(np.zeros((0, 3), np.float32), [0], [16])


def test_wrong_python_type_stays_a_type_error():
    from gondola_rt import _core

    with pytest.raises(TypeError, match="orders"):
        _core.ptv3_indices(np.zeros((4, 3), np.float32), "z", [16])
