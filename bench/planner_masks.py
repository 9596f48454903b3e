"""The planner's mask post-processing in numpy: Sa2VA's two bilinear resizes as composed matrices vs
one resize straight to the camera, and vs the two resizes done in sequence (bench/README.md).

    python bench/planner_masks.py [--views 3] [--phrases 2] [--size 480x640] [--sam2 1024] [--repeat 30]
                                  [--threads N]

Inputs: views × phrases random 4·N(0,1) low-res logits (sam2/4 square, 256×256 for the released
models) to H×W. Each variant gets one warm-up call, then the variants take turns `--repeat` times;
the report gives the median (p90) in ms. Before timing, the composed masks are checked against
the two resizes in sequence (`FAIL` and exit 1 if a sure pixel differs).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument("--phrases", type=int, default=2)
    ap.add_argument("--size", default="480x640", help="camera size HxW (default 480x640, i.e. 640×480 images)")
    ap.add_argument("--sam2", type=int, default=1024, help="SAM2 image size J (low-res logits are J/4)")
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--threads", type=int, default=None, help="BLAS threads (default: the library's own)")
    return ap.parse_args()


def main() -> int:
    a = _args()
    if a.threads is not None:  # before numpy loads its BLAS
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[var] = str(a.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import time

    import numpy as np

    from gondola_rt.planner import masks as pm
    from gondola_rt.planner.preprocess import resize_bilinear

    try:
        H, W = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        print(f"--size must be HxW (e.g. 480x640), got {a.size!r}", file=sys.stderr)
        return 2
    J, m, B = a.sam2, a.sam2 // 4, a.views * a.phrases
    x = (np.random.default_rng(0).standard_normal((B, m, m)) * 4).astype(np.float32)

    def composed_cold():
        pm._composed.cache_clear()
        return pm.masks_from_logits(x, J, (H, W))

    variants = {
        "one resize straight to the camera (not Sa2VA)": lambda: resize_bilinear(x, (H, W)) > 0,
        f"Sa2VA, two resizes in sequence (a {J}² float image per mask)":
            lambda: resize_bilinear(resize_bilinear(x, (J, J)), (H, W)) > 0,
        "Sa2VA, composed matrices (cached), the runtime": lambda: pm.masks_from_logits(x, J, (H, W)),
        "Sa2VA, composed matrices, building them too (first call at a size)": composed_cold,
    }

    seq = resize_bilinear(resize_bilinear(x, (J, J)), (H, W))
    sure = np.abs(seq) > 1e-5
    bad = int((pm.masks_from_logits(x, J, (H, W)) != (seq > 0))[sure].sum())
    if bad:
        print(f"FAIL: composed masks differ from the sequential resizes at {bad} sure pixels", file=sys.stderr)
        return 1

    load_start = os.getloadavg()[0]
    times: dict[str, list[float]] = {k: [] for k in variants}
    for f in variants.values():
        f()
    for _ in range(a.repeat):
        for k, f in variants.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)

    print(f"{a.views} views × {a.phrases} phrases, {m}×{m} logits → {J}² → {H}×{W}; {a.repeat} rounds; "
          f"BLAS threads {a.threads or 'default'}; load {load_start:.2f} → {os.getloadavg()[0]:.2f}")
    print("\n| variant | ms, median (p90) |\n|---|---|")
    for k, ts in times.items():
        print(f"| {k} | {np.median(ts):.1f} ({np.percentile(ts, 90):.1f}) |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
