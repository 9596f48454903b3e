"""Speed levers of the planner bundle, measured one against the other (bench/README.md, "planner_levers.py").

    python bench/planner_levers.py [--work DIR] [--threads 1] [--what attention,llm,vision,sam2] [--tokens 16]
                                   [--context 1000]

Builds graph variants from the fp32 graphs bench/planner.py cached in --work (run it, or
`bench/planner.py --prepare-only`, first) into WORK/levers/, then times them interleaved in one
process at one thread count:
- attention: one layer's attention alone (Qwen2.5-0.5B heads), one decode token over --context
  positions with the cache written in place, as the bundle does it against onnxruntime's fused
  GroupQueryAttention and ONNX Attention-24 (needs no cached graphs);
- llm: per-token decode (GreedyDecoder.step, IO binding) over a random KV cache of --context
  positions, the variants taking turns token by token; quality = last-position logits cosine
  and top-1 agreement against the fp32 graph on the same steps;
- vision / sam2: the 3-view graph run, rounds interleaved; quality = output cosine against fp32
  (and the mask IoU through the fp32 SAM2 decoder for the encoder).
Session-option levers run the same file with different SessionOptions.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import planner as bp  # noqa: E402  (bench/planner.py: the cache layout and helpers)


def _quiet():
    logging.getLogger().setLevel(logging.ERROR)


def lm_head_name(model) -> str:
    """The lm_head MatMul: the one whose weight has the vocabulary as its output dimension."""
    inits = {i.name: i for i in model.graph.initializer}
    best = None
    for n in model.graph.node:
        if n.op_type == "MatMul" and n.input[1] in inits:
            dims = list(inits[n.input[1]].dims)
            if best is None or dims[-1] > best[1]:
                best = (n.name, dims[-1])
    return best[0]


def nbits(src: Path, dst: Path, *, bits: int = 4, block: int = 32, acc: int | None = 4, exclude=(), include=None):
    import onnx
    from onnxruntime.quantization.matmul_nbits_quantizer import MatMulNBitsQuantizer

    model = onnx.load(str(src), load_external_data=True) if isinstance(src, Path) else src
    q = MatMulNBitsQuantizer(model, bits=bits, block_size=block, is_symmetric=True, accuracy_level=acc,
                             nodes_to_exclude=list(exclude), nodes_to_include=include, op_types_to_quantize=("MatMul",))
    q.process()
    if dst is None:
        return q.model.model
    save(q.model.model, dst)


def save(model, dst: Path):
    from export.onnx_graphs import save_graph

    dst.parent.mkdir(parents=True, exist_ok=True)
    save_graph(model, dst, external=True)


def int8_dynamic(src: Path, dst: Path, ops=("MatMul",), const_b_only: bool = True):
    """The bundles' int8 recipe (7-bit per-channel weights, export.quantize) on the ops `ops`."""
    from export.quantize import quantize_dynamic_int8

    dst.parent.mkdir(parents=True, exist_ok=True)
    for f in (dst, dst.with_name(dst.name + ".data")):
        f.unlink(missing_ok=True)
    # DefaultTensorType: the optimizer's fused ops (com.microsoft) defeat ONNX shape inference
    quantize_dynamic_int8(src, dst, tuple(ops), use_external_data_format=True,
                          extra_options={"MatMulConstBOnly": const_b_only, "DefaultTensorType": 1})


def transformer_opt(src: Path, dst: Path, model_type: str, heads: int, hidden: int):
    from onnxruntime.transformers.optimizer import optimize_model

    opt = optimize_model(str(src), model_type=model_type, num_heads=heads, hidden_size=hidden, opt_level=0)
    fused = {k: v for k, v in opt.get_fused_operator_statistics().items() if v}
    print(f"    optimizer fusions ({model_type}): {fused}", file=sys.stderr)
    model = opt.model
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        import onnx

        model.opset_import.append(onnx.helper.make_opsetid("com.microsoft", 1))  # its fused ops live there
    save(model, dst)


