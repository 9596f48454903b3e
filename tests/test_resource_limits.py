"""Graceful resource limits: a disk that fills while recording, a bundle that does not fit in
memory, a camera that another process holds.

Disk full: `gondola-rt --sim --record DIR` and the robot loop (`--robot ur5 --sim-cell --dry-run
--record DIR` against the UR controller emulator and the RG6 server: the same recorder) run in a
child process (tests/limits_child.py) whose disk becomes full after the first recorded step, the
error coming from the OS: a file-size limit (RLIMIT_FSIZE, EFBIG), and a real full filesystem (a
small tmpfs mounted in a user namespace, ENOSPC) where the kernel allows unprivileged user
namespaces (elsewhere that case runs with the file-size limit, and its row says so). Each must end
with one message naming the file and "no space left" (no traceback), exit status 1, and a
recording that `load_episode` reads with the step written before the disk filled and no
temporary file left behind.

The counts go to results/reliability/*.json (scripts/reliability_table.py).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE / "peers"))
from reliability_record import record as record_row  # noqa: E402

from gondola_rt.record import find_episodes, load_episode  # noqa: E402

CHILD = HERE / "limits_child.py"
SIM_ARGS = ["--sim", "--task", "pick_cube+0", "--episodes", "2", "--max-steps", "3", "--planner", "oracle"]
TMPFS_SIZE = "8m"


def _userns_tmpfs() -> bool:
    """Whether this kernel lets an unprivileged process mount a tmpfs in its own user namespace."""
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
                            "d=$(mktemp -d) && mount -t tmpfs -o size=1m none \"$d\" && umount \"$d\"; "
                            "s=$?; rmdir \"$d\"; exit $s"], capture_output=True, timeout=30)
    return probe.returncode == 0


def _run_full(fill: str, argv: list[str], record: Path, tmp_path: Path) -> tuple[subprocess.CompletedProcess, Path]:
    """`gondola-rt argv --record <record>` with the disk full after step 1 is recorded. For `disk`, the
    recording lives on a tmpfs mounted over `record`'s parent inside a user namespace and is copied
    out to `record` before the namespace (and its tmpfs) ends. Returns the run and the --record
    directory it was given."""
    child = [sys.executable, str(CHILD), "--after-steps", "1"]
    if fill == "fsize":
        cmd = [*child, "--fill", "fsize", "--", *argv, "--record", str(record)]
        given = record
    else:
        mnt = tmp_path / "tmpfs"
        mnt.mkdir()
        script = ('mount -t tmpfs -o size=$1 none "$2" || exit 99; '
                  '"$3" "$4" --after-steps 1 --fill disk --fill-path "$2/filler" -- "${@:6}" --record "$2/rec"; rc=$?; '
                  'cp -a "$2/rec" "$5"; exit $rc')
        cmd = ["unshare", "--user", "--map-root-user", "--mount", "bash", "-c", script, "bash", TMPFS_SIZE,
               str(mnt), sys.executable, str(CHILD), str(record), *argv]
        given = mnt / "rec"
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=HERE.parent), given


def _check_full(run: tuple[subprocess.CompletedProcess, Path], record: Path, expect: str) -> str:
    """The run's message, exit status and recording after the disk filled; returns the message line."""
    proc, given = run
    err = proc.stderr
    assert proc.returncode == 1, (proc.returncode, proc.stdout[-2000:], err[-3000:])
    assert "Traceback" not in err, err[-3000:]
    lines = [ln for ln in err.splitlines() if ln.startswith(expect)]
    assert lines, err[-3000:]
    msg = lines[0]
    assert "no space left to write step 1's arrays" in msg and "step_0001.npz" in msg, msg
    assert "holds step 0" in msg and "load_episode" in msg, msg
    (ep_dir,) = find_episodes(record)
    assert str(given / ep_dir.relative_to(record) / "step_0001.npz") in msg, msg
    ep = load_episode(ep_dir)
    assert [s.index for s in ep.steps] == [0] and not ep.truncated, ep.steps
    arrays = ep.steps[0].arrays()
    assert arrays["rgb"].ndim == 4 and arrays["depth"].shape == arrays["rgb"].shape[:3]
    if ep.complete:  # there was room for the end line
        assert ep.status == "error" and "no space left" in ep.end["reason"], ep.end
    assert not list(ep_dir.glob("*.tmp")) and not (ep_dir / "step_0001.npz").exists()
    return msg


