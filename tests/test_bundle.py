"""gondola_rt.bundle: a good bundle loads; every bad bundle is one BundleError naming what is wrong."""

from __future__ import annotations

import json
import re

import onnx
import pytest
from onnx import TensorProto

import synthetic_bundle as sb
from gondola_rt.bundle import BundleError, load_bundle, read_manifest
from gondola_rt.bundle.providers import (
    ProviderChoice, ProviderError, check_session_providers, choose_providers, device_of,
)


@pytest.fixture
def bundle(tmp_path):
    return sb.build(tmp_path / "b")


def _load_err(root, **kw) -> str:
    with pytest.raises(BundleError) as e:
        load_bundle(root, num_threads=1, **kw)
    return str(e.value)


def test_good_bundle_loads_every_graph(bundle):
    b = load_bundle(bundle.root, num_threads=1)
    assert set(b.sessions) == {"vision", "embed_tokens", "llm", "seg_proj", "sam2_encoder", "sam2_decoder"}
    assert b.manifest.llm.num_layers == bundle.dims.L
    assert b.manifest.chat_template.stop_words == ("<|im_end|>", "<|endoftext|>")
    assert b.manifest.special_tokens["[SEG]"] == bundle.special["[SEG]"]
    rep = b.provider_report()
    assert set(rep.sessions) == set(b.sessions)
    assert all(p[0] == "CPUExecutionProvider" for p in rep.sessions.values())
    assert "llm: CPUExecutionProvider" in str(rep)