_PLANNER = {}


def unfused(work: Path, fp32: Path, graph: str) -> Path:
    """The fp32 graph traced with the modules' own attention (export_graph(fused_attention=False))."""
    out = work / "levers" / fp32.name / f"unfused-{graph}" / f"{graph}.onnx"
    if not out.is_file():
        import torch

        from export.gondola.checkpoint import load_checkpoint
        from export.onnx_graphs import export_graph

        print(f"  exporting {graph} with fused_attention=False ...", file=sys.stderr, flush=True)
        if "model" not in _PLANNER:
            torch.set_num_threads(os.cpu_count() or 1)
            _PLANNER["model"] = load_checkpoint(work / "checkpoint").model.eval()
        with torch.no_grad():
            export_graph(graph, _PLANNER["model"], out.parent, fused_attention=False)
    return out


def build(work: Path, fp32: Path, name: str, recipe) -> Path:
    out = work / "levers" / fp32.name / name / "model.onnx"  # fp32.name: the graphs key
    if not out.is_file():
        t0 = time.perf_counter()
        print(f"  building {name} ...", file=sys.stderr, flush=True)
        recipe(out)
        print(f"    {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return out


def session(path: Path, threads: int, **opts):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    if "level" in opts:
        so.graph_optimization_level = opts["level"]
    if "arena" in opts:
        so.enable_cpu_mem_arena = opts["arena"]
    if "spin" in opts:
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if opts["spin"] else "0")
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


# ----------------------------------------------------------------------------- llm decode


BUNDLE_INT4 = "int4 bundle llm (If: int8 prefill, int4 decode)"
SDPA = "int4 b32 acc4, sdpa attention (KV concatenated and repeated per head)"
COPYING = "int4 b32 acc4, cache copied each step (fresh presents)"


def llm_variants(work: Path, fp32: Path, threads: int) -> dict:
    import onnx
    import onnxruntime as ort

    src = fp32 / "llm.onnx"
    head = lm_head_name(onnx.load(str(src), load_external_data=False))
    v = {
        "fp32": src,
        "int8 MatMulInteger (bundle int8)": build(work, fp32, "llm-int8-dyn", lambda d: int8_dynamic(src, d)),
        "int8 MatMulNBits b32 acc4": build(work, fp32, "llm-nb8-b32", lambda d: nbits(src, d, bits=8, block=32)),
        "int4 b32 acc4 (bundle int4)": build(work, fp32, "llm-int4-b32-a4", lambda d: nbits(src, d, block=32)),
        "int4 b32 acc0": build(work, fp32, "llm-int4-b32-a0", lambda d: nbits(src, d, block=32, acc=None)),
        "int4 b128 acc4": build(work, fp32, "llm-int4-b128-a4", lambda d: nbits(src, d, block=128)),
        "int4 b32 acc4, lm_head fp32": build(work, fp32, "llm-int4-b32-headfp32",
                                             lambda d: nbits(src, d, block=32, exclude=[head])),
        "int4 b32 acc4, lm_head int8": build(
            work, fp32, "llm-int4-b32-head8",
            lambda d: save(nbits(nbits(src, None, block=32, exclude=[head]), None, bits=8, block=32, include=[head]), d)),
        "int4 b128 acc4, lm_head int8": build(
            work, fp32, "llm-int4-b128-head8",
            lambda d: save(nbits(nbits(src, None, block=128, exclude=[head]), None, bits=8, block=32, include=[head]), d)),
    }
    sdpa = unfused(work, fp32, "llm")
    v[SDPA] = build(work, fp32, "llm-int4-sdpa", lambda d: nbits(sdpa, d, block=32))
    base = v["int4 b32 acc4 (bundle int4)"]
    _PLANNER.clear()  # the torch model only served the unfused exports
    sessions = {k: session(p, threads) for k, p in v.items()}
    sessions["int4 b32 acc4, no spinning"] = session(base, threads, spin=False)
    sessions["int4 b32 acc4, ORT_ENABLE_BASIC"] = session(base, threads, level=ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)
    sessions["int4 b32 acc4, no mem arena"] = session(base, threads, arena=False)
    files = dict(v)
    for k in sessions:
        files.setdefault(k, base)
    return sessions, files