def test_disk_full_while_recording(tmp_path):
    import ur_emulator as emu_mod
    from rg6_server import RG6Server

    userns = _userns_tmpfs()
    cases: list[str] = []

    # --sim, the file-size limit (EFBIG): the run stops at the first episode; results are written
    rec = tmp_path / "sim_fsize"
    proc, _ = run = _run_full("fsize", SIM_ARGS, rec, tmp_path)
    _check_full(run, rec, "gondola-rt: error: ")
    assert "the run stopped after 1 of 2 episodes" in proc.stderr and "--resume" in proc.stderr
    assert (rec / "results.json").is_file() and "seed 1" not in proc.stderr
    cases.append("sim --record, file-size limit (EFBIG)")

    # --sim on a full filesystem (ENOSPC): the episode log and the results cannot be written either
    rec = tmp_path / "sim_disk"
    proc, _ = run = _run_full("disk" if userns else "fsize", SIM_ARGS, rec, tmp_path)
    assert proc.returncode != 99, proc.stderr  # the tmpfs mount failed after the probe succeeded
    _check_full(run, rec, "gondola-rt: error: ")
    if userns:
        assert "(No space left on device)" in proc.stderr
        assert "cannot write the results to" in proc.stderr and not (rec / "results.json.tmp").exists()
        cases.append("sim --record, full tmpfs (ENOSPC)")
    else:
        cases.append("sim --record, full filesystem case run with the file-size limit (no user namespaces)")

    # the robot loop (dry run on the sim twin, the RG6 over Modbus), the file-size limit
    rec = tmp_path / "robot"
    with emu_mod.started_emulator(cell="gembench4") as emu, emu_mod.bounded(emu, 120.0), \
            RG6Server(object_width_mm=40.0) as rg6:
        run = _run_full("fsize", ["--robot", "ur5", "--sim-cell", "--dry-run", "--task", "pick_cube+0", "--cell",
                                   "gembench4", "--gripper-port", str(rg6.port), "--max-steps", "3"], rec, tmp_path)
    msg = _check_full(run, rec, "gondola-rt --robot: --record: ")
    assert msg.endswith("the arm was stopped"), msg
    cases.append("robot loop --record, file-size limit (EFBIG)")

    record_row("disk_full", tried="the disk filling after step 0 of a recording, in a child process: gondola-rt "
               "--sim --record and the robot loop's recorder (--robot --sim-cell --dry-run --record) under a "
               "file-size limit (RLIMIT_FSIZE: EFBIG), and --sim --record on a full tmpfs (ENOSPC)", cases=len(cases),
               outcome=f"{len(cases)} of {len(cases)}: exit 1 with one message naming the .npz and 'no space "
               "left', no traceback, the run stopped, the recording loads with step 0 and no temporary file ("
               + "; ".join(cases) + ")", failures=0)


# --- a bundle that does not fit in memory ---------------------------------------------------------------
class SessionCreated(BaseException):
    """load_bundle got past its checks to onnxruntime (a BaseException: nothing may swallow it)."""


def _trap_sessions(monkeypatch) -> None:
    import onnxruntime as ort

    def refuse(*a, **k):
        raise SessionCreated

    monkeypatch.setattr(ort, "InferenceSession", refuse)


@pytest.fixture(scope="module")
def small_bundle(tmp_path_factory) -> Path:
    import synthetic_bundle as sb

    root = tmp_path_factory.mktemp("limits") / "bundle"
    sb.build(root)
    return root


def _need(root: Path) -> int:
    from gondola_rt.bundle import read_manifest
    from gondola_rt.bundle.memory import LOAD_FACTOR, RUNTIME_BYTES

    m = read_manifest(root)
    files = sum((root / f.file).stat().st_size for g in m.graphs.values() for f in g.files())
    return int(LOAD_FACTOR * files) + RUNTIME_BYTES


