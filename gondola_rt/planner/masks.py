"""SAM2's low-resolution mask logits -> camera-size boolean masks, the way Sa2VA post-processes them.

Sa2VA resizes the best low-resolution logits (m×m) bilinearly (half-pixel centres, no antialias)
to the SAM2 input size J×J (its video predictor's frame size), then bilinearly again to the
camera size H×W, and keeps `sigmoid > 0.5`, i.e. logit > 0. Two bilinear resizes are not one, so
both are reproduced. Each resize is linear and separable, so per axis the two compose into one
matrix, A_H = R(J→H)·R(m→J) (H×m) and A_W = R(J→W)·R(m→J) (W×m), and the masks are
A_H · X · A_Wᵀ > 0: two small matmuls per mask, no J×J float image per view and phrase.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PlannerError
from gondola_rt.planner.preprocess import bilinear_matrix


@lru_cache(maxsize=32)
def _composed(n_in: int, n_mid: int, n_out: int) -> NDArray[np.float32]:
    a = (bilinear_matrix(n_mid, n_out) @ bilinear_matrix(n_in, n_mid)).astype(np.float32)
    a.setflags(write=False)  # shared through the cache
    return a


def composed_matrix(n_in: int, n_mid: int, n_out: int) -> NDArray[np.float32]:
    """(n_out, n_in) float32 R(n_mid→n_out)·R(n_in→n_mid), composed in float64; cached, read-only."""
    sizes = {"n_in": n_in, "n_mid": n_mid, "n_out": n_out}
    bad = {k: v for k, v in sizes.items() if int(v) != v or int(v) < 1}
    if bad:
        raise PlannerError(f"composed_matrix: sizes must be positive integers, got {bad}")
    return _composed(int(n_in), int(n_mid), int(n_out))


def upsample_logits(logits: NDArray[np.floating], sam2_size: int, size: tuple[int, int]) -> NDArray[np.float32]:
    """(..., m, m') logits -> (..., H, W) float32: bilinear to sam2_size × sam2_size, then to `size`."""
    x = np.asarray(logits, dtype=np.float32)
    if x.ndim < 2:
        raise PlannerError(f"upsample_logits needs (..., h, w) logits, got shape {x.shape}")
    H, W = int(size[0]), int(size[1])
    if H < 1 or W < 1:
        raise PlannerError(f"upsample_logits: camera size must be positive, got {size}")
    h, w = x.shape[-2:]
    a_h = composed_matrix(h, sam2_size, H)
    a_wt = composed_matrix(w, sam2_size, W).T
    if H * w * (h + W) <= h * W * (w + H):  # the cheaper order (the result differs only by rounding)
        return (a_h @ x) @ a_wt
    return a_h @ (x @ a_wt)


def masks_from_logits(logits: NDArray[np.floating], sam2_size: int, size: tuple[int, int]) -> NDArray[np.bool_]:
    """(..., m, m') logits -> (..., H, W) bool: `upsample_logits` > 0 (Sa2VA's sigmoid > 0.5)."""
    return upsample_logits(logits, sam2_size, size) > 0
