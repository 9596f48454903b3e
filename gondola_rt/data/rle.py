"""COCO run-length encoding of binary masks, compatible with pycocotools' compressed RLE.

`encode(mask)` gives `{"size": [H, W], "counts": str}`, what `pycocotools.mask.encode` returns
(with counts decoded to str) and what `pycocotools.mask.decode` reads; `decode` inverts it. Runs
are over the mask in column-major order, starting with a run of zeros; the string packs each
count (as a difference from the count two before, from the third on) in 5-bit groups, as
`rleToString` in pycocotools' maskApi.c does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DataError


class RLEError(DataError, ValueError):
    pass


def counts_of(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Uncompressed COCO counts of a (H, W) mask (column-major runs, zeros first)."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise RLEError(f"a mask must be 2-D (H, W), got shape {m.shape}")
    flat = m.astype(bool).T.reshape(-1)
    if flat.size == 0:
        return np.zeros(1, np.int64)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).astype(np.int64)
    if flat[0]:
        counts = np.concatenate([[0], counts])
    return counts


def _to_string(counts: NDArray[np.int64]) -> str:
    out: list[str] = []
    cnts = [int(c) for c in counts]
    for i, x in enumerate(cnts):
        if i > 2:
            x -= cnts[i - 2]
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = (x != -1) if (c & 0x10) else (x != 0)
            if more:
                c |= 0x20
            out.append(chr(c + 48))
    return "".join(out)


def _from_string(s: str) -> list[int]:
    cnts: list[int] = []
    p, n = 0, len(s)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise RLEError(f"RLE counts string ends inside a number (at character {p})")
            c = ord(s[p]) - 48
            if not 0 <= c < 64:
                raise RLEError(f"RLE counts string has character {s[p]!r} at {p} (expected ASCII 48..111)")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(cnts) > 2:
            x += cnts[-2]
        cnts.append(x)
    return cnts


def encode(mask: NDArray[np.bool_]) -> dict[str, Any]:
    """{"size": [H, W], "counts": compressed str} of a (H, W) boolean mask."""
    m = np.asarray(mask)
    counts = counts_of(m)
    return {"size": [int(m.shape[0]), int(m.shape[1])], "counts": _to_string(counts)}


def decode(rle: dict[str, Any]) -> NDArray[np.bool_]:
    """The (H, W) boolean mask of an RLE dict (compressed str/bytes counts, or a list of ints)."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise RLEError(f"an RLE must be a dict with 'size' and 'counts', got {type(rle).__name__}")
    size = rle["size"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v >= 0 for v in size)):
        raise RLEError(f"RLE 'size' must be [H, W] non-negative ints, got {size!r}")
    h, w = size
    raw = rle["counts"]
    if isinstance(raw, bytes):
        raw = raw.decode("ascii")
    if isinstance(raw, str):
        counts = _from_string(raw)
    elif isinstance(raw, list) and all(isinstance(v, int) for v in raw):
        counts = list(raw)
    else:
        raise RLEError(f"RLE 'counts' must be a string or a list of ints, got {type(raw).__name__}")
    if any(c < 0 for c in counts):
        raise RLEError(f"RLE 'counts' has a negative run length ({min(counts)})")
    total = sum(counts)
    if total != h * w:
        raise RLEError(f"RLE runs cover {total} pixels, 'size' {h}x{w} has {h * w}")
    values = np.zeros(len(counts), bool)
    values[1::2] = True
    flat = np.repeat(values, counts)
    return flat.reshape(w, h).T.copy()


def area(rle: dict[str, Any]) -> int:
    """Foreground pixels of an RLE without decoding it to an image."""
    raw = rle["counts"]
    counts = _from_string(raw.decode("ascii") if isinstance(raw, bytes) else raw) if not isinstance(raw, list) else raw
    return int(sum(counts[1::2]))
