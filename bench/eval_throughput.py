"""Episodes per minute of `gondola-rt eval` on this machine: serial (1 worker), local worker
processes, and a Ray cluster (when --ray ADDRESS is given), on one suite, with every run's
episodes checked against the serial run's (task outcome, steps, history, final scene hash).

    python bench/eval_throughput.py [--jobs 2] [--ray HOST:PORT] [--level 1] [--episodes 2] [--seeds 0,1]

Per backend: wall time, episodes per minute, and the overhead per episode = (wall x workers -
the episodes' own wall time) / episodes: worker-slot time spent outside an episode (start-up,
scheduling, result transfer). A benchmark, not a test; run it on a quiet machine (the load
average is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from gondola_rt.eval.engine import LocalBackend, SerialBackend
from gondola_rt.eval.run import Outputs, identity, run_suite
from gondola_rt.eval.suite import build_suite, parse_int_list, suite_input


def _run(name: str, suite, backend, root: Path) -> dict:
    out = Outputs(root / name)
    t0 = time.perf_counter()
    rc = run_suite(suite, backend, out, quiet=True)
    wall = time.perf_counter() - t0
    doc = json.loads(out.results.read_text())
    eps = doc["episodes"]
    inside = sum(e["wall_s"] for e in eps)
    return {"name": name, "rc": rc, "workers": backend.workers, "episodes": len(eps), "wall_s": wall,
            "per_min": len(eps) / wall * 60, "overhead_s": (wall * backend.workers - inside) / len(eps),
            "episode_s": inside / len(eps), "ids": [identity(e) for e in eps]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--level", default="1")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--cell", default="gembench4")
    ap.add_argument("--max-steps", type=int, default=25)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--ray", metavar="ADDRESS", help="also run on this Ray cluster (all its CPUs)")
    a = ap.parse_args()
    suite = build_suite(suite_input(None, {"levels": parse_int_list(a.level, "--level"), "episodes": a.episodes,
                                           "seeds": parse_int_list(a.seeds, "--seeds"), "cell": a.cell,
                                           "max_steps": a.max_steps}))
    print(f"suite: {len(suite.units())} episodes ({len(suite.tasks)} tasks x {suite.episodes} x {len(suite.seeds)} "
          f"seeds), cell {suite.cell}; {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}", flush=True)
    root = Path(tempfile.mkdtemp(prefix="eval-bench-"))
    runs = [_run("serial", suite, SerialBackend(), root)]
    if a.jobs > 1:
        runs.append(_run(f"local x{a.jobs}", suite, LocalBackend(a.jobs), root))
    if a.ray:
        from gondola_rt.eval.ray_backend import RayBackend

        b = RayBackend(a.ray)
        runs.append(_run(f"ray x{b.connect() and b.workers}", suite, b, root))
    print(f"load at the end {os.getloadavg()[0]:.2f}\n")
    print("| backend | workers | episodes | wall s | episodes/min | s per episode inside | overhead s per episode | "
          "equal to serial |")
    print("|---|---:|---:|---:|---:|---:|---:|---|")
    ok = True
    for r in runs:
        same = r["ids"] == runs[0]["ids"]
        ok &= same and r["rc"] == 0
        print(f"| {r['name']} | {r['workers']} | {r['episodes']} | {r['wall_s']:.1f} | {r['per_min']:.1f} | "
              f"{r['episode_s']:.2f} | {r['overhead_s']:.2f} | {'yes' if same else 'NO'} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
