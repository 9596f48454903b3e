"""Parity of the exported graphs: ONNX fp32 against torch, and quantised graphs against fp32.

Every figure is computed on fixed, seeded inputs, so two exports of one checkpoint report the same
numbers. fp32 ONNX must match torch to float rounding: outside tolerance the export fails. A
quantised graph is reported against torch fp32 and fails only on gross breakage (see TOLERANCES).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from export.onnx_graphs import ModelDims
from gondola_rt.bundle import PLANNER_GRAPHS

# ---------------------------------------------------------------------------------------------
# The tolerance table: TOLERANCES[precision][graph] = {metric: (op, bound)}. Metrics:
#   max_abs       max |onnx - torch| over every output of every case (reported)
#   rel_max_abs   that error divided by max |torch| of the same output
#   cosine        the smallest cosine similarity (float64, flattened) over outputs and cases
#   mask_iou      the smallest IoU of `logit > 0` masks (each of the 3 masks of every batch row)
#   top1          teacher-forced greedy: share of steps whose ONNX argmax is torch's token
#   prefix        free-running greedy: share of torch's tokens the ONNX loop reproduces before it diverges
#   logits_cosine cosine of the LLM's last-position logits over all teacher-forced steps
# Every graph is graded against torch fp32 on the same inputs; a metric missing from a row is reported only.
#
# fp32 rows fail the export: ONNX fp32 must equal torch to float rounding (measured 1e-7..5e-6
# relative, onnx_export_facts.md sections 1 and 4); the bounds leave a wide margin over that.
#
# Quantised rows are floors against gross breakage only. On RANDOM weights logits are nearly flat and
# features have no structure, so quantisation noise flips argmaxes and mask pixels that a trained
# model would keep (facts section 3: a random 0.5B LLM gives int8 logits cosine 0.996, int4 0.880 with
# top-1 9/24). A broken quantiser (wrong scales, a dropped node) lands near cosine 0, far below these.
# Judge real quality on a trained checkpoint with the reported figures.
_FP32 = {
    "vision": {"rel_max_abs": ("<=", 1e-4), "cosine": (">=", 0.99999)},
    "embed_tokens": {"rel_max_abs": ("<=", 1e-6), "cosine": (">=", 0.999999)},
    "llm": {"rel_max_abs": ("<=", 1e-4), "cosine": (">=", 0.99999), "top1": (">=", 0.9)},
    "seg_proj": {"rel_max_abs": ("<=", 1e-4), "cosine": (">=", 0.99999)},
    "sam2_encoder": {"rel_max_abs": ("<=", 1e-4), "cosine": (">=", 0.99999), "mask_iou": (">=", 0.99)},
    "sam2_decoder": {"rel_max_abs": ("<=", 1e-4), "cosine": (">=", 0.99999), "mask_iou": (">=", 0.99)},
}
_INT8_FEATURES = {"cosine": (">=", 0.9), "mask_iou": (">=", 0.5)}
TOLERANCES: dict[str, dict[str, dict[str, tuple[str, float]]]] = {
    "fp32": _FP32,
    "int8": {"vision": {"cosine": (">=", 0.9)}, "sam2_encoder": _INT8_FEATURES,
             "llm": {"logits_cosine": (">=", 0.9)}},
    "int4": {"llm": {"logits_cosine": (">=", 0.7)}},
    "fp16": {g: {"cosine": (">=", 0.99)} for g in PLANNER_GRAPHS if g != "llm"}
            | {"llm": {"logits_cosine": (">=", 0.99)}, "sam2_encoder": {"cosine": (">=", 0.99), "mask_iou": (">=", 0.8)},
               "sam2_decoder": {"cosine": (">=", 0.99), "mask_iou": (">=", 0.8)}},
}
# Graphs that keep fp32 inside a quantised bundle are graded on the fp32 row.

LLM_NEW_TOKENS = 12  # greedy steps compared (the first 3 decode steps are also compared tensor by tensor)


class ParityError(RuntimeError):
    """An exported graph is outside its tolerance; the message names graph, metric, value and bound."""


@dataclass
class Check:
    graph: str
    precision: str
    metric: str
    value: float
    op: str | None = None  # None: reported only
    bound: float | None = None
    fatal: bool = False  # a failed fatal check fails the export
    against: str = "torch fp32"

    @property
    def ok(self) -> bool:
        if self.op is None or self.bound is None:
            return bool(np.isfinite(self.value))
        if not np.isfinite(self.value):
            return False
        return self.value <= self.bound if self.op == "<=" else self.value >= self.bound

    def describe(self) -> str:
        bound = f"{self.op} {self.bound:g}" if self.op else "(reported)"
        return f"{self.graph} [{self.precision}] {self.metric} = {self.value:.6g}, tolerance {bound} ({self.against})"


@dataclass
class ParityReport:
    quant: str
    checks: list[Check] = field(default_factory=list)
    details: dict[str, dict] = field(default_factory=dict)
    skipped: bool = False

    @property
    def failures(self) -> list[Check]:
        return [c for c in self.checks if c.fatal and not c.ok]

    def extend(self, other: "ParityReport") -> None:
        self.checks.extend(other.checks)
        for k, v in other.details.items():
            self.details.setdefault(k, {}).update(v)

    def raise_on_failure(self) -> None:
        bad = self.failures
        if bad:
            lines = "\n  ".join(c.describe() for c in bad)
            raise ParityError(f"parity failed for {len(bad)} check(s):\n  {lines}")

    def to_json(self) -> dict:
        return {
            "quant": self.quant,
            "skipped": self.skipped,
            "ok": not self.failures,
            "tolerances": TOLERANCES,
            "checks": [_finite(dict(asdict(c), ok=c.ok)) for c in self.checks],
            "details": _finite(self.details),
        }

    def write(self, path: Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2, sort_keys=False) + "\n")

    def table(self) -> str:
        """One row per figure; every figure compares ONNX with torch fp32 on the same inputs."""
        rows = [("graph", "precision", "metric", "value", "tolerance", "status")]
        for c in self.checks:
            tol = f"{c.op} {c.bound:g}" if c.op else "-"
            status = ("ok" if c.op else "-") if c.ok else ("FAIL" if c.fatal else "nan")
            rows.append((c.graph, c.precision, c.metric, f"{c.value:.6g}", tol, status))
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        fmt = "  ".join(f"{{:<{w}}}" for w in widths)
        out = [fmt.format(*rows[0]), fmt.format(*("-" * w for w in widths))]
        out += [fmt.format(*r) for r in rows[1:]]
        return "\n".join(out)


def _finite(value):
    """JSON has no NaN/inf: write them as null."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# Metrics


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, np.float64).ravel()
    b = np.asarray(b, np.float64).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0.0 and nb == 0.0:
        return 1.0
    if na == 0.0 or nb == 0.0:
        return 0.0
    return float(a @ b / (na * nb))


