"""Whether the graphs of a bundle fit in this machine's memory, checked before any session is
created: a bundle too big for the machine is one BundleError naming it and the figures, not an
out-of-memory kill (or a swap storm) halfway through loading the planner.

The estimate is `LOAD_FACTOR` x the bytes of the graph files to load (with their external data)
+ `RUNTIME_BYTES`. onnxruntime's CPU provider was measured at 1.2x the file for an fp32 graph
(274 MB) and 2.2x for a dynamic-int8 one (71 MB: the weights are unpacked next to the graph) once
the session exists, and the nano planner (7.5 MB of graphs) added 40 MB of resident memory in
all; `LOAD_FACTOR` 2.5 and 128 MiB cover those with a margin for the first runs' activations.
The GPU providers hold the weights in device memory, but the host still reads and parses each
graph, so the same bound applies.

What is available is the smallest of: `MemAvailable` from /proc/meminfo (elsewhere the free
physical pages of `os.sysconf`), the headroom under this process's cgroup memory limit (v2
`memory.max`, v1 `memory.limit_in_bytes`), and the headroom under RLIMIT_AS (`ulimit -v`) above
the process's current address space. Where none can be read, nothing is checked.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

from gondola_rt.bundle.schema import BundleError

LOAD_FACTOR = 2.5
RUNTIME_BYTES = 128 << 20
MIB = 1 << 20
_UNLIMITED = 1 << 60  # cgroup v1 writes "no limit" as a number near 2^63


def _read(path: str) -> str | None:
    try:
        with open(path, encoding="ascii") as f:
            return f.read()
    except (OSError, UnicodeDecodeError):
        return None


def _meminfo(field: str, path: str = "/proc/meminfo") -> int | None:
    """A `kB` field of /proc/meminfo or /proc/self/status, in bytes."""
    text = _read(path)
    for line in (text or "").splitlines():
        if line.startswith(field + ":"):
            try:
                return int(line.split()[1]) * 1024
            except (IndexError, ValueError):
                return None
    return None


def _cgroup_headroom() -> tuple[int, str] | None:
    text = _read("/proc/self/cgroup") or ""
    for line in text.splitlines():
        hid, controllers, rel = (line.split(":", 2) + ["", ""])[:3]
        if hid == "0" and controllers == "":  # v2
            bases, limit_f, usage_f = ["/sys/fs/cgroup" + rel.rstrip("/"), "/sys/fs/cgroup"], "memory.max", "memory.current"
        elif "memory" in controllers.split(","):  # v1
            bases = ["/sys/fs/cgroup/memory" + rel.rstrip("/"), "/sys/fs/cgroup/memory"]
            limit_f, usage_f = "memory.limit_in_bytes", "memory.usage_in_bytes"
        else:
            continue
        for base in bases:
            limit, usage = _read(f"{base}/{limit_f}"), _read(f"{base}/{usage_f}")
            if limit is None or usage is None:
                continue
            limit, usage = limit.strip(), usage.strip()
            if limit == "max" or not limit.isdigit() or not usage.isdigit() or int(limit) >= _UNLIMITED:
                break
            return max(0, int(limit) - int(usage)), f"the cgroup memory limit {base}/{limit_f}"
    return None


def available_memory() -> tuple[int, str] | None:
    """(bytes this process can still use, where the figure comes from), or None where it cannot tell."""
    found: list[tuple[int, str]] = []
    avail = _meminfo("MemAvailable")
    if avail is not None:
        found.append((avail, "MemAvailable in /proc/meminfo"))
    else:
        try:
            found.append((os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "free physical pages (sysconf)"))
        except (AttributeError, ValueError, OSError):
            pass
    cg = _cgroup_headroom()
    if cg is not None:
        found.append(cg)
    try:
        import resource

        soft = resource.getrlimit(resource.RLIMIT_AS)[0]
        vm = _meminfo("VmSize", "/proc/self/status")
        if soft != resource.RLIM_INFINITY and vm is not None:
            found.append((max(0, soft - vm), "RLIMIT_AS (ulimit -v) above this process's address space"))
    except (ImportError, OSError, ValueError):
        pass
    return min(found) if found else None


def check_fits(root: Path, graphs: Sequence[tuple[str, Sequence[Path]]], *,
               available: tuple[int, str] | None = None, error: type[BundleError] = BundleError) -> None:
    """Raise `error` naming `root`, the graphs and the figures when loading `graphs` ((name, its
    files)) would need more than the memory available (`available`: as `available_memory()` gives
    it; None reads it now)."""
    avail = available if available is not None else available_memory()
    if avail is None:
        return
    files = sum(p.stat().st_size for _, paths in graphs for p in paths)
    need = int(LOAD_FACTOR * files) + RUNTIME_BYTES
    have, source = avail
    if need > have:
        names = ", ".join(g for g, _ in graphs)
        raise error(f"{root}: graphs {names} need about {need / MIB:.0f} MiB to load ({LOAD_FACTOR} x "
                    f"{files / MIB:.0f} MiB of graph files + {RUNTIME_BYTES // MIB} MiB for onnxruntime), more than "
                    f"the {have / MIB:.0f} MiB available ({source}); free memory, or use a smaller (quantised) bundle")
