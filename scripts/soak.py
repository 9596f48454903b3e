"""The soak: N consecutive `gondola-rt --sim` episodes in ONE process, watching for leaks.

Each episode is the one `gondola-rt --sim` runs (`gondola_rt.sim.runner.SimContext.run`: a fresh
pybullet scene, the loop `run_episode`, the scene closed), through one context kept for the whole
run as the CLI keeps it, cycling over the tasks (default: every level-1 task) with the seed
advancing each cycle. After every episode it samples this process's resident memory (VmRSS), open
file descriptors (/proc/self/fd) and threads (/proc/self/status, native threads included), and the
episode's mean loop-step latency (observe + plan + fuse + policy + execute, per step).

    nice -n 10 .venv/bin/python scripts/soak.py --episodes 1000 --out results/soak \
        --png docs/soak.png --reliability-dir results/reliability-long    # the issue's 1000 episodes
    nice -n 10 .venv/bin/python scripts/soak.py --minutes 30 --out results/soak   # as many as fit
    .venv/bin/python scripts/soak.py --from-csv results/soak/soak.csv --out results/soak  # re-plot, re-judge

It writes OUT/soak.csv (one row per episode), OUT/soak.json (the verdict and its figures) and a
PNG (OUT/soak.png, or --png). The verdict compares the first 10 % of the episodes after the
warm-up (the first 10 %) with the last 10 %: the median RSS, fds and threads of the last grew less
than 1 % over those of the first (medians, so memory the allocator holds for an episode and hands
back is no growth; the peak is reported), and the median loop-step latency of the last lies within
the interquartile range of the first (the noise of a loaded machine). Exit status 0 when every
part passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))

RUN_KEYS = ("command", "wall_s", "tasks", "planner", "policy", "cell", "fusion_threads", "action_chunk", "max_steps")
WARMUP = 0.10  # the share of episodes before the baseline
WINDOW = 0.10  # the share of episodes in each latency window
MAX_GROWTH = 0.01  # RSS, fds and threads after the warm-up
FIELDS = ["episode", "task", "seed", "status", "steps", "wall_s", "step_ms", "rss_mb", "fds", "threads"]


@dataclass
class Sample:
    episode: int
    task: str
    seed: int
    status: str
    steps: int
    wall_s: float
    step_ms: float  # the episode's mean loop-step latency
    rss_mb: float
    fds: int
    threads: int


def _status_kb(field: str) -> int:
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def process_figures() -> tuple[float, int, int]:
    """(resident MiB, open fds, threads) of this process now."""
    return _status_kb("VmRSS") / 1024.0, len(os.listdir("/proc/self/fd")), _status_kb("Threads")


def _median(xs: Sequence[float]) -> float:
    s = sorted(xs)
    n = len(s)
    return (s[(n - 1) // 2] + s[n // 2]) / 2.0


def _quantile(xs: Sequence[float], q: float) -> float:
    s = sorted(xs)
    pos = q * (len(s) - 1)
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def verdict(samples: Sequence[Sample]) -> dict[str, Any]:
    """The soak's verdict over `samples` (see the module docstring); every figure it used is in it."""
    n = len(samples)
    if n < 3:
        raise ValueError(f"a verdict needs at least 3 episodes (warm-up, start, end), got {n}")
    warm = max(1, math.ceil(WARMUP * n))
    win = max(1, math.ceil(WINDOW * n))
    out: dict[str, Any] = {"episodes": n, "warmup_episodes": warm, "window_episodes": win, "max_growth": MAX_GROWTH}
    ok = True
    for name in ("rss_mb", "fds", "threads"):
        # medians of a window, not single samples: a transient (memory the allocator hands back an
        # episode later, a thread that is ending) is no growth; a leak moves the median
        base = _median([float(getattr(s, name)) for s in samples[warm:warm + win]])
        end = _median([float(getattr(s, name)) for s in samples[-win:]])
        peak = max(float(getattr(s, name)) for s in samples[warm:])
        growth = (end - base) / base if base else math.inf
        passed = growth < MAX_GROWTH
        out[name] = {"after_warmup": base, "end": end, "peak_after_warmup": peak, "growth": growth, "passed": passed}
        ok &= passed
    start = [s.step_ms for s in samples[warm:warm + win] if s.steps]
    end_w = [s.step_ms for s in samples[-win:] if s.steps]
    if start and end_w:
        lo, hi = _quantile(start, 0.25), _quantile(start, 0.75)
        med_s, med_e = _median(start), _median(end_w)
        passed = lo <= med_e <= hi
        out["step_ms"] = {"start_median": med_s, "start_iqr": [lo, hi], "end_median": med_e,
                          "change": (med_e - med_s) / med_s if med_s else math.inf, "passed": passed}
    else:
        passed = False
        out["step_ms"] = {"passed": False, "why": "no episode with a loop step in a window"}
    ok &= passed
    out["errors"] = sum(s.status == "error" for s in samples)
    out["passed"] = bool(ok)
    return out


