"""Load a model bundle (docs/bundle.md): check everything, then create one session per graph.

Order: manifest.json parses → format and version → every field present and typed (the error
names the field path, e.g. ``graphs.llm.sha256``) → the graph I/O the manifest declares agrees
with the contract table (names, dtypes, ranks, the fixed sizes implied by the `llm`/`vision`/
`sam2` sections) → every listed file exists inside the bundle and its sha256 matches. Only then
are the onnxruntime sessions created, and each session's real inputs and outputs are compared
with the manifest. Any failure is a `BundleError` naming the file, field, graph or tensor.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping, Sequence

from gondola_rt.planner.prompt import ChatTemplate
from gondola_rt.planner.providers import CPU as CPU_PROVIDER
from gondola_rt.planner.providers import ProviderChoice, ProviderReport, check_session_providers, choose_providers

MANIFEST = "manifest.json"
FORMAT = "gondola-bundle"
SUPPORTED_VERSIONS = (2,)
PRECISIONS = ("fp32", "fp16", "int8", "int4")
PLANNER_GRAPHS = ("vision", "embed_tokens", "llm", "seg_proj", "sam2_encoder", "sam2_decoder")
REQUIRED_SPECIAL_TOKENS = ("[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>")
RESAMPLE = ("bicubic",)
DTYPES = ("float32", "float16", "int64", "int32", "bool")
# onnxruntime NodeArg.type -> manifest dtype
_ORT_DTYPES = {"tensor(float)": "float32", "tensor(float16)": "float16", "tensor(int64)": "int64",
               "tensor(int32)": "int32", "tensor(bool)": "bool", "tensor(double)": "float64",
               "tensor(int8)": "int8", "tensor(uint8)": "uint8"}


class BundleError(ValueError):
    """A bundle that cannot be used; the message names the file/field/graph/tensor and why."""


# ----------------------------------------------------------------------------------------------
# the manifest's typed form

Dim = int | str  # a fixed size, or the name of a dynamic axis


@dataclass(frozen=True)
class TensorSpec:
    name: str
    dtype: str
    shape: tuple[Dim, ...]

    def describe(self) -> str:
        return f"{self.name} {self.dtype} [{','.join(map(str, self.shape))}]"


@dataclass(frozen=True)
class FileRef:
    file: str
    sha256: str


@dataclass(frozen=True)
class GraphSpec:
    name: str
    file: str
    sha256: str
    precision: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    external_data: tuple[FileRef, ...] = ()

    def files(self) -> tuple[FileRef, ...]:
        return (FileRef(self.file, self.sha256),) + self.external_data


@dataclass(frozen=True)
class LLMSpec:
    num_layers: int
    num_kv_heads: int
    head_dim: int
    hidden_size: int
    vocab_size: int


@dataclass(frozen=True)
class VisionSpec:
    image_size: int
    num_image_tokens: int
    max_llm_views: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    resample: str = "bicubic"


@dataclass(frozen=True)
class Sam2Spec:
    image_size: int
    hidden_dim: int
    embed_size: int
    mask_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    resample: str = "bicubic"


@dataclass(frozen=True)
class Manifest:
    format: str
    format_version: int
    quant: str
    graphs: Mapping[str, GraphSpec]
    tokenizer: FileRef
    special_tokens: Mapping[str, int]
    chat_template: ChatTemplate
    stop_token_ids: tuple[int, ...]
    llm: LLMSpec
    vision: VisionSpec
    sam2: Sam2Spec
    actions: tuple[str, ...]
    created_by: str = ""
    source: Mapping[str, Any] = field(default_factory=dict)
    parity: str | None = None

    def files(self) -> tuple[FileRef, ...]:
        out: list[FileRef] = []
        for g in self.graphs.values():
            out += g.files()
        return tuple(out) + (self.tokenizer,)


# ----------------------------------------------------------------------------------------------
# parsing with field paths


def _err(path: str, msg: str) -> BundleError:
    return BundleError(f"{MANIFEST}: {path}: {msg}")


def _tname(v: Any) -> str:
    return "null" if v is None else {dict: "object", list: "array", str: "string", bool: "boolean"}.get(
        type(v), "number" if isinstance(v, (int, float)) else type(v).__name__)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _obj(v: Any, path: str) -> dict:
    if not isinstance(v, dict):
        raise _err(path, f"expected an object, got {_tname(v)}")
    return v


def _get(d: dict, key: str, path: str, check: Callable[[Any, str], Any], *, default: Any = ...) -> Any:
    p = f"{path}.{key}" if path else key
    if key not in d:
        if default is ...:
            raise _err(p, "missing")
        return default
    return check(d[key], p)


def _str(v: Any, path: str) -> str:
    if not isinstance(v, str) or not v:
        raise _err(path, f"expected a non-empty string, got {_tname(v)} {v!r}")
    return v


def _text(v: Any, path: str) -> str:  # a string that may be empty
    if not isinstance(v, str):
        raise _err(path, f"expected a string, got {_tname(v)}")
    return v


def _pos_int(v: Any, path: str) -> int:
    if not _is_int(v) or v < 1:
        raise _err(path, f"expected a positive integer, got {_tname(v)} {v!r}")
    return v


def _nonneg_int(v: Any, path: str) -> int:
    if not _is_int(v) or v < 0:
        raise _err(path, f"expected a non-negative integer, got {_tname(v)} {v!r}")
    return v


def _one_of(choices: Sequence[str]) -> Callable[[Any, str], str]:
    def check(v: Any, path: str) -> str:
        if v not in choices:
            raise _err(path, f"expected one of {', '.join(map(repr, choices))}, got {v!r}")
        return v
    return check


def _list(item: Callable[[Any, str], Any], *, nonempty: bool = True, length: int | None = None):
    def check(v: Any, path: str) -> tuple:
        if not isinstance(v, list):
            raise _err(path, f"expected an array, got {_tname(v)}")
        if length is not None and len(v) != length:
            raise _err(path, f"expected {length} entries, got {len(v)}")
        if nonempty and not v:
            raise _err(path, "expected a non-empty array")
        return tuple(item(x, f"{path}[{i}]") for i, x in enumerate(v))
    return check


def _positive_num(v: Any, path: str) -> float:
    if not _is_num(v) or v <= 0:
        raise _err(path, f"expected a positive number, got {_tname(v)} {v!r}")
    return float(v)


def _num(v: Any, path: str) -> float:
    if not _is_num(v):
        raise _err(path, f"expected a number, got {_tname(v)} {v!r}")
    return float(v)


def _sha(v: Any, path: str) -> str:
    if not isinstance(v, str) or len(v) != 64 or any(c not in "0123456789abcdef" for c in v.lower()):
        raise _err(path, f"expected a sha256 hex digest (64 hex digits), got {v!r}")
    return v.lower()


def _rel_file(v: Any, path: str) -> str:
    s = _str(v, path)
    p = PurePosixPath(s)
    if p.is_absolute() or ".." in p.parts or "\\" in s:
        raise _err(path, f"expected a file name inside the bundle directory, got {s!r}")
    return s


def _dim(v: Any, path: str) -> Dim:
    if _is_int(v) and v >= 0:
        return v
    if isinstance(v, str) and v:
        return v
    raise _err(path, f"expected a non-negative integer or a dynamic axis name, got {_tname(v)} {v!r}")


def _tensor(v: Any, path: str) -> TensorSpec:
    d = _obj(v, path)
    return TensorSpec(
        name=_get(d, "name", path, _str),
        dtype=_get(d, "dtype", path, _one_of(DTYPES)),
        shape=_get(d, "shape", path, _list(_dim, nonempty=False)),
    )


def _file_ref(v: Any, path: str) -> FileRef:
    d = _obj(v, path)
    return FileRef(_get(d, "file", path, _rel_file), _get(d, "sha256", path, _sha))


def _graph(name: str, v: Any, path: str) -> GraphSpec:
    d = _obj(v, path)
    g = GraphSpec(
        name=name,
        file=_get(d, "file", path, _rel_file),
        sha256=_get(d, "sha256", path, _sha),
        precision=_get(d, "precision", path, _one_of(PRECISIONS)),
        inputs=_get(d, "inputs", path, _list(_tensor)),
        outputs=_get(d, "outputs", path, _list(_tensor)),
        external_data=_get(d, "external_data", path, _list(_file_ref, nonempty=False), default=()),
    )
    for role, specs in (("inputs", g.inputs), ("outputs", g.outputs)):
        seen: set[str] = set()
        for i, t in enumerate(specs):
            if t.name in seen:
                raise _err(f"{path}.{role}[{i}].name", f"duplicate tensor name {t.name!r}")
            seen.add(t.name)
    return g


def _chat_template(v: Any, path: str) -> ChatTemplate:
    d = _obj(v, path)
    instruction = _get(d, "instruction", path, _str)
    if "{input}" not in instruction:
        raise _err(f"{path}.instruction", f"must contain '{{input}}', got {instruction!r}")
    return ChatTemplate(
        name=_get(d, "name", path, _str),
        instruction=instruction,
        stop_words=_get(d, "stop_words", path, _list(_str)),
        system=_get(d, "system", path, _text, default=""),
        suffix=_get(d, "suffix", path, _text, default=""),
    )


def parse_manifest(data: Any) -> Manifest:
    """The typed manifest from its JSON value; BundleError naming the first bad field."""
    d = _obj(data, "(top level)")
    fmt = _get(d, "format", "", _text)
    if fmt != FORMAT:
        raise _err("format", f"expected {FORMAT!r}, got {fmt!r} (not a gondola model bundle)")
    version = d.get("format_version")
    if "format_version" not in d:
        raise _err("format_version", "missing")
    if version not in SUPPORTED_VERSIONS or not _is_int(version):
        why = (" (format 1's llm concatenates its KV cache; format 2's updates it in place, docs/bundle.md)"
               if version == 1 and _is_int(version) else "")
        raise _err("format_version", f"this gondola-rt reads format_version {', '.join(map(str, SUPPORTED_VERSIONS))}, "
                   f"the bundle has {version!r}{why} (re-export it with a matching export/to_onnx.py)")

    graphs_raw = _get(d, "graphs", "", _obj)
    for g in PLANNER_GRAPHS:
        if g not in graphs_raw:
            raise _err(f"graphs.{g}", "missing")
    graphs = {name: _graph(name, v, f"graphs.{name}") for name, v in graphs_raw.items()}

    llm_d = _get(d, "llm", "", _obj)
    llm = LLMSpec(**{k: _get(llm_d, k, "llm", _pos_int) for k in
                     ("num_layers", "num_kv_heads", "head_dim", "hidden_size", "vocab_size")})
    vis_d = _get(d, "vision", "", _obj)
    vision = VisionSpec(
        image_size=_get(vis_d, "image_size", "vision", _pos_int),
        num_image_tokens=_get(vis_d, "num_image_tokens", "vision", _pos_int),
        max_llm_views=_get(vis_d, "max_llm_views", "vision", _pos_int),
        mean=_get(vis_d, "mean", "vision", _list(_num, length=3)),
        std=_get(vis_d, "std", "vision", _list(_positive_num, length=3)),
        resample=_get(vis_d, "resample", "vision", _one_of(RESAMPLE), default="bicubic"),
    )
    sam_d = _get(d, "sam2", "", _obj)
    sam2 = Sam2Spec(
        image_size=_get(sam_d, "image_size", "sam2", _pos_int),
        hidden_dim=_get(sam_d, "hidden_dim", "sam2", _pos_int),
        embed_size=_get(sam_d, "embed_size", "sam2", _pos_int),
        mask_size=_get(sam_d, "mask_size", "sam2", _pos_int),
        mean=_get(sam_d, "mean", "sam2", _list(_num, length=3)),
        std=_get(sam_d, "std", "sam2", _list(_positive_num, length=3)),
        resample=_get(sam_d, "resample", "sam2", _one_of(RESAMPLE), default="bicubic"),
    )
    if sam2.embed_size * 16 != sam2.image_size:
        raise _err("sam2.embed_size", f"must be image_size/16 = {sam2.image_size / 16:g}, got {sam2.embed_size}")
    if sam2.mask_size != 4 * sam2.embed_size:
        raise _err("sam2.mask_size", f"must be 4*embed_size = {4 * sam2.embed_size}, got {sam2.mask_size}")
    if sam2.hidden_dim % 8:
        raise _err("sam2.hidden_dim", f"must be a multiple of 8 (feat_s0 has hidden_dim/8 channels), got {sam2.hidden_dim}")

    special_raw = _get(d, "special_tokens", "", _obj)
    special = {k: _nonneg_int(v, f"special_tokens.{k}") for k, v in special_raw.items()}
    for tok in REQUIRED_SPECIAL_TOKENS:
        if tok not in special:
            raise _err(f"special_tokens.{tok}", "missing")
    stop_ids = _get(d, "stop_token_ids", "", _list(_nonneg_int))
    for path, ids in [(f"special_tokens.{k}", [v]) for k, v in special.items()] + [("stop_token_ids", list(stop_ids))]:
        for i in ids:
            if i >= llm.vocab_size:
                raise _err(path, f"token id {i} is outside the vocabulary (llm.vocab_size = {llm.vocab_size})")

    source = _get(d, "source", "", _obj, default={})
    parity = _get(d, "parity", "", _rel_file, default=None)
    m = Manifest(
        format=fmt,
        format_version=version,
        quant=_get(d, "quant", "", _one_of(PRECISIONS)),
        graphs=graphs,
        tokenizer=_get(d, "tokenizer", "", _file_ref),
        special_tokens=special,
        chat_template=_get(d, "chat_template", "", _chat_template),
        stop_token_ids=stop_ids,
        llm=llm,
        vision=vision,
        sam2=sam2,
        actions=_get(d, "actions", "", _list(_str)),
        created_by=_get(d, "created_by", "", _text, default=""),
        source=source,
        parity=parity,
    )
    check_contract(m)
    return m


def read_manifest(bundle: str | Path) -> Manifest:
    """Parse and type-check BUNDLE/manifest.json (no file checks, no sessions)."""
    root = Path(bundle)
    if not root.is_dir():
        raise BundleError(f"{root}: not a bundle directory ({'a file' if root.exists() else 'does not exist'})")
    path = root / MANIFEST
    if not path.is_file():
        raise BundleError(f"{path}: missing (a bundle directory holds {MANIFEST} and the .onnx files it lists)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except UnicodeDecodeError as e:
        raise BundleError(f"{path}: not UTF-8 text ({e})") from None
    try:
        return parse_manifest(data)
    except BundleError as e:
        raise BundleError(str(e).replace(f"{MANIFEST}:", f"{path}:", 1)) from None


# ----------------------------------------------------------------------------------------------
# the contract table (docs/bundle.md, "Graph I/O")

_D = None  # a dynamic axis in the contract: the manifest must name it, not fix it


def contract_io(m: Manifest) -> dict[str, tuple[list[tuple[str, str, tuple]], list[tuple[str, str, tuple]]]]:
    """graph -> (inputs, outputs), each (name, dtype, shape with None for a dynamic axis)."""
    f, i64 = "float32", "int64"
    L, H, V = m.llm, m.llm.hidden_size, m.llm.vocab_size
    I, T = m.vision.image_size, m.vision.num_image_tokens
    J, C, E = m.sam2.image_size, m.sam2.hidden_dim, m.sam2.embed_size
    kv = (_D, L.num_kv_heads, _D, L.head_dim)
    feats = [("image_embed", f, (_D, C, E, E)), ("feat_s0", f, (_D, C // 8, 4 * E, 4 * E)),
             ("feat_s1", f, (_D, C // 4, 2 * E, 2 * E))]
    past = [(f"past_key_values.{i}.{kind}", f, kv) for i in range(L.num_layers) for kind in ("key", "value")]
    present = [(f"present.{i}.{kind}", f, kv) for i in range(L.num_layers) for kind in ("key", "value")]
    return {
        "vision": ([("pixel_values", f, (_D, 3, I, I))], [("image_features", f, (_D, T, H))]),
        "embed_tokens": ([("input_ids", i64, (_D, _D))], [("inputs_embeds", f, (_D, _D, H))]),
        "llm": ([("inputs_embeds", f, (_D, _D, H)), ("attention_mask", i64, (_D, _D)), ("position_ids", i64, (_D, _D))]
                + past,
                [("logits", f, (_D, 1, V)), ("hidden_states", f, (_D, _D, H))] + present),
        "seg_proj": ([("hidden_states", f, (_D, H))], [("prompt_embeds", f, (_D, C))]),
        "sam2_encoder": ([("image", f, (_D, 3, J, J))], feats),
        "sam2_decoder": (feats + [("prompt_embeds", f, (_D, 1, C))],
                         [("low_res_masks", f, (_D, 3, 4 * E, 4 * E)), ("iou_predictions", f, (_D, 3))]),
    }


def check_contract(m: Manifest) -> None:
    """The manifest's declared graph I/O against the contract table."""
    for gname, (ins, outs) in contract_io(m).items():
        g = m.graphs[gname]
        for role, want, got in (("inputs", ins, g.inputs), ("outputs", outs, g.outputs)):
            by_name = {t.name: (k, t) for k, t in enumerate(got)}
            missing = [n for n, _, _ in want if n not in by_name]
            extra = [t.name for t in got if t.name not in {n for n, _, _ in want}]
            if missing or extra:
                parts = ([f"missing {', '.join(missing)}"] if missing else []) + (
                    [f"unexpected {', '.join(extra)}"] if extra else [])
                raise _err(f"graphs.{gname}.{role}", f"{'; '.join(parts)} (the contract's {role}: "
                           f"{', '.join(n for n, _, _ in want)})")
            for name, dtype, shape in want:
                k, t = by_name[name]
                path = f"graphs.{gname}.{role}[{k}]"
                if t.dtype != dtype:
                    raise _err(f"{path}.dtype", f"{name}: the contract says {dtype}, got {t.dtype}")
                if len(t.shape) != len(shape):
                    raise _err(f"{path}.shape", f"{name}: the contract says rank {len(shape)}, got {list(t.shape)}")
                for ax, (w, h) in enumerate(zip(shape, t.shape)):
                    if w is _D and not isinstance(h, str):
                        raise _err(f"{path}.shape[{ax}]", f"{name}: axis {ax} is dynamic in the contract, got fixed {h}")
                    if w is not _D and h != w:
                        raise _err(f"{path}.shape[{ax}]", f"{name}: axis {ax} must be {w} (the contract table "
                                   f"of docs/bundle.md with the manifest's llm/vision/sam2 sizes), got {h!r}")


