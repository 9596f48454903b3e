"""Recording a demonstration on the real cell: the UR5 in free-drive, guided by hand.

`record_demo` puts the arm in teach mode (`UR5Arm.teach_mode()`, left on every exit) and runs
two threads until the operator ends the demonstration:

- a **sampler** reads the arm at `rate_hz` through RTDE receive (joints, joint velocities, TCP
  pose) with the gripper state, and appends one line per sample to `trajectory.jsonl` (the dense
  trajectory that `keysteps.detect_keysteps` reads). When the arm comes to rest after moving
  (every joint slower than `rest_velocity`) it asks for a camera frame;
- the **caller's thread** checks every `STATUS_PERIOD_S` that the controller still runs the
  program (a protective stop, the watchdog or a lost connection end free-drive: the recording
  then stops with an error), takes the sampler's requests and the operator's commands (`o` open, `c`
  close, `k` a frame now, `q` end) and records a camera frame (all views, the robot state) as one
  step of the episode recorder (`gondola_rt.record`) at the start, at each rest, just after each
  gripper command has finished, on `k`, and at the end when the arm moved since the last frame.
  A gripper change is written to the trajectory when the command is sent, so its keystep goes to
  the frame after the command (the stand-in's expert logs it just after the frame before it).

With `gripper_control="external"` the operator works the gripper with their own pendant or the
Compute Box; the sampler then reads it over Modbus and takes the gripper as closed when it reports
a grip or its width is below the middle of the cell's range.

Everything is append-only: each trajectory line is flushed (fsynced every `FSYNC_EVERY` lines and
at the end), each frame is renamed into place before its line is written, so an interrupted
recording keeps everything up to the interruption. docs/datasets.md, "Real demonstrations".
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import DataError, DatasetError
from gondola_rt.data.keysteps import MIN_MOTION, STOP_VELOCITY, Trajectory
from gondola_rt.interfaces import FrameTimeout

log = logging.getLogger(__name__)

TRAJECTORY = "trajectory.jsonl"
FSYNC_EVERY = 10
KIND = "demonstration"
STATUS_PERIOD_S = 0.5  # how often the controller is asked whether free-drive still runs
COMMANDS = {"o": "open", "c": "close", "k": "frame", "q": "end"}
REST = "rest"  # the sampler's request for a frame
GRIPPER_SEEN = "gripper_seen"  # the sampler saw an external gripper change


class DemoRecordError(DataError, RuntimeError):
    """The demonstration cannot be recorded; the message says what to do."""


@dataclass(frozen=True)
class DemoRecordConfig:
    out: str
    instruction: str
    task: str | None = None
    cell: str | None = None
    rate_hz: float = 20.0
    gripper_control: str = "keys"  # "keys": o/c commands; "external": the operator's pendant
    rest_velocity: float = STOP_VELOCITY

    def __post_init__(self) -> None:
        if not self.instruction.strip():
            raise DemoRecordError("--instruction: give the task's instruction (e.g. 'put the red cube in the bowl')")
        if not 1.0 <= self.rate_hz <= 125.0:
            raise DemoRecordError(f"--rate: expected 1 to 125 Hz (RTDE streams at 125 Hz), got {self.rate_hz:g}")
        if self.gripper_control not in ("keys", "external"):
            raise DemoRecordError(f"gripper_control: expected 'keys' or 'external', got {self.gripper_control!r}")


@dataclass
class DemoSummary:
    out: str
    status: str  # "done" | "interrupted" | "error"
    samples: int
    frames: int
    gripper_changes: int
    duration_s: float
    reason: str = ""


class TrajectoryWriter:
    """Appends one JSON line per sample to `trajectory.jsonl` (refuses a non-empty one)."""

    def __init__(self, path: Path) -> None:
        if path.exists() and path.stat().st_size > 0:
            raise FileExistsError(f"{path} already holds a trajectory; record into a new directory")
        self.path = path
        self._f = open(path, "a", encoding="utf-8")
        self.count = 0

    def write(self, t: float, q: NDArray, qd: NDArray, tcp: NDArray, gripper_open: bool, width: float) -> None:
        line = {"t": round(float(t), 6), "q": [float(x) for x in q], "qd": [float(x) for x in qd],
                "tcp": [float(x) for x in tcp], "open": bool(gripper_open),
                "width": None if not np.isfinite(width) else float(width)}
        self._f.write(json.dumps(line, separators=(",", ":")) + "\n")
        self._f.flush()
        self.count += 1
        if self.count % FSYNC_EVERY == 0:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


@dataclass(frozen=True)
class DenseTrajectory:
    """A demonstration's trajectory.jsonl: the detector's `Trajectory` plus the TCP pose (T,7)
    and the gripper width (T,) metres (NaN where unknown)."""

    trajectory: Trajectory
    tcp_pose: NDArray[np.float64]
    width: NDArray[np.float64]


def load_trajectory(directory: str | os.PathLike) -> DenseTrajectory:
    """Reads `DIR/trajectory.jsonl`; a torn last line (the recorder was killed mid-write) is dropped."""
    path = Path(directory) / TRAJECTORY
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (record a demonstration with `gondola-rt data record-demo`)")
    lines = path.read_text(encoding="utf-8").split("\n")
    rows = []
    for n, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            rows.append(json.loads(raw))
        except json.JSONDecodeError as e:
            if n >= len(lines) - 2:
                break
            raise DatasetError(f"{path}:{n + 1}: not JSON ({e})") from None
    if not rows:
        raise DatasetError(f"{path}: no samples")
    try:
        t = np.array([r["t"] for r in rows], np.float64)
        q = np.array([r["q"] for r in rows], np.float64).reshape(len(rows), 6)
        qd = np.array([r["qd"] for r in rows], np.float64).reshape(len(rows), 6)
        tcp = np.array([r["tcp"] for r in rows], np.float64).reshape(len(rows), 7)
        g = np.array([r["open"] for r in rows], bool)
        w = np.array([np.nan if r.get("width") is None else r["width"] for r in rows], np.float64)
    except (KeyError, ValueError, TypeError) as e:
        raise DatasetError(f"{path}: a sample lacks t, q (6), qd (6), tcp (7) or open ({e})") from None
    return DenseTrajectory(Trajectory(t, q, qd, g), tcp, w)


def _infer_open(gripper: Any) -> bool:
    """Open unless it reports a grip or its width is below the middle of the cell's range."""
    spec = getattr(gripper, "spec", None)
    if gripper.holding():
        return False
    if spec is None:
        return True
    return float(gripper.width()) > 0.5 * (spec.width_min + spec.width_max)


