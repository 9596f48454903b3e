"""onnxruntime sessions over a checked bundle: session options, the execution providers, the Rust
int4 kernels swapped in on the CPU, and each session's real I/O against the manifest. Before the
first session, the graphs to load are checked to fit in the memory available (`memory`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from gondola_rt.bundle.hashing import verify_files
from gondola_rt.bundle.memory import check_fits
from gondola_rt.bundle.providers import CPU as CPU_PROVIDER
from gondola_rt.bundle.providers import ProviderChoice, ProviderReport, check_session_providers, choose_providers
from gondola_rt.bundle.schema import MANIFEST, BundleError, GraphSpec, Manifest
from gondola_rt.bundle.tokens import check_special_tokens
from gondola_rt.bundle.validate import read_manifest

# onnxruntime NodeArg.type -> manifest dtype
_ORT_DTYPES = {"tensor(float)": "float32", "tensor(float16)": "float16", "tensor(int64)": "int64",
               "tensor(int32)": "int32", "tensor(bool)": "bool", "tensor(double)": "float64",
               "tensor(int8)": "int8", "tensor(uint8)": "uint8"}


def _ort_dims(shape: Sequence[Any]) -> tuple[Any, ...]:
    return tuple(d if isinstance(d, int) else None for d in shape)


def check_session_io(graph: GraphSpec, session: Any) -> None:
    """The session's real inputs/outputs against the manifest's (names, dtypes, ranks, fixed dims)."""
    for role, declared, real in (("input", graph.inputs, session.get_inputs()), ("output", graph.outputs,
                                                                                  session.get_outputs())):
        real_by = {a.name: a for a in real}
        names = {t.name for t in declared}
        missing = [t.name for t in declared if t.name not in real_by]
        extra = [a.name for a in real if a.name not in names]
        if missing or extra:
            parts = ([f"the manifest lists {', '.join(missing)} that the graph does not have"] if missing else []) + (
                [f"the graph has {', '.join(extra)} that the manifest does not list"] if extra else [])
            raise BundleError(f"{graph.file}: graph {graph.name!r} {role}s: {'; '.join(parts)}")
        for t in declared:
            a = real_by[t.name]
            dtype = _ORT_DTYPES.get(a.type, a.type)
            where = f"{graph.file}: graph {graph.name!r} {role} {t.name!r}"
            if dtype != t.dtype:
                raise BundleError(f"{where}: dtype is {dtype} in the graph, {t.dtype} in the manifest")
            dims = _ort_dims(a.shape)
            if len(dims) != len(t.shape):
                raise BundleError(f"{where}: rank {len(dims)} in the graph {list(a.shape)}, {len(t.shape)} in the "
                                  f"manifest {list(t.shape)}")
            for ax, (g_dim, m_dim) in enumerate(zip(dims, t.shape)):
                if g_dim is None:
                    continue  # dynamic in the graph: accepts what the manifest fixes or names
                if isinstance(m_dim, str):
                    raise BundleError(f"{where}: axis {ax} is fixed to {g_dim} in the graph but dynamic ({m_dim!r}) "
                                      "in the manifest")
                if g_dim != m_dim:
                    raise BundleError(f"{where}: axis {ax} is {g_dim} in the graph, {m_dim} in the manifest")


@dataclass
class Bundle:
    path: Path
    manifest: Manifest
    sessions: dict[str, Any]  # graph name -> onnxruntime.InferenceSession
    providers: ProviderChoice
    # graph name -> {Rust op: nodes} run in place of onnxruntime's (gondola_rt/planner/cpu_kernels/)
    cpu_kernels: dict[str, dict[str, int]] = field(default_factory=dict)

    def session(self, graph: str) -> Any:
        try:
            return self.sessions[graph]
        except KeyError:
            raise BundleError(f"{self.path}: no session for graph {graph!r} (loaded: {', '.join(self.sessions)})") from None

    def provider_report(self) -> ProviderReport:
        return ProviderReport(self.providers.providers, self.providers.source,
                              {g: tuple(s.get_providers()) for g, s in self.sessions.items()}, dict(self.cpu_kernels))

    def file(self, name: str) -> Path:
        return self.path / name


# Graphs run once per planning step on large images: onnxruntime's CPU arena keeps their peak
# activations (SAM2 encoder at 3x1024 px: ~3 GB after two runs, growing) for the life of the
# session; without it the memory is returned after each run at no measured speed cost
# (docs/benchmarks.md, "Planner"). The decode loop's graphs keep the arena.
NO_ARENA_GRAPHS = frozenset({"vision", "sam2_encoder"})


def session_options(num_threads: int | None = None, *, mem_arena: bool = True,
                    what: str = "num_threads (onnxruntime intra-op threads)") -> Any:
    """onnxruntime SessionOptions for a bundle graph: `num_threads` intra-op threads (checked against
    gondola_rt.util.counts' limit; `what` names the count in the error), one inter-op thread, errors
    only in the log."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.enable_cpu_mem_arena = mem_arena
    if num_threads is not None:
        from gondola_rt.util.counts import check_count

        so.intra_op_num_threads = check_count(what, num_threads)
        so.inter_op_num_threads = 1
    so.log_severity_level = 3  # errors only: the TracerWarning-style noise is not the user's business
    return so


def load_bundle(
    path: str | Path,
    *,
    providers: str | Sequence[str] | None = None,
    num_threads: int | None = None,
    graphs: Sequence[str] | None = None,
    cpu_kernels: bool | str | None = None,
) -> Bundle:
    """Check the bundle at `path` (module docstring), then create one session per graph
    (all listed graphs, or just `graphs`). On the CPU execution provider an int4 graph's decode
    runs the Rust kernels (gondola_rt/planner/cpu_kernels/) at the level `cpu_kernels` names
    (True: layers, False: off, or "layers" / "matmul" / "off"); None: GONDOLA_CPU_KERNELS's level
    wherever this CPU has the kernels' fast path, off elsewhere."""
    root = Path(path)
    m = read_manifest(root)
    verify_files(root, m)
    check_special_tokens(root, m)
    wanted = list(m.graphs) if graphs is None else list(graphs)
    for g in wanted:
        if g not in m.graphs:
            raise BundleError(f"{root / MANIFEST}: graphs.{g}: missing (asked to load it)")
    check_fits(root, [(g, [root / f.file for f in m.graphs[g].files()]) for g in wanted])
    choice = choose_providers(providers)
    import onnxruntime as ort

    from gondola_rt.planner.cpu_kernels import rewrite

    level = rewrite.level_of(cpu_kernels) if choice.providers[0] == CPU_PROVIDER else "off"
    sessions: dict[str, Any] = {}
    swapped: dict[str, dict[str, int]] = {}
    for g in wanted:
        spec = m.graphs[g]
        so = session_options(num_threads, mem_arena=g not in NO_ARENA_GRAPHS)
        source: str | bytes = str(root / spec.file)
        if level != "off" and spec.precision == "int4":
            sg = rewrite.swapped_graph(root / spec.file, level)
            if sg is not None:
                source, swapped[g] = sg.model, sg.ops
                rewrite.register(so)
            del sg
        try:
            sess = ort.InferenceSession(source, sess_options=so, providers=list(choice.providers))
        except Exception as e:  # onnxruntime raises its own Fail/InvalidGraph/... types
            raise BundleError(f"{root / spec.file}: onnxruntime cannot load graph {g!r}: {e}") from None
        del source  # a swapped graph's bytes: onnxruntime holds its own copy now
        check_session_io(spec, sess)
        check_session_providers(choice, g, sess.get_providers())
        sessions[g] = sess
    return Bundle(root, m, sessions, choice, swapped)
