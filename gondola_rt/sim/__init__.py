"""The pybullet stand-in of the cell (needs the `[sim]` extra: pybullet).

pybullet is imported lazily by the modules here, never by `import gondola_rt`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from gondola_rt.sim.arm import SimArm
    from gondola_rt.sim.cameras import SimCameras
    from gondola_rt.sim.gripper import SimGripper
    from gondola_rt.sim.world import ArticulatedLink, Part, SimCell, SimObject

__all__ = ["SimCell", "SimCameras", "SimArm", "SimGripper", "Part", "ArticulatedLink", "SimObject"]

_WHERE = {
    "SimCell": "world", "Part": "world", "ArticulatedLink": "world", "SimObject": "world", "SimError": "world",
    "SimCameras": "cameras", "SimArm": "arm", "SimGripper": "gripper",
}


def __getattr__(name: str):
    # lazy so `import gondola_rt.sim` alone does not load pybullet
    if name in _WHERE:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
