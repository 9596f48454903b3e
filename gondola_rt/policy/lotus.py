"""The learned 3D-LOTUS++ motion policy on ONNX Runtime (docs/policy.md §3). No torch.

`LotusPolicy(bundle)` loads the bundle's `policy` graph and the action vocabulary's CLIP token
embeddings, checks their sha256 first, and implements `Policy.predict(action, cloud) -> KeyPoses`:
the cloud's points (at most `max_points`, a seeded sample otherwise), centred with the height
feature; the PTv3 index tensors from the Rust core (`_core.ptv3_indices`) with the serialisation
orders drawn from a seeded generator; one ORT run per view (the manifest's `policy.views`, turns of
the cloud about the vertical, merged; one unturned view is 3D-LOTUS++'s single run); the decoding of
3D-LOTUS++'s `RobotPipeline.predict` (per-axis argmax, Euler bins, sigmoid, centroid, z clamp).

`release` is not a network action in 3D-LOTUS++ (its pipeline sends the current pose with the gripper
open): here it is the last executed pose with open = stop = 1, or, before any pose ran, the
`GeometricPolicy` release from the gripper points. The loop's feedback hooks tell the policy which
poses ran.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import BundleError, PolicyError
from gondola_rt.labels import Label
from gondola_rt.bundle import FORMAT, MANIFEST, session_options, sha256_file
from gondola_rt.bundle.memory import check_fits
from gondola_rt.interfaces import KeyPoses
from gondola_rt.policy.protocol import GroundingError
from gondola_rt.util.fields import field_of
from gondola_rt.policy.geometric import GeometricPolicy

GRAPH = "policy"
ORDER_NAMES = ("z", "z-trans", "hilbert", "hilbert-trans")
OUTPUT_NAMES = ("pos_logits", "rot_logits", "open_logit", "stop_logit")
# labels an action needs (strict grounding); the network itself runs on any label mix
NEEDS: dict[str, tuple[int, ...]] = {
    "grasp": (Label.OBJECT,), "push down": (Label.OBJECT,), "push forward": (Label.OBJECT, Label.LOCATION),
    "move grasped object": (Label.LOCATION,),
}
LABEL_NAMES = {Label.OBJECT: "object (label 2)", Label.LOCATION: "target location (label 3)"}
# The frame the network sees the centred cloud in. `base`: the robot base's axes (3D-LOTUS++'s).
# `bearing`: turned about the vertical so that the action's grounded points lie straight ahead of
# the base (`bearing_turn_deg`); the poses are turned back. The cell's objects face the base, so in
# that frame a drawer's or a handle's yaw barely varies, and the network need not read it off the
# shape of a cabinet seen from any bearing.
FRAMES = ("base", "bearing")


def bearing_turn_deg(feat: NDArray, label: NDArray, centroid: NDArray) -> float:
    """The turn (degrees, about the vertical through the centroid) that brings the action's grounded
    points straight ahead of the base: minus the base-frame bearing of the object points' mean
    (label 2), else the target location's (label 3), else the whole cloud's. `feat[:, :3]` is
    `xyz - centroid` (`policy_input`)."""
    label = np.asarray(label).reshape(-1)
    for lab in (Label.OBJECT, Label.LOCATION):
        sel = label == lab
        if sel.any():
            break
    else:
        sel = np.ones(len(label), bool)
    xy = np.asarray(feat, np.float64)[sel, :2].mean(axis=0) + np.asarray(centroid, np.float64)[:2]
    return -math.degrees(math.atan2(xy[1], xy[0]))


def frame_turn_deg(frame: str, feat: NDArray, label: NDArray, centroid: NDArray) -> float:
    """The turn (degrees) into input frame `frame` (FRAMES) of a centred cloud; 0 for `base`."""
    return bearing_turn_deg(feat, label, centroid) if frame == "bearing" else 0.0


def views_problem(views: Sequence[float]) -> str | None:
    """Why `views` (turns in degrees) is not usable, or None."""
    v = list(views)
    if not v:
        return "expected one or more turns in degrees, got none"
    if not all(isinstance(x, (int, float)) and math.isfinite(x) and abs(x) <= 180 for x in v):
        return f"expected turns in degrees within ±180, got {v}"
    if len(set(v)) != len(v):
        return f"each turn once, got {v}"
    return None


def turn_feat(feat: NDArray[np.float32], deg: float) -> NDArray[np.float32]:
    """The centred cloud `feat` turned by `deg` degrees about the vertical (a copy; z and the height
    feature unchanged)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    out = np.array(feat, np.float32, copy=True)
    x, y = np.asarray(feat[:, 0], np.float64), np.asarray(feat[:, 1], np.float64)
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    return out


