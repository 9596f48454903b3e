"""The checks that the readers of JSON files (the cell file, the bundle manifest) share: what a
value is, and the dotted path of a field that an error names."""

from __future__ import annotations

import math
from typing import Any


def is_int(v: Any) -> bool:
    """An integer, and not a boolean (JSON's true is not 1 here)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """A finite integer or float, and not a boolean."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def type_name(v: Any) -> str:
    """The JSON name of a value's type, for an error message."""
    return "null" if v is None else {dict: "object", list: "array", str: "string", bool: "boolean"}.get(
        type(v), "number" if isinstance(v, (int, float)) else type(v).__name__)


def field_path(path: str, key: str) -> str:
    """`path.key`, or `key` at the top level."""
    return f"{path}.{key}" if path else key
