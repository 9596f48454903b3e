"""How episodes are scheduled: one engine for `gondola-rt eval` and `gondola-rt --sim --jobs`.

A backend runs a list of episode specs with one worker config (`gondola_rt.sim.runner.WorkerConfig`:
it builds the per-process context and the outcome of an episode that could not run) and calls `on_result(index,
outcome)` in the calling thread as each episode ends (the caller appends it to the episode log
there). `SerialBackend` runs them in this process; `LocalBackend` in worker processes on this
machine (concurrent.futures, spawn), the fusion's threads divided among them; `RayBackend`
(`gondola_rt.eval.ray_backend`) on a Ray cluster. An exception inside an episode is an outcome
with status "error" (`SimContext.run`); a worker that dies mid-episode has its episode run again,
at most `retries` more times, then recorded as an error with the message.
"""

from __future__ import annotations

import os
from collections import deque
from contextlib import contextmanager
from dataclasses import replace
from typing import Any, Callable, Iterator, Protocol, Sequence

OnResult = Callable[[int, Any], None]
DEFAULT_RETRIES = 2


class Context(Protocol):
    def run(self, spec: Any, *, record_root: str | None = None, max_steps: int = 25) -> Any: ...


class Config(Protocol):
    """What every worker is built with (`gondola_rt.sim.runner.WorkerConfig`): picklable."""

    record_root: str | None
    max_steps: int
    fusion_threads: int

    def context(self) -> Context: ...

    def failed(self, spec: Any, reason: str, attempts: int) -> Any: ...


class Backend(Protocol):
    name: str
    workers: int

    def run(self, specs: Sequence[Any], cfg: Config, on_result: OnResult) -> None: ...


def threads_per_worker(workers: int, cores: int | None = None) -> int:
    """The fusion threads of each of `workers` processes sharing this machine's cores."""
    return max(1, (cores or os.cpu_count() or 1) // max(1, workers))


class SerialBackend:
    """Every episode in this process, one after another."""

    name = "serial"
    workers = 1

    def run(self, specs: Sequence[Any], cfg: Config, on_result: OnResult) -> None:
        ctx = cfg.context()
        for i, spec in enumerate(specs):
            on_result(i, ctx.run(spec, record_root=cfg.record_root, max_steps=cfg.max_steps))


# --- local worker processes -----------------------------------------------------------------------

_CTX: Context | None = None
_INIT_ERROR: BaseException | None = None


def _init(cfg: Config) -> None:
    global _CTX, _INIT_ERROR
    try:
        _CTX = cfg.context()
    except Exception as e:  # handed back with the first episode: a broken pool would hide it
        _INIT_ERROR = e


def _run(spec: Any, cfg: Config) -> Any:
    if _INIT_ERROR is not None:
        raise _INIT_ERROR
    assert _CTX is not None
    return _CTX.run(spec, record_root=cfg.record_root, max_steps=cfg.max_steps)


class LocalBackend:
    """`jobs` worker processes on this machine, each its own single-process pool with one episode
    in flight, so a worker that dies is known: only its episode is charged a retry, and only its
    process is started again."""

    name = "local"

    def __init__(self, jobs: int, retries: int = DEFAULT_RETRIES) -> None:
        self.workers = max(1, int(jobs))
        self.retries = retries
        self.restarts = 0  # worker processes started again after one died

    def run(self, specs: Sequence[Any], cfg: Config, on_result: OnResult) -> None:
        import multiprocessing as mp

        if cfg.fusion_threads == 0:
            cfg = replace(cfg, fusion_threads=threads_per_worker(self.workers))
        ctx = mp.get_context("spawn")
        with worker_env(cfg.fusion_threads):  # the workers inherit it as they start
            self._run(specs, cfg, on_result, ctx)

    def _run(self, specs: Sequence[Any], cfg: Config, on_result: OnResult, ctx: Any) -> None:
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        def pool() -> ProcessPoolExecutor:
            return ProcessPoolExecutor(1, mp_context=ctx, initializer=_init, initargs=(cfg,))

        slots = [pool() for _ in range(min(self.workers, len(specs)))]
        idle = deque(range(len(slots)))
        queue = deque(range(len(specs)))
        attempts = [0] * len(specs)
        inflight: dict = {}  # future -> (episode index, slot)
        try:
            while queue or inflight:
                while queue and idle:
                    slot, i = idle.popleft(), queue.popleft()
                    attempts[i] += 1
                    inflight[slots[slot].submit(_run, specs[i], cfg)] = (i, slot)
                done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for fut in done:
                    i, slot = inflight.pop(fut)
                    try:
                        out = fut.result()
                    except BrokenProcessPool as e:  # this slot's worker died (killed, or a crash inside pybullet)
                        slots[slot].shutdown(wait=False, cancel_futures=True)
                        slots[slot] = pool()
                        self.restarts += 1
                        idle.append(slot)
                        if attempts[i] <= self.retries:
                            queue.appendleft(i)
                            continue
                        out = cfg.failed(specs[i], f"worker failed {attempts[i]} times: {type(e).__name__}: {e}",
                                         attempts[i])
                    else:
                        idle.append(slot)
                    out.attempts = attempts[i]
                    on_result(i, out)
        except BaseException:  # Ctrl-C, or a worker that could not be built
            for p in slots:
                p.shutdown(wait=False, cancel_futures=True)
            raise
        for p in slots:
            p.shutdown(wait=True)


@contextmanager
def worker_env(threads: int) -> Iterator[None]:
    """OMP_NUM_THREADS for the worker processes started inside (as Ray sets it for its workers):
    without it every worker's OpenBLAS starts a thread per core and N workers oversubscribe the
    machine. A value the user set is kept."""
    if "OMP_NUM_THREADS" in os.environ:
        yield
        return
    os.environ["OMP_NUM_THREADS"] = str(threads)
    try:
        yield
    finally:
        os.environ.pop("OMP_NUM_THREADS", None)


def make_local(jobs: int, retries: int = DEFAULT_RETRIES) -> Backend:
    """Serial for one job, else worker processes."""
    return SerialBackend() if jobs <= 1 else LocalBackend(jobs, retries)
