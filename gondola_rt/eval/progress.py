"""The progress line of a suite run, with the rate and the time left (ETA) from the episodes
finished so far in this run."""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class Progress:
    def __init__(self, total: int, done_before: int = 0, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.total, self.done_before, self.done = total, done_before, 0
        self.stream, self.quiet = stream or sys.stderr, quiet
        self.t0 = time.monotonic()

    def eta_s(self) -> float | None:
        if not self.done:
            return None
        return (time.monotonic() - self.t0) / self.done * (self.total - self.done_before - self.done)

    def line(self, o: Any) -> str:
        n = self.done_before + self.done
        rate = self.done / max(1e-9, time.monotonic() - self.t0) * 60
        eta = self.eta_s()
        mark = "SUCCESS" if o.success else o.status.upper()
        why = "" if o.success else f": {o.reason}"
        retried = f" (attempt {o.attempts})" if getattr(o, "attempts", 1) > 1 else ""
        return (f"[{n:>{len(str(self.total))}}/{self.total} {100 * n / max(1, self.total):5.1f}%] {o.task} seed "
                f"{o.seed} AC={o.action_chunk}: {mark} in {o.num_steps} steps, {o.wall_s:.1f} s{retried}{why} | "
                f"{rate:.1f} episodes/min, ETA {_hms(eta) if eta is not None else '?'}")

    def update(self, o: Any) -> None:
        self.done += 1
        if not self.quiet:
            print(self.line(o), file=self.stream, flush=True)
