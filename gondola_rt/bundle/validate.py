"""Read and check a model bundle's manifest (docs/bundle.md), each error naming its field path.

Order: manifest.json parses → format and version → every field present and typed (the error
names the field path, e.g. ``graphs.llm.sha256``) → the graph I/O the manifest declares agrees
with the contract table (names, dtypes, ranks, the fixed sizes implied by the `llm`/`vision`/
`sam2` sections); then (`hashing`) every listed file exists inside the bundle and its sha256 matches. Only then
are the onnxruntime sessions created (`sessions`), and each session's real inputs and outputs are compared
with the manifest. Any failure is a `BundleError` naming the file, field, graph or tensor.
"""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Mapping, Sequence

from gondola_rt.bundle.schema import (
    DTYPES, FORMAT, MANIFEST, PLANNER_GRAPHS, PRECISIONS, REQUIRED_SPECIAL_TOKENS, RESAMPLE, SUPPORTED_VERSIONS,
    BundleError, ChatTemplate, Dim, FileRef, GraphSpec, LLMSpec, Manifest, Sam2Spec, TensorSpec, VisionSpec,
)
from gondola_rt.bundle.hashing import inside
from gondola_rt.util.json_fields import field_path, is_int, is_number, type_name


def _err(path: str, msg: str) -> BundleError:
    return BundleError(f"{MANIFEST}: {path}: {msg}")


def _obj(v: Any, path: str) -> dict:
    if not isinstance(v, dict):
        raise _err(path, f"expected an object, got {type_name(v)}")
    return v


def _get(d: dict, key: str, path: str, check: Callable[[Any, str], Any], *, default: Any = ...) -> Any:
    p = field_path(path, key)
    if key not in d:
        if default is ...:
            raise _err(p, "missing")
        return default
    return check(d[key], p)


def _str(v: Any, path: str) -> str:
    if not isinstance(v, str) or not v:
        raise _err(path, f"expected a non-empty string, got {type_name(v)} {v!r}")
    return v


def _text(v: Any, path: str) -> str:  # a string that may be empty
    if not isinstance(v, str):
        raise _err(path, f"expected a string, got {type_name(v)}")
    return v


def _pos_int(v: Any, path: str) -> int:
    if not is_int(v) or v < 1:
        raise _err(path, f"expected a positive integer, got {type_name(v)} {v!r}")
    return v


def _nonneg_int(v: Any, path: str) -> int:
    if not is_int(v) or v < 0:
        raise _err(path, f"expected a non-negative integer, got {type_name(v)} {v!r}")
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
            raise _err(path, f"expected an array, got {type_name(v)}")
        if length is not None and len(v) != length:
            raise _err(path, f"expected {length} entries, got {len(v)}")
        if nonempty and not v:
            raise _err(path, "expected a non-empty array")
        return tuple(item(x, f"{path}[{i}]") for i, x in enumerate(v))
    return check


def _positive_num(v: Any, path: str) -> float:
    if not is_number(v) or v <= 0:
        raise _err(path, f"expected a positive number, got {type_name(v)} {v!r}")
    return float(v)


def _num(v: Any, path: str) -> float:
    if not is_number(v):
        raise _err(path, f"expected a number, got {type_name(v)} {v!r}")
    return float(v)


def _sha(v: Any, path: str) -> str:
    if not isinstance(v, str) or len(v) != 64 or any(c not in "0123456789abcdef" for c in v.lower()):
        raise _err(path, f"expected a sha256 hex digest (64 hex digits), got {v!r}")
    return v.lower()


def _rel_file(v: Any, path: str) -> str:
    s = _str(v, path)
    p = PurePosixPath(s)
    if p.is_absolute() or ".." in p.parts or "\\" in s or any(ord(c) < 32 for c in s):
        raise _err(path, f"expected a file name inside the bundle directory, got {s!r}")
    return s


def _dim(v: Any, path: str) -> Dim:
    if is_int(v) and v >= 0:
        return v
    if isinstance(v, str) and v:
        return v
    raise _err(path, f"expected a non-negative integer or a dynamic axis name, got {type_name(v)} {v!r}")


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


def _image_encoder(d: Mapping[str, Any], path: str, sizes: Sequence[str]) -> dict[str, Any]:
    """The fields of an image encoder's section (vision, sam2): its positive integer `sizes`, then
    the normalisation (mean, std) and resampling its preprocessing uses, in that order."""
    out: dict[str, Any] = {k: _get(d, k, path, _pos_int) for k in sizes}
    out["mean"] = _get(d, "mean", path, _list(_num, length=3))
    out["std"] = _get(d, "std", path, _list(_positive_num, length=3))
    out["resample"] = _get(d, "resample", path, _one_of(RESAMPLE), default="bicubic")
    return out


def parse_manifest(data: Any) -> Manifest:
    """The typed manifest from its JSON value; BundleError naming the first bad field."""
    d = _obj(data, "(top level)")
    fmt = _get(d, "format", "", _text)
    if fmt != FORMAT:
        raise _err("format", f"expected {FORMAT!r}, got {fmt!r} (not a gondola model bundle)")
    version = d.get("format_version")
    if "format_version" not in d:
        raise _err("format_version", "missing")
    if version not in SUPPORTED_VERSIONS or not is_int(version):
        why = (" (format 1's llm concatenates its KV cache; format 2's updates it in place, docs/bundle.md)"
               if version == 1 and is_int(version) else "")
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
    vision = VisionSpec(**_image_encoder(_get(d, "vision", "", _obj), "vision",
                                         ("image_size", "num_image_tokens", "max_llm_views")))
    sam2 = Sam2Spec(**_image_encoder(_get(d, "sam2", "", _obj), "sam2",
                                     ("image_size", "hidden_dim", "embed_size", "mask_size")))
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
    path = inside(root, MANIFEST, "the manifest")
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
    # the table lists 2 cache inputs per layer: an absurd layer count must not be expanded into it
    n_in = len(m.graphs["llm"].inputs)
    if 2 * m.llm.num_layers + 3 != n_in and m.llm.num_layers > n_in:
        raise _err("llm.num_layers", f"{m.llm.num_layers} layers need {2 * m.llm.num_layers + 3} llm inputs "
                   f"(3 + a key and a value per layer), graphs.llm.inputs lists {n_in}")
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