def max_abs(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))) if np.size(a) else 0.0


def rel_max_abs(a: np.ndarray, ref: np.ndarray) -> float:
    scale = float(np.max(np.abs(ref))) if np.size(ref) else 0.0
    return max_abs(a, ref) / max(scale, 1e-12)


def mask_iou(a_logits: np.ndarray, b_logits: np.ndarray) -> float:
    """The smallest IoU over masks [B,K,h,w] thresholded at logit > 0 (two empty masks agree: 1)."""
    a = np.asarray(a_logits) > 0
    b = np.asarray(b_logits) > 0
    inter = np.logical_and(a, b).sum(axis=(-2, -1))
    union = np.logical_or(a, b).sum(axis=(-2, -1))
    iou = np.where(union == 0, 1.0, inter / np.maximum(union, 1))
    return float(iou.min())


class _Accumulator:
    """Worst-case figures over the outputs and cases of one graph, plus a per-output breakdown."""

    def __init__(self) -> None:
        self.rel = 0.0
        self.abs = 0.0
        self.cos = 1.0
        self.per_output: dict[str, dict[str, float]] = {}

    def add(self, label: str, got: np.ndarray, ref: np.ndarray) -> None:
        if got.shape != ref.shape:
            raise ParityError(f"{label}: ONNX output has shape {got.shape}, torch has {ref.shape}")
        r, a, c = rel_max_abs(got, ref), max_abs(got, ref), cosine(got, ref)
        self.rel, self.abs, self.cos = max(self.rel, r), max(self.abs, a), min(self.cos, c)
        slot = self.per_output.setdefault(label, {"max_abs": 0.0, "rel_max_abs": 0.0, "cosine": 1.0})
        slot["max_abs"] = max(slot["max_abs"], a)
        slot["rel_max_abs"] = max(slot["rel_max_abs"], r)
        slot["cosine"] = min(slot["cosine"], c)


# ---------------------------------------------------------------------------------------------
# References: torch outputs on fixed inputs, computed once and reused for every precision.


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(torch.float32).cpu().numpy() if t.is_floating_point() else t.detach().cpu().numpy()


