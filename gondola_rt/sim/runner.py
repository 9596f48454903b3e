"""Runs task episodes in the pybullet stand-in: the closed loop of `gondola_rt.loop` with the
oracle planner (or the ONNX planner of a model bundle) and the geometric policy, and aggregates
the results.

One episode = a fresh `SimCell` from the cell file (cameras, arm, gripper), the task built with a
seeded rng, `run_episode` with the task's success check. The fusion (Rust core, robot self-filter
from `robot_shapes`) and the safety envelope are built once per process and cell. An exception
inside an episode is caught and recorded as a failure with its message; the run goes on.
"""

from __future__ import annotations

import os
import socket
import sys
import time
import traceback
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from gondola_rt.loop import STAGES, run_episode

STATUS_ERROR = "error"
PLANNERS = ("oracle",)
POLICIES = ("geometric",)


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    seed: int
    action_chunk: int = 1


@dataclass
class EpisodeOutcome:
    task: str
    level: int
    seed: int
    action_chunk: int
    success: bool
    status: str  # the loop's status ("success", "max_steps", "safe_stop") or "error"
    reason: str
    instruction: str = ""
    num_steps: int = 0
    failed_steps: int = 0
    history: list[str] = field(default_factory=list)
    stage_ms: dict[str, float] = field(default_factory=dict)  # summed over the episode's steps
    setup_ms: float = 0.0  # scene build + settle
    wall_s: float = 0.0
    record_dir: str | None = None
    error: str | None = None  # traceback tail for status "error"
    providers: dict[str, list[str]] = field(default_factory=dict)  # ONNX graph -> the providers its session got
    state_sha256: str | None = None  # the scene at the end (bodies' poses, joints): equal runs end equal
    attempts: int = 1  # runs of this episode (a worker that died mid-episode runs it again)
    worker: str | None = None  # host:pid that ran it

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def record_dir(root: str | os.PathLike, spec: EpisodeSpec) -> Path:
    """Where `--record` puts one episode: ROOT/<task>/seed<S>_ac<AC>."""
    return Path(root) / spec.task / f"seed{spec.seed:04d}_ac{spec.action_chunk}"


def episode_rng(task: str, seed: int) -> np.random.Generator:
    """The scene rng of (task, seed): stable across runs and processes, different per task."""
    return np.random.default_rng([int(seed), zlib.crc32(task.encode())])


def scene_digest(sim: Any) -> str:
    """sha256 of every body's base pose and joint positions, bit for bit."""
    import hashlib

    p, cid = sim.p, sim.client
    h = hashlib.sha256()
    for i in range(p.getNumBodies(physicsClientId=cid)):
        body = p.getBodyUniqueId(i, physicsClientId=cid)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        h.update(np.asarray([*pos, *orn], dtype=np.float64).tobytes())
        n = p.getNumJoints(body, physicsClientId=cid)
        if n:
            states = p.getJointStates(body, list(range(n)), physicsClientId=cid)
            h.update(np.asarray([s[0] for s in states], dtype=np.float64).tobytes())
    return h.hexdigest()


# --- per-process context --------------------------------------------------------------------------


