"""Export a Gondola checkpoint to a model bundle (docs/bundle.md).

    python export/to_onnx.py --checkpoint DIR --out BUNDLE [--quant fp32|fp16|int8|int4] [--opset 18]
                             [--skip-parity] [--overwrite] [--threads N]

Steps: load the checkpoint; export the six graphs in fp32; check each against torch (the export
fails when one is outside tolerance, naming graph, metric, value and tolerance); apply the
precision of `--quant` per graph (export/quantize.py) and check the quantised graphs against
torch fp32; write parity.json, the tokenizer and manifest.json; check the bundle with the
runtime's loader; move it into place. Nothing is left at BUNDLE when a step fails.
"""

from __future__ import annotations

import sys
from pathlib import Path

_HERE = Path(__file__).resolve().parent
if sys.path and Path(sys.path[0] or ".").resolve() == _HERE:
    sys.path.pop(0)  # run as a script: export/ itself must not shadow top-level modules
if str(_HERE.parent) not in sys.path:
    sys.path.insert(0, str(_HERE.parent))  # the repo root, so `export` imports as a package

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from typing import Callable  # noqa: E402

QUANTS = ("fp32", "fp16", "int8", "int4")
Log = Callable[[str], None]


class ExportError(RuntimeError):
    """The export could not produce a valid bundle; the message says which step and why."""


@dataclass
class ExportResult:
    bundle: Path
    quant: str
    parity: "object"  # export.parity.ParityReport
    seconds: dict[str, float] = field(default_factory=dict)


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _stdout(msg: str) -> None:
    print(msg, flush=True)


def check_checkpoint_dir(path: Path) -> None:
    """Cheap checks before torch is imported (so a typo fails in a second, not after imports)."""
    if not path.exists():
        raise ExportError(f"checkpoint directory {path} does not exist")
    if not path.is_dir():
        raise ExportError(f"--checkpoint {path} is a file; expected a checkpoint directory (config.json, "
                          "model*.safetensors, tokenizer.json)")
    if not (path / "config.json").is_file():
        raise ExportError(f"checkpoint directory {path} has no config.json (expected a Sa2VA-layout checkpoint)")


def fixed_prompt_ids(loaded, actions) -> list[int]:
    """The LLM parity prompt: a planning request through the checkpoint's own template and tokenizer."""
    from gondola_rt.planner.prompt import user_text

    text = loaded.template.wrap(user_text("put the red cube in the blue bowl", "grasp red cube", actions))
    return list(loaded.tokenizer.encode(text, add_special_tokens=False).ids)


def _checkpoint_extras(config) -> tuple[tuple[str, ...], int]:
    """Optional gondola keys of config.json: `actions` and `max_llm_views` (defaults: docs/bundle.md)."""
    from export.bundle_writer import DEFAULT_ACTIONS, DEFAULT_MAX_LLM_VIEWS

    raw = getattr(config, "raw", {}) or {}
    actions = raw.get("actions", DEFAULT_ACTIONS)
    views = raw.get("max_llm_views", DEFAULT_MAX_LLM_VIEWS)
    src = getattr(config, "source", "config.json")
    if not isinstance(actions, (list, tuple)) or not actions or not all(isinstance(a, str) and a for a in actions):
        raise ExportError(f"{src}: key 'actions' must be a non-empty list of action names, got {actions!r}")
    if not isinstance(views, int) or isinstance(views, bool) or views < 1:
        raise ExportError(f"{src}: key 'max_llm_views' must be a positive integer, got {views!r}")
    return tuple(actions), views


def _fp32_key(checkpoint: Path, opset: int) -> str:
    from export.bundle_writer import sha256_file

    return json.dumps({"checkpoint": str(checkpoint.resolve()), "config_sha256": sha256_file(checkpoint / "config.json"),
                       "opset": opset}, sort_keys=True)


