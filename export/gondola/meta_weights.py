"""Build modules with parameters on the meta device (no weight memory), buffers kept real.

`with torch.device("meta")` cannot build Hiera (it calls `.item()` on a tensor in `__init__`),
and non-persistent buffers such as rotary `inv_freq` must stay real anyway; so only
`register_parameter` is redirected, as `accelerate.init_empty_weights(include_buffers=False)` does.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
from torch import nn


@contextmanager
def empty_weights() -> Iterator[None]:
    original = nn.Module.register_parameter

    def register(module: nn.Module, name: str, param: nn.Parameter | None) -> None:
        original(module, name, param)
        p = module._parameters[name]
        if p is not None and p.device.type != "meta":  # re-registering a meta parameter keeps it (weight tying)
            module._parameters[name] = type(p)(p.to("meta"), requires_grad=p.requires_grad)

    nn.Module.register_parameter = register  # type: ignore[method-assign]
    try:
        yield
    finally:
        nn.Module.register_parameter = original  # type: ignore[method-assign]


def meta_parameters(module: nn.Module) -> list[str]:
    """Names of parameters and buffers still on the meta device (never loaded)."""
    return [n for n, t in [*module.named_parameters(remove_duplicate=False), *module.named_buffers()]
            if t.device.type == "meta"]


def materialize_zeros(module: nn.Module) -> None:
    """Replace every meta parameter by zeros on CPU (for tests that need a runnable skeleton)."""
    for sub in module.modules():
        for name, p in list(sub._parameters.items()):
            if p is not None and p.device.type == "meta":
                sub._parameters[name] = nn.Parameter(torch.zeros(p.shape, dtype=p.dtype), requires_grad=False)
