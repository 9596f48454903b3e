"""Pieces of the planning step that the planner benchmark's engines share: the teacher-forced
decode loop and the timing of the mask decoder."""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np


def now() -> float:
    return time.perf_counter()


def ms(t0: float) -> float:
    """Milliseconds since `t0` (a `now()`)."""
    return (time.perf_counter() - t0) * 1e3


def teacher_forced(step: Callable[[int, int], tuple[np.ndarray, np.ndarray]], forced: Sequence[int],
                   start: int) -> tuple[list[int], list[np.ndarray], list[float]]:
    """Feed `forced` one token at a time from position `start`: `step(token, position)` returns the
    last-position logits [1,1,V] and the hidden states [1,1,H]. Returns the argmax after each token,
    each token's last hidden state and each step's milliseconds."""
    preds, hidden_rows, tok_ms = [], [], []
    for i, tok in enumerate(forced):
        t1 = now()
        logits, hidden = step(int(tok), start + i)
        preds.append(int(np.argmax(logits[0, -1])))
        hidden_rows.append(hidden[0, -1].copy())
        tok_ms.append(ms(t1))
    return preds, hidden_rows, tok_ms


def time_mask_decoders(decode: Callable[[Any], Any], seg: Any, t: dict[str, float], t_start: float) -> Any:
    """The masks of every phrase (`sam2_decoder`, which closes the step's total), then of one phrase
    (`sam2_decoder_1x3`, timed after the total)."""
    t0 = now()
    masks = decode(seg)
    t["sam2_decoder"] = ms(t0)
    t["total"] = ms(t_start)
    t0 = now()
    decode(seg[:1])
    t["sam2_decoder_1x3"] = ms(t0)
    return masks
