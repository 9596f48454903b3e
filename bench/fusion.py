"""Fusion benchmark: Rust core vs a vectorised numpy pipeline vs Open3D (and the clear numpy reference).

    python bench/fusion.py [--repeat N] [--markdown OUT.md]

Checks first that the Rust core agrees with tests/fusion_reference.py (bit for bit) and with
bench/fusion_vectorised.py (float32, by a tolerance), then prints medians (p90) per stage and for
the whole pipeline on 1 and 2 threads, the ratios to Rust, the memory-bandwidth floor measured in
the same run, and the targets. Open3D runs in subprocesses (one per thread setting).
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
TARGETS = {"numpy-vec/rust": 15.0, "rust/floor": 4.0, "rust1/rust2": 1.8}
THREADS = (1, 2)
SIMD_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni", "amx_tile")
# vectorised numpy vs Rust, after the voxel grid: float32 may move a point across a voxel face
AGREE_REL, AGREE_ABS = 0.01, 3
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
    lines = open("/proc/cpuinfo").read().splitlines()
    cpu = next((l.split(":", 1)[1].strip() for l in lines if l.startswith("model name")), "?")
    flags = set(next((l.split(":", 1)[1].split() for l in lines if l.startswith("flags")), []))
    return {
        "cpu": cpu,
        "simd": " ".join(f for f in SIMD_FLAGS if f in flags) or "none of " + " ".join(SIMD_FLAGS),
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


def check_close(name: str, rust: dict, vec: dict) -> str:
    """The float32 vectorised peer against Rust: point, voxel and per-label counts within tolerance."""
    pairs = [("points", rust["num_points"], vec["num_points"]), ("voxels", rust["num_voxels"], vec["num_voxels"])]
    rl, vl = (np.bincount(x["label"], minlength=4) for x in (rust, vec))
    pairs += [(f"label {i}", int(rl[i]), int(vl[i])) for i in range(4)]
    bad = [f"{k}: rust {a} vs vectorised {b}" for k, a, b in pairs if abs(a - b) > max(AGREE_ABS, AGREE_REL * a)]
    if bad:
        raise SystemExit(f"FAIL {name}: Rust and vectorised numpy disagree beyond tolerance: " + "; ".join(bad))
    return ", ".join(f"{k} {a}/{b}" for k, a, b in pairs)


def floor_ms(scene, valid: int, repeat: int) -> tuple[float, int]:
    """Median time of a numpy copy of the same bytes: read depth (u16) + labels (u8), write xyz (f32) of
    every valid pixel once. Copies write their input bytes too, so this bounds the floor from above."""
    depth_dst, label_dst = np.empty_like(scene.depth), np.empty_like(scene.labels)
    xyz = np.empty((valid, 3), np.float32)

    def run():
        np.copyto(depth_dst, scene.depth)
        np.copyto(label_dst, scene.labels)
        xyz.fill(0.0)

    return stats(measure(run, repeat))[0], scene.depth.nbytes + scene.labels.nbytes + xyz.nbytes


def interleaved(fns: dict, repeat: int) -> dict:
    """Wall times (ms) of each callable, the variants interleaved round by round after a warm-up."""
    for f in fns.values():
        f()
    times = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


def bench_scene(name: str, repeat: int, bandwidth: float) -> dict:
    from gondola_rt import _core
    from gondola_rt.fusion.scenes import make_scene

    import fusion_reference as ref
    import fusion_vectorised as vec

    scene = make_scene(name)
    inputs = scene.fuse_inputs()
    robot_arrays = scene.robot_arrays()
    robot = _core.RobotModel(**robot_arrays)
    params = ref.FuseParams(scene.workspace_min, scene.workspace_max, scene.table_height)
    lo, hi, th, wfl = scene.workspace_min, scene.workspace_max, scene.table_height, scene.world_from_link
    fusers = {t: _core.Fuser(lo, hi, th, num_threads=t, robot=robot) for t in THREADS}

    # correctness first
    ref_out = ref.fuse(**inputs, params=params, robot=robot_arrays)
    for t, fuser in fusers.items():
        check_agree(name, fuser.fuse(**inputs), ref_out, f"num_threads={t}")
    _core.set_portable_fusion(True)
    check_agree(name, fusers[1].fuse(**inputs), ref_out, "portable pass")
    _core.set_portable_fusion(False)
    vec_out = vec.fuse(**inputs, params=params, robot=robot_arrays)
    agreement = check_close(name, fusers[1].fuse(**inputs), vec_out)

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

    for t in THREADS:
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
        res[f"rust{t}"] = {k: stats(measure(f, repeat)) for k, f in rust_steps.items() if not serial or k == "1+3 backproject"}

    # whole pipelines and their stage splits, interleaved: Rust 1 / 2 threads, vectorised numpy,
    # the portable (baseline x86-64) Rust pass on 1 thread
    stages = {k: [] for k in ("rust1", "rust2", "vec", "rust1_portable")}

    def portable():
        _core.set_portable_fusion(True)
        try:
            stages["rust1_portable"].append(fusers[1].fuse(**inputs)["timings_ms"])
        finally:
            _core.set_portable_fusion(False)

    wall = interleaved(
        {
            "rust1": lambda: stages["rust1"].append(fusers[1].fuse(**inputs)["timings_ms"]),
            "rust2": lambda: stages["rust2"].append(fusers[2].fuse(**inputs)["timings_ms"]),
            "vec": lambda: stages["vec"].append(vec.fuse_timed(**inputs, params=params, robot=robot_arrays)["timings_ms"]),
            "rust1_portable": portable,
        },
        repeat,
    )
    for k, st in stages.items():
        st = st[1:]  # drop the warm-up call
        split = {key: stats([d[key] for d in st]) for key in st[0]}
        if k.startswith("rust"):
            res.setdefault(k, {})
            res[k]["total"] = stats(wall[k])
            res[k]["stages"] = split
        else:
            res["vec"] = {"total": stats(wall[k]), "stages": split}

    dbscan_in = {v: vxyz[vlabel == v] for v in (2, 3)}
    for t in THREADS:
        res[f"open3d{t}"] = run_open3d(scene, dbscan_in, t, repeat)

    floor_measured, floor_bytes = floor_ms(scene, len(xyz), repeat)
    res.update(
        shape=f"{scene.num_views}×{scene.depth.shape[2]}×{scene.depth.shape[1]}",
        valid_pixels=len(xyz),
        cropped=int(keep.sum()),
        num_points=ref_out["num_points"],
        num_voxels=ref_out["num_voxels"],
        agreement=agreement,
        floor_ms=floor_measured,
        floor_bytes=floor_bytes,
        floor_bw_ms=floor_bytes / (bandwidth * 1e9) * 1e3,
    )
    return res


# ----------------------------------------------------------------------------- report

# (row, vectorised numpy stages, Rust timings_ms stages, Open3D stages)
FAIR_ROWS = (
    ("steps 1–5 (back-project, crop, label, robot, voxel)",
     ("1-3 backproject+crop+label", "4 robot filter", "5 voxel"), ("backproject", "voxel"),
     ("1+3 backproject", "2 crop", "5 voxel")),
    ("6 dbscan", ("6 dbscan",), ("dbscan",), ("6 dbscan",)),
    ("7–8 sample, features", ("7 sample", "8 features"), ("sample",), ()),
)  # fmt: skip


def _sum(split: dict, keys) -> float | None:
    return sum(split[k][0] for k in keys) if keys and all(k in split for k in keys) else None


def report(info: dict, bandwidth: float, results: dict, repeat: int, load_end: str) -> str:
    o3d_version = next((r[f"open3d{t}"]["version"] for r in results.values() for t in THREADS if r[f"open3d{t}"]), None)
    lines = [
        "# Fusion benchmark (`bench/fusion.py`)",
        "",
        f"- CPU: {info['cpu']}, {info['cores']} cores; SIMD flags: {info['simd']}; fusion pass compiled for: {info['isa']}",
        f"- load average (1/5/15 min) at start {info['load']}, at end {load_end}",
        f"- numpy {info['numpy']}, Open3D {o3d_version or 'not run (' + info.get('open3d_why', 'worker failed') + ')'}, "
        f"gondola_rt._core {info['core']}; OPENBLAS_CORETYPE={info['OPENBLAS_CORETYPE']}, OPENBLAS_L2_SIZE={info['OPENBLAS_L2_SIZE']}",
        f"- {repeat} repeats after one warm-up; every cell is median (p90) in ms; whole pipelines interleaved round by round",
        f"- memory bandwidth (numpy copyto of 256 MiB, best of 7, read + write bytes): {bandwidth:.1f} GB/s",
        "",
    ]
    for name in SCENES:
        r = results[name]
        lines += [
            f"## {name} ({r['shape']}: {r['valid_pixels']} valid pixels, {r['cropped']} in the box, "
            f"{r['num_points']} points in the grid, {r['num_voxels']} voxels)",
            "",
            f"Vectorised numpy vs Rust (counts Rust/vectorised, tolerance {AGREE_REL:.0%} or {AGREE_ABS}): {r['agreement']}.",
            "",
            "Against the fair peers, by stage (ms, median (p90); ratio = peer / Rust at the same thread count):",
            "",
            "| stage | numpy vectorised (1 thread) | Rust 1 thread | Rust 2 threads | Rust 1 thread, portable pass "
            "| Open3D 1 thread | Open3D 2 threads | vec/Rust1 | vec/Rust2 | O3D1/Rust1 | O3D2/Rust2 |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for label, vkeys, rkeys, okeys in FAIR_ROWS + (("**whole pipeline**", None, None, None),):
            whole = vkeys is None
            v = r["vec"]["total"][0] if whole else _sum(r["vec"]["stages"], vkeys)
            rs = [r[f"rust{t}"]["total"][0] if whole else _sum(r[f"rust{t}"]["stages"], rkeys) for t in (1, 2)]
            rp = r["rust1_portable"]["total"][0] if whole else _sum(r["rust1_portable"]["stages"], rkeys)
            o = [None if not r[f"open3d{t}"] else (r[f"open3d{t}"]["stats"]["total"][0] if whole else _sum(r[f"open3d{t}"]["stats"], okeys)) for t in (1, 2)]
            cell = lambda x: "–" if x is None else f"{x:.2f}"  # noqa: E731
            ratio = lambda a, b: "–" if a is None or b is None or b == 0 else f"{a / b:.1f}×"  # noqa: E731
            lines.append(
                f"| {label} | {cell(v)} | {cell(rs[0])} | {cell(rs[1])} | {cell(rp)} | {cell(o[0])} | {cell(o[1])} "
                f"| {ratio(v, rs[0])} | {ratio(v, rs[1])} | {ratio(o[0], rs[0])} | {ratio(o[1], rs[1])} |"
            )
        lines += [
            "",
            "Each step on its own (the clear numpy reference, `tests/fusion_reference.py`, against the standalone Rust functions):",
            "",
            "| step | numpy reference (1 thread) | Rust 1 thread | Rust 2 threads | Open3D 1 thread | Open3D 2 threads |",
            "|---|---|---|---|---|---|",
        ]
        o1, o2 = r["open3d1"], r["open3d2"]
        for step in STEPS + ("total",):
            o = [None if x is None else x["stats"].get(step) for x in (o1, o2)]
            label = "**whole pipeline**" if step == "total" else step
            cells = [fmt(c) for c in (r["numpy"][step], r["rust1"][step], r["rust2"].get(step), *o)]
            cells[2] = cells[2] if step in r["rust2"] else "(serial)"
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "Rust `Fuser.fuse` stage split (`timings_ms`, 1 / 2 threads): "
            + "; ".join(f"{k} {fmt(r['rust1']['stages'][k])} / {fmt(r['rust2']['stages'][k])}" for k in r["rust1"]["stages"])
            + ".",
        ]
        if o1:
            lines.append(f"Open3D after crop: {o1['points']} points (numpy crop: {r['cropped']}), {o1['voxels']} voxels.")
        lines.append("")

    lines += [
        "## Ratios (whole pipeline, medians)",
        "",
        "| scene | threads | numpy-ref/rust | numpy-vec/rust | open3d/rust | rust/floor | floor (measured copy) | floor (bytes / bandwidth) | rust1/rust2 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    verdicts = []
    for name in SCENES:
        r = results[name]
        for t in THREADS:
            rust = r[f"rust{t}"]["total"][0]
            o3d = r[f"open3d{t}"]
            ratios = {
                "numpy-ref/rust": r["numpy"]["total"][0] / rust,
                "numpy-vec/rust": r["vec"]["total"][0] / rust,
                "open3d/rust": o3d["stats"]["total"][0] / rust if o3d else None,
                "rust/floor": rust / r["floor_ms"],
            }
            speedup = r["rust1"]["total"][0] / r["rust2"]["total"][0]
            cells = ["–" if v is None else f"{v:.1f}×" for v in ratios.values()]
            lines.append(
                f"| {name} | {t} | " + " | ".join(cells) + f" | {r['floor_ms']:.3f} ms ({r['floor_bytes'] / 1e6:.2f} MB) "
                f"| {r['floor_bw_ms']:.3f} ms | {speedup:.2f}× |"
            )
            if t == 1:
                got = {"numpy-vec/rust": ratios["numpy-vec/rust"], "rust/floor": ratios["rust/floor"], "rust1/rust2": speedup}
                for key, v in got.items():
                    goal = TARGETS[key]
                    met = v <= goal if key == "rust/floor" else v >= goal
                    want = f"≤ {goal:g}×" if key == "rust/floor" else f"≥ {goal:g}×"
                    verdicts.append(f"| {name} | {key} | {want} | {v:.2f}× | {'MET' if met else 'NOT MET'} |")
    lines += [
        "",
        "## Targets (one thread; rust1/rust2 is the 2-thread speed-up)",
        "",
        "| scene | ratio | target | measured | verdict |",
        "|---|---|---|---|---|",
        *verdicts,
        "",
        "## Notes",
        "",
        "- Rust whole pipeline = wall time of `Fuser.fuse(**scene.fuse_inputs())` from Python (inputs borrowed, outputs "
        "copied to numpy). Its steps 1–5 are one fused pass (`backproject` stage: back-project, crop, label, robot filter "
        "and voxel accumulation); `voxel` is the merge of the per-thread grids. The portable column is the same call with "
        "`_core.set_portable_fusion(True)` (the pixel pass on baseline x86-64, same bits).",
        "- numpy vectorised = `bench/fusion_vectorised.py`: the same pipeline in float32 structure-of-arrays, world z "
        "first, no Python loop over pixels or points (loops over views, robot links, the two DBSCAN labels and the "
        "sampler's swaps); single-threaded. numpy reference = `tests/fusion_reference.py`, the clear float64 version "
        "the tests compare against bit for bit.",
        "- The per-step table runs the standalone Rust functions on full-size intermediates; only `backproject` takes "
        "`num_threads`, the others are serial.",
        "- Open3D does steps 1–3, 5 and 6 only: `RGBDImage.create_from_color_and_depth` + "
        "`PointCloud.create_from_rgbd_image` per view (colour, no labels), merge with `+=`, one `crop` to the box with "
        "its floor raised to the table height (closed box, Rust's is half-open), `voxel_down_sample(0.01)`, and "
        "`cluster_dbscan(eps=0.02, min_points=5)` on the label-2 and label-3 voxels taken from the numpy pipeline "
        "(Open3D cannot carry labels). No label checks or carrying, no robot self-filter (step 4), no cluster "
        "keep/drop, no sampling (7), no features (8), so its row is a lower bound for the same work. It runs in a "
        "subprocess per thread setting (`set_max_threads`, plus OMP_NUM_THREADS=1 for the 1-thread run).",
        "- Floor = a numpy copy of the same bytes, timed in this run: depth (uint16) and labels (uint8) read once, "
        "float32 xyz of every valid pixel written once (the copy also writes the input bytes, so it bounds the floor "
        "from above); the bytes / bandwidth column divides the same bytes by the 256 MiB copy bandwidth.",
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

    info = machine_info() | {"core": _core.__version__, "isa": _core.fusion_isa()}
    try:
        import open3d  # noqa: F401
    except ImportError as e:
        info["open3d_why"] = f"cannot import open3d: {e}"
        print(f"Open3D peer skipped: {info['open3d_why']}", file=sys.stderr)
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