class CsvLog:
    """soak.csv, a row appended and flushed after each episode (a run cut off keeps its rows)."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "w", newline="", encoding="utf-8")
        self._w = csv.DictWriter(self._f, fieldnames=FIELDS)
        self._w.writeheader()

    def append(self, s: Sample) -> None:
        self._w.writerow({k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(s).items()})
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def read_csv(path: Path) -> list[Sample]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    if not rows or list(rows[0]) != FIELDS:
        raise ValueError(f"{path}: expected the columns {FIELDS}")
    ints = {"episode", "seed", "steps", "fds", "threads"}
    return [Sample(**{k: (int(v) if k in ints else float(v) if k not in ("task", "status") else v)
                      for k, v in r.items()}) for r in rows]


# --- the plot (Pillow: a core dependency, so the soak needs no plotting extra) --------------------------
def plot(path: Path, samples: Sequence[Sample], v: dict[str, Any], title: str) -> None:
    from PIL import Image, ImageDraw

    panels = [("rss_mb", "resident memory (MiB)"), ("fds", "open file descriptors"), ("threads", "threads"),
              ("step_ms", "loop-step latency (ms, per episode; line: running median of 25)")]
    W, PH, L, R, T = 900, 190, 70, 20, 40
    img = Image.new("RGB", (W, T + PH * len(panels) + 30), "white")
    d = ImageDraw.Draw(img)
    for j, line in enumerate(title.split("\n")):
        d.text((L, 4 + 13 * j), line, fill="black")
    n = len(samples)
    warm = v["warmup_episodes"]

    def x_of(i: float) -> float:
        return L + (W - L - R) * (i / max(1, n - 1))

    for k, (name, label) in enumerate(panels):
        top = T + k * PH + 18
        bottom = top + PH - 40
        ys = [float(getattr(s, name)) for s in samples]
        lo, hi = min(ys), max(ys)
        if name != "step_ms":  # show the 1 % band around the baseline, so flat reads as flat
            base = v[name]["after_warmup"]
            lo, hi = min(lo, base * (1 - MAX_GROWTH)), max(hi, base * (1 + MAX_GROWTH))
        if hi - lo < 1e-9:
            lo, hi = lo - 1, hi + 1

        def y_of(y: float) -> float:
            return bottom - (bottom - top) * (y - lo) / (hi - lo)

        d.rectangle([L, top, W - R, bottom], outline="black")
        if x_of(warm - 1) > L + 1:
            d.rectangle([L + 1, top + 1, x_of(warm - 1), bottom - 1], fill=(235, 235, 235))
        verdict_part = v[name]["passed"] if name in v else None
        d.text((L, top - 15), f"{label}: {'PASS' if verdict_part else 'FAIL'}", fill="black")
        d.text((4, top - 4), f"{hi:.1f}", fill="black")
        d.text((4, bottom - 10), f"{lo:.1f}", fill="black")
        if name != "step_ms":
            for frac in (1 - MAX_GROWTH, 1 + MAX_GROWTH):
                y = y_of(v[name]["after_warmup"] * frac)
                d.line([L, y, W - R, y], fill=(150, 200, 150))
            d.line([(x_of(i), y_of(y)) for i, y in enumerate(ys)] if n > 1 else [(L, y_of(ys[0]))] * 2,
                   fill=(20, 60, 200), width=2)
        else:
            for i, y in enumerate(ys):
                px, py = x_of(i), y_of(y)
                d.ellipse([px - 1.5, py - 1.5, px + 1.5, py + 1.5], fill=(130, 150, 225))
            run = [_median(ys[max(0, i - 12):i + 13]) for i in range(n)]
            d.line([(x_of(i), y_of(y)) for i, y in enumerate(run)] if n > 1 else [(L, y_of(run[0]))] * 2,
                   fill=(200, 40, 40), width=2)
        d.text((L, bottom + 3), "0", fill="black")
        d.text((W - R - 40, bottom + 3), f"{n - 1}", fill="black")
    d.text((L, img.height - 20), "episode (grey: warm-up; green: +-1 % of the median of the first 10 % after it)",
           fill="black")
    img.quantize(colors=64).save(path, optimize=True)


# --- the run ------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    from gondola_rt.cell.option import choose_cell
    from gondola_rt.sim.runner import EpisodeSpec, SimContext
    from gondola_rt.sim.tasks import all_tasks

    registry = all_tasks()
    tasks = [t for t in (args.task or []) if t] or [n for n, t in registry.items() if t.level == 1]
    unknown = [t for t in tasks if t not in registry]
    if unknown:
        print(f"soak: unknown task(s) {unknown} (known: {', '.join(registry)})", file=sys.stderr)
        return 2
    chosen = choose_cell(args.cell, None)
    ctx = SimContext(str(chosen.cell.path), args.fusion_threads, args.planner, "geometric", chosen.cameras)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    samples: list[Sample] = []
    log = CsvLog(out / "soak.csv")
    t_end = time.monotonic() + args.minutes * 60 if args.minutes else math.inf
    t0 = time.monotonic()
    i = 0
    while (args.episodes is None or i < args.episodes) and time.monotonic() < t_end:
        task = tasks[i % len(tasks)]
        seed = args.seed + i // len(tasks)
        o = ctx.run(EpisodeSpec(task, seed, args.ac), max_steps=args.max_steps)
        steps = int(o.num_steps)
        step_ms = sum(o.stage_ms.values()) / steps if steps else 0.0
        rss, fds, threads = process_figures()
        samples.append(Sample(i, task, seed, o.status, steps, float(o.wall_s), step_ms, rss, fds, threads))
        log.append(samples[-1])
        i += 1
        if i % args.print_every == 0:
            print(f"soak: {i} episodes, {time.monotonic() - t0:.0f} s: RSS {rss:.1f} MiB, {fds} fds, {threads} threads, "
                  f"{step_ms:.0f} ms/step ({task} seed {seed}: {o.status})", file=sys.stderr, flush=True)
    log.close()
    meta = dict(command=["python", "scripts/soak.py", *sys.argv[1:]], wall_s=round(time.monotonic() - t0, 1),
                tasks=tasks, planner=args.planner, policy="geometric", cell=str(chosen.cell.path),
                fusion_threads=args.fusion_threads, action_chunk=args.ac, max_steps=args.max_steps)
    return report(samples, out, Path(args.png) if args.png else out / "soak.png", meta, args.reliability_dir)


def summary(v: dict[str, Any]) -> str:
    rss, fds, thr, lat = v["rss_mb"], v["fds"], v["threads"], v["step_ms"]
    return (f"medians of the first {v['window_episodes']} episodes after the {v['warmup_episodes']}-episode warm-up -> "
            f"the last {v['window_episodes']}: RSS {rss['after_warmup']:.1f} -> {rss['end']:.1f} MiB "
            f"({100 * rss['growth']:+.2f} %, peak {rss['peak_after_warmup']:.1f}), fds {fds['after_warmup']:.0f} -> {fds['end']:.0f}, threads "
            f"{thr['after_warmup']:.0f} -> {thr['end']:.0f}; "
            + (f"loop-step latency median {lat['start_median']:.0f} ms (IQR {lat['start_iqr'][0]:.0f}-"
               f"{lat['start_iqr'][1]:.0f}) -> {lat['end_median']:.0f} ms" if "end_median" in lat else
               "no loop-step latency"))


def report(samples: Sequence[Sample], out: Path, png: Path, meta: dict[str, Any], reliability_dir: str | None) -> int:
    """The verdict, soak.json, the plot and (with `reliability_dir`) the docs table's `soak` row."""
    if len(samples) < 3:
        print(f"soak: only {len(samples)} episodes ran; a verdict needs 3", file=sys.stderr)
        return 1
    v = verdict(samples)
    v.update(meta)
    (out / "soak.json").write_text(json.dumps(v, indent=1) + "\n")
    tasks = meta.get("tasks") or sorted({s.task for s in samples})
    plot(png, samples, v, f"gondola-rt soak: {len(samples)} sim episodes in one process ({meta.get('planner', 'oracle')} "
         f"planner, geometric policy)\ntasks in turn: {', '.join(tasks)}")
    text = summary(v)
    print(f"soak: {len(samples)} episodes: {text}: {'PASS' if v['passed'] else 'FAIL'}", file=sys.stderr)
    print(f"soak: {out / 'soak.csv'}, {out / 'soak.json'}, {png}", file=sys.stderr)
    if reliability_dir:
        parts = [k for k in ("rss_mb", "fds", "threads", "step_ms") if not v[k]["passed"]]
        d = Path(reliability_dir)
        d.mkdir(parents=True, exist_ok=True)
        row = {"row": "soak", "cases": len(samples), "failures": len(parts), "tried": SOAK_TRIED,
               "outcome": f"planner {meta.get('planner', 'oracle')}: {text}; {v['errors']} episodes raised" + (f"; over the limit: {', '.join(parts)}"
                                                                      if parts else "")}
        (d / "soak.json").write_text(json.dumps(row, indent=1, sort_keys=True) + "\n")
    return 0 if v["passed"] else 1


