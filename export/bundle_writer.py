"""Write `manifest.json` and the non-graph files of a bundle, exactly as docs/bundle.md lays them out.

Graph I/O is read back from the saved ONNX files (not from what the exporter was asked for), every
file of a graph is listed with its sha256, and the finished manifest is parsed by the runtime's own
loader (`gondola_rt.bundle`), so a bundle the runtime would reject is never reported as written.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import onnx

from export.onnx_graphs import ModelDims
# the loader's names and checksum, so both sides agree
from gondola_rt.bundle import FORMAT, MANIFEST, PLANNER_GRAPHS, SUPPORTED_VERSIONS, sha256_file

FORMAT_VERSION = max(SUPPORTED_VERSIONS)  # the newest format this runtime reads
TOKENIZER = "tokenizer.json"
PARITY = "parity.json"
REQUIRED_SPECIAL_TOKENS = ("[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# The paper's action vocabulary (docs/bundle.md); a checkpoint config may carry its own `actions`.
DEFAULT_ACTIONS = ("grasp", "move grasped object", "rotate grasped object", "push down", "push forward", "release")
DEFAULT_MAX_LLM_VIEWS = 5


class BundleWriteError(RuntimeError):
    """The checkpoint lacks something the manifest must carry, or a written file is inconsistent."""


def bf16_rounded(values: Sequence[float]) -> list[float]:
    """Sa2VA's SAM2 normalisation constants: ImageNet values stored in bfloat16 (its preprocess_image)."""
    bits = np.asarray(values, np.float32).view(np.uint32)
    # round to nearest even on the 16 dropped bits, as torch's float32 -> bfloat16 cast does
    rounded = ((bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000).astype(np.uint32)
    return [float(x) for x in rounded.view(np.float32)]


def _dtype_name(elem_type: int) -> str:
    return np.dtype(onnx.helper.tensor_dtype_to_np_dtype(elem_type)).name


def _tensor_entries(values: Sequence[onnx.ValueInfoProto], where: str) -> list[dict]:
    out = []
    for v in values:
        tt = v.type.tensor_type
        shape: list[int | str] = []
        for i, d in enumerate(tt.shape.dim):
            if d.HasField("dim_value"):
                shape.append(int(d.dim_value))
            elif d.HasField("dim_param") and d.dim_param:
                shape.append(d.dim_param)
            else:
                raise BundleWriteError(f"{where}: tensor {v.name!r} axis {i} has neither a size nor a name")
        out.append({"name": v.name, "dtype": _dtype_name(tt.elem_type), "shape": shape})
    return out


def graph_io(path: Path) -> tuple[list[dict], list[dict]]:
    """Inputs and outputs (name, dtype, shape) as the saved graph declares them."""
    model = onnx.load(str(path), load_external_data=False)
    init_names = {i.name for i in model.graph.initializer}
    inputs = [v for v in model.graph.input if v.name not in init_names]
    return _tensor_entries(inputs, str(path)), _tensor_entries(model.graph.output, str(path))


@dataclass(frozen=True)
class GraphFiles:
    name: str
    precision: str
    files: tuple[Path, ...]  # the .onnx first, then its external data files

    @property
    def path(self) -> Path:
        return self.files[0]


def graph_entry(g: GraphFiles, root: Path) -> dict:
    for f in g.files:
        if f.parent.resolve() != root.resolve():
            raise BundleWriteError(f"graph {g.name}: {f} is not inside the bundle directory {root}")
    inputs, outputs = graph_io(g.path)
    return {
        "file": g.path.name,
        "sha256": sha256_file(g.path),
        "precision": g.precision,
        "external_data": [{"file": f.name, "sha256": sha256_file(f)} for f in g.files[1:]],
        "inputs": inputs,
        "outputs": outputs,
    }


def _check_special_tokens(tokenizer: Any, special: Mapping[str, int], stop_ids: Sequence[int]) -> dict[str, int]:
    """The ids the manifest carries, re-read from the tokenizer itself."""
    out: dict[str, int] = {}
    for tok in REQUIRED_SPECIAL_TOKENS:
        if tok not in special:
            raise BundleWriteError(f"checkpoint special tokens lack {tok!r} (have: {', '.join(special)})")
    for tok, want in special.items():
        got = tokenizer.token_to_id(tok)
        if got is None or int(got) != int(want):
            raise BundleWriteError(f"special token {tok!r}: the checkpoint says id {want}, its tokenizer says {got}")
        out[tok] = int(want)
    if not stop_ids:
        raise BundleWriteError("the checkpoint has no stop token ids")
    return out


def template_entry(template: Any) -> dict:
    return {"name": template.name, "system": template.system, "instruction": template.instruction,
            "suffix": template.suffix, "stop_words": list(template.stop_words)}


@dataclass(frozen=True)
class BundleInfo:
    """What the manifest says beyond the graphs, gathered from the checkpoint."""

    checkpoint: Path
    config_file: Path
    tokenizer_file: Path
    tokenizer: Any  # tokenizers.Tokenizer
    template: Any  # gondola_rt.planner.prompt.ChatTemplate
    special_token_ids: Mapping[str, int]
    stop_token_ids: Sequence[int]
    dims: ModelDims
    actions: Sequence[str] = DEFAULT_ACTIONS
    max_llm_views: int = DEFAULT_MAX_LLM_VIEWS


def created_by() -> str:
    try:
        from importlib.metadata import version

        v = version("gondola-rt")
    except Exception:  # not installed as a distribution (a plain checkout)
        import gondola_rt

        v = getattr(gondola_rt, "__version__", "0.0.0")
    return f"gondola-rt {v} export/to_onnx.py"


def copy_tokenizer(info: BundleInfo, root: Path) -> Path:
    dst = root / TOKENIZER
    shutil.copyfile(info.tokenizer_file, dst)
    return dst


def build_manifest(root: Path, info: BundleInfo, quant: str, graphs: Mapping[str, GraphFiles]) -> dict:
    missing = [g for g in PLANNER_GRAPHS if g not in graphs]
    if missing:
        raise BundleWriteError(f"cannot write the manifest: graphs {missing} were not exported")
    d = info.dims
    tok = root / TOKENIZER
    if not tok.is_file():
        raise BundleWriteError(f"{tok}: missing; copy the tokenizer before writing the manifest")
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created_by": created_by(),
        "source": {"checkpoint": str(info.checkpoint.resolve()), "config_sha256": sha256_file(info.config_file)},
        "quant": quant,
        "graphs": {name: graph_entry(graphs[name], root) for name in PLANNER_GRAPHS},
        "tokenizer": {"file": TOKENIZER, "sha256": sha256_file(tok)},
        "special_tokens": _check_special_tokens(info.tokenizer, info.special_token_ids, info.stop_token_ids),
        "chat_template": template_entry(info.template),
        "stop_token_ids": [int(i) for i in info.stop_token_ids],
        "llm": {"num_layers": d.num_layers, "num_kv_heads": d.num_kv_heads, "head_dim": d.head_dim,
                "hidden_size": d.hidden_size, "vocab_size": d.vocab_size},
        "vision": {"image_size": d.vision_image_size, "num_image_tokens": d.num_image_tokens,
                   "max_llm_views": int(info.max_llm_views), "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                   "resample": "bicubic"},
        "sam2": {"image_size": d.sam2_image_size, "hidden_dim": d.sam2_hidden_dim, "embed_size": d.sam2_embed_size,
                 "mask_size": d.sam2_mask_size, "mean": bf16_rounded(IMAGENET_MEAN), "std": bf16_rounded(IMAGENET_STD),
                 "resample": "bicubic"},
        "actions": list(info.actions),
        "parity": PARITY,
    }


def write_manifest(root: Path, info: BundleInfo, quant: str, graphs: Mapping[str, GraphFiles]) -> Path:
    """Write BUNDLE/manifest.json and check it with the runtime's loader (manifest, contract, checksums)."""
    root = Path(root)
    if not (root / PARITY).is_file():
        raise BundleWriteError(f"{root / PARITY}: missing; write the parity report before the manifest")
    manifest = build_manifest(root, info, quant, graphs)
    path = root / MANIFEST
    path.write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    from gondola_rt.bundle import read_manifest, verify_files

    try:
        verify_files(root, read_manifest(root))
    except Exception as e:  # BundleError: the runtime would refuse this bundle
        raise BundleWriteError(f"the written bundle fails the runtime's checks: {e}") from e
    return path