def concat_step(sess, io, names, embeds, start, past):
    """One `llm` call that carries the presents forward as new buffers (no sharing): the only way
    to run the sdpa graph (past exactly P rows), and the bundle graph's copying mode (buffers)."""
    past_names, present_names = names
    s = embeds.shape[1]
    io.clear_binding_inputs()
    io.clear_binding_outputs()
    keep = [embeds, np.ones((1, start + s), np.int64), np.arange(start, start + s, dtype=np.int64)[None]]
    for n, v in zip(("inputs_embeds", "attention_mask", "position_ids"), keep):
        io.bind_cpu_input(n, v)
    for n, v in zip(past_names, past):
        io.bind_cpu_input(n, v) if isinstance(v, np.ndarray) else io.bind_ortvalue_input(n, v)
    io.bind_output("logits", "cpu")
    for n in present_names:
        io.bind_output(n, "cpu")
    sess.run_with_iobinding(io)
    outs = io.get_outputs()
    return outs[0].numpy(), list(outs[1:])


def bench_llm(work: Path, fp32: Path, threads: int, tokens: int, context: int) -> dict:
    from gondola_rt.planner.generate import GreedyDecoder

    manifest = json.loads((work / "bundles" / "fp32" / "manifest.json").read_text())["llm"]
    sessions, files = llm_variants(work, fp32, threads)
    bundle_int4 = work / "bundles" / "int4" / "llm.onnx"
    sessions[BUNDLE_INT4] = session(bundle_int4, threads)
    files[BUNDLE_INT4] = bundle_int4
    sessions[COPYING] = session(files["int4 b32 acc4 (bundle int4)"], threads)
    files[COPYING] = files["int4 b32 acc4 (bundle int4)"]
    rng = np.random.default_rng(0)
    L, kv, hd, H = manifest["num_layers"], manifest["num_kv_heads"], manifest["head_dim"], manifest["hidden_size"]
    past0 = [rng.standard_normal((1, kv, context, hd)).astype(np.float32) for _ in range(2 * L)]
    embeds = [rng.standard_normal((1, 1, H)).astype(np.float32) * 0.5 for _ in range(tokens + 3)]
    capacity = context + len(embeds)

    state = {}
    for k, s in sessions.items():
        dec = GreedyDecoder(s, None, num_layers=L, num_kv_heads=kv, head_dim=hd)
        st = {"dec": dec, "io": s.io_binding(), "ms": [], "logits": []}
        if k == SDPA:
            st["past"] = past0
        else:  # zero-filled buffers as the runtime's, the random context in front
            cache = dec.new_cache(capacity)
            for a, p0 in zip(cache.host, past0):
                a[:, :, :context] = p0
            if k == COPYING:
                st["past"] = cache.host
            else:  # the runtime's way: bound as past and present
                st["cache"] = cache
        state[k] = st
    names = list(sessions)
    for i, e in enumerate(embeds):
        order = names[i % len(names):] + names[: i % len(names)]
        for k in order:
            st = state[k]
            t0 = time.perf_counter()
            if k in (SDPA, COPYING):
                logits, st["past"] = concat_step(sessions[k], st["io"], (st["dec"].past_names, st["dec"].present_names),
                                                 e, context + i, st["past"])
            else:
                logits, _ = st["dec"].step(st["io"], e, context + i, st["cache"])
            st["ms"].append((time.perf_counter() - t0) * 1e3)
            st["logits"].append(logits[0, -1].copy())
    ref = state["fp32"]["logits"]
    out = {}
    # prefill of `context` positions: the kernels differ by far more with many rows than with one
    prefill = {"fp32": files["fp32"], "int8 MatMulInteger (bundle int8)": files["int8 MatMulInteger (bundle int8)"],
               "int4 b32 acc4 (bundle int4)": files["int4 b32 acc4 (bundle int4)"],
               BUNDLE_INT4: bundle_int4}
    big = rng.standard_normal((1, context, H)).astype(np.float32) * 0.5
    pre_ms = {k: [] for k in prefill}
    pre_sess = {k: sessions.get(k) or session(p, threads) for k, p in prefill.items()}
    for r in range(2):
        for k, s in pre_sess.items():
            dec = GreedyDecoder(s, None, num_layers=L, num_kv_heads=kv, head_dim=hd)
            t0 = time.perf_counter()
            dec.step(s.io_binding(), big, 0, dec.new_cache(context))
            pre_ms[k].append((time.perf_counter() - t0) * 1e3)
    out["prefill"] = {k: {"ms": v[-1], "cold_ms": v[0]} for k, v in pre_ms.items()}
    for k in names:
        st = state[k]
        lg = st["logits"]
        out.setdefault("decode", {})
        out["decode"][k] = {
            "ms": bp.stats(st["ms"][3:]),
            "weight_bytes": bp.onnx_weight_bytes(files[k]),
            "logits_cosine": bp.cosine(np.concatenate(lg), np.concatenate(ref)),
            "top1_agree": float(np.mean([int(a.argmax()) == int(b.argmax()) for a, b in zip(lg, ref)])),
        }
    return out


