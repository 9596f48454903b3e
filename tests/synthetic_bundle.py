"""A small synthetic model bundle built with onnx.helper (no torch): every graph satisfies the
docs/bundle.md I/O contract, and its arithmetic is simple enough to mirror in numpy.

- tokenizer: a byte-level BPE trained here, with Sa2VA's special tokens and qwen stop tokens;
- vision: pixel_values reshaped to [N, T, 3*I*I/T] @ W;
- embed_tokens: Gather from a [V,H] table;
- llm: per layer a com.microsoft GroupQueryAttention (it keeps the llm contract of docs/bundle.md,
  writing the cache buffer in place, by another op than the exported graph's TensorScatter) over
  k/v = embeds @ Wk/Wv with a zero query, so its output at position t is the mean of the values at
  positions 0..t read from the cache it appends to in place; hidden_states = embeds +
  pos_table[position_ids] + the last layer's output (so a wrong or stale cache shows in the hidden
  state); logits [B,1,V] (the last position only, as the contract) = script[last position id] when
  the mask length and position_ids agree, else a one-hot on the `bad` token. `script[p]` is the
  next token after position p: the test scripts the generated text;
- seg_proj: hidden @ Ws;
- sam2_encoder: average pools of the image, 1x1 convs;
- sam2_decoder: base = prompt[:, :, :2] @ feat_s0 (as [B,2,M*M]) + mean(prompt @ image_embed) +
  mean(feat_s1); masks = [base, -base, base/2 + 0.1]; iou = their spatial means.
"""

from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from gondola_rt.bundle import ChatTemplate
from gondola_rt.planner.prompt import build_prompt

SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>",
           "<vp>", "</vp>"]
ACTIONS = ["grasp", "move grasped object", "rotate grasped object", "push down", "push forward", "release"]
TEMPLATE = {"name": "qwen_chat", "system": "<|im_start|>system\n{system}<|im_end|>\n",
            "instruction": "<|im_start|>user\n{input}<|im_end|>\n<|im_start|>assistant\n",
            "suffix": "<|im_end|>", "stop_words": ["<|im_end|>", "<|endoftext|>"]}
SAM2_MEAN = [0.484375, 0.455078125, 0.40625]
SAM2_STD = [0.228515625, 0.2236328125, 0.224609375]
OPSET = 17
F32 = TensorProto.FLOAT
I64 = TensorProto.INT64


@dataclass
class Dims:
    H: int = 16  # llm hidden
    L: int = 2  # layers
    kv: int = 2
    hd: int = 8  # kv * hd == H (the hidden state adds the attention output); GQA wants a multiple of 8
    I: int = 8  # vision image size
    T: int = 4  # image tokens per view
    J: int = 64  # sam2 image size
    C: int = 16  # sam2 hidden dim
    max_pos: int = 512
    max_views: int = 5

    @property
    def E(self) -> int:
        return self.J // 16


CORPUS = [
    "You are a skilled assistant for robot task planning in tabletop environments. You can perform the "
    "following actions: grasp, move grasped object, rotate grasped object, push down, push forward, and release.",
    "Task: put the red cube in the blue bowl. Task: push the yellow button. Task: open the drawer.",
    "You have completed the following action plans: grasp the red cube, move the grasped object to blue bowl.",
    "Please generate the next action plan. user assistant system",
    "Grasp the red cube. Move the grasped object to the blue bowl. Push down the yellow button. Release.",
    "Push forward the green block to the white target. Rotate the grasped object. Move the grasped object up.",
] * 5


def make_tokenizer():
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=420, special_tokens=SPECIAL, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(CORPUS, trainer)
    return tok


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _save(model: onnx.ModelProto, path: Path) -> None:
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def _model(nodes, name, inputs, outputs, inits) -> onnx.ModelProto:
    g = helper.make_graph(nodes, name, inputs, outputs, [numpy_helper.from_array(v, k) for k, v in inits.items()])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET), helper.make_opsetid("com.microsoft", 1)], producer_name="synthetic_bundle")
    m.ir_version = 8
    return m


def _vi(name: str, elem: int, shape: Sequence) -> onnx.ValueInfoProto:
    return helper.make_tensor_value_info(name, elem, list(shape))


