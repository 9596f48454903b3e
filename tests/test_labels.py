"""gondola_rt.labels.Label agrees with the Rust core's label constants (rust_core/src/fusion/labels.rs)."""

from __future__ import annotations

import numpy as np
import pytest

from gondola_rt import _core
from gondola_rt.labels import IMAGE_LABELS, Label


def test_label_names_and_values_match_the_rust_core():
    assert {m.name: int(m) for m in Label} == _core.LABELS


def test_image_labels_match_the_rust_core():
    assert tuple(int(v) for v in IMAGE_LABELS) == _core.IMAGE_LABELS
    assert Label.NO_MASK is Label.OBSTACLE


@pytest.mark.parametrize("value", range(8))
def test_the_core_accepts_exactly_the_image_labels(value):
    depth = np.full((1, 2, 2), 1000, np.uint16)
    intr = np.array([[100.0, 100.0, 1.0, 1.0]])
    pose = np.eye(4)[None]
    labels = np.full((1, 2, 2), value, np.uint8)
    if value in IMAGE_LABELS:
        _, _, label = _core.backproject(depth, intr, pose, labels=labels)
        assert set(label.tolist()) == {value}
    else:
        with pytest.raises(ValueError, match="labels"):
            _core.backproject(depth, intr, pose, labels=labels)
