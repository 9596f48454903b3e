"""Export a 3D-LOTUS++ motion-planner checkpoint into a model bundle's `policy` graph (docs/policy.md §5).

    python export/lotus/export_policy.py --policy CKPT [--policy-config YAML] (--clip DIR | --text NPZ)
                                         --out BUNDLE [--quant fp32|int8] [--actions "grasp,push down,..."]
                                         [--skip-parity] [--opset 18] [--threads N]

CKPT is the state dict the training run saved (torch.save); YAML its training config (default: the
released 3D-LOTUS++ config). DIR is a local CLIP text encoder (openai/clip-vit-base-patch32, or a
tiny one from `python -m export.lotus.tiny --clip DIR`) for the action vocabulary's token embeddings;
NPZ instead gives the token embeddings directly (a policy trained with learned action embeddings,
train/train_policy.py's `policy_text.npz`; its action list replaces `--actions`).
When BUNDLE already holds a manifest.json (a planner bundle), the policy files are added to it and its
manifest gains `graphs.policy` and `policy`; otherwise a policy-only bundle is written.
`export_policy_into` is the function `export/to_onnx.py --policy` calls.
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
if sys.path and Path(sys.path[0] or ".").resolve() == _HERE:
    sys.path.pop(0)  # run as a script: export/lotus must not shadow top-level modules
_ROOT = _HERE.parent.parent
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
from typing import Callable, Sequence  # noqa: E402

MANIFEST = "manifest.json"


def _sha(path: Path) -> str:
    from export.bundle_writer import sha256_file

    return sha256_file(path)


def load_policy(checkpoint: str | Path, config: str | Path | None = None):
    """MotionPlannerPTV3CA with the checkpoint's weights (strict), in eval mode."""
    from export.lotus.config import LotusConfig, released
    from export.lotus.model import MotionPlannerPTV3CA, load_checkpoint

    cfg = LotusConfig.from_yaml(config) if config is not None else released()
    model = MotionPlannerPTV3CA(cfg)
    load_checkpoint(model, checkpoint)
    return model.eval()


def _write_json_atomic(path: Path, data: dict) -> None:
    fd, tmp = tempfile.mkstemp(prefix=".manifest-", dir=path.parent)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def merge_manifest(bundle: Path, graph_entry: dict, section: dict, quant: str) -> Path:
    """Add graphs.policy + policy to BUNDLE/manifest.json (created for a policy-only bundle)."""
    from export.bundle_writer import FORMAT, FORMAT_VERSION, created_by

    path = bundle / MANIFEST
    if path.is_file():
        m = json.loads(path.read_text())
    else:
        m = {"format": FORMAT, "format_version": FORMAT_VERSION, "created_by": created_by(), "quant": quant, "graphs": {}}
    m.setdefault("graphs", {})["policy"] = graph_entry
    m["policy"] = section
    _write_json_atomic(path, m)
    return path


def export_policy_into(bundle: str | Path, checkpoint: str | Path, *, config: str | Path | None = None,
                       clip: str | Path | None = None, text_table: str | Path | None = None, quant: str = "fp32",
                       actions: Sequence[str] | None = None, views: Sequence[float] | None = None,
                       parity: bool = True, opset: int = 18, threads: int | None = 1,
                       log: Callable[[str], None] = print):
    """Write the policy graph, its text embeddings and parity report into `bundle`, update the manifest.
    `views`: the turns (degrees) the runtime runs the policy in by default (manifest `policy.views`;
    None: one unturned view)."""
    import torch

    from gondola_rt.policy.lotus import views_problem

    why = None if views is None else views_problem(list(views))
    if why:
        raise ValueError(f"views: {why}")

    from export.lotus.onnx_policy import export_policy
    from export.lotus.clip_text import DEFAULT_ACTIONS, load_clip_text, load_text_table, text_embeddings

    bundle, checkpoint = Path(bundle), Path(checkpoint)
    if not checkpoint.is_file():
        raise FileNotFoundError(f"--policy {checkpoint}: no such checkpoint file")
    if (clip is None) == (text_table is None):
        raise ValueError("give exactly one of clip (a CLIP text encoder directory) and text_table (learned embeddings)")
    model = load_policy(checkpoint, config)
    if text_table is not None:
        text = load_text_table(text_table)
    else:
        tok, text_model = load_clip_text(clip)
        text = text_embeddings(tok, text_model, list(actions or DEFAULT_ACTIONS), encoder=Path(clip).name)
    source = {"checkpoint": str(checkpoint), "sha256": _sha(checkpoint),
              "config": str(config) if config else "released", "config_json": model.config.to_dict()}
    threads_before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        with torch.no_grad():
            res = export_policy(model, text, bundle, quant, source=source, opset=opset, parity=parity, threads=threads,
                                log=log)
    finally:
        torch.set_num_threads(threads_before)
    if views is not None:
        res.policy_section["views"] = [float(v) for v in views]
    merge_manifest(bundle, res.graph_entry, res.policy_section, quant)
    log(f"policy ({quant}) written into {bundle}: {', '.join(f.name for f in res.files)}")
    return res


