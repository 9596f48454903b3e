"""`gondola-rt view` on real recordings of the pybullet stand-in: the summary, PNG frames with the
masks overlaid, an MP4 read back by OpenCV, rerun recordings, a `--record` tree, and the errors."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest

import pybullet  # noqa: F401  (a missing extra is a failure, not a skip)
import gondola_rt._core  # noqa: F401  (a missing extra is a failure, not a skip)

from gondola_rt.cli import main  # noqa: E402
from gondola_rt.commands import view  # noqa: E402
from gondola_rt.record import LABEL_COLORS, load_episode  # noqa: E402
from gondola_rt.sim.runner import EpisodeSpec, SimContext, record_dir  # noqa: E402

TASK = "put_cube_in_bowl+0"  # a grasp (object mask) and a move (location mask)
SPECS = (EpisodeSpec(TASK, 0, 1), EpisodeSpec(TASK, 0, 5))


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """A `--record` tree of two episodes, as `gondola-rt --sim --record DIR` writes it."""
    root = tmp_path_factory.mktemp("rec")
    ctx = SimContext("gembench4", fusion_threads=1)
    for spec in SPECS:
        out = ctx.run(spec, record_root=str(root))
        assert out.success, out.reason
    return root


def _episode(tree, spec=SPECS[1]):
    return record_dir(tree, spec)


def test_the_runner_records_task_seed_and_cell(tree):
    ep = load_episode(_episode(tree))
    assert (ep.meta["task"], ep.meta["seed"], ep.meta["cell"], ep.meta["action_chunk"]) == (TASK, 0, "gembench4", 5)
    assert ep.meta["instruction"]
    assert len(ep.steps[0].arrays()["camera_names"]) == 4


def test_without_options_it_prints_each_episode(tree, capsys):
    assert main(["view", str(tree)]) == 0
    out = capsys.readouterr().out
    for spec in SPECS:
        assert f"{TASK} seed 0 AC={spec.action_chunk} cell gembench4" in out
    ep = load_episode(_episode(tree))
    assert f"instruction: {ep.meta['instruction']!r}" in out and "status: success" in out
    assert ep.steps[0].info["plan_text"] in out


def test_png_frames_show_the_views_side_by_side_with_the_masks(tree, tmp_path, capsys):
    from PIL import Image

    ep_dir = _episode(tree)
    assert main(["view", str(ep_dir), "--png", str(tmp_path / "png")]) == 0
    ep = load_episode(ep_dir)
    pngs = sorted((tmp_path / "png").glob("step_*.png"))
    assert [p.name for p in pngs] == [f"step_{s.index:04d}.png" for s in ep.steps]
    assert f"{len(pngs)} PNG frames in {tmp_path / 'png'}" in capsys.readouterr().err
    a = ep.steps[0].arrays()  # the grasp: an object mask
    k, h, w, _ = a["rgb"].shape
    frame = np.asarray(Image.open(pngs[0]).convert("RGB"))
    assert frame.shape[1] == k * w and frame.shape[0] > h  # the views, then the text band
    view_k = int(np.argmax(a["object_masks"].reshape(k, -1).sum(1)))
    mask = a["object_masks"][view_k]
    inner = mask & np.roll(mask, 1, 0) & np.roll(mask, -1, 0) & np.roll(mask, 1, 1) & np.roll(mask, -1, 1)
    y, x = np.argwhere(inner)[0]
    tinted = a["rgb"][view_k, y, x] * (1 - view.MASK_ALPHA) + np.asarray(LABEL_COLORS[2]) * view.MASK_ALPHA
    assert np.abs(frame[y, view_k * w + x].astype(float) - tinted).max() <= 1.0
    outside = np.argwhere(~np.any(a["object_masks"], axis=0)[20:, :])[0] + [20, 0]  # below the name labels
    assert np.array_equal(frame[outside[0], view_k * w + outside[1]], a["rgb"][view_k, outside[0], outside[1]])
    band = frame[h:]
    assert (band != band[0, 0]).any()  # the text is drawn
    last = np.asarray(Image.open(pngs[-1]).convert("RGB"))
    assert last.shape == frame.shape  # every frame the same size (a video needs it)


def test_mp4_is_a_video_opencv_reads_back(tree, tmp_path):
    import cv2

    ep_dir = _episode(tree)
    out = tmp_path / "ep.mp4"
    assert main(["view", str(ep_dir), "--mp4", str(out), "--png", str(tmp_path / "png"), "--fps", "4"]) == 0
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    cap.release()
    png = cv2.imread(str(sorted((tmp_path / "png").glob("*.png"))[0]))
    assert len(frames) == len(load_episode(ep_dir).steps)
    assert frames[0].shape == png.shape
    assert np.abs(frames[0].astype(int) - png.astype(int)).mean() < 8  # the same picture, lossy


def test_mp4_without_opencv_names_the_package(tree, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "cv2", None)
    assert main(["view", str(_episode(tree)), "--mp4", str(tmp_path / "ep.mp4")]) == 1
    assert "pip install opencv-python-headless" in capsys.readouterr().err
    assert not (tmp_path / "ep.mp4").exists()


def test_a_record_tree_writes_one_output_per_episode(tree, tmp_path):
    assert main(["view", str(tree), "--png", str(tmp_path / "png"), "--mp4", str(tmp_path / "mp4"),
                 "--rerun", str(tmp_path / "rrd")]) == 0
    for spec in SPECS:
        rel = record_dir(tree, spec).relative_to(tree)
        n = len(load_episode(record_dir(tree, spec)).steps)
        assert len(list((tmp_path / "png" / rel).glob("step_*.png"))) == n
        assert (tmp_path / "mp4" / rel.parent / f"{rel.name}.mp4").stat().st_size > 0
        assert (tmp_path / "rrd" / rel.parent / f"{rel.name}.rrd").stat().st_size > 0


def test_bare_rerun_writes_beside_the_episode_and_opens_the_viewer(tree, tmp_path, monkeypatch, capsys):
    import shutil

    ep_dir = tmp_path / "ep"
    shutil.copytree(_episode(tree), ep_dir)
    opened = []
    monkeypatch.setattr(view, "rerun_viewer", lambda: "/opt/rerun")
    monkeypatch.setattr(view, "spawn_viewer", lambda viewer, files: opened.append((viewer, list(files))))
    assert main(["view", str(ep_dir), "--rerun"]) == 0
    assert opened == [("/opt/rerun", [ep_dir / "episode.rrd"])] and (ep_dir / "episode.rrd").stat().st_size > 0
    monkeypatch.setattr(view, "rerun_viewer", lambda: None)  # headless: say how to open it
    (ep_dir / "episode.rrd").unlink()
    assert main(["view", str(ep_dir), "--rerun"]) == 0
    assert f"open it elsewhere with: rerun {ep_dir / 'episode.rrd'}" in capsys.readouterr().err
    assert (ep_dir / "episode.rrd").exists() and len(opened) == 1


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "nope", "no such directory"),
    (lambda p: p, "holds no recording: no episode.jsonl in it or below it"),
])
def test_a_dir_without_a_recording_is_a_clear_error(tmp_path, capsys, make, message):
    (tmp_path / "not_an_episode").mkdir()
    with pytest.raises(SystemExit) as e:
        main(["view", str(make(tmp_path))])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_progress_rewrites_one_line_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    s = Tty()
    update = view.Progress(s).step("view: x PNG")
    for i in range(1, 4):
        update(i, 3)
    assert s.getvalue() == "\rview: x PNG: step 1/3\rview: x PNG: step 2/3\rview: x PNG: step 3/3\n"
    quiet = io.StringIO()
    view.Progress(quiet).step("view: x PNG")(1, 3)  # not a terminal: only the line when an export is done
    assert quiet.getvalue() == ""


def test_output_paths_of_the_wrong_kind_are_clear_errors(tree, tmp_path, capsys):
    a_file = tmp_path / "taken"
    a_file.write_text("")
    cases = [
        (["view", str(_episode(tree)), "--png", str(a_file)], "--png"),  # frames need a folder
        (["view", str(_episode(tree)), "--mp4", str(tmp_path)], "is a directory; give the file to write"),
        (["view", str(tree), "--rerun", str(a_file)], "give a directory to write one file per episode of"),
        (["view", str(_episode(tree)), "--fps", "0", "--mp4", "x.mp4"], "--fps 0: expected frames per second > 0"),
    ]
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err, argv
