"""Streaming safetensors writing (one tensor in memory at a time) and sharded-checkpoint reading.

The writer lets the 1B-parameter benchmark checkpoint be generated without holding all of it:
the header is laid out from the shapes first, then each tensor is produced, written, dropped.
Files follow the safetensors format (8-byte little-endian header size, JSON header padded with
spaces to 8 bytes, raw little-endian data) and the Hugging Face sharding convention
(`model-0000i-of-0000n.safetensors` + `model.safetensors.index.json`).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import torch

WEIGHTS_NAME = "model.safetensors"
INDEX_NAME = "model.safetensors.index.json"

_DTYPE_CODES = {
    torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16", torch.float64: "F64",
    torch.int64: "I64", torch.int32: "I32", torch.int16: "I16", torch.int8: "I8", torch.uint8: "U8", torch.bool: "BOOL",
}


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[int, ...]
    dtype: torch.dtype

    @property
    def nbytes(self) -> int:
        n = 1
        for s in self.shape:
            n *= s
        return n * torch.empty((), dtype=self.dtype).element_size()


def write_file(path: Path, specs: Sequence[TensorSpec], produce: Callable[[TensorSpec], torch.Tensor],
               metadata: dict[str, str] | None = None) -> None:
    """Write `specs` in order to one safetensors file; `produce(spec)` returns each tensor."""
    header: dict[str, object] = {"__metadata__": dict(metadata or {"format": "pt"})}
    offset = 0
    for s in specs:
        if s.dtype not in _DTYPE_CODES:
            raise TypeError(f"tensor {s.name!r}: dtype {s.dtype} cannot be written to safetensors")
        header[s.name] = {"dtype": _DTYPE_CODES[s.dtype], "shape": list(s.shape), "data_offsets": [offset, offset + s.nbytes]}
        offset += s.nbytes
    blob = json.dumps(header, separators=(",", ":")).encode("utf-8")
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for s in specs:
            t = produce(s)
            if tuple(t.shape) != s.shape or t.dtype != s.dtype:
                raise ValueError(f"tensor {s.name!r}: produced {tuple(t.shape)} {t.dtype}, header says {s.shape} {s.dtype}")
            f.write(t.detach().contiguous().cpu().reshape(-1).view(torch.uint8).numpy().data)  # no extra copy


def shard_names(n: int) -> list[str]:
    if n == 1:
        return [WEIGHTS_NAME]
    return [f"model-{i + 1:05d}-of-{n:05d}.safetensors" for i in range(n)]


def write_checkpoint_weights(out_dir: Path, specs: Sequence[TensorSpec], produce: Callable[[TensorSpec], torch.Tensor],
                             shards: int = 1) -> list[Path]:
    """Write `specs` as one file (shards=1) or `shards` files of about equal size plus the index."""
    if shards < 1:
        raise ValueError(f"shards must be >= 1, got {shards}")
    if shards > len(specs):
        raise ValueError(f"cannot split {len(specs)} tensors into {shards} shards")
    total = sum(s.nbytes for s in specs)
    groups: list[list[TensorSpec]] = [[]]
    acc = 0
    for i, s in enumerate(specs):
        to_open = shards - len(groups)  # shards not started yet
        if to_open and groups[-1]:
            must = len(specs) - i == to_open  # every later shard needs a tensor
            if must or acc >= total * len(groups) / shards:
                groups.append([])
        groups[-1].append(s)
        acc += s.nbytes
    names = shard_names(shards)
    paths = []
    for name, group in zip(names, groups):
        write_file(out_dir / name, group, produce)
        paths.append(out_dir / name)
    if shards > 1:
        index = {"metadata": {"total_size": total},
                 "weight_map": {s.name: name for name, group in zip(names, groups) for s in group}}
        (out_dir / INDEX_NAME).write_text(json.dumps(index, indent=2, sort_keys=True) + "\n")
    return paths


def weight_files(ckpt_dir: Path) -> dict[str, Path]:
    """Tensor name -> file for a checkpoint directory (single file or sharded with index)."""
    from safetensors import safe_open

    index_path = ckpt_dir / INDEX_NAME
    single = ckpt_dir / WEIGHTS_NAME
    if index_path.is_file() and single.is_file():
        raise ValueError(f"{ckpt_dir} holds both {WEIGHTS_NAME} and {INDEX_NAME}; remove the stale one "
                         f"(which weights are meant is ambiguous)")
    if index_path.is_file():
        try:
            weight_map = json.loads(index_path.read_text(encoding="utf-8"))["weight_map"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ValueError(f"{index_path}: not a safetensors index (expected a JSON object with 'weight_map'): {e}") from e
        files = sorted(set(weight_map.values()))
        for f in files:
            if not (ckpt_dir / f).is_file():
                raise FileNotFoundError(f"shard {ckpt_dir / f} listed in {index_path} does not exist")
    elif single.is_file():
        weight_map, files = None, [WEIGHTS_NAME]
    else:
        found = sorted(p.name for p in ckpt_dir.glob("*.bin")) + sorted(p.name for p in ckpt_dir.glob("*.pt*"))
        extra = f" (found only {found}: PyTorch pickles are not read; convert to safetensors)" if found else ""
        raise FileNotFoundError(f"no weights in {ckpt_dir}: expected {WEIGHTS_NAME} or {INDEX_NAME} with its shards{extra}")

    where: dict[str, Path] = {}
    for f in files:
        path = ckpt_dir / f
        with safe_open(str(path), framework="pt") as st:
            for key in st.keys():
                if key in where:
                    raise ValueError(f"tensor {key!r} is stored twice: in {where[key].name} and {f}")
                if weight_map is not None and weight_map.get(key) != f:
                    listed = weight_map.get(key)
                    raise ValueError(f"{index_path}: tensor {key!r} is in {f} but the index lists "
                                     f"{'it under ' + listed if listed else 'no such tensor'}")
                where[key] = path
    if weight_map is not None:
        absent = sorted(set(weight_map) - set(where))
        if absent:
            raise ValueError(f"{index_path}: {len(absent)} tensor(s) listed in the index are in none of the shards: {absent[:10]}")
    return where
