"""gondola_rt.planner.masks in numpy: the composed per-axis matrices equal the two bilinear resizes
done in sequence (`resize_bilinear` to J×J, then to H×W), and differ from one resize straight to
H×W. The torch (Sa2VA) side of the same check is tests/export/test_sa2va_masks.py."""

from __future__ import annotations

import numpy as np
import pytest

from gondola_rt.planner.masks import composed_matrix, masks_from_logits, upsample_logits
from gondola_rt.planner.preprocess import bilinear_matrix, resize_bilinear

# J (SAM2 image size; the low-res logits are J/4): the released models' 1024, the tiny presets'
# 256 and 128, the synthetic bundle's 64. Camera sizes: non-square, square, the parity tests'.
SIZES = [(1024, (480, 640)), (1024, (256, 256)), (1024, (48, 64)), (256, (480, 640)), (256, (256, 256)),
         (128, (48, 64)), (128, (480, 640)), (64, (40, 56)), (64, (720, 1280))]
TOL = 1e-5  # max |composed - sequential| measured on these inputs: 3.8e-6 (float32 rounding)


def _logits(m: int, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal((6, m, m)) * 4).astype(np.float32)


def _two_step(x: np.ndarray, j: int, size: tuple[int, int]) -> np.ndarray:
    return resize_bilinear(resize_bilinear(x, (j, j)), size)


@pytest.mark.parametrize("n_in, n_out", [(16, 64), (64, 16), (256, 1024), (1024, 480), (7, 7), (1, 5), (5, 1)])
def test_bilinear_matrix_is_resize_bilinear_along_one_axis(n_in, n_out):
    x = np.random.default_rng(1).standard_normal((3, n_in)).astype(np.float32)
    r = bilinear_matrix(n_in, n_out)
    assert r.shape == (n_out, n_in)
    np.testing.assert_allclose(r.sum(axis=1), 1.0, atol=1e-7)  # bilinear weights: a partition of unity
    want = resize_bilinear(x[:, None, :], (1, n_out))[:, 0]
    np.testing.assert_allclose((x.astype(np.float64) @ r.T), want, atol=1e-6)


@pytest.mark.parametrize("j, size", SIZES)
def test_composed_matrices_equal_two_resizes_in_sequence(j, size):
    x = _logits(j // 4)
    got = upsample_logits(x, j, size)
    want = _two_step(x, j, size)
    assert got.shape == (6, *size) and got.dtype == np.float32
    assert float(np.abs(got - want).max()) < TOL
    sure = np.abs(want) > TOL  # a pixel closer to 0 than the rounding may fall either side
    np.testing.assert_array_equal(masks_from_logits(x, j, size)[sure], (want > 0)[sure])
    assert sure.mean() > 0.999  # the check covers nearly every pixel


@pytest.mark.parametrize("j, size", [(1024, (480, 640)), (1024, (256, 256)), (256, (48, 64)), (64, (40, 56))])
def test_one_resize_straight_to_the_camera_differs(j, size):
    x = _logits(j // 4)
    want = _two_step(x, j, size)
    sure = np.abs(want) > 1e-3
    old = resize_bilinear(x, size) > 0
    assert int((old != (want > 0))[sure].sum()) > 50  # thousands at 480×640; why the two steps are kept


def test_composed_matrix_is_the_product_cached_and_read_only():
    a = composed_matrix(256, 1024, 480)
    assert a.shape == (480, 256) and a.dtype == np.float32 and not a.flags.writeable
    assert composed_matrix(256, 1024, 480) is a
    np.testing.assert_allclose(a, bilinear_matrix(1024, 480) @ bilinear_matrix(256, 1024), atol=1e-7)
    assert int((a != 0).sum(axis=1).max()) <= 4  # two taps of two taps: the composition stays banded


def test_equal_sizes_are_the_identity():
    x = _logits(16)
    np.testing.assert_array_equal(upsample_logits(x, 16, (16, 16)), x)


def test_non_square_logits_and_batches():
    x = np.random.default_rng(2).standard_normal((2, 3, 12, 20)).astype(np.float32)
    got = upsample_logits(x, 64, (30, 50))
    assert got.shape == (2, 3, 30, 50)
    assert float(np.abs(got - _two_step(x, 64, (30, 50))).max()) < TOL


def test_bad_input_is_a_clear_error():
    with pytest.raises(ValueError, match=r"needs \(\.\.\., h, w\)"):
        upsample_logits(np.zeros(4, np.float32), 64, (2, 2))
    with pytest.raises(ValueError, match="camera size must be positive"):
        upsample_logits(np.zeros((4, 4), np.float32), 64, (0, 2))
    with pytest.raises(ValueError, match="positive integers.*n_mid"):
        upsample_logits(np.zeros((4, 4), np.float32), 0, (2, 2))
    with pytest.raises(ValueError, match="sizes must be positive"):
        bilinear_matrix(0, 3)
