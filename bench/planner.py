"""Planner benchmark: ONNX Runtime fp32 / int8 / int4 against torch eager (fp32, bf16) and OpenVINO, on the Sa2VA-1B shapes.

    python bench/planner.py [--work DIR] [--threads 1 2] [--tokens 16] [--repeats 2] [--preset sa2va-1b]
                            [--engines torch,fp32,int8,int4-mlas,int4] [--out results/bench_planner.json] [--markdown OUT.md]

Peers beyond the default set: `torch-bf16` (torch eager under bf16 autocast, Sa2VA's own dtype; run
only where the CPU has AVX512-BF16 or AMX, reported as skipped elsewhere) and the OpenVINO engines
of bench/planner_openvino.py (`ov-fp32`, `ov-int8`, `ov-nncf`; `pip install openvino nncf`).

Builds (or reuses, from --work) the `sa2va-1b` random-weight checkpoint and its fp32 / int8 / int4
bundles, then, once per thread count and in a fresh subprocess, loads every engine and runs the
same planning step on identical inputs (3 views at 640x480, the paper's prompt, a fixed
teacher-forced token sequence), interleaving the engines round by round. Prints the stage table,
decode against the memory-bandwidth bound, and the targets; writes the JSON. See bench/README.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from planner_openvino import OV_BUNDLE_OF, OV_ENGINES, OV_LABELS
from step_parts import ms, now, teacher_forced, time_mask_decoders

ROOT = Path(__file__).resolve().parents[1]
PRESET = "sa2va-1b"  # --preset: a tiny-a/tiny-b checkpoint checks the machinery in seconds
QUANTS = ("fp32", "int8", "int4")
# The int4 bundle three ways (gondola_rt/planner/cpu_kernels/): int4-mlas, onnxruntime's own
# MatMulNBits (GONDOLA_CPU_KERNELS=off); int4-matmul, each MatMulNBits as gondola.cpu::MatMulQ4;
# int4, as the runtime runs it on this CPU (the decode branch fused to gondola.cpu::DecodeLayerQ4).
ENGINES = ("torch", "torch-bf16", "fp32", "int8", "int4-mlas", "int4-matmul", "int4", *OV_ENGINES)
# all six together would peak near this VM's 23.6 GiB: the default leaves int4-matmul out (the peers:
# two runs, bench/README.md)
DEFAULT_ENGINES = ("torch", "fp32", "int8", "int4-mlas", "int4")
BUNDLE_OF = {"fp32": "fp32", "int8": "int8", "int4-mlas": "int4", "int4-matmul": "int4", "int4": "int4", **OV_BUNDLE_OF}
CPU_KERNELS = {"int4-mlas": "off", "int4-matmul": "matmul"}  # the others: the runtime's default
LABELS = {"torch": "torch eager fp32", "torch-bf16": "torch eager bf16 (autocast)",
          "fp32": "ORT fp32", "int8": "ORT int8", "int4-mlas": "ORT int4 (MLAS MatMulNBits)",
          "int4-matmul": "ORT int4 (Rust MatMulQ4)", "int4": "ORT int4 (Rust DecodeLayerQ4)", **OV_LABELS}
VIEWS, HEIGHT, WIDTH = 3, 480, 640
PHRASES = 2  # [SEG] phrases segmented in the planning step (object + location)
WARM_TOKENS = 2  # decode tokens of each step left out of the per-token figure
INSTRUCTION = "put the red cube in the blue bowl"
HISTORY = "grasp the red cube"
STAGES = ("vision", "prefill", "decode", "sam2_encoder", "sam2_decoder", "total")
STAGE_LABELS = {
    "vision": "vision (3 views)", "prefill": "prefill", "decode_token": "decode, per token",
    "decode": "decode ({n} tokens)", "sam2_encoder": "SAM2 encoder (3 views)",
    "sam2_decoder_1x3": "SAM2 decoder (1 phrase x 3 views)", "sam2_decoder": "SAM2 decoder (2 phrases x 3 views)",
    "preprocess": "of which preprocessing (numpy, all engines)", "total": "**whole planning step**",
}
BF16_ISA = {"avx512_bf16", "amx_tile"}
TARGETS = {"int4_decode_vs_torch": 3.0, "int4_decode_of_bound": 0.5, "step_vs_torch": 2.0}


def load_str() -> str:
    return " / ".join(f"{x:.2f}" for x in os.getloadavg())


def stats(xs) -> dict:
    xs = np.asarray(xs, np.float64)
    return {"median": float(np.median(xs)), "p90": float(np.percentile(xs, 90)), "n": int(xs.size)}


def _best_gbs(op, parts: list, bytes_moved: int, tries: int) -> float:
    """Best rate of `op` over `parts`, one thread per part at the same time (numpy releases the GIL)."""
    from concurrent.futures import ThreadPoolExecutor

    best = float("inf")
    with ThreadPoolExecutor(len(parts)) as pool:
        for _ in range(tries):
            t0 = now()
            list(pool.map(op, parts))
            best = min(best, now() - t0)
    return bytes_moved / best / 1e9


def _slices(a: np.ndarray, threads: int) -> list[slice]:
    cuts = np.linspace(0, a.size, threads + 1).astype(int)
    return [slice(lo, hi) for lo, hi in zip(cuts, cuts[1:])]


def bandwidth_gbs(gib: float = 1.0, tries: int = 5, threads: int = 1) -> float:
    """Best numpy copyto bandwidth over `gib` GiB, counting bytes read + bytes written; with
    `threads` > 1 each thread copies its own slice at the same time."""
    src = np.ones(int(gib * 2**30) // 8)
    dst = np.zeros_like(src)
    parts = [(dst[s], src[s]) for s in _slices(src, threads)]
    return _best_gbs(lambda ds: np.copyto(*ds), parts, 2 * src.nbytes, tries)


def read_bandwidth_gbs(gib: float = 1.0, tries: int = 5, threads: int = 1) -> float:
    """Best read-only bandwidth: numpy's max over `gib` GiB of float64 (a SIMD reduction that only
    reads), each thread over its own slice at the same time."""
    src = np.ones(int(gib * 2**30) // 8)
    return _best_gbs(np.max, [src[s] for s in _slices(src, threads)], src.nbytes, tries)


def onnx_weight_bytes(path: Path) -> int:
    """Bytes of the initialisers one decode step reads at least once (inline or external data).

    The int4 `llm` is an If on the sequence length (export/quantize.py `prefill_switch`): a decode
    step (one position) runs its else branch only, so the prefill branch's int8 weights do not count."""
    import onnx

    def size(graph) -> int:
        total = 0
        for init in graph.initializer:
            total += int(np.prod(init.dims, dtype=np.int64)) * onnx.helper.tensor_dtype_to_np_dtype(init.data_type).itemsize
        for node in graph.node:
            if node.op_type == "If":
                total += size(next(a.g for a in node.attribute if a.name == "else_branch"))
        return total

    return size(onnx.load(str(path), load_external_data=False).graph)


