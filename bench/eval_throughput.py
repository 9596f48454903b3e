"""Episodes per minute of `gondola-rt eval` on this machine: serial (1 worker), local worker
processes, and a Ray cluster (when --ray ADDRESS is given), on one suite, with every run's
episodes checked against the serial run's (task outcome, steps, history, final scene hash).

    python bench/eval_throughput.py [--jobs 2] [--ray HOST:PORT] [--level 1] [--episodes 2] [--seeds 0,1]

Per backend: wall time and episodes per minute; start-up (until the first result, less that
episode's own time: starting the workers, their imports and sim context, for Ray the actors);
episodes per minute from the first result to the last; and the overhead per episode = (wall x
workers - the episodes' own wall time) / episodes: worker-slot time spent outside an episode
(start-up, scheduling, result transfer, the tail where a worker waits for the last one). A benchmark, not a test; run it on a quiet machine (the load
average is printed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from gondola_rt.eval.engine import LocalBackend, SerialBackend
from gondola_rt.eval.run import identity
from gondola_rt.eval.suite import build_suite, parse_int_list, suite_input
from gondola_rt.sim.runner import WorkerConfig


def _run(name: str, suite, backend) -> dict:
    cfg = WorkerConfig(suite.cell_path, suite.cameras, max_steps=suite.max_steps)
    specs = [u.spec for u in suite.units()]
    got: dict[int, tuple[float, object]] = {}
    t0 = time.perf_counter()
    backend.run(specs, cfg, lambda i, o: got.setdefault(i, (time.perf_counter() - t0, o)))
    wall = time.perf_counter() - t0
    outs = [got[i][1] for i in range(len(specs))]
    ends = sorted(t for t, _ in got.values())
    inside = sum(o.wall_s for o in outs)
    first = min(got.values(), key=lambda x: x[0])
    n = len(outs)
    return {"name": name, "workers": backend.workers, "episodes": n, "wall_s": wall, "per_min": n / wall * 60,
            "startup_s": first[0] - first[1].wall_s,
            "steady_per_min": (n - 1) / (ends[-1] - ends[0]) * 60 if n > 1 else 0.0,
            "overhead_s": (wall * backend.workers - inside) / n, "episode_s": inside / n,
            "errors": sum(o.status == "error" for o in outs), "ids": [identity(o.to_dict()) for o in outs]}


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
    runs = [_run("serial", suite, SerialBackend())]
    if a.jobs > 1:
        runs.append(_run(f"local x{a.jobs}", suite, LocalBackend(a.jobs)))
    if a.ray:
        from gondola_rt.eval.ray_backend import RayBackend

        b = RayBackend(a.ray)
        runs.append(_run(f"ray x{b.connect() and b.workers}", suite, b))
    print(f"load at the end {os.getloadavg()[0]:.2f}\n")
    print("| backend | workers | episodes | wall s | episodes/min | start-up s | episodes/min after the first | "
          "s per episode inside | overhead s per episode | equal to serial |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    ok = True
    for r in runs:
        same = r["ids"] == runs[0]["ids"]
        ok &= same and r["errors"] == 0
        print(f"| {r['name']} | {r['workers']} | {r['episodes']} | {r['wall_s']:.1f} | {r['per_min']:.1f} | "
              f"{r['startup_s']:.1f} | {r['steady_per_min']:.1f} | {r['episode_s']:.2f} | {r['overhead_s']:.2f} | "
              f"{'yes' if same else 'NO'} |")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
