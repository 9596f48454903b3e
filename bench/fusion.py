"""Fusion benchmark: Rust core vs the numpy reference vs Open3D, on the synthetic scenes.

    python bench/fusion.py [--repeat N] [--markdown OUT.md]

Checks first that the Rust core and tests/fusion_reference.py agree, then prints medians (p90)
per stage and for the whole pipeline, the ratios to Rust, the memory-bandwidth floor and the
targets. Open3D runs in subprocesses (one per thread setting). See bench/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("d435x3", "gembench4")
TARGET_SCENE = "d435x3"  # the targets are stated for 3x640x480, one thread
TARGETS = {"numpy/rust": 15.0, "open3d/rust": 5.0, "rust/floor": 4.0}
STEPS = ("1+3 backproject", "2 crop", "4 robot filter", "5 voxel", "6 dbscan", "7 sample", "8 features")


def measure(fn, repeat: int) -> list[float]:
    """Wall times in ms of `repeat` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def stats(times) -> tuple[float, float]:
    return float(np.median(times)), float(np.percentile(times, 90))


def fmt(s) -> str:
    return "–" if s is None else f"{s[0]:.2f} ({s[1]:.2f})"


# ----------------------------------------------------------------------------- Open3D worker


def open3d_worker(npz: str, threads: int, repeat: int) -> dict:
    """Open3D on one scene: per-view RGB-D -> cloud, merge, crop, voxel, DBSCAN on label 2 / 3."""
    import open3d as o3d

    o3d.utility.set_max_threads(threads)  # 0 = no limit
    d = dict(np.load(npz))
    depth, rgb = d["depth"], d["rgb"]
    box = o3d.geometry.AxisAlignedBoundingBox(d["crop_min"], d["crop_max"])
    k, h, w = depth.shape
    intr = [o3d.camera.PinholeCameraIntrinsic(w, h, *map(float, d["intrinsics"][i])) for i in range(k)]
    extr = [np.linalg.inv(d["world_from_camera"][i]) for i in range(k)]  # camera_from_world
    clusters_in = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(d[f"label{v}_xyz"].astype(np.float64))) for v in (2, 3)]

    def run() -> tuple[list[float], int, int]:
        t = [time.perf_counter()]
        pcd = o3d.geometry.PointCloud()
        for i in range(k):
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(rgb[i]), o3d.geometry.Image(depth[i]),
                depth_scale=1.0 / float(d["depth_scale"][i]), depth_trunc=1e3, convert_rgb_to_intensity=False,
            )  # fmt: skip
            pcd += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr[i], extr[i])
        t.append(time.perf_counter())
        cropped = pcd.crop(box)
        t.append(time.perf_counter())
        voxels = cropped.voxel_down_sample(0.01)
        t.append(time.perf_counter())
        for c in clusters_in:
            c.cluster_dbscan(eps=0.02, min_points=5)
        t.append(time.perf_counter())
        return [(b - a) * 1e3 for a, b in zip(t, t[1:])] + [(t[-1] - t[0]) * 1e3], len(cropped.points), len(voxels.points)

    run()
    rows = [run() for _ in range(repeat)]
    times = np.array([r[0] for r in rows])
    keys = ("1+3 backproject", "2 crop", "5 voxel", "6 dbscan", "total")
    return {
        "version": o3d.__version__,
        "points": rows[0][1],
        "voxels": rows[0][2],
        "stats": {key: stats(times[:, i]) for i, key in enumerate(keys)},
    }


def run_open3d(scene, dbscan_in: dict, threads: int, repeat: int) -> dict | None:
    """Open3D in a subprocess (OMP_NUM_THREADS and set_max_threads both limited for 1 thread)."""
    with tempfile.TemporaryDirectory() as tmp:
        npz = os.path.join(tmp, "scene.npz")
        crop_min = np.array(scene.workspace_min, dtype=np.float64)
        crop_min[2] = max(crop_min[2], scene.table_height)  # table removal folded into the box
        np.savez(
            npz, depth=scene.depth, rgb=scene.rgb, depth_scale=scene.depth_scale, intrinsics=scene.intrinsics,
            world_from_camera=scene.world_from_camera, crop_min=crop_min,
            crop_max=np.array(scene.workspace_max, dtype=np.float64),
            label2_xyz=dbscan_in[2], label3_xyz=dbscan_in[3],
        )  # fmt: skip
        env = dict(os.environ)
        if threads == 1:
            env.update(OMP_NUM_THREADS="1", TBB_NUM_THREADS="1")
        cmd = [sys.executable, __file__, "--open3d-worker", npz, "--threads", str(threads), "--repeat", str(repeat)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        print(f"Open3D worker failed (threads={threads}):\n{proc.stderr[-2000:]}", file=sys.stderr)
        return None
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ----------------------------------------------------------------------------- machine


def machine_info() -> dict:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load": " / ".join(f"{x:.2f}" for x in os.getloadavg()),
        "numpy": np.__version__,
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE", "(unset)"),
        "OPENBLAS_L2_SIZE": os.environ.get("OPENBLAS_L2_SIZE", "(unset)"),
    }