# ----------------------------------------------------------------------------- preparation (subprocess)


def _files_sha(paths) -> str:
    h = hashlib.sha256()
    for p in sorted(paths):
        h.update(p.relative_to(ROOT).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def code_keys() -> tuple[str, str]:
    """(fp32 graphs key, bundle key): a change to the export code re-exports what it affects."""
    graphs = _files_sha([ROOT / "export/onnx_graphs.py", *(ROOT / "export/gondola").glob("*.py")])
    bundle = _files_sha([ROOT / "export/quantize.py", ROOT / "export/bundle_writer.py"])
    return graphs, f"{graphs}-{bundle}"


def prepare(work: Path, quants: list[str], log, preset: str = PRESET) -> dict[str, str]:
    """The checkpoint and one bundle per precision under `work`, reused when their key matches."""
    import torch

    sys.path.insert(0, str(ROOT))
    from export.gondola.tiny import write_tiny_checkpoint
    from export.to_onnx import export_bundle

    torch.set_num_threads(os.cpu_count() or 1)
    ckpt = work / "checkpoint"
    done = ckpt / ".bench-complete"
    if not done.is_file() or done.read_text() != preset:
        shutil.rmtree(ckpt, ignore_errors=True)
        shutil.rmtree(work / "bundles", ignore_errors=True)
        t0 = now()
        write_tiny_checkpoint(ckpt, preset, seed=0)
        done.write_text(preset)
        log(f"checkpoint {ckpt}: written in {time.perf_counter() - t0:.0f} s")
    else:
        log(f"checkpoint {ckpt}: reused")
    graphs_key, bundle_key = code_keys()
    fp32_dir = work / "fp32" / graphs_key
    for stale in (work / "fp32").glob("*"):
        if stale != fp32_dir:
            shutil.rmtree(stale, ignore_errors=True)
    out = {}
    for q in quants:
        b = work / "bundles" / q
        key_file = work / "bundles" / f".{q}.key"
        key = f"{bundle_key}-{q}"
        if b.is_dir() and key_file.is_file() and key_file.read_text() == key:
            log(f"bundle {q}: reused ({b})")
        else:
            t0 = now()
            key_file.unlink(missing_ok=True)
            export_bundle(ckpt, b, q, skip_parity=True, overwrite=True, fp32_dir=fp32_dir, log=log)
            key_file.write_text(key)
            log(f"bundle {q}: exported in {time.perf_counter() - t0:.0f} s")
        out[q] = str(b)
    out["checkpoint"] = str(ckpt)
    return out


# ----------------------------------------------------------------------------- engines (worker)


@dataclass
class Inputs:
    rgb: np.ndarray  # (K,H,W,3) uint8
    ids: np.ndarray  # (S,) int64 prompt ids
    forced: np.ndarray  # (T,) int64 teacher-forced decode inputs


@dataclass
class StepOut:
    timings: dict[str, float]
    token_ms: list[float]
    feats: np.ndarray  # vision features
    first_logits: np.ndarray  # prefill's last-position logits (V,)
    preds: list[int]  # argmax after the prefill and after each forced token
    seg_hidden: np.ndarray  # (PHRASES, H)
    masks: np.ndarray  # (PHRASES, K, H, W) bool


class OrtEngine:
    """The runtime's own code path: gondola_rt's OnnxPlanner stages and GreedyDecoder.step."""

    def __init__(self, name: str, bundle: Path, threads: int):
        from gondola_rt.planner.onnx_planner import OnnxPlanner

        self.name = name
        self.planner = OnnxPlanner(bundle, num_threads=threads, providers="cpu",
                                   cpu_kernels=CPU_KERNELS.get(name))
        self.cpu_kernels = dict(self.planner.bundle.cpu_kernels)
        self.llm_path = Path(bundle) / self.planner.manifest.graphs["llm"].file
        self.weight_bytes = onnx_weight_bytes(self.llm_path)

    def step(self, inp: Inputs) -> StepOut:
        p, dec, t = self.planner, self.planner.decoder, {}
        size = inp.rgb.shape[1:3]
        t_start = t0 = now()
        feats = p.vision_features(inp.rgb)
        t["vision"] = ms(t0)
        t0 = now()
        embeds = p.prompt_embeds(inp.ids, feats)
        io = dec.llm.io_binding()
        cache = dec.new_cache(len(inp.ids) + len(inp.forced))
        logits, _ = dec.step(io, embeds, 0, cache)
        preds = [int(np.argmax(logits[0, -1]))]
        t["prefill"] = ms(t0)
        first = logits[0, -1].copy()
        t0 = now()
        more, hidden_rows, tok_ms = teacher_forced(
            lambda tok, pos: dec.step(io, dec.embed_ids(np.array([tok])), pos, cache), inp.forced, len(inp.ids))
        preds += more
        t["decode"] = ms(t0)
        del cache
        seg = np.stack(hidden_rows[-PHRASES:])
        t0 = now()
        sam = p.encode_views(inp.rgb)
        t["sam2_encoder"] = ms(t0)
        masks = time_mask_decoders(lambda hs: p.decode_masks(sam, list(hs), size), seg, t, t_start)
        return StepOut(t, tok_ms, feats, first, preds, seg, masks)


class TorchEngine:
    """The export-side GondolaPlanner in eager fp32: transformers' Qwen2 with a DynamicCache, as
    `generate` drives it (inference mode, logits of the last position only, hidden states returned)."""

    def __init__(self, checkpoint: Path, manifest, bf16: bool = False):
        import torch

        from export.gondola.checkpoint import load_checkpoint

        self.name = "torch-bf16" if bf16 else "torch"
        self.bf16 = bf16
        self.torch = torch
        self.model = load_checkpoint(checkpoint).model.eval()
        self.m = manifest
        lm = self.model.language_model
        params = [*lm.model.layers.parameters(), *lm.model.norm.parameters(), lm.lm_head.weight]
        self.weight_bytes = sum(p.numel() * p.element_size() for p in params)

    def step(self, inp: Inputs) -> StepOut:
        from transformers import DynamicCache

        from export.gondola.reference import best_masks
        from gondola_rt.planner.preprocess import sam2_pixels, vision_pixels

        torch, model, m = self.torch, self.model, self.m
        lm = model.language_model
        t, tok_ms = {}, []
        K, H, W = inp.rgb.shape[:3]
        amp = torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16)
        with torch.inference_mode(), amp:
            t_start = t0 = now()
            pix = torch.from_numpy(vision_pixels(inp.rgb, m.vision.image_size, m.vision.mean, m.vision.std))
            feats = model.extract_feature(pix)
            t["vision"] = ms(t0)
            t0 = now()
            ids = torch.from_numpy(inp.ids)[None]
            embeds = model.embed_tokens(ids).clone()
            embeds[0, ids[0] == m.special_tokens["<IMG_CONTEXT>"]] = feats.reshape(-1, feats.shape[-1])
            S = ids.shape[1]
            out = lm(inputs_embeds=embeds, attention_mask=torch.ones(1, S, dtype=torch.long),
                     position_ids=torch.arange(S)[None], cache=DynamicCache(), use_cache=True,
                     output_hidden_states=True, logits_to_keep=1)
            cache = out.cache
            preds = [int(out.logits[0, -1].argmax())]
            t["prefill"] = ms(t0)
            first = out.logits[0, -1].float().numpy().copy()
            pos, hidden_rows = S, []
            t0 = now()
            for tok in inp.forced:
                t1 = now()
                e = model.embed_tokens(torch.tensor([[int(tok)]]))
                out = lm(inputs_embeds=e, attention_mask=torch.ones(1, pos + 1, dtype=torch.long),
                         position_ids=torch.tensor([[pos]]), cache=cache, use_cache=True,
                         output_hidden_states=True, logits_to_keep=1)
                cache = out.cache
                preds.append(int(out.logits[0, -1].argmax()))
                hidden_rows.append(out.hidden_states[-1][0, -1].clone())
                pos += 1
                tok_ms.append(ms(t1))
            t["decode"] = ms(t0)
            del cache, out
            seg = torch.stack(hidden_rows[-PHRASES:])
            t0 = now()
            img = torch.from_numpy(sam2_pixels(inp.rgb, m.sam2.image_size, m.sam2.mean, m.sam2.std))
            sam = model.sam2_encode(img)
            t["sam2_encoder"] = ms(t0)

            def decode(hs):
                P = hs.shape[0]
                prompts = model.text_hidden_fcs(hs)
                low, iou = model.sam2_decode(*(f.repeat(P, 1, 1, 1) for f in sam),
                                             prompts.repeat_interleave(K, dim=0)[:, None, :])
                return best_masks(low.float(), iou.float(), H, W, sam2_size=m.sam2.image_size).reshape(P, K, H, W)

            masks = time_mask_decoders(decode, seg, t, t_start)
        f32 = (lambda x: x.float().numpy()) if self.bf16 else (lambda x: x.numpy())
        return StepOut(t, tok_ms, f32(feats), np.asarray(first, np.float32), preds, f32(seg), masks.numpy())


