"""`gondola-rt eval --ray` against a real Ray cluster: two nodes on this machine (`ray start --head`
and a second `ray start --address`, one CPU each, loopback, a token of their own, 100 MB object
stores, no dashboard), torn down by process group even when a test fails.

The nodes run with a stand-in `torch` package on their PYTHONPATH, so a worker that imported
torch would find it and show it in sys.modules."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
import ray  # noqa: F401  (the dev extra installs it: a missing one is a failure, not a skip)

from gondola_rt.cli import main
from gondola_rt.eval.engine import SerialBackend
from gondola_rt.eval.ray_backend import RayBackend
from gondola_rt.eval.run import Outputs, identity, run_suite
from gondola_rt.eval.suite import build_suite, suite_input

CHEAP = {"tasks": ["push_button+0", "pick_cube+0"], "episodes": 1, "seeds": [0, 1], "cell": "gembench4",
         "max_steps": 6}  # 4 episodes
STORE = 100 * 2**20
LOOPBACK_PATCH = """
import ray._private.services as _services
_services.resolve_ip_for_localhost = lambda host: "127.0.0.1" if _services.is_localhost(host) else host
_services.get_node_ip_address = lambda address=None: "127.0.0.1"
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_port(port: int, proc: subprocess.Popen, log: Path, deadline: float) -> None:
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ray start exited {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"the Ray head did not listen on {port}:\n{log.read_text()[-3000:]}")


@pytest.fixture(scope="module")
def cluster():
    root = Path(tempfile.mkdtemp(prefix="gr", dir="/tmp"))  # short: Ray's unix sockets live under it
    stub = root / "stub" / "torch"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("STUB = True\n")
    # Every process of the test cluster stays on loopback: Ray replaces a loopback --node-ip-address
    # with the host's routable address, so its two resolvers are pinned for the cluster's Python
    # processes (sitecustomize on their PYTHONPATH) and for this driver.
    (stub.parent / "sitecustomize.py").write_text(LOOPBACK_PATCH)
    exec(LOOPBACK_PATCH, {})
    port = _free_port()
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "PYTHONPATH": str(stub.parent),
           "GONDOLA_RT_CACHE": str(root / "cache"), "RAY_USAGE_STATS_ENABLED": "0"}
    ray_bin = str(Path(sys.executable).with_name("ray"))
    common = ["--block", "--num-cpus", "1", "--object-store-memory", str(STORE), "--node-ip-address", "127.0.0.1",
              "--disable-usage-stats"]
    procs: list[subprocess.Popen] = []
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_TOKEN", "GONDOLA_RT_CACHE")}
    try:
        head_log = root / "head.log"
        procs.append(subprocess.Popen(
            [ray_bin, "start", "--head", "--port", str(port), "--include-dashboard=false", "--temp-dir",
             str(root / "r"), *common], env=env, start_new_session=True, stdout=open(head_log, "w"),
            stderr=subprocess.STDOUT))
        deadline = time.monotonic() + 120
        _wait_port(port, procs[0], head_log, deadline)
        procs.append(subprocess.Popen(
            [ray_bin, "start", "--address", f"127.0.0.1:{port}", *common], env=env, start_new_session=True,
            stdout=open(root / "node.log", "w"), stderr=subprocess.STDOUT))
        os.environ["RAY_AUTH_TOKEN"] = env["RAY_AUTH_TOKEN"]
        os.environ["GONDOLA_RT_CACHE"] = env["GONDOLA_RT_CACHE"]
        ray.init(address=f"127.0.0.1:{port}", log_to_driver=False)
        while len([n for n in ray.nodes() if n["Alive"]]) < 2 or ray.cluster_resources().get("CPU", 0) < 2:
            if time.monotonic() > deadline or procs[1].poll() is not None:
                raise RuntimeError(f"the second node did not join:\n{(root / 'node.log').read_text()[-3000:]}")
            time.sleep(0.5)
        yield {"address": f"127.0.0.1:{port}", "root": root, "stub": stub}
    finally:
        ray.shutdown()
        for p in reversed(procs):  # `ray start --block` and every process it started share its session
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                continue
        for p in reversed(procs):
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                pass
            try:
                os.killpg(p.pid, signal.SIGKILL)  # whatever ignored SIGTERM
            except ProcessLookupError:
                pass
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(root, ignore_errors=True)


def _suite(**kw):
    return build_suite(suite_input(None, {**CHEAP, **kw}))


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = Outputs(tmp_path_factory.mktemp("serial"))
    assert run_suite(_suite(), SerialBackend(), out, quiet=True) == 0
    return [identity(e) for e in json.loads(out.results.read_text())["episodes"]]


