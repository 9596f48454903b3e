"""The suite's numbers from its episodes: per level, success as mean ± std over the suite seeds
(each seed's level rate is the mean of its tasks' rates, as GemBench computes it; std is the
population standard deviation over the seeds, ddof=0), per task the rate over all its episodes
(and its own mean ± std over seeds), and per stage the latency of one loop step.

An episode with status "error" counts as a failure and is counted in `errors`.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from gondola_rt.loop import STAGES


def _mean_std(xs: Sequence[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=np.float64)
    return {"mean": float(a.mean()) if a.size else 0.0, "std": float(a.std()) if a.size else 0.0}


def _latency(eps: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, float]]:
    """Per stage: ms per loop step over all steps (mean), and the median and 90th percentile of
    the episodes' own per-step means."""
    steps = sum(int(e.get("num_steps") or 0) for e in eps)
    out = {}
    for s in STAGES:
        per_ep = [float(e["stage_ms"].get(s, 0.0)) / e["num_steps"] for e in eps
                  if e.get("num_steps") and e.get("stage_ms")]
        total = sum(float((e.get("stage_ms") or {}).get(s, 0.0)) for e in eps)
        out[s] = {"mean_ms": total / steps if steps else 0.0,
                  "p50_ms": float(np.percentile(per_ep, 50)) if per_ep else 0.0,
                  "p90_ms": float(np.percentile(per_ep, 90)) if per_ep else 0.0}
    return out


def _counts(eps: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    n = len(eps)
    k = sum(bool(e.get("success")) for e in eps)
    return {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0,
            "errors": sum(e.get("status") == "error" for e in eps)}


def aggregate(episodes: Sequence[Mapping[str, Any]], levels: Mapping[str, int], seeds: Sequence[int],
              action_chunks: Sequence[int]) -> dict[str, Any]:
    """{AC: {"levels": {lv: ...}, "tasks": {task: ...}, "latency": {...}, "all": ...}} over the
    episodes given (each with task, suite_seed, action_chunk, success, status, num_steps, stage_ms)."""
    out: dict[str, Any] = {}
    for ac in action_chunks:
        sub = [e for e in episodes if int(e["action_chunk"]) == ac]
        tasks: dict[str, Any] = {}
        for name in dict.fromkeys(e["task"] for e in sub):
            mine = [e for e in sub if e["task"] == name]
            per_seed = {str(s): _counts([e for e in mine if e.get("suite_seed") == s])["success_rate"]
                        for s in seeds if any(e.get("suite_seed") == s for e in mine)}
            tasks[name] = {"level": int(levels.get(name, 0)), **_counts(mine), "per_seed": per_seed,
                           **_mean_std(list(per_seed.values()))}
        lv_out: dict[str, Any] = {}
        for lv in sorted({t["level"] for t in tasks.values()}):
            members = [n for n, t in tasks.items() if t["level"] == lv]
            per_seed = {}
            for s in seeds:
                rates = [tasks[n]["per_seed"][str(s)] for n in members if str(s) in tasks[n]["per_seed"]]
                if rates:
                    per_seed[str(s)] = float(np.mean(rates))
            mine = [e for e in sub if e["task"] in members]
            lv_out[str(lv)] = {"tasks": len(members), **_counts(mine), "per_seed": per_seed,
                               **_mean_std(list(per_seed.values())), "latency": _latency(mine)}
        all_seed = {}
        for s in seeds:
            rates = [lv["per_seed"][str(s)] for lv in lv_out.values() if str(s) in lv["per_seed"]]
            if rates:
                all_seed[str(s)] = float(np.mean(rates))
        out[str(ac)] = {"levels": lv_out, "tasks": tasks, "latency": _latency(sub),
                        "all": {**_counts(sub), "per_seed": all_seed, **_mean_std(list(all_seed.values())),
                                "mean_steps": float(np.mean([e.get("num_steps") or 0 for e in sub])) if sub else 0.0}}
    return out