def _i64(*v: int) -> np.ndarray:
    return np.asarray(v, np.int64)


@dataclass
class Weights:
    vision: np.ndarray
    table: np.ndarray
    wk: list[np.ndarray]
    wv: list[np.ndarray]
    pos: np.ndarray
    script: np.ndarray  # [max_pos, V] logits by position
    bad: np.ndarray  # [V]
    seg: np.ndarray
    conv_embed: np.ndarray  # [C,3]
    conv_s0: np.ndarray  # [C/8,3]
    conv_s1: np.ndarray  # [C/4,3]


def make_weights(d: Dims, V: int, seed: int = 0, bad_token: int = 0) -> Weights:
    r = np.random.default_rng(seed)
    f = lambda *s: r.standard_normal(s).astype(np.float32)  # noqa: E731
    script = (0.01 * f(d.max_pos, V)).astype(np.float32)
    bad = np.zeros(V, np.float32)
    bad[bad_token] = 100.0
    return Weights(
        vision=f(3 * d.I * d.I // d.T, d.H) * np.float32(0.1), table=f(V, d.H), wk=[f(d.H, d.kv * d.hd) for _ in range(d.L)],
        wv=[f(d.H, d.kv * d.hd) for _ in range(d.L)], pos=f(d.max_pos, d.H) * np.float32(0.1), script=script, bad=bad,
        seg=f(d.H, d.C), conv_embed=f(d.C, 3), conv_s0=f(d.C // 8, 3), conv_s1=f(d.C // 4, 3),
    )


def set_script(w: Weights, start: int, tokens: Sequence[int], then: int | None = None) -> None:
    """Logits at position start+i pick tokens[i]; after the script, `then` (if given)."""
    V = w.script.shape[1]
    for i, t in enumerate(tokens):
        w.script[start + i] = 0
        w.script[start + i, t] = 10.0
    if then is not None:
        w.script[start + len(tokens):] = 0
        w.script[start + len(tokens):, then] = 10.0
    assert w.script.shape[1] == V


# ----------------------------------------------------------------------------------------------
# graphs


def vision_graph(d: Dims, w: Weights) -> onnx.ModelProto:
    nodes = [helper.make_node("Reshape", ["pixel_values", "shape"], ["flat"]),
             helper.make_node("MatMul", ["flat", "W"], ["image_features"])]
    return _model(nodes, "vision", [_vi("pixel_values", F32, ["N", 3, d.I, d.I])],
                  [_vi("image_features", F32, ["N", d.T, d.H])], {"shape": _i64(0, d.T, -1), "W": w.vision})


def embed_graph(d: Dims, w: Weights) -> onnx.ModelProto:
    nodes = [helper.make_node("Gather", ["table", "input_ids"], ["inputs_embeds"], axis=0)]
    return _model(nodes, "embed_tokens", [_vi("input_ids", I64, ["B", "S"])],
                  [_vi("inputs_embeds", F32, ["B", "S", d.H])], {"table": w.table})


def llm_graph(d: Dims, w: Weights) -> onnx.ModelProto:
    V = w.script.shape[1]
    n, inits = [], {"one": _i64(1), "zero": np.zeros((), np.float32), "pos": w.pos, "script": w.script, "bad": w.bad,
                    "last_start": _i64(-1), "last_end": _i64(1 << 62), "seq_axis": _i64(1)}
    ins = [_vi("inputs_embeds", F32, ["B", "S", d.H]), _vi("attention_mask", I64, ["B", "P+S"]),
           _vi("position_ids", I64, ["B", "S"])]
    outs = [_vi("logits", F32, ["B", 1, V]), _vi("hidden_states", F32, ["B", "S", d.H])]
    n += [helper.make_node("ReduceSum", ["attention_mask", "one"], ["mask_sum"], keepdims=0),
          helper.make_node("Sub", ["mask_sum", "one"], ["seqlens_k64"]),
          helper.make_node("Cast", ["seqlens_k64"], ["seqlens_k"], to=TensorProto.INT32),
          helper.make_node("Shape", ["attention_mask"], ["mask_len"], start=1, end=2),
          helper.make_node("Squeeze", ["mask_len"], ["total64"]),
          helper.make_node("Cast", ["total64"], ["total"], to=TensorProto.INT32)]
    for i in range(d.L):
        inits[f"Wkey{i}"], inits[f"Wvalue{i}"] = w.wk[i], w.wv[i]
        for kind in ("key", "value"):
            ins.append(_vi(f"past_key_values.{i}.{kind}", F32, ["B", d.kv, "L", d.hd]))
            outs.append(_vi(f"present.{i}.{kind}", F32, ["B", d.kv, "L", d.hd]))
            n.append(helper.make_node("MatMul", ["inputs_embeds", f"W{kind}{i}"], [f"{kind}{i}"]))
        n += [helper.make_node("Mul", [f"key{i}", "zero"], [f"query{i}"]),
              helper.make_node("GroupQueryAttention",
                               [f"query{i}", f"key{i}", f"value{i}", f"past_key_values.{i}.key",
                                f"past_key_values.{i}.value", "seqlens_k", "total"],
                               [f"attn{i}", f"present.{i}.key", f"present.{i}.value"], domain="com.microsoft",
                               num_heads=d.kv, kv_num_heads=d.kv)]
    n += [
        helper.make_node("Gather", ["pos", "position_ids"], ["pos_e"], axis=0),
        helper.make_node("Add", ["inputs_embeds", "pos_e"], ["h1"]),
        helper.make_node("Add", ["h1", f"attn{d.L - 1}"], ["hidden_states"]),
        # consistency: mask length == last position + 1
        helper.make_node("ReduceMax", ["position_ids"], ["last_pos"], keepdims=0),
        helper.make_node("Reshape", ["last_pos", "one"], ["last_pos1"]),
        helper.make_node("Add", ["last_pos1", "one"], ["want_len"]),
        helper.make_node("Equal", ["mask_len", "want_len"], ["ok"]),
        helper.make_node("Slice", ["position_ids", "last_start", "last_end", "seq_axis"], ["last_ids"]),
        helper.make_node("Gather", ["script", "last_ids"], ["scripted"], axis=0),
        helper.make_node("Where", ["ok", "scripted", "bad"], ["logits"]),
    ]
    return _model(n, "llm", ins, outs, inits)


def seg_graph(d: Dims, w: Weights) -> onnx.ModelProto:
    return _model([helper.make_node("MatMul", ["hidden_states", "W"], ["prompt_embeds"])], "seg_proj",
                  [_vi("hidden_states", F32, ["N", d.H])], [_vi("prompt_embeds", F32, ["N", d.C])], {"W": w.seg})


def _feats_vi(d: Dims, batch: str) -> list:
    E = d.E
    return [_vi("image_embed", F32, [batch, d.C, E, E]), _vi("feat_s0", F32, [batch, d.C // 8, 4 * E, 4 * E]),
            _vi("feat_s1", F32, [batch, d.C // 4, 2 * E, 2 * E])]


def sam2_encoder_graph(d: Dims, w: Weights) -> onnx.ModelProto:
    n, inits = [], {}
    for out, k, W in (("image_embed", 16, w.conv_embed), ("feat_s0", 4, w.conv_s0), ("feat_s1", 8, w.conv_s1)):
        inits[f"{out}_w"] = W[:, :, None, None]
        n += [helper.make_node("AveragePool", ["image"], [f"{out}_pool"], kernel_shape=[k, k], strides=[k, k]),
              helper.make_node("Conv", [f"{out}_pool", f"{out}_w"], [out])]
    return _model(n, "sam2_encoder", [_vi("image", F32, ["N", 3, d.J, d.J])], _feats_vi(d, "N"), inits)


def sam2_decoder_graph(d: Dims) -> onnx.ModelProto:
    E, M = d.E, 4 * d.E
    n = [
        helper.make_node("Slice", ["prompt_embeds", "s_start", "s_end", "s_axis"], ["w2"]),
        helper.make_node("Reshape", ["feat_s0", "s0shape"], ["s0f"]),
        helper.make_node("MatMul", ["w2", "s0f"], ["base_f"]),
        helper.make_node("Reshape", ["base_f", "mshape"], ["base0"]),
        helper.make_node("Reshape", ["image_embed", "eshape"], ["ef"]),
        helper.make_node("MatMul", ["prompt_embeds", "ef"], ["pe"]),
        helper.make_node("ReduceMean", ["pe"], ["pe_m"], axes=[1, 2], keepdims=1),
        helper.make_node("Unsqueeze", ["pe_m", "ax3"], ["pe_m4"]),
        helper.make_node("ReduceMean", ["feat_s1"], ["s1_m"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Add", ["base0", "pe_m4"], ["base1"]),
        helper.make_node("Add", ["base1", "s1_m"], ["base"]),
        helper.make_node("Neg", ["base"], ["neg"]),
        helper.make_node("Mul", ["base", "half"], ["halfb"]),
        helper.make_node("Add", ["halfb", "tenth"], ["third"]),
        helper.make_node("Concat", ["base", "neg", "third"], ["low_res_masks"], axis=1),
        helper.make_node("ReduceMean", ["low_res_masks"], ["iou_predictions"], axes=[2, 3], keepdims=0),
    ]
    inits = {"s_start": _i64(0), "s_end": _i64(2), "s_axis": _i64(2), "s0shape": _i64(0, d.C // 8, M * M),
             "mshape": _i64(0, 1, M, M), "eshape": _i64(0, d.C, E * E), "ax3": _i64(3),
             "half": np.float32([0.5]), "tenth": np.float32([0.1])}
    return _model(n, "sam2_decoder", _feats_vi(d, "B") + [_vi("prompt_embeds", F32, ["B", 1, d.C])],
                  [_vi("low_res_masks", F32, ["B", 3, M, M]), _vi("iou_predictions", F32, ["B", 3])], inits)


# ----------------------------------------------------------------------------------------------
# numpy mirror of the graphs


def np_vision(d: Dims, w: Weights, pix: np.ndarray) -> np.ndarray:
    return pix.reshape(pix.shape[0], d.T, -1) @ w.vision


def np_sam2_encoder(d: Dims, w: Weights, img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    def pool_conv(k, W):
        n, c, h, ww = img.shape
        p = img.reshape(n, c, h // k, k, ww // k, k).mean(axis=(3, 5))
        return np.einsum("oc,nchw->nohw", W, p)
    return pool_conv(16, w.conv_embed), pool_conv(4, w.conv_s0), pool_conv(8, w.conv_s1)


def np_sam2_decoder(d: Dims, emb, s0, s1, prompts) -> tuple[np.ndarray, np.ndarray]:
    B, M = prompts.shape[0], 4 * d.E
    base = (prompts[:, :, :2] @ s0.reshape(B, d.C // 8, M * M)).reshape(B, 1, M, M)
    base = base + (prompts @ emb.reshape(B, d.C, -1)).mean(axis=(1, 2))[:, None, None, None]
    base = base + s1.mean(axis=(1, 2, 3))[:, None, None, None]
    masks = np.concatenate([base, -base, base * 0.5 + 0.1], axis=1)
    return masks, masks.mean(axis=(2, 3))


def np_hidden(d: Dims, w: Weights, embeds_all: np.ndarray, t: int) -> np.ndarray:
    """Hidden state at position t given all input embeddings [N,H] up to and including t."""
    e = embeds_all[: t + 1]
    v = (e @ w.wv[d.L - 1]).reshape(t + 1, d.kv, d.hd).mean(axis=0).reshape(-1)
    return e[t] + w.pos[t] + v


# ----------------------------------------------------------------------------------------------
# the bundle


@dataclass
class Synthetic:
    root: Path
    dims: Dims
    weights: Weights
    tokenizer: Any
    manifest: dict
    special: dict[str, int] = field(default_factory=dict)

    def prompt_ids(self, instruction: str, history: str, views: int) -> list[int]:
        m = self.manifest
        ct = m["chat_template"]
        tmpl = ChatTemplate(ct["name"], ct["instruction"], tuple(ct["stop_words"]), ct["system"], ct["suffix"])
        text = build_prompt(instruction, history, num_views=views, num_image_tokens=self.dims.T,
                            actions=m["actions"], template=tmpl)
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def encode(self, text: str) -> list[int]:
        return self.tokenizer.encode(text, add_special_tokens=False).ids

    def script(self, instruction: str, history: str, views: int, text: str, *, stop: bool = True,
               then: int | None = None) -> list[int]:
        """Make the llm generate `text` (then the stop token) for this prompt; rewrites llm.onnx + manifest."""
        start = len(self.prompt_ids(instruction, history, views)) - 1
        toks = self.encode(text) + ([self.special["<|im_end|>"]] if stop else [])
        set_script(self.weights, start, toks, then)
        self.write_graph("llm", llm_graph(self.dims, self.weights))
        return toks

    def write_graph(self, name: str, model: onnx.ModelProto) -> None:
        _save(model, self.root / f"{name}.onnx")
        self.manifest["graphs"][name]["sha256"] = _sha(self.root / f"{name}.onnx")
        self.write_manifest()

    def write_manifest(self, manifest: dict | None = None) -> None:
        (self.root / "manifest.json").write_text(json.dumps(self.manifest if manifest is None else manifest, indent=1))


def _io(model: onnx.ModelProto) -> tuple[list, list]:
    def spec(vi):
        t = vi.type.tensor_type
        dt = {F32: "float32", I64: "int64"}[t.elem_type]
        return {"name": vi.name, "dtype": dt,
                "shape": [x.dim_param if x.dim_param else x.dim_value for x in t.shape.dim]}
    return [spec(v) for v in model.graph.input], [spec(v) for v in model.graph.output]


def build(root: Path, *, dims: Dims | None = None, seed: int = 0,
          mutate: Callable[[dict], None] | None = None) -> Synthetic:
    """Write a complete synthetic bundle under `root`; `mutate(manifest)` edits the manifest first."""
    d = dims or Dims()
    root.mkdir(parents=True, exist_ok=True)
    tok = make_tokenizer()
    tok.save(str(root / "tokenizer.json"))
    V = tok.get_vocab_size()
    special = {t: tok.token_to_id(t) for t in SPECIAL}
    bad = tok.token_to_id("!") if tok.token_to_id("!") is not None else 20
    w = make_weights(d, V, seed, bad_token=bad)
    models = {"vision": vision_graph(d, w), "embed_tokens": embed_graph(d, w), "llm": llm_graph(d, w),
              "seg_proj": seg_graph(d, w), "sam2_encoder": sam2_encoder_graph(d, w), "sam2_decoder": sam2_decoder_graph(d)}
    graphs = {}
    for name, model in models.items():
        _save(model, root / f"{name}.onnx")
        ins, outs = _io(model)
        graphs[name] = {"file": f"{name}.onnx", "sha256": _sha(root / f"{name}.onnx"), "precision": "fp32",
                        "external_data": [], "inputs": ins, "outputs": outs}
    (root / "parity.json").write_text("{}\n")
    manifest = {
        "format": "gondola-bundle", "format_version": 2, "created_by": "tests/synthetic_bundle.py",
        "source": {"checkpoint": "synthetic", "config_sha256": "0" * 64}, "quant": "fp32", "graphs": graphs,
        "tokenizer": {"file": "tokenizer.json", "sha256": _sha(root / "tokenizer.json")},
        "special_tokens": {k: special[k] for k in ("[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>")},
        "chat_template": copy.deepcopy(TEMPLATE),
        "stop_token_ids": [special["<|im_end|>"], special["<|endoftext|>"]],
        "llm": {"num_layers": d.L, "num_kv_heads": d.kv, "head_dim": d.hd, "hidden_size": d.H, "vocab_size": V},
        "vision": {"image_size": d.I, "num_image_tokens": d.T, "max_llm_views": d.max_views,
                   "mean": [0.485, 0.456, 0.406], "std": [0.229, 0.224, 0.225], "resample": "bicubic"},
        "sam2": {"image_size": d.J, "hidden_dim": d.C, "embed_size": d.E, "mask_size": 4 * d.E,
                 "mean": SAM2_MEAN, "std": SAM2_STD, "resample": "bicubic"},
        "actions": list(ACTIONS),
        "parity": "parity.json",
    }
    if mutate is not None:
        mutate(manifest)
    s = Synthetic(root, d, w, tok, manifest, special)
    s.write_manifest()
    return s
