"""One Gondola planning step in torch (CPU, fp32): the reference the ONNX planner is checked against.

Follows Sa2VA's `predict_forward` video path, with the views as frames:
- the first `MAX_LLM_VIEWS` (5) views reach the LLM, every view gets SAM2 masks;
- ViT input: PIL bicubic resize to I x I, ToTensor, ImageNet mean/std (`self.transformer`);
- SAM2 input: `DirectResize` (PIL resize, default filter) to J x J, /255, minus/over the
  bfloat16-rounded ImageNet mean/std (`SAM2.preprocess_image` builds them in bf16);
- prompt: `gondola_rt.planner.prompt.build_prompt` (the paper's text, the checkpoint's template);
- `inputs_embeds = embed_tokens(ids)` with the `<IMG_CONTEXT>` rows replaced by the image
  features, view-major; greedy `generate` stopping at the template's stop words;
- [SEG] hidden state = the last-layer (post-norm) state computed when [SEG] is the *input*
  token (`get_seg_hidden_states`), then `text_hidden_fcs`;
- SAM2: each view encoded once; each phrase decoded on every view as an initial conditioning
  frame (image encoder + mask decoder, no memory), 3 masks, the best by predicted IoU;
- masks: the best low-res logits bilinearly (align_corners=False) to the SAM2 image size J x J
  (the video predictor's frame size), then bilinearly to the camera size, `sigmoid > 0.5`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch
import torch.nn.functional as F
import torchvision.transforms as T
from PIL import Image
from torchvision.transforms.functional import InterpolationMode

from gondola_rt.planner.prompt import IMG_CONTEXT, build_prompt

from .checkpoint import SEG_TOKEN, LoadedCheckpoint

DEFAULT_ACTIONS: tuple[str, ...] = (
    "grasp", "move grasped object", "rotate grasped object", "push down", "push forward", "release",
)
MAX_LLM_VIEWS = 5
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# The same constants as Sa2VA's SAM2 branch sees them (built as bfloat16 tensors).
SAM2_MEAN = tuple(float(v) for v in torch.tensor(IMAGENET_MEAN, dtype=torch.bfloat16).float())
SAM2_STD = tuple(float(v) for v in torch.tensor(IMAGENET_STD, dtype=torch.bfloat16).float())


def _check_images(images: Sequence[np.ndarray]) -> tuple[int, int]:
    if len(images) == 0:
        raise ValueError("need at least one view, got an empty image list")
    shape = None
    for k, img in enumerate(images):
        if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            got = f"{img.dtype} {img.shape}" if isinstance(img, np.ndarray) else type(img).__name__
            raise ValueError(f"view {k}: expected an (H,W,3) uint8 RGB array, got {got}")
        if shape is None:
            shape = img.shape[:2]
        elif img.shape[:2] != shape:
            raise ValueError(f"view {k} is {img.shape[1]}x{img.shape[0]} but view 0 is {shape[1]}x{shape[0]}; all views must share one size")
    assert shape is not None
    return int(shape[0]), int(shape[1])


def _pil(img: np.ndarray) -> Image.Image:
    return Image.fromarray(np.ascontiguousarray(img))


def preprocess_vision(images: Sequence[np.ndarray], image_size: int) -> torch.Tensor:
    """[K,3,I,I] float32 ViT input, as Sa2VA's `self.transformer`."""
    _check_images(images)
    tf = T.Compose([
        T.Resize((image_size, image_size), interpolation=InterpolationMode.BICUBIC),
        T.ToTensor(),
        T.Normalize(mean=IMAGENET_MEAN, std=IMAGENET_STD),
    ])
    return torch.stack([tf(_pil(img)) for img in images])


def preprocess_sam2(images: Sequence[np.ndarray], image_size: int) -> torch.Tensor:
    """[K,3,J,J] float32 SAM2 input, as Sa2VA's `DirectResize` + `preprocess_image` (fp32 math)."""
    _check_images(images)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.bfloat16)[:, None, None]
    std = torch.tensor(IMAGENET_STD, dtype=torch.bfloat16)[:, None, None]
    out = []
    for img in images:
        resized = np.array(_pil(img).resize((image_size, image_size)))
        x = torch.from_numpy(resized).permute(2, 0, 1).contiguous() / 255.0
        x -= mean
        x /= std
        out.append(x)
    return torch.stack(out)


@dataclass
class TorchPlanStep:
    prompt: str
    prompt_ids: list[int]
    new_token_ids: list[int]    # every generated id, the final stop token included
    text: str                   # decode(new_token_ids), special tokens kept, stripped (as Sa2VA)
    seg_hidden: np.ndarray      # [n_seg, H] float32
    prompt_embeds: np.ndarray   # [n_seg, C] float32 (text_hidden_fcs)
    low_res_masks: np.ndarray   # [n_seg, K, 3, m, m] float32 logits
    iou: np.ndarray             # [n_seg, K, 3] float32
    masks: np.ndarray           # [n_seg, K, H, W] bool


