"""Benchmark (not a test): the 3D-LOTUS++ motion policy at the released widths on 4096 points.

    python bench/policy.py [--repeat 5] [--threads 1] [--points 4096] [--seed 0] [--markdown OUT.md]

One process, one cloud (a synthetic labelled tabletop, all four labels), the same inputs for every
engine: the index tensors are computed once by the Rust core (timed on their own) and fed to
- torch eager fp32: `export.lotus.model.MotionPlannerPTV3CA` (random weights, the released shapes),
  as the original computes it, and with the label-folded stem the ONNX graph uses (for transparency);
- ONNX Runtime fp32 and int8 (dynamic QInt8 MatMul) of the same model, exported here (block convs
  over rule books, docs/policy.md §2.7), and fp32 with the dense conv tables (the former graph), to
  show that lever in the same run.
Each engine gets one warm-up run, then `--repeat` timed runs, interleaved; the report gives the
median and the ratio to torch, with and without the index computation. The decoded decisions of
every engine are compared with torch's (argmax flips explained by torch's top-2 margin are noted).
Run it on a quiet machine: the header prints the load average before and after.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1, help="torch and ORT intra-op threads (default 1)")
    ap.add_argument("--points", type=int, default=4096)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--markdown", type=Path, default=None)
    args = ap.parse_args(argv)

    import numpy as np
    import torch

    from export.lotus.clouds import tabletop
    from export.lotus.onnx_policy import (compare, export_onnx, policy_inputs, quantize_int8, run_session, run_torch,
                                          session)
    from export.lotus.tiny import build_policy
    from gondola_rt import _core

    torch.set_num_threads(args.threads)
    load0 = os.getloadavg()
    model = build_policy("released", seed=args.seed)
    txt = np.random.default_rng(args.seed).standard_normal((4, 512)).astype(np.float32)
    cloud = tabletop(args.points, seed=args.seed)
    orders = [0, 1, 2, 3, 0]
    feeds = policy_inputs(model, cloud, txt, orders)
    coord = np.ascontiguousarray(feeds["feat"][:, :3])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        fp32 = export_onnx(model, Path(tmp) / "policy.onnx", txt)
        t_export = time.perf_counter() - t0
        quantize_int8(fp32, Path(tmp) / "policy.int8.onnx")
        dense = export_onnx(model, Path(tmp) / "policy.dense.onnx", txt, rule_books=False)
        folded = build_policy("released", seed=args.seed)
        folded.fold_label_stem = True  # the graph's label-folded stem, in torch
        engines = {
            "torch eager fp32": lambda: run_torch(model, feeds),
            "torch eager fp32, folded stem": lambda: run_torch(folded, feeds),
            "ORT fp32": (lambda s: lambda: run_session(s, feeds))(session(fp32, args.threads)),
            "ORT fp32, dense conv tables": (lambda s: lambda: run_session(s, feeds))(session(dense, args.threads)),
            "ORT int8": (lambda s: lambda: run_session(s, feeds))(session(Path(tmp) / "policy.int8.onnx", args.threads)),
        }
        outs = {name: fn() for name, fn in engines.items()}  # warm-up, and the outputs compared below
        times: dict[str, list[float]] = {name: [] for name in engines}
        idx_times: list[float] = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            _core.ptv3_indices(coord, orders, [128] * 5)
            idx_times.append(time.perf_counter() - t)
            for name, fn in engines.items():
                t = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t)
    load1 = os.getloadavg()

    ms = lambda v: 1e3 * float(np.median(v))  # noqa: E731
    idx_ms = ms(idx_times)
    # the index computation alone, many runs (it is short)
    many = []
    for _ in range(50):
        t = time.perf_counter()
        _core.ptv3_indices(coord, orders, [128] * 5)
        many.append(time.perf_counter() - t)
    idx_ms = min(idx_ms, ms(many))
    ref = outs["torch eager fp32"]
    base = ms(times["torch eager fp32"])
    lines = [
        f"# Policy benchmark: released 3D-LOTUS++ widths (68.7 M parameters), {args.points} points",
        "",
        f"- threads: {args.threads} (torch and ORT), repeat {args.repeat}, load average "
        f"{load0[0]:.2f} before / {load1[0]:.2f} after, {os.cpu_count()} CPUs; export took {t_export:.1f} s",
        f"- stage sizes: {[feeds[f'attn_inv{s}'].shape[0] for s in range(5)]} points; "
        f"stage-0 voxels {feeds['vox_members'].shape[0]}, largest repeat {feeds['vox_members'].shape[1]}",
        f"- Rust index computation (`_core.ptv3_indices`): median {idx_ms:.2f} ms",
        "",
        "| engine | graph ms (median) | + indices ms | speed-up vs torch eager | decisions vs torch |",
        "|---|---|---|---|---|",
    ]
    for name in engines:
        g = ms(times[name])
        r = compare(name, "fp32", ref, outs[name], cloud, feeds, model)
        flips = f"{r.pos_flips + r.rot_flips} flips ({r.pos_unexplained + r.rot_unexplained} unexplained), rel {r.rel:.1e}"
        lines.append(f"| {name} | {g:.0f} | {g + idx_ms:.0f} | {base / g:.2f}x ({(base + idx_ms) / (g + idx_ms):.2f}x "
                     f"with indices) | {flips if name != 'torch eager fp32' else '-'} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.markdown:
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
