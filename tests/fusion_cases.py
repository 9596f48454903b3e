"""Scene and reference-fusion caches shared by the fusion tests (imported by name, not through
conftest: tests/export has a conftest of its own)."""

from __future__ import annotations

import functools

import fusion_reference as ref
from gondola_rt.fusion.scenes import make_scene


@functools.lru_cache(maxsize=None)
def cached_scene(layout: str = "d435x3", seed: int = 0, holes: float = 0.02, noise_m: float = 0.0, mask_errors: bool = False):
    return make_scene(layout, seed, holes=holes, noise_m=noise_m, mask_errors=mask_errors)


def default_params(scene, **overrides) -> ref.FuseParams:
    base = dict(workspace_min=scene.workspace_min, workspace_max=scene.workspace_max, table_height=scene.table_height)
    base.update(overrides)
    return ref.FuseParams(**base)


_REF_CACHE: dict = {}


def reference_fuse(scene, params: ref.FuseParams, seed: int = 0, with_robot: bool = True) -> dict:
    key = (id(scene), params, seed, with_robot)
    if key not in _REF_CACHE:
        _REF_CACHE[key] = (scene, ref.fuse_scene(scene, params, seed, with_robot))  # keep scene alive: id stays unique
    return _REF_CACHE[key][1]