def seg_hidden_states(last_hidden: torch.Tensor, output_ids: torch.Tensor, seg_id: int) -> torch.Tensor:
    """Sa2VA's `get_seg_hidden_states(hidden, sequences[:-1], seg_id)`: rows where [SEG] was the input."""
    seg_mask = output_ids == seg_id
    n_out = len(seg_mask)
    if n_out == 0:
        return last_hidden[0:0]
    return last_hidden[-n_out:][seg_mask]


def upsample_masks(logits: torch.Tensor, sam2_size: int, height: int, width: int) -> torch.Tensor:
    """[B,m,m] logits -> [B,H,W] bool as Sa2VA: bilinear (align_corners=False) to J x J, then to
    H x W, `sigmoid > 0.5`."""
    up = F.interpolate(logits[:, None].float(), size=(sam2_size, sam2_size), mode="bilinear", align_corners=False)
    up = F.interpolate(up, size=(height, width), mode="bilinear", align_corners=False)[:, 0]
    return up.sigmoid() > 0.5


def best_masks(low_res: torch.Tensor, iou: torch.Tensor, height: int, width: int, *, sam2_size: int) -> torch.Tensor:
    """[B,3,m,m] logits, [B,3] IoU -> [B,H,W] bool: the best-IoU mask through `upsample_masks`."""
    best = iou.argmax(dim=-1)
    chosen = low_res[torch.arange(low_res.shape[0]), best]
    return upsample_masks(chosen, sam2_size, height, width)


@torch.no_grad()
def torch_plan_step(
    ckpt: LoadedCheckpoint,
    images: Sequence[np.ndarray],
    instruction: str,
    history: str = "",
    *,
    actions: Sequence[str] = DEFAULT_ACTIONS,
    max_new_tokens: int = 32,
) -> TorchPlanStep:
    height, width = _check_images(images)
    model, cfg = ckpt.model, ckpt.config
    num_views = len(images)
    n_llm = min(num_views, MAX_LLM_VIEWS)
    seg_id = ckpt.special_token_ids[SEG_TOKEN]
    ctx_id = ckpt.special_token_ids[IMG_CONTEXT]

    prompt = build_prompt(instruction, history, num_views=n_llm, num_image_tokens=model.num_image_tokens,
                          actions=actions, template=ckpt.template)
    prompt_ids = ckpt.tokenizer.encode(prompt, add_special_tokens=False).ids
    input_ids = torch.tensor([prompt_ids], dtype=torch.long)

    features = model.extract_feature(preprocess_vision(images[:n_llm], cfg.image_size))
    embeds = model.embed_tokens(input_ids).clone()
    selected = input_ids[0] == ctx_id
    if int(selected.sum()) != features.shape[0] * features.shape[1]:
        raise RuntimeError(f"prompt has {int(selected.sum())} {IMG_CONTEXT} tokens but the {n_llm} views give "
                           f"{features.shape[0] * features.shape[1]} image features")
    embeds[0, selected] = features.reshape(-1, features.shape[-1]).to(embeds.dtype)

    out = model.language_model.generate(
        inputs_embeds=embeds,
        attention_mask=torch.ones_like(input_ids),
        do_sample=False,
        max_new_tokens=max_new_tokens,
        eos_token_id=list(ckpt.stop_token_ids),
        pad_token_id=ckpt.stop_token_ids[0],
        output_hidden_states=True,
        return_dict_in_generate=True,
    )
    sequence = out.sequences[0]
    if len(out.hidden_states) != len(sequence):
        raise RuntimeError(f"generate returned {len(sequence)} tokens but {len(out.hidden_states)} hidden-state steps; "
                           f"expected only the new tokens (transformers >= 5 with inputs_embeds)")
    last_hidden = torch.cat([step[-1][0] for step in out.hidden_states], dim=0)  # [P + n_new - 1, H]
    seg_hidden = seg_hidden_states(last_hidden, sequence[:-1], seg_id)
    prompt_embeds = model.text_hidden_fcs(seg_hidden)

    image_embed, feat_s0, feat_s1 = model.sam2_encode(preprocess_sam2(images, cfg.sam2_config.image_size))
    low, ious, masks = [], [], []
    for pe in prompt_embeds:
        lr, iou = model.sam2_decode(image_embed, feat_s0, feat_s1, pe.reshape(1, 1, -1).expand(num_views, 1, -1))
        low.append(lr)
        ious.append(iou)
        masks.append(best_masks(lr, iou, height, width, sam2_size=cfg.sam2_config.image_size))
    m = cfg.sam2_config.mask_size
    new_ids = sequence.tolist()
    return TorchPlanStep(
        prompt=prompt,
        prompt_ids=list(prompt_ids),
        new_token_ids=new_ids,
        text=ckpt.tokenizer.decode(new_ids, skip_special_tokens=False).strip(),
        seg_hidden=seg_hidden.float().numpy(),
        prompt_embeds=prompt_embeds.float().numpy(),
        low_res_masks=torch.stack(low).numpy() if low else np.zeros((0, num_views, 3, m, m), np.float32),
        iou=torch.stack(ious).numpy() if ious else np.zeros((0, num_views, 3), np.float32),
        masks=torch.stack(masks).numpy() if masks else np.zeros((0, num_views, height, width), bool),
    )
