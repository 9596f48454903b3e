"""Gondola torch model, Sa2VA checkpoint layout, strict loader and tiny-checkpoint writer."""

from __future__ import annotations

import json
import shutil

import pytest
import torch
import torch.nn.functional as F
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from export.gondola.checkpoint import (
    EMBED, LM_HEAD, CheckpointError, build_empty_planner, expected_tensors, load_checkpoint, package_name,
)
from export.gondola.config import ConfigError, GondolaConfig, Sam2Config
from export.gondola.meta_weights import empty_weights, materialize_zeros
from export.gondola.sam2_model import build_sam2_model, to_checkpoint_name
from export.gondola.templates import TEMPLATES, chat_template
from export.gondola.tiny import PRESETS, preset_config, write_tiny_checkpoint

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def ckpt_dirs(tmp_path_factory):
    root = tmp_path_factory.mktemp("gondola_ckpt")
    return {
        "tiny-a": write_tiny_checkpoint(root / "a", "tiny-a", seed=1),
        "tiny-b": write_tiny_checkpoint(root / "b", "tiny-b", seed=2, shards=3),
    }


@pytest.fixture(scope="session")
def loaded(ckpt_dirs):
    return {k: load_checkpoint(v) for k, v in ckpt_dirs.items()}


def _file_tensors(path) -> dict[str, torch.Tensor]:
    out = {}
    for f in sorted(path.glob("*.safetensors")):
        with safe_open(str(f), framework="pt") as st:
            for k in st.keys():
                assert k not in out, f"{k} stored twice"
                out[k] = st.get_tensor(k)
    return out


