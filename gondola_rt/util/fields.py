"""One accessor for values that arrive either as a dataclass or as a plain dict with the same keys
(a `FusedCloud` or a recording's arrays, an `Observation` or a test's hand-made one)."""

from __future__ import annotations

from typing import Any


def field_of(obj: Any, name: str) -> Any:
    """`obj[name]` for a dict, `obj.name` otherwise; None where it has none (or obj is None)."""
    return obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)