# --- the hook export/to_onnx.py calls (its --policy, --policy-config, --clip) --------------------


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", type=Path, default=None,
                   help="a 3D-LOTUS++ motion-planner checkpoint (a torch state dict) to add as the bundle's policy "
                        "graph (needs --clip; docs/policy.md)")
    p.add_argument("--policy-config", type=Path, default=None,
                   help="the policy checkpoint's training config YAML (default: the released 3D-LOTUS++ config)")
    p.add_argument("--clip", type=Path, default=None,
                   help="local CLIP text encoder directory for the policy's action embeddings")
    p.add_argument("--policy-text", type=Path, default=None,
                   help="instead of --clip: the action token embeddings trained with the policy (policy_text.npz)")


def check_policy_args(args: argparse.Namespace) -> str | None:
    """Cheap checks before any export starts; the error line, or None."""
    if getattr(args, "policy", None) is None:
        return None
    if not Path(args.policy).is_file():
        return f"--policy {args.policy}: not a checkpoint file (a torch state dict, e.g. model.pt)"
    text = getattr(args, "policy_text", None)
    if text is not None:
        if args.clip is not None:
            return "--policy: give --clip DIR or --policy-text NPZ, not both"
        if not Path(text).is_file():
            return f"--policy-text {text}: no such file"
    elif args.clip is None or not Path(args.clip).is_dir():
        return f"--policy needs --clip DIR, a local CLIP text encoder directory (got {args.clip}), or --policy-text NPZ"
    if args.policy_config is not None and not Path(args.policy_config).is_file():
        return f"--policy-config {args.policy_config}: no such file"
    return None


def policy_precision(bundle_quant: str) -> str:
    """The policy graph's precision for a bundle --quant: int8 for int8/int4, else fp32."""
    return "int8" if bundle_quant in ("int8", "int4") else "fp32"


def export_policy_from_args(args: argparse.Namespace, log: Callable[[str], None] = print):
    return export_policy_into(args.out, args.policy, config=args.policy_config, clip=args.clip,
                              text_table=getattr(args, "policy_text", None), quant=policy_precision(args.quant),
                              parity=not args.skip_parity,
                              opset=args.opset, threads=args.threads or 1, log=log)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python export/lotus/export_policy.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, type=Path, help="the motion planner checkpoint (a torch state dict)")
    p.add_argument("--policy-config", type=Path, default=None, help="its training config YAML (default: released)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--clip", type=Path, help="local CLIP text encoder directory")
    src.add_argument("--text", type=Path, help="learned action token embeddings (policy_text.npz) instead of CLIP")
    p.add_argument("--out", required=True, type=Path, help="bundle directory (created, or extended)")
    p.add_argument("--quant", choices=("fp32", "int8"), default="fp32")
    p.add_argument("--actions", default=None, help="comma-separated action vocabulary (default: 3D-LOTUS++'s 8)")
    p.add_argument("--views", default=None, metavar="DEG,...",
                   help="the turns about the vertical (degrees) the runtime runs the policy in and merges, stored in "
                        "the manifest; write --views=-20,-10,0,10,20 (with =, as the value starts with -) "
                        "(default: one unturned view, 3D-LOTUS++'s single run)")
    p.add_argument("--skip-parity", action="store_true")
    p.add_argument("--opset", type=int, default=18)
    p.add_argument("--threads", type=int, default=1)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    actions = [a.strip() for a in args.actions.split(",") if a.strip()] if args.actions else None
    try:
        views = [float(v) for v in args.views.split(",")] if args.views else None
    except ValueError:
        print(f"error: --views {args.views!r}: expected comma-separated degrees, e.g. --views=-20,-10,0,10,20", file=sys.stderr)
        return 2
    try:
        export_policy_into(args.out, args.policy, config=args.policy_config, clip=args.clip, text_table=args.text,
                           quant=args.quant,
                           actions=actions, views=views, parity=not args.skip_parity, opset=args.opset, threads=args.threads)
    except Exception as e:  # noqa: BLE001 - a CLI: one line, then the status
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