@dataclass
class LLMReference:
    prompt_ids: list[int]
    tokens: list[int]  # torch's greedy tokens, one per step
    embeds: list[np.ndarray]  # the input embeddings of step k: [1,S_k,H] (prompt, then one token each)
    logits: list[np.ndarray]  # [1,1,V] per step: the last position's, what the `llm` graph returns
    hidden: list[np.ndarray]  # [1,S_k,H] per step
    presents: list[list[np.ndarray]]  # per step, flat k/v per layer
    chunk_split: int  # the prompt is also fed as two chunks split here


@dataclass
class References:
    dims: ModelDims
    vision_in: np.ndarray  # [2,3,I,I]; the first row alone is the N=1 case (torch rows are independent)
    vision_out: np.ndarray
    embed_in: np.ndarray
    embed_out: np.ndarray
    seg_in: list[np.ndarray]
    seg_out: list[np.ndarray]
    sam_images: np.ndarray  # [3,3,J,J]; the first row alone is the N=1 case
    sam_feats: tuple[np.ndarray, np.ndarray, np.ndarray]  # torch encoder outputs of all three
    sam_prompts: np.ndarray  # [3,1,C] (seg_proj of random hidden states)
    sam_dec_out: dict[int, tuple[np.ndarray, np.ndarray]]  # batch -> torch masks, iou
    llm: LLMReference
    embed: Callable[[int], np.ndarray]  # one token id -> its torch input embedding [1,1,H]


def _llm_reference(planner: nn.Module, prompt_ids: Sequence[int], new_tokens: int) -> LLMReference:
    from transformers import DynamicCache

    lm = planner.language_model
    ids = torch.tensor([list(prompt_ids)], dtype=torch.int64)
    cache = DynamicCache()
    step_embeds, step_logits, step_hidden, step_presents, tokens = [], [], [], [], []
    embeds = planner.embed_tokens(ids)
    past = 0
    for _ in range(new_tokens):
        s = embeds.shape[1]
        mask = torch.ones(1, past + s, dtype=torch.int64)
        pos = torch.arange(past, past + s, dtype=torch.int64).unsqueeze(0)
        out = lm(inputs_embeds=embeds, attention_mask=mask, position_ids=pos, cache=cache, use_cache=True,
                 output_hidden_states=True, logits_to_keep=1)  # the last row only, as generate and the graph
        cache = out.cache
        step_embeds.append(_np(embeds))
        step_logits.append(_np(out.logits))
        step_hidden.append(_np(out.hidden_states[-1]))
        step_presents.append([_np(t) for layer in cache.layers for t in (layer.keys, layer.values)])
        token = int(out.logits[0, -1].argmax())
        tokens.append(token)
        past += s
        embeds = planner.embed_tokens(torch.tensor([[token]], dtype=torch.int64))
    return LLMReference(list(prompt_ids), tokens, step_embeds, step_logits, step_hidden, step_presents,
                        chunk_split=max(1, len(prompt_ids) // 2))


@torch.no_grad()
def torch_references(planner: nn.Module, dims: ModelDims, prompt_ids: Sequence[int] | None = None,
                     seed: int = 1234) -> References:
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    d = dims
    # torch runs each batch once (the expensive part on a real-size model); ONNX runs it whole and
    # as its first row, which checks the dynamic batch axis too.
    vision_in = rand(2, 3, d.vision_image_size, d.vision_image_size)
    vision_out = planner.extract_feature(vision_in)
    embed_in = torch.randint(0, d.vocab_size, (2, 7), generator=g)
    embed_in[0, 0], embed_in[1, -1] = 0, d.vocab_size - 1  # both ends of the table
    embed_out = planner.embed_tokens(embed_in)
    seg_in = [rand(n, d.hidden_size) for n in (1, 3)]
    seg_out = [planner.text_hidden_fcs(x) for x in seg_in]
    images = rand(3, 3, d.sam2_image_size, d.sam2_image_size)
    feats3 = tuple(planner.sam2_encode(images))
    prompts = planner.text_hidden_fcs(rand(3, d.hidden_size) * 2.0).reshape(3, 1, -1)
    dec = {b: tuple(planner.sam2_decode(*(f[:b] for f in feats3), prompts[:b])) for b in (1, 3)}
    if prompt_ids is None or len(prompt_ids) < 2:
        prompt_ids = torch.randint(0, d.vocab_size, (24,), generator=g).tolist()
    llm = _llm_reference(planner, prompt_ids, LLM_NEW_TOKENS)
    return References(
        dims=d,
        vision_in=_np(vision_in), vision_out=_np(vision_out),
        embed_in=_np(embed_in), embed_out=_np(embed_out),
        seg_in=[_np(x) for x in seg_in], seg_out=[_np(x) for x in seg_out],
        sam_images=_np(images),
        sam_feats=tuple(_np(t) for t in feats3),
        sam_prompts=_np(prompts),
        sam_dec_out={b: tuple(_np(t) for t in v) for b, v in dec.items()},
        llm=llm,
        embed=lambda token: _np(planner.embed_tokens(torch.tensor([[token]], dtype=torch.int64))),
    )


# ---------------------------------------------------------------------------------------------
# ONNX side


def session(path: Path, threads: int | None = None) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # the llm runs here on copies of its cache, which TensorScatter warns about per call
    if threads:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])


