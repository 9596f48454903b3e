"""COCO RLE: the numpy encoder against pycocotools (compressed strings and decoding both ways)."""

from __future__ import annotations

import numpy as np
import pytest
from pycocotools import mask as coco  # the dev extra; a missing package is a failure, not a skip

from gondola_rt.data import rle


@pytest.mark.parametrize("seed", range(6))
def test_matches_pycocotools(seed):
    g = np.random.default_rng(seed)
    for _ in range(40):
        h, w = (int(v) for v in g.integers(1, 70, 2))
        m = g.random((h, w)) < g.random()
        if g.random() < 0.2:  # blobs: long runs, large count differences
            m = np.zeros((h, w), bool)
            y, x = g.integers(0, h), g.integers(0, w)
            m[y : y + g.integers(1, h + 1), x : x + g.integers(1, w + 1)] = True
        ref = coco.encode(np.asfortranarray(m.astype(np.uint8)))
        mine = rle.encode(m)
        assert mine["size"] == [h, w]
        assert mine["counts"] == ref["counts"].decode("ascii")
        assert np.array_equal(rle.decode(mine), m)
        assert np.array_equal(coco.decode({"size": mine["size"], "counts": mine["counts"]}).astype(bool), m)
        assert rle.area(mine) == int(m.sum()) == int(coco.area(ref))


def test_edge_masks_and_large_images():
    for m in (np.zeros((4, 5), bool), np.ones((4, 5), bool), np.eye(256, dtype=bool)):
        assert np.array_equal(rle.decode(rle.encode(m)), m)
        assert rle.encode(m)["counts"] == coco.encode(np.asfortranarray(m.astype(np.uint8)))["counts"].decode()


def test_decode_errors_name_the_problem():
    good = rle.encode(np.eye(8, dtype=bool))
    with pytest.raises(rle.RLEError, match="cover 64 pixels"):
        rle.decode({"size": [8, 9], "counts": good["counts"]})
    with pytest.raises(rle.RLEError, match="'size' must be"):
        rle.decode({"size": [8], "counts": good["counts"]})
    with pytest.raises(rle.RLEError, match="character"):
        rle.decode({"size": [8, 8], "counts": good["counts"][:-1] + "~"})
    with pytest.raises(rle.RLEError, match="'counts' must be"):
        rle.decode({"size": [8, 8], "counts": 3})