def turn_poses_back(poses: NDArray[np.float32], centroid: NDArray, deg: float) -> NDArray[np.float32]:
    """Decoded (T, 9) poses of a cloud turned by `deg` about the vertical through `centroid`, in the
    unturned frame (in place, returned)."""
    c, s = math.cos(math.radians(-deg)), math.sin(math.radians(-deg))
    dx = poses[:, 0].astype(np.float64) - centroid[0]
    dy = poses[:, 1].astype(np.float64) - centroid[1]
    poses[:, 0] = centroid[0] + c * dx - s * dy
    poses[:, 1] = centroid[1] + s * dx + c * dy
    poses[:, 3:7] = quat_mul(quat_about_z(-deg), poses[:, 3:7])
    return poses


class PolicyBundleError(PolicyError, BundleError):
    """The bundle has no usable policy; the message names the file or manifest field."""


@dataclass(frozen=True)
class PolicySpec:
    """The manifest's `policy` section: what the index computation and the decoding need."""

    num_stages: int
    patch_size: tuple[int, ...]
    grid_size: float
    stem_kernel: int
    kernel: int
    max_points: int
    pos_bins: int
    pos_bin_size: float
    euler_resolution: int
    max_traj_len: int
    frame: str = "base"  # the frame the network sees the cloud in (FRAMES)
    views: tuple[float, ...] = (0.0,)  # the turns (degrees) LotusPolicy runs by default (`views_problem`)

    @classmethod
    def from_manifest(cls, d: Mapping[str, Any], where: str) -> "PolicySpec":
        try:
            spec = cls(num_stages=int(d["num_stages"]), patch_size=tuple(int(v) for v in d["patch_size"]),
                       grid_size=float(d["grid_size"]), stem_kernel=int(d["stem_kernel"]), kernel=int(d["kernel"]),
                       max_points=int(d["max_points"]), pos_bins=int(d["pos_bins"]),
                       pos_bin_size=float(d["pos_bin_size"]), euler_resolution=int(d["euler_resolution"]),
                       max_traj_len=int(d["max_traj_len"]), frame=str(d.get("frame", "base")),
                       views=tuple(float(v) for v in d.get("views", (0.0,))))
        except KeyError as e:
            raise PolicyBundleError(f"{where}: policy.{e.args[0]}: missing") from None
        except (TypeError, ValueError) as e:
            raise PolicyBundleError(f"{where}: policy: {e}") from None
        if len(spec.patch_size) != spec.num_stages:
            raise PolicyBundleError(f"{where}: policy.patch_size has {len(spec.patch_size)} entries for "
                                    f"{spec.num_stages} stages")
        if spec.frame not in FRAMES:
            raise PolicyBundleError(f"{where}: policy.frame: expected one of {list(FRAMES)}, got {spec.frame!r}")
        why = views_problem(spec.views)
        if why:
            raise PolicyBundleError(f"{where}: policy.views: {why}")
        if list(d.get("orders", ORDER_NAMES)) != list(ORDER_NAMES):
            raise PolicyBundleError(f"{where}: policy.orders must be {list(ORDER_NAMES)}, got {d.get('orders')}")
        return spec

    def index_names(self) -> list[str]:
        """The graph's index inputs (all int32, docs/policy.md §1): each block conv as its rule book."""
        names = ["stem_nbr", "vox_members"]
        for s in range(self.num_stages):
            names += [f"conv_in{s}", f"conv_out{s}", f"conv_off{s}", f"attn{s}", f"attn_inv{s}"]
            names += [f"pool{s}", f"unpool{s}"] if s else []
        return names


# ---------------------------------------------------------------------------------------------
# decoding