def test_a_bundle_that_does_not_fit_is_refused_before_any_session(small_bundle, monkeypatch):
    from gondola_rt.bundle import BundleError, load_bundle
    from gondola_rt.bundle import memory

    need = _need(small_bundle)
    real_figure = memory.available_memory
    _trap_sessions(monkeypatch)
    cases = 0
    # one byte short: refused, naming the bundle, the graphs, both figures and where "available" came from
    monkeypatch.setattr(memory, "available_memory", lambda: (need - 1, "a test figure"))
    with pytest.raises(BundleError, match=rf"^{re.escape(str(small_bundle))}: graphs vision, embed_tokens, llm, "
                       rf"seg_proj, sam2_encoder, sam2_decoder need about {need / 2**20:.0f} MiB to load \(2\.5 x \d+ "
                       rf"MiB of graph files \+ 128 MiB for onnxruntime\), more than the {(need - 1) / 2**20:.0f} MiB "
                       r"available \(a test figure\)"):
        load_bundle(small_bundle, num_threads=1)
    cases += 1
    # only the graphs asked for are counted; exactly enough memory goes on to the sessions
    monkeypatch.setattr(memory, "available_memory", lambda: (need, "a test figure"))
    with pytest.raises(SessionCreated):
        load_bundle(small_bundle, num_threads=1)
    cases += 1
    with pytest.raises(BundleError, match=r"graphs vision need about"):
        memory.check_fits(small_bundle, [("vision", [small_bundle / "vision.onnx"])], available=(1 << 20, "1 MiB"))
    cases += 1
    # the figure of this machine: some memory is available, and the bundle fits in it
    avail = real_figure()
    assert avail is not None and avail[0] > need, avail
    cases += 1

    # RLIMIT_AS (ulimit -v) in a child: 64 MiB of address space left is less than the runtime's share
    child = (
        "import resource, sys\n"
        "import onnxruntime as ort\n"
        "from gondola_rt.bundle import BundleError, load_bundle\n"
        "from gondola_rt.bundle.memory import _meminfo\n"
        "def refuse(*a, **k):\n"
        "    print('SESSION CREATED'); sys.exit(3)\n"
        "ort.InferenceSession = refuse\n"
        "vm = _meminfo('VmSize', '/proc/self/status')\n"
        "resource.setrlimit(resource.RLIMIT_AS, (vm + (64 << 20), resource.RLIM_INFINITY))\n"
        "try:\n"
        f"    load_bundle({str(small_bundle)!r}, num_threads=1)\n"
        "except BundleError as e:\n"
        "    print('BUNDLE ERROR', e); sys.exit(0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=60, cwd=HERE.parent)
    assert proc.returncode == 0, (proc.returncode, proc.stdout, proc.stderr[-2000:])
    assert f"BUNDLE ERROR {small_bundle}: graphs vision" in proc.stdout, proc.stdout
    assert "available (RLIMIT_AS (ulimit -v) above this process's address space)" in proc.stdout, proc.stdout
    cases += 1
    record_row("bundle_memory", tried="load_bundle with less memory available than the bundle's estimate (2.5 x its "
               "graph files + 128 MiB): a figure one byte short, exactly enough, one graph against 1 MiB, this "
               "machine's figure, and RLIMIT_AS 64 MiB above the process in a child (the learned policy's check: "
               "tests/test_lotus_policy.py)", cases=cases,
               outcome="BundleError naming the bundle, the graphs, the MiB needed and available and where that "
               "figure came from, before any session; exactly enough and this machine's figure load", failures=0)


# --- a camera another process holds ---------------------------------------------------------------------
def test_a_camera_another_user_holds_is_a_busy_error_naming_its_serial():
    """A second `RealSenseCameras` asks pyrealsense2 for a software D435 the first one streams:
    librealsense refuses the sensor ("Software device is streaming!"), the driver says which camera is busy and by
    whom, closes what it had opened, and the holder streams on. On a real D435 held by another process
    the refusal is the kernel's EBUSY through V4L2; the same mapping turns that message into the
    same error (the software devices live in one process, so they cannot be held by another)."""
    from test_realsense_driver import make_rig, world

    from gondola_rt.drivers.realsense import CameraBusyError, CameraError, RealSenseCameras
    from gondola_rt.errors import DriverError
    from gondola_rt.interfaces import FrameTimeout

    cell = world()[0]
    held = cell.cameras[1]
    rig = make_rig()
    cases = 0
    try:
        holder = RealSenseCameras(cell, names=[held.name], source=rig, warmup_frames=1, timeout_s=1.0)
        with pytest.raises(CameraBusyError, match=rf"^camera {held.name!r} \(serial {held.serial}\) is busy: another "
                           r"process has it open \(open\(\.\.\.\) failed\. Software device is streaming!\)\. "
                           r"Close the other program") as info:
            RealSenseCameras(cell, source=rig, warmup_frames=1, timeout_s=1.0)  # opens camera 0, then 1
        assert isinstance(info.value, DriverError)
        cases += 1
        for _ in range(3):  # the holder's stream is untouched
            assert not isinstance(holder.read(), FrameTimeout), holder.last_error
        # the failed opener released camera 0: a third user gets it
        other = RealSenseCameras(cell, names=[cell.cameras[0].name], source=rig, warmup_frames=1, timeout_s=1.0)
        assert not isinstance(other.read(), FrameTimeout), other.last_error
        other.close()
        holder.close()
        cases += 1

        # a real D435 another process streams: librealsense's message for the kernel's EBUSY
        class HeldByAnotherProcess:
            def open(self, spec, width, height, fps):
                if spec.serial == held.serial:
                    raise RuntimeError("xioctl(VIDIOC_S_FMT) failed, errno=16 Last Error: Device or resource busy")
                return rig.open(spec, width, height, fps)

        with pytest.raises(CameraBusyError, match=rf"camera {held.name!r} \(serial {held.serial}\) is busy: another "
                           r"process has it open \(xioctl\(VIDIOC_S_FMT\) failed, errno=16"):
            RealSenseCameras(cell, source=HeldByAnotherProcess(), warmup_frames=1, timeout_s=1.0)
        cases += 1
        # any other start failure stays what it was
        class Broken:
            def open(self, spec, width, height, fps):
                raise RuntimeError("USB transfer failed")

        with pytest.raises(RuntimeError, match="USB transfer failed") as info:
            RealSenseCameras(cell, source=Broken(), warmup_frames=1)
        assert not isinstance(info.value, CameraError)
        cases += 1
    finally:
        rig.close()
    record_row("camera_busy", tried="a second RealSenseCameras opening a software D435 (pyrealsense2) the first "
               "streams; librealsense's EBUSY message of a real D435 held by another process; another start failure",
               cases=cases, outcome="CameraBusyError (a DriverError) naming the camera and its serial, saying another "
               "process has it and what to close; the failed opener released the camera it had, the holder streamed "
               "on; the other failure unchanged", failures=0)
