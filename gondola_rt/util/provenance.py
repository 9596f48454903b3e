"""Where a result came from: the `provenance` block of a results file.

`provenance(...)` gathers the gondola-rt version and git commit (with whether the tree has
uncommitted changes; None outside a git checkout), the command line, the CPU model and the SIMD
flags the kernels dispatch on, the thread counts, Python, ONNX Runtime (version, the providers
this build has and those the sessions got) and the content hash of each model bundle used. It
never raises: what cannot be found is None.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

SIMD_FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "amx")  # "amx": any of amx_tile/amx_bf16/amx_int8
THREAD_ENV = ("OMP_NUM_THREADS", "RAYON_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
_PACKAGE = Path(__file__).resolve().parent


def _git(args: Sequence[str], cwd: Path) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def git_state(package_dir: Path = _PACKAGE) -> dict[str, Any]:
    """{"commit", "dirty"} of the checkout this package runs from; None for both when it is not
    a tracked part of a git checkout (an installed wheel), or git is missing."""
    none: dict[str, Any] = {"commit": None, "dirty": None}
    top = _git(["rev-parse", "--show-toplevel"], package_dir)
    if not top:
        return none
    rel = os.path.relpath(package_dir / "__init__.py", top)
    if rel.startswith("..") or _git(["ls-files", "--error-unmatch", rel], Path(top)) is None:
        return none  # a copy inside someone else's repository (e.g. a venv in a checkout)
    commit = _git(["rev-parse", "HEAD"], Path(top))
    status = _git(["status", "--porcelain", "--untracked-files=no"], Path(top))
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def version() -> str:
    from gondola_rt import __version__

    return __version__


def cpu() -> dict[str, Any]:
    """The CPU model, the cores this process may use, and the SIMD flags (None where unknown)."""
    from gondola_rt.util.counts import cores

    model: str | None = None
    flags: set[str] | None = None
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip()
        elif key in ("flags", "Features") and flags is None:
            flags = set(value.split())
    if model is None and sys.platform == "darwin":
        try:
            model = subprocess.run(["sysctl", "-n", "machdep.cpu.brand_string"], capture_output=True, text=True,
                                   timeout=5).stdout.strip() or None
        except (OSError, subprocess.SubprocessError):
            pass
    if model is None:
        model = platform.processor() or None
    simd = None
    if flags is not None:
        simd = {f: (any(x.startswith("amx_") for x in flags) if f == "amx" else f in flags) for f in SIMD_FLAGS}
    try:
        from gondola_rt import _core

        q4_fast = bool(_core.q4_fast_path())  # the Rust int4 kernels' AVX-512 VNNI path
    except (ImportError, AttributeError):
        q4_fast = None
    return {"model": model, "machine": platform.machine(), "cores": cores(), "logical_cpus": os.cpu_count(),
            "simd": simd, "int4_kernels_fast_path": q4_fast}


def onnxruntime_info(used: Mapping[str, Sequence[str]] | None = None) -> dict[str, Any] | None:
    """Version and providers of the installed onnxruntime (None when it is not installed);
    `used`: graph -> the providers its session got."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    return {"version": ort.__version__, "available_providers": list(ort.get_available_providers()),
            "used": {g: list(p) for g, p in (used or {}).items()}}


def bundle_sha256(path: str | Path) -> str:
    """The content hash of a model bundle: the sha256 of its manifest.json, which lists the sha256
    of every file in the bundle (checked against the files when the bundle loads)."""
    from gondola_rt.bundle import MANIFEST, sha256_file

    return sha256_file(Path(path) / MANIFEST)


def provenance(
    argv: Sequence[str] | None = None,
    *,
    threads: Mapping[str, Any] | None = None,
    providers: Mapping[str, Sequence[str]] | None = None,
    device: str | None = None,
    bundles: Mapping[str, str | Path] | None = None,
) -> dict[str, Any]:
    """The block (module docstring). `argv`: the arguments after the program name (default
    sys.argv[1:]); `threads`: the run's own counts (jobs, threads per worker); `bundles`: role
    ("planner", "policy") -> bundle directory."""
    bundle_info: dict[str, Any] = {}
    for role, path in (bundles or {}).items():
        try:
            digest: str | None = bundle_sha256(path)
        except OSError:
            digest = None
        bundle_info[role] = {"path": str(path), "sha256": digest}
    env_threads = {k: os.environ[k] for k in THREAD_ENV if k in os.environ}
    return {
        "gondola_rt": {"version": version(), **git_state()},
        "command": ["gondola-rt", *(sys.argv[1:] if argv is None else argv)],
        "cpu": cpu(),
        "threads": {**dict(threads or {}), "env": env_threads},
        "python": {"version": platform.python_version(), "implementation": platform.python_implementation()},
        "platform": platform.platform(),
        "onnxruntime": onnxruntime_info(providers),
        "device": device,
        "bundles": bundle_info,
    }
