"""export/to_onnx.py on the tiny presets: the bundle contract, checksums, and torch parity.

The parity checks here are independent of export/parity.py: they run the bundle through the
runtime's own loader (`gondola_rt.bundle.load_bundle`) and compare with the checkpoint's torch
model directly.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.gondola.checkpoint import load_checkpoint
from gondola_rt.bundle import PLANNER_GRAPHS
from gondola_rt.bundle import load_bundle, read_manifest

REPO = Path(__file__).resolve().parents[2]
PRESETS = ("tiny-a", "tiny-b")
# Concrete sizes for the named axes: a past of P = 4 positions in cache buffers of L = 9 rows.
AXES = {"N": 2, "B": 2, "S": 3, "P": 4, "L": 9, "P+S": 7}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def loaded(tiny_checkpoint):
    cache = {}

    def get(preset: str):
        if preset not in cache:
            cache[preset] = load_checkpoint(tiny_checkpoint(preset))
        return cache[preset]

    return get


def _close(got: np.ndarray, want: torch.Tensor, what: str, rel: float = 1e-4) -> None:
    want = want.detach().numpy()
    assert got.shape == want.shape, f"{what}: shape {got.shape} != torch {want.shape}"
    err = float(np.max(np.abs(got - want)))
    scale = float(np.max(np.abs(want)))
    assert err <= rel * max(scale, 1e-6), f"{what}: max abs err {err:.3g} over scale {scale:.3g}"


# ------------------------------------------------------------------------------------------
# the contract


@pytest.mark.parametrize("preset", PRESETS)
def test_every_graph_runs_with_the_manifest_io(preset, tiny_bundle):
    bundle = load_bundle(tiny_bundle(preset, "fp32"), num_threads=1)  # manifest, contract, checksums, session I/O
    m = bundle.manifest
    rng = np.random.default_rng(0)
    assert set(m.graphs) == set(PLANNER_GRAPHS)
    for name in PLANNER_GRAPHS:
        spec = m.graphs[name]
        feeds = {}
        for t in spec.inputs:
            shape = [AXES[d] if isinstance(d, str) else d for d in t.shape]
            if t.name == "input_ids":
                feeds[t.name] = rng.integers(0, m.llm.vocab_size, shape).astype(np.int64)
            elif t.name == "attention_mask":
                feeds[t.name] = np.ones(shape, np.int64)
            elif t.name == "position_ids":
                feeds[t.name] = np.broadcast_to(np.arange(AXES["P"], AXES["P+S"]), shape).astype(np.int64)
            else:
                assert t.dtype == "float32", f"{name}.{t.name}: every float input is float32 ({t.dtype})"
                feeds[t.name] = rng.standard_normal(shape).astype(np.float32)
        outs = bundle.session(name).run(None, feeds)
        assert len(outs) == len(spec.outputs)
        for t, y in zip(spec.outputs, outs):
            want = tuple(AXES[d] if isinstance(d, str) else d for d in t.shape)
            assert y.shape == want, f"{name}.{t.name}: ran to {y.shape}, the manifest says {t.shape} -> {want}"
            assert y.dtype == np.float32 and np.isfinite(y).all(), f"{name}.{t.name}"


@pytest.mark.parametrize("preset", PRESETS)
def test_manifest_checksums_and_files(preset, tiny_bundle, tiny_checkpoint):
    root = tiny_bundle(preset, "fp32")
    data = json.loads((root / "manifest.json").read_text())
    listed = {"manifest.json", data["parity"]}
    for name, g in data["graphs"].items():
        assert _sha(root / g["file"]) == g["sha256"], name
        listed.add(g["file"])
        for ext in g["external_data"]:
            assert _sha(root / ext["file"]) == ext["sha256"], ext["file"]
            listed.add(ext["file"])
        # the I/O in the manifest is the one the saved graph declares
        model = onnx.load(str(root / g["file"]), load_external_data=False)
        assert [v.name for v in model.graph.input] == [t["name"] for t in g["inputs"]]
        assert [v.name for v in model.graph.output] == [t["name"] for t in g["outputs"]]
    assert [e["file"] for e in data["graphs"]["llm"]["external_data"]] == ["llm.onnx.data"]
    assert _sha(root / "tokenizer.json") == data["tokenizer"]["sha256"]
    assert (root / "tokenizer.json").read_bytes() == (tiny_checkpoint(preset) / "tokenizer.json").read_bytes()
    listed.add("tokenizer.json")
    assert sorted(p.name for p in root.iterdir()) == sorted(listed), "every file of the bundle is listed"


@pytest.mark.parametrize("preset", PRESETS)
def test_manifest_sections_come_from_the_checkpoint(preset, tiny_bundle, tiny_checkpoint, loaded):
    root = tiny_bundle(preset, "fp32")
    m = read_manifest(root)
    ck = loaded(preset)
    cfg = ck.config
    data = json.loads((root / "manifest.json").read_text())
    assert data["format"] == "gondola-bundle" and data["format_version"] == 2 and data["quant"] == "fp32"
    assert data["source"]["config_sha256"] == _sha(tiny_checkpoint(preset) / "config.json")
    assert dict(m.special_tokens) == ck.special_token_ids
    assert list(m.stop_token_ids) == ck.stop_token_ids
    assert m.chat_template == ck.template
    assert (m.llm.num_layers, m.llm.num_kv_heads, m.llm.hidden_size, m.llm.vocab_size) == (
        cfg.llm_config["num_hidden_layers"], cfg.llm_config["num_key_value_heads"], cfg.llm_hidden_size, cfg.vocab_size)
    assert (m.vision.image_size, m.vision.num_image_tokens) == (cfg.image_size, cfg.num_image_tokens)
    assert (m.sam2.image_size, m.sam2.hidden_dim, m.sam2.embed_size, m.sam2.mask_size) == (
        cfg.sam2_config.image_size, cfg.sam2_config.hidden_dim, cfg.sam2_config.embed_size, cfg.sam2_config.mask_size)
    sam_mean = torch.tensor([0.485, 0.456, 0.406], dtype=torch.bfloat16).float().tolist()
    assert list(m.sam2.mean) == sam_mean and list(m.vision.mean) == [0.485, 0.456, 0.406]
    assert "grasp" in m.actions and all(g.precision == "fp32" for g in m.graphs.values())


# ------------------------------------------------------------------------------------------
# fp32 parity against torch, through the runtime loader


@pytest.mark.parametrize("preset", PRESETS)
def test_fp32_vision_embed_seg_proj_match_torch(preset, tiny_bundle, loaded):
    b = load_bundle(tiny_bundle(preset, "fp32"), num_threads=1)
    model = loaded(preset).model
    g = torch.Generator().manual_seed(7)
    i = b.manifest.vision.image_size
    with torch.no_grad():
        for n in (1, 2):
            x = torch.randn(n, 3, i, i, generator=g)
            _close(b.session("vision").run(None, {"pixel_values": x.numpy()})[0], model.extract_feature(x), f"vision N={n}")
        ids = torch.randint(0, b.manifest.llm.vocab_size, (2, 5), generator=g)
        _close(b.session("embed_tokens").run(None, {"input_ids": ids.numpy()})[0], model.embed_tokens(ids), "embed", 1e-7)
        h = torch.randn(3, b.manifest.llm.hidden_size, generator=g)
        _close(b.session("seg_proj").run(None, {"hidden_states": h.numpy()})[0], model.text_hidden_fcs(h), "seg_proj")


@pytest.mark.parametrize("preset", PRESETS)
def test_fp32_llm_prefill_and_three_decode_steps_match_torch(preset, tiny_bundle, loaded):
    from transformers import DynamicCache

    b = load_bundle(tiny_bundle(preset, "fp32"), num_threads=1)
    lm_spec, sess = b.manifest.llm, b.session("llm")
    model = loaded(preset).model
    lm = model.language_model
    ids = torch.randint(0, lm_spec.vocab_size, (1, 9), generator=torch.Generator().manual_seed(3))
    capacity = 9 + 3 + 2  # prefill + 3 steps, and 2 spare rows the presents must leave at zero
    past = {f"past_key_values.{i}.{k}": np.zeros((1, lm_spec.num_kv_heads, capacity, lm_spec.head_dim), np.float32)
            for i in range(lm_spec.num_layers) for k in ("key", "value")}
    cache, p, step_ids = DynamicCache(), 0, ids
    with torch.no_grad():
        for step in range(4):  # prefill, then 3 single-token steps over the growing cache
            s = step_ids.shape[1]
            emb = model.embed_tokens(step_ids)
            mask = torch.ones(1, p + s, dtype=torch.int64)
            pos = torch.arange(p, p + s).unsqueeze(0)
            ref = lm(inputs_embeds=emb, attention_mask=mask, position_ids=pos, cache=cache, use_cache=True,
                     output_hidden_states=True)
            cache = ref.cache
            outs = sess.run(None, {"inputs_embeds": emb.numpy(), "attention_mask": mask.numpy(),
                                   "position_ids": pos.numpy(), **past})
            names = [o.name for o in b.manifest.graphs["llm"].outputs]
            got = dict(zip(names, outs))
            assert got["logits"].shape == (1, 1, lm_spec.vocab_size), "logits: the last position only"
            _close(got["logits"], ref.logits[:, -1:], f"logits step {step}")
            _close(got["hidden_states"], ref.hidden_states[-1], f"hidden step {step}")
            for i, layer in enumerate(cache.layers):
                for kind, want in (("key", layer.keys), ("value", layer.values)):
                    present = got[f"present.{i}.{kind}"]
                    assert present.shape[2] == capacity and not present[:, :, p + s:].any()
                    _close(present[:, :, :p + s], want, f"present.{i}.{kind} step {step}")
            assert int(got["logits"][0, -1].argmax()) == int(ref.logits[0, -1].argmax()), f"greedy token, step {step}"
            past = {f"past_key_values.{n[len('present.'):]}": got[n] for n in names if n.startswith("present.")}
            p += s
            step_ids = ref.logits[:, -1:].argmax(-1)


@pytest.mark.parametrize("preset", PRESETS)
def test_fp32_sam2_encoder_and_decoder_match_torch_at_b1_and_b3(preset, tiny_bundle, loaded):
    b = load_bundle(tiny_bundle(preset, "fp32"), num_threads=1)
    model = loaded(preset).model
    j, c = b.manifest.sam2.image_size, b.manifest.sam2.hidden_dim
    g = torch.Generator().manual_seed(11)
    images = torch.randn(3, 3, j, j, generator=g)
    prompts = model.text_hidden_fcs(torch.randn(3, b.manifest.llm.hidden_size, generator=g)).reshape(3, 1, c)
    with torch.no_grad():
        for n in (1, 3):
            feats = model.sam2_encode(images[:n])
            onnx_feats = b.session("sam2_encoder").run(None, {"image": images[:n].numpy()})
            for label, got, want in zip(("image_embed", "feat_s0", "feat_s1"), onnx_feats, feats):
                _close(got, want, f"{label} N={n}")
            masks, iou = model.sam2_decode(*feats, prompts[:n])
            got_masks, got_iou = b.session("sam2_decoder").run(None, {
                "image_embed": onnx_feats[0], "feat_s0": onnx_feats[1], "feat_s1": onnx_feats[2],
                "prompt_embeds": prompts[:n].detach().numpy()})
            _close(got_masks, masks, f"low_res_masks B={n}", 1e-3)
            _close(got_iou, iou, f"iou_predictions B={n}", 1e-3)
            agree = np.mean((got_masks > 0) == (masks.numpy() > 0))
            assert agree > 0.999, f"mask pixels agree {agree:.5f} at B={n}"


@pytest.mark.parametrize("preset", PRESETS)
def test_parity_report_is_in_the_bundle_and_within_tolerance(preset, tiny_bundle, tiny_export):
    root = tiny_bundle(preset, "fp32")
    report = json.loads((root / "parity.json").read_text())
    assert report["ok"] and not report["skipped"] and report["quant"] == "fp32"
    fatal = [c for c in report["checks"] if c["fatal"]]
    assert {c["graph"] for c in fatal} == set(PLANNER_GRAPHS)
    assert all(c["ok"] for c in fatal), [c for c in fatal if not c["ok"]]
    outputs = report["details"]["llm"]["per_output"]
    assert {"logits[prefill]", "logits[decode3]", "logits[chunked prefill]"} <= set(outputs)
    assert {"low_res_masks[B=1]", "low_res_masks[B=3]"} <= set(report["details"]["sam2_decoder"]["per_output"])
    assert "table" not in report and tiny_export(preset, "fp32").parity.table().count("FAIL") == 0


# ------------------------------------------------------------------------------------------
# what the graphs are traced with (export/onnx_graphs.py): fused attention, no KV repeat


@pytest.mark.parametrize("preset", PRESETS)
def test_graphs_use_fused_attention_and_never_repeat_the_kv_cache(preset, tiny_bundle, loaded):
    root = tiny_bundle(preset, "fp32")
    layers = loaded(preset).config.llm_config["num_hidden_layers"]
    llm = _ops(root / "llm.onnx")
    # per layer: rotary on q and k, one TensorScatter per cache kind, no KV repeat (Expand)
    assert llm.get("RotaryEmbedding", 0) == llm.get("TensorScatter", 0) == 2 * layers, llm
    assert llm.get("Expand", 0) == 0 and llm.get("Softmax", 0) == layers, llm
    llm_model = onnx.load(str(root / "llm.onnx"), load_external_data=False)
    readers = {n.op_type for n in llm_model.graph.node for x in n.input if x.startswith("past_key_values.")}
    assert readers == {"TensorScatter", "Shape"}, f"the cache is read only to be written in place, not {readers}"
    assert {o.domain or "ai.onnx": o.version for o in llm_model.opset_import if o.domain in ("", "ai.onnx")} == {
        "ai.onnx": 24}
    for name in ("vision", "sam2_encoder"):
        ops = _ops(root / f"{name}.onnx")
        assert ops.get("MultiHeadAttention", 0) > 0 and ops.get("Softmax", 0) == 0, (name, ops)
    model = onnx.load(str(root / "sam2_encoder.onnx"), load_external_data=False)
    modes = [a.s.decode() for n in model.graph.node if n.op_type == "Resize" for a in n.attribute if a.name == "mode"]
    assert "cubic" not in modes, "the position embedding is a constant, not a bicubic Resize"


def test_export_patches_are_undone(tiny_checkpoint):
    from export.gondola.intern_vit import InternAttention
    from export.onnx_graphs import image_encoder_export, model_dims
    from sam2.modeling.backbones.hieradet import MultiScaleAttention

    model = load_checkpoint(tiny_checkpoint("tiny-a")).model
    trunk = model.sam2_model.image_encoder.trunk
    before = (InternAttention.forward, MultiScaleAttention.forward)
    for graph in ("vision", "sam2_encoder"):
        with image_encoder_export(graph, model, model_dims(model)):
            assert (InternAttention.forward, MultiScaleAttention.forward) != before
    assert (InternAttention.forward, MultiScaleAttention.forward) == before
    assert "_get_pos_embed" not in trunk.__dict__


# ------------------------------------------------------------------------------------------
# quantised bundles


def _ops(path: Path) -> dict[str, int]:
    from export.quantize import op_counts  # If branches included

    return op_counts(onnx.load(str(path), load_external_data=False))


@pytest.mark.parametrize("quant", ["int8", "int4"])
def test_quantised_bundles_hold_quantised_ops_and_parity_figures(quant, tiny_bundle):
    root = tiny_bundle("tiny-a", quant)
    m = read_manifest(root)
    want = {"vision": "int8", "sam2_encoder": "int8", "llm": quant}
    for name, g in m.graphs.items():
        assert g.precision == want.get(name, "fp32"), name
    llm_op = "MatMulNBits" if quant == "int4" else "MatMulInteger"
    assert _ops(root / "llm.onnx").get(llm_op, 0) >= 7 * m.llm.num_layers + 1  # q,k,v,o,gate,up,down + lm_head
    for name in ("vision", "sam2_encoder"):
        assert _ops(root / f"{name}.onnx").get("MatMulInteger", 0) > 0, name
    assert _ops(root / "seg_proj.onnx").get("MatMulInteger", 0) == 0
    report = json.loads((root / "parity.json").read_text())
    figures = {(c["graph"], c["precision"], c["metric"]): c for c in report["checks"]}
    for metric in ("logits_cosine", "top1", "prefix", "hidden_cosine"):
        assert ("llm", quant, metric) in figures, metric
    assert ("sam2_encoder", "int8", "mask_iou") in figures and ("vision", "int8", "cosine") in figures
    assert 0.0 <= figures[("llm", quant, "top1")]["value"] <= 1.0
    assert figures[("llm", quant, "logits_cosine")]["ok"]
    assert all(figures[(g, "fp32", "cosine")]["ok"] for g in ("embed_tokens", "seg_proj", "sam2_decoder"))
    load_bundle(root, num_threads=1)  # the runtime accepts it


# ------------------------------------------------------------------------------------------
# failures


def test_a_broken_graph_fails_the_export_naming_graph_and_metric(tiny_checkpoint, tmp_path, monkeypatch):
    from export import onnx_graphs
    from export.to_onnx import ExportError, export_bundle

    clean = onnx_graphs.SegProjGraph.forward

    def noisy(self, hidden_states):
        y = clean(self, hidden_states)
        return y + 0.05 * y.abs().amax() * torch.sin(17.0 * y)

    monkeypatch.setattr(onnx_graphs.SegProjGraph, "forward", noisy)
    out = tmp_path / "broken"
    with pytest.raises(ExportError) as err:
        export_bundle(tiny_checkpoint("tiny-a"), out, "fp32", threads=1, log=lambda msg: None)
    msg = str(err.value)
    assert "seg_proj [fp32] rel_max_abs" in msg and "tolerance <= 0.0001" in msg, msg
    assert "vision" not in msg and "llm" not in msg
    assert not out.exists() and not list(tmp_path.glob(".broken*")), "no partial bundle is left behind"


def _cli(*args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "export/to_onnx.py", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout)


def test_cli_missing_checkpoint_and_bad_policy(tmp_path):
    r = _cli("--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "b"))
    assert r.returncode == 1 and "checkpoint directory" in r.stderr and "does not exist" in r.stderr, r.stderr
    r = _cli("--checkpoint", str(tmp_path), "--out", str(tmp_path / "b"))
    assert r.returncode == 1 and "no config.json" in r.stderr, r.stderr
    r = _cli("--checkpoint", str(tmp_path), "--out", str(tmp_path / "b"), "--policy", str(tmp_path))
    assert r.returncode == 2 and "not a checkpoint file" in r.stderr, r.stderr  # --policy: checked before any export
    assert not (tmp_path / "b").exists()


def test_cli_writes_a_bundle_with_progress_lines(tiny_checkpoint, tmp_path):
    out = tmp_path / "cli-bundle"
    r = _cli("--checkpoint", str(tiny_checkpoint("tiny-a")), "--out", str(out), "--skip-parity", "--threads", "1")
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.splitlines()
    for i, name in enumerate(PLANNER_GRAPHS, 1):
        assert any(ln.startswith(f"[{i}/6] {name}: exporting ... ") and ln.endswith(" MB") for ln in lines), r.stdout
    assert json.loads((out / "parity.json").read_text())["skipped"] is True
    load_bundle(out, num_threads=1)
    r = _cli("--checkpoint", str(tiny_checkpoint("tiny-a")), "--out", str(out), "--skip-parity")
    assert r.returncode == 1 and "already exists" in r.stderr and "--overwrite" in r.stderr