class _Shared:
    def __init__(self, gripper_open: bool, width: float) -> None:
        self.lock = threading.Lock()
        self.gripper_open = gripper_open
        self.width = width
        self.changes = 0


class _Sampler(threading.Thread):
    def __init__(self, arm: Any, gripper: Any | None, writer: TrajectoryWriter, shared: _Shared, t0: float,
                 rate_hz: float, rest_velocity: float, requests: "queue.Queue[str]") -> None:
        super().__init__(daemon=True, name="demo-sampler")
        self.arm, self.gripper, self.writer, self.shared = arm, gripper, writer, shared
        self.t0, self.period, self.rest_velocity, self.requests = t0, 1.0 / rate_hz, rest_velocity, requests
        self.halt = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        moving = False
        next_t = time.monotonic()
        try:
            while not self.halt.is_set():
                q, qd, tcp = self.arm.joints(), self.arm.joint_velocities(), self.arm.tcp_pose()
                t = time.monotonic() - self.t0
                if self.gripper is not None:  # external control: the gripper is read here
                    is_open, width = _infer_open(self.gripper), float(self.gripper.width())
                    with self.shared.lock:
                        changed = is_open != self.shared.gripper_open
                        self.shared.gripper_open, self.shared.width = is_open, width
                        self.shared.changes += int(changed)
                    if changed:
                        self.requests.put(GRIPPER_SEEN)
                with self.shared.lock:
                    is_open, width = self.shared.gripper_open, self.shared.width
                self.writer.write(t, q, qd, tcp, is_open, width)
                fast = bool(np.any(np.abs(qd) > self.rest_velocity))
                if moving and not fast:
                    self.requests.put(REST)
                moving = fast
                next_t += self.period
                self.halt.wait(max(0.0, next_t - time.monotonic()))
        except BaseException as e:  # handed to the recording thread, which stops the demonstration
            self.error = e
            self.requests.put("error")

    def stop(self) -> None:
        self.halt.set()
        if self.is_alive() and self is not threading.current_thread():
            self.join(5.0)


