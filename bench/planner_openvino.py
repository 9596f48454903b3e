"""OpenVINO as a peer engine of bench/planner.py: the same ONNX graphs, the same step, the same inputs.

A user who wants the planner fast on an Intel or AMD CPU without this runtime would hand the
exported graphs to OpenVINO. Three ways are measured:

- `ov-fp32`: OpenVINO's CPU plugin on the fp32 bundle's graphs (f32 inference precision, so no
  bf16 down-conversion on CPUs that have it);
- `ov-int8`: OpenVINO on the runtime's own int8 bundle (ONNX Runtime's dynamic quantisation:
  DynamicQuantizeLinear + MatMulInteger, which OpenVINO reads);
- `ov-nncf`: OpenVINO's own int8 of the fp32 graphs: `nncf.quantize` (static, calibrated on the
  benchmark's views) for the two image towers, `nncf.compress_weights` (int8 weights) for the LLM,
  the [SEG] projection and the SAM2 decoder.

The step mirrors `OrtEngine.step` stage by stage: the runtime's preprocessing and mask
post-processing (numpy), the graphs through OpenVINO compiled models. OpenVINO has no in-place
KV binding, so the `llm` graph's `present.*` outputs are fed back as the next `past_key_values.*`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from step_parts import ms, now, teacher_forced, time_mask_decoders

OV_ENGINES = ("ov-fp32", "ov-int8", "ov-nncf")
OV_BUNDLE_OF = {"ov-fp32": "fp32", "ov-int8": "int8", "ov-nncf": "fp32"}
OV_LABELS = {"ov-fp32": "OpenVINO fp32", "ov-int8": "OpenVINO on the int8 ONNX", "ov-nncf": "OpenVINO int8 (nncf)"}
GRAPHS = ("vision", "embed_tokens", "llm", "seg_proj", "sam2_encoder", "sam2_decoder")
STATIC_INT8 = ("vision", "sam2_encoder")  # nncf.quantize with calibration; the rest: int8 weights


class _Compiled:
    """One OpenVINO compiled model behind a small `run(feeds) -> {name: array}` call."""

    def __init__(self, compiled: Any) -> None:
        self.compiled = compiled
        self.request = compiled.create_infer_request()
        self._out_names = [set(o.get_names()) for o in compiled.outputs]

    def run(self, feeds: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        res = self.request.infer(feeds)
        out = {}
        for port, names in zip(self.compiled.outputs, self._out_names):
            arr = np.asarray(res[port])
            for n in names:
                out[n] = arr
        return out


def ov_version() -> str:
    import openvino as ov

    return str(ov.__version__)


def _calibration(name: str, rgb: np.ndarray, manifest: Any) -> list[dict[str, np.ndarray]]:
    from gondola_rt.planner.preprocess import sam2_pixels, vision_pixels

    m = manifest
    if name == "vision":
        pix = vision_pixels(rgb, m.vision.image_size, m.vision.mean, m.vision.std)
        return [{"pixel_values": pix[i:i + 1]} for i in range(len(pix))]
    pix = sam2_pixels(rgb, m.sam2.image_size, m.sam2.mean, m.sam2.std)
    return [{"image": pix[i:i + 1]} for i in range(len(pix))]


class OvEngine:
    """The planning step on OpenVINO compiled models of one bundle's graphs."""

    def __init__(self, name: str, bundle: Path, threads: int, *, step_out: Any, phrases: int,
                 calib_rgb: np.ndarray | None = None) -> None:
        import openvino as ov

        from gondola_rt.bundle import read_manifest

        self.name = name
        self.step_out, self.phrases = step_out, phrases  # bench/planner.py's StepOut and phrase count
        self.manifest = m = read_manifest(bundle)
        core = ov.Core()
        config = {"INFERENCE_NUM_THREADS": int(threads), "INFERENCE_PRECISION_HINT": "f32",
                  "PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1}
        self.graphs: dict[str, _Compiled] = {}
        weight_bytes = 0
        for g in GRAPHS:
            model = core.read_model(str(Path(bundle) / m.graphs[g].file))
            if name == "ov-nncf":
                model = self._nncf(g, model, calib_rgb)
            if g == "llm":
                weight_bytes = _const_bytes(model)
            self.graphs[g] = _Compiled(core.compile_model(model, "CPU", config))
        self.weight_bytes = weight_bytes
        self.cpu_kernels: dict = {}
        L = m.llm
        self.past = [f"past_key_values.{i}.{k}" for i in range(L.num_layers) for k in ("key", "value")]
        self.present = [f"present.{i}.{k}" for i in range(L.num_layers) for k in ("key", "value")]
        self.img_ctx = m.special_tokens["<IMG_CONTEXT>"]

    def _nncf(self, graph: str, model: Any, calib_rgb: np.ndarray | None) -> Any:
        import logging

        import nncf

        nncf.set_log_level(logging.ERROR)

        if graph in STATIC_INT8:
            if calib_rgb is None:
                raise ValueError("ov-nncf needs calibration views for the image towers")
            data = _calibration(graph, calib_rgb, self.manifest)
            return nncf.quantize(model, nncf.Dataset(data), subset_size=len(data),
                                 model_type=nncf.ModelType.TRANSFORMER)
        return nncf.compress_weights(model, mode=nncf.CompressWeightsMode.INT8_ASYM)

    def _llm(self, embeds: np.ndarray, start: int, cache: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list]:
        s = embeds.shape[1]
        feeds = {"inputs_embeds": np.ascontiguousarray(embeds, np.float32),
                 "attention_mask": np.ones((1, start + s), np.int64),
                 "position_ids": np.arange(start, start + s, dtype=np.int64)[None]}
        feeds.update(zip(self.past, cache))
        out = self.graphs["llm"].run(feeds)
        return out["logits"], out["hidden_states"], [out[n] for n in self.present]

    def _embed(self, ids: np.ndarray) -> np.ndarray:
        return self.graphs["embed_tokens"].run({"input_ids": np.asarray(ids, np.int64).reshape(1, -1)})["inputs_embeds"]

    def step(self, inp: Any) -> Any:
        from gondola_rt.planner.masks import masks_from_logits
        from gondola_rt.planner.preprocess import sam2_pixels, vision_pixels

        m, t = self.manifest, {}
        K, H, W = inp.rgb.shape[:3]
        t_start = t0 = now()
        pix = vision_pixels(inp.rgb, m.vision.image_size, m.vision.mean, m.vision.std)
        feats = self.graphs["vision"].run({"pixel_values": pix})["image_features"]
        t["vision"] = ms(t0)
        t0 = now()
        embeds = self._embed(inp.ids).copy()
        embeds[0, inp.ids == self.img_ctx] = feats.reshape(-1, feats.shape[-1])
        cap = len(inp.ids) + len(inp.forced)
        cache = [np.zeros((1, m.llm.num_kv_heads, cap, m.llm.head_dim), np.float32) for _ in self.past]
        logits, _, cache = self._llm(embeds, 0, cache)
        preds = [int(np.argmax(logits[0, -1]))]
        t["prefill"] = ms(t0)
        first = logits[0, -1].copy()
        state = {"cache": cache}

        def step(tok: int, pos: int) -> tuple[np.ndarray, np.ndarray]:
            logits, hidden, state["cache"] = self._llm(self._embed(np.array([tok])), pos, state["cache"])
            return logits, hidden

        t0 = now()
        more, hidden_rows, tok_ms = teacher_forced(step, inp.forced, len(inp.ids))
        preds += more
        t["decode"] = ms(t0)
        del cache, state
        seg = np.stack(hidden_rows[-self.phrases:])
        t0 = now()
        image = sam2_pixels(inp.rgb, m.sam2.image_size, m.sam2.mean, m.sam2.std)
        enc = self.graphs["sam2_encoder"].run({"image": image})
        sam = (enc["image_embed"], enc["feat_s0"], enc["feat_s1"])
        t["sam2_encoder"] = ms(t0)

        def decode(hs: np.ndarray) -> np.ndarray:
            P = hs.shape[0]
            prompts = self.graphs["seg_proj"].run({"hidden_states": hs})["prompt_embeds"]
            rep = (P,) + (1,) * (sam[0].ndim - 1)
            out = self.graphs["sam2_decoder"].run({
                "image_embed": np.tile(sam[0], rep), "feat_s0": np.tile(sam[1], rep), "feat_s1": np.tile(sam[2], rep),
                "prompt_embeds": np.ascontiguousarray(np.repeat(prompts, K, axis=0)[:, None, :])})
            low, iou = out["low_res_masks"], out["iou_predictions"]
            logits_best = low[np.arange(P * K), np.argmax(iou, axis=1)]
            return masks_from_logits(logits_best, m.sam2.image_size, (H, W)).reshape(P, K, H, W)

        masks = time_mask_decoders(decode, seg, t, t_start)
        return self.step_out(t, tok_ms, feats, first, preds, seg, masks)


def _const_bytes(model: Any) -> int:
    """Bytes of the model's constants (its weights as OpenVINO holds them)."""
    total = 0
    for op in model.get_ops():
        if op.get_type_name() == "Constant":
            total += int(op.get_byte_size())
    return total
