"""Image preprocessing for the planner's two image branches, and torch's bilinear resize in numpy.

- vision (InternViT): each view resized to I×I with PIL bicubic (what torchvision's
  `T.Resize((I, I), BICUBIC)` does to a PIL image), then /255 and the ImageNet mean/std.
- SAM2: each view resized to J×J with PIL's default filter for RGB (bicubic; Sa2VA's
  `DirectResize`), then /255, minus mean, over std with the manifest's (bfloat16-rounded) values.
- bilinear resizes with half-pixel centres (torch's `F.interpolate(mode="bilinear",
  align_corners=False)`): `resize_bilinear` on an array, `bilinear_matrix` as one axis's weight
  matrix (the mask post-processing in `masks.py` composes two of them per axis).

All outputs are float32 NCHW; the arithmetic is float32 in the same order as torch's.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from gondola_rt.errors import PlannerError


def check_rgb(rgb: object, *, num_views: int | None = None, name: str = "observation rgb") -> NDArray[np.uint8]:
    """`rgb` as a (K,H,W,3) uint8 array with K >= 1 (and K == num_views when given); ValueError otherwise.
    Non-contiguous views are fine (they are copied where needed)."""
    if not isinstance(rgb, np.ndarray):
        raise PlannerError(f"{name} must be a numpy array (K,H,W,3) uint8, got {type(rgb).__name__}")
    want = f"(K,H,W,3) uint8 with K >= 1{f' and K = {num_views}' if num_views is not None else ''}"
    if rgb.dtype != np.uint8:
        raise PlannerError(f"{name} has dtype {rgb.dtype}, expected {want}")
    if rgb.ndim != 4 or rgb.shape[3] != 3:
        raise PlannerError(f"{name} has shape {rgb.shape}, expected {want}")
    if rgb.shape[0] < 1 or rgb.shape[1] < 1 or rgb.shape[2] < 1:
        raise PlannerError(f"{name} has shape {rgb.shape} (no pixels or no views), expected {want}")
    if num_views is not None and rgb.shape[0] != num_views:
        raise PlannerError(f"{name} has {rgb.shape[0]} views (shape {rgb.shape}), expected {want}")
    return rgb


def check_observation(obs: object) -> NDArray[np.uint8]:
    """The observation's rgb, checked against its own view count (camera names, depth)."""
    rgb = getattr(obs, "rgb", None)
    names = tuple(getattr(obs, "camera_names", ()) or ())
    depth = getattr(obs, "depth", None)
    k = len(names) if names else None
    if k is None and isinstance(depth, np.ndarray) and depth.ndim == 3:
        k = int(depth.shape[0])
    rgb = check_rgb(rgb, num_views=k, name="observation rgb")
    if isinstance(depth, np.ndarray) and depth.ndim >= 3 and tuple(depth.shape[:3]) != tuple(rgb.shape[:3]):
        raise PlannerError(f"observation depth has shape {depth.shape}, expected (K,H,W) = {rgb.shape[:3]} like rgb")
    return rgb


def _resize_views(rgb: NDArray[np.uint8], size: int) -> NDArray[np.uint8]:
    out = np.empty((rgb.shape[0], size, size, 3), np.uint8)
    for k in range(rgb.shape[0]):  # one PIL call per view
        img = Image.fromarray(np.ascontiguousarray(rgb[k]))
        out[k] = np.asarray(img.resize((size, size), Image.Resampling.BICUBIC))
    return out


def _normalise(u8: NDArray[np.uint8], mean: Sequence[float], std: Sequence[float]) -> NDArray[np.float32]:
    x = u8.astype(np.float32) / np.float32(255.0)
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(0, 3, 1, 2))


def vision_pixels(rgb: NDArray[np.uint8], image_size: int, mean: Sequence[float], std: Sequence[float]) -> NDArray[np.float32]:
    """(K,H,W,3) uint8 -> (K,3,I,I) float32 for the `vision` graph."""
    check_rgb(rgb, name="vision input")
    return _normalise(_resize_views(rgb, image_size), mean, std)


def sam2_pixels(rgb: NDArray[np.uint8], image_size: int, mean: Sequence[float], std: Sequence[float]) -> NDArray[np.float32]:
    """(K,H,W,3) uint8 -> (K,3,J,J) float32 for the `sam2_encoder` graph."""
    check_rgb(rgb, name="sam2 input")
    return _normalise(_resize_views(rgb, image_size), mean, std)


def _bilinear_axis(n_in: int, n_out: int) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float32]]:
    """Source indices and weights of torch's align_corners=False bilinear along one axis."""
    scale = np.float64(np.float32(n_in / n_out))  # torch: a float32 scale ...
    # ... and scale*(i+0.5)-0.5 rounded once to float32 (a fused multiply-add); exact in float64
    src = ((np.arange(n_out, dtype=np.float64) + 0.5) * scale - 0.5).astype(np.float32)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.minimum(src.astype(np.intp), n_in - 1)  # src >= 0: truncation is floor
    i1 = np.minimum(i0 + 1, n_in - 1)
    lam = (src - i0.astype(np.float32)).astype(np.float32)
    return i0, i1, lam


def bilinear_matrix(n_in: int, n_out: int) -> NDArray[np.float64]:
    """(n_out, n_in) matrix R with R @ v = `resize_bilinear` of v along one axis: row i holds output
    i's two taps. The weights are torch's float32 ones, held in float64, where their products are exact."""
    if int(n_in) < 1 or int(n_out) < 1:
        raise PlannerError(f"bilinear_matrix: sizes must be positive, got n_in={n_in}, n_out={n_out}")
    i0, i1, lam = _bilinear_axis(int(n_in), int(n_out))
    m = np.zeros((int(n_out), int(n_in)), np.float64)
    rows = np.arange(int(n_out))
    np.add.at(m, (rows, i0), (np.float32(1) - lam).astype(np.float64))  # add.at: i0 == i1 at the edges
    np.add.at(m, (rows, i1), lam.astype(np.float64))
    return m


def resize_bilinear(x: NDArray[np.floating], size: tuple[int, int]) -> NDArray[np.float32]:
    """(..., h, w) -> (..., H, W) float32, torch `F.interpolate(mode='bilinear', align_corners=False)`."""
    x = np.asarray(x, dtype=np.float32)
    if x.ndim < 2:
        raise PlannerError(f"resize_bilinear needs (..., h, w), got shape {x.shape}")
    H, W = int(size[0]), int(size[1])
    if H < 1 or W < 1:
        raise PlannerError(f"resize_bilinear: output size must be positive, got {size}")
    y0, y1, ly = _bilinear_axis(x.shape[-2], H)
    x0, x1, lx = _bilinear_axis(x.shape[-1], W)
    # along W first, then H: torch's kernel order, so float32 rounding agrees too
    cols = x[..., x0] * (np.float32(1) - lx) + x[..., x1] * lx
    return cols[..., y0, :] * (np.float32(1) - ly)[:, None] + cols[..., y1, :] * ly[:, None]
