"""One worker thread for every ur_rtde call (RTDEControlInterface is not thread-safe), each bounded by a timeout."""

from __future__ import annotations

import logging
import queue
import threading
import time
from concurrent.futures import Future
from typing import Any, Callable


from gondola_rt.drivers.ur5.status import URError, URTimeout

log = logging.getLogger("gondola_rt.drivers.ur5")  # one logger for the driver's parts


class _Worker:
    """Runs calls one at a time on its own thread, each bounded by a timeout; `idle` runs when due."""

    def __init__(self, name: str, idle: Callable[[], None] | None = None, idle_period: float = 0.025) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.idle = idle
        self.idle_period = idle_period
        self.stuck: str | None = None  # the call that did not return
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)
        self._thread.start()

    def _run(self) -> None:
        next_idle = time.monotonic() + self.idle_period
        while True:
            try:
                item = self._q.get(timeout=max(0.0, next_idle - time.monotonic()))
            except queue.Empty:
                item = False
            if item is None:
                return
            if item:
                fn, args, fut = item
                if fut.set_running_or_notify_cancel():
                    try:
                        fut.set_result(fn(*args))
                    except BaseException as e:  # handed to the caller
                        fut.set_exception(e)
            if time.monotonic() >= next_idle:
                next_idle = time.monotonic() + self.idle_period
                if self.idle is not None:
                    try:
                        self.idle()
                    except Exception:
                        log.debug("UR5 keep-alive failed", exc_info=True)

    def call(self, what: str, fn: Callable[..., Any], *args: Any, timeout: float) -> Any:
        if self._closed:
            raise URError(f"the UR5 driver is closed (call {what})")
        if self.stuck is not None:
            raise URTimeout(f"ur_rtde call {self.stuck} never returned; not calling {what}")
        fut: Future = Future()
        self._q.put((fn, args, fut))
        try:
            return fut.result(timeout)
        except TimeoutError:
            self.stuck = what
            raise URTimeout(f"ur_rtde call {what} did not return within {timeout:.1f} s") from None

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self, timeout: float = 2.0) -> None:
        if not self._closed:
            self._closed = True
            self._q.put(None)
            self._thread.join(timeout)
