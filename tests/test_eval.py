"""`gondola-rt eval` without a cluster: the suite from TOML and options, the aggregation (mean ±
std over seeds), serial and local worker runs giving the same episodes, a worker killed
mid-episode retried (then recorded as an error when it dies every time), --resume, the report."""

from __future__ import annotations

import json
import os
import signal
from dataclasses import dataclass
from pathlib import Path

import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
import gondola_rt._core  # noqa: F401

from gondola_rt.cli import main
from gondola_rt.eval.aggregate import aggregate
from gondola_rt.eval.engine import LocalBackend, SerialBackend
from gondola_rt.eval.run import Outputs, identity, run_suite
from gondola_rt.eval.suite import SEED_STRIDE, SuiteError, build_suite, suite_input
from gondola_rt.sim.runner import EpisodeSpec, WorkerConfig

CHEAP = {"tasks": ["push_button+0", "pick_cube+0"], "episodes": 2, "seeds": [0, 1], "cell": "gembench4",
         "max_steps": 6}


def _suite(**kw):
    return build_suite(suite_input(None, {**CHEAP, **kw}))


def test_a_toml_suite_with_options_over_it(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[suite]\nlevels = [1]\ntasks = ["pick_cylinder+0"]\nepisodes = 3\nseeds = [2, 7]\nac = [1, 5]\n'
                 'cell = "gembench4"\ncams = 2\nmax_steps = 9\n')
    s = build_suite(suite_input(str(f), {"episodes": 4, "ac": None}))
    assert s.tasks[0] == "pick_cylinder+0" and "pick_cube+0" in s.tasks and s.levels["pick_cylinder+0"] == 2
    assert s.episodes == 4 and s.seeds == (2, 7) and s.action_chunks == (1, 5) and s.max_steps == 9
    assert s.cameras == ("front", "left_shoulder") and s.source == str(f)
    units = s.units()
    assert len(units) == len(s.tasks) * 4 * 2 * 2 and len({u.key for u in units}) == len(units)
    u = next(u for u in units if u.suite_seed == 7 and u.episode == 3)
    assert u.spec.seed == 7 * SEED_STRIDE + 3
    assert units == s.units()  # the same order every time


@pytest.mark.parametrize("text, message", [
    ("episode = 3\nlevels = [1]\n", "s.toml: unknown key 'episode' (did you mean 'episodes'?)"),
    ("levels = [1, 6]\n", "s.toml: levels: expected integers 1..4"),
    ('tasks = ["pick_cub+0"]\n', "unknown task 'pick_cub+0' (did you mean 'pick_cube+0'"),
    ("levels = [1]\nac = [2]\n", "s.toml: ac: the action chunk is 1 or 5, got 2"),
    ("levels = [1\n", "not valid TOML"),
    ("seeds = [0]\n", "the suite has no tasks"),
])
def test_suite_errors_name_the_file_and_key(tmp_path, text, message):
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(SuiteError) as e:
        build_suite(suite_input(str(f), {}))
    assert message in str(e.value)


def test_an_option_error_names_the_option():
    with pytest.raises(SuiteError, match=r"--level: expected integers 1\.\.4"):
        build_suite(suite_input(None, {"levels": [5]}))


def _ep(task, seed, ok, ac=1, steps=2, status=None):
    return {"task": task, "suite_seed": seed, "action_chunk": ac, "success": ok,
            "status": status or ("success" if ok else "max_steps"), "num_steps": steps,
            "stage_ms": {"observe": 10.0 * steps, "execute": 30.0 * steps}}


