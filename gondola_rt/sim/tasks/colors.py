"""Colour names and object-name cleaning, as the Gondola paper's appendix builds its labels.

The paper (appendix "Data Construction in RLBench"): object names are fixed "by removing
undesired name parts, prefix numbers or words such as distractor or success", and for objects
whose colour changes between variations "we prepend the color name whose RGB value is closest to
the RGB value of the object color", from the 20 RLBench colours below (RGB as in RLBench's
`rlbench/const.py`).

`SEEN_COLORS` / `UNSEEN_COLORS` follow RLBench's split (the last six are the novel colours), so
level-1 tasks draw from the seen ones and level-2 "unseen colour" variations from the others.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from gondola_rt.errors import SceneError

# name -> RGB in 0..1, in RLBench's order
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "maroon": (0.5, 0.0, 0.0),
    "lime": (0.0, 1.0, 0.0),
    "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "navy": (0.0, 0.0, 0.5),
    "yellow": (1.0, 1.0, 0.0),
    "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0),
    "silver": (0.75, 0.75, 0.75),
    "gray": (0.5, 0.5, 0.5),
    "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0),
    "purple": (0.5, 0.0, 0.5),
    "teal": (0.0, 0.5, 0.5),
    "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0),
    "rose": (1.0, 0.0, 0.5),
    "black": (0.0, 0.0, 0.0),
    "white": (1.0, 1.0, 1.0),
}
COLOR_NAMES: tuple[str, ...] = tuple(COLORS)
UNSEEN_COLORS: tuple[str, ...] = ("olive", "purple", "teal", "azure", "violet", "rose")
SEEN_COLORS: tuple[str, ...] = tuple(c for c in COLOR_NAMES if c not in UNSEEN_COLORS)


def rgba(name: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    """RGBA (0..1) of one of the 20 colour names."""
    try:
        r, g, b = COLORS[name]
    except KeyError:
        raise KeyError(f"unknown colour {name!r} (the 20 colours: {', '.join(COLOR_NAMES)})") from None
    return (r, g, b, float(alpha))


def nearest_color(rgb: Sequence[float]) -> str:
    """The colour name whose RGB is closest (Euclidean, 0..1; RGBA's alpha is ignored)."""
    c = np.asarray(rgb, dtype=np.float64).ravel()[:3]
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise SceneError(f"nearest_color needs an RGB triple in 0..1, got {rgb!r}")
    table = np.array(list(COLORS.values()))
    return COLOR_NAMES[int(np.argmin(((table - c) ** 2).sum(axis=1)))]


# words dropped from raw object names (the paper: "words such as distractor or success")
_DROP_WORDS = frozenset({"distractor", "success", "visual"})


def clean_name(raw: str) -> str:
    """A raw scene name as a plain phrase: split on '_', '-', '/', digits and camelCase; drop
    numbers and the words in `_DROP_WORDS`; lower case, single spaces.

    >>> clean_name("distractor_2_block1")
    'block'
    >>> clean_name("drawerHandle_success")
    'drawer handle'
    """
    s = re.sub(r"([a-z])([A-Z])", r"\1 \2", raw)
    words = [w for w in re.split(r"[\s_\-/.]+|\d+", s.lower()) if w]
    kept = [w for w in words if w not in _DROP_WORDS]
    if not kept:
        raise SceneError(f"object name {raw!r} has nothing left after cleaning")
    return " ".join(kept)


def object_phrase(raw_name: str, rgb: Sequence[float] | None = None) -> str:
    """The annotated phrase: the cleaned name with the nearest colour name prepended when the
    object's colour varies between variations (pass its RGB), e.g. ('block1', red) -> 'red block'."""
    name = clean_name(raw_name)
    if rgb is None:
        return name
    color = nearest_color(rgb)
    words = name.split()
    words = [w for w in words if w not in COLORS]  # a colour already in the raw name is replaced
    return " ".join([color] + words)
