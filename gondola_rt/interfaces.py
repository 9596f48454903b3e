"""The seams between the loop and its parts: cameras, arm, gripper, planner, policy.

The pybullet stand-in and the real drivers implement the same three device interfaces, so the
loop (`gondola_rt.loop`) is one implementation for sim and real.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PolicyError


@dataclass(frozen=True)
class Observation:
    """K synchronised views plus the robot state at capture time.

    rgb (K,H,W,3) uint8; depth (K,H,W) uint16 (with depth_scale) or float32 metres;
    intrinsics (K,4) fx fy cx cy; world_from_camera (K,4,4); world_from_link (L,4,4) link poses;
    joints (6,) radians; gripper_width metres; timestamp seconds.
    """

    rgb: NDArray[np.uint8]
    depth: NDArray
    intrinsics: NDArray[np.float64]
    world_from_camera: NDArray[np.float64]
    world_from_link: NDArray[np.float64]
    joints: NDArray[np.float64]
    gripper_width: float
    timestamp: float
    depth_scale: NDArray[np.float64] | None = None
    camera_names: tuple[str, ...] = ()

    @property
    def num_views(self) -> int:
        return int(self.rgb.shape[0])


@dataclass(frozen=True)
class FrameTimeout:
    """Returned instead of an Observation when a camera delivered no frame in time."""

    camera: str
    waited_s: float


class Cameras(Protocol):
    def read(self) -> Observation | FrameTimeout: ...
    def close(self) -> None: ...


class Arm(Protocol):
    """TCP poses are [x y z qx qy qz qw] in the world (robot base) frame."""

    def joints(self) -> NDArray[np.float64]: ...
    def tcp_pose(self) -> NDArray[np.float64]: ...
    def link_poses(self) -> NDArray[np.float64]: ...
    def move_to(self, pose: NDArray[np.float64], speed: float, accel: float) -> bool:
        """Blocking linear move; False when the move did not complete (e.g. protective stop)."""
    def stop(self) -> None: ...
    def close(self) -> None: ...


class Gripper(Protocol):
    def open(self) -> bool: ...
    def close_grip(self) -> bool:
        """Close with the configured force; True when an object is held (grip detected)."""
    def width(self) -> float: ...
    def holding(self) -> bool: ...
    def close(self) -> None: ...


@dataclass
class Plan:
    """One planner step: `action <p> object </p>[SEG] [to <p> location </p>[SEG]].`"""

    action: str
    object_phrase: str | None
    location_phrase: str | None
    text: str
    # per-view boolean masks (K,H,W), None when the phrase is absent
    object_masks: NDArray[np.bool_] | None = None
    location_masks: NDArray[np.bool_] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)

    def history_text(self) -> str:
        """The plan as plain text for the prompt history (no special tokens).

        The form is `gondola_rt.loop.plan_text.history_text` (the paper's "grasp the rose light bulb").
        """
        from gondola_rt.loop.plan_text import PlanParseError, history_text  # lazy: plan_text is optional here

        try:
            return history_text(self.action, self.object_phrase, self.location_phrase)
        except PlanParseError:
            pass  # an action outside the grammar: fall back to a plain join
        parts = [self.action]
        if self.object_phrase:
            parts.append(self.object_phrase)
        if self.location_phrase:
            parts.append(("to " if self.action.startswith("move") else "") + self.location_phrase)
        return " ".join(parts)


class Planner(Protocol):
    def plan(self, instruction: str, history: Sequence[Plan], obs: Observation) -> Plan: ...


@dataclass(frozen=True)
class KeyPoses:
    """Up to 5 key poses, each [x y z qx qy qz qw open stop]; open/stop in [0, 1]."""

    poses: NDArray[np.float32]  # (T, 9)

    def __post_init__(self) -> None:
        p = np.asarray(self.poses)
        if p.ndim != 2 or p.shape[1] != 9 or not 1 <= p.shape[0] <= 5:
            raise PolicyError(f"KeyPoses.poses must be (T,9) with 1<=T<=5, got {p.shape}")


class Policy(Protocol):
    def predict(self, action: str, cloud: "FusedCloudLike") -> KeyPoses: ...


class FusedCloudLike(Protocol):
    xyz: NDArray[np.float32]
    rgb: NDArray[np.uint8]
    label: NDArray[np.uint8]
    features: NDArray[np.float32]
    centroid: NDArray[np.float32]
