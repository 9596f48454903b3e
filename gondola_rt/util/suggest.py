"""Did-you-mean for a mistyped name (an option, a task, a level, a cell): the close matches by
difflib's ratio, phrased for the end of an error message."""

from __future__ import annotations

import difflib
from typing import Iterable


def close(word: str, choices: Iterable[str], n: int = 3) -> list[str]:
    return difflib.get_close_matches(word, list(choices), n=n, cutoff=0.6)


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """' (did you mean 'x'?)', ' (did you mean 'x' or 'y'?)', or '' when nothing is close."""
    hits = close(word, choices)
    if not hits:
        return ""
    return f" (did you mean {' or '.join(map(repr, hits))}?)"
