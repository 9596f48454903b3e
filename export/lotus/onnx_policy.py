"""The `policy` graph: ONNX export, int8 quantisation, parity against torch, and its bundle entries.

Export is torch.onnx's TorchScript path (`dynamo=False`, as the planner graphs), every index tensor
a graph input with named dynamic axes (docs/policy.md §1). int8 is onnxruntime's dynamic QInt8 on
MatMul weights; the exporter writes `nn.Linear` on 2-D inputs as Gemm, which the dynamic quantiser
skips, so Gemm nodes with constant weights are rewritten as MatMul + Add first.

Parity (`policy_parity`): on synthetic tabletop clouds of several sizes and label sets, the ONNX
outputs against torch fp32 (max abs difference relative to the logits' scale) and the decoded
decisions (per-axis position argmax, Euler bins): a flipped argmax counts as explained only when
torch's own top-2 margin there is below the observed logit difference, else it is a failure.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import onnx
import torch
from onnx import helper, numpy_helper

from export.lotus.clouds import Cloud, tabletop
from export.lotus.model import OUTPUT_NAMES, MotionPlannerPTV3CA, decode, index_names, input_names, top2_margin

GRAPH = "policy"


class PolicyExportError(RuntimeError):
    """The policy graph could not be exported, quantised or checked; the message says which step."""


# ---------------------------------------------------------------------------------------------
# inputs


def policy_inputs(model: MotionPlannerPTV3CA, cloud: Cloud, txt: np.ndarray, orders: Sequence[int]) -> dict[str, np.ndarray]:
    """The graph's feeds for one cloud (indices from the Rust core, as the runtime computes them): every
    index tensor, the dense conv tables (the torch definition's) and their rule books (the graph's)."""
    from gondola_rt import _core

    cfg = model.config
    feat, _ = cloud.features()
    idx = _core.ptv3_indices(np.ascontiguousarray(feat[:, :3]), list(orders), list(cfg.ptv3.enc_patch_size),
                             grid_size=cfg.action.voxel_size, dense_conv=True)
    feeds = {"feat": feat, "label": cloud.label.astype(np.int64), "txt_embeds": np.ascontiguousarray(txt, np.float32)}
    s_count = model.num_stages
    feeds.update({k: idx[k] for k in dict.fromkeys(index_names(s_count) + index_names(s_count, rule_books=True))})
    return feeds


def dynamic_axes(num_stages: int, rule_books: bool = True) -> dict[str, dict[int, str]]:
    ax: dict[str, dict[int, str]] = {"feat": {0: "N"}, "label": {0: "N"}, "txt_embeds": {0: "L"},
                                     "stem_nbr": {0: "N"}, "vox_members": {0: "V", 1: "M"}}
    for s in range(num_stages):
        n = "N" if s == 0 else f"N{s}"
        if rule_books:  # conv_off{s} is (k³ + 1,)
            ax[f"conv_in{s}"] = ax[f"conv_out{s}"] = {0: f"H{s}"}
        else:
            ax[f"conv{s}"] = {0: n}
        ax[f"attn{s}"] = {0: f"P{s}", 1: f"K{s}"}
        ax[f"attn_inv{s}"] = {0: n}
        if s > 0:
            ax[f"pool{s}"] = {0: n, 1: f"M{s}"}
            ax[f"unpool{s}"] = {0: "N" if s == 1 else f"N{s - 1}"}
    ax["pos_logits"] = {2: "N"}
    return ax


def example_feeds(model: MotionPlannerPTV3CA, txt: np.ndarray) -> dict[str, np.ndarray]:
    """A cloud whose every dynamic axis is >= 2 (a traced size of 1 could be specialised)."""
    cfg = model.config
    s_count = model.num_stages
    orders = ([0, 1, 2, 3] * s_count)[:s_count]
    for n in (600, 900, 1500, 3000):
        feeds = policy_inputs(model, tabletop(n, seed=1), txt, orders)
        dims = [d for k, v in feeds.items() for i, d in enumerate(v.shape)
                if k != "label" and not (k.startswith("attn") and not k.startswith("attn_inv") and i == 0)]
        if min(dims) >= 2 and feeds["attn0"].shape[0] >= 2:  # P_s of deep stages may be 1
            return feeds
    raise PolicyExportError(f"no example cloud gives every dynamic axis >= 2 for {cfg.ptv3.enc_patch_size}")


# ---------------------------------------------------------------------------------------------
# export


def export_onnx(model: MotionPlannerPTV3CA, path: Path, txt: np.ndarray, opset: int = 18,
                fold_label_stem: bool = True, rule_books: bool = True) -> Path:
    """torch -> fp32 `path` (weights inline; the released model is 275 MB, under protobuf's 2 GB).
    The graph uses the label-folded stem (`export.lotus.ptv3.Embedding`) and the block convs' rule
    books (`export.lotus.ptv3.SubMConv3d`); parity checks compare it with the dense, unfolded torch
    forward, the original's arithmetic."""
    model = model.eval()
    feeds = example_feeds(model, txt)
    names = input_names(model.num_stages, rule_books)
    args = tuple(torch.from_numpy(feeds[k]) for k in names)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    saved = model.fold_label_stem, model.rule_books, model.stem_weight_const
    model.fold_label_stem, model.rule_books = fold_label_stem, rule_books
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        if fold_label_stem:  # computed here, so the graph holds the folded weight, not the Einsum making it
            model.stem_weight_const = model.folded_stem_weight().detach().clone()
        try:
            torch.onnx.export(model, args, str(path), input_names=names, output_names=list(OUTPUT_NAMES),
                              dynamic_axes=dynamic_axes(model.num_stages, rule_books), opset_version=opset,
                              dynamo=False, do_constant_folding=True)
        except Exception as e:
            raise PolicyExportError(f"policy: torch.onnx export failed: {type(e).__name__}: {e}") from e
        finally:
            model.fold_label_stem, model.rule_books, model.stem_weight_const = saved
    return path


def gemm_to_matmul(model: onnx.ModelProto) -> int:
    """Gemm(A, W, b) with a constant W (transB 0/1, alpha = beta = 1) -> MatMul(A, Wᵀ?) + Add(b)."""
    inits = {i.name: i for i in model.graph.initializer}
    nodes, changed = [], 0
    for node in model.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        ok = (node.op_type == "Gemm" and len(node.input) >= 2 and node.input[1] in inits
              and attrs.get("transA", 0) == 0 and attrs.get("alpha", 1.0) == 1.0 and attrs.get("beta", 1.0) == 1.0)
        if not ok:
            nodes.append(node)
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        wname = f"{node.input[1]}_kn"
        model.graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), wname))
        out = node.output[0]
        if len(node.input) >= 3 and node.input[2]:
            mm = f"{out}_mm"
            nodes.append(helper.make_node("MatMul", [node.input[0], wname], [mm], name=f"{node.name}_matmul"))
            nodes.append(helper.make_node("Add", [mm, node.input[2]], [out], name=f"{node.name}_bias"))
        else:
            nodes.append(helper.make_node("MatMul", [node.input[0], wname], [out], name=f"{node.name}_matmul"))
        changed += 1
    del model.graph.node[:]
    model.graph.node.extend(nodes)
    used = {i for n in model.graph.node for i in n.input}
    keep = [i for i in model.graph.initializer if i.name in used]
    del model.graph.initializer[:]
    model.graph.initializer.extend(keep)
    return changed