def test_missing_directory_and_manifest(tmp_path):
    assert "does not exist" in _load_err(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    msg = _load_err(tmp_path / "empty")
    assert "manifest.json: missing" in msg


def test_bad_json_names_line_and_column(bundle):
    (bundle.root / "manifest.json").write_text('{\n  "format": "gondola-bundle",\n  "format_version": 1,,\n}')
    msg = _load_err(bundle.root)
    assert "manifest.json: invalid JSON at line 3 column" in msg


def test_wrong_format(bundle):
    bundle.manifest["format"] = "onnx-thing"
    bundle.write_manifest()
    msg = _load_err(bundle.root)
    assert "manifest.json: format: expected 'gondola-bundle', got 'onnx-thing'" in msg


@pytest.mark.parametrize("version", [1, 3, 0, "2", None])
def test_unsupported_version_names_found_and_supported(bundle, version):
    bundle.manifest["format_version"] = version
    bundle.write_manifest()
    msg = _load_err(bundle.root)
    assert "format_version" in msg and "reads format_version 2" in msg and f"has {version!r}" in msg
    assert ("updates it in place" in msg) == (version == 1)  # format 1: the concatenating llm


@pytest.mark.parametrize(
    "path, expected",
    [
        (("graphs", "llm", "sha256"), "manifest.json: graphs.llm.sha256: missing"),
        (("graphs", "seg_proj"), "manifest.json: graphs.seg_proj: missing"),
        (("llm", "head_dim"), "manifest.json: llm.head_dim: missing"),
        (("vision", "num_image_tokens"), "manifest.json: vision.num_image_tokens: missing"),
        (("sam2", "std"), "manifest.json: sam2.std: missing"),
        (("tokenizer", "file"), "manifest.json: tokenizer.file: missing"),
        (("special_tokens", "[SEG]"), "manifest.json: special_tokens.[SEG]: missing"),
        (("chat_template", "instruction"), "manifest.json: chat_template.instruction: missing"),
        (("stop_token_ids",), "manifest.json: stop_token_ids: missing"),
        (("actions",), "manifest.json: actions: missing"),
        (("quant",), "manifest.json: quant: missing"),
    ],
)
def test_missing_field_names_its_path(bundle, path, expected):
    d = bundle.manifest
    for k in path[:-1]:
        d = d[k]
    del d[path[-1]]
    bundle.write_manifest()
    assert expected in _load_err(bundle.root)


@pytest.mark.parametrize(
    "path, value, expected",
    [
        (("llm", "num_layers"), "two", "llm.num_layers: expected a positive integer, got string 'two'"),
        (("llm", "vocab_size"), True, "llm.vocab_size: expected a positive integer"),
        (("graphs", "llm", "sha256"), "abc", "graphs.llm.sha256: expected a sha256 hex digest"),
        (("graphs", "vision", "precision"), "int3", "graphs.vision.precision: expected one of"),
        (("graphs", "vision", "inputs"), {}, "graphs.vision.inputs: expected an array, got object"),
        (("vision", "mean"), [0.5, 0.5], "vision.mean: expected 3 entries, got 2"),
        (("sam2", "std"), [0.2, 0.0, 0.2], "sam2.std[1]: expected a positive number"),
        (("chat_template", "instruction"), "no slot", "chat_template.instruction: must contain '{input}'"),
        (("graphs", "llm", "file"), "../llm.onnx", "graphs.llm.file: expected a file name inside the bundle"),
        (("sam2", "embed_size"), 8, "sam2.embed_size: must be image_size/16"),
        (("stop_token_ids",), [], "stop_token_ids: expected a non-empty array"),
    ],
)
def test_mistyped_field_names_its_path(bundle, path, value, expected):
    d = bundle.manifest
    for k in path[:-1]:
        d = d[k]
    d[path[-1]] = value
    bundle.write_manifest()
    assert expected in _load_err(bundle.root)


def test_special_token_outside_vocabulary(bundle):
    bundle.manifest["special_tokens"]["<p>"] = bundle.manifest["llm"]["vocab_size"]
    bundle.write_manifest()
    assert "special_tokens.<p>: token id" in _load_err(bundle.root)


def test_manifest_io_against_the_contract(bundle):
    out = bundle.manifest["graphs"]["vision"]["outputs"][0]
    out["shape"][1] = bundle.dims.T + 1
    bundle.write_manifest()
    msg = _load_err(bundle.root)
    assert "graphs.vision.outputs[0].shape[1]: image_features: axis 1 must be 4" in msg


def test_manifest_fixing_a_dynamic_axis_is_refused(bundle):
    bundle.manifest["graphs"]["sam2_decoder"]["inputs"][3]["shape"][0] = 1
    bundle.write_manifest()
    assert "graphs.sam2_decoder.inputs[3].shape[0]: prompt_embeds: axis 0 is dynamic in the contract" in _load_err(
        bundle.root)


def test_full_sequence_logits_are_refused(bundle):
    # bundles before the last-position contract declared logits [B,S,V]
    out = bundle.manifest["graphs"]["llm"]["outputs"][0]
    assert out["name"] == "logits" and out["shape"][1] == 1
    out["shape"][1] = "S"
    bundle.write_manifest()
    assert "graphs.llm.outputs[0].shape[1]: logits: axis 1 must be 1" in _load_err(bundle.root)


def test_graph_with_full_sequence_logits_is_refused(bundle):
    # the manifest says [B,1,V], the graph fixes its logits to the sequence length 3
    def edit(m):
        m.graph.output[0].type.tensor_type.shape.dim[1].dim_value = 3
    _rewrite(bundle, "llm", edit)
    assert "graph 'llm' output 'logits': axis 1 is 3 in the graph, 1 in the manifest" in _load_err(bundle.root)


def test_manifest_missing_a_kv_input(bundle):
    ins = bundle.manifest["graphs"]["llm"]["inputs"]
    bundle.manifest["graphs"]["llm"]["inputs"] = [t for t in ins if t["name"] != "past_key_values.1.value"]
    bundle.write_manifest()
    assert "graphs.llm.inputs: missing past_key_values.1.value" in _load_err(bundle.root)


def test_missing_file(bundle):
    (bundle.root / "seg_proj.onnx").unlink()
    msg = _load_err(bundle.root)
    assert "seg_proj.onnx: missing (listed in manifest.json as graphs.seg_proj.file)" in msg


@pytest.mark.parametrize("name", ["llm.onnx", "tokenizer.json"])
def test_one_flipped_byte_fails_the_checksum(bundle, name):
    p = bundle.root / name
    data = bytearray(p.read_bytes())
    want = bundle.manifest["graphs"]["llm"]["sha256"] if name == "llm.onnx" else bundle.manifest["tokenizer"]["sha256"]
    data[len(data) // 2] ^= 0x01
    p.write_bytes(bytes(data))
    msg = _load_err(bundle.root)
    assert name in msg and f"the manifest says {want}" in msg
    got = re.search(r"the file has ([0-9a-f]{64})", msg)
    assert got and got.group(1) != want


def test_unlisted_external_data_is_refused(bundle):
    (bundle.root / "llm.onnx.data").write_bytes(b"\0" * 16)
    msg = _load_err(bundle.root)
    assert "llm.onnx.data" in msg and "not listed" in msg


def test_listed_external_data_is_checked(bundle):
    (bundle.root / "llm.onnx.data").write_bytes(b"\0" * 16)
    bundle.manifest["graphs"]["llm"]["external_data"] = [{"file": "llm.onnx.data", "sha256": "1" * 64}]
    bundle.write_manifest()
    msg = _load_err(bundle.root)
    assert "llm.onnx.data: sha256 mismatch: the manifest says " + "1" * 64 in msg


def _rewrite(bundle, name: str, edit) -> None:
    model = onnx.load(str(bundle.root / f"{name}.onnx"))
    edit(model)
    bundle.write_graph(name, model)


def test_graph_input_name_differs_from_manifest(bundle):
    def edit(m):
        m.graph.input[0].name = "pixels"
        m.graph.node[0].input[0] = "pixels"
    _rewrite(bundle, "vision", edit)
    msg = _load_err(bundle.root)
    assert "vision.onnx: graph 'vision' inputs" in msg and "pixel_values" in msg and "pixels" in msg


def test_graph_input_dtype_differs_from_manifest(bundle):
    _rewrite(bundle, "embed_tokens", lambda m: m.graph.input[0].type.tensor_type.__setattr__("elem_type", TensorProto.INT32))
    msg = _load_err(bundle.root)
    assert "graph 'embed_tokens' input 'input_ids': dtype is int32 in the graph, int64 in the manifest" in msg


def test_graph_input_rank_differs_from_manifest(bundle):
    def edit(m):  # seg_proj over [N,X,H] -> [N,X,C]: a valid graph of the wrong rank
        for vi in (m.graph.input[0], m.graph.output[0]):
            d = vi.type.tensor_type.shape.dim.add()
            d.CopyFrom(vi.type.tensor_type.shape.dim[1])
            vi.type.tensor_type.shape.dim[1].Clear()
            vi.type.tensor_type.shape.dim[1].dim_param = "X"
    _rewrite(bundle, "seg_proj", edit)
    msg = _load_err(bundle.root)
    assert "graph 'seg_proj' input 'hidden_states': rank 3 in the graph" in msg


def test_graph_fixes_an_axis_the_manifest_says_dynamic(bundle):
    def edit(m):
        m.graph.input[0].type.tensor_type.shape.dim[0].dim_value = 1
    _rewrite(bundle, "sam2_encoder", edit)
    msg = _load_err(bundle.root)
    assert "graph 'sam2_encoder' input 'image': axis 0 is fixed to 1 in the graph but dynamic ('N')" in msg


def test_graph_output_size_differs_from_manifest(bundle):
    import dataclasses
    import numpy as np

    w = dataclasses.replace(bundle.weights, seg=np.zeros((bundle.dims.H, bundle.dims.C + 1), np.float32))
    model = sb.seg_graph(bundle.dims, w)  # declares [N,C], computes [N,C+1]: onnxruntime reports the latter
    model.graph.output[0].type.tensor_type.shape.dim[1].dim_value = bundle.dims.C + 1
    bundle.write_graph("seg_proj", model)
    msg = _load_err(bundle.root)
    assert (f"graph 'seg_proj' output 'prompt_embeds': axis 1 is {bundle.dims.C + 1} in the graph, "
            f"{bundle.dims.C} in the manifest") in msg


def test_read_manifest_does_not_hash_or_load(bundle):
    (bundle.root / "llm.onnx").write_bytes(b"garbage")  # only load_bundle looks at the files
    m = read_manifest(bundle.root)
    assert m.graphs["llm"].file == "llm.onnx"
    assert "llm.onnx: sha256 mismatch" in _load_err(bundle.root)


def test_manifest_json_is_what_the_builder_wrote(bundle):
    doc = json.loads((bundle.root / "manifest.json").read_text())
    assert doc["graphs"]["llm"]["inputs"][0] == {"name": "inputs_embeds", "dtype": "float32",
                                                 "shape": ["B", "S", bundle.dims.H]}


# --- execution providers ---------------------------------------------------------------------


def test_default_providers_prefer_gpu_then_cpu():
    avail = ["AzureExecutionProvider", "CUDAExecutionProvider", "TensorrtExecutionProvider", "CPUExecutionProvider"]
    c = choose_providers(None, available=avail, env={})
    assert c.providers == ("TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider")
    assert not c.explicit and c.source == "default"
    assert choose_providers(None, available=["CPUExecutionProvider"], env={}).providers == ("CPUExecutionProvider",)


def test_env_and_argument_choose_providers():
    avail = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    c = choose_providers(None, available=avail, env={"GONDOLA_EP": "cuda"})
    assert c.providers == ("CUDAExecutionProvider", "CPUExecutionProvider") and c.explicit and c.source == "GONDOLA_EP"
    c = choose_providers("cpu", available=avail, env={"GONDOLA_EP": "cuda"})  # the argument wins
    assert c.providers == ("CPUExecutionProvider",) and c.source == "argument"


def test_unavailable_provider_is_an_error():
    with pytest.raises(ProviderError) as e:
        choose_providers(None, available=["CPUExecutionProvider"], env={"GONDOLA_EP": "tensorrt"})
    assert "'tensorrt' (from GONDOLA_EP) is not available" in str(e.value) and "available: CPUExecutionProvider" in str(e.value)


def test_a_provider_that_did_not_start_is_an_error():
    c = ProviderChoice(("CUDAExecutionProvider", "CPUExecutionProvider"), True, "argument")
    with pytest.raises(ProviderError, match="graph 'llm': requested CUDAExecutionProvider"):
        check_session_providers(c, "llm", ["CPUExecutionProvider"])
    check_session_providers(ProviderChoice(c.providers, False, "default"), "llm", ["CPUExecutionProvider"])  # default: ok
    assert device_of(["CUDAExecutionProvider", "CPUExecutionProvider"]) == "cuda" and device_of(["CPUExecutionProvider"]) == "cpu"


def test_load_bundle_with_unavailable_ep_fails_before_sessions(bundle, monkeypatch):
    monkeypatch.setenv("GONDOLA_EP", "TensorrtExecutionProvider")
    with pytest.raises(ProviderError, match="TensorrtExecutionProvider"):
        load_bundle(bundle.root)


def test_one_shot_image_graphs_run_without_the_cpu_arena(bundle):
    # the arena would keep the SAM2 encoder's multi-GB peak activations for the life of the session
    b = load_bundle(bundle.root, num_threads=1)
    arena = {g: s.get_session_options().enable_cpu_mem_arena for g, s in b.sessions.items()}
    assert arena == {"vision": False, "sam2_encoder": False, "embed_tokens": True, "llm": True, "seg_proj": True,
                     "sam2_decoder": True}