# ----------------------------------------------------------------------------- one layer's attention


def attention_graph(kind: str, nh: int, kv: int, hd: int, max_pos: int):
    """One decode step of one layer's attention over a cache buffer, the cache written in place:
    - "fold+scatter": the bundle's (TensorScatter, q heads of a group folded into rows, masked);
    - "gqa": com.microsoft GroupQueryAttention (rotary, append and attention in one kernel);
    - "attention24": TensorScatter + ONNX Attention-24 over the buffer with nonpad_kv_seqlen."""
    import onnx
    from onnx import TensorProto as TP
    from onnx import helper, numpy_helper

    f, rep = TP.FLOAT, nh // kv
    vi = helper.make_tensor_value_info
    c = lambda name, a: numpy_helper.from_array(np.asarray(a), name)  # noqa: E731
    ins = [vi("q", f, [1, 1, nh * hd]), vi("k", f, [1, 1, kv * hd]), vi("v", f, [1, 1, kv * hd]),
           vi("pk", f, [1, kv, "L", hd]), vi("pv", f, [1, kv, "L", hd]), vi("p", TP.INT64, [1]), vi("mask", f, [1, 1, 1, "L"])]
    outs = [vi("out", f, None), vi("prk", f, None), vi("prv", f, None)]
    n = helper.make_node
    inits = [c("kv4", np.array([1, 1, kv, hd], np.int64)), c("oshape", np.array([1, 1, nh * hd], np.int64))]
    scatter = [n("Reshape", ["k", "kv4"], ["k4"]), n("Transpose", ["k4"], ["kh"], perm=[0, 2, 1, 3]),
               n("Reshape", ["v", "kv4"], ["v4"]), n("Transpose", ["v4"], ["vh"], perm=[0, 2, 1, 3]),
               n("TensorScatter", ["pk", "kh", "p"], ["prk"], axis=2), n("TensorScatter", ["pv", "vh", "p"], ["prv"], axis=2)]
    opset = 24
    if kind == "fold+scatter":
        inits += [c("qshape", np.array([1, kv, rep, hd], np.int64)), c("scale", np.float32(hd ** -0.5))]
        nodes = scatter + [n("Reshape", ["q", "qshape"], ["qf"]), n("Transpose", ["prk"], ["kT"], perm=[0, 1, 3, 2]),
                           n("MatMul", ["qf", "kT"], ["w0"]), n("Mul", ["w0", "scale"], ["w1"]), n("Add", ["w1", "mask"], ["w2"]),
                           n("Softmax", ["w2"], ["pr"], axis=-1), n("MatMul", ["pr", "prv"], ["o4"]),
                           n("Reshape", ["o4", "oshape"], ["out"])]
    elif kind == "attention24":
        inits += [c("q4s", np.array([1, 1, nh, hd], np.int64))]
        nodes = scatter + [n("Add", ["p", "one"], ["nonpad"]), n("Reshape", ["q", "q4s"], ["q4a"]),
                           n("Transpose", ["q4a"], ["q4"], perm=[0, 2, 1, 3]),
                           n("Attention", ["q4", "prk", "prv", "", "", "", "nonpad"], ["o4"], q_num_heads=nh, kv_num_heads=kv),
                           n("Transpose", ["o4"], ["o4t"], perm=[0, 2, 1, 3]), n("Reshape", ["o4t", "oshape"], ["out"])]
        inits.append(c("one", np.array([1], np.int64)))
    elif kind == "gqa":
        t = np.arange(max_pos, dtype=np.float32)[:, None] * (1e4 ** (-np.arange(0, hd, 2) / hd))[None]
        inits += [c("cos", np.cos(t).astype(np.float32)), c("sin", np.sin(t).astype(np.float32)), c("one", np.array([1], np.int64))]
        nodes = [n("Cast", ["p"], ["seqlens_k"], to=TP.INT32), n("Add", ["p", "one"], ["tot1"]),
                 n("Squeeze", ["tot1"], ["tot64"]), n("Cast", ["tot64"], ["total"], to=TP.INT32),
                 n("GroupQueryAttention", ["q", "k", "v", "pk", "pv", "seqlens_k", "total", "cos", "sin"], ["out", "prk", "prv"],
                   domain="com.microsoft", num_heads=nh, kv_num_heads=kv, scale=hd ** -0.5, do_rotary=1)]
    else:
        raise KeyError(kind)
    g = helper.make_graph(nodes, kind, ins, outs, inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", opset), helper.make_opsetid("com.microsoft", 1)])
    m.ir_version = 10
    return m.SerializeToString()


def bench_attention(work: Path, threads: int, context: int, capacity: int, calls: int = 300) -> dict:
    """One layer at Qwen2.5-0.5B's attention shape (14 q heads, 2 KV heads, head_dim 64), one decode
    token over `context` cached positions in a `capacity`-row buffer bound as past and present."""
    import onnxruntime as ort

    nh, kv, hd = 14, 2, 64
    rng = np.random.default_rng(3)
    feeds = {"q": rng.standard_normal((1, 1, nh * hd)), "k": rng.standard_normal((1, 1, kv * hd)),
             "v": rng.standard_normal((1, 1, kv * hd))}
    feeds = {k: v.astype(np.float32) for k, v in feeds.items()}
    mask = np.full((1, 1, 1, capacity), -np.inf, np.float32)
    mask[..., : context + 1] = 0
    out = {}
    for kind in ("fold+scatter", "gqa", "attention24"):
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.log_severity_level = threads, 3
        s = ort.InferenceSession(attention_graph(kind, nh, kv, hd, 32768), so, providers=["CPUExecutionProvider"])
        cache = [rng.standard_normal((1, kv, capacity, hd)).astype(np.float32) for _ in range(2)]
        vals = [ort.OrtValue.ortvalue_from_numpy(a) for a in cache]
        io = s.io_binding()
        used = {i.name for i in s.get_inputs()}
        for name, a in {**feeds, "p": np.array([context], np.int64), "mask": mask}.items():
            if name in used:
                io.bind_cpu_input(name, a)
        io.bind_ortvalue_input("pk", vals[0]), io.bind_ortvalue_input("pv", vals[1])
        io.bind_output("out", "cpu")
        io.bind_ortvalue_output("prk", vals[0]), io.bind_ortvalue_output("prv", vals[1])
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter()
            s.run_with_iobinding(io)
            ts.append((time.perf_counter() - t0) * 1e6)
        out[kind] = {"us": bp.stats(ts[20:]), "in_place": bool(vals[0].data_ptr() == io.get_outputs()[1].data_ptr())}
    return out


# ----------------------------------------------------------------------------- vision / sam2


def bench_graphs(what: str, work: Path, fp32: Path, threads: int, rounds: int) -> dict:
    import onnxruntime as ort

    rng = np.random.default_rng(1)
    if what == "vision":
        src = fp32 / "vision.onnx"
        x = {"pixel_values": rng.standard_normal((3, 3, 448, 448)).astype(np.float32)}
        old = unfused(work, fp32, "vision")
        v = {
            "fp32": src,
            "int8 MatMul (bundle)": build(work, fp32, "vision-int8", lambda d: int8_dynamic(src, d)),
            "fp32, unfused attention": old,
            "int8 MatMul, unfused attention": build(work, fp32, "vision-unfused-int8", lambda d: int8_dynamic(old, d)),
            "int8 every MatMul, unfused attention": build(work, fp32, "vision-unfused-int8-all",
                                                          lambda d: int8_dynamic(old, d, const_b_only=False)),
            "fp32 + transformers optimizer (vit)": build(work, fp32, "vision-opt",
                                                         lambda d: transformer_opt(src, d, "vit", 16, 1024)),
        }
        opt = v["fp32 + transformers optimizer (vit)"]
        v["optimizer + int8 MatMul"] = build(work, fp32, "vision-opt-int8", lambda d: int8_dynamic(opt, d))
    else:
        src = fp32 / "sam2_encoder.onnx"
        x = {"image": rng.standard_normal((3, 3, 1024, 1024)).astype(np.float32)}
        old = unfused(work, fp32, "sam2_encoder")
        v = {
            "fp32": src,
            "int8 MatMul (bundle)": build(work, fp32, "sam2-int8", lambda d: int8_dynamic(src, d)),
            "fp32, unfused attention + pos-embed Resize": old,
            "int8 MatMul, unfused": build(work, fp32, "sam2-unfused-int8", lambda d: int8_dynamic(old, d)),
            "int8 every MatMul, unfused": build(work, fp32, "sam2-unfused-int8-all",
                                                lambda d: int8_dynamic(old, d, const_b_only=False)),
            "int8 MatMul+Conv": build(work, fp32, "sam2-int8-conv", lambda d: int8_dynamic(src, d, ops=("MatMul", "Conv"))),
        }
    _PLANNER.clear()
    # no CPU arena, as the runtime loads these graphs (gondola_rt.bundle.NO_ARENA_GRAPHS); with it,
    # each SAM2 session would keep ~3 GB
    sessions = {k: session(p, threads, arena=False) for k, p in v.items()}
    if what == "sam2":
        sessions["int8 MatMul, ORT_ENABLE_EXTENDED"] = session(v["int8 MatMul (bundle)"], threads, arena=False,
                                                               level=ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED)
        sessions["int8 MatMul, with the CPU arena"] = session(v["int8 MatMul (bundle)"], threads)
    names = list(sessions)
    times = {k: [] for k in names}
    outs = {}
    for r in range(rounds + 1):
        for k in names[r % len(names):] + names[: r % len(names)]:
            t0 = time.perf_counter()
            y = sessions[k].run(None, x)
            if r:
                times[k].append((time.perf_counter() - t0) * 1e3)
            outs.setdefault(k, y)
    res = {}
    for k in names:
        res[k] = {"ms": bp.stats(times[k]), "cosine": min(bp.cosine(a, b) for a, b in zip(outs[k], outs["fp32"]))}
    if what == "sam2":
        dec = session(fp32 / "sam2_decoder.onnx", threads)
        prompt = rng.standard_normal((3, 1, 256)).astype(np.float32)

        def masks(y):
            return dec.run(None, {"image_embed": y[0], "feat_s0": y[1], "feat_s1": y[2], "prompt_embeds": prompt})[0] > 0
        ref = masks(outs["fp32"])
        for k in names:
            m = masks(outs[k])
            inter, union = (m & ref).sum(axis=(-2, -1)), (m | ref).sum(axis=(-2, -1))
            res[k]["mask_iou_min"] = float(np.where(union == 0, 1, inter / np.maximum(union, 1)).min())
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache" / "gondola-rt" / "bench_planner")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--what", default="attention,llm,vision,sam2")
    ap.add_argument("--tokens", type=int, default=16, help="timed decode tokens per variant (after 3 warm-up)")
    ap.add_argument("--context", type=int, default=1000, help="KV cache length the decode steps start from")
    ap.add_argument("--rounds", type=int, default=2, help="timed vision / sam2 rounds (after one warm-up)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_planner_levers.json")
    args = ap.parse_args()
    _quiet()
    graphs_key, _ = bp.code_keys()
    fp32 = args.work / "fp32" / graphs_key
    if args.what != "attention" and not (fp32 / ".fp32-complete").is_file():
        raise SystemExit(f"no fp32 graphs at {fp32}: run `python bench/planner.py --prepare-only --work {args.work}` first")
    for stale in (args.work / "levers").glob("*"):
        if stale.name != graphs_key:  # variants of older fp32 graphs
            import shutil

            shutil.rmtree(stale, ignore_errors=True)
    res = {"threads": args.threads, "load_start": bp.load_str(), "bandwidth_gbs": bp.bandwidth_gbs()}
    for what in args.what.split(","):
        print(f"levers: {what} ...", file=sys.stderr, flush=True)
        if what == "attention":
            res["attention"] = bench_attention(args.work, args.threads, args.context, args.context + 256)
        elif what == "llm":
            res["llm"] = bench_llm(args.work, fp32, args.threads, args.tokens, args.context)
        else:
            res[what] = bench_graphs(what, args.work, fp32, args.threads, args.rounds)
    res["load_end"] = bp.load_str()
    bw = res["bandwidth_gbs"]
    print(f"threads {args.threads}; load {res['load_start']} -> {res['load_end']}; bandwidth {bw:.1f} GB/s")
    if "attention" in res:
        print(f"\n| one layer's attention, 1 token over {args.context} positions in a {args.context + 256}-row buffer "
              "| us per call | cache written in place |\n|---|---|---|")
        for k, r in res["attention"].items():
            print(f"| {k} | {bp.fmt_ms(r['us'])} | {'yes' if r['in_place'] else 'no'} |")
    if "llm" in res:
        print("\n| llm variant | weight bytes | decode ms/token | % of bound | logits cosine vs fp32 | top-1 agree |")
        print("|---|---|---|---|---|---|")
        for k, r in res["llm"]["decode"].items():
            bound = r["weight_bytes"] / (bw * 1e9) * 1e3
            print(f"| {k} | {r['weight_bytes'] / 1e9:.3f} GB | {bp.fmt_ms(r['ms'])} | {100 * bound / r['ms']['median']:.0f} % "
                  f"| {r['logits_cosine']:.4f} | {r['top1_agree']:.2f} |")
    if "llm" in res:
        print(f"\n| llm variant | prefill of {args.context} positions, ms (first run) |\n|---|---|")
        for k, r in res["llm"]["prefill"].items():
            print(f"| {k} | {r['ms']:.0f} ({r['cold_ms']:.0f}) |")
    for what in ("vision", "sam2"):
        if what in res:
            print(f"\n| {what} variant (3 views) | ms | cosine vs fp32 |" + (" mask IoU min |" if what == "sam2" else ""))
            print("|---|---|---|" + ("---|" if what == "sam2" else ""))
            for k, r in res[what].items():
                extra = f" {r['mask_iou_min']:.4f} |" if what == "sam2" else ""
                print(f"| {k} | {bp.fmt_ms(r['ms'])} | {r['cosine']:.5f} |{extra}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