class SimContext:
    """What one worker keeps across episodes: the cell, the fusion and the envelope. `cameras`: the
    cell's cameras to render (default all); `device`: the ONNX execution provider of the bundle
    planner and policy (`gondola_rt.bundle.providers`; default: the planner's default, CPU for the policy)."""

    def __init__(self, cell: str, fusion_threads: int = 0, planner: str = "oracle", policy: str = "geometric",
                 cameras: Sequence[str] | None = None, device: str | None = None) -> None:
        from gondola_rt.cell import load_cell
        from gondola_rt.fusion import Fusion, FusionParams
        from gondola_rt.loop.safety import SafetyEnvelope

        self.cell = load_cell(cell)
        self.fusion_params = FusionParams.for_cell(self.cell, num_threads=fusion_threads)
        self.fusion = Fusion.for_cell(self.cell, self.fusion_params)
        self.envelope = SafetyEnvelope.from_cell(self.cell)
        self.cameras = tuple(cameras) if cameras else None
        self.providers: dict[str, list[str]] = {}
        # 'oracle' (built per episode from the task), or a bundle whose sessions are created once here
        self.onnx_planner = None
        if planner != "oracle":
            from gondola_rt.planner.onnx_planner import OnnxPlanner

            self.onnx_planner = OnnxPlanner(planner, num_threads=fusion_threads or None, providers=device)
            report = self.onnx_planner.provider_report()
            self.providers.update({g: list(p) for g, p in report.sessions.items()})
            print(f"planner {planner}: {report}", file=sys.stderr, flush=True)
        # 'geometric' (built per episode), or the learned policy of a bundle, loaded once here
        self.lotus_policy = None
        if policy != "geometric":
            from gondola_rt.bundle.providers import check_session_providers, choose_providers
            from gondola_rt.policy.lotus import LotusPolicy

            choice = choose_providers(device) if device else None
            self.lotus_policy = LotusPolicy(policy, table_height=self.cell.table_height,
                                            floor=self.envelope.floor, num_threads=fusion_threads or None,
                                            providers=choice.providers if choice else None)
            got = self.lotus_policy.session.get_providers()
            if choice is not None:
                check_session_providers(choice, "policy", got)
            self.providers["policy"] = list(got)
            print(f"policy {policy}: execution providers {', '.join(got)}", file=sys.stderr, flush=True)

    def run(self, spec: EpisodeSpec, *, record_root: str | None = None, max_steps: int = 25) -> EpisodeOutcome:
        """One episode; never raises except on KeyboardInterrupt / SystemExit."""
        from gondola_rt.sim.tasks import all_tasks

        t_start = time.perf_counter()
        out = EpisodeOutcome(spec.task, 0, spec.seed, spec.action_chunk, False, STATUS_ERROR, "",
                             providers={g: list(p) for g, p in self.providers.items()})
        rec_dir = None
        if record_root is not None:
            rec_dir = record_dir(record_root, spec)
            out.record_dir = str(rec_dir)
        try:
            cls = all_tasks().get(spec.task)
            out.level = int(getattr(cls, "level", 0))
            if cls is None:
                raise KeyError(f"unknown task {spec.task!r}")
            self._episode(cls, spec, out, rec_dir, max_steps)
        except Exception as e:  # one episode's failure must not end the run
            out.success, out.status = False, STATUS_ERROR
            out.reason = f"{type(e).__name__}: {e}"
            out.error = "".join(traceback.format_exception(type(e), e, e.__traceback__)[-3:])
        out.wall_s = time.perf_counter() - t_start
        out.worker = f"{socket.gethostname()}:{os.getpid()}"
        return out

    def _episode(self, cls, spec: EpisodeSpec, out: EpisodeOutcome, rec_dir: Path | None, max_steps: int) -> None:
        from gondola_rt.planner.oracle import OraclePlanner
        from gondola_rt.policy import GeometricPolicy
        from gondola_rt.record import EpisodeRecorder
        from gondola_rt.sim.arm import SimArm
        from gondola_rt.sim.cameras import SimCameras
        from gondola_rt.sim.gripper import SimGripper
        from gondola_rt.sim.world import SimCell

        t0 = time.perf_counter()
        sim = SimCell(self.cell)
        recorder = None
        try:
            arm, gripper, cameras = SimArm(sim), SimGripper(sim), SimCameras(sim, self.cameras)
            task = cls(episode_rng(spec.task, spec.seed))
            task.build(sim)
            sim.settle(0.3)
            instruction = task.instruction()
            out.instruction = instruction
            planner = self.onnx_planner or OraclePlanner.for_task(task, cameras)
            policy = self.lotus_policy or GeometricPolicy(table_height=self.cell.table_height)
            out.setup_ms = (time.perf_counter() - t0) * 1e3
            if rec_dir is not None:
                recorder = EpisodeRecorder(rec_dir, meta={"task": spec.task, "seed": spec.seed, "cell": self.cell.name})
            fusion, seed = self.fusion, spec.seed

            def fuse(obs, labels):
                return fusion.fuse(obs, labels, seed=seed)

            res = run_episode(
                instruction, planner, policy, fuse, arm, gripper, cameras, self.envelope,
                action_chunk=spec.action_chunk, max_steps=max_steps,
                success_fn=lambda: bool(task.success(sim)), recorder=recorder,
            )
            out.success, out.status, out.reason = res.success, res.status, res.reason
            if res.status == "safe_stop" and "did not complete the move" in res.reason and arm.last_error \
                    and arm.last_error not in res.reason:
                out.reason += f" ({arm.last_error})"
            out.num_steps, out.failed_steps = res.num_steps, res.failed_steps
            out.history = [p.history_text() for p in res.history]
            out.stage_ms = {k: float(sum(v)) for k, v in res.stage_timings_ms().items()}
            out.state_sha256 = scene_digest(sim)
        finally:
            if recorder is not None:
                recorder.close()
            sim.close()


# --- running many episodes ------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerConfig:
    """What every worker is built with and every episode run with (picklable: sent to workers)."""

    cell_path: str
    cameras: tuple[str, ...] | None = None
    planner: str = "oracle"
    policy: str = "geometric"
    device: str | None = None
    max_steps: int = 25
    record_root: str | None = None
    fusion_threads: int = 0  # 0: all cores (one worker); a backend with N workers sets cores // N

    def context(self) -> SimContext:
        return SimContext(self.cell_path, self.fusion_threads, self.planner, self.policy, self.cameras, self.device)

    def failed(self, spec: EpisodeSpec, reason: str, attempts: int) -> EpisodeOutcome:
        """The outcome of an episode that never ended in a worker (it died every time)."""
        return EpisodeOutcome(spec.task, 0, spec.seed, spec.action_chunk, False, STATUS_ERROR, reason, error=reason,
                              attempts=attempts)


def plan_episodes(tasks: Sequence[str], episodes: int, seed: int, action_chunks: Sequence[int]) -> list[EpisodeSpec]:
    """Seeds seed..seed+episodes-1 for every task and AC (the same scenes for every AC)."""
    return [EpisodeSpec(t, seed + i, ac) for ac in action_chunks for t in tasks for i in range(episodes)]