def record_demo(cfg: DemoRecordConfig, arm: Any, gripper: Any, cameras: Any, commands: "queue.Queue[str]",
                *, echo: Any = None) -> DemoSummary:
    """Records one demonstration into `cfg.out` (see the module docstring). `commands` yields the
    operator's keys ('o', 'c', 'k', 'q'); the sampler adds its requests to it. `echo(text)` reports
    each frame. KeyboardInterrupt and errors propagate after teach mode is left and the
    recording closed (its end line says why)."""
    from gondola_rt.record import EpisodeRecorder

    root = Path(cfg.out)
    rec = EpisodeRecorder(root, meta={"kind": KIND, "task": cfg.task, "cell": cfg.cell})
    writer = TrajectoryWriter(root / TRAJECTORY)
    t0 = time.monotonic()
    external = cfg.gripper_control == "external"
    shared = _Shared(_infer_open(gripper), float(gripper.width()))
    names = list(getattr(cameras, "names", ()))
    rec.begin(cfg.instruction, rate_hz=cfg.rate_hz, gripper_control=cfg.gripper_control, views=names,
              trajectory=TRAJECTORY, rest_velocity=cfg.rest_velocity)
    sampler = _Sampler(arm, gripper if external else None, writer, shared, t0, cfg.rate_hz, cfg.rest_velocity,
                       commands)
    frames = 0
    last_joints: NDArray[np.float64] | None = None
    status, reason = "interrupted", ""

    def capture(event: str) -> None:
        nonlocal frames, last_joints
        obs = cameras.read()
        last_joints = np.asarray(arm.joints(), np.float64)
        t = time.monotonic() - t0
        with shared.lock:
            g_open, width = shared.gripper_open, shared.width
        info: dict[str, Any] = {"time": round(t, 6), "event": event, "sample": writer.count,
                                "gripper_open": g_open, "gripper_width": width,
                                "tcp_pose": [float(x) for x in arm.tcp_pose()],
                                "joints_now": [float(x) for x in arm.joints()]}
        if isinstance(obs, FrameTimeout):
            info["camera_timeout"] = {"camera": obs.camera, "waited_s": obs.waited_s}
            rec.record_step(info)
            log.warning("demo: no frame from camera %r at %s (t=%.2f s)", obs.camera, event, t)
        else:
            rec.record_step(info, obs=obs)
            frames += 1
        if echo is not None:
            echo(f"  frame {rec.num_steps - 1} at {t:6.2f} s: {event}"
                 + (f" (camera {obs.camera} timed out)" if isinstance(obs, FrameTimeout) else ""))

    def command_gripper(close: bool) -> None:
        with shared.lock:  # the commanded state, logged from the next sample on
            changed = shared.gripper_open == close
            shared.gripper_open = not close
            shared.changes += int(changed)
        held = gripper.close_grip() if close else gripper.open()
        with shared.lock:
            shared.width = float(gripper.width())
        if echo is not None:
            echo(f"  gripper {'closed' + (' (holding)' if held else ' (nothing held)') if close else 'opened'}")
        capture("closed" if close else "opened")

    def check_controller() -> None:
        status = getattr(arm, "status", None)
        st = status() if status is not None else None
        if st is not None and not (st.connected and st.program_running and not st.stopped_by_safety):
            raise DemoRecordError(f"free-drive ended by the controller: {st.describe()}; the recording so far is kept "
                                  "(check the cell, clear the stop on the pendant, then record again)")

    def moved_since_last_frame() -> bool:
        return last_joints is None or float(np.max(np.abs(arm.joints() - last_joints))) > MIN_MOTION

    try:
        with arm.teach_mode():
            sampler.start()
            capture("start")
            next_check = time.monotonic() + STATUS_PERIOD_S
            while True:
                try:
                    cmd = commands.get(timeout=0.1)
                except queue.Empty:
                    cmd = ""
                if time.monotonic() >= next_check:
                    check_controller()
                    next_check = time.monotonic() + STATUS_PERIOD_S
                if not cmd:
                    continue
                if cmd == "error":
                    raise DemoRecordError(f"reading the arm failed: {sampler.error}") from sampler.error
                if cmd == REST:
                    capture("rest")
                elif cmd == GRIPPER_SEEN:
                    capture("gripper")
                elif cmd in ("o", "c"):
                    if external:
                        log.warning("demo: gripper_control is external: '%s' ignored (use the pendant)", cmd)
                        continue
                    command_gripper(close=cmd == "c")
                elif cmd == "k":
                    capture("key")
                elif cmd == "q":
                    sampler.stop()  # the last sample comes before the last frame
                    if moved_since_last_frame():
                        capture("end")
                    break
                else:
                    log.warning("demo: unknown command %r (o open, c close, k frame, q end)", cmd)
            sampler.stop()
        status = "done"
    except KeyboardInterrupt:
        status, reason = "interrupted", "Ctrl-C"
        raise
    except BaseException as e:
        status, reason = "error", f"{type(e).__name__}: {e}"
        raise
    finally:
        sampler.stop()
        writer.close()
        rec.end(status=status, reason=reason, samples=writer.count, frames=frames,
                gripper_changes=shared.changes, duration_s=round(time.monotonic() - t0, 3))
    return DemoSummary(str(root), status, writer.count, frames, shared.changes, time.monotonic() - t0, reason)
