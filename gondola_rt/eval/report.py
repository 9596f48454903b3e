"""The suite's report: the results JSON (`write_json` of the document), a Markdown table and a PNG
of success per level with ± std error bars, drawn with Pillow (a runtime dependency already)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from gondola_rt.loop import STAGES


def _pct(m: float, s: float | None = None) -> str:
    return f"{100 * m:.1f} ± {100 * s:.1f}" if s is not None else f"{100 * m:.1f}"


def markdown(doc: Mapping[str, Any]) -> str:
    suite, summary = doc["suite"], doc["summary"]
    seeds = ", ".join(map(str, suite["seeds"]))
    lines = [f"# gondola-rt eval: {suite['planner']} planner + {suite['policy']} policy", "",
             f"{len(suite['tasks'])} tasks, {suite['episodes']} episodes per task and seed, seeds {seeds}; cell "
             f"{suite['cell']} (cameras {', '.join(suite['cameras'])}), at most {suite['max_steps']} steps; "
             f"backend {doc['backend']['name']} with {doc['backend']['workers']} workers; "
             f"{doc['episodes_done']} of {doc['episodes_total']} episodes"
             + (" (incomplete: finish with --resume)" if doc["episodes_done"] < doc["episodes_total"] else "") + ".",
             ""]
    for ac, s in summary.items():
        lines += [f"## AC={ac}: success per level (%, mean ± std over seeds)", "",
                  "| level | tasks | episodes | success | errors |", "|---|---:|---:|---:|---:|"]
        for lv, r in s["levels"].items():
            lines.append(f"| {lv} | {r['tasks']} | {r['episodes']} | {_pct(r['mean'], r['std'])} | {r['errors']} |")
        a = s["all"]
        lines += [f"| all | {len(s['tasks'])} | {a['episodes']} | {_pct(a['mean'], a['std'])} | {a['errors']} |", "",
                  f"### AC={ac}: per task", "", "| task | level | success (all episodes) | mean ± std over seeds | errors |",
                  "|---|---:|---:|---:|---:|"]
        for name, t in s["tasks"].items():
            lines.append(f"| {name} | {t['level']} | {t['successes']}/{t['episodes']} ({_pct(t['success_rate'])}) | "
                         f"{_pct(t['mean'], t['std'])} | {t['errors']} |")
        lines += ["", f"### AC={ac}: latency per loop step (ms: mean / median / p90 of the episodes' means)", "",
                  "| stage | " + " | ".join(f"level {lv}" for lv in s["levels"]) + " | all |",
                  "|---|" + "---:|" * (len(s["levels"]) + 1)]
        for st in STAGES:
            cells = [s["levels"][lv]["latency"][st] for lv in s["levels"]] + [s["latency"][st]]
            lines.append(f"| {st} | " + " | ".join(f"{c['mean_ms']:.0f} / {c['p50_ms']:.0f} / {c['p90_ms']:.0f}"
                                                   for c in cells) + " |")
        lines.append("")
    p = doc.get("provenance") or {}
    git = p.get("gondola_rt") or {}
    cpu = p.get("cpu") or {}
    lines += ["## Provenance", "", f"- gondola-rt {git.get('version')} commit {git.get('commit')}"
              + (" (uncommitted changes)" if git.get("dirty") else ""),
              f"- command: `{' '.join(p.get('command') or [])}`", f"- CPU: {cpu.get('model')} ({cpu.get('cores')} cores)",
              f"- Python {(p.get('python') or {}).get('version')}, {p.get('platform')}", ""]
    return "\n".join(lines)


def plot_png(summary: Mapping[str, Any], path: Path, title: str = "success per level") -> None:
    """Bars of success per level (one colour per AC), whiskers at mean ± std over seeds."""
    from PIL import Image, ImageDraw, ImageFont

    acs = list(summary)
    levels = sorted({lv for s in summary.values() for lv in s["levels"]}, key=int)
    W, H, left, right, top, bottom = 640, 400, 60, 20, 40, 50
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    colors = [(52, 101, 164), (204, 102, 0), (78, 154, 6), (117, 80, 123)]
    x0, x1, y0, y1 = left, W - right, H - bottom, top

    def y(v: float) -> float:
        return y0 - (y0 - y1) * max(0.0, min(1.0, v))

    for t in range(0, 101, 20):
        yy = y(t / 100)
        d.line([(x0, yy), (x1, yy)], fill=(225, 225, 225))
        d.text((x0 - 30, yy - 6), f"{t}%", fill="black", font=font)
    d.line([(x0, y0), (x1, y0)], fill="black")
    d.line([(x0, y0), (x0, y1)], fill="black")
    d.text((x0, 12), title, fill="black", font=font)
    slot = (x1 - x0) / max(1, len(levels))
    bar = slot * 0.7 / max(1, len(acs))
    for li, lv in enumerate(levels):
        cx = x0 + slot * (li + 0.5)
        d.text((cx - 18, y0 + 8), f"level {lv}", fill="black", font=font)
        for ai, ac in enumerate(acs):
            r = summary[ac]["levels"].get(lv)
            if r is None:
                continue
            bx = cx - bar * len(acs) / 2 + ai * bar
            d.rectangle([bx + 2, y(r["mean"]), bx + bar - 2, y0], fill=colors[ai % len(colors)])
            mid = bx + bar / 2
            lo, hi = y(r["mean"] - r["std"]), y(r["mean"] + r["std"])
            d.line([(mid, lo), (mid, hi)], fill="black", width=2)
            d.line([(mid - 5, lo), (mid + 5, lo)], fill="black", width=2)
            d.line([(mid - 5, hi), (mid + 5, hi)], fill="black", width=2)
    for ai, ac in enumerate(acs):
        lx = x1 - 80 * (len(acs) - ai)
        d.rectangle([lx, 12, lx + 12, 24], fill=colors[ai % len(colors)])
        d.text((lx + 16, 12), f"AC={ac}", fill="black", font=font)
    path.parent.mkdir(parents=True, exist_ok=True)
    img.save(path, format="PNG")