# ----------------------------------------------------------------------------------------------
# files


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def verify_files(root: Path, m: Manifest) -> None:
    """Every listed file exists in the bundle and matches its sha256; no unlisted external data."""
    for ref in m.files():
        p = root / ref.file
        if not p.is_file():
            raise BundleError(f"{p}: missing (listed in {MANIFEST})")
        got = sha256_file(p)
        if got != ref.sha256:
            raise BundleError(f"{p}: sha256 mismatch: the manifest says {ref.sha256}, the file has {got} "
                              "(corrupt or changed after export)")
    if m.parity is not None and not (root / m.parity).is_file():
        raise BundleError(f"{root / m.parity}: missing (listed in {MANIFEST} as parity)")
    # external data beside a graph that the manifest does not list would load unchecked
    listed = {PurePosixPath(r.file).as_posix() for r in m.files()}
    for g in m.graphs.values():
        for p in (root / g.file).parent.glob(PurePosixPath(g.file).name + ".*"):
            rel = p.relative_to(root).as_posix()
            if p.is_file() and rel not in listed:
                raise BundleError(f"{p}: external data of graph {g.name!r} not listed in {MANIFEST} "
                                  f"(graphs.{g.name}.external_data), so it cannot be checked")


# ----------------------------------------------------------------------------------------------
# sessions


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


def session_options(num_threads: int | None = None, *, mem_arena: bool = True) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.enable_cpu_mem_arena = mem_arena
    if num_threads is not None:
        from gondola_rt.util.counts import check_count

        so.intra_op_num_threads = check_count("num_threads (onnxruntime intra-op threads)", num_threads)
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
    wanted = list(m.graphs) if graphs is None else list(graphs)
    for g in wanted:
        if g not in m.graphs:
            raise BundleError(f"{root / MANIFEST}: graphs.{g}: missing (asked to load it)")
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