def quantize_int8(src: Path, dst: Path) -> dict[str, int]:
    """Dynamic int8 of every constant-weight MatMul (7-bit weights, see export.quantize); returns the op
    counts (MatMulInteger > 0 or error)."""
    import tempfile

    from export.quantize import check_int8_weights, op_counts, quantize_dynamic_int8

    model = onnx.load(str(src))
    gemm_to_matmul(model)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "matmul.onnx"
        onnx.save_model(model, str(pre))
        quantize_dynamic_int8(pre, dst)
    quantized = onnx.load(str(dst))
    ops = op_counts(quantized)
    if not ops.get("MatMulInteger"):
        raise PolicyExportError(f"policy: int8 quantisation produced no MatMulInteger ({ops.get('MatMul', 0)} MatMul left)")
    check_int8_weights("policy", quantized)
    return ops


def session(path: Path, threads: int | None = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    if threads:
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def run_session(sess, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    want = {i.name for i in sess.get_inputs()}
    return sess.run(list(OUTPUT_NAMES), {k: v for k, v in feeds.items() if k in want})


def run_torch(model: MotionPlannerPTV3CA, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
    with torch.no_grad():
        out = model(*[torch.from_numpy(feeds[k]) for k in model.input_names])
    return [o.numpy() for o in out]


# ---------------------------------------------------------------------------------------------
# parity


@dataclass
class CaseResult:
    case: str
    precision: str
    n: int
    labels: list[int]
    max_abs: dict[str, float]
    rel: float  # max abs over all outputs / max |logit| of torch
    pos_flips: int
    pos_unexplained: int
    rot_flips: int
    rot_unexplained: int
    poses_max_abs: float  # decoded (T, 9) poses, ORT vs torch

    @property
    def ok(self) -> bool:
        return self.pos_unexplained == 0 and self.rot_unexplained == 0


@dataclass
class PolicyParity:
    tolerance_rel: dict[str, float]
    cases: list[CaseResult] = field(default_factory=list)

    @property
    def failures(self) -> list[str]:
        out = []
        for c in self.cases:
            tol = self.tolerance_rel[c.precision]
            if c.rel > tol:
                out.append(f"{c.case} [{c.precision}]: logits differ by {c.rel:.2e} of their scale (tolerance {tol:.0e})")
            if not c.ok:
                out.append(f"{c.case} [{c.precision}]: {c.pos_unexplained} position / {c.rot_unexplained} rotation "
                           "argmax flips where torch's top-2 margin exceeds the logit difference")
        return out

    def raise_on_failure(self) -> None:
        if self.failures:
            raise PolicyExportError("policy parity: " + "; ".join(self.failures))

    def to_json(self) -> dict:
        return {"graph": GRAPH, "tolerance_rel": self.tolerance_rel,
                "cases": [asdict(c) | {"ok": c.ok} for c in self.cases], "failures": self.failures}

    def table(self) -> str:
        rows = [f"{'case':28} {'prec':5} {'N':>5} {'rel':>9} {'pos flips':>10} {'rot flips':>10} {'poses':>9}"]
        for c in self.cases:
            rows.append(f"{c.case:28} {c.precision:5} {c.n:5d} {c.rel:9.2e} {c.pos_flips:4d} ({c.pos_unexplained}) "
                        f"{c.rot_flips:5d} ({c.rot_unexplained}) {c.poses_max_abs:9.2e}")
        return "\n".join(rows)


def compare(case: str, precision: str, ref: list[np.ndarray], got: list[np.ndarray], cloud: Cloud, feeds: dict,
            model: MotionPlannerPTV3CA) -> CaseResult:
    for name, r, g in zip(OUTPUT_NAMES, ref, got):
        if r.shape != g.shape:
            raise PolicyExportError(f"{case} [{precision}]: {name} has shape {g.shape}, torch {r.shape}")
    diffs = {name: float(np.abs(r - g).max()) for name, r, g in zip(OUTPUT_NAMES, ref, got)}
    scale = max(float(np.abs(r).max()) for r in ref) or 1.0
    dmax = max(diffs.values())
    _, centroid = cloud.features()
    cfg = model.config
    dr = decode(ref, feeds["feat"][:, :3], centroid, cloud.table_height, cfg)
    dg = decode(got, feeds["feat"][:, :3], centroid, cloud.table_height, cfg)
    margin = top2_margin(ref)
    # a flip is explained when the two candidates were closer than twice the logit error
    pos_flip = dr["pos_index"] != dg["pos_index"]
    rot_flip = dr["euler_index"] != dg["euler_index"]
    return CaseResult(
        case=case, precision=precision, n=int(len(cloud.xyz)), labels=sorted(set(cloud.label.tolist())),
        max_abs=diffs, rel=dmax / scale,
        pos_flips=int(pos_flip.sum()), pos_unexplained=int((pos_flip & (margin["pos"] > 2 * diffs["pos_logits"])).sum()),
        rot_flips=int(rot_flip.sum()), rot_unexplained=int((rot_flip & (margin["rot"] > 2 * diffs["rot_logits"])).sum()),
        poses_max_abs=float(np.abs(dr["poses"] - dg["poses"]).max()),
    )


DEFAULT_CASES: tuple[tuple[int, tuple[int, ...]], ...] = (
    (50, (0, 1, 2, 3)), (300, (0, 2, 3)), (1000, (0, 1, 2)), (4096, (0, 1, 2, 3)), (700, (0,)),
)


def policy_parity(model: MotionPlannerPTV3CA, sessions: dict[str, object], txt: np.ndarray,
                  cases: Iterable[tuple[int, tuple[int, ...]]] = DEFAULT_CASES, seed: int = 0,
                  tolerance_rel: dict[str, float] | None = None) -> PolicyParity:
    """torch fp32 against each session (precision -> onnxruntime session)."""
    report = PolicyParity(tolerance_rel or {"fp32": 1e-4, "int8": 0.25})
    rng = np.random.default_rng(seed)
    for k, (n, labels) in enumerate(cases):
        cloud = tabletop(n, seed=seed + k, labels=labels)
        orders = rng.integers(0, 4, model.num_stages).tolist()
        feeds = policy_inputs(model, cloud, txt, orders)
        ref = run_torch(model, feeds)
        for precision, sess in sessions.items():
            got = run_session(sess, feeds)
            report.cases.append(compare(f"n={n} labels={''.join(map(str, labels))}", precision, ref, got, cloud, feeds, model))
    return report


# ---------------------------------------------------------------------------------------------
# bundle entries


@dataclass
class PolicyExport:
    files: list[Path]  # written into the bundle directory
    graph_entry: dict  # manifest graphs.policy
    policy_section: dict  # manifest policy
    parity: PolicyParity | None
    seconds: dict[str, float]


def policy_section(model: MotionPlannerPTV3CA, text, text_file: Path, source: dict, parity_file: str | None) -> dict:
    from export.bundle_writer import sha256_file

    cfg = model.config
    return {
        "source": source,
        "num_stages": model.num_stages,
        "orders": list(cfg.ptv3.order),
        "grid_size": cfg.action.voxel_size,
        "patch_size": list(cfg.ptv3.enc_patch_size),
        "stem_kernel": 5,
        "kernel": 3,
        "max_points": cfg.num_points,
        "pos_bins": cfg.action.pos_bins,
        "pos_bin_size": cfg.action.pos_bin_size,
        "euler_resolution": cfg.action.euler_resolution,
        "max_traj_len": cfg.action.max_traj_len,
        "frame": cfg.action.frame,
        "text": {"file": text_file.name, "sha256": sha256_file(text_file), "encoder": text.encoder,
                 "dim": int(text.embeds.shape[1]), "actions": list(text.actions)},
        "parity": parity_file,
    }


def export_policy(model: MotionPlannerPTV3CA, text, out_dir: Path, precision: str = "fp32", *, source: dict | None = None,
                  opset: int = 18, parity: bool = True, threads: int | None = 1,
                  cases: Iterable[tuple[int, tuple[int, ...]]] = DEFAULT_CASES, log=print) -> PolicyExport:
    """Write `policy.onnx` (at `precision`: fp32 or int8), `policy_text_embeds.npy` and
    `policy_parity.json` into `out_dir`; return the manifest entries for them."""
    from export.bundle_writer import graph_entry as bundle_graph_entry
    from export.bundle_writer import GraphFiles

    if precision not in ("fp32", "int8"):
        raise PolicyExportError(f"policy precision must be fp32 or int8, got {precision!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    if text.embeds.shape[1] != model.config.action.txt_ft_size:
        raise PolicyExportError(f"text encoder width {text.embeds.shape[1]} != MODEL.action_config.txt_ft_size "
                                f"{model.config.action.txt_ft_size}")
    t0 = time.perf_counter()
    txt0 = text.embeds[: text.actions[0]["length"]]
    fp32_path = out_dir / f"{GRAPH}.fp32.onnx" if precision != "fp32" else out_dir / f"{GRAPH}.onnx"
    export_onnx(model, fp32_path, txt0, opset)
    seconds["export"] = time.perf_counter() - t0
    log(f"policy: exported fp32 in {seconds['export']:.1f} s ({fp32_path.stat().st_size / 1e6:.1f} MB)")
    path = out_dir / f"{GRAPH}.onnx"
    if precision == "int8":
        t0 = time.perf_counter()
        ops = quantize_int8(fp32_path, path)
        seconds["quantize"] = time.perf_counter() - t0
        log(f"policy: int8 ({ops.get('MatMulInteger', 0)} MatMulInteger, {ops.get('MatMul', 0)} MatMul left) in "
            f"{seconds['quantize']:.1f} s ({path.stat().st_size / 1e6:.1f} MB)")
    report = None
    if parity:
        t0 = time.perf_counter()
        sessions = {"fp32": session(fp32_path, threads)}
        if precision == "int8":
            sessions["int8"] = session(path, threads)
        report = policy_parity(model, sessions, txt0, cases)
        seconds["parity"] = time.perf_counter() - t0
        log(report.table())
        (out_dir / "policy_parity.json").write_text(json.dumps(report.to_json(), indent=1))
        report.raise_on_failure()
    if precision != "fp32":
        fp32_path.unlink()
    text_file = out_dir / "policy_text_embeds.npy"
    np.save(text_file, text.embeds)
    entry = bundle_graph_entry(GraphFiles(GRAPH, precision, (path,)), out_dir)
    section = policy_section(model, text, text_file, source or {}, "policy_parity.json" if parity else None)
    files = [path, text_file] + ([out_dir / "policy_parity.json"] if parity else [])
    return PolicyExport(files, entry, section, report, seconds)
