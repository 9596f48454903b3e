"""The six planner graphs of the bundle (docs/bundle.md): one wrapper module and one export per graph.

Every graph is exported with the TorchScript exporter (`dynamo=False`): it exports the Qwen2 decoder
with a flat KV cache and SAM2 quickly and correctly (tests/export/ check each graph against torch).
I/O names and dynamic axes are fixed here, once, and the
shapes written into each saved graph are the contract's, so the manifest can read them back.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import onnx
import torch
from torch import nn

from gondola_rt.bundle import PLANNER_GRAPHS

# A graph whose weights pass this many bytes is saved with external data (protobuf stops at 2 GiB);
# the LLM always is, as docs/bundle.md lists it with its `.data` file.
EXTERNAL_DATA_BYTES = 1 << 30
ALWAYS_EXTERNAL = frozenset({"llm"})

Dim = int | str  # an int, or the name of a dynamic axis


@dataclass(frozen=True)
class ModelDims:
    """The sizes the graphs and the manifest need, read once from the planner."""

    vision_image_size: int
    num_image_tokens: int
    hidden_size: int
    num_layers: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int
    sam2_image_size: int
    sam2_hidden_dim: int

    @property
    def sam2_embed_size(self) -> int:
        return self.sam2_image_size // 16

    @property
    def sam2_mask_size(self) -> int:
        return 4 * self.sam2_embed_size


@dataclass(frozen=True)
class TensorSpec:
    name: str
    shape: tuple[Dim, ...]
    dtype: str = "float32"


@dataclass(frozen=True)
class GraphSpec:
    name: str
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def input_names(self) -> list[str]:
        return [t.name for t in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [t.name for t in self.outputs]

    def dynamic_axes(self) -> dict[str, dict[int, str]]:
        return {
            t.name: {i: d for i, d in enumerate(t.shape) if isinstance(d, str)}
            for t in (*self.inputs, *self.outputs)
            if any(isinstance(d, str) for d in t.shape)
        }


def model_dims(planner: nn.Module) -> ModelDims:
    """Sizes from the planner's config (`GondolaConfig`) and, where a module fixes them, its modules."""
    cfg = planner.config
    llm_cfg = planner.language_model.config
    heads = int(llm_cfg.num_attention_heads)
    head_dim = getattr(llm_cfg, "head_dim", None) or int(llm_cfg.hidden_size) // heads
    seg_out = [m for m in planner.text_hidden_fcs.modules() if isinstance(m, nn.Linear)][-1]
    dims = ModelDims(
        vision_image_size=int(cfg.image_size),
        num_image_tokens=int(planner.num_image_tokens),
        hidden_size=int(llm_cfg.hidden_size),
        num_layers=int(llm_cfg.num_hidden_layers),
        num_kv_heads=int(llm_cfg.num_key_value_heads),
        head_dim=int(head_dim),
        vocab_size=int(planner.language_model.get_output_embeddings().weight.shape[0]),
        sam2_image_size=int(cfg.sam2_config.image_size),
        sam2_hidden_dim=int(cfg.sam2_config.hidden_dim),
    )
    if seg_out.out_features != dims.sam2_hidden_dim:
        raise ValueError(f"text_hidden_fcs ends in {seg_out.out_features} features, SAM2's hidden_dim is "
                         f"{dims.sam2_hidden_dim}: the [SEG] prompt would not fit the mask decoder")
    if dims.sam2_image_size % 16:
        raise ValueError(f"sam2 image_size {dims.sam2_image_size} is not a multiple of 16 (the embedding stride)")
    return dims