def bandwidth_gbs(mbytes: int = 256, tries: int = 7) -> float:
    """Best numpy copyto bandwidth, counting bytes read + bytes written."""
    src = np.ones(mbytes * 2**20 // 8)
    dst = np.zeros_like(src)
    best = min(measure(lambda: np.copyto(dst, src), tries)) / 1e3
    return 2 * src.nbytes / best / 1e9


# ----------------------------------------------------------------------------- one scene


def check_agree(name: str, rust: dict, ref: dict, what: str) -> None:
    problems = []
    for key in ("num_points", "num_voxels"):
        if rust[key] != ref[key]:
            problems.append(f"{key}: rust {rust[key]} vs numpy {ref[key]}")
    if rust["label"].shape != ref["label"].shape:
        problems.append(f"output size: rust {rust['label'].shape} vs numpy {ref['label'].shape}")
    else:
        if not np.array_equal(rust["label"], ref["label"]):
            problems.append(f"labels differ at {int((rust['label'] != ref['label']).sum())} voxels")
        if not np.array_equal(rust["rgb"], ref["rgb"]):
            problems.append("rgb differs")
        err = float(np.abs(rust["xyz"] - ref["xyz"]).max(initial=0.0))
        if err > 1e-6:
            problems.append(f"xyz differs by up to {err:.3g} m")
    if problems:
        raise SystemExit(f"FAIL {name} ({what}): Rust and numpy reference disagree: " + "; ".join(problems))


def bench_scene(name: str, repeat: int, bandwidth: float) -> dict:
    from gondola_rt import _core
    from gondola_rt.fusion.scenes import make_scene

    import fusion_reference as ref

    scene = make_scene(name)
    inputs = scene.fuse_inputs()
    robot_arrays = scene.robot_arrays()
    robot = _core.RobotModel(**robot_arrays)
    params = ref.FuseParams(scene.workspace_min, scene.workspace_max, scene.table_height)
    lo, hi, th, wfl = scene.workspace_min, scene.workspace_max, scene.table_height, scene.world_from_link
    fusers = {t: _core.Fuser(lo, hi, th, num_threads=t, robot=robot) for t in (1, 0)}
    threads_all = fusers[0].num_threads

    # correctness first
    ref_out = ref.fuse(**inputs, params=params, robot=robot_arrays)
    for t, fuser in fusers.items():
        check_agree(name, fuser.fuse(**inputs), ref_out, f"num_threads={t}")

    # numpy reference intermediates (also the inputs of every per-step timing)
    bp_args = (scene.depth, scene.intrinsics, scene.world_from_camera, scene.labels, scene.rgb, scene.depth_scale)
    xyz, rgb, label = ref.backproject(*bp_args)
    keep = ref.crop_mask(xyz, lo, hi, th)
    cxyz, crgb, clabel = xyz[keep], rgb[keep], label[keep]
    cls = ref.robot_classify(cxyz, robot_arrays, wfl)
    fxyz, frgb, flabel = cxyz[cls != 2], crgb[cls != 2], np.where(cls == 1, np.uint8(1), clabel)[cls != 2]
    vxyz, vrgb, vlabel = ref.voxel_downsample(fxyz, frgb, flabel, params.voxel_size, lo)
    n_vox = len(vxyz)

    numpy_steps = {
        "1+3 backproject": lambda: ref.backproject(*bp_args),
        "2 crop": lambda: ref.crop_mask(xyz, lo, hi, th),
        "4 robot filter": lambda: ref.robot_classify(cxyz, robot_arrays, wfl),
        "5 voxel": lambda: ref.voxel_downsample(fxyz, frgb, flabel, params.voxel_size, lo),
        "6 dbscan": lambda: ref.dbscan_clean(vxyz, vlabel),
        "7 sample": lambda: ref.sample_indices(n_vox, params.max_points, 0),
        "8 features": lambda: ref.policy_features(vxyz, th),
        "total": lambda: ref.fuse(**inputs, params=params, robot=robot_arrays),
    }
    res = {"numpy": {k: stats(measure(f, repeat)) for k, f in numpy_steps.items()}}

    for t, fuser in fusers.items():
        rust_steps = {
            "1+3 backproject": lambda: _core.backproject(*bp_args, num_threads=t),
            "2 crop": lambda: _core.crop_mask(xyz, lo, hi, th),
            "4 robot filter": lambda: robot.classify(cxyz, wfl),
            "5 voxel": lambda: _core.voxel_downsample(fxyz, frgb, flabel, params.voxel_size, lo),
            "6 dbscan": lambda: _core.dbscan_clean(vxyz, vlabel),
            "7 sample": lambda: _core.sample_indices(n_vox, params.max_points, 0),
            "8 features": lambda: _core.policy_features(vxyz, th),
        }
        serial = t != 1  # only backproject takes num_threads: time the serial steps once
        steps = {k: stats(measure(f, repeat)) for k, f in rust_steps.items() if not serial or k == "1+3 backproject"}
        internal = []
        wall = measure(lambda: internal.append(fuser.fuse(**inputs)["timings_ms"]), repeat)
        internal = internal[1:]  # drop the warm-up call
        steps["total"] = stats(wall)
        steps["stages"] = {k: stats([d[k] for d in internal]) for k in internal[0]}
        res[f"rust{t}"] = steps

    dbscan_in = {v: vxyz[vlabel == v] for v in (2, 3)}
    for t in (1, 0):
        res[f"open3d{t}"] = run_open3d(scene, dbscan_in, t, repeat)

    out_bytes = sum(ref_out[k].nbytes for k in ("xyz", "rgb", "label", "features", "centroid"))
    in_bytes = scene.depth.nbytes + scene.labels.nbytes + scene.rgb.nbytes
    res.update(
        shape=f"{scene.num_views}×{scene.depth.shape[2]}×{scene.depth.shape[1]}",
        threads_all=threads_all,
        valid_pixels=len(xyz),
        cropped=int(keep.sum()),
        num_points=ref_out["num_points"],
        num_voxels=ref_out["num_voxels"],
        floor_ms=(in_bytes + out_bytes) / (bandwidth * 1e9) * 1e3,
        floor_bytes=in_bytes + out_bytes,
    )
    return res


# ----------------------------------------------------------------------------- report


def report(info: dict, bandwidth: float, results: dict, repeat: int, load_end: str) -> str:
    o3d_version = next((r[k]["version"] for r in results.values() for k in ("open3d1", "open3d0") if r[k]), "not run")
    lines = [
        "# Fusion benchmark (`bench/fusion.py`)",
        "",
        f"- CPU: {info['cpu']}, {info['cores']} cores; load average (1/5/15 min) at start {info['load']}, at end {load_end}",
        f"- numpy {info['numpy']}, Open3D {o3d_version}, gondola_rt._core {info['core']}; "
        f"OPENBLAS_CORETYPE={info['OPENBLAS_CORETYPE']}, OPENBLAS_L2_SIZE={info['OPENBLAS_L2_SIZE']}",
        f"- {repeat} repeats after one warm-up; every cell is median (p90) in ms",
        f"- memory bandwidth (numpy copyto of 256 MiB, best of 7, read + write bytes): {bandwidth:.1f} GB/s",
        "",
    ]
    for name in SCENES:
        r = results[name]
        ta = r["threads_all"]
        o1, oa = r["open3d1"], r["open3d0"]
        lines += [
            f"## {name} ({r['shape']}: {r['valid_pixels']} valid pixels, {r['num_points']} points in the grid, {r['num_voxels']} voxels)",
            "",
            f"| step | numpy (1 thread) | Rust 1 thread | Rust {ta} threads | Open3D 1 thread | Open3D {ta} threads |",
            "|---|---|---|---|---|---|",
        ]
        for step in STEPS + ("total",):
            o = [None if x is None else x["stats"].get(step) for x in (o1, oa)]
            label = "**whole pipeline**" if step == "total" else step
            cells = [fmt(c) for c in (r["numpy"][step], r["rust1"][step], r["rust0"].get(step), *o)]
            cells[2] = cells[2] if step in r["rust0"] else "(serial)"
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += [
            "",
            f"Rust `Fuser.fuse` stage split (`timings_ms`): "
            + "; ".join(f"{k} {fmt(r['rust1']['stages'][k])} / {fmt(r['rust0']['stages'][k])}" for k in r["rust1"]["stages"])
            + f" (1 / {ta} threads).",
        ]
        if o1:
            lines.append(
                f"Open3D after crop: {o1['points']} points (numpy crop: {r['cropped']}), {o1['voxels']} voxels; "
                f"Rust and numpy after the robot filter: {r['num_points']} points, {r['num_voxels']} voxels."
            )
        lines.append("")

    lines += [
        "## Ratios (whole pipeline, medians)",
        "",
        "| scene | threads | numpy/rust | open3d/rust | rust/floor | floor |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = []
    for name in SCENES:
        r = results[name]
        for t, tname in ((1, "1"), (0, str(r["threads_all"]))):
            rust = r[f"rust{t}"]["total"][0]
            o3d = r[f"open3d{t}"]
            ratios = {
                "numpy/rust": r["numpy"]["total"][0] / rust,
                "open3d/rust": o3d["stats"]["total"][0] / rust if o3d else None,
                "rust/floor": rust / r["floor_ms"],
            }
            cells = ["–" if v is None else f"{v:.1f}×" for v in ratios.values()]
            lines.append(f"| {name} | {tname} | " + " | ".join(cells) + f" | {r['floor_ms']:.3f} ms ({r['floor_bytes'] / 1e6:.2f} MB) |")
            if name == TARGET_SCENE and t == 1:
                for key, v in ratios.items():
                    goal = TARGETS[key]
                    met = v is not None and (v <= goal if key == "rust/floor" else v >= goal)
                    want = f"≤ {goal:g}×" if key == "rust/floor" else f"≥ {goal:g}×"
                    got = "not measured" if v is None else f"{v:.1f}×"
                    verdicts.append(f"| {key} | {want} | {got} | {'MET' if met else 'NOT MET'} |")
    lines += [
        "",
        f"## Targets ({TARGET_SCENE}, one thread)",
        "",
        "| ratio | target | measured | verdict |",
        "|---|---|---|---|",
        *verdicts,
        "",
        "## Notes",
        "",
        "- Rust whole pipeline = wall time of `Fuser.fuse(**scene.fuse_inputs())` from Python (inputs borrowed, outputs "
        "copied to numpy). Its steps 1–5 are one fused pass (`backproject` stage: back-project, crop, label, robot filter "
        "and voxel accumulation); `voxel` is the merge of the per-thread grids. The per-step Rust rows are the standalone "
        "functions on full-size intermediates; only `backproject` takes `num_threads`, the others are serial.",
        "- numpy = `tests/fusion_reference.py` (`fuse` and its step functions), single-threaded; the same numbers stand "
        "in the 1-thread and all-thread ratios.",
        "- Open3D does steps 1–3, 5 and 6 only: `RGBDImage.create_from_color_and_depth` + "
        "`PointCloud.create_from_rgbd_image` per view (colour, no labels), merge with `+=`, one `crop` to the box with "
        "its floor raised to the table height (closed box, Rust's is half-open), `voxel_down_sample(0.01)`, and "
        "`cluster_dbscan(eps=0.02, min_points=5)` on the label-2 and label-3 voxels taken from the numpy pipeline "
        "(Open3D cannot carry labels). No label checks or carrying, no robot self-filter (step 4), no cluster "
        "keep/drop, no sampling (7), no features (8), so its row is a lower bound for the same work. It runs in a "
        "subprocess per thread setting (`set_max_threads`, plus OMP_NUM_THREADS=1 for the 1-thread run).",
        "- Floor = (depth + labels + rgb bytes read once + the returned arrays written once) / bandwidth.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=20, help="timed repeats per measurement (default 20)")
    ap.add_argument("--markdown", metavar="OUT.md", help="also write the report here")
    ap.add_argument("--open3d-worker", metavar="NPZ", help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.open3d_worker:
        print(json.dumps(open3d_worker(args.open3d_worker, args.threads, args.repeat)))
        return

    sys.path.insert(0, str(ROOT / "tests"))
    from gondola_rt import _core

    info = machine_info() | {"core": _core.__version__}
    bandwidth = bandwidth_gbs()
    results = {}
    for name in SCENES:
        print(f"benchmarking {name} ...", file=sys.stderr, flush=True)
        results[name] = bench_scene(name, args.repeat, bandwidth)
    text = report(info, bandwidth, results, args.repeat, " / ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)


if __name__ == "__main__":
    main()
