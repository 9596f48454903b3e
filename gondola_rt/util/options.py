"""Option values that several commands and the evaluation suite read the same way."""

from __future__ import annotations

from typing import Sequence

from gondola_rt.errors import OptionError

AC_CHOICES = (1, 5)


def split_values(values: Sequence[str] | None) -> list[str]:
    """A repeatable option's values, each also comma-separated: ["1,5", "2"] -> ["1", "5", "2"]."""
    return [p.strip() for v in values or () for p in v.split(",") if p.strip()]


def action_chunks(values: Sequence[str] | None) -> list[int]:
    """--ac's values as action chunks, in order, without repeats; ValueError naming a bad one."""
    out: list[int] = []
    for v in split_values(values):
        if not v.isdigit() or int(v) not in AC_CHOICES:
            raise OptionError(f"--ac {v!r}: the action chunk is 1 (re-plan after every key pose) or 5")
        if int(v) not in out:
            out.append(int(v))
    return out

