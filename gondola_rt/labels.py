"""Point labels of the fused cloud, one uint8 per point (docs/fusion.md steps 3-6).

The same integers as the Rust core's `fusion::labels` (exported as `gondola_rt._core.LABELS`;
tests/test_labels.py checks the two agree). A per-view label image holds `Label.NO_MASK` for a
pixel in no mask (its point is an obstacle) and OBJECT or LOCATION inside the planner's masks;
ROBOT comes only from the robot self-filter, so `IMAGE_LABELS` leaves it out.
"""

from __future__ import annotations

from enum import IntEnum


class Label(IntEnum):
    OBSTACLE = 0
    """Scene points in no mask: the table, clutter."""
    ROBOT = 1
    """Points inside a gripper link (points on arm links are removed instead)."""
    OBJECT = 2
    """The object to grasp."""
    LOCATION = 3
    """The target location."""
    NO_MASK = 0
    """A label-image pixel in no mask (an alias of OBSTACLE)."""


IMAGE_LABELS: tuple[Label, ...] = (Label.NO_MASK, Label.OBJECT, Label.LOCATION)
"""The values a per-view label image may hold."""