def test_two_nodes_give_the_serial_episodes_and_never_import_torch(cluster, serial, tmp_path, capsys):
    out = tmp_path / "ev"
    argv = ["eval", "--task", ",".join(CHEAP["tasks"]), "--episodes", "1", "--seeds", "0,1", "--cell", "gembench4",
            "--max-steps", "6", "--out", str(out), "--ray", cluster["address"]]
    assert main(argv) == 0
    assert "on ray" in capsys.readouterr().err
    doc = json.loads((out / "results.json").read_text())
    assert [identity(e) for e in doc["episodes"]] == serial
    assert doc["backend"] == {"name": "ray", "workers": 2, "address": cluster["address"]}

    # the workers themselves, after an episode: what they imported
    from gondola_rt.eval.ray_backend import EvalWorker
    from gondola_rt.sim.runner import WorkerConfig

    actor = ray.remote(num_cpus=1)(EvalWorker)
    workers = [actor.remote(WorkerConfig("gembench4", max_steps=6), {}) for _ in range(2)]
    try:
        infos = ray.get([w.info.remote() for w in workers])
        assert len({i["node_id"] for i in infos}) == 2  # one on each node
        # each node runs half of the suite: both give the serial episodes
        specs = [u.spec for u in _suite().units()]
        refs = [workers[k % 2].run.remote(spec) for k, spec in enumerate(specs)]
        outs = ray.get(refs)
        assert [identity(o.to_dict()) for o in outs] == [{k: v for k, v in e.items() if k not in ("suite_seed", "episode")}
                                                         for e in serial]
        for w in workers:
            mods = ray.get(w.modules.remote())
            assert "gondola_rt.sim.world" in mods and "gondola_rt._core" in mods and "torch" not in mods
        # the stand-in is importable there: an import of torch would have been seen
        probe = ray.remote(num_cpus=0)(lambda: __import__("torch").__file__)
        assert ray.get(probe.remote()) == str(cluster["stub"] / "__init__.py")
    finally:
        for w in workers:
            ray.kill(w)


def test_a_worker_killed_mid_episode_is_retried_and_the_run_completes(cluster, serial, tmp_path):
    killed: list[int] = []

    def on_dispatch(i, info):
        if i == 2 and not killed:  # the third episode: kill its worker while it runs
            killed.append(info["pid"])
            threading.Timer(0.3, os.kill, (info["pid"], signal.SIGKILL)).start()

    backend = RayBackend(cluster["address"], on_dispatch=on_dispatch)
    out = Outputs(tmp_path)
    assert run_suite(_suite(), backend, out, quiet=True) == 0
    doc = json.loads(out.results.read_text())
    assert killed and backend.replaced == 1
    assert [identity(e) for e in doc["episodes"]] == serial
    ep = doc["episodes"][2]
    assert ep["attempts"] == 2 and not ep["worker"].endswith(f":{killed[0]}")
    assert all(e["attempts"] == 1 for k, e in enumerate(doc["episodes"]) if k != 2)


def test_a_bundle_is_shipped_once_and_checked_by_its_hash(cluster, tmp_path):
    sys.path.insert(0, str(Path(__file__).parent))
    import synthetic_bundle as sb

    from gondola_rt.util.provenance import bundle_sha256

    bundle = tmp_path / "bundle"
    sb.build(bundle)
    sha = bundle_sha256(bundle)
    suite = _suite(tasks=["push_button+0"], seeds=[0], episodes=2, max_steps=1, planner=str(bundle))
    serial_out, ray_out = Outputs(tmp_path / "serial"), Outputs(tmp_path / "ray")
    assert run_suite(suite, SerialBackend(), serial_out, quiet=True) == 0
    backend = RayBackend(cluster["address"], shared_path=False)  # as on nodes without the driver's file system
    assert run_suite(suite, backend, ray_out, quiet=True) == 0
    hows = sorted(i["bundles"]["planner"]["how"] for i in backend.worker_infos)
    # unpacked once on this machine: the first worker ships it, a second (when it started in time) finds it
    assert backend.shipped == {"planner": True} and hows in (["shipped"], ["node cache", "shipped"])
    cached = Path(cluster["root"]) / "cache" / "bundles" / sha
    assert sorted(p.name for p in cached.parent.iterdir()) == [sha, f"{sha}.lock"]  # no partial copy left
    assert all(i["bundles"]["planner"]["path"] == str(cached) for i in backend.worker_infos)
    assert bundle_sha256(cached) == sha
    a = json.loads(serial_out.results.read_text())["episodes"]
    b = json.loads(ray_out.results.read_text())["episodes"]
    assert [identity(e) for e in a] == [identity(e) for e in b] and a[0]["status"] != "error"
    # where the driver's path holds the same bundle, nothing goes through the object store
    again = RayBackend(cluster["address"])
    assert run_suite(_suite(tasks=["push_button+0"], seeds=[0], episodes=1, max_steps=1, planner=str(bundle)), again,
                     Outputs(tmp_path / "again"), quiet=True) == 0
    assert again.shipped == {"planner": False}
    assert {i["bundles"]["planner"]["how"] for i in again.worker_infos} == {"shared path"}
