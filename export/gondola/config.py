"""`GondolaConfig`: a Sa2VA `config.json` (model_type `sa2va_chat`) parsed and validated.

The file layout is the one Sa2VA's `convert_to_hf.py` writes: top-level InternVL keys
(`template`, `select_layer`, `downsample_ratio`, `ps_version`, `force_image_size`, ...), an
InternViT `vision_config` and a Qwen2 `llm_config` (`architectures: ["Qwen2ForCausalLM"]`,
`vocab_size = len(tokenizer)`); other keys (`auto_map`, `transformers_version`, ...) are kept
as they are and written back unchanged.

Extension (gondola-rt): Sa2VA hard-codes its SAM2 (hiera-L, SAM2.0) in code, so its config has
no SAM2 section. A checkpoint may carry one extra top-level key `sam2_config` (see
`Sam2Config` for its fields) to describe a smaller SAM2 (tiny test models, the hiera-tiny
benchmark model). When the key is absent, the model is Sa2VA's hiera-L exactly.

This module needs no torch; every error names the file and the key.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

LLM_ARCHITECTURES = ("Qwen2ForCausalLM",)
PS_VERSIONS = ("v1", "v2")
NORM_TYPES = ("layer_norm", "rms_norm")


class ConfigError(ValueError):
    """A checkpoint config key is missing, has the wrong type, or an impossible value."""


_MISSING = object()


class _Reader:
    """Typed access to one JSON object; errors carry `source` and the dotted key path."""

    def __init__(self, data: Any, source: str, prefix: str = "") -> None:
        if not isinstance(data, Mapping):
            where = prefix.rstrip(".") or "the top level"
            raise ConfigError(f"{source}: {where} must be a JSON object, got {type(data).__name__}")
        self.data, self.source, self.prefix = data, source, prefix

    def _fail(self, key: str, what: str) -> ConfigError:
        return ConfigError(f"{self.source}: key '{self.prefix}{key}' {what}")

    def get(self, key: str, kind: str, default: Any = _MISSING) -> Any:
        if key not in self.data or (self.data[key] is None and default is not _MISSING and kind != "opt_int"):
            if default is _MISSING:
                raise self._fail(key, f"is missing (expected {kind})")
            return default
        value = self.data[key]
        check = {
            "int": lambda v: isinstance(v, int) and not isinstance(v, bool),
            "opt_int": lambda v: v is None or (isinstance(v, int) and not isinstance(v, bool)),
            "bool": lambda v: isinstance(v, bool),
            "float": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
            "str": lambda v: isinstance(v, str),
            "ints": lambda v: isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v),
            "strs": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
            "object": lambda v: isinstance(v, Mapping),
        }[kind]
        if not check(value):
            raise self._fail(key, f"must be {kind}, got {value!r}")
        if kind == "float":
            return float(value)
        if kind == "ints":
            return tuple(value)
        return value

    def child(self, key: str) -> "_Reader":
        return _Reader(self.get(key, "object"), self.source, f"{self.prefix}{key}.")

    def positive(self, key: str, default: Any = _MISSING) -> int:
        value = self.get(key, "int", default)
        if value < 1:
            raise self._fail(key, f"must be >= 1, got {value}")
        return value


@dataclass(frozen=True)
class VisionConfig:
    """InternViT (`InternVisionConfig`) fields that decide tensor shapes and the forward pass."""

    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    image_size: int
    patch_size: int
    qkv_bias: bool
    qk_normalization: bool
    norm_type: str
    num_channels: int = 3
    layer_norm_eps: float = 1e-6
    hidden_act: str = "gelu"
    initializer_factor: float = 0.1

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads

    @classmethod
    def parse(cls, r: _Reader) -> "VisionConfig":
        cfg = cls(
            hidden_size=r.positive("hidden_size"),
            num_hidden_layers=r.positive("num_hidden_layers"),
            num_attention_heads=r.positive("num_attention_heads"),
            intermediate_size=r.positive("intermediate_size"),
            image_size=r.positive("image_size"),
            patch_size=r.positive("patch_size"),
            qkv_bias=r.get("qkv_bias", "bool"),
            qk_normalization=r.get("qk_normalization", "bool"),
            norm_type=r.get("norm_type", "str"),
            num_channels=r.positive("num_channels", 3),
            layer_norm_eps=r.get("layer_norm_eps", "float", 1e-6),
            hidden_act=r.get("hidden_act", "str", "gelu"),
            initializer_factor=r.get("initializer_factor", "float", 0.1),
        )
        if cfg.norm_type not in NORM_TYPES:
            raise r._fail("norm_type", f"must be one of {NORM_TYPES}, got {cfg.norm_type!r}")
        if cfg.hidden_size % cfg.num_attention_heads:
            raise r._fail("hidden_size", f"({cfg.hidden_size}) must be divisible by num_attention_heads ({cfg.num_attention_heads})")
        if cfg.num_channels != 3:
            raise r._fail("num_channels", f"must be 3 (InternViT's patch embedding takes RGB), got {cfg.num_channels}")
        if cfg.image_size % cfg.patch_size:
            raise r._fail("image_size", f"({cfg.image_size}) must be a multiple of patch_size ({cfg.patch_size})")
        return cfg


@dataclass(frozen=True)
class Sam2Config:
    """SAM2 sizes. Defaults = Sa2VA's hard-coded SAM2.0 hiera-L (`sam2.py` `SAM2.build_*`).

    `config.json` key `sam2_config` (gondola-rt extension) must give the first ten fields; the
    memory fields are optional (Sa2VA's values). Only the image encoder and the mask decoder run
    per view; the memory attention / encoder exist so that checkpoints load without leftovers.
    """

    image_size: int = 1024
    embed_dim: int = 144
    num_heads: int = 2
    stages: tuple[int, ...] = (2, 6, 36, 4)
    global_att_blocks: tuple[int, ...] = (23, 33, 43)
    window_spec: tuple[int, ...] = (8, 4, 16, 8)
    window_pos_embed_bkg_spatial_size: tuple[int, ...] = (7, 7)
    d_model: int = 256
    backbone_channel_list: tuple[int, ...] = (1152, 576, 288, 144)
    fpn_top_down_levels: tuple[int, ...] = (2, 3)
    memory_out_dim: int = 64
    memory_attention_num_layers: int = 4
    memory_attention_dim_feedforward: int = 2048
    memory_attention_feat_sizes: tuple[int, ...] = (32, 32)
    fuser_num_layers: int = 2
    num_maskmem: int = 7

    REQUIRED = (
        "image_size", "embed_dim", "num_heads", "stages", "global_att_blocks", "window_spec",
        "window_pos_embed_bkg_spatial_size", "d_model", "backbone_channel_list", "fpn_top_down_levels",
    )

    @property
    def hidden_dim(self) -> int:
        return self.d_model

    @property
    def embed_size(self) -> int:
        """E: side of the stride-16 image embedding."""
        return self.image_size // 16

    @property
    def mask_size(self) -> int:
        """Side of the decoder's low-res mask logits (4E)."""
        return 4 * self.embed_size

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def parse(cls, r: _Reader) -> "Sam2Config":
        defaults = cls()
        values: dict[str, Any] = {}
        for f in fields(cls):
            default = getattr(defaults, f.name)
            kind = "ints" if isinstance(default, tuple) else "int"
            values[f.name] = r.get(f.name, kind, _MISSING if f.name in cls.REQUIRED else default)
        cfg = cls(**values)
        cfg.validate(r)
        return cfg

    def validate(self, r: _Reader) -> None:
        for name in ("image_size", "embed_dim", "num_heads", "d_model", "memory_out_dim",
                     "memory_attention_num_layers", "memory_attention_dim_feedforward", "fuser_num_layers", "num_maskmem"):
            if getattr(self, name) < 1:
                raise r._fail(name, f"must be >= 1, got {getattr(self, name)}")
        n = len(self.stages)
        if n != 4 or min(self.stages) < 1:
            raise r._fail("stages", f"must be 4 positive block counts (Hiera with 3 q-pool stages), got {list(self.stages)}")
        if len(self.window_spec) != n or min(self.window_spec) < 1:
            raise r._fail("window_spec", f"must hold {n} positive window sizes (one per stage), got {list(self.window_spec)}")
        depth = sum(self.stages)
        bad = [b for b in self.global_att_blocks if not 0 <= b < depth]
        if bad:
            raise r._fail("global_att_blocks", f"holds blocks {bad} outside 0..{depth - 1} (sum of stages)")
        q_pool_blocks = [sum(self.stages[:i]) for i in range(1, n)]  # first block of stages 2..4
        pooled_global = [b for b in self.global_att_blocks if b in q_pool_blocks]
        if pooled_global:
            raise r._fail("global_att_blocks", f"holds q-pool blocks {pooled_global} (first block of stages 2-4: {q_pool_blocks}); Hiera needs windowed attention there")
        if min(self.window_spec[: n - 1]) < 2:
            raise r._fail("window_spec", f"windows of stages 1-3 must be >= 2 (halved by the q-pool of the next stage's first block), got {list(self.window_spec)}")
        want_channels = tuple(self.embed_dim * 2 ** i for i in reversed(range(n)))
        if self.backbone_channel_list != want_channels:
            raise r._fail("backbone_channel_list", f"must equal Hiera's channel list {list(want_channels)} for embed_dim {self.embed_dim}, got {list(self.backbone_channel_list)}")
        if len(self.window_pos_embed_bkg_spatial_size) != 2:
            raise r._fail("window_pos_embed_bkg_spatial_size", f"must be [h, w], got {list(self.window_pos_embed_bkg_spatial_size)}")
        if len(self.memory_attention_feat_sizes) != 2:
            raise r._fail("memory_attention_feat_sizes", f"must be [w, h], got {list(self.memory_attention_feat_sizes)}")
        if any(not 0 <= lv < n for lv in self.fpn_top_down_levels):
            raise r._fail("fpn_top_down_levels", f"levels must lie in 0..{n - 1}, got {list(self.fpn_top_down_levels)}")
        if self.image_size % 32:
            raise r._fail("image_size", f"must be a multiple of 32 (patch stride 4, three 2x q-pools), got {self.image_size}")
        if (self.image_size // 4) % self.window_spec[0]:
            raise r._fail("window_spec", f"first window ({self.window_spec[0]}) must divide the stage-1 grid ({self.image_size // 4}) for Hiera's windowed position embedding")
        if self.d_model % 16:
            raise r._fail("d_model", f"must be a multiple of 16 (8 decoder heads on d_model/2 in the cross attention), got {self.d_model}")


@dataclass(frozen=True)
class GondolaConfig:
    """A Sa2VA checkpoint config (`model_type: sa2va_chat`) with a Qwen2 LLM."""

    template: str
    select_layer: int
    downsample_ratio: float
    ps_version: str
    vision_config: VisionConfig
    llm_config: dict
    sam2_config: Sam2Config
    force_image_size: int | None = None
    dynamic_image_size: bool = False
    use_thumbnail: bool = False
    min_dynamic_patch: int = 1
    max_dynamic_patch: int = 6
    sam2_config_in_file: bool = False
    raw: dict = field(default_factory=dict, repr=False, compare=False)
    source: str = field(default="config.json", compare=False)

    # -- derived sizes ------------------------------------------------------------------------
    @property
    def image_size(self) -> int:
        """The ViT input side (Sa2VA: `force_image_size or vision_config.image_size`)."""
        return self.force_image_size or self.vision_config.image_size

    @property
    def patch_size(self) -> int:
        return self.vision_config.patch_size

    @property
    def num_image_tokens(self) -> int:
        return int((self.image_size // self.patch_size) ** 2 * (self.downsample_ratio ** 2))

    @property
    def llm_hidden_size(self) -> int:
        return int(self.llm_config["hidden_size"])

    @property
    def vocab_size(self) -> int:
        return int(self.llm_config["vocab_size"])

    @property
    def tie_word_embeddings(self) -> bool:
        # transformers' Qwen2Config default when the key is absent.
        return bool(self.llm_config.get("tie_word_embeddings", False))

    # -- I/O ----------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The JSON object to write as `config.json` (unknown keys of the source kept)."""
        out = dict(self.raw)
        out.update(
            model_type="sa2va_chat",
            template=self.template,
            select_layer=self.select_layer,
            downsample_ratio=self.downsample_ratio,
            ps_version=self.ps_version,
            force_image_size=self.force_image_size,
            dynamic_image_size=self.dynamic_image_size,
            use_thumbnail=self.use_thumbnail,
            min_dynamic_patch=self.min_dynamic_patch,
            max_dynamic_patch=self.max_dynamic_patch,
        )
        vision = dict(out.get("vision_config") or {})
        vision.update(asdict(self.vision_config))
        out["vision_config"] = vision
        out["llm_config"] = dict(self.llm_config)
        if self.sam2_config_in_file:
            out["sam2_config"] = self.sam2_config.to_dict()
        else:
            out.pop("sam2_config", None)
        return out

    @classmethod
    def from_file(cls, path: str | Path) -> "GondolaConfig":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint config {path} not found (expected Sa2VA's config.json, model_type 'sa2va_chat')")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ConfigError(f"{path}: not valid JSON ({e})") from e
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "config.json") -> "GondolaConfig":
        r = _Reader(data, source)
        model_type = r.get("model_type", "str")
        if model_type != "sa2va_chat":
            raise r._fail("model_type", f"must be 'sa2va_chat', got {model_type!r}")
        vision = VisionConfig.parse(r.child("vision_config"))
        llm = _parse_llm(r.child("llm_config"))
        in_file = data.get("sam2_config") is not None
        sam2 = Sam2Config.parse(r.child("sam2_config")) if in_file else Sam2Config()
        cfg = cls(
            template=r.get("template", "str").replace("-", "_"),  # Sa2VA normalises the name the same way
            select_layer=r.get("select_layer", "int"),
            downsample_ratio=r.get("downsample_ratio", "float"),
            ps_version=r.get("ps_version", "str"),
            vision_config=vision,
            llm_config=dict(data["llm_config"]),
            sam2_config=sam2,
            force_image_size=r.get("force_image_size", "opt_int", None),
            dynamic_image_size=r.get("dynamic_image_size", "bool", False),
            use_thumbnail=r.get("use_thumbnail", "bool", False),
            min_dynamic_patch=r.get("min_dynamic_patch", "int", 1),
            max_dynamic_patch=r.get("max_dynamic_patch", "int", 6),
            sam2_config_in_file=in_file,
            raw=dict(data),
            source=source,
        )
        cfg._validate(r, llm)
        return cfg

    def _validate(self, r: _Reader, llm: dict) -> None:
        if self.ps_version not in PS_VERSIONS:
            raise r._fail("ps_version", f"must be one of {PS_VERSIONS}, got {self.ps_version!r}")
        if self.force_image_size is not None and (self.force_image_size < 1 or self.force_image_size % self.patch_size):
            raise r._fail("force_image_size", f"must be a positive multiple of patch_size ({self.patch_size}), got {self.force_image_size}")
        ratio = self.downsample_ratio
        scale = 1.0 / ratio if ratio > 0 else 0.0
        grid = self.image_size // self.patch_size
        if ratio <= 0 or abs(scale - round(scale)) > 1e-9 or grid % round(scale):
            raise r._fail("downsample_ratio", f"must be 1/k with k dividing the {grid}x{grid} patch grid (pixel shuffle), got {ratio}")
        n_layers = self.vision_config.num_hidden_layers
        if not -(n_layers + 1) <= self.select_layer <= n_layers:
            raise r._fail("select_layer", f"must index the {n_layers + 1} ViT hidden states (-{n_layers + 1}..{n_layers}), got {self.select_layer}")


def _parse_llm(r: _Reader) -> dict:
    arch = r.get("architectures", "strs")
    if not arch or arch[0] not in LLM_ARCHITECTURES:
        raise r._fail("architectures", f"must start with one of {LLM_ARCHITECTURES} (the only LLM gondola-rt builds), got {arch}")
    out = {k: r.positive(k) for k in ("hidden_size", "num_hidden_layers", "num_attention_heads",
                                      "num_key_value_heads", "intermediate_size", "vocab_size")}
    if out["hidden_size"] % out["num_attention_heads"]:
        raise r._fail("hidden_size", f"({out['hidden_size']}) must be divisible by num_attention_heads ({out['num_attention_heads']})")
    if out["num_attention_heads"] % out["num_key_value_heads"]:
        raise r._fail("num_key_value_heads", f"({out['num_key_value_heads']}) must divide num_attention_heads ({out['num_attention_heads']})")
    r.get("tie_word_embeddings", "bool", False)
    return out