def run_episodes(
    specs: Sequence[EpisodeSpec],
    cell: str = "gembench4",
    *,
    jobs: int = 1,
    record_root: str | None = None,
    max_steps: int = 25,
    progress: Callable[[int, int, EpisodeOutcome], None] | None = None,
    planner: str = "oracle",
    policy: str = "geometric",
    cameras: Sequence[str] | None = None,
    device: str | None = None,
) -> list[EpisodeOutcome]:
    """Runs the episodes (in `jobs` worker processes when > 1) with the scheduling engine of
    `gondola_rt.eval.engine`; `progress(done, total, outcome)` as each finishes. Returns the
    outcomes in the order of `specs`. `cameras`, `device`: see `SimContext`."""
    from gondola_rt.eval.engine import make_local

    total = len(specs)
    results: dict[int, EpisodeOutcome] = {}
    cfg = WorkerConfig(cell, tuple(cameras) if cameras else None, planner, policy, device, max_steps, record_root)

    def on_result(i: int, o: EpisodeOutcome) -> None:
        results[i] = o
        if progress:
            progress(len(results), total, o)

    make_local(jobs).run(specs, cfg, on_result)
    return [results[i] for i in range(total)]


# --- aggregation -----------------------------------------------------------------------------------


def _rate(xs: Iterable[EpisodeOutcome]) -> dict[str, Any]:
    xs = list(xs)
    n, k = len(xs), sum(o.success for o in xs)
    steps = sum(o.num_steps for o in xs)
    stage = {s: sum(o.stage_ms.get(s, 0.0) for o in xs) for s in STAGES}
    return {
        "episodes": n,
        "successes": k,
        "success_rate": k / n if n else 0.0,
        "errors": sum(o.status == STATUS_ERROR for o in xs),
        "mean_steps": steps / n if n else 0.0,
        "step_ms": {s: (v / steps if steps else 0.0) for s, v in stage.items()},
        "episode_s": float(np.mean([o.wall_s for o in xs])) if xs else 0.0,
    }


def summarize(outcomes: Sequence[EpisodeOutcome]) -> dict[str, Any]:
    """Per AC: per task, per level (mean of its tasks' rates) and overall."""
    out: dict[str, Any] = {}
    for ac in sorted({o.action_chunk for o in outcomes}):
        sub = [o for o in outcomes if o.action_chunk == ac]
        tasks = {}
        for name in dict.fromkeys(o.task for o in sub):
            tasks[name] = {"level": next(o.level for o in sub if o.task == name), **_rate(o for o in sub if o.task == name)}
        levels = {}
        for lv in sorted({t["level"] for t in tasks.values()}):
            members = [n for n, t in tasks.items() if t["level"] == lv]
            r = _rate(o for o in sub if o.task in members)
            r["success_rate"] = float(np.mean([tasks[n]["success_rate"] for n in members]))  # GemBench: mean over tasks
            r["tasks"] = len(members)
            levels[str(lv)] = r
        out[str(ac)] = {"tasks": tasks, "levels": levels, "all": _rate(sub)}
    return out


def format_table(summary: dict[str, Any]) -> str:
    """The success table (per task, then per level) with the mean time per loop step by stage."""
    lines = []
    head = f"{'task':<24} {'lvl':>3} {'AC':>2} {'success':>12} {'steps':>5} " + " ".join(f"{s:>8}" for s in STAGES) + "  (ms/step)"
    for ac, s in summary.items():
        lines.append(head)
        rule = "-" * len(head)
        lines.append(rule)
        for name, t in s["tasks"].items():
            lines.append(_row(name, str(t["level"]), ac, t))
        lines.append(rule)
        for lv, t in s["levels"].items():
            n = t["tasks"]
            lines.append(_row(f"level {lv} ({n} task{'s' if n > 1 else ''})", lv, ac, t))
        lines.append(_row("all", "", ac, s["all"]))
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def _row(name: str, lv: str, ac: str, t: dict[str, Any]) -> str:
    rate = f"{t['successes']}/{t['episodes']} {100 * t['success_rate']:5.1f}%"
    err = f"  ({t['errors']} errors)" if t.get("errors") else ""
    stages = " ".join(f"{t['step_ms'][s]:8.0f}" for s in STAGES)
    return f"{name:<24} {lv:>3} {ac:>2} {rate:>12} {t['mean_steps']:5.1f} {stages}{err}"


def progress_line(done: int, total: int, o: EpisodeOutcome) -> str:
    mark = "SUCCESS" if o.success else o.status.upper()
    why = "" if o.success else f": {o.reason}"
    return (f"[{done:>{len(str(total))}}/{total}] {o.task} seed {o.seed} AC={o.action_chunk}: {mark} "
            f"in {o.num_steps} steps, {o.wall_s:.1f} s{why}  ({o.instruction!r})")


def print_progress(done: int, total: int, o: EpisodeOutcome) -> None:
    print(progress_line(done, total, o), file=sys.stderr, flush=True)
