"""gondola_rt.planner.preprocess against torchvision / torch (tests may import torch; the runtime may not)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import torchvision.transforms as T
from PIL import Image

from gondola_rt.interfaces import Observation
from gondola_rt.planner.preprocess import check_observation, check_rgb, resize_bilinear, sam2_pixels, vision_pixels

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SAM2_MEAN = [0.484375, 0.455078125, 0.40625]
SAM2_STD = [0.228515625, 0.2236328125, 0.224609375]

torch.set_num_threads(1)


def _rgb(k=3, h=48, w=64, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (k, h, w, 3), dtype=np.uint8)


def _obs(rgb, names=None, depth=None):
    k, h, w = rgb.shape[:3] if rgb.ndim == 4 else (1, 1, 1)
    return Observation(rgb=rgb, depth=np.zeros((k, h, w), np.float32) if depth is None else depth,
                       intrinsics=np.zeros((k, 4)), world_from_camera=np.tile(np.eye(4), (k, 1, 1)),
                       world_from_link=np.zeros((0, 4, 4)), joints=np.zeros(6), gripper_width=0.0, timestamp=0.0,
                       camera_names=tuple(names) if names is not None else tuple(f"cam{i}" for i in range(k)))


# --- validation ------------------------------------------------------------------------------


def test_good_observation_passes():
    rgb = _rgb()
    assert check_observation(_obs(rgb)) is rgb


@pytest.mark.parametrize(
    "rgb, match",
    [
        (_rgb().astype(np.float32), r"observation rgb has dtype float32, expected \(K,H,W,3\) uint8"),
        (_rgb()[..., 0], r"observation rgb has shape \(3, 48, 64\), expected \(K,H,W,3\) uint8"),
        (np.zeros((3, 48, 64, 4), np.uint8), r"has shape \(3, 48, 64, 4\), expected \(K,H,W,3\)"),
        (np.zeros((0, 48, 64, 3), np.uint8), r"no pixels or no views"),
        ([[1, 2, 3]], r"observation rgb must be a numpy array"),
    ],
)
def test_bad_rgb_is_a_clear_error(rgb, match):
    with pytest.raises(ValueError, match=match):
        check_rgb(rgb)


def test_view_count_must_match_the_cameras():
    with pytest.raises(ValueError, match=r"observation rgb has 3 views .* expected \(K,H,W,3\) uint8 with K >= 1 and K = 4"):
        check_observation(_obs(_rgb(3), names=["a", "b", "c", "d"]))


def test_depth_must_match_rgb():
    rgb = _rgb(3)
    with pytest.raises(ValueError, match=r"observation depth has shape \(3, 10, 10\)"):
        check_observation(_obs(rgb, depth=np.zeros((3, 10, 10), np.float32)))


def test_non_contiguous_views_are_fine():
    big = _rgb(3, 96, 128)
    view = big[:, ::2, ::2]
    assert not view.flags.c_contiguous
    np.testing.assert_array_equal(vision_pixels(view, 16, IMAGENET_MEAN, IMAGENET_STD),
                                  vision_pixels(np.ascontiguousarray(view), 16, IMAGENET_MEAN, IMAGENET_STD))


# --- vision branch ---------------------------------------------------------------------------


def test_vision_pixels_shape_dtype_and_a_hand_computed_pixel():
    rgb = np.empty((2, 30, 40, 3), np.uint8)
    rgb[...] = (10, 128, 250)  # constant: bicubic keeps it exactly
    x = vision_pixels(rgb, 28, IMAGENET_MEAN, IMAGENET_STD)
    assert x.shape == (2, 3, 28, 28) and x.dtype == np.float32 and x.flags.c_contiguous
    for c, v in enumerate((10, 128, 250)):
        want = (np.float32(v) / np.float32(255) - np.float32(IMAGENET_MEAN[c])) / np.float32(IMAGENET_STD[c])
        assert x[1, c, 13, 7] == want
    assert abs(float(x[0, 0, 0, 0]) - (10 / 255 - 0.485) / 0.229) < 1e-6


def test_vision_pixels_match_torchvision():
    rgb = _rgb(3, 48, 64, seed=1)
    x = vision_pixels(rgb, 32, IMAGENET_MEAN, IMAGENET_STD)
    tf = T.Compose([T.Resize((32, 32), interpolation=T.InterpolationMode.BICUBIC), T.ToTensor(),
                    T.Normalize(IMAGENET_MEAN, IMAGENET_STD)])
    ref = torch.stack([tf(Image.fromarray(v)) for v in rgb]).numpy()
    assert np.max(np.abs(x - ref)) < 1e-6


# --- SAM2 branch -----------------------------------------------------------------------------


def test_sam2_constants_are_imagenet_in_bfloat16():
    assert torch.tensor(IMAGENET_MEAN, dtype=torch.bfloat16).float().tolist() == SAM2_MEAN
    assert torch.tensor(IMAGENET_STD, dtype=torch.bfloat16).float().tolist() == SAM2_STD


def test_sam2_pixels_match_sa2va_preprocessing():
    rgb = _rgb(2, 48, 64, seed=2)
    x = sam2_pixels(rgb, 64, SAM2_MEAN, SAM2_STD)
    assert x.shape == (2, 3, 64, 64) and x.dtype == np.float32
    refs = []
    for v in rgb:  # Sa2VA: DirectResize (PIL default filter), then preprocess_image with bf16 constants
        g = torch.from_numpy(np.array(Image.fromarray(v).resize((64, 64)))).permute(2, 0, 1).contiguous()
        g = g / 255.0
        g -= torch.tensor(IMAGENET_MEAN, dtype=torch.bfloat16)[:, None, None]
        g /= torch.tensor(IMAGENET_STD, dtype=torch.bfloat16)[:, None, None]
        refs.append(g)
    ref = torch.stack(refs).numpy()
    assert ref.dtype == np.float32
    assert np.max(np.abs(x - ref)) < 1e-6


# --- mask resize -----------------------------------------------------------------------------


@pytest.mark.parametrize("src, dst", [((16, 16), (48, 64)), ((256, 256), (480, 640)), ((256, 256), (256, 256)),
                                      ((64, 64), (30, 20)), ((7, 5), (1, 1)), ((1, 1), (3, 4)), ((16, 16), (17, 255))])
def test_bilinear_matches_torch(src, dst):
    x = np.random.default_rng(3).standard_normal((2, 3) + src).astype(np.float32) * 4
    got = resize_bilinear(x, dst)
    ref = F.interpolate(torch.from_numpy(x), size=dst, mode="bilinear", align_corners=False).numpy()
    assert got.shape == ref.shape and got.dtype == np.float32
    assert np.max(np.abs(got - ref)) < 1e-5


def test_bilinear_on_3d_batches_and_threshold():
    x = np.random.default_rng(4).standard_normal((6, 16, 16)).astype(np.float32)
    got = resize_bilinear(x, (48, 64)) > 0
    ref = F.interpolate(torch.from_numpy(x)[:, None], size=(48, 64), mode="bilinear", align_corners=False)[:, 0] > 0
    assert (got != ref.numpy()).mean() < 1e-3


def test_bilinear_bad_input():
    with pytest.raises(ValueError, match="needs"):
        resize_bilinear(np.zeros(4, np.float32), (2, 2))
    with pytest.raises(ValueError, match="positive"):
        resize_bilinear(np.zeros((4, 4), np.float32), (0, 2))
