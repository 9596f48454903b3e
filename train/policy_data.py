"""Training samples for the 3D-LOTUS++ motion policy from `gondola-rt data build` episodes.

One sample is one keystep observation of a network action (everything but `release`): the policy
input the runtime would build from it, and the key poses the geometric policy commanded from there.

**Input**, through the runtime's own code, so training sees what the robot sees:

- the keystep's depth PNGs (mm, `depth_scale`), the camera poses and intrinsics, the link poses
  from the recorded joints and gripper width (`RobotPoser`, the cell's self-filter shapes);
- the label images from the planning line's masks (the masks the oracle planner made from the
  simulator's segmentation of the step's `object_names` / `location_names`), painted by the loop's
  `label_images` (2 object, 3 location, the object wins overlaps);
- the Rust fusion (`gondola_rt.fusion.Fusion.for_cell`, the cell's workspace, voxel size, DBSCAN,
  4096 points, seeded with the episode seed as the loop seeds it);
- `gondola_rt.policy.lotus.policy_input` (the sample beyond 4096 points, centring, `z - table`).

**Targets.** `state.npz`'s `action` is the next keystep's pose, and keysteps are a subset of the
loop's observations (a press the task succeeds during, or the pose where the gripper opened before
closing, has no keystep of its own), so it does not give the whole primitive. The primitive is
replayed instead: one `GeometricPolicy` per episode is called at the first keystep of each plan
step on that keystep's fused cloud, with the feedback the loop gave it (`on_plan`, `on_executed`),
which returns the poses it froze there (at most 5, `stop` = 1 on the last). A later keystep of the
same step targets the poses after the one it has reached: the first pose, from the step's progress
so far on, within 2 cm of the keystep's TCP with the same gripper state (a primitive can come back
to a pose: push down goes above, presses, and returns above). `replay_agreement` in the cache's
report compares the replay's next pose with `action` where both exist.

`build_cache` writes one npz: the concatenated `feat` (ΣN, 4) float32 and `label` (ΣN,) int8 with
per-sample `offset`/`count`, `centroid` (S, 3), `table` (S,), `action_id` (S,), the target poses
`pose` (S, T, 9) (x y z qx qy qz qw open stop) and `valid` (S, T), and `episode` / `keystep` names.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Sequence

import numpy as np

from export.lotus.clip_text import DEFAULT_ACTIONS

ACTIONS = tuple(DEFAULT_ACTIONS)  # the policy's vocabulary; `release` is not a network action
MAX_TRAJ = 5
MATCH_M = 0.02


@dataclass
class EpisodeSamples:
    feats: list
    labels: list
    centroid: list
    table: list
    action_id: list
    pose: list
    valid: list
    names: list
    agree: list  # |replayed next pose - recorded action| (m) where both exist
    skipped: int = 0


def _read_png16(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path), dtype=np.uint16)


class EpisodeReader:
    """The cell's fusion, link poser and geometric policy, built once and used for every episode."""

    def __init__(self, cell: str = "gembench4") -> None:
        from gondola_rt.cell import load_cell
        from gondola_rt.cell.robot_shapes import shapes_for_cell
        from gondola_rt.fusion import Fusion, FusionParams

        self.cell = load_cell(cell)
        self.fusion = Fusion.for_cell(self.cell, FusionParams.for_cell(self.cell, num_threads=1))
        self.poser = shapes_for_cell(self.cell)[1]
        self.max_points = self.fusion.params.max_points

    def cloud(self, ep: Path, meta: dict, state, k: int, line: dict):
        """The fused, labelled cloud of keystep k (the loop's label images and fusion)."""
        from gondola_rt.data import rle
        from gondola_rt.interfaces import Plan
        from gondola_rt.loop.episode import label_images

        views = meta["views"]
        root = ep.parent.parent.parent
        depth = np.stack([_read_png16(root / p) for p in line["depth"]]) if line.get("depth") else \
            np.stack([_read_png16(ep / "depth" / f"k{k:02d}_{v}.png") for v in views])
        masks = {m["label"]: np.stack([rle.decode(r) for r in m["rle"]]) for m in line.get("masks", [])}
        plan = Plan(action=line["plan"]["action"], object_phrase=line["plan"].get("object_phrase"),
                    location_phrase=line["plan"].get("location_phrase"), text=line["plan"].get("text", ""),
                    object_masks=masks.get(2), location_masks=masks.get(3))
        labels = label_images(plan, SimpleNamespace(depth=depth))
        wfl = self.poser.world_from_link(state["joints"][k], float(state["gripper_width"][k]))
        k_views = len(views)
        return self.fusion.fuse_arrays(depth, np.asarray(meta["intrinsics"], np.float64), state["world_from_camera"][k],
                                       labels=labels, depth_scale=np.full(k_views, float(meta["depth_scale"])),
                                       world_from_link=wfl, seed=int(meta["seed"]))

    def episode(self, ep: Path) -> EpisodeSamples:
        from gondola_rt.policy import GeometricPolicy
        from gondola_rt.policy.lotus import policy_input

        meta = json.loads((ep / "meta.json").read_text())
        z = np.load(ep / "state.npz")
        state = {k: z[k] for k in ("joints", "gripper_width", "world_from_camera", "tcp_pose", "gripper_open", "action")}
        lines = [json.loads(s) for s in (ep / "planning.jsonl").read_text().splitlines() if s.strip()]
        lines.sort(key=lambda x: x["keystep"])
        out = EpisodeSamples([], [], [], [], [], [], [], [], [])
        geo = GeometricPolicy(table_height=self.cell.table_height)
        step_of = [len(x["history"]) for x in lines]
        current: tuple[int, np.ndarray] | None = None  # (plan step, its frozen poses)
        for i, line in enumerate(lines):
            k, action = int(line["keystep"]), line["plan"]["action"]
            if action == "release":
                if current is None or current[0] != step_of[i]:
                    current = (step_of[i], np.zeros((0, 9), np.float32))
                    # release runs through the geometric policy in the loop too: keep its feedback
                    cloud = self.cloud(ep, meta, state, k, line)
                    geo.on_plan(line["plan"].get("text", ""))
                    poses = geo.predict("release", cloud).poses
                    geo.on_executed(len(poses), True)
                continue
            cloud = self.cloud(ep, meta, state, k, line)
            if current is None or current[0] != step_of[i]:
                geo.on_plan(line["plan"].get("text", ""))
                poses = np.asarray(geo.predict(action, cloud).poses, np.float32)
                geo.on_executed(len(poses), True)  # the loop runs the whole primitive before the next plan
                current = (step_of[i], poses)
                done = 0
            else:
                poses = current[1]
                tcp, opened = state["tcp_pose"][k, :3], bool(state["gripper_open"][k])
                # the first pose at or after the progress so far that the arm is at: a primitive can come
                # back to a pose (push down: above, press, above), so not the last match
                hits = [j for j in range(done, len(poses)) if np.linalg.norm(poses[j, :3] - tcp) < MATCH_M
                        and (poses[j, 7] > 0.5) == opened]
                if not hits:
                    out.skipped += 1
                    continue
                done = hits[0] + 1
            rest = poses[done:MAX_TRAJ + done]
            if len(rest) == 0:
                out.skipped += 1
                continue
            nxt = state["action"][k]
            if not np.allclose(nxt[:3], state["tcp_pose"][k, :3], atol=1e-4):  # `action` repeats at the end
                out.agree.append(float(np.linalg.norm(rest[0, :3] - nxt[:3])))
            inp = policy_input(cloud, max_points=self.max_points, seed=0, table_height=self.cell.table_height)
            pose = np.zeros((MAX_TRAJ, 9), np.float32)
            valid = np.zeros(MAX_TRAJ, bool)
            pose[: len(rest)], valid[: len(rest)] = rest, True
            pose[len(rest):] = rest[-1]
            out.feats.append(inp.feat.astype(np.float32))
            out.labels.append(inp.label.astype(np.int8))
            out.centroid.append(np.asarray(inp.centroid, np.float32))
            out.table.append(float(inp.table_height))
            out.action_id.append(ACTIONS.index(action))
            out.pose.append(pose)
            out.valid.append(valid)
            out.names.append(f"{ep.parent.name}/{ep.name}/k{k:02d}")
        return out


