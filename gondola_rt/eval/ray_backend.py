"""The Ray backend: the episodes on a Ray cluster (`gondola-rt eval --ray auto|ADDRESS`).

One actor per worker slot (`num_cpus=cpus_per_worker`, the fusion on as many threads) keeps a
`SimContext` across episodes; each has one episode in flight. Every node needs the same
gondola-rt install (the `cluster` extra); an actor reporting another version is refused.

Model bundles travel once per node, and only where needed: a zero-CPU probe on every node asks
whether the driver's path holds the bundle with the same content hash (`bundle_sha256`: a shared
file system, or a copy put there); when one does not, the driver packs the bundle directory (a
tar, uncompressed: ONNX weights do not compress) and `ray.put`s it once. An actor uses the
driver's path when its hash agrees; otherwise it unpacks the object into the node's cache (`$GONDOLA_RT_CACHE` or
~/.cache/gondola-rt/bundles/<sha256>, under a file lock, so the first actor on a node fetches it
and the others find it there) and checks the hash again. The object is fetched only where it is
needed, and the ONNX sessions check every file against the manifest when they load.

An actor that dies (its process killed, its node lost) is replaced; its episode runs again, at
most `retries` more times, and then is recorded as an error with Ray's message. An actor whose
constructor raises ends the run with that error (a bundle or cell it cannot load is no
transient fault).
"""

from __future__ import annotations

import io
import os
import socket
import sys
import tarfile
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from gondola_rt.errors import EvalError
from gondola_rt.eval.engine import DEFAULT_RETRIES, OnResult


class RayBackendError(EvalError, RuntimeError):
    """The cluster cannot run the suite (no Ray, no cluster at the address, a worker that cannot be built)."""


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise RayBackendError("--ray needs the ray package: pip install 'gondola-rt[cluster]' (or pip install ray) on "
                              "this machine and every node of the cluster") from None
    return ray


def cache_root() -> Path:
    return Path(os.environ.get("GONDOLA_RT_CACHE") or Path.home() / ".cache" / "gondola-rt") / "bundles"


