"""The Gondola planner on ONNX Runtime: (instruction, history, observation) -> Plan with masks.

One step (docs/bundle.md, "Semantics"): the paper's prompt for the first `vision.max_llm_views`
views → tokens (the bundle's tokenizer, no extra special tokens) → `vision` over those views →
`embed_tokens`, with the image features written over the `<IMG_CONTEXT>` rows view-major →
greedy decoding (`generate.GreedyDecoder`) → text (special tokens kept, stop token dropped) →
`plan_text.parse_plan` → for each [SEG]: its hidden state → `seg_proj` → `sam2_decoder` on every
view's `sam2_encoder` features (all phrases × views in one batch) → the best-IoU mask, bilinear to
the SAM2 image size and then to the camera resolution (Sa2VA's two resizes, composed: `masks.py`),
logit > 0. Text that does not parse, or whose phrases do not match the
[SEG] hidden states, raises PlanParseError (the loop re-plans, then stops safely).

`generate` (text, tokens, [SEG] hidden states, no parsing) and `segment` (hidden states -> masks)
are the two halves of `plan`, public for the equivalence tests and benchmarks; so are the stages
they are made of (`vision_features`, `prompt_embeds`, `encode_views`, `decode_masks`), which
bench/planner.py times one by one on fixed inputs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray

from gondola_rt.errors import PlannerError
from gondola_rt.labels import Label
from gondola_rt.bundle import PLANNER_GRAPHS, Bundle, BundleError, load_bundle
from gondola_rt.interfaces import Observation, Plan
from gondola_rt.loop.plan_text import SEG_TOKEN, ParsedPlan, PlanParseError, format_history, parse_plan
from gondola_rt.planner.generate import Generation, GreedyDecoder
from gondola_rt.planner.masks import masks_from_logits
from gondola_rt.planner.preprocess import check_observation, check_rgb, sam2_pixels, vision_pixels
from gondola_rt.planner.prompt import IMG_CONTEXT, build_prompt
from gondola_rt.bundle.providers import ProviderReport, device_of

STAGES = ("vision", "prefill", "decode", "sam2_encoder", "sam2_decoder", "total")


@dataclass
class StepStats:
    """What one decoding step did (`OnnxPlanner.last_stats`, kept also when `plan` raised)."""

    prompt_tokens: int = 0
    new_tokens: int = 0
    stopped: bool = False  # ended on a stop token (else max_new_tokens)
    llm_views: int = 0
    token_ids: list[int] = field(default_factory=list)  # generated, the stop token included
    text: str = ""  # decoded, special tokens kept, the stop token dropped, stripped
    seg_hidden: NDArray[np.float32] | None = None  # (n, H): one row per [SEG] fed back as input
    timings_ms: dict[str, float] = field(default_factory=dict)


class OnnxPlanner:
    """`Planner` over a model bundle directory. Sessions are created once, here."""

    def __init__(self, bundle_path: str | Path, *, max_new_tokens: int = 64, providers: str | Sequence[str] | None = None,
                 num_threads: int | None = None, cpu_kernels: bool | str | None = None) -> None:
        if max_new_tokens < 1:
            raise PlannerError(f"max_new_tokens must be >= 1, got {max_new_tokens}")
        self.max_new_tokens = int(max_new_tokens)
        self.bundle: Bundle = load_bundle(bundle_path, providers=providers, num_threads=num_threads,
                                          graphs=PLANNER_GRAPHS, cpu_kernels=cpu_kernels)
        m = self.manifest = self.bundle.manifest
        self.tokenizer = _load_tokenizer(self.bundle)
        for tok, want in m.special_tokens.items():
            got = self.tokenizer.token_to_id(tok)
            if got != want:
                raise BundleError(f"{self.bundle.file(m.tokenizer.file)}: token {tok!r} has id {got} in the tokenizer, "
                                  f"{want} in manifest.json special_tokens")
        self.seg_id = m.special_tokens[SEG_TOKEN]
        self.img_context_id = m.special_tokens[IMG_CONTEXT]
        llm = self.bundle.session("llm")
        self.decoder = GreedyDecoder(llm, self.bundle.session("embed_tokens"), num_layers=m.llm.num_layers,
                                     num_kv_heads=m.llm.num_kv_heads, head_dim=m.llm.head_dim,
                                     device=device_of(llm.get_providers()))
        self.last_stats: StepStats | None = None

    # ------------------------------------------------------------------------------------------

    def provider_report(self) -> ProviderReport:
        return self.bundle.provider_report()

    def prompt_ids(self, instruction: str, history: Sequence[Plan], num_views: int) -> tuple[str, NDArray[np.int64]]:
        """The prompt text for `num_views` LLM views and its token ids (no special tokens added)."""
        m = self.manifest
        text = build_prompt(instruction, format_history(history), num_views=num_views,
                            num_image_tokens=m.vision.num_image_tokens, actions=m.actions, template=m.chat_template)
        ids = np.asarray(self.tokenizer.encode(text, add_special_tokens=False).ids, np.int64)
        want = num_views * m.vision.num_image_tokens
        got = int(np.count_nonzero(ids == self.img_context_id))
        if got != want:
            raise BundleError(f"{self.bundle.file(m.tokenizer.file)}: the prompt tokenises to {got} {IMG_CONTEXT} tokens "
                              f"(id {self.img_context_id}), expected {num_views} views x "
                              f"{m.vision.num_image_tokens} = {want}")
        return text, ids

    def generate(self, instruction: str, history: Sequence[Plan], obs: Observation) -> StepStats:
        """Vision, prompt, greedy decoding: the text, its tokens and the [SEG] hidden states (no parsing)."""
        t_start = time.perf_counter()
        m = self.manifest
        rgb = check_observation(obs)
        n_llm = min(rgb.shape[0], m.vision.max_llm_views)
        stats = self.last_stats = StepStats(llm_views=n_llm)
        t = stats.timings_ms = dict.fromkeys(STAGES, 0.0)

        t0 = time.perf_counter()
        feats = self.vision_features(rgb[:n_llm])
        t["vision"] = _ms(t0)

        t0 = time.perf_counter()
        _, ids = self.prompt_ids(instruction, history, n_llm)
        stats.prompt_tokens = len(ids)
        embeds = self.prompt_embeds(ids, feats)
        embed_ms = _ms(t0)
        gen = self.decoder.generate(embeds, stop_ids=m.stop_token_ids, max_new_tokens=self.max_new_tokens,
                                    keep_hidden_of=(self.seg_id,))
        t["prefill"], t["decode"] = embed_ms + gen.prefill_ms, gen.decode_ms
        stats.token_ids, stats.new_tokens, stats.stopped = list(gen.token_ids), len(gen.token_ids), gen.stopped
        stats.text = self._text(gen)
        hs = gen.hidden_states_of(self.seg_id)
        stats.seg_hidden = np.stack(hs) if hs else np.zeros((0, m.llm.hidden_size), np.float32)
        t["total"] = _ms(t_start)
        return stats

    def vision_features(self, rgb: NDArray[np.uint8]) -> NDArray[np.float32]:
        """(K,H,W,3) uint8 views -> (K, num_image_tokens, H_llm) image features (`vision`)."""
        m = self.manifest
        pix = vision_pixels(rgb, m.vision.image_size, m.vision.mean, m.vision.std)
        return self.bundle.session("vision").run(["image_features"], {"pixel_values": pix})[0]

    def prompt_embeds(self, ids: NDArray[np.int64], feats: NDArray[np.float32]) -> NDArray[np.float32]:
        """[1,S,H] LLM input: the token embeddings with the image features over `<IMG_CONTEXT>`, view-major."""
        embeds = self.decoder.embed_ids(ids)
        embeds[0, ids == self.img_context_id] = feats.reshape(-1, feats.shape[-1])
        return embeds

    def encode_views(self, rgb: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
        """(K,H,W,3) uint8 -> `sam2_encoder` outputs (image_embed, feat_s0, feat_s1), batch K."""
        m = self.manifest
        image = sam2_pixels(rgb, m.sam2.image_size, m.sam2.mean, m.sam2.std)
        emb, s0, s1 = self.bundle.session("sam2_encoder").run(["image_embed", "feat_s0", "feat_s1"], {"image": image})
        return emb, s0, s1

    def decode_masks(self, feats: tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]],
                     seg_hidden: Sequence[NDArray[np.float32]], size: tuple[int, int]) -> NDArray[np.bool_]:
        """(P,K,H,W) bool: `seg_proj` of P hidden states, `sam2_decoder` on the K views' features (one
        batch, phrase-major), the best-IoU mask of each, bilinear to `sam2.image_size` and on to
        `size` = (H, W) (`masks.masks_from_logits`), logit > 0."""
        emb, s0, s1 = feats
        K, P = emb.shape[0], len(seg_hidden)
        prompts = self.bundle.session("seg_proj").run(["prompt_embeds"], {"hidden_states": np.stack(seg_hidden)})[0]
        rep = (P,) + (1,) * (emb.ndim - 1)  # batch b = p*K + k: phrase-major, the views repeat
        low, iou = self.bundle.session("sam2_decoder").run(["low_res_masks", "iou_predictions"], {
            "image_embed": np.tile(emb, rep), "feat_s0": np.tile(s0, rep), "feat_s1": np.tile(s1, rep),
            "prompt_embeds": np.ascontiguousarray(np.repeat(prompts, K, axis=0)[:, None, :]),
        })
        best = np.argmax(iou, axis=1)
        logits = low[np.arange(P * K), best]  # (P*K, M, M)
        return masks_from_logits(logits, self.manifest.sam2.image_size, size).reshape(P, K, *size)

    def segment(self, rgb: NDArray[np.uint8], seg_hidden: NDArray[np.float32],
                timings: dict[str, float] | None = None) -> NDArray[np.bool_]:
        """(P,K,H,W) bool masks of P [SEG] hidden states (P,H) on the K views of `rgb` (K,H,W,3)."""
        rgb = check_rgb(rgb, name="segment rgb")
        seg_hidden = np.asarray(seg_hidden, np.float32)
        if seg_hidden.ndim != 2 or seg_hidden.shape[1] != self.manifest.llm.hidden_size or not len(seg_hidden):
            raise PlannerError(f"seg_hidden must be (P,{self.manifest.llm.hidden_size}) with P >= 1, got {seg_hidden.shape}")
        return self._masks(rgb, list(seg_hidden), {} if timings is None else timings)

    def plan(self, instruction: str, history: Sequence[Plan], obs: Observation) -> Plan:
        t_start = time.perf_counter()
        stats = self.generate(instruction, history, obs)
        t = stats.timings_ms
        parsed = self._parse(stats)
        rgb = obs.rgb  # checked by generate
        masks = self._masks(rgb, list(stats.seg_hidden), t) if parsed.seg_count else None
        by_label = dict(zip(parsed.seg_labels, masks)) if masks is not None else {}
        t["total"] = _ms(t_start)
        plan = Plan(
            action=parsed.action,
            object_phrase=parsed.object_phrase,
            location_phrase=parsed.location_phrase,
            text=stats.text,
            object_masks=by_label.get(Label.OBJECT),
            location_masks=by_label.get(Label.LOCATION),
        )
        plan.timings_ms.update(t)
        plan.timings_ms["prompt_tokens"] = float(stats.prompt_tokens)  # counts, not ms
        plan.timings_ms["new_tokens"] = float(stats.new_tokens)
        return plan

    # ------------------------------------------------------------------------------------------

    def _text(self, gen: Generation) -> str:
        ids = gen.token_ids[:-1] if gen.stopped else gen.token_ids
        return self.tokenizer.decode(ids, skip_special_tokens=False).strip()

    def _parse(self, stats: StepStats) -> ParsedPlan:
        parsed = parse_plan(stats.text)
        n_hidden = len(stats.seg_hidden) if stats.seg_hidden is not None else 0
        if n_hidden != parsed.seg_count:
            n_seg = stats.token_ids.count(self.seg_id)
            why = (" (a [SEG] generated last gets no hidden state: generation "
                   f"{'stopped' if stats.stopped else 'hit max_new_tokens'} right after it)"
                   if n_seg > n_hidden else "")
            raise PlanParseError(f"{parsed.seg_count} phrase(s) but {n_hidden} [SEG] hidden state(s) from "
                                 f"{n_seg} generated [SEG] token(s) (id {self.seg_id}){why}", stats.text)
        return parsed

    def _masks(self, rgb: NDArray[np.uint8], seg_hidden: list[NDArray[np.float32]], t: dict[str, float]) -> NDArray[np.bool_]:
        """(P,K,H,W) bool: phrase p's mask in view k."""
        t0 = time.perf_counter()
        feats = self.encode_views(rgb)
        t["sam2_encoder"] = _ms(t0)
        t0 = time.perf_counter()
        masks = self.decode_masks(feats, seg_hidden, rgb.shape[1:3])
        t["sam2_decoder"] = _ms(t0)
        return masks


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _load_tokenizer(bundle: Bundle) -> Any:
    from tokenizers import Tokenizer

    path = bundle.file(bundle.manifest.tokenizer.file)
    try:
        return Tokenizer.from_file(str(path))
    except Exception as e:  # tokenizers raises a bare Exception on bad JSON
        raise BundleError(f"{path}: not a `tokenizers` tokenizer file: {e}") from None