def episode_dirs(root: str | Path, variations: Sequence[str] | None = None, max_per_variation: int | None = None) -> list[Path]:
    root = Path(root)
    out = []
    for vdir in sorted((root / "episodes").iterdir()):
        if not vdir.is_dir() or (variations and vdir.name not in variations):
            continue
        eps = sorted(p for p in vdir.iterdir() if p.is_dir() and p.name.startswith("seed") and (p / "state.npz").is_file())
        out += eps[:max_per_variation] if max_per_variation else eps
    return out


def build_cache(roots: Sequence[str | Path], out: str | Path, *, cell: str = "gembench4",
                variations: Sequence[str] | None = None, max_per_variation: int | None = None,
                log: Callable[[str], None] = print, progress: bool = True) -> dict:
    """Fuse every keystep of the episodes under `roots` once and write the npz cache; returns its report."""
    reader = EpisodeReader(cell)
    eps = [e for r in roots for e in episode_dirs(r, variations, max_per_variation)]
    if not eps:
        raise FileNotFoundError(f"no episodes under {[str(r) for r in roots]}")
    acc = EpisodeSamples([], [], [], [], [], [], [], [], [])
    t0 = time.perf_counter()
    it = eps
    if progress:
        from tqdm import tqdm

        it = tqdm(eps, desc="fusing", unit="ep", dynamic_ncols=True)
    for ep in it:
        s = reader.episode(ep)
        for f in ("feats", "labels", "centroid", "table", "action_id", "pose", "valid", "names", "agree"):
            getattr(acc, f).extend(getattr(s, f))
        acc.skipped += s.skipped
    counts = np.array([len(f) for f in acc.feats], np.int64)
    agree = np.asarray(acc.agree) if acc.agree else np.zeros(1)
    report = {"episodes": len(eps), "samples": int(len(counts)), "skipped_keysteps": acc.skipped,
              "points_mean": float(counts.mean()), "points_max": int(counts.max()), "seconds": time.perf_counter() - t0,
              "replay_agreement_m": {"median": float(np.median(agree)), "p90": float(np.percentile(agree, 90)),
                                     "within_1cm": float((agree < 0.01).mean()), "n": int(len(acc.agree))},
              "actions": {a: int(np.sum(np.asarray(acc.action_id) == i)) for i, a in enumerate(ACTIONS)},
              "roots": [str(r) for r in roots]}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.npz")
    np.savez(tmp, feat=np.concatenate(acc.feats), label=np.concatenate(acc.labels),
             offset=np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64), count=counts,
             centroid=np.stack(acc.centroid), table=np.asarray(acc.table, np.float32),
             action_id=np.asarray(acc.action_id, np.int64), pose=np.stack(acc.pose), valid=np.stack(acc.valid),
             names=np.asarray(acc.names), actions=np.asarray(ACTIONS), report=np.asarray(json.dumps(report)))
    tmp.replace(out)
    log(f"cache {out}: {report['samples']} samples from {report['episodes']} episodes "
        f"({report['skipped_keysteps']} keysteps without a target), replay vs recorded next pose: median "
        f"{report['replay_agreement_m']['median'] * 1e3:.1f} mm, {report['replay_agreement_m']['within_1cm']:.0%} within 1 cm")
    return report