def make_inputs(bundle: Path, tokens: int, seed: int = 0) -> Inputs:
    """Seeded views, the runtime's prompt (as `OnnxPlanner.prompt_ids` builds it) and the forced tokens."""
    from tokenizers import Tokenizer

    from gondola_rt.bundle import read_manifest
    from gondola_rt.interfaces import Plan
    from gondola_rt.loop.plan_text import format_history
    from gondola_rt.planner.prompt import build_prompt

    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (VIEWS, HEIGHT, WIDTH, 3), dtype=np.uint8)
    rgb[:, HEIGHT // 4: HEIGHT // 2, WIDTH // 4: WIDTH // 2] = (200, 30, 30)  # some structure: a red block
    m = read_manifest(bundle)
    history = [Plan("grasp", "red cube", None, "Grasp the <p> red cube </p>[SEG].")]
    n_llm = min(VIEWS, m.vision.max_llm_views)
    text = build_prompt(INSTRUCTION, format_history(history), num_views=n_llm,
                        num_image_tokens=m.vision.num_image_tokens, actions=m.actions, template=m.chat_template)
    tok = Tokenizer.from_file(str(bundle / m.tokenizer.file))
    ids = np.asarray(tok.encode(text, add_special_tokens=False).ids, np.int64)
    n_ctx = int(np.count_nonzero(ids == m.special_tokens["<IMG_CONTEXT>"]))
    if n_ctx != n_llm * m.vision.num_image_tokens:
        raise SystemExit(f"FAIL prompt: {n_ctx} <IMG_CONTEXT> tokens, expected {n_llm * m.vision.num_image_tokens}")
    # ordinary BPE tokens, no stop or special ids (300..999, or the middle of a small preset's vocabulary)
    hi = min(1000, m.llm.vocab_size * 2 // 3)
    forced = rng.integers(min(300, hi // 2), hi, tokens).astype(np.int64)
    return Inputs(rgb, ids, forced)


def cosine(a, b) -> float:
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-30))


def agreement(out: StepOut, ref: StepOut) -> dict:
    inter = np.logical_and(out.masks, ref.masks).sum(axis=(-2, -1))
    union = np.logical_or(out.masks, ref.masks).sum(axis=(-2, -1))
    iou = np.where(union == 0, 1.0, inter / np.maximum(union, 1))
    return {
        "vision_cosine": cosine(out.feats, ref.feats),
        "prefill_logits_cosine": cosine(out.first_logits, ref.first_logits),
        "top1_agree": float(np.mean(np.asarray(out.preds) == np.asarray(ref.preds))),
        "seg_hidden_cosine": min(cosine(a, b) for a, b in zip(out.seg_hidden, ref.seg_hidden)),
        "mask_iou_min": float(iou.min()),
    }


def worker(args) -> dict:
    """All engines at one thread count, interleaved round by round, in this (fresh) process."""
    from gondola_rt.bundle import read_manifest

    threads = args.threads[0]
    info = {"threads": threads, "load_start": load_str()}
    bundles = json.loads(Path(args.bundles).read_text())
    names = args.engines
    # the machine's bandwidth: the best of one copying thread and as many as the engines use
    bw = [bandwidth_gbs(threads=t) for t in sorted({1, threads})]
    rbw = [read_bandwidth_gbs(threads=t) for t in sorted({1, threads})]
    engines = {}
    skipped = {}
    inp = make_inputs(Path(bundles["fp32"]), args.tokens)
    t0 = now()
    for name in names:
        if name in ("torch", "torch-bf16"):
            import torch

            torch.set_num_threads(threads)
            info["torch_threads"] = torch.get_num_threads()
            info["torch"] = torch.__version__
            if name == "torch-bf16" and not BF16_ISA & set(machine_info()["isa"]):
                skipped[name] = ("this CPU has neither AVX512-BF16 nor AMX, so bf16 matmuls have no native "
                                 "instructions here and bf16 is not the dtype a user would pick on it")
                continue
            engines[name] = TorchEngine(Path(bundles["checkpoint"]), read_manifest(bundles["fp32"]),
                                        bf16=name == "torch-bf16")
        elif name.startswith("ov-"):
            try:
                from planner_openvino import OvEngine, ov_version
            except ImportError as e:
                skipped[name] = f"OpenVINO is not installed ({e}); pip install openvino nncf"
                continue
            info["openvino"] = ov_version()
            engines[name] = OvEngine(name, Path(bundles[BUNDLE_OF[name]]), threads, step_out=StepOut,
                                     phrases=PHRASES, calib_rgb=inp.rgb)
        else:
            engines[name] = OrtEngine(name, Path(bundles[BUNDLE_OF[name]]), threads)
    names = [n for n in names if n in engines]
    info["load_seconds"] = time.perf_counter() - t0
    import onnxruntime as ort

    info["onnxruntime"] = ort.__version__
    info["prompt_tokens"] = int(len(inp.ids))
    info["tokens"] = args.tokens
    m = read_manifest(bundles["fp32"])
    info["kv_bytes_per_token"] = int(2 * m.llm.num_layers * m.llm.num_kv_heads * m.llm.head_dim * 4 * (len(inp.ids) + args.tokens))

    from gondola_rt.planner.preprocess import sam2_pixels, vision_pixels

    def preprocess_ms():
        t0 = now()
        vision_pixels(inp.rgb, m.vision.image_size, m.vision.mean, m.vision.std)
        sam2_pixels(inp.rgb, m.sam2.image_size, m.sam2.mean, m.sam2.std)
        return ms(t0)

    runs = {n: [] for n in names}
    first_outs = {}
    prep = []
    for r in range(args.repeats + 1):  # round 0 warms every engine up (its figures are kept as "cold")
        order = names[r % len(names):] + names[: r % len(names)]
        for n in order:
            print(f"  [threads {threads}] round {r}/{args.repeats}: {n} ...", file=sys.stderr, flush=True)
            out = engines[n].step(inp)
            runs[n].append(out)
            first_outs.setdefault(n, out)
        prep.append(preprocess_ms())
    weights = {n: int(e.weight_bytes) for n, e in engines.items()}
    kernels = {n: getattr(e, "cpu_kernels", {}) for n, e in engines.items()}
    engines.clear()  # the closing bandwidth run needs 2 GiB
    bw += [bandwidth_gbs(threads=t) for t in sorted({1, threads})]
    rbw += [read_bandwidth_gbs(threads=t) for t in sorted({1, threads})]
    res_engines = {}
    for n in names:
        timed = runs[n][1:]
        st = {k: stats([o.timings[k] for o in timed]) for k in timed[0].timings}
        tok = [x for o in timed for x in o.token_ms[WARM_TOKENS:]]
        st["decode_token"] = stats(tok)
        res_engines[n] = {
            "stages": st,
            "cold": runs[n][0].timings,
            "weight_bytes": weights[n],
            "cpu_kernels": kernels[n],
            "token_ms": [o.token_ms for o in timed],
        }
    agree = {}
    if "torch" in first_outs:
        for n in names:
            if n != "torch":
                agree[n] = agreement(first_outs[n], first_outs["torch"])
    info.update(
        engines=res_engines, skipped=skipped, agreement=agree, bandwidth_gbs=max(bw), bandwidth_runs=bw,
        read_bandwidth_gbs=max(rbw), read_bandwidth_runs=rbw,
        preprocess=stats(prep[1:] or prep), load_end=load_str(),
        peak_rss_gb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
        repeats=args.repeats,
    )
    return info


# ----------------------------------------------------------------------------- report


def machine_info() -> dict:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    flags = next((l.split(":", 1)[1].split() for l in open("/proc/cpuinfo") if l.startswith("flags")), [])
    isa = [f for f in ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_int8") if f in flags]
    mem = next((int(l.split()[1]) for l in open("/proc/meminfo") if l.startswith("MemTotal")), 0) / 2**20
    return {"cpu": cpu, "cores": os.cpu_count(), "isa": isa, "mem_gb": round(mem, 1), "numpy": np.__version__}


def fmt_ms(s: dict | None) -> str:
    if not s:
        return "–"
    m, p = s["median"], s["p90"]
    return f"{m:.0f} ({p:.0f})" if m >= 100 else f"{m:.1f} ({p:.1f})"


def ratio(torch_s: dict | None, s: dict | None) -> str:
    if not torch_s or not s:
        return ""
    return f" **{torch_s['median'] / s['median']:.2f}×**"


def verdicts(res: dict) -> list[dict]:
    """The three targets at this thread count, on the int4 bundle (the edge configuration)."""
    e = res["engines"]
    out = []
    if "int4" in e:
        int4_tok = e["int4"]["stages"]["decode_token"]["median"]
        bound_ms = e["int4"]["weight_bytes"] / (res["bandwidth_gbs"] * 1e9) * 1e3
        of_bound = bound_ms / int4_tok
        read_ms = e["int4"]["weight_bytes"] / (res["read_bandwidth_gbs"] * 1e9) * 1e3
        out.append({"target": "int4 decode ≥ 50 % of the bandwidth bound", "goal": TARGETS["int4_decode_of_bound"],
                    "value": of_bound, "text": f"{100 * of_bound:.0f} % ({int4_tok:.1f} ms vs {bound_ms:.1f} ms bound at "
                                               f"the copy bandwidth; {100 * read_ms / int4_tok:.0f} % of the "
                                               f"{read_ms:.1f} ms read-only bound)"})
        if "torch" in e:
            tt = e["torch"]["stages"]["decode_token"]["median"]
            out.insert(0, {"target": "int4 decode ≥ 3× torch eager fp32", "goal": TARGETS["int4_decode_vs_torch"],
                           "value": tt / int4_tok, "text": f"{tt / int4_tok:.2f}× ({tt:.1f} vs {int4_tok:.1f} ms/token)"})
            ts, s4 = e["torch"]["stages"]["total"]["median"], e["int4"]["stages"]["total"]["median"]
            out.append({"target": "whole planning step ≥ 2× faster than torch eager (int4 bundle)",
                        "goal": TARGETS["step_vs_torch"], "value": ts / s4,
                        "text": f"{ts / s4:.2f}× ({ts / 1e3:.1f} s vs {s4 / 1e3:.1f} s)"})
    for v in out:
        v["met"] = v["value"] >= v["goal"]
    return out


PEERS = ("torch", "torch-bf16", "ov-fp32", "ov-int8", "ov-nncf")
RUST_KERNEL_ENGINES = ("int4-matmul", "int4")


def engine_label(name: str, kernels: dict) -> str:
    """The engine's label, or what it ran instead where this CPU has no Rust kernels (no AVX-512 VNNI)."""
    if name in RUST_KERNEL_ENGINES and not kernels:
        return "ORT int4 (MLAS MatMulNBits: the Rust kernels need AVX-512 VNNI)"
    return LABELS[name]


def _label(e: dict, name: str) -> str:
    """`name`'s label in a result's engines `e` (an engine that did not run: its plain label)."""
    return engine_label(name, e[name].get("cpu_kernels", {})) if name in e else LABELS[name]


def peer_ratios(res: dict) -> list[str]:
    """The whole step of each runtime engine against each peer that ran: peer time / runtime time."""
    e = res["engines"]
    peers = [p for p in PEERS if p in e]
    ours = [n for n in e if n not in PEERS]
    if not peers or not ours:
        return []
    best = min(peers, key=lambda p: e[p]["stages"]["total"]["median"])
    lines = ["", "| whole step: × faster than | " + " | ".join(_label(e, p) for p in peers) + " |",
             "|---|" + "---|" * len(peers)]
    for n in ours:
        mine = e[n]["stages"]["total"]["median"]
        lines.append(f"| {_label(e, n)} | " + " | ".join(f"{e[p]['stages']['total']['median'] / mine:.2f}×" for p in peers) + " |")
    lines.append(f"\nThe fastest peer here: {_label(e, best)}, {e[best]['stages']['total']['median'] / 1e3:.2f} s a step.")
    return lines


def report(machine: dict, results: list[dict], load_start: str, load_end: str) -> str:
    lines = [
        "### Measured table (`bench/planner.py`)",
        "",
        f"- CPU: {machine['cpu']}, {machine['cores']} cores ({', '.join(machine['isa'])}), {machine['mem_gb']} GiB; "
        f"load average (1/5/15 min) at start {load_start}, at end {load_end}",
    ]
    r0 = results[0]
    lines += [
        f"- onnxruntime {r0.get('onnxruntime', '?')}, torch {r0.get('torch', '–')}, numpy {machine['numpy']}; "
        f"{machine.get('preset', PRESET)} random weights" + (
            " (InternViT-300M 448 px, Qwen2.5-0.5B, SAM2.1 hiera-tiny 1024 px)" if machine.get("preset", PRESET) == PRESET
            else " (a small preset: a check of the machinery, not a measurement of the Sa2VA-1B step)"),
        f"- OpenVINO {r0['openvino']}" if r0.get("openvino") else "- OpenVINO: not run",
        f"- {VIEWS} views at {WIDTH}×{HEIGHT}; prompt {r0['prompt_tokens']} tokens ({VIEWS}×256 image tokens + text); "
        f"{r0['tokens']} teacher-forced decode tokens (the same ids for every engine); {PHRASES} phrases",
        f"- {r0['repeats']} timed rounds after one warm-up round, engines interleaved (order rotated each round); "
        "cells are median (p90) ms; **bold** = torch eager / engine",
        "",
    ]
    for res in results:
        e = res["engines"]
        names = list(e)
        tref = e.get("torch", {}).get("stages")
        lines += [
            f"#### {res['threads']} thread{'s' if res['threads'] > 1 else ''} (load {res['load_start']} → "
            f"{res['load_end']}; bandwidth {res['bandwidth_gbs']:.1f} GB/s copy, {res['read_bandwidth_gbs']:.1f} GB/s "
            f"read-only; peak RSS {res['peak_rss_gb']:.1f} GiB)",
            "",
            "| stage | " + " | ".join(_label(e, n) for n in names) + " |",
            "|---|" + "---|" * len(names),
        ]
        for key in ("vision", "prefill", "decode_token", "decode", "sam2_encoder", "sam2_decoder_1x3", "sam2_decoder",
                    "total"):
            label = STAGE_LABELS[key].format(n=res["tokens"])
            cells = []
            for n in names:
                s = e[n]["stages"].get(key)
                cells.append(fmt_ms(s) + ("" if n == "torch" else ratio(tref.get(key) if tref else None, s)))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append(f"| {STAGE_LABELS['preprocess']} | {fmt_ms(res['preprocess'])} |" + " |" * (len(names) - 1))
        cold = [f"{e[n]['cold']['total'] / 1e3:.1f} s" for n in names]
        lines.append("| whole step, first run after loading (warm-up round) | " + " | ".join(cold) + " |")
        lines += ["", "| engine | llm weight bytes | bound, copy bw (ms/token) | decode ms/token | tok/s | % of bound | "
                  "% of read-only bound | × torch |", "|---|---|---|---|---|---|---|---|"]
        for n in names:
            wb = e[n]["weight_bytes"]
            bound = wb / (res["bandwidth_gbs"] * 1e9) * 1e3
            rbound = wb / (res["read_bandwidth_gbs"] * 1e9) * 1e3
            tok = e[n]["stages"]["decode_token"]["median"]
            x = f"{tref['decode_token']['median'] / tok:.2f}×" if tref else "–"
            lines.append(f"| {_label(e, n)} | {wb / 1e9:.3f} GB | {bound:.1f} | {tok:.1f} | {1e3 / tok:.1f} | "
                         f"{100 * bound / tok:.0f} % | {100 * rbound / tok:.0f} % | {x} |")
        swapped = {n: e[n].get("cpu_kernels") for n in names if e[n].get("cpu_kernels")}
        lines += ["", "Rust kernels: " + ("; ".join(
            f"{_label(e, n)}: " + ", ".join(f"{g} " + " + ".join(f"{k} {op}" for op, k in ops.items()) for g, ops in v.items())
            for n, v in swapped.items()) or "not used (no AVX-512 VNNI here)")]
        if res["agreement"]:
            lines += ["", "| vs torch (warm-up round) | vision cosine | prefill logits cosine | top-1 agree | "
                      "[SEG] hidden cosine | mask IoU (min) |", "|---|---|---|---|---|---|"]
            for n, a in res["agreement"].items():
                lines.append(f"| {_label(e, n)} | {a['vision_cosine']:.6f} | {a['prefill_logits_cosine']:.6f} | "
                             f"{a['top1_agree']:.2f} | {a['seg_hidden_cosine']:.6f} | {a['mask_iou_min']:.4f} |")
        for n, why in res.get("skipped", {}).items():
            lines.append(f"\n{_label(e, n)}: skipped, {why}.")
        lines += peer_ratios(res)
        v = verdicts(res)
        if v:
            lines += ["", "| target | measured | verdict |", "|---|---|---|"]
            lines += [f"| {x['target']} | {x['text']} | {'MET' if x['met'] else 'NOT MET'} |" for x in v]
        lines.append("")
    lines += [
        f"KV cache read per decode token at the end of the step: {r0['kv_bytes_per_token'] / 1e6:.1f} MB (not in the bound). "
        "Bound = the engine's `llm` weight bytes (lm_head included) ÷ the bandwidth (numpy copyto of 1 GiB, read + write, "
        "best of 5 with one copying thread and with as many as the engines use, measured in the same process before "
        "and after the rounds); the target is judged on it. The read-only bound divides by numpy's max over 1 GiB "
        "instead (reads only, the same best-of), which is what a decode step does with its weights.",
    ]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- main


def run_sub(argv: list[str], what: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out.json"
        cmd = [sys.executable, __file__, *argv, "--result", str(out)]
        proc = subprocess.run(cmd, cwd=ROOT)
        if proc.returncode != 0 or not out.is_file():
            raise SystemExit(f"FAIL {what}: subprocess exited with {proc.returncode}")
        return json.loads(out.read_text())


def check_fp32(results: list[dict]) -> None:
    """Correctness first: ORT fp32 must match torch eager on this step, or nothing is reported."""
    for res in results:
        a = res["agreement"].get("fp32")
        if a is None:
            continue
        bad = [f"{k} {a[k]:.6g}" for k, lim in (("vision_cosine", 0.9999), ("prefill_logits_cosine", 0.9999),
                                                 ("seg_hidden_cosine", 0.9999), ("mask_iou_min", 0.99)) if a[k] < lim]
        if bad:
            raise SystemExit(f"FAIL ORT fp32 disagrees with torch eager at {res['threads']} thread(s): {', '.join(bad)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "gondola-rt" / "bench_planner",
                    help="checkpoint and bundle cache (default ~/.cache/gondola-rt/bench_planner; ~15 GB)")
    ap.add_argument("--preset", default=PRESET, help=f"checkpoint preset of export/gondola/tiny.py (default {PRESET})")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts, one run each (default 1 2)")
    ap.add_argument("--tokens", type=int, default=16, help="teacher-forced decode tokens per step (default 16)")
    ap.add_argument("--repeats", type=int, default=2, help="timed rounds after the warm-up round (default 2)")
    ap.add_argument("--engines", default=",".join(DEFAULT_ENGINES),
                    help=f"comma-separated subset of {','.join(ENGINES)} (default {','.join(DEFAULT_ENGINES)})")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_planner.json", help="JSON results")
    ap.add_argument("--markdown", type=Path, help="also write the report here")
    ap.add_argument("--prepare-only", action="store_true", help="build the checkpoint and bundles, measure nothing")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--prepare", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--bundles", help=argparse.SUPPRESS)
    ap.add_argument("--result", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    bad = [e for e in args.engines if e not in ENGINES]
    if bad or not args.engines:
        ap.error(f"--engines: unknown {bad}; choose from {','.join(ENGINES)}")
    if args.tokens <= WARM_TOKENS or args.repeats < 1:
        ap.error(f"--tokens must exceed {WARM_TOKENS} and --repeats must be >= 1")
    sys.path.insert(0, str(ROOT))

    if args.prepare:
        quants = [q for q in QUANTS if q in {BUNDLE_OF.get(e) for e in args.engines} or q == "fp32"]
        res = prepare(args.work, quants, lambda msg: print(msg, file=sys.stderr, flush=True), args.preset)
        args.result.write_text(json.dumps(res))
        return
    if args.worker:
        args.result.write_text(json.dumps(worker(args)))
        return

    machine = machine_info()
    machine["preset"] = args.preset
    load_start = load_str()
    print(f"load average at start: {load_start}", file=sys.stderr)
    work = args.work if args.preset == PRESET else args.work / args.preset
    bundles = run_sub(["--prepare", "--work", str(work), "--engines", ",".join(args.engines), "--preset", args.preset],
                      "prepare")
    if args.prepare_only:
        print(json.dumps(bundles, indent=1))
        return
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        bfile = Path(tmp) / "bundles.json"
        bfile.write_text(json.dumps(bundles))
        for t in args.threads:
            print(f"benchmarking at {t} thread(s) ...", file=sys.stderr, flush=True)
            results.append(run_sub(["--worker", "--bundles", str(bfile), "--threads", str(t), "--tokens",
                                    str(args.tokens), "--repeats", str(args.repeats), "--engines",
                                    ",".join(args.engines)], f"threads={t}"))
    check_fp32(results)
    load_end = load_str()
    text = report(machine, results, load_start, load_end)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"machine": machine, "load_start": load_start, "load_end": load_end, "command": " ".join(sys.argv),
               "results": results, "verdicts": {str(r["threads"]): verdicts(r) for r in results}}
    args.out.write_text(json.dumps(payload, indent=1) + "\n")
    print(f"wrote {args.out}", file=sys.stderr)
    if args.markdown:
        args.markdown.write_text(text)


if __name__ == "__main__":
    main()