def graph_spec(name: str, d: ModelDims) -> GraphSpec:
    """The I/O of one graph exactly as the table of docs/bundle.md writes it."""
    f = TensorSpec
    c, e, h = d.sam2_hidden_dim, d.sam2_embed_size, d.hidden_size
    sam_feats = lambda n: (  # noqa: E731
        f("image_embed", (n, c, e, e)),
        f("feat_s0", (n, c // 8, 4 * e, 4 * e)),
        f("feat_s1", (n, c // 4, 2 * e, 2 * e)),
    )
    if name == "vision":
        return GraphSpec(name, (f("pixel_values", ("N", 3, d.vision_image_size, d.vision_image_size)),),
                         (f("image_features", ("N", d.num_image_tokens, h)),))
    if name == "embed_tokens":
        return GraphSpec(name, (f("input_ids", ("B", "S"), "int64"),), (f("inputs_embeds", ("B", "S", h)),))
    if name == "llm":
        kv = lambda prefix, length: tuple(  # noqa: E731
            f(f"{prefix}.{i}.{part}", ("B", d.num_kv_heads, length, d.head_dim))
            for i in range(d.num_layers) for part in ("key", "value")
        )
        return GraphSpec(
            name,
            (f("inputs_embeds", ("B", "S", h)), f("attention_mask", ("B", "P+S"), "int64"),
             f("position_ids", ("B", "S"), "int64"), *kv("past_key_values", "L")),
            (f("logits", ("B", 1, d.vocab_size)), f("hidden_states", ("B", "S", h)), *kv("present", "L")),
        )
    if name == "seg_proj":
        return GraphSpec(name, (f("hidden_states", ("N", h)),), (f("prompt_embeds", ("N", c)),))
    if name == "sam2_encoder":
        return GraphSpec(name, (f("image", ("N", 3, d.sam2_image_size, d.sam2_image_size)),), sam_feats("N"))
    if name == "sam2_decoder":
        return GraphSpec(name, (*sam_feats("B"), f("prompt_embeds", ("B", 1, c))),
                         (f("low_res_masks", ("B", 3, d.sam2_mask_size, d.sam2_mask_size)), f("iou_predictions", ("B", 3))))
    raise KeyError(f"unknown graph {name!r}; the bundle's graphs are {PLANNER_GRAPHS}")


# ---------------------------------------------------------------------------------------------
# Wrappers: flat tensors in, flat tensors out, nothing but the planner's own methods inside.


class VisionGraph(nn.Module):
    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.planner.extract_feature(pixel_values)


class EmbedTokensGraph(nn.Module):
    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.planner.embed_tokens(input_ids)


# ---------------------------------------------------------------------------------------------
# The `llm` graph's attention: the KV cache written in place, grouped-query heads folded into rows.
#
# transformers' attention traces, per layer, to a Concat of the past and the new K/V (the whole
# cache copied on every decode step), an Expand repeating K/V per query head, ~14 small nodes of
# rotary embedding, and the mask arithmetic. Traced instead:
# - rotary embedding as com.microsoft RotaryEmbedding over cos/sin tables (one node per q and k);
# - the new K/V rows written into the past buffer with ONNX TensorScatter (opset 24), which
#   onnxruntime runs in place when the caller binds one buffer as both past and present
#   (docs/bundle.md, "llm"): a decode step writes 2 rows per layer instead of copying the cache;
# - attention of the query heads of a group folded into rows over their KV head as it is,
#   q [B,Hq,S,D] -> [B,Hkv,rep*S,D]; softmax(q k^T * scale + mask) v -> [B,Hq,S,D] (query head
#   h = g*rep + r uses KV head g, as repeat_kv orders them), over the whole buffer with a mask
#   that is causal and hides the rows at or beyond P+S.
# Measured against com.microsoft GroupQueryAttention, which does all of it in one kernel but
# reads the cache once per query head: 210 vs 525 us per layer at 1000 positions, one thread
# (bench/planner_levers.py --what attention; docs/benchmarks.md, "Planner"). The torch model the parity checks compare against keeps its
# own attention; `LLMGraph` only rewires the same modules for the trace.

EXPORT_DOMAIN = "gondola.export"  # placeholder domain of the ops rewritten after tracing
TENSOR_SCATTER_OPSET = 24


def rotary_tables(lm: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin [max_position_embeddings, head_dim/2] exactly as Qwen2RotaryEmbedding computes them
    (positions x inv_freq in float32, times attention_scaling); only the default RoPE is exported."""
    rope = lm.model.rotary_emb
    if getattr(rope, "rope_type", "default") != "default":
        raise ValueError(f"llm: rope_type {rope.rope_type!r} (config.json llm_config.rope_parameters) is not "
                         "exportable: the llm graph takes fixed cos/sin tables (default RoPE only)")
    positions = torch.arange(int(lm.config.max_position_embeddings), dtype=torch.float32)
    freqs = positions[:, None] * rope.inv_freq.float()[None, :]
    return freqs.cos() * rope.attention_scaling, freqs.sin() * rope.attention_scaling


class _RotaryEmbedding(torch.autograd.Function):
    """x [B,S,heads*D] rotated (rotate-half layout) at position_ids [B,S] -> com.microsoft RotaryEmbedding."""

    @staticmethod
    def forward(ctx, x, position_ids, cos, sin):
        b, s, width = x.shape
        d = 2 * cos.shape[1]
        h = x.reshape(b, s, width // d, d)
        c, sn = cos[position_ids][:, :, None], sin[position_ids][:, :, None]  # [B,S,1,D/2]
        x1, x2 = h[..., : d // 2], h[..., d // 2:]
        return torch.cat((x1 * c - x2 * sn, x2 * c + x1 * sn), dim=-1).reshape(b, s, width)

    @staticmethod
    def symbolic(g, x, position_ids, cos, sin):
        return g.op("com.microsoft::RotaryEmbedding", x, position_ids, cos, sin, interleaved_i=0)


class _KVWrite(torch.autograd.Function):
    """cache [B,kv,L,D] with rows start[b]..start[b]+S-1 replaced by new [B,kv,S,D] -> ONNX TensorScatter."""

    @staticmethod
    def forward(ctx, cache, new, start):
        b, kv, s, d = new.shape
        rows = (start[:, None] + torch.arange(s))[:, None, :, None].expand(b, kv, s, d)
        return cache.clone().scatter_(2, rows, new)

    @staticmethod
    def symbolic(g, cache, new, start):
        return g.op(f"{EXPORT_DOMAIN}::TensorScatter", cache, new, start, axis_i=2)


def finish_llm_graph(model: onnx.ModelProto) -> None:
    """The placeholder ops become ONNX TensorScatter, which needs opset 24 (the TorchScript exporter
    writes at most opset 20; the graph's other ops mean the same at 24)."""
    for node in model.graph.node:
        if node.domain == EXPORT_DOMAIN:
            node.domain = ""
    imports = [o for o in model.opset_import if o.domain != EXPORT_DOMAIN]
    for o in imports:
        if o.domain in ("", "ai.onnx"):
            o.version = max(o.version, TENSOR_SCATTER_OPSET)
    del model.opset_import[:]
    model.opset_import.extend(imports)
    model.ir_version = max(model.ir_version, 10)


# ---------------------------------------------------------------------------------------------
# Image encoders: onnxruntime's fused attention, and SAM2's constant position embedding.
#
# InternViT and Hiera attention trace to MatMul -> Softmax -> MatMul with the [N,heads,S,S] scores
# written out and read back (47 % of the int8 vision graph, 32 % of the int8 SAM2 encoder at one
# thread). Exported instead as one com.microsoft MultiHeadAttention over q/k/v [N,S,heads*D], which
# onnxruntime's CPU provider runs as a single kernel. Hiera also re-interpolates its position
# embedding (bicubic, 7x7 -> 256x256 at 1024 px) on every forward: a constant at the bundle's fixed
# image size, 19 % of the encoder as a Resize node; exported as that constant. Both apply only
# while the graph is traced; the torch model keeps its own code for the parity checks.


class _FusedAttention(torch.autograd.Function):
    """softmax(q k^T * scale) v over q [N,S,heads*D], k/v [N,L,heads*D] -> [N,S,heads*D]."""

    @staticmethod
    def forward(ctx, q, k, v, num_heads: int, scale: float):
        n, s, c = q.shape
        split = lambda t: t.reshape(n, t.shape[1], num_heads, c // num_heads).transpose(1, 2)  # noqa: E731
        w = torch.softmax((split(q) * scale) @ split(k).transpose(-2, -1), dim=-1)
        return (w @ split(v)).transpose(1, 2).reshape(n, s, c)

    @staticmethod
    def symbolic(g, q, k, v, num_heads: int, scale: float):
        return g.op("com.microsoft::MultiHeadAttention", q, k, v, num_heads_i=num_heads, scale_f=scale)


def _intern_attention_forward(self, x: torch.Tensor) -> torch.Tensor:
    """InternAttention.forward (export/gondola/intern_vit.py) with the fused attention."""
    b, n, c = x.shape
    q, k, v = self.heads(x)
    flat = lambda t: t.transpose(1, 2).reshape(b, n, c)  # noqa: E731
    x = _FusedAttention.apply(flat(q), flat(k), flat(v), self.num_heads, float(self.scale))
    return self.proj(x)


def _hiera_attention_forward(self, x: torch.Tensor) -> torch.Tensor:
    """sam2's MultiScaleAttention.forward with the fused attention (its sdpa uses scale 1/sqrt(D))."""
    from sam2.modeling.backbones.hieradet import do_pool

    B, H, W, _ = x.shape
    qkv = self.qkv(x).reshape(B, H * W, 3, self.num_heads, -1)
    q, k, v = torch.unbind(qkv, 2)
    if self.q_pool:
        q = do_pool(q.reshape(B, H, W, -1), self.q_pool)
        H, W = q.shape[1:3]
        q = q.reshape(B, H * W, self.num_heads, -1)
    d = q.shape[-1]
    x = _FusedAttention.apply(q.flatten(2), k.flatten(2), v.flatten(2), self.num_heads, float(d) ** -0.5)
    return self.proj(x.reshape(B, H, W, -1))


@contextmanager
def _patched(cls, name: str, value):
    saved = cls.__dict__[name]
    setattr(cls, name, value)
    try:
        yield
    finally:
        setattr(cls, name, saved)


@contextmanager
def image_encoder_export(graph: str, planner: nn.Module, dims: "ModelDims"):
    """What the `vision` and `sam2_encoder` graphs are traced with (see above); nothing for others."""
    with contextlib.ExitStack() as stack:
        if graph == "vision":
            from export.gondola.intern_vit import InternAttention

            stack.enter_context(_patched(InternAttention, "forward", _intern_attention_forward))
        elif graph == "sam2_encoder":
            from sam2.modeling.backbones.hieradet import MultiScaleAttention

            stack.enter_context(_patched(MultiScaleAttention, "forward", _hiera_attention_forward))
            trunk = planner.sam2_model.image_encoder.trunk
            stride = trunk.patch_embed.proj.stride
            hw = (dims.sam2_image_size // stride[0], dims.sam2_image_size // stride[1])
            with torch.no_grad():
                fixed = trunk._get_pos_embed(hw).detach().clone()
            original = trunk._get_pos_embed

            def pos_embed(size):
                return fixed if tuple(int(v) for v in size) == hw else original(size)
            trunk._get_pos_embed = pos_embed  # an instance attribute: dropped again below
            stack.callback(lambda: trunk.__dict__.pop("_get_pos_embed", None))
        yield


class LLMGraph(nn.Module):
    """The bundle's `llm`: Qwen2's decoder layers with the attention above over a KV cache buffer;
    returns the last position's logits, the post-norm hidden states of every position and the
    presents (the buffers with the new rows written). lm_head runs on the last row only: it is the
    only row greedy decoding reads, and over a ~1300-token prefill the full [1,S,V] logits would be
    ~0.8 GB and ~400 GFLOP at Sa2VA-1B size (torch's generate keeps only that row too)."""

    def __init__(self, planner: nn.Module):
        super().__init__()
        self.lm = planner.language_model
        cfg = self.lm.config
        if any(t != "full_attention" for t in getattr(cfg, "layer_types", None) or ()):
            raise ValueError("llm: sliding-window layers (config.json llm_config.use_sliding_window / layer_types) "
                             "are not exportable; the llm graph's attention is full causal attention")
        self.heads, self.kv_heads = int(cfg.num_attention_heads), int(cfg.num_key_value_heads)
        cos, sin = rotary_tables(self.lm)
        self.register_buffer("cos", cos, persistent=False)
        self.register_buffer("sin", sin, persistent=False)

    def forward(self, inputs_embeds, attention_mask, position_ids, *past):
        b, s, _ = inputs_embeds.shape
        kv, rep = self.kv_heads, self.heads // self.kv_heads
        start = attention_mask.sum(1) - s  # [B]: each row's past length P
        rows = torch.arange(past[0].shape[2])
        visible = rows[None, None, :] <= (start[:, None] + torch.arange(s)[None, :])[:, :, None]  # [B,S,L]
        mask = torch.zeros(visible.shape, dtype=inputs_embeds.dtype).masked_fill(~visible, float("-inf"))
        mask = mask[:, None, None]  # [B,1,1,S,L]: broadcast over KV heads and the group's query heads
        h, presents = inputs_embeds, []
        for i, layer in enumerate(self.lm.model.layers):
            a = layer.self_attn
            d = a.head_dim
            x = layer.input_layernorm(h)
            q = _RotaryEmbedding.apply(a.q_proj(x), position_ids, self.cos, self.sin)
            k = _RotaryEmbedding.apply(a.k_proj(x), position_ids, self.cos, self.sin)
            heads = lambda t: t.reshape(b, s, kv, d).transpose(1, 2)  # noqa: E731
            pk = _KVWrite.apply(past[2 * i], heads(k), start)
            pv = _KVWrite.apply(past[2 * i + 1], heads(a.v_proj(x)), start)
            qf = q.reshape(b, s, kv, rep, d).permute(0, 2, 3, 1, 4).reshape(b, kv, rep * s, d)
            w = torch.matmul(qf, pk.transpose(2, 3)) * a.scaling
            w = (w.reshape(b, kv, rep, s, -1) + mask).reshape(b, kv, rep * s, -1)
            out = torch.matmul(torch.softmax(w, dim=-1), pv)  # [B,kv,rep*S,D]
            out = out.reshape(b, kv, rep, s, d).permute(0, 3, 1, 2, 4).reshape(b, s, self.heads * d)
            h = h + a.o_proj(out)
            h = h + layer.mlp(layer.post_attention_layernorm(h))
            presents += [pk, pv]
        hidden = self.lm.model.norm(h)
        return (self.lm.lm_head(hidden[:, -1:, :]), hidden, *presents)


class LLMGraphConcat(nn.Module):
    """The `llm` traced with transformers' own attention (sdpa, the KV cache concatenated and
    repeated per query head, as format 1 bundles had it): the baseline bench/planner_levers.py
    measures LLMGraph against. Its past is exactly P rows and its presents P+S, so it cannot share
    one buffer between past and present, and its I/O is not the bundle's."""

    def __init__(self, planner: nn.Module):
        super().__init__()
        self.lm = planner.language_model
        self.num_layers = int(self.lm.config.num_hidden_layers)

    def forward(self, inputs_embeds, attention_mask, position_ids, *past):
        from transformers import DynamicCache

        cache = DynamicCache(ddp_cache_data=[(past[2 * i], past[2 * i + 1]) for i in range(self.num_layers)])
        out = self.lm.model(inputs_embeds=inputs_embeds, attention_mask=attention_mask, position_ids=position_ids,
                            cache=cache, use_cache=True)
        hidden = out.last_hidden_state
        presents = [t for layer in out.cache.layers for t in (layer.keys, layer.values)]
        return (self.lm.lm_head(hidden[:, -1:, :]), hidden, *presents)


class SegProjGraph(nn.Module):
    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        return self.planner.text_hidden_fcs(hidden_states)


class Sam2EncoderGraph(nn.Module):
    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, image: torch.Tensor):
        return tuple(self.planner.sam2_encode(image))


class Sam2DecoderGraph(nn.Module):
    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, image_embed, feat_s0, feat_s1, prompt_embeds):
        return tuple(self.planner.sam2_decode(image_embed, feat_s0, feat_s1, prompt_embeds))


WRAPPERS: dict[str, Callable[[nn.Module], nn.Module]] = {
    "vision": VisionGraph,
    "embed_tokens": EmbedTokensGraph,
    "llm": LLMGraph,
    "seg_proj": SegProjGraph,
    "sam2_encoder": Sam2EncoderGraph,
    "sam2_decoder": Sam2DecoderGraph,
}


def example_inputs(name: str, d: ModelDims, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Trace inputs: batch 2 everywhere; the LLM gets S=3 over P=4 in a 9-row cache buffer (S=1
    would bake in sdpa's single-query GQA branch of the concatenating baseline, see
    onnx_export_facts.md section 1)."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.randn(*shape, generator=g)  # noqa: E731
    if name == "vision":
        return (rand(2, 3, d.vision_image_size, d.vision_image_size),)
    if name == "embed_tokens":
        return (torch.randint(0, d.vocab_size, (2, 3), generator=g),)
    if name == "llm":
        b, s, p = 2, 3, 4
        past = [rand(b, d.num_kv_heads, p + s + 2, d.head_dim) for _ in range(2 * d.num_layers)]  # 2 spare rows
        mask = torch.ones(b, p + s, dtype=torch.int64)
        pos = torch.arange(p, p + s, dtype=torch.int64).unsqueeze(0).expand(b, s).contiguous()
        return (rand(b, s, d.hidden_size), mask, pos, *past)
    if name == "seg_proj":
        return (rand(2, d.hidden_size),)
    if name == "sam2_encoder":
        return (rand(2, 3, d.sam2_image_size, d.sam2_image_size),)
    if name == "sam2_decoder":
        c, e = d.sam2_hidden_dim, d.sam2_embed_size
        return (rand(2, c, e, e), rand(2, c // 8, 4 * e, 4 * e), rand(2, c // 4, 2 * e, 2 * e), rand(2, 1, c))
    raise KeyError(f"unknown graph {name!r}; the bundle's graphs are {PLANNER_GRAPHS}")


# ---------------------------------------------------------------------------------------------
# Saving


def _set_shape(value: onnx.ValueInfoProto, shape: tuple[Dim, ...]) -> None:
    dims = value.type.tensor_type.shape
    del dims.dim[:]
    for d in shape:
        dim = dims.dim.add()
        if isinstance(d, str):
            dim.dim_param = d
        else:
            dim.dim_value = int(d)


def stamp_io(model: onnx.ModelProto, spec: GraphSpec) -> None:
    """Write the contract's shapes onto the graph I/O (the exporter names some axes itself)."""
    for values, specs, kind in ((model.graph.input, spec.inputs, "input"), (model.graph.output, spec.outputs, "output")):
        names = [v.name for v in values]
        if names != [t.name for t in specs]:
            raise RuntimeError(f"{spec.name}: exported {kind}s are {names}, the bundle contract wants {[t.name for t in specs]}")
        for v, t in zip(values, specs):
            _set_shape(v, t.shape)


def weight_bytes(model: onnx.ModelProto | onnx.GraphProto) -> int:
    """Bytes of a graph's own initialisers (not its subgraphs'), whether inline or in external data."""
    graph = model.graph if isinstance(model, onnx.ModelProto) else model
    total = 0
    for init in graph.initializer:
        n = 1
        for d in init.dims:
            n *= d
        total += n * onnx.helper.tensor_dtype_to_np_dtype(init.data_type).itemsize
    return total


def save_graph(model: onnx.ModelProto, path: Path, external: bool | None = None) -> list[Path]:
    """Save one graph; returns every file written (the .onnx first, then its external data, if any)."""
    path = Path(path)
    data = path.with_name(path.name + ".data")
    for stale in (path, data):
        stale.unlink(missing_ok=True)
    if external is None:
        external = path.stem in ALWAYS_EXTERNAL or weight_bytes(model) > EXTERNAL_DATA_BYTES
    if external:
        onnx.save_model(model, str(path), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=data.name, size_threshold=1024)
        return [path, data] if data.exists() else [path]
    onnx.save_model(model, str(path))
    return [path]


@dataclass(frozen=True)
class ExportedGraph:
    name: str
    path: Path
    files: tuple[Path, ...]
    spec: GraphSpec
    seconds: float

    @property
    def size_bytes(self) -> int:
        return sum(f.stat().st_size for f in self.files)


def export_graph(name: str, planner: nn.Module, out_dir: Path, *, dims: ModelDims | None = None,
                 opset: int = 18, fused_attention: bool = True) -> ExportedGraph:
    """torch -> `out_dir/<name>.onnx` (fp32), with the contract's I/O names, dynamic axes and shapes.

    `fused_attention=False` traces the modules' own attention (sdpa with the KV repeat and a concatenated
    cache for the LLM, MatMul/Softmax/MatMul and the per-forward position-embedding Resize for the image
    encoders): the same numbers, slower graphs, and an `llm` whose presents cannot share the past's buffer;
    bench/planner_levers.py measures the difference."""
    import time

    t0 = time.perf_counter()
    dims = dims or model_dims(planner)
    spec = graph_spec(name, dims)
    wrapper = WRAPPERS[name](planner).eval()
    args = example_inputs(name, dims)
    if name == "llm" and not fused_attention:  # the concatenating baseline takes a past of exactly P rows
        p = args[1].shape[1] - args[0].shape[1]  # mask length - S
        args = args[:3] + tuple(t[:, :, :p] for t in args[3:])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # The exporter scatters >2 GB weights over one file per tensor next to its output: let it do so in
    # a scratch folder, then save once with a single external-data file.
    scratch = Path(tempfile.mkdtemp(prefix=f"{name}-", dir=out_dir))
    try:
        raw = scratch / f"{name}.onnx"
        if not fused_attention:
            attention = contextlib.nullcontext()
            if name == "llm":
                wrapper = LLMGraphConcat(planner).eval()
        else:
            attention = image_encoder_export(name, planner, dims)
        with torch.no_grad(), warnings.catch_warnings(), attention:
            warnings.simplefilter("ignore")  # TracerWarnings about Python control flow on shapes
            torch.onnx.export(wrapper, args, str(raw), input_names=spec.input_names, output_names=spec.output_names,
                              dynamic_axes=spec.dynamic_axes(), opset_version=opset, dynamo=False,
                              do_constant_folding=True)
        model = onnx.load(str(raw), load_external_data=True)
        if isinstance(wrapper, LLMGraph):
            finish_llm_graph(model)
        stamp_io(model, spec)
        files = save_graph(model, out_dir / f"{name}.onnx")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return ExportedGraph(name, files[0], tuple(files), spec, time.perf_counter() - t0)