def _run(sess: ort.InferenceSession, feeds: Mapping[str, np.ndarray]) -> list[np.ndarray]:
    return sess.run(None, dict(feeds))


@dataclass
class LLMRun:
    logits: list[np.ndarray]
    hidden: list[np.ndarray]
    presents: list[list[np.ndarray]]
    top1: float
    prefix: float
    chunk_logits: np.ndarray  # [1,1,V] after the second chunk when the prompt is fed in two pieces
    chunk_hidden: np.ndarray  # [1,S-split,H]: the second chunk's hidden states


def _llm_step(sess, d: ModelDims, embeds: np.ndarray, past: list[np.ndarray], start: int) -> list[np.ndarray]:
    """One call at positions start..start+S-1 over cache buffers `past` (docs/bundle.md, "llm");
    the presents come back as new arrays of the buffers' length."""
    b, s = embeds.shape[:2]
    feeds = {"inputs_embeds": embeds.astype(np.float32),
             "attention_mask": np.ones((b, start + s), np.int64),
             "position_ids": np.arange(start, start + s, dtype=np.int64)[None].repeat(b, 0)}
    for i in range(d.num_layers):
        feeds[f"past_key_values.{i}.key"] = past[2 * i]
        feeds[f"past_key_values.{i}.value"] = past[2 * i + 1]
    return _run(sess, feeds)


def run_llm(sess, d: ModelDims, ref: LLMReference, embed: Callable[[int], np.ndarray]) -> LLMRun:
    """Teacher-forced over torch's tokens (tensor comparison, top-1), then free-running (prefix).
    The cache buffers hold every position of the run plus 3 spare rows (which must not matter)."""
    total = sum(e.shape[1] for e in ref.embeds) + 3
    empty = [np.zeros((1, d.num_kv_heads, total, d.head_dim), np.float32) for _ in range(2 * d.num_layers)]
    logits, hidden, presents = [], [], []
    past, start = empty, 0
    for emb in ref.embeds:
        out = _llm_step(sess, d, emb, past, start)
        start += emb.shape[1]
        logits.append(out[0]), hidden.append(out[1]), presents.append([t[:, :, :start] for t in out[2:]])
        past = out[2:]
    top1 = float(np.mean([int(lg[0, -1].argmax()) == t for lg, t in zip(logits, ref.tokens)]))
    # free run: its own tokens from the prompt on
    past, emb, same, start = empty, ref.embeds[0], 0, 0
    for t_ref in ref.tokens:
        out = _llm_step(sess, d, emb, past, start)
        past, start = out[2:], start + emb.shape[1]
        token = int(out[0][0, -1].argmax())
        if token != t_ref:
            break
        same += 1
        emb = embed(token)
    # the prompt in two chunks: the second chunk runs with S>1 over P>0
    k = ref.chunk_split
    first = _llm_step(sess, d, ref.embeds[0][:, :k], empty, 0)
    second = _llm_step(sess, d, ref.embeds[0][:, k:], first[2:], k)
    return LLMRun(logits, hidden, presents, top1, same / len(ref.tokens), second[0], second[1])


# ---------------------------------------------------------------------------------------------
# Per-graph checks


def _check(graph: str, precision: str, metric: str, value: float) -> Check:
    op, bound = TOLERANCES.get(precision, {}).get(graph, {}).get(metric, (None, None))
    return Check(graph, precision, metric, float(value), op, bound, fatal=op is not None)