def euler_xyz_to_quat(deg: NDArray) -> NDArray[np.float64]:
    """Extrinsic x-y-z Euler angles in degrees (..., 3) -> quaternion xyzw (R = Rz Ry Rx), as
    scipy's `Rotation.from_euler("xyz", deg, degrees=True).as_quat()`."""
    half = np.deg2rad(np.asarray(deg, np.float64)) / 2
    cx, cy, cz = np.cos(half[..., 0]), np.cos(half[..., 1]), np.cos(half[..., 2])
    sx, sy, sz = np.sin(half[..., 0]), np.sin(half[..., 1]), np.sin(half[..., 2])
    q = np.stack([sx * cy * cz - cx * sy * sz, cx * sy * cz + sx * cy * sz,
                  cx * cy * sz - sx * sy * cz, cx * cy * cz + sx * sy * sz], axis=-1)
    return q  # the product qz·qy·qx itself, no sign canonicalisation (as scipy's as_quat())


def decode(outputs: Sequence[NDArray], coord: NDArray[np.float32], centroid: NDArray, table_height: float,
           spec: PolicySpec) -> dict[str, NDArray]:
    """Graph outputs -> {'pos_index' (T,3) flat point·bin argmax, 'euler_index' (T,3), 'poses' (T,9) float32}."""
    pos, rot, open_l, stop_l = (np.asarray(o) for o in outputs)
    t, _, n, nb = pos.shape
    idx = pos.reshape(t, 3, n * nb).argmax(axis=2)  # first maximum, as np.argmax of the softmax
    point, b = idx // nb, idx % nb
    xyz = coord.astype(np.float64)[point, np.arange(3)[None, :]] + (b - spec.pos_bins) * spec.pos_bin_size
    xyz += np.asarray(centroid, np.float64)
    xyz[:, 2] = np.maximum(xyz[:, 2], table_height + 0.005)
    euler_idx = rot.argmax(axis=1)
    quat = euler_xyz_to_quat(euler_idx * spec.euler_resolution - 180.0)
    with np.errstate(over="ignore"):
        opened = 1.0 / (1.0 + np.exp(-open_l.astype(np.float64)))
        stop = 1.0 / (1.0 + np.exp(-stop_l.astype(np.float64)))
    poses = np.concatenate([xyz, quat, opened[:, None], stop[:, None]], axis=1).astype(np.float32)
    return {"pos_index": idx, "euler_index": euler_idx, "poses": poses}


# ---------------------------------------------------------------------------------------------
# the bundle's policy part


def _checked(root: Path, entry: Mapping[str, Any], field_path: str) -> Path:
    try:
        name, sha = str(entry["file"]), str(entry["sha256"])
    except (KeyError, TypeError):
        raise PolicyBundleError(f"{root / MANIFEST}: {field_path}: needs 'file' and 'sha256'") from None
    path = root / name
    if Path(name).is_absolute() or ".." in Path(name).parts:
        raise PolicyBundleError(f"{root / MANIFEST}: {field_path}.file {name!r} must be a file inside the bundle")
    if not path.is_file():
        raise PolicyBundleError(f"{path}: missing (listed in {MANIFEST} {field_path})")
    got = sha256_file(path)
    if got != sha:
        raise PolicyBundleError(f"{path}: sha256 {got} does not match {MANIFEST} {field_path}.sha256 {sha}")
    return path


