"""Which ONNX Runtime execution providers the sessions get, and what each session really got.

Default: TensorRT, then CUDA, where this onnxruntime build has them, always ending with CPU.
`GONDOLA_EP` (or the `providers` argument, which wins: the CLI's `--device`) names them instead,
comma-separated, by full name (`CUDAExecutionProvider`) or short name (`DEVICES`: `cpu`, `cuda`,
`tensorrt`/`trt`, `openvino`, `directml`/`dml`, `coreml`); a provider this build does not have
is an error naming the pip package that has it. ONNX Runtime falls back to CPU silently when a
provider fails to start, so an explicitly requested provider that a session did not get is an
error too.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Mapping, Sequence

from gondola_rt.errors import BundleError

ENV_VAR = "GONDOLA_EP"
CPU = "CPUExecutionProvider"
PREFERRED = ("TensorrtExecutionProvider", "CUDAExecutionProvider", CPU)
# short name -> (execution provider, the pip package whose onnxruntime build has it)
DEVICES = {
    "cpu": (CPU, "onnxruntime"),
    "cuda": ("CUDAExecutionProvider", "onnxruntime-gpu"),
    "tensorrt": ("TensorrtExecutionProvider", "onnxruntime-gpu"),
    "openvino": ("OpenVINOExecutionProvider", "onnxruntime-openvino"),
    "directml": ("DmlExecutionProvider", "onnxruntime-directml"),
    "coreml": ("CoreMLExecutionProvider", "onnxruntime (its macOS wheels)"),
}
ALIASES = {**{k: ep for k, (ep, _) in DEVICES.items()}, "trt": "TensorrtExecutionProvider", "dml": "DmlExecutionProvider"}
PACKAGES = {ep: pkg for ep, pkg in DEVICES.values()}


class ProviderError(BundleError):
    """A requested execution provider that this onnxruntime build does not have, or did not give."""


@dataclass(frozen=True)
class ProviderChoice:
    providers: tuple[str, ...]  # in priority order, as passed to InferenceSession
    explicit: bool  # named by the caller or GONDOLA_EP (then every session must get providers[0])
    source: str  # "argument", "GONDOLA_EP" or "default"


@dataclass(frozen=True)
class ProviderReport:
    """What was asked for and, per graph, what `session.get_providers()` says it got."""

    requested: tuple[str, ...]
    source: str
    sessions: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    # graph -> {Rust op (gondola.cpu::...): nodes} run in place of onnxruntime's
    cpu_kernels: Mapping[str, Mapping[str, int]] = field(default_factory=dict)

    def __str__(self) -> str:
        def one(g: str, s: tuple[str, ...]) -> str:
            ops = ", ".join(f"{n} gondola.cpu::{op}" for op, n in (self.cpu_kernels.get(g) or {}).items())
            return f"{g}: {s[0] if s else '?'}" + (f" + {ops}" if ops else "")

        per = ", ".join(one(g, s) for g, s in self.sessions.items())
        return f"execution providers ({self.source}: {', '.join(self.requested)}): {per}"


def _normalise(name: str) -> str:
    n = name.strip()
    return ALIASES.get(n.lower(), n)


def choose_providers(
    requested: str | Sequence[str] | None = None,
    *,
    available: Sequence[str] | None = None,
    env: Mapping[str, str] | None = None,
    source: str = "argument",
) -> ProviderChoice:
    """The provider list for new sessions (see the module docstring); `source` names where an
    explicit `requested` came from in the errors (e.g. "--device")."""
    if available is None:
        import onnxruntime as ort

        available = ort.get_available_providers()
    env = os.environ if env is None else env
    if requested is None and env.get(ENV_VAR, "").strip():
        requested, source = env[ENV_VAR], ENV_VAR
    if requested is None:
        chosen = [p for p in PREFERRED if p in available]
        if CPU not in chosen:
            chosen.append(CPU)
        return ProviderChoice(tuple(chosen), False, "default")
    names = requested.split(",") if isinstance(requested, str) else list(requested)
    chosen = []
    for raw in names:
        if not raw.strip():
            continue
        p = _normalise(raw)
        if p not in available:
            raise ProviderError(
                f"execution provider {raw.strip()!r} (from {source}) is not available in this onnxruntime build; "
                f"available: {', '.join(available)}{_install_hint(raw.strip(), p)}"
            )
        if p not in chosen:
            chosen.append(p)
    if not chosen:
        raise ProviderError(f"no execution provider named in {source} ({requested!r})")
    if CPU not in chosen:  # the fallback for nodes the first provider does not support
        chosen.append(CPU)
    return ProviderChoice(tuple(chosen), True, source)


def _install_hint(raw: str, provider: str) -> str:
    pkg = PACKAGES.get(provider)
    if pkg is not None:
        return (f". {provider} comes with the {pkg} package: install it in place of onnxruntime "
                f"(pip uninstall onnxruntime; pip install {pkg.split()[0]}), or choose another device")
    from gondola_rt.util.suggest import did_you_mean

    return f"{did_you_mean(raw.lower(), ALIASES)}; known short names: {', '.join(ALIASES)}"


def check_session_providers(choice: ProviderChoice, graph: str, got: Sequence[str]) -> None:
    """An explicitly requested first provider must be the session's first provider."""
    if choice.explicit and (not got or got[0] != choice.providers[0]):
        raise ProviderError(
            f"graph {graph!r}: requested {choice.providers[0]} (from {choice.source}) but the session got "
            f"{', '.join(got) or 'none'} (the provider failed to start; see onnxruntime's log)"
        )


def device_of(providers: Sequence[str]) -> str:
    """Where a session's outputs live by default: 'cuda' for the GPU providers, else 'cpu'."""
    return "cuda" if providers and providers[0] in ("TensorrtExecutionProvider", "CUDAExecutionProvider") else "cpu"