def check_graph(name: str, path: Path, precision: str, refs: References, *, decoder_path: Path | None = None,
                threads: int | None = None) -> ParityReport:
    """Run one saved graph in onnxruntime on the reference inputs and grade it against torch.

    `decoder_path` (for `sam2_encoder`) is an fp32 decoder graph: the mask IoU of the encoder is
    measured through it, torch encoder+decoder being the reference."""
    if name not in PLANNER_GRAPHS:
        raise KeyError(f"unknown graph {name!r}")
    sess = session(path, threads)
    d = refs.dims

    def batches(sizes: tuple[int, ...]) -> tuple[int, ...]:
        # fp32 proves the dynamic batch at both sizes; a quantised graph only needs the larger one
        return sizes if precision == "fp32" else sizes[-1:]
    acc = _Accumulator()
    extra: dict[str, float] = {}
    if name == "vision":
        for n in batches((1, 2)):
            acc.add(f"image_features[N={n}]", _run(sess, {"pixel_values": refs.vision_in[:n]})[0], refs.vision_out[:n])
    elif name == "embed_tokens":
        acc.add("inputs_embeds", _run(sess, {"input_ids": refs.embed_in})[0], refs.embed_out)
    elif name == "seg_proj":
        for x, y in zip(refs.seg_in, refs.seg_out):
            acc.add(f"prompt_embeds[N={x.shape[0]}]", _run(sess, {"hidden_states": x})[0], y)
    elif name == "sam2_encoder":
        outs_by_batch = {}
        for b in batches((1, 3)):
            outs = _run(sess, {"image": refs.sam_images[:b]})
            outs_by_batch[b] = outs
            for label, got, ref in zip(("image_embed", "feat_s0", "feat_s1"), outs, refs.sam_feats):
                acc.add(f"{label}[N={b}]", got, ref[:b])
        if decoder_path is not None:
            dec = session(decoder_path, threads)
            ious = []
            for b in (1, 3):
                e, s0, s1 = outs_by_batch.get(b, outs_by_batch[3])
                masks = _run(dec, {"image_embed": e[:b], "feat_s0": s0[:b], "feat_s1": s1[:b],
                                   "prompt_embeds": refs.sam_prompts[:b]})[0]
                ious.append(mask_iou(masks, refs.sam_dec_out[b][0]))
            extra["mask_iou"] = min(ious)
    elif name == "sam2_decoder":
        ious = []
        for b in (1, 3):
            e, s0, s1 = (f[:b] for f in refs.sam_feats)
            masks, iou = _run(sess, {"image_embed": e, "feat_s0": s0, "feat_s1": s1, "prompt_embeds": refs.sam_prompts[:b]})
            acc.add(f"low_res_masks[B={b}]", masks, refs.sam_dec_out[b][0])
            acc.add(f"iou_predictions[B={b}]", iou, refs.sam_dec_out[b][1])
            ious.append(mask_iou(masks, refs.sam_dec_out[b][0]))
        extra["mask_iou"] = min(ious)
    elif name == "llm":
        ref = refs.llm
        run = run_llm(sess, d, ref, refs.embed)
        tensor_steps = min(4, len(ref.logits))  # prefill + 3 decode steps, tensor by tensor
        for k in range(tensor_steps):
            tag = "prefill" if k == 0 else f"decode{k}"
            acc.add(f"logits[{tag}]", run.logits[k], ref.logits[k])
            acc.add(f"hidden_states[{tag}]", run.hidden[k], ref.hidden[k])
            for i, (got, want) in enumerate(zip(run.presents[k], ref.presents[k])):
                acc.add(f"present.{i // 2}.{'key' if i % 2 == 0 else 'value'}[{tag}]", got, want)
        acc.add("logits[chunked prefill]", run.chunk_logits, ref.logits[0])  # same last position as the prefill
        acc.add("hidden_states[chunked prefill]", run.chunk_hidden, ref.hidden[0][:, ref.chunk_split:])
        extra["logits_cosine"] = cosine(np.concatenate([x[0, -1] for x in run.logits]),
                                        np.concatenate([x[0, -1] for x in ref.logits]))
        extra["hidden_cosine"] = min(cosine(a, b) for a, b in zip(run.hidden, ref.hidden))
        extra["top1"] = run.top1
        extra["prefix"] = run.prefix
    report = ParityReport(quant=precision)
    for metric, value in [("max_abs", acc.abs), ("rel_max_abs", acc.rel), ("cosine", acc.cos), *extra.items()]:
        report.checks.append(_check(name, precision, metric, value))
    report.details[name] = {"precision": precision, "per_output": acc.per_output}
    if name == "llm":
        report.details[name]["tokens"] = {"prompt_ids": list(ref.prompt_ids), "torch": ref.tokens}
    return report