def _copy(src, tmp_path, name="ckpt"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


# -- round trip ----------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["tiny-a", "tiny-b"])
def test_load_round_trips_every_tensor(preset, ckpt_dirs, loaded):
    ck = loaded[preset]
    files = _file_tensors(ckpt_dirs[preset])
    state = ck.model.state_dict()
    expected = set(expected_tensors(ck.model))
    tied = ck.config.tie_word_embeddings
    assert tied == PRESETS[preset]["llm"]["tie_word_embeddings"]
    # nothing missing, nothing left over (the tied head is the one name a file may omit)
    assert set(files) == (expected - {LM_HEAD} if tied else expected)
    for key, t in files.items():
        assert torch.equal(state[package_name(key)], t.float()), key
    assert all(p.dtype == torch.float32 and p.device.type == "cpu" for p in ck.model.parameters())
    assert not ck.model.training
    head = ck.model.language_model.lm_head.weight
    embed = ck.model.language_model.model.embed_tokens.weight
    assert (head is embed) == tied
    if not tied:
        assert not torch.equal(head, embed)


def test_fuser_gamma_is_stored_as_g_weight(ckpt_dirs, loaded):
    files = _file_tensors(ckpt_dirs["tiny-b"])
    stored = sorted(k for k in files if "fuser" in k and k.endswith(("g_weight", "gamma")))
    assert stored == [f"grounding_encoder.sam2_model.memory_encoder.fuser.layers.{i}.g_weight" for i in range(2)]
    layer = loaded["tiny-b"].model.grounding_encoder.sam2_model.memory_encoder.fuser.layers[1]
    torch.testing.assert_close(layer.gamma, files[stored[1]], rtol=0, atol=0)
    assert to_checkpoint_name("a.gamma") == "a.g_weight" and package_name("a.g_weight") == "a.gamma"


def test_sharded_checkpoint_has_an_index_matching_the_shards(ckpt_dirs):
    path = ckpt_dirs["tiny-b"]
    index = json.loads((path / "model.safetensors.index.json").read_text())
    shards = sorted(p.name for p in path.glob("model-*.safetensors"))
    assert shards == [f"model-0000{i}-of-00003.safetensors" for i in (1, 2, 3)]
    assert sorted(set(index["weight_map"].values())) == shards
    for shard in shards:
        with safe_open(str(path / shard), framework="pt") as st:
            assert st.keys(), shard
            assert all(index["weight_map"][k] == shard for k in st.keys())
    assert index["metadata"]["total_size"] == sum(t.numel() * t.element_size() for t in _file_tensors(path).values())


def test_writer_is_deterministic_per_seed(tmp_path, ckpt_dirs):
    again = write_tiny_checkpoint(tmp_path / "again", "tiny-a", seed=1)
    other = write_tiny_checkpoint(tmp_path / "other", "tiny-a", seed=5)
    ref, same, diff = (_file_tensors(p) for p in (ckpt_dirs["tiny-a"], again, other))
    assert all(torch.equal(ref[k], same[k]) for k in ref)
    assert (again / "tokenizer.json").read_text() == (ckpt_dirs["tiny-a"] / "tokenizer.json").read_text()
    assert not torch.equal(ref["mlp1.1.weight"], diff["mlp1.1.weight"])


def test_writer_perturbs_constants(ckpt_dirs):
    files = _file_tensors(ckpt_dirs["tiny-b"])
    for key in ("vision_model.encoder.layers.0.ls1", "vision_model.encoder.layers.0.norm1.weight",
                "vision_model.encoder.layers.0.attn.q_norm.weight", "vision_model.embeddings.position_embedding",
                "mlp1.0.bias", "language_model.model.norm.weight", "grounding_encoder.sam2_model.no_mem_embed",
                "grounding_encoder.sam2_model.memory_encoder.fuser.layers.0.g_weight"):
        t = files[key].float()
        assert t.numel() > 1 and t.std() > 0.01, key


def test_tokenizer_and_template_come_from_the_checkpoint(loaded):
    for preset, ck in loaded.items():
        assert ck.template == chat_template(PRESETS[preset]["template"])
        assert ck.config.vocab_size == ck.tokenizer.get_vocab_size(with_added_tokens=True)
        assert set(ck.special_token_ids) == {"[SEG]", "<p>", "</p>", "<img>", "</img>", "<IMG_CONTEXT>"}
        words = TEMPLATES[ck.template.name]["STOP_WORDS"]
        assert ck.stop_token_ids == [ck.tokenizer.token_to_id(w) for w in words]
        ids = ck.tokenizer.encode("grasp <p> red cube </p>[SEG].<IMG_CONTEXT><IMG_CONTEXT>", add_special_tokens=False).ids
        assert ids.count(ck.special_token_ids["[SEG]"]) == 1 and ids.count(ck.special_token_ids["<IMG_CONTEXT>"]) == 2
    assert loaded["tiny-b"].template.name == "phi3_chat" and loaded["tiny-b"].stop_token_ids != loaded["tiny-a"].stop_token_ids


# -- strictness ----------------------------------------------------------------------------------
def test_missing_tensor_is_named(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    tensors = load_file(path / "model.safetensors")
    gone = "grounding_encoder.sam2_model.sam_mask_decoder.iou_prediction_head.layers.0.weight"
    del tensors[gone]
    save_file(tensors, path / "model.safetensors")
    with pytest.raises(CheckpointError, match="missing") as e:
        load_checkpoint(path)
    assert gone in str(e.value) and str(path) in str(e.value)


def test_extra_tensor_is_named_with_its_file(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-b"], tmp_path)
    shard = path / "model-00002-of-00003.safetensors"
    tensors = load_file(shard)
    tensors["grounding_encoder.sam2_model.leftover.weight"] = torch.zeros(2)
    save_file(tensors, shard)
    index = json.loads((path / "model.safetensors.index.json").read_text())
    index["weight_map"]["grounding_encoder.sam2_model.leftover.weight"] = shard.name
    (path / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match="not part of the model") as e:
        load_checkpoint(path)
    assert "grounding_encoder.sam2_model.leftover.weight (in model-00002-of-00003.safetensors)" in str(e.value)


def test_single_file_next_to_an_index_is_refused(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-b"], tmp_path)
    shutil.copy(path / "model-00001-of-00003.safetensors", path / "model.safetensors")
    with pytest.raises(CheckpointError, match="both model.safetensors and model.safetensors.index.json"):
        load_checkpoint(path)


def test_tensor_outside_the_index_is_refused(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-b"], tmp_path)
    shard = path / "model-00001-of-00003.safetensors"
    tensors = load_file(shard)
    tensors["vision_model.extra"] = torch.zeros(2)
    save_file(tensors, shard)
    with pytest.raises(CheckpointError, match="vision_model.extra"):
        load_checkpoint(path)


def test_wrong_shape_is_named(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    tensors = load_file(path / "model.safetensors")
    tensors["mlp1.1.weight"] = tensors["mlp1.1.weight"][:, :-1].contiguous()
    save_file(tensors, path / "model.safetensors")
    with pytest.raises(CheckpointError, match=r"mlp1\.1\.weight.*shape \[32, 127\].*\[32, 128\]"):
        load_checkpoint(path)


def test_tied_head_that_differs_is_refused(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    cfg = json.loads((path / "config.json").read_text())
    cfg["llm_config"]["tie_word_embeddings"] = True
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="lm_head.weight differs"):
        load_checkpoint(path)
    tensors = load_file(path / "model.safetensors")
    tensors[LM_HEAD] = tensors[EMBED].clone()
    save_file(tensors, path / "model.safetensors")
    ck = load_checkpoint(path)  # an equal copy is fine (what an un-deduplicated save writes)
    assert ck.model.language_model.lm_head.weight is ck.model.language_model.model.embed_tokens.weight


@pytest.mark.parametrize("key", ["llm_config.num_key_value_heads", "vision_config.qk_normalization", "ps_version", "template"])
def test_missing_config_key_is_named(key, ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    cfg = json.loads((path / "config.json").read_text())
    *parents, leaf = key.split(".")
    node = cfg
    for p in parents:
        node = node[p]
    del node[leaf]
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match=f"'{key}' is missing") as e:
        load_checkpoint(path)
    assert str(path / "config.json") in str(e.value)


@pytest.mark.parametrize("name", ["tokenizer.json", "config.json", "model.safetensors"])
def test_missing_file_is_named(name, ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    (path / name).unlink()
    with pytest.raises(FileNotFoundError, match=name.replace(".", r"\.")):
        load_checkpoint(path)


def test_missing_shard_and_missing_dir_are_named(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-b"], tmp_path)
    (path / "model-00003-of-00003.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model-00003-of-00003.safetensors"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "nowhere")


def test_tokenizer_without_seg_token_is_named(ckpt_dirs, tmp_path):
    path = _copy(ckpt_dirs["tiny-a"], tmp_path)
    tok = json.loads((path / "tokenizer.json").read_text())
    tok["added_tokens"] = [t for t in tok["added_tokens"] if t["content"] != "[SEG]"]
    (path / "tokenizer.json").write_text(json.dumps(tok))
    with pytest.raises(CheckpointError, match=r"'\[SEG\]'") as e:
        load_checkpoint(path)
    assert "tokenizer.json" in str(e.value)


def test_config_values_are_validated():
    base = preset_config("tiny-a", vocab_size=100, bos_id=0, eos_id=1)
    GondolaConfig.from_dict(base)
    cases = [
        (("ps_version",), "v3", "ps_version"),
        (("model_type",), "internvl_chat", "model_type"),
        (("llm_config", "architectures"), ["LlamaForCausalLM"], "llm_config.architectures"),
        (("llm_config", "num_key_value_heads"), 3, "llm_config.num_key_value_heads"),
        (("vision_config", "norm_type"), "batch_norm", "vision_config.norm_type"),
        (("sam2_config", "global_att_blocks"), [1], "sam2_config.global_att_blocks"),
        (("sam2_config", "backbone_channel_list"), [64, 32, 16, 16], "sam2_config.backbone_channel_list"),
        (("sam2_config", "stages"), [1, 1, 1], "sam2_config.stages"),
        (("downsample_ratio",), 0.3, "downsample_ratio"),
    ]
    for path, value, named in cases:
        cfg = json.loads(json.dumps(base))
        node = cfg
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
        with pytest.raises(ConfigError, match=f"'{named}'"):
            GondolaConfig.from_dict(cfg)
    with pytest.raises(KeyError, match="known templates: internlm2_chat, phi3_chat, qwen_chat"):
        chat_template("vicuna")
    assert chat_template("qwen-chat").name == "qwen_chat"


# -- SAM2 layout ---------------------------------------------------------------------------------
# Names and totals of Sa2VA's hard-coded SAM2 (sam2.py, SAM2.0 hiera-L), as its own code builds them.
SA2VA_SAM2_KEYS = [
    "image_encoder.trunk.pos_embed", "image_encoder.trunk.pos_embed_window",
    "image_encoder.trunk.patch_embed.proj.weight", "image_encoder.trunk.blocks.0.attn.qkv.weight",
    "image_encoder.trunk.blocks.2.proj.weight", "image_encoder.trunk.blocks.47.mlp.layers.1.bias",
    "image_encoder.neck.convs.3.conv.weight", "memory_attention.layers.3.cross_attn_image.k_proj.weight",
    "memory_attention.layers.0.self_attn.out_proj.bias", "memory_attention.norm.weight",
    "memory_encoder.mask_downsampler.encoder.12.weight", "memory_encoder.pix_feat_proj.weight",
    "memory_encoder.fuser.layers.0.dwconv.weight", "memory_encoder.fuser.layers.0.g_weight",
    "memory_encoder.fuser.layers.1.g_weight", "memory_encoder.out_proj.weight",
    "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix", "sam_prompt_encoder.not_a_point_embed.weight",
    "sam_prompt_encoder.no_mask_embed.weight", "sam_prompt_encoder.point_embeddings.3.weight",
    "sam_prompt_encoder.mask_downscaling.6.weight", "sam_mask_decoder.iou_token.weight",
    "sam_mask_decoder.obj_score_token.weight", "sam_mask_decoder.transformer.final_attn_token_to_image.q_proj.weight",
    "sam_mask_decoder.conv_s0.weight", "sam_mask_decoder.conv_s1.bias",
    "sam_mask_decoder.output_hypernetworks_mlps.3.layers.2.weight", "sam_mask_decoder.iou_prediction_head.layers.0.weight",
    "sam_mask_decoder.pred_obj_score_head.layers.2.weight", "obj_ptr_proj.layers.2.weight",
    "mask_downsample.weight", "maskmem_tpos_enc", "no_mem_embed", "no_mem_pos_enc", "no_obj_ptr",
]
SA2VA_SAM2_COUNT, SA2VA_SAM2_NUMEL = 900, 224_430_386


def test_default_sam2_matches_sa2va_layout():
    with empty_weights():
        sam = build_sam2_model(Sam2Config())
    state = {to_checkpoint_name(k): v for k, v in sam.state_dict(keep_vars=True).items()}
    assert len(state) == SA2VA_SAM2_COUNT
    assert sum(v.numel() for v in state.values()) == SA2VA_SAM2_NUMEL
    missing = [k for k in SA2VA_SAM2_KEYS if k not in state]
    assert not missing
    assert not any(k.endswith(".gamma") for k in state)
    assert tuple(state["maskmem_tpos_enc"].shape) == (7, 1, 1, 64)
    assert tuple(state["image_encoder.trunk.blocks.0.attn.qkv.weight"].shape) == (432, 144)
    assert state["image_encoder.trunk.blocks.0.attn.qkv.weight"].device.type == "meta"  # nothing allocated


def test_full_planner_without_sam2_config_uses_hiera_l():
    cfg = preset_config("sa2va-1b", vocab_size=151_674, bos_id=0, eos_id=1)
    del cfg["sam2_config"]
    config = GondolaConfig.from_dict(cfg)
    assert config.sam2_config == Sam2Config() and not config.sam2_config_in_file
    model = build_empty_planner(config)
    names = list(expected_tensors(model))
    assert {n.split(".")[0] for n in names} == {"vision_model", "language_model", "mlp1", "text_hidden_fcs", "grounding_encoder"}
    sam = [n for n in names if n.startswith("grounding_encoder.sam2_model.")]
    assert len(sam) == SA2VA_SAM2_COUNT
    assert "grounding_encoder.sam2_model.memory_encoder.fuser.layers.0.g_weight" in names
    for n in ("text_hidden_fcs.0.weight", "text_hidden_fcs.2.bias", "mlp1.0.weight", "mlp1.3.weight",
              "vision_model.embeddings.class_embedding", "vision_model.encoder.layers.23.ls2",
              "language_model.model.layers.23.self_attn.k_proj.bias", LM_HEAD):
        assert n in names, n
    assert not any(".q_norm." in n for n in names)  # qk_normalization off for InternViT-300M
    assert config.to_dict()["llm_config"] == cfg["llm_config"] and "sam2_config" not in config.to_dict()


def test_sa2va_1b_preset_has_the_real_shapes():
    cfg = preset_config("sa2va-1b", vocab_size=151_674, bos_id=0, eos_id=1)
    model = build_empty_planner(GondolaConfig.from_dict(cfg))
    numel = lambda prefix: sum(p.numel() for n, p in model.named_parameters() if n.startswith(prefix))  # noqa: E731
    assert 300e6 < numel("vision_model.") < 310e6            # InternViT-300M
    assert 490e6 < numel("language_model.") < 500e6          # Qwen2.5-0.5B (tied head counted once)
    assert 27e6 < numel("grounding_encoder.") < 40e6         # hiera-tiny trunk + SAM2 heads
    assert tuple(model.mlp1[1].weight.shape) == (896, 4096)
    assert tuple(model.text_hidden_fcs[2].weight.shape) == (256, 896)
    assert model.language_model.lm_head.weight is model.language_model.model.embed_tokens.weight


# -- model pieces --------------------------------------------------------------------------------
def test_extract_feature_and_pixel_shuffle_versions(loaded):
    model = loaded["tiny-a"].model
    x = torch.randn(2, 3, 448, 448, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        feats = model.extract_feature(x)
    assert feats.shape == (2, 256, 32) and model.num_image_tokens == 256
    grid = torch.randn(2, 32, 32, 8)
    assert model.ps_version == "v2"
    v2 = model.pixel_shuffle(grid)
    model.ps_version = "v1"
    try:
        v1 = model.pixel_shuffle(grid)
    finally:
        model.ps_version = "v2"
    assert v2.shape == v1.shape == (2, 16, 16, 32)
    assert not torch.equal(v1, v2)
    torch.testing.assert_close(v1, v2.transpose(1, 2), rtol=0, atol=0)
    # v2 keeps rows and columns: output pixel (i, j) packs the 2x2 input block at (2i, 2j)
    torch.testing.assert_close(v2[:, 3, 5, :8], grid[:, 6, 10], rtol=0, atol=0)


def test_vit_follows_sa2va_forward(loaded):
    """Sa2VA's InternViT math written out once more: bicubic pos-embed resize, layer scales, CLS drop."""
    model = loaded["tiny-b"].model  # rms_norm + qk_normalization
    vit = model.vision_model
    x = torch.randn(1, 3, 448, 448, generator=torch.Generator().manual_seed(3))
    emb = vit.embeddings
    with torch.no_grad():
        patches = emb.patch_embedding(x).flatten(2).transpose(1, 2)
        pos = emb.position_embedding[:, 1:].reshape(1, 32, 32, -1).permute(0, 3, 1, 2)
        pos = F.interpolate(pos, size=(32, 32), mode="bicubic", align_corners=False).reshape(1, -1, 1024).permute(0, 2, 1)
        h = torch.cat([emb.class_embedding, patches], 1) + torch.cat([emb.position_embedding[:, :1], pos], 1)
        for layer in vit.encoder.layers:
            a = layer.attn
            y = layer.norm1(h)
            q, k, v = a.qkv(y).reshape(1, 1025, 3, a.num_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
            q = a.q_norm(q.transpose(1, 2).flatten(-2)).view(1, 1025, a.num_heads, -1).transpose(1, 2)
            k = a.k_norm(k.transpose(1, 2).flatten(-2)).view(1, 1025, a.num_heads, -1).transpose(1, 2)
            att = ((q * a.scale) @ k.transpose(-2, -1)).softmax(-1)
            h = h + a.proj((att @ v).transpose(1, 2).reshape(1, 1025, -1)) * layer.ls1
            h = h + layer.mlp(layer.norm2(h)) * layer.ls2
        want = model.mlp1(model.pixel_shuffle(h[:, 1:].reshape(1, 32, 32, -1)).reshape(1, 256, -1))
        got = model.extract_feature(x)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)


def test_sam2_pieces_match_the_package_paths(loaded):
    model = loaded["tiny-a"].model
    sam = model.grounding_encoder.sam2_model
    c = Sam2Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in PRESETS["tiny-a"]["sam2"].items()})
    img = torch.randn(3, 3, c.image_size, c.image_size, generator=torch.Generator().manual_seed(4))
    prompt = torch.randn(3, 1, c.d_model, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        embed, s0, s1 = model.sam2_encode(img)
        assert embed.shape == (3, c.d_model, c.embed_size, c.embed_size)
        assert s0.shape == (3, c.d_model // 8, 4 * c.embed_size, 4 * c.embed_size)
        assert s1.shape == (3, c.d_model // 4, 2 * c.embed_size, 2 * c.embed_size)
        # SAM2's own route for an initial conditioning frame with directly_add_no_mem_embed
        _, feats, _, sizes = sam._prepare_backbone_features(sam.forward_image(img))
        want = (feats[-1] + sam.no_mem_embed).permute(1, 2, 0).reshape(3, c.d_model, *sizes[-1])
        torch.testing.assert_close(embed, want, rtol=0, atol=0)
        torch.testing.assert_close(s0, feats[0].permute(1, 2, 0).reshape(3, -1, *sizes[0]), rtol=0, atol=0)
        # the prompt encoder with Sa2VA's dummy point (label -1) and no mask, then the [SEG] embedding appended
        sparse, dense = sam.sam_prompt_encoder(points=(torch.zeros(3, 1, 2), -torch.ones(3, 1, dtype=torch.int32)),
                                               boxes=None, masks=None)
        masks_ref, iou_ref, _, _ = sam.sam_mask_decoder(
            image_embeddings=embed, image_pe=sam.sam_prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=torch.cat([sparse, prompt], 1), dense_prompt_embeddings=dense,
            multimask_output=True, repeat_image=False, high_res_features=[s0, s1])
        masks, iou = model.sam2_decode(embed, s0, s1, prompt)
    assert masks.shape == (3, 3, c.mask_size, c.mask_size) and iou.shape == (3, 3)
    torch.testing.assert_close(masks, masks_ref, rtol=0, atol=0)
    torch.testing.assert_close(iou, iou_ref, rtol=0, atol=0)
    assert masks.abs().mean() > 0.05  # random weights still give non-trivial logits


def test_materialize_zeros_gives_runnable_skeleton():
    model = build_empty_planner(GondolaConfig.from_dict(preset_config("tiny-a", vocab_size=100, bos_id=0, eos_id=1)))
    materialize_zeros(model)
    with torch.no_grad():
        assert model.embed_tokens(torch.tensor([[1, 2]])).shape == (1, 2, 32)