SOAK_TRIED = ("consecutive gondola-rt --sim episodes in one process (scripts/soak.py: the planner of --planner, an "
              "oracle or a bundle, the geometric policy, the level-1 tasks in turn); RSS, open fds and threads sampled after every episode, the "
              "loop-step latency per episode; passes when the median of each in the last 10 % of episodes is < 1 % "
              "above that of the first 10 % after the warm-up (10 %), and the last 10 %'s median latency lies in the "
              "first's interquartile range")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, help="how many episodes (default: until --minutes)")
    ap.add_argument("--minutes", type=float, help="stop starting episodes after this many minutes")
    ap.add_argument("--task", action="append", help="a task to cycle through (repeat; default: every level-1 task)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ac", type=int, default=1, help="action chunk")
    ap.add_argument("--max-steps", type=int, default=25)
    ap.add_argument("--cell", default=None, help="as gondola-rt --cell (default: the CLI's default cell)")
    ap.add_argument("--planner", default="oracle", help="'oracle' or a model bundle directory")
    ap.add_argument("--fusion-threads", type=int, default=1, help="the fusion's threads (default 1: a shared machine)")
    ap.add_argument("--out", default="results/soak", help="folder for soak.csv, soak.json, soak.png")
    ap.add_argument("--png", help="write the plot here instead of OUT/soak.png")
    ap.add_argument("--print-every", type=int, default=10)
    ap.add_argument("--reliability-dir", help="also write the docs table's soak row here (scripts/reliability_table.py "
                    "reads results/reliability-long/ for the long run)")
    ap.add_argument("--from-csv", type=Path, help="run nothing: the verdict, JSON, plot and row of an earlier soak.csv")
    a = ap.parse_args(argv)
    if a.from_csv is not None:
        out = Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        samples = read_csv(a.from_csv)
        meta: dict[str, Any] = {"tasks": list(dict.fromkeys(s.task for s in samples))}
        beside = a.from_csv.parent / "soak.json"  # the run's own settings, when its JSON is there
        if beside.is_file():
            meta.update({k: x for k, x in json.loads(beside.read_text()).items() if k in RUN_KEYS})
        meta["from_csv"] = str(a.from_csv)
        return report(samples, out, Path(a.png) if a.png else out / "soak.png", meta, a.reliability_dir)
    if a.episodes is None and a.minutes is None:
        ap.error("give --episodes N or --minutes M")
    return run(a)


if __name__ == "__main__":
    raise SystemExit(main())
