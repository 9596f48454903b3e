"""The model bundle's manifest as typed dataclasses (docs/bundle.md), and the names the format
fixes. Only the standard library: the planner, the policy, the exporter and the provenance block
all read these."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from gondola_rt.errors import BundleError  # stdlib only; one class, so `except GondolaError` catches it

MANIFEST = "manifest.json"
FORMAT = "gondola-bundle"
SUPPORTED_VERSIONS = (2,)
PRECISIONS = ("fp32", "fp16", "int8", "int4")
PLANNER_GRAPHS = ("vision", "embed_tokens", "llm", "seg_proj", "sam2_encoder", "sam2_decoder")
REQUIRED_SPECIAL_TOKENS = ("[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>")
RESAMPLE = ("bicubic",)
DTYPES = ("float32", "float16", "int64", "int32", "bool")


@dataclass(frozen=True)
class ChatTemplate:
    """A Sa2VA/xtuner prompt template: `instruction` wraps one user turn (`{input}`)."""

    name: str
    instruction: str
    stop_words: tuple[str, ...]
    system: str = ""
    suffix: str = ""

    def __post_init__(self) -> None:
        if "{input}" not in self.instruction:
            raise BundleError(f"chat template {self.name!r}: 'instruction' must contain '{{input}}', got {self.instruction!r}")
        if not self.stop_words:
            raise BundleError(f"chat template {self.name!r}: 'stop_words' is empty")

    def wrap(self, user_text: str) -> str:
        # str.replace, not format: the template text may hold other braces ({round}, {bot_name}).
        return self.instruction.replace("{input}", user_text)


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