def pack_dir(path: str | Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:
        tar.add(str(path), arcname=".")
    return buf.getvalue()


def resolve_bundle(role: str, path: str, sha256: str, blob: Sequence[Any], *, shared_path: bool = True) -> tuple[str, str]:
    """(the bundle directory on this node, how it got there: "shared path", "node cache" or
    "shipped"). `blob`: [the ObjectRef of the packed bundle] (in a list, so Ray does not fetch it
    eagerly); `shared_path`: look at the driver's path first."""
    import fcntl

    from gondola_rt.util.provenance import bundle_sha256

    def digest(p: Path) -> str | None:
        try:
            return bundle_sha256(p)
        except OSError:
            return None

    if shared_path and digest(Path(path)) == sha256:
        return path, "shared path"
    if not blob:
        raise RayBackendError(f"{role} bundle {path}: {socket.gethostname()} has no copy with content hash {sha256} "
                              "there (a node that joined after the check); run again")
    root = cache_root()
    root.mkdir(parents=True, exist_ok=True)
    target = root / sha256
    how = "node cache"
    with open(root / f"{sha256}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if digest(target) != sha256:
            how = "shipped"
            import ray

            tmp = root / f"{sha256}.part{os.getpid()}"
            with tarfile.open(fileobj=io.BytesIO(ray.get(blob[0])), mode="r") as tar:
                tar.extractall(tmp, filter="data")
            got = digest(tmp)
            if got != sha256:
                raise RayBackendError(f"{role} bundle {path}: the copy shipped to {socket.gethostname()} has content "
                                      f"hash {got}, expected {sha256}")
            if target.exists():
                import shutil

                shutil.rmtree(target)
            os.replace(tmp, target)
    return str(target), how


def has_bundle(path: str, sha256: str) -> bool:
    """Whether this node holds the bundle with that content hash at `path`."""
    from gondola_rt.util.provenance import bundle_sha256

    try:
        return bundle_sha256(path) == sha256
    except OSError:
        return False


class EvalWorker:
    """The actor: one SimContext, episodes one at a time."""

    def __init__(self, cfg: Any, bundles: Mapping[str, Mapping[str, Any]]) -> None:
        self.bundles: dict[str, dict[str, str]] = {}
        paths: dict[str, str] = {}
        for role, b in bundles.items():
            paths[role], how = resolve_bundle(role, b["path"], b["sha256"], b["blob"], shared_path=b["shared_path"])
            self.bundles[role] = {"path": paths[role], "how": how, "sha256": b["sha256"]}
        self.cfg = replace(cfg, planner=paths.get("planner", cfg.planner), policy=paths.get("policy", cfg.policy))
        self.ctx = self.cfg.context()

    def info(self) -> dict[str, Any]:
        from gondola_rt.util.provenance import version

        import ray

        return {"pid": os.getpid(), "host": socket.gethostname(), "node_id": ray.get_runtime_context().get_node_id(),
                "version": version(),
                "torch_imported": "torch" in sys.modules, "bundles": self.bundles}

    def modules(self) -> list[str]:
        return sorted(sys.modules)

    def run(self, spec: Any) -> Any:
        return self.ctx.run(spec, record_root=self.cfg.record_root, max_steps=self.cfg.max_steps)


class RayBackend:
    """`address`: "auto" (the cluster this machine belongs to) or HOST:PORT / ray://HOST:PORT.
    `workers`: actors (default: the cluster's CPUs // cpus_per_worker). `on_dispatch(index,
    worker_info)`: called as an episode is sent to a worker. `shared_path=False`: ship the bundles
    even where the driver's path holds them (as on a cluster without a shared file system)."""

    name = "ray"

    def __init__(self, address: str, *, workers: int | None = None, cpus_per_worker: int = 1,
                 retries: int = DEFAULT_RETRIES, on_dispatch: Callable[[int, Mapping[str, Any]], None] | None = None,
                 shared_path: bool = True) -> None:
        self.address = address
        self.requested_workers = workers
        self.workers = workers or 0
        self.cpus_per_worker = cpus_per_worker
        self.retries = retries
        self.on_dispatch = on_dispatch
        self.worker_infos: list[Mapping[str, Any]] = []
        self.replaced = 0  # actors started again after one died
        self.shared_path = shared_path
        self.shipped: dict[str, bool] = {}  # role -> whether the bundle went through the object store

    def _check_reachable(self) -> None:
        """HOST:PORT: a TCP connect first, since ray.init waits minutes for a GCS that is not there."""
        host, sep, port = self.address.rpartition(":")
        if self.address == "auto" or "://" in self.address or not sep or not port.isdigit():
            return
        try:
            socket.create_connection((host, int(port)), timeout=10).close()
        except OSError as e:
            raise RayBackendError(f"--ray {self.address}: no Ray head answers there ({e.strerror or e}); start one "
                                  "with `ray start --head --port PORT` (docs/eval.md) or give its address") from None

    def connect(self) -> Any:
        ray = import_ray()
        if not ray.is_initialized():
            self._check_reachable()
            try:
                ray.init(address=self.address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise RayBackendError(f"--ray {self.address}: cannot connect to a Ray cluster ({e}); start one with "
                                      "`ray start --head` (docs/eval.md) or give its address") from None
        if not self.requested_workers:
            cpus = int(ray.cluster_resources().get("CPU", 0))
            self.workers = max(1, cpus // self.cpus_per_worker)
        return ray

    def _bundles(self, ray: Any, cfg: Any) -> dict[str, dict[str, Any]]:
        """Per bundle: its path and hash, and (only when some node lacks it at that path) the packed copy."""
        from gondola_rt.util.provenance import bundle_sha256

        out = {}
        for role, path, builtin in (("planner", cfg.planner, "oracle"), ("policy", cfg.policy, "geometric")):
            if path != builtin:
                full, sha = str(Path(path).resolve()), bundle_sha256(path)
                ship = not self.shared_path or not self._every_node_has(ray, full, sha)
                out[role] = {"path": full, "sha256": sha, "blob": [ray.put(pack_dir(path))] if ship else [],
                             "shared_path": self.shared_path}
                self.shipped[role] = ship
        return out

    @staticmethod
    def _every_node_has(ray: Any, path: str, sha256: str) -> bool:
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(num_cpus=0)(has_bundle)
        refs = [probe.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False))
                .remote(path, sha256) for n in ray.nodes() if n.get("Alive")]
        return all(ray.get(refs))

    def run(self, specs: Sequence[Any], cfg: Any, on_result: OnResult) -> None:
        from gondola_rt.util.provenance import version

        ray = self.connect()
        from ray.exceptions import RayActorError, RayError

        cfg = replace(cfg, fusion_threads=self.cpus_per_worker)
        bundles = self._bundles(ray, cfg)
        actor_cls = ray.remote(num_cpus=self.cpus_per_worker, max_restarts=0)(EvalWorker)
        n = self.workers
        actors: list[Any] = [None] * n
        infos: list[Mapping[str, Any] | None] = [None] * n
        inflight: dict[Any, tuple[str, int, int]] = {}  # ref -> ("start" | "run", episode index, slot)

        def start(slot: int) -> None:
            actors[slot] = actor_cls.remote(cfg, bundles)
            inflight[actors[slot].info.remote()] = ("start", -1, slot)

        for slot in range(n):
            start(slot)
        idle: deque[int] = deque()
        queue = deque(range(len(specs)))
        attempts = [0] * len(specs)
        try:
            while queue or any(kind == "run" for kind, _, _ in inflight.values()):
                while queue and idle:
                    slot, i = idle.popleft(), queue.popleft()
                    attempts[i] += 1
                    inflight[actors[slot].run.remote(specs[i])] = ("run", i, slot)
                    if self.on_dispatch:
                        self.on_dispatch(i, infos[slot] or {})
                if not inflight:
                    raise RayBackendError(f"--ray {self.address}: no worker is left to run the "
                                          f"{len(queue)} remaining episodes")
                ready, _ = ray.wait(list(inflight), num_returns=1)
                kind, i, slot = inflight.pop(ready[0])
                try:
                    value = ray.get(ready[0])
                except RayActorError as e:
                    if e.actor_init_failed:
                        raise RayBackendError(f"--ray {self.address}: a worker could not be built: {e}") from None
                    self.replaced += 1
                    if self.replaced > n + len(specs) * (self.retries + 1):
                        raise RayBackendError(f"--ray {self.address}: workers keep dying ({self.replaced} started "
                                              f"again); the last: {e}") from None
                    start(slot)  # the actor is gone (killed, or its node lost)
                    if kind == "run":
                        if attempts[i] <= self.retries:
                            queue.appendleft(i)
                        else:
                            on_result(i, cfg.failed(specs[i], f"worker failed {attempts[i]} times: "
                                                    f"{type(e).__name__}: {e}", attempts[i]))
                    continue
                except RayError as e:  # the task itself failed (an object lost with its node, a system error)
                    if kind == "start":
                        raise RayBackendError(f"--ray {self.address}: a worker could not be built: {e}") from None
                    idle.append(slot)
                    if attempts[i] <= self.retries:
                        queue.appendleft(i)
                    else:
                        on_result(i, cfg.failed(specs[i], f"failed {attempts[i]} times: {type(e).__name__}: {e}",
                                                attempts[i]))
                    continue
                if kind == "start":
                    if value["version"] != version():
                        raise RayBackendError(f"--ray {self.address}: the worker on {value['host']} runs gondola-rt "
                                              f"{value['version']}, this machine {version()}; install the same "
                                              "version on every node")
                    infos[slot] = value
                    self.worker_infos.append(value)
                    idle.append(slot)
                    continue
                value.attempts = attempts[i]
                idle.append(slot)
                on_result(i, value)
        finally:
            for a in actors:
                if a is not None:
                    try:
                        ray.kill(a)
                    except Exception:  # already dead
                        pass