def test_level_success_is_mean_and_std_over_seeds_of_the_mean_over_tasks():
    eps = [_ep("a", 0, True), _ep("a", 0, True), _ep("b", 0, False), _ep("b", 0, True),  # seed 0: a 1.0, b 0.5
           _ep("a", 1, False), _ep("a", 1, False), _ep("b", 1, True), _ep("b", 1, False, status="error"),  # 0, 0.5
           _ep("c", 0, True), _ep("c", 1, True)]
    s = aggregate(eps, {"a": 1, "b": 1, "c": 2}, [0, 1], [1])["1"]
    lv1 = s["levels"]["1"]
    assert lv1["per_seed"] == {"0": 0.75, "1": 0.25}
    assert lv1["mean"] == pytest.approx(0.5) and lv1["std"] == pytest.approx(0.25)  # population std over seeds
    assert lv1["errors"] == 1 and lv1["episodes"] == 8 and lv1["tasks"] == 2
    assert s["tasks"]["a"]["success_rate"] == 0.5 and s["tasks"]["a"]["std"] == pytest.approx(0.5)
    assert s["levels"]["2"]["mean"] == 1.0 and s["levels"]["2"]["std"] == 0.0
    assert s["latency"]["observe"]["mean_ms"] == pytest.approx(10.0) and s["latency"]["execute"]["p90_ms"] == 30.0


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The cheap suite run in this process: the reference every backend must reproduce."""
    out = Outputs(tmp_path_factory.mktemp("serial"))
    assert run_suite(_suite(), SerialBackend(), out, quiet=True) == 0
    return json.loads(out.results.read_text())


def test_local_workers_give_the_serial_episodes(serial, tmp_path):
    out = Outputs(tmp_path)
    assert run_suite(_suite(), LocalBackend(2), out, quiet=True) == 0
    doc = json.loads(out.results.read_text())
    assert [identity(e) for e in doc["episodes"]] == [identity(e) for e in serial["episodes"]]
    assert len({e["worker"] for e in doc["episodes"]}) == 2  # both workers ran episodes
    assert all(e["state_sha256"] for e in doc["episodes"])
    assert doc["provenance"]["threads"]["workers"] == 2 and doc["backend"]["name"] == "local"


@dataclass(frozen=True)
class KillingConfig(WorkerConfig):
    """A worker config whose workers SIGKILL themselves mid-episode while `marker` is missing
    (once: the first kill creates it) or always (`always`)."""

    marker: str = ""
    always: bool = False

    def context(self):
        ctx = super().context()
        real, marker, always = ctx._episode, Path(self.marker), self.always

        def episode(cls, spec, out, rec_dir, max_steps):
            if spec.seed == 1 and (always or not marker.exists()):
                marker.write_text(str(os.getpid()))
                os.kill(os.getpid(), signal.SIGKILL)
            return real(cls, spec, out, rec_dir, max_steps)

        ctx._episode = episode
        return ctx


def _specs():
    return [EpisodeSpec("push_button+0", s, 1) for s in (0, 1, 2)]


def test_a_worker_killed_mid_episode_has_its_episode_run_again(tmp_path):
    got = {}
    cfg = KillingConfig("gembench4", max_steps=6, marker=str(tmp_path / "killed"))
    LocalBackend(2).run(_specs(), cfg, lambda i, o: got.setdefault(i, o))
    assert sorted(got) == [0, 1, 2] and (tmp_path / "killed").exists()
    killed_pid = int((tmp_path / "killed").read_text())
    assert got[1].success and got[1].attempts == 2 and got[0].attempts == got[2].attempts == 1 and not got[1].worker.endswith(f":{killed_pid}")
    ref = SerialBackend()
    want = {}
    ref.run(_specs(), WorkerConfig("gembench4", max_steps=6), lambda i, o: want.setdefault(i, o))
    assert [identity(got[i].to_dict()) for i in range(3)] == [identity(want[i].to_dict()) for i in range(3)]


def test_a_worker_that_dies_every_time_is_an_error_after_the_retries(tmp_path):
    got = {}
    cfg = KillingConfig("gembench4", max_steps=6, marker=str(tmp_path / "killed"), always=True)
    LocalBackend(2, retries=1).run(_specs(), cfg, lambda i, o: got.setdefault(i, o))
    assert got[1].status == "error" and got[1].attempts == 2
    assert "worker failed 2 times: BrokenProcessPool" in got[1].reason
    assert got[0].success and got[2].success and got[0].attempts == got[2].attempts == 1  # only its own episode


def test_cli_eval_streams_the_log_resumes_and_reports(capsys, tmp_path):
    out = tmp_path / "ev"
    argv = ["eval", "--task", "push_button+0", "--episodes", "2", "--seeds", "0-1", "--cell", "gembench4",
            "--max-steps", "6", "--out", str(out)]
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert "[4/4 100.0%]" in err and "episodes/min, ETA" in err and "L1 100.0 ± 0.0" in err
    log = out / "results.episodes.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 5  # the header and one line per episode
    full = json.loads((out / "results.json").read_text())
    # as if the run had been killed after two episodes
    log.write_text("\n".join(lines[:3]) + "\n")
    (out / "results.json").unlink()
    with pytest.raises(SystemExit):
        main(argv)  # the log of an unfinished run: --resume or --overwrite
    assert "--resume to finish it" in capsys.readouterr().err
    assert main([*argv, "--resume"]) == 0
    err = capsys.readouterr().err
    assert "2 already in" in err and err.count(": SUCCESS in ") == 2
    doc = json.loads((out / "results.json").read_text())
    assert [identity(e) for e in doc["episodes"]] == [identity(e) for e in full["episodes"]]
    assert doc["resumed_episodes"] == 2 and doc["summary"]["1"]["levels"]["1"]["per_seed"] == {"0": 1.0, "1": 1.0}
    md = (out / "results.md").read_text()
    assert "| 1 | 1 | 4 | 100.0 ± 0.0 | 0 |" in md and "## Provenance" in md and "latency per loop step" in md
    from PIL import Image

    with Image.open(out / "success.png") as im:
        assert im.format == "PNG" and im.size == (640, 400)
    assert doc["provenance"]["cpu"]["cores"] >= 1 and doc["suite"]["seeds"] == [0, 1]


def _closed_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens there once it is closed


def test_cli_eval_option_errors(capsys, tmp_path):
    for argv, message in [
        (["eval"], "the suite has no tasks"),
        (["eval", "--level", "1", "--seeds", "3-1"], "--seeds '3-1': the range 3-1 is empty"),
        (["eval", "--level", "1", "--workers", "2"], "--workers and --cpus-per-worker are for --ray"),
        (["eval", "--level", "1", "--resume", "--overwrite", "--out", str(tmp_path)], "contradict each other"),
        (["eval", "--level", "1", "--out", str(tmp_path / "r"), "--ray", f"127.0.0.1:{_closed_port()}"],
         "no Ray head answers there"),
        (["eval", "--level", "1", "--ray", "auto", "--jobs", "2"], "--jobs is for local worker processes"),
    ]:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
        assert message in capsys.readouterr().err


def test_the_toml_example_in_docs_eval_md_is_a_valid_suite(tmp_path):
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "eval.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    (tmp_path / "gembench.toml").write_text(block)
    s = build_suite(suite_input(str(tmp_path / "gembench.toml"), {}))
    assert len(s.tasks) == 16 and s.episodes == 20 and s.seeds == (0, 1, 2, 3, 4) and len(s.units()) == 1600
