"""scripts/soak.py's machinery on a short run: three sim episodes in one process write the CSV (one
row per episode, the sampled figures), the JSON verdict and the PNG; the verdict itself is checked
on made-up series (a flat run and one with transient peaks pass; 1 % more memory, one more fd or
thread, a slower end fail).
No timing is asserted: the latency verdict of three episodes means nothing (the long run's does).
The row `soak` of docs/reliability.md: this run in the normal suite, the documented long run in
results/reliability-long/soak.json (written by the script with --reliability-dir)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from reliability_record import record as record_row  # noqa: E402


def _soak():
    spec = importlib.util.spec_from_file_location("soak", ROOT / "scripts" / "soak.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["soak"] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


soak = _soak()


def _flat(n: int = 40) -> list:
    return [soak.Sample(i, "pick_cube+0", i, "success", 3, 1.0, 100.0 + (i % 5), 200.0, 12, 4) for i in range(n)]


def test_the_verdict_passes_a_flat_run_and_fails_each_kind_of_growth():
    v = soak.verdict(_flat())
    assert v["passed"] and v["warmup_episodes"] == 4 and v["window_episodes"] == 4
    assert v["rss_mb"]["growth"] == 0.0 and v["step_ms"]["start_iqr"][0] <= v["step_ms"]["end_median"]

    def grown(name: str, value: float, from_episode: int = 30) -> dict:
        s = [replace(x, **{name: value}) if x.episode >= from_episode else x for x in _flat()]
        return soak.verdict(s)

    assert not grown("rss_mb", 202.0)["rss_mb"]["passed"]  # +1 %
    assert grown("rss_mb", 201.9)["rss_mb"]["passed"]
    assert not grown("fds", 13)["passed"] and not grown("threads", 5)["passed"]
    peak = [replace(x, rss_mb=260.0) if x.episode in (20, 38) else x for x in _flat()]  # handed back after
    assert soak.verdict(peak)["passed"] and soak.verdict(peak)["rss_mb"]["peak_after_warmup"] == 260.0
    slow = grown("step_ms", 130.0, from_episode=36)
    assert not slow["step_ms"]["passed"] and not slow["passed"] and slow["rss_mb"]["passed"]
    warm = [replace(x, rss_mb=400.0) if x.episode < 3 else x for x in _flat()]  # the warm-up does not count
    assert soak.verdict(warm)["passed"]
    with pytest.raises(ValueError, match="at least 3 episodes"):
        soak.verdict(_flat(2))


def test_a_short_soak_writes_the_csv_the_verdict_and_the_plot(tmp_path):
    out = tmp_path / "soak"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "soak.py"), "--episodes", "3", "--task", "pick_cube+0",
                           "--task", "push_button+0", "--max-steps", "3", "--out", str(out), "--print-every", "1",
                           "--reliability-dir", str(tmp_path / "rows")],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    samples = soak.read_csv(out / "soak.csv")
    assert [(s.episode, s.task, s.seed) for s in samples] == [(0, "pick_cube+0", 0), (1, "push_button+0", 0),
                                                              (2, "pick_cube+0", 1)]
    for s in samples:
        assert s.status != "error" and 1 <= s.steps <= 3 and s.step_ms > 0 and s.wall_s > 0
        assert s.rss_mb > 10 and s.fds >= 3 and s.threads >= 1
    v = json.loads((out / "soak.json").read_text())
    again = soak.verdict(samples)  # the JSON is the verdict of the CSV's rows
    for k in ("passed", "warmup_episodes", "window_episodes"):
        assert v[k] == again[k]
    assert v["passed"] == (proc.returncode == 0)
    assert v["rss_mb"]["peak_after_warmup"] == pytest.approx(max(s.rss_mb for s in samples[1:]), abs=1e-3)
    assert v["planner"] == "oracle" and v["tasks"] == ["pick_cube+0", "push_button+0"]
    png = (out / "soak.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) < 200_000
    row = json.loads((tmp_path / "rows" / "soak.json").read_text())
    assert row["row"] == "soak" and row["cases"] == 3 and row["failures"] == sum(
        not v[k]["passed"] for k in ("rss_mb", "fds", "threads", "step_ms"))
    # --from-csv: the same verdict again, without running anything
    again_dir = tmp_path / "again"
    rc = soak.main(["--from-csv", str(out / "soak.csv"), "--out", str(again_dir)])
    assert rc == proc.returncode and json.loads((again_dir / "soak.json").read_text())["passed"] == v["passed"]
    record_row("soak", tried=soak.SOAK_TRIED, cases=len(samples),
               outcome="the machinery on 3 episodes: CSV rows, the JSON verdict of them, the PNG (the verdict of so "
               "few episodes is not the test: the long run's is)", failures=0)
