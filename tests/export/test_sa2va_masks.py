"""The runtime's mask post-processing (gondola_rt.planner.masks) against Sa2VA's, computed as Sa2VA
computes it: the best low-res logits through torch `F.interpolate(bilinear, align_corners=False)`
to the SAM2 image size J×J (its video predictor's frame size), then to the camera size H×W, and
`sigmoid > 0.5`. The torch reference the parity tests use (export.gondola.reference.upsample_masks)
must be that too. One resize straight to H×W (what the runtime did before) is shown to differ.

Measured on these inputs (6 random 4·N(0,1) masks per size): 0 differing pixels in every case;
the only way a pixel can differ is a logit within ~1e-5 of 0 (float32 rounding of the composed
matrices, ≤ 3e-6 here) or in (0, ~9e-8), where float32 `sigmoid` rounds to exactly 0.5.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from export.gondola.reference import upsample_masks
from export.gondola.tiny import PRESETS
from gondola_rt.planner.masks import masks_from_logits
from gondola_rt.planner.preprocess import resize_bilinear

torch.set_num_threads(1)
TINY_J = sorted({PRESETS[p]["sam2"]["image_size"] for p in ("tiny-a", "tiny-b")})  # 128, 256
CAMERAS = [(480, 640), (256, 256), (48, 64), (720, 1280)]
CASES = [(j, hw) for j in [1024, *TINY_J] for hw in CAMERAS]
NEAR_ZERO = 1e-5


def _logits(m: int, seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).standard_normal((6, m, m)) * 4).astype(np.float32)


def _sa2va(x: np.ndarray, j: int, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(masks, logits at H×W) the way Sa2VA's video predictor and `predict_forward` make them."""
    t = torch.from_numpy(x)[:, None]
    video_res = F.interpolate(t, size=(j, j), mode="bilinear", align_corners=False)
    up = F.interpolate(video_res, size=size, mode="bilinear", align_corners=False)[:, 0]
    return (up.sigmoid() > 0.5).numpy(), up.numpy()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.logical_and(a, b).sum() / max(1, np.logical_or(a, b).sum()))


@pytest.mark.parametrize("j, size", CASES)
def test_runtime_masks_are_sa2va_masks(j, size):
    x = _logits(j // 4, seed=j + size[0])
    want, logit = _sa2va(x, j, size)
    got = masks_from_logits(x, j, size)
    assert got.shape == want.shape == (6, *size) and got.dtype == bool
    diff = got != want
    assert np.all(np.abs(logit[diff]) < NEAR_ZERO), logit[diff]  # only pixels on the 0 level set may differ
    assert int(diff.sum()) <= 2 and _iou(got, want) >= 0.999
    assert 0.2 < want.mean() < 0.8


@pytest.mark.parametrize("j, size", [(1024, (480, 640)), (256, (48, 64)), (128, (256, 256))])
def test_the_reference_the_parity_tests_use_is_sa2va(j, size):
    x = _logits(j // 4, seed=1)
    want, _ = _sa2va(x, j, size)
    np.testing.assert_array_equal(upsample_masks(torch.from_numpy(x), j, *size).numpy(), want)


@pytest.mark.parametrize("j, size", [(1024, (480, 640)), (1024, (720, 1280)), (256, (48, 64)), (128, (256, 256))])
def test_one_resize_straight_to_the_camera_is_not_sa2va(j, size):
    x = _logits(j // 4, seed=2)
    want, logit = _sa2va(x, j, size)
    old = resize_bilinear(x, size) > 0
    sure = np.abs(logit) > 1e-3
    assert int((old != want)[sure].sum()) > 50
    assert _iou(old, want) < 0.999