def export_fp32_graphs(model, dims, work: Path, opset: int, log: Log, key: str = "") -> dict:
    """torch -> the six fp32 graphs in `work`. A complete set left there by an export with the same
    `key` (checkpoint, config, opset) is reused instead (see `export_bundle(fp32_dir=...)`)."""
    from export.onnx_graphs import ExportedGraph, export_graph, graph_spec
    from gondola_rt.bundle import PLANNER_GRAPHS

    marker = work / ".fp32-complete"
    reuse = bool(key) and marker.is_file() and marker.read_text() == key
    out = {}
    n = len(PLANNER_GRAPHS)
    for i, name in enumerate(PLANNER_GRAPHS, 1):
        path = work / f"{name}.onnx"
        if reuse and path.is_file():
            data = path.with_name(path.name + ".data")
            files = (path, data) if data.exists() else (path,)
            out[name] = ExportedGraph(name, path, files, graph_spec(name, dims), 0.0)
            log(f"[{i}/{n}] {name}: fp32 graph reused from {work} ({_mb(out[name].size_bytes)})")
            continue
        marker.unlink(missing_ok=True)
        t0 = time.perf_counter()
        try:
            g = export_graph(name, model, work, dims=dims, opset=opset)
        except Exception as e:
            raise ExportError(f"{name}: torch.onnx export failed: {type(e).__name__}: {e}") from e
        out[name] = g
        log(f"[{i}/{n}] {name}: exporting ... {time.perf_counter() - t0:.1f} s, {_mb(g.size_bytes)}")
    if key:
        marker.write_text(key)
    return out


def _check(par, name: str, path: Path, precision: str, refs, decoder: Path, threads: int | None):
    try:
        return par.check_graph(name, path, precision, refs, decoder_path=decoder, threads=threads)
    except par.ParityError as e:  # e.g. an output of the wrong shape
        raise ExportError(f"{name} [{precision}]: {e}") from e
    except Exception as e:  # onnxruntime cannot run the graph at all
        raise ExportError(f"{name} [{precision}]: onnxruntime failed on {path.name}: {type(e).__name__}: {e}") from e


def _grade(par, report, graphs: dict, refs, decoder: Path, threads: int | None, log: Log, failure: str) -> None:
    """Grade `graphs` (name -> (path, precision)) into `report`; ExportError on a failed check."""
    from gondola_rt.bundle import PLANNER_GRAPHS

    for name, (path, precision) in graphs.items():
        t0 = time.perf_counter()
        r = _check(par, name, path, precision, refs, decoder, threads)
        report.extend(r)
        against = "torch" if precision == "fp32" else "torch fp32"
        log(f"[{PLANNER_GRAPHS.index(name) + 1}/{len(PLANNER_GRAPHS)}] {name}: parity {precision} vs {against} ... "
            f"{time.perf_counter() - t0:.1f} s, {'ok' if not r.failures else 'FAIL'}")
    try:
        report.raise_on_failure()
    except par.ParityError as e:
        log(report.table())
        raise ExportError(f"{failure}: {e}") from e


