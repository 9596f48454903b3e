"""The paper's objectives (section 3.3) on one batch, through the same pieces the export cuts.

- plan: next-token cross-entropy on the answer tokens (plan text, [SEG] and the stop word);
- grounding: for each [SEG], the last-layer hidden state where [SEG] is the input token (Sa2VA's
  `get_seg_hidden_states`) -> `text_hidden_fcs` -> SAM2's mask decoder on the sample's views
  (image encoder + decoder, no memory: `GondolaPlanner.sam2_encode/sam2_decode`); the logits
  resized as the runtime does (bilinear to the SAM2 size, then to the camera size); BCE + Dice.

From scratch the LLM's last hidden state at [SEG] collapses to one vector whatever the phrase (the
next-token loss there is the same "." for every phrase, and the decoder, never given a varying
prompt, learns to ignore it): the masks then find "an object", not the named one. The paper starts
from a pretrained LLM whose hidden states already carry the phrase; from scratch, an auxiliary loss
(`PhraseHead`, training only, not exported) makes the prompt name the phrase's words (multi-label
BCE over the training phrases' words), which gives the decoder something to condition on.

From scratch the decoder's IoU head starts random, so the runtime's best-IoU pick would choose a
random one of the three masks: every mask gets the grounding loss, and the IoU head learns each
mask's real IoU (MSE), so the pick is meaningful once trained.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from export.gondola.model import GondolaPlanner

from .data import IGNORE, Batch, phrase_words


class PhraseHead(torch.nn.Module):
    """Training-only probe: the words of each [SEG]'s phrase from its SAM2 prompt vector."""

    def __init__(self, prompt_dim: int, words: list[str]):
        super().__init__()
        self.words = list(words)
        self.index = {w: i for i, w in enumerate(self.words)}
        self.linear = torch.nn.Linear(prompt_dim, len(self.words))

    def targets(self, phrases: list[str]) -> torch.Tensor:
        t = torch.zeros(len(phrases), len(self.words))
        for i, p in enumerate(phrases):
            for w in phrase_words(p):
                if w in self.index:
                    t[i, self.index[w]] = 1.0
        return t

    def loss(self, prompts: torch.Tensor, phrases: list[str]) -> torch.Tensor:
        t = self.targets(phrases).to(prompts.device)
        return F.binary_cross_entropy_with_logits(self.linear(prompts), t)


@dataclass
class StepOut:
    loss: torch.Tensor
    parts: dict[str, float]
    logits: torch.Tensor | None = None
    mask_logits: torch.Tensor | None = None   # [P,V,3,H,W] at camera size
    iou_pred: torch.Tensor | None = None      # [P,V,3]
    prompts: torch.Tensor | None = None       # [P,C] the SAM2 prompt of each [SEG]


def dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """1 - (2|P∩G| + eps) / (|P| + |G| + eps) per mask (soft P = sigmoid), averaged."""
    p = logits.sigmoid().flatten(1)
    g = target.flatten(1)
    return (1 - (2 * (p * g).sum(1) + eps) / (p.sum(1) + g.sum(1) + eps)).mean()


def upsample(logits: torch.Tensor, sam2_size: int, size: tuple[int, int]) -> torch.Tensor:
    """[N,m,m] -> [N,H,W]: bilinear (half-pixel) to sam2_size, then to `size` (Sa2VA's two resizes)."""
    x = F.interpolate(logits[:, None], size=(sam2_size, sam2_size), mode="bilinear", align_corners=False)
    if tuple(size) != (sam2_size, sam2_size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)
    return x[:, 0]


def image_embeds(model: GondolaPlanner, batch: Batch, ctx_id: int) -> torch.Tensor:
    feats = model.extract_feature(batch.vision)  # [B*K, n, H] sample-major, view-major
    embeds = model.embed_tokens(batch.input_ids)
    sel = batch.input_ids == ctx_id
    if int(sel.sum()) != feats.shape[0] * feats.shape[1]:
        raise ValueError(f"batch has {int(sel.sum())} image-context tokens but {feats.shape[0]} views give "
                         f"{feats.shape[0] * feats.shape[1]} features")
    embeds = embeds.clone()
    embeds[sel] = feats.reshape(-1, feats.shape[-1]).to(embeds.dtype)
    return embeds


def forward(model: GondolaPlanner, batch: Batch, *, ctx_id: int, seg_id: int, w_plan: float = 1.0,
            w_bce: float = 1.0, w_dice: float = 1.0, w_iou: float = 0.1, keep: bool = False,
            phrase_head: PhraseHead | None = None, w_phrase: float = 1.0) -> StepOut:
    embeds = image_embeds(model, batch, ctx_id)
    out = model.language_model.model(inputs_embeds=embeds, attention_mask=batch.attention_mask, use_cache=False)
    hidden = out.last_hidden_state  # post final norm
    logits = model.language_model.lm_head(hidden)
    shift_logits = logits[:, :-1].reshape(-1, logits.shape[-1])
    shift_labels = batch.labels[:, 1:].reshape(-1)
    plan = F.cross_entropy(shift_logits, shift_labels, ignore_index=IGNORE)
    parts = {"plan": plan.item()}
    loss = w_plan * plan
    mask_logits = iou_pred = None
    seg_pos = (batch.input_ids == seg_id) & (batch.attention_mask > 0)
    if batch.gt is not None and int(seg_pos.sum()):
        seg_hidden = hidden[seg_pos]  # [P,H], sample-major then position: the [SEG] order
        prompts = model.text_hidden_fcs(seg_hidden)  # [P,C]
        if phrase_head is not None:
            phrase = phrase_head.loss(prompts, batch.seg_phrases)
            loss = loss + w_phrase * phrase
            parts["phrase"] = phrase.item()
        emb, s0, s1 = model.sam2_encode(batch.sam)  # rows: the selected views, sample-major
        starts, n = {}, 0
        for b, views in enumerate(batch.sam_views):
            starts[b] = n
            n += len(views)
        rows, reps = [], []
        for p, b in enumerate(batch.seg_sample):
            v = len(batch.sam_views[b])
            rows.extend(range(starts[b], starts[b] + v))
            reps.extend([p] * v)
        rows_t = torch.tensor(rows)
        low, iou = model.sam2_decode(emb[rows_t], s0[rows_t], s1[rows_t], prompts[torch.tensor(reps)][:, None, :])
        P, V, H, W = batch.gt.shape
        m = low.shape[-1]
        up = upsample(low.reshape(-1, m, m), model.config.sam2_config.image_size, (H, W)).reshape(P, V, 3, H, W)
        gt = batch.gt[:, :, None].expand_as(up)
        bce = F.binary_cross_entropy_with_logits(up, gt)
        dice = dice_loss(up.reshape(-1, H * W), gt.reshape(-1, H * W))
        with torch.no_grad():
            pred = up > 0
            inter = (pred & (gt > 0.5)).flatten(3).sum(-1).float()
            union = (pred | (gt > 0.5)).flatten(3).sum(-1).float()
            real_iou = torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))
        iou_l = F.mse_loss(iou.reshape(P, V, 3), real_iou)
        loss = loss + w_bce * bce + w_dice * dice + w_iou * iou_l
        parts.update(bce=bce.item(), dice=dice.item(), iou=iou_l.item())
        if keep:
            mask_logits, iou_pred, kept_prompts = up.detach(), iou.reshape(P, V, 3).detach(), prompts.detach()
    parts["loss"] = loss.item()
    return StepOut(loss, parts, logits.detach() if keep else None, mask_logits, iou_pred,
                   kept_prompts if keep and mask_logits is not None else None)
