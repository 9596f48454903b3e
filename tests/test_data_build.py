"""`gondola-rt data build` end to end on a small dataset: masks against the simulator's
segmentation, the three datasets' contents, resume, determinism, stats/show, and the validator
passing the folder and naming the file and field of each corruption of a copy."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cell import load_cell
from gondola_rt.cli import main
from gondola_rt.data import rle
from gondola_rt.data.build import BuildConfig, build
from gondola_rt.data.long_horizon import JOIN_TEMPLATES
from gondola_rt.data.validate import validate
from gondola_rt.loop.plan_text import history_text, parse_plan
from gondola_rt.sim.cameras import decode_segmentation
from gondola_rt.sim.tasks import training_tasks
from gondola_rt.sim.tasks.train_variations import train_rng
from gondola_rt.sim.world import SimCell

VARIATIONS = ("put_cube_in_bowl+2", "push_button+3")


def jsonl(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines() if x.strip()]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "ds"
    report = build(BuildConfig(str(out), VARIATIONS, episodes=1, seed=3), progress=False)
    return out, report


def seg_ids(variation: str, seed: int) -> dict[str, tuple[int, int | None]]:
    """The scene's segmentation ids by name, from the task definition rebuilt in a fresh cell
    (the same build order gives the same body ids as the generating run)."""
    sim = SimCell(load_cell("gembench4"))
    try:
        training_tasks()[variation](train_rng(variation, seed)).build(sim)
        return {n: sim.segmentation_ids(n) for n in sim.objects}
    finally:
        sim.close()


def test_build_report_and_files(dataset):
    out, report = dataset
    assert [e.status for e in report.episodes] == ["done", "done"]
    assert report.lines["planning"] > 0 and report.lines["referring"] > 0 and report.lines["long_horizon"] > 0
    m = json.loads((out / "manifest.json").read_text())
    assert [e["variation"] for e in m["episodes"]] == list(VARIATIONS)
    for rel in m["files"]:
        assert (out / rel).is_file()
    assert not list(out.rglob("*.tmp-*"))


def test_masks_match_the_simulator_segmentation(dataset):
    out, _ = dataset
    lines = jsonl(out / "planning.jsonl")
    checked = 0
    for ep in {x["episode"] for x in lines}:
        meta = json.loads((out / ep / "meta.json").read_text())
        ids = seg_ids(meta["variation"], meta["seed"])
        with np.load(out / ep / "state.npz") as z:
            seg = z["segmentation"]
        body, link = decode_segmentation(seg)
        for x in (x for x in lines if x["episode"] == ep):
            k = x["keystep"]
            assert len(x["masks"]) == parse_plan(x["conversations"][1]["value"]).seg_count
            for m in x["masks"]:
                want = np.zeros(body.shape[1:], bool)  # (K,H,W)
                for name in m["names"]:
                    uid, lnk = ids[name]
                    sel = body[k] == uid
                    if lnk is not None:
                        sel &= link[k] == lnk
                    want |= sel
                got = np.stack([rle.decode(r) for r in m["rle"]])
                assert np.array_equal(got, want), (x["id"], m["phrase"])
                checked += 1
    assert checked >= 4
    # the object to grasp is seen in some view at the first keystep
    first = next(x for x in lines if x["keystep"] == 0 and x["plan"]["action"] == "grasp")
    assert any(rle.area(r) > 20 for r in first["masks"][0]["rle"])


def test_planning_lines(dataset):
    out, _ = dataset
    lines = jsonl(out / "planning.jsonl")
    bowl = [x for x in lines if x["variation"] == "put_cube_in_bowl+2"]
    actions = [x["plan"]["action"] for x in bowl]
    assert actions[0] == "grasp" and "move grasped object" in actions and actions[-1] == "release"
    for x in bowl:
        human = x["conversations"][0]["value"]
        assert human.count("<image>") == len(x["views"]) == 4
        assert f"Task: {x['instruction']}." in human
        if x["history"]:
            assert "You have completed the following action plans: " + ", ".join(x["history"]) in human
    rel = next(x for x in bowl if x["plan"]["action"] == "release")
    assert rel["history"] == ["grasp the " + bowl[0]["plan"]["object_phrase"],
                              "move the grasped object to " + rel["history"][1].split(" to ", 1)[1]]
    assert rel["masks"] == []
    with np.load(out / bowl[0]["episode"] / "state.npz") as z:
        assert z["tcp_pose"].shape == (len(bowl), 7) and z["action"].shape == (len(bowl), 8)
        assert bool(z["gripper_open"][0]) and not bool(z["gripper_open"][-1])
        np.testing.assert_allclose(z["action"][0, :7], z["tcp_pose"][1])


def test_referring_lines(dataset):
    out, _ = dataset
    ref = jsonl(out / "referring.jsonl")
    plan = {x["id"]: x for x in jsonl(out / "planning.jsonl")}
    for x in ref:
        names = [o["name"] for o in x["objects"]]
        assert len(names) == len(set(names))
        assert not any("robot" in n or "distractor" in n or any(c.isdigit() for c in n) for n in names)
        assert [t["value"] for t in x["conversations"][1::2]] == ["Sure, [SEG]."] * len(names)
        assert x["conversations"][0]["value"].endswith(f"Please segment one of the {names[0]}.")
        p = plan[x["id"]]
        for m in p["masks"]:  # the plan's phrase is an expression with the same masks
            o = next(o for o in x["objects"] if o["name"] == m["phrase"])
            a = np.stack([rle.decode(r) for r in o["rle"]])
            b = np.stack([rle.decode(r) for r in m["rle"]])
            assert (a | b).sum() > 0 and (b & ~a).sum() == 0  # the button's cap lies inside the button
    bowl = next(x for x in ref if x["variation"] == "put_cube_in_bowl+2")
    colours = {o["name"].split()[0] for o in bowl["objects"]}
    assert len(colours) == len(bowl["objects"])  # each object named with its palette colour


def test_long_horizon_lines(dataset):
    out, _ = dataset
    long = jsonl(out / "long_horizon.jsonl")
    plan = {x["id"]: x for x in jsonl(out / "planning.jsonl")}
    meta = {}
    for x in long:
        a, b = x["pair"]
        assert a.split("/")[1].split("+")[0] != b.split("/")[1].split("+")[0]  # two different tasks
        ma = meta.setdefault(a, json.loads((out / a / "meta.json").read_text()))
        mb = meta.setdefault(b, json.loads((out / b / "meta.json").read_text()))
        assert x["instruction"].startswith(ma["instruction"].split()[0])
        assert mb["instruction"][1:] in x["instruction"]
        assert 0 <= x["template"] < len(JOIN_TEMPLATES)
        src = plan[f"{x['pair'][0 if x['part'] == 'a' else 1]}/k{x['keystep']:02d}"]
        assert x["masks"] == src["masks"] and x["images"] == src["images"]
        if x["part"] == "b":
            assert x["history"][: len(ma["plan"])] == [
                history_text(p["action"], p["object_phrase"], p["location_phrase"]) for p in ma["plan"]]
            assert x["history"][len(ma["plan"]):] == src["history"]
        else:
            assert x["history"] == src["history"]


def test_resume_skips_finished_episodes_and_removes_partial_ones(dataset, tmp_path):
    out, _ = dataset
    copy = tmp_path / "ds"
    shutil.copytree(out, copy)
    stale = copy / "episodes" / VARIATIONS[0] / ".seed0004.tmp-999"
    stale.mkdir()
    (stale / "meta.json").write_text("{")
    before = json.loads((copy / "manifest.json").read_text())
    report = build(BuildConfig(str(copy), VARIATIONS, episodes=1, seed=3), progress=False)
    assert all(e.skipped for e in report.episodes)
    assert not stale.exists()
    assert json.loads((copy / "manifest.json").read_text()) == before
    with pytest.raises(Exception, match="generated with cams='gembench4'"):
        build(BuildConfig(str(copy), VARIATIONS, episodes=1, seed=3, cams="d435x3"), progress=False)


def test_validator_passes_and_names_each_corruption(dataset, tmp_path, capsys):
    out, _ = dataset
    assert validate(out) == []
    assert main(["data", "validate", str(out)]) == 0

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    lines = (bad / "planning.jsonl").read_text().splitlines()
    x = json.loads(lines[1])
    x["masks"][0]["rle"][1]["counts"] = x["masks"][0]["rle"][1]["counts"][:-3]
    lines[1] = json.dumps(x)
    y = json.loads(lines[2])
    y["conversations"][1]["value"] = "Grasp the red cube."  # no phrase, no [SEG]
    lines[2] = json.dumps(y)
    (bad / "planning.jsonl").write_text("\n".join(lines) + "\n")
    img = json.loads(lines[0])["images"][2]
    (bad / img).unlink()
    problems = validate(bad)
    text = "\n".join(problems)
    assert "planning.jsonl:2: field 'masks[0].rle[1].counts': RLE " in text
    assert "planning.jsonl:3: field 'conversations[1].value'" in text
    assert f"planning.jsonl:1: field 'images[2]': {bad / img} is missing" in text
    assert "field 'datasets.planning.sha256'" in text
    assert f"field 'files[{img!r}]'" in text
    capsys.readouterr()
    assert main(["data", "validate", str(bad)]) == 1
    assert "masks[0].rle[1].counts" in capsys.readouterr().out


def test_stats_and_show(dataset, tmp_path, capsys):
    out, _ = dataset
    assert main(["data", "stats", str(out)]) == 0
    text = capsys.readouterr().out
    for want in ("put_cube_in_bowl", "push_button", "mask area per view", "plan length", "history length"):
        assert want in text
    png = tmp_path / "grid.png"
    assert main(["data", "show", str(out), "--out", str(png), "--samples", "3"]) == 0
    from PIL import Image

    with Image.open(png) as im:
        assert im.width == 4 * 192 and im.height > 3 * 192


def test_an_interrupted_build_resumes_to_the_same_dataset(dataset, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out, _ = dataset
    target = tmp_path / "ds"
    cmd = [sys.executable, "-m", "gondola_rt.cli", "data", "build", str(target), "--variations", ",".join(VARIATIONS),
           "--episodes", "1", "--seed", "3", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = target / "episodes" / VARIATIONS[0] / "seed0003" / "meta.json"
    deadline = time.monotonic() + 120
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 130:  # interrupted (else it had already finished: nothing to resume)
        assert "rerun the same command to resume" in err
        assert not (target / "manifest.json").exists()
        for meta in target.glob("episodes/*/seed*/meta.json"):  # what is there is whole
            assert (meta.parent / "planning.jsonl").is_file() and (meta.parent / "state.npz").is_file()
    else:
        assert proc.returncode == 0, err
    resumed = build(BuildConfig(str(target), VARIATIONS, episodes=1, seed=3), progress=False)
    assert [e.status for e in resumed.episodes] == ["done", "done"]
    assert validate(target) == []
    assert json.loads((target / "manifest.json").read_text()) == json.loads((out / "manifest.json").read_text())


class _ChatServer:
    """A loopback OpenAI-compatible chat-completions endpoint: answers `reply(prompt)` (or fails
    with `status`), and records each request body."""

    def __init__(self, reply, status: int = 200):
        import http.server
        import threading

        self.requests: list[dict] = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization")})
                data = json.dumps({"choices": [{"message": {"role": "assistant",
                                                            "content": reply(body["messages"][0]["content"])}}]})
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.end_headers()
                self.wfile.write(data.encode())

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


def _joined(prompt: str) -> str:
    first = prompt.split("First: ")[1].split("\n")[0].rstrip(".")
    second = prompt.split("Second: ")[1].split("\n")[0]
    return f'"Please {first}, and after that {second}"'


def test_long_horizon_instructions_from_a_users_llm_are_kept_in_the_folder(dataset, tmp_path, monkeypatch):
    out, _ = dataset
    copy = tmp_path / "ds"
    shutil.copytree(out, copy)
    templated = {x["id"]: x for x in jsonl(copy / "long_horizon.jsonl")}
    server = _ChatServer(_joined)
    monkeypatch.setenv("GONDOLA_LLM_API_KEY", "sk-local")
    try:
        build(BuildConfig(str(copy), VARIATIONS, episodes=1, seed=3, instruction_llm=server.url,
                          instruction_llm_model="tiny-llm"), progress=False)
    finally:
        server.close()
    long = jsonl(copy / "long_horizon.jsonl")
    pairs = {tuple(x["pair"]) for x in long}
    assert len(server.requests) == len(pairs) >= 1  # one question per pair, not per line
    r = server.requests[0]
    assert r["path"] == "/v1/chat/completions" and r["body"]["model"] == "tiny-llm" and r["auth"] == "Bearer sk-local"
    for x in long:
        meta = json.loads((copy / x["pair"][0] / "meta.json").read_text())
        assert x["instruction"].startswith("Please " + meta["instruction"].rstrip("."))  # the LLM's, quotes stripped
        assert x["instruction"] != templated[x["id"]]["instruction"]
        assert x["conversations"][0]["value"] != templated[x["id"]]["conversations"][0]["value"]
    assert not validate(copy)
    # the answers stay in the folder: a rebuild with the endpoint gone asks nothing and writes the same lines
    cache = json.loads((copy / "long_horizon_instructions.json").read_text())
    assert len(cache) == len(pairs)
    build(BuildConfig(str(copy), VARIATIONS, episodes=1, seed=3, instruction_llm=server.url), progress=False)
    assert jsonl(copy / "long_horizon.jsonl") == long


def test_a_failing_or_rambling_llm_stops_the_build_naming_the_endpoint(dataset, tmp_path):
    from gondola_rt.data.build import BuildError

    out, _ = dataset
    for reply, status, match in ((lambda p: "x", 500, "HTTP 500"), (lambda p: "first\nsecond", 200, "one line"),
                                 (lambda p: "", 200, "1..300 characters")):
        copy = tmp_path / f"ds{status}{len(reply(''))}"
        shutil.copytree(out, copy)
        server = _ChatServer(reply, status)
        try:
            with pytest.raises(BuildError) as e:
                build(BuildConfig(str(copy), VARIATIONS, episodes=1, seed=3, instruction_llm=server.url),
                      progress=False)
        finally:
            server.close()
        assert f"{server.url}/chat/completions" in str(e.value) and match in str(e.value), str(e.value)


def test_data_build_takes_the_cell_with_cell_and_refuses_a_cell_given_as_cams(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["data", "build", str(tmp_path / "ds"), "--all", "--cams", "gembench4"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--cams gembench4: the cell is --cell gembench4" in err
    assert not (tmp_path / "ds").exists()