def export_bundle(checkpoint: str | Path, out: str | Path, quant: str = "fp32", *, opset: int = 18,
                  skip_parity: bool = False, overwrite: bool = False, threads: int | None = None,
                  fp32_dir: str | Path | None = None, log: Log = _stdout) -> ExportResult:
    """Write the bundle of `checkpoint` at `out`. `fp32_dir` keeps the fp32 graphs there (and reuses
    them on the next call with the same checkpoint), so several precisions export torch once."""
    checkpoint, out = Path(checkpoint), Path(out)
    if quant not in QUANTS:
        raise ExportError(f"--quant must be one of {', '.join(QUANTS)}, got {quant!r}")
    check_checkpoint_dir(checkpoint)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())) and not overwrite:
        raise ExportError(f"--out {out} already exists and is not empty (pass --overwrite to replace it)")
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}

    import torch

    from export import parity as par
    from export.bundle_writer import BundleInfo, GraphFiles, copy_tokenizer, write_manifest
    from export.gondola.checkpoint import load_checkpoint
    from export.onnx_graphs import model_dims
    from gondola_rt.bundle import PLANNER_GRAPHS
    from export.quantize import precision_plan, quantize_graph

    plan = precision_plan(quant)
    t0 = time.perf_counter()
    try:
        loaded = load_checkpoint(checkpoint)
    except Exception as e:
        raise ExportError(f"cannot load checkpoint {checkpoint}: {e}") from e
    model = loaded.model.eval()
    dims = model_dims(model)
    actions, max_views = _checkpoint_extras(loaded.config)
    seconds["load"] = time.perf_counter() - t0
    log(f"checkpoint {checkpoint}: loaded in {seconds['load']:.1f} s (LLM {dims.num_layers} layers, hidden "
        f"{dims.hidden_size}, vocab {dims.vocab_size}; vision {dims.vision_image_size} px -> "
        f"{dims.num_image_tokens} tokens; SAM2 {dims.sam2_image_size} px)")

    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    scratch = Path(tempfile.mkdtemp(prefix=f".{out.name}.fp32-", dir=out.parent))
    work = Path(fp32_dir) if fp32_dir is not None else scratch
    work.mkdir(parents=True, exist_ok=True)
    n = len(PLANNER_GRAPHS)
    try:
        with torch.no_grad():
            t0 = time.perf_counter()
            fp32 = export_fp32_graphs(model, dims, work, opset, log,
                                      key=_fp32_key(checkpoint, opset) if fp32_dir is not None else "")
            seconds["export"] = time.perf_counter() - t0

            report = par.ParityReport(quant=quant, skipped=skip_parity)
            refs = None
            if not skip_parity:
                t0 = time.perf_counter()
                refs = par.torch_references(model, dims, fixed_prompt_ids(loaded, actions))
                log(f"parity: torch references in {time.perf_counter() - t0:.1f} s")
                _grade(par, report, {g: (fp32[g].path, "fp32") for g in PLANNER_GRAPHS}, refs,
                       fp32["sam2_decoder"].path, threads, log, "fp32 ONNX does not match torch")
                seconds["parity_fp32"] = time.perf_counter() - t0

            t0 = time.perf_counter()
            files: dict[str, GraphFiles] = {}
            for i, name in enumerate(PLANNER_GRAPHS, 1):
                try:
                    q = quantize_graph(name, fp32[name].path, stage, plan[name])
                except Exception as e:  # QuantizationError, or the quantiser's own failure
                    raise ExportError(f"{name}: {plan[name]} conversion failed: {e}") from e
                files[name] = GraphFiles(name, plan[name], q.files)
                if plan[name] != "fp32":
                    log(f"[{i}/{n}] {name}: {plan[name]} ({q.summary()}) ... {q.seconds:.1f} s, {_mb(q.size_bytes)}")
            seconds["quantize"] = time.perf_counter() - t0

            if refs is not None:
                t0 = time.perf_counter()
                _grade(par, report, {g: (files[g].path, plan[g]) for g in PLANNER_GRAPHS if plan[g] != "fp32"}, refs,
                       files["sam2_decoder"].path, threads, log, "quantised graphs are grossly broken")
                seconds["parity_quant"] = time.perf_counter() - t0

            report.write(stage / "parity.json")
            info = BundleInfo(checkpoint=checkpoint, config_file=checkpoint / "config.json",
                              tokenizer_file=loaded.tokenizer_file, tokenizer=loaded.tokenizer,
                              template=loaded.template, special_token_ids=loaded.special_token_ids,
                              stop_token_ids=loaded.stop_token_ids, dims=dims, actions=actions,
                              max_llm_views=max_views)
            copy_tokenizer(info, stage)
            try:
                write_manifest(stage, info, quant, files)
            except Exception as e:
                raise ExportError(f"manifest: {e}") from e
        if out.exists():
            shutil.rmtree(out)
        os.replace(stage, out)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        shutil.rmtree(scratch, ignore_errors=True)
    seconds["total"] = time.perf_counter() - t_start
    if not skip_parity:
        log(report.table())
    total = sum(f.stat().st_size for f in out.iterdir() if f.is_file())
    log(f"bundle {out} ({quant}): {_mb(total)} in {seconds['total']:.1f} s")
    return ExportResult(out, quant, report, seconds)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python export/to_onnx.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="Sa2VA-layout checkpoint directory")
    p.add_argument("--out", required=True, type=Path, help="bundle directory to write")
    p.add_argument("--quant", default="fp32", choices=QUANTS,
                   help="fp32: all fp32; fp16: all fp16 (fp32 I/O, for GPU); int8: LLM, vision, SAM2 encoder int8; "
                        "int4: LLM int4, vision and SAM2 encoder int8 (default fp32)")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (default 18)")
    p.add_argument("--skip-parity", action="store_true", help="skip the torch/ONNX parity checks (parity.json says so)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing, non-empty --out")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads for the parity runs")
    from export.lotus.export_policy import add_policy_arguments  # the policy graph (docs/policy.md)

    add_policy_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from export.lotus.export_policy import check_policy_args, export_policy_from_args

    policy_error = check_policy_args(args)
    if policy_error:
        print(f"error: {policy_error}", file=sys.stderr)
        return 2
    if not 7 <= args.opset <= 21:
        print(f"error: --opset {args.opset} is outside 7..21", file=sys.stderr)
        return 2
    try:
        export_bundle(args.checkpoint, args.out, args.quant, opset=args.opset, skip_parity=args.skip_parity,
                      overwrite=args.overwrite, threads=args.threads)
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.policy is not None:  # the policy graph, added into the finished bundle
        try:
            export_policy_from_args(args)
        except Exception as e:  # noqa: BLE001 - one line naming the step, the planner bundle stays valid
            print(f"error: policy: {type(e).__name__}: {e}", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