@dataclass
class PolicyBundle:
    path: Path
    spec: PolicySpec
    graph_file: Path
    text: dict[str, NDArray[np.float32]]  # action name -> (L, D) CLIP token embeddings
    text_dim: int
    external_data: tuple[Path, ...] = ()  # the graph's listed external data files

    @classmethod
    def read(cls, path: str | Path) -> "PolicyBundle":
        root = Path(path)
        mpath = root / MANIFEST
        if not mpath.is_file():
            raise PolicyBundleError(f"{root}: not a model bundle (no {MANIFEST})")
        try:
            m = json.loads(mpath.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise PolicyBundleError(f"{mpath}: not valid JSON ({e})") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise PolicyBundleError(f"{mpath}: format is not {FORMAT!r}")
        graph = (m.get("graphs") or {}).get(GRAPH)
        section = m.get("policy")
        if graph is None or section is None:
            raise PolicyBundleError(f"{mpath}: no policy in this bundle (graphs.policy and policy are missing; "
                                    "export one with export/lotus/export_policy.py --policy CKPT)")
        spec = PolicySpec.from_manifest(section, str(mpath))
        graph_file = _checked(root, graph, "graphs.policy")
        external = tuple(_checked(root, extra, f"graphs.policy.external_data[{k}]")
                         for k, extra in enumerate(graph.get("external_data") or []))
        text_d = section.get("text") or {}
        text_file = _checked(root, text_d, "policy.text")
        try:
            embeds = np.load(text_file, allow_pickle=False)
        except ValueError as e:
            raise PolicyBundleError(f"{text_file}: not a numpy array file ({e})") from None
        if embeds.dtype != np.float32 or embeds.ndim != 2:
            raise PolicyBundleError(f"{text_file}: expected a float32 (ΣL, D) array, got {embeds.dtype} {embeds.shape}")
        text: dict[str, NDArray[np.float32]] = {}
        for k, a in enumerate(text_d.get("actions") or []):
            try:
                name, off, length = str(a["name"]), int(a["offset"]), int(a["length"])
            except (KeyError, TypeError, ValueError):
                raise PolicyBundleError(f"{mpath}: policy.text.actions[{k}]: needs name, offset, length") from None
            if length < 1 or off < 0 or off + length > len(embeds):
                raise PolicyBundleError(f"{mpath}: policy.text.actions[{k}] ({name!r}): rows {off}..{off + length} "
                                        f"outside the {len(embeds)} rows of {text_file.name}")
            text[name] = np.ascontiguousarray(embeds[off : off + length])
        if not text:
            raise PolicyBundleError(f"{mpath}: policy.text.actions: empty")
        return cls(root, spec, graph_file, text, int(embeds.shape[1]), external)


# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PolicyInput:
    feat: NDArray[np.float32]  # (N, 4)
    label: NDArray[np.int64]  # (N,)
    centroid: NDArray[np.float32]  # (3,)
    table_height: float
    sampled: bool  # the cloud had more than max_points points


def policy_input(cloud: Any, *, max_points: int, seed: int = 0, table_height: float = 0.0) -> PolicyInput:
    """The network's input from the fused cloud (3D-LOTUS++'s prepare_motion_planner_input): at most
    `max_points` points (a `seed`ed sample beyond), `feat = [xyz - centroid, z - table]` with the table
    height from the cloud's own features when present, else `table_height`. The runtime and the
    training data (train/policy_data.py) both build the policy input here."""
    from gondola_rt import _core

    xyz, label = field_of(cloud, "xyz"), field_of(cloud, "label")
    if xyz is None or label is None:
        raise GroundingError(f"cloud {type(cloud).__name__} has no xyz/label arrays")
    xyz = np.asarray(xyz)
    label = np.asarray(label).reshape(-1)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PolicyError(f"cloud.xyz: expected (N,3), got shape {xyz.shape}")
    if len(label) != len(xyz):
        raise PolicyError(f"cloud.label: {len(label)} labels for {len(xyz)} points")
    if len(xyz) == 0:
        raise GroundingError("the fused cloud is empty: no points for the motion policy")
    xyz = np.ascontiguousarray(xyz, np.float32)
    if not np.isfinite(xyz).all():
        bad = int(np.argwhere(~np.isfinite(xyz))[0, 0])
        raise PolicyError(f"cloud.xyz: non-finite coordinates (first at point {bad}: {xyz[bad].tolist()})")
    if label.size and (label.min() < 0 or label.max() > 3):
        raise PolicyError(f"cloud.label: values must be 0..3 (obstacle, robot, object, target), got "
                          f"{sorted(set(np.unique(label).tolist()) - {0, 1, 2, 3})}")
    table = float(table_height)
    feats = field_of(cloud, "features")
    if feats is not None:
        f = np.asarray(feats)
        if f.shape == (len(xyz), 4):
            if not np.isfinite(f).all():
                raise PolicyError("cloud.features: non-finite values")
            table = float(np.median(xyz[:, 2].astype(np.float64) - f[:, 3]))  # features[:, 3] = z - table
    sampled = len(xyz) > max_points
    if sampled:
        keep = _core.sample_indices(len(xyz), max_points, seed).astype(np.int64)
        xyz, label = np.ascontiguousarray(xyz[keep]), label[keep]
    feat, centroid = _core.policy_features(xyz, table)
    return PolicyInput(feat, label.astype(np.int64), centroid, table, sampled)


REACHED_M = 0.02  # LotusPolicy's `reached`: two 1 cm position bins, the spread of one pose between calls
VIEW_AGREE_DEG = 45.0  # a view's rotation further than this from the unturned view's is left out of the mean


def quat_about_z(deg: float) -> NDArray[np.float64]:
    """The rotation by `deg` degrees about +z as a quaternion xyzw."""
    half = math.radians(deg) / 2
    return np.array([0.0, 0.0, math.sin(half), math.cos(half)])


def quat_mul(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Hamilton product a·b of quaternions xyzw, broadcast over leading axes."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, np.float64), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, np.float64), -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def merge_views(views: Sequence[NDArray[np.float32]], reference: int) -> NDArray[np.float32]:
    """One (T, 9) pose array from the same prediction made in several views (poses already in the
    base frame): the per-axis median position, the normalised mean of the quaternions that lie
    within `VIEW_AGREE_DEG` of the `reference` view's (signs aligned to it, so q and -q agree), and
    the mean open and stop probabilities. A view that flipped to another rotation mode (a cube's
    90° symmetry) would drag a plain mean between modes, hence the agreement filter."""
    stack = np.stack([np.asarray(v, np.float64) for v in views])  # (V, T, 9)
    out = np.empty(stack.shape[1:], np.float64)
    out[:, :3] = np.median(stack[:, :, :3], axis=0)
    q = stack[:, :, 3:7]
    ref = q[reference]
    dots = np.einsum("vtc,tc->vt", q, ref)
    q = q * np.where(dots < 0, -1.0, 1.0)[..., None]
    agree = 2 * np.degrees(np.arccos(np.clip(np.abs(dots), 0.0, 1.0))) <= VIEW_AGREE_DEG
    mean = (q * agree[..., None]).sum(axis=0)  # the reference view always agrees with itself
    out[:, 3:7] = mean / np.linalg.norm(mean, axis=1, keepdims=True)
    out[:, 7:] = stack[:, :, 7:].mean(axis=0)
    return out.astype(np.float32)


class LotusPolicy:
    """`Policy` over the bundle's `policy` graph. `orders`: the serialisation order per stage
    (0 z, 1 z-trans, 2 hilbert, 3 hilbert-trans), or None to draw them i.i.d. uniform per call from
    `numpy.random.default_rng(seed)` as the original's randperms do. `floor`: the lowest TCP z the
    loop's safety envelope accepts (`SafetyEnvelope.floor`); a predicted z below it is raised to
    it, as the geometric policy raises its own poses. Without it only the decoding's table + 5 mm
    applies (3D-LOTUS++'s), and a grasp the network puts a few mm under the envelope's floor is
    refused on every call of an unchanged scene. `reached`: leading predicted poses within this
    distance (metres) of the last executed pose, with the same gripper state and no stop, are
    dropped (at least one pose is kept). The network is stateless: standing at a primitive's first
    pose it predicts that pose again, and at AC=1 the loop would execute that null move on every
    call. Two position bins by default; None keeps every pose. `views`: turns (degrees) of the
    cloud about the vertical through its centroid, each one network run; every view's poses are
    turned back and merged (`merge_views`). The training augments with such turns, so each view is
    an equally valid question, and their median and mean cancel part of the per-run error of the
    Euler bins and the heatmap argmax. One view (0) is the original's single run; None takes the
    manifest's `policy.views` (one view when absent)."""

    def __init__(self, bundle: str | Path, *, table_height: float = 0.0, seed: int = 0,
                 orders: Sequence[int] | None = None, strict_grounding: bool = True, num_threads: int | None = None,
                 providers: Sequence[str] | None = None, fallback: GeometricPolicy | None = None,
                 floor: float | None = None, reached: float | None = REACHED_M,
                 views: Sequence[float] | None = None) -> None:
        import onnxruntime as ort

        if reached is not None and not (math.isfinite(reached) and reached > 0):
            raise PolicyError(f"reached: expected a positive distance in metres or None, got {reached}")
        self.reached = None if reached is None else float(reached)
        if views is not None:
            why = views_problem([float(v) for v in views])
            if why:
                raise PolicyError(f"views: {why}")

        self.floor: np.float32 | None = None
        if floor is not None:
            if not math.isfinite(floor):
                raise PolicyError(f"floor: expected a finite height in metres, got {floor}")
            f = np.float32(floor)  # the float32 poses must not round below the envelope's float64 floor
            self.floor = f if float(f) >= floor else np.nextafter(f, np.float32(np.inf))
        self.bundle = PolicyBundle.read(bundle)
        self.spec = self.bundle.spec
        self.views = self.spec.views if views is None else tuple(float(v) for v in views)
        self.table_height = float(table_height)
        self.seed = int(seed)
        self.strict_grounding = strict_grounding
        if orders is not None:
            orders = [int(o) for o in orders]
            if len(orders) != self.spec.num_stages or not all(0 <= o < 4 for o in orders):
                raise PolicyError(f"orders: expected {self.spec.num_stages} values in 0..3, got {orders}")
        self.orders = orders
        check_fits(self.bundle.path, [("policy", [self.bundle.graph_file, *self.bundle.external_data])],
                   error=PolicyBundleError)
        so = session_options(num_threads or None, what="LotusPolicy num_threads")
        try:
            self.session = ort.InferenceSession(str(self.bundle.graph_file), sess_options=so,
                                                providers=list(providers or ["CPUExecutionProvider"]))
        except Exception as e:
            raise PolicyBundleError(f"{self.bundle.graph_file}: onnxruntime cannot load it: {e}") from None
        want = ["feat", "label", "txt_embeds"] + self.spec.index_names()
        got = [i.name for i in self.session.get_inputs()]
        if got != want:
            raise PolicyBundleError(f"{self.bundle.graph_file}: graph inputs {got} differ from the contract {want} "
                                    "(a policy exported before the int32 rule-book inputs: export it again)")
        types = {i.name: i.type for i in self.session.get_inputs()}
        bad = [n for n in self.spec.index_names() if types[n] != "tensor(int32)"]
        if bad:
            raise PolicyBundleError(f"{self.bundle.graph_file}: index inputs {bad} are not int32 "
                                    f"({types[bad[0]]}); export the policy again")
        outs = [o.name for o in self.session.get_outputs()]
        if outs != list(OUTPUT_NAMES):
            raise PolicyBundleError(f"{self.bundle.graph_file}: graph outputs {outs} differ from {list(OUTPUT_NAMES)}")
        self.fallback = fallback or GeometricPolicy(table_height=table_height)  # release before any executed pose
        self.last_timings_ms: dict[str, float] = {}
        self.last_decoded: dict[str, NDArray] = {}
        self.reset()

    @property
    def actions(self) -> tuple[str, ...]:
        return tuple(self.bundle.text) + ("release",)

    # -- PolicyFeedback ---------------------------------------------------------------------------
    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._last_pose: NDArray[np.float64] | None = None  # last executed [x y z qx qy qz qw]
        self._last_open: bool | None = None  # the gripper state of the last executed pose
        self._last_poses: NDArray[np.float32] | None = None  # the last prediction
        self._from_fallback = False
        self.fallback.reset()

    def on_plan(self, plan_text: str) -> None:
        self.fallback.on_plan(plan_text)

    def on_executed(self, num_executed: int, completed: bool) -> None:
        if num_executed > 0 and self._last_poses is not None:
            row = self._last_poses[min(num_executed, len(self._last_poses)) - 1]
            self._last_pose, self._last_open = row[:7].astype(np.float64), bool(row[7] >= 0.5)
        if self._from_fallback:
            self.fallback.on_executed(num_executed, completed)

    def _first_move(self, poses: NDArray[np.float32]) -> int:
        """Index of the first pose that is not the last executed one (see `reached`)."""
        assert self._last_pose is not None and self.reached is not None
        near = np.linalg.norm(poses[:, :3].astype(np.float64) - self._last_pose[:3], axis=1) <= self.reached
        same = near & ((poses[:, 7] >= 0.5) == self._last_open) & (poses[:, 8] < 0.5)
        k = 0
        while k < len(poses) - 1 and same[k]:
            k += 1
        return k

    # -- Policy -----------------------------------------------------------------------------------
    def prepare(self, cloud: Any) -> PolicyInput:
        """The network's input from the fused cloud (3D-LOTUS++'s prepare_motion_planner_input)."""
        return policy_input(cloud, max_points=self.spec.max_points, seed=self.seed, table_height=self.table_height)

    def predict(self, action: str, cloud: Any) -> KeyPoses:
        if action == "release":
            if self._last_pose is not None:
                poses = np.concatenate([self._last_pose, [1.0, 1.0]])[None, :].astype(np.float32)
                self._from_fallback = False
            else:
                poses = self.fallback.predict(action, cloud).poses
                self._from_fallback = True
            self._last_poses = poses
            return KeyPoses(poses.copy())
        text = self.bundle.text.get(action)
        if text is None:
            raise PolicyError(f"unknown action {action!r} for the learned policy (known: {', '.join(self.actions)})")
        self._from_fallback = False
        t0 = time.perf_counter()
        inp = self.prepare(cloud)
        if self.strict_grounding:
            for lab in NEEDS.get(action, ()):
                if not (inp.label == lab).any():
                    counts = {int(k): int(v) for k, v in zip(*np.unique(inp.label, return_counts=True))}
                    raise GroundingError(f"{action!r} needs {LABEL_NAMES[lab]} points but the cloud has none "
                                         f"(label counts {counts})")
        t1 = time.perf_counter()
        spent = {"indices": 0.0, "graph": 0.0}
        base = frame_turn_deg(self.spec.frame, inp.feat, inp.label, inp.centroid)
        decoded = [self._run_view(inp, text, base + turn, spent) for turn in self.views]
        t3 = time.perf_counter()
        ref = min(range(len(self.views)), key=lambda i: abs(self.views[i]))
        dec = dict(decoded[ref])
        if len(decoded) > 1:
            dec["poses"] = merge_views([d["poses"] for d in decoded], ref)
            dec["view_poses"] = np.stack([d["poses"] for d in decoded])
        if self.floor is not None:
            dec["poses"][:, 2] = np.maximum(dec["poses"][:, 2], self.floor)
        poses = dec["poses"]
        if self.reached is not None and self._last_pose is not None:
            poses = poses[self._first_move(poses):]
        t4 = time.perf_counter()
        self.last_decoded = dec  # every decoded step, before `reached`
        self.last_timings_ms = {"prepare": (t1 - t0) * 1e3, "indices": spent["indices"] * 1e3,
                                "graph": spent["graph"] * 1e3,
                                "decode": (t4 - t1 - spent["indices"] - spent["graph"]) * 1e3,
                                "total": (t4 - t0) * 1e3}
        self._last_poses = poses
        return KeyPoses(poses)

    def _run_view(self, inp: PolicyInput, text: NDArray, turn: float, spent: dict[str, float]) -> dict[str, NDArray]:
        """One network run on the cloud turned by `turn` degrees about the vertical through its
        centroid; the decoded poses are turned back into the base frame. Adds the index and graph
        seconds to `spent`."""
        from gondola_rt import _core

        orders = self.orders if self.orders is not None else self._rng.integers(0, 4, self.spec.num_stages).tolist()
        feat = turn_feat(inp.feat, turn) if turn else inp.feat
        t0 = time.perf_counter()
        coord = np.ascontiguousarray(feat[:, :3])
        idx = _core.ptv3_indices(coord, orders, list(self.spec.patch_size), grid_size=self.spec.grid_size,
                                 stem_kernel=self.spec.stem_kernel, kernel=self.spec.kernel)
        t1 = time.perf_counter()
        feeds = {"feat": feat, "label": inp.label, "txt_embeds": text}
        feeds.update({k: idx[k] for k in self.spec.index_names()})
        outputs = self.session.run(list(OUTPUT_NAMES), feeds)
        spent["indices"] += t1 - t0
        spent["graph"] += time.perf_counter() - t1
        dec = decode(outputs, coord, inp.centroid, inp.table_height, self.spec) | {"orders": np.asarray(orders)}
        if turn:
            turn_poses_back(dec["poses"], inp.centroid, turn)
        return dec


__all__ = ["LotusPolicy", "PolicyBundle", "PolicyBundleError", "PolicyInput", "PolicySpec", "decode",
           "FRAMES", "bearing_turn_deg", "euler_xyz_to_quat", "frame_turn_deg", "merge_views", "policy_input", "views_problem", "quat_about_z",
           "quat_mul", "turn_feat", "turn_poses_back"]