class PolicyCache:
    """The npz cache in memory; `sample(i)` gives (feat, label, action_id, pose, valid, centroid, table)."""

    def __init__(self, path: str | Path) -> None:
        z = np.load(path, allow_pickle=False)
        self.feat, self.label = z["feat"], z["label"].astype(np.int64)
        self.offset, self.count = z["offset"], z["count"]
        self.centroid, self.table = z["centroid"], z["table"]
        self.action_id, self.pose, self.valid = z["action_id"], z["pose"], z["valid"]
        self.names = [str(n) for n in z["names"]]
        self.actions = tuple(str(a) for a in z["actions"])
        self.report = json.loads(str(z["report"]))
        if self.actions != ACTIONS:
            raise ValueError(f"{path}: action vocabulary {self.actions} differs from {ACTIONS}")

    def __len__(self) -> int:
        return len(self.count)

    def sample(self, i: int):
        o, n = int(self.offset[i]), int(self.count[i])
        return (self.feat[o:o + n], self.label[o:o + n], int(self.action_id[i]), self.pose[i], self.valid[i],
                self.centroid[i], float(self.table[i]))


def main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m train.policy_data", description="fuse a dataset's keysteps into the policy cache")
    p.add_argument("roots", nargs="+", type=Path, help="gondola-rt data build folders")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--cell", default="gembench4")
    p.add_argument("--variations", default=None, help="comma-separated subset")
    p.add_argument("--max-per-variation", type=int, default=None)
    a = p.parse_args(argv)
    build_cache(a.roots, a.out, cell=a.cell, variations=a.variations.split(",") if a.variations else None,
                max_per_variation=a.max_per_variation)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
