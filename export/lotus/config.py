"""The 3D-LOTUS++ motion planner's config: the `MODEL` section of its training config, same keys.

A released checkpoint comes with the YAML its training run wrote (`MODEL.ptv3_config`,
`MODEL.action_config`, `TRAIN_DATASET`); `LotusConfig.from_yaml` reads it, `released()` is the
config of `job_scripts/train_3dlotusplus_motion_planner.sh` over
`genrobo3d/configs/rlbench/motion_planner_ptv3.yaml`. Only the variant that was released is
supported; anything else is rejected with the key and the supported value.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ORDERS = ("z", "z-trans", "hilbert", "hilbert-trans")


class ConfigError(ValueError):
    """A config key with a value this definition does not implement."""


@dataclass(frozen=True)
class PTv3Config:
    """`MODEL.ptv3_config`. `in_channels` is the YAML's value (the point features, 4); the model adds
    `action_config.pc_label_channels` for the label embedding, as the original does."""

    in_channels: int = 4
    order: tuple[str, ...] = ORDERS
    stride: tuple[int, ...] = (2, 2, 2, 2)
    enc_depths: tuple[int, ...] = (1, 1, 1, 1, 1)
    enc_channels: tuple[int, ...] = (64, 128, 256, 512, 768)
    enc_num_head: tuple[int, ...] = (2, 4, 8, 16, 32)
    enc_patch_size: tuple[int, ...] = (128, 128, 128, 128, 128)
    dec_depths: tuple[int, ...] = (1, 1, 1, 1)
    dec_channels: tuple[int, ...] = (128, 128, 256, 512)
    dec_num_head: tuple[int, ...] = (4, 4, 8, 16)
    dec_patch_size: tuple[int, ...] = (128, 128, 128, 128)
    mlp_ratio: float = 4
    qkv_bias: bool = True
    qk_scale: float | None = None
    qk_norm: bool = True
    scaled_cosine_attn: bool = False
    attn_drop: float = 0.1
    proj_drop: float = 0.1
    drop_path: float = 0.0
    pre_norm: bool = True
    shuffle_orders: bool = True
    enable_rpe: bool = False
    enable_flash: bool = True
    upcast_attention: bool = False
    upcast_softmax: bool = False
    cls_mode: bool = False
    pdnorm_bn: bool = False
    pdnorm_ln: bool = False
    pdnorm_decouple: bool = False
    pdnorm_adaptive: bool = False
    pdnorm_affine: bool = True
    pdnorm_conditions: tuple[str, ...] | None = None
    pdnorm_only_decoder: bool = False
    add_coords_in_attn: str = "none"
    ctx_channels: int = 256  # not in the YAML: PointTransformerV3CA's default, = context_channels

    @property
    def num_stages(self) -> int:
        return len(self.enc_channels)


@dataclass(frozen=True)
class ActionConfig:
    """`MODEL.action_config`."""

    voxel_size: float = 0.01
    context_channels: int = 256
    pc_label_channels: int = 64
    traj_embed_size: int = 64
    txt_ft_size: int = 512
    max_txt_len: int = 77
    txt_reduce: str = "attn"
    use_ee_pose: bool = False
    max_steps: int = 30
    reduce: str = "max"
    max_traj_len: int = 5
    dim_actions: int = 7
    pos_pred_type: str = "heatmap_disc"
    pos_heatmap_temp: float = 0.1
    rot_pred_type: str = "euler_disc"
    dropout: float = 0.2
    pos_bins: int = 15
    pos_bin_size: float = 0.01
    best_disc_pos: str = "max"
    euler_resolution: int = 5  # ActionHead's default; not a config key of the released runs
    frame: str = "base"  # the frame the cloud is turned into (gondola_rt.policy.lotus.FRAMES); not a key of the released runs


@dataclass(frozen=True)
class LotusConfig:
    ptv3: PTv3Config = field(default_factory=PTv3Config)
    action: ActionConfig = field(default_factory=ActionConfig)
    num_points: int = 4096  # TRAIN_DATASET.num_points
    model_class: str = "MotionPlannerPTV3CA"

    # -- checks ---------------------------------------------------------------------------
    def validate(self) -> "LotusConfig":
        p, a = self.ptv3, self.action
        s = p.num_stages

        def need(key: str, value: Any, want: Any) -> None:
            if value != want:
                raise ConfigError(f"{key} = {value!r}: only {want!r} is implemented (the released 3D-LOTUS++ config)")

        need("MODEL.model_class", self.model_class, "MotionPlannerPTV3CA")
        for key in ("pdnorm_bn", "pdnorm_ln", "pdnorm_adaptive", "enable_rpe", "cls_mode", "scaled_cosine_attn",
                    "pdnorm_only_decoder", "upcast_attention", "upcast_softmax"):
            need(f"MODEL.ptv3_config.{key}", getattr(p, key), False)
        need("MODEL.ptv3_config.pre_norm", p.pre_norm, True)
        need("MODEL.ptv3_config.add_coords_in_attn", p.add_coords_in_attn, "none")
        need("MODEL.action_config.pos_pred_type", a.pos_pred_type, "heatmap_disc")
        need("MODEL.action_config.rot_pred_type", a.rot_pred_type, "euler_disc")
        need("MODEL.action_config.reduce", a.reduce, "max")
        need("MODEL.action_config.use_ee_pose", a.use_ee_pose, False)
        if tuple(p.order) != ORDERS:
            raise ConfigError(f"MODEL.ptv3_config.order = {list(p.order)}: only {list(ORDERS)} is implemented")
        for key, v, n in (("stride", p.stride, s - 1), ("enc_depths", p.enc_depths, s), ("enc_num_head", p.enc_num_head, s),
                          ("enc_patch_size", p.enc_patch_size, s), ("dec_depths", p.dec_depths, s - 1),
                          ("dec_channels", p.dec_channels, s - 1), ("dec_num_head", p.dec_num_head, s - 1),
                          ("dec_patch_size", p.dec_patch_size, s - 1)):
            if len(v) != n:
                raise ConfigError(f"MODEL.ptv3_config.{key} has {len(v)} entries, expected {n} for {s} stages")
        if s < 2:
            raise ConfigError(f"MODEL.ptv3_config.enc_channels: at least 2 stages, got {s}")
        if any(x != 2 for x in p.stride):
            raise ConfigError(f"MODEL.ptv3_config.stride = {list(p.stride)}: only stride 2 is implemented")
        if any(x != 1 for x in (*p.enc_depths, *p.dec_depths)):
            # depth > 1 makes block i attend in order row i % 4: more attention tables per stage
            raise ConfigError(f"MODEL.ptv3_config.enc_depths/dec_depths = {list(p.enc_depths)}/{list(p.dec_depths)}: "
                              "only depth 1 per stage is implemented (the released config)")
        if tuple(p.enc_patch_size[:-1]) != tuple(p.dec_patch_size):
            raise ConfigError(f"MODEL.ptv3_config.dec_patch_size {list(p.dec_patch_size)} must equal enc_patch_size "
                              f"{list(p.enc_patch_size[:-1])}: the decoder reuses the encoder's patches")
        for key, ch, heads in (("enc", p.enc_channels, p.enc_num_head), ("dec", p.dec_channels, p.dec_num_head)):
            for c, h in zip(ch, heads):
                if c % h:
                    raise ConfigError(f"MODEL.ptv3_config.{key}_channels {c} is not divisible by {key}_num_head {h}")
        if p.ctx_channels != a.context_channels:
            raise ConfigError(f"ctx_channels {p.ctx_channels} != MODEL.action_config.context_channels {a.context_channels}")
        from gondola_rt.policy.lotus import FRAMES

        if a.frame not in FRAMES:
            raise ConfigError(f"MODEL.action_config.frame = {a.frame!r}: expected one of {list(FRAMES)}")
        if a.dim_actions != 7 or 360 % a.euler_resolution:
            raise ConfigError(f"MODEL.action_config.dim_actions = {a.dim_actions} / euler_resolution "
                              f"{a.euler_resolution}: expected 7 and a divisor of 360")
        return self

    # -- I/O ------------------------------------------------------------------------------
    @property
    def euler_bins(self) -> int:
        return 360 // self.action.euler_resolution

    def to_dict(self) -> dict:
        """The YAML layout: {'MODEL': {'model_class', 'ptv3_config', 'action_config'}, 'TRAIN_DATASET': ...}."""
        return {
            "MODEL": {"model_class": self.model_class, "ptv3_config": _plain(dataclasses.asdict(self.ptv3)),
                      "action_config": _plain(dataclasses.asdict(self.action))},
            "TRAIN_DATASET": {"num_points": self.num_points},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict, source: str = "config") -> "LotusConfig":
        model = d.get("MODEL", d)
        try:
            ptv3 = _fill(PTv3Config, model.get("ptv3_config", {}), f"{source}: MODEL.ptv3_config")
            action = _fill(ActionConfig, model.get("action_config", {}), f"{source}: MODEL.action_config")
        except AttributeError as e:
            raise ConfigError(f"{source}: MODEL.ptv3_config / MODEL.action_config must be mappings ({e})") from None
        num_points = int((d.get("TRAIN_DATASET") or {}).get("num_points", 4096))
        return cls(ptv3, action, num_points, model.get("model_class", "MotionPlannerPTV3CA")).validate()

    @classmethod
    def from_yaml(cls, path: str | Path) -> "LotusConfig":
        import yaml  # pyyaml comes with the export extra (hydra-core depends on it)

        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such config file") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level")
        return cls.from_dict(data, source=str(path))


def _plain(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _fill(kind, values: dict, where: str):
    known = {f.name: f for f in dataclasses.fields(kind)}
    kwargs = {}
    for key, v in values.items():
        if key not in known:
            continue  # keys of other variants (e.g. `pos_heatmap_temp` users) are ignored, as the original does
        default = getattr(kind(), key)
        if isinstance(default, tuple) or (default is None and isinstance(v, (list, tuple))):
            v = tuple(v) if v is not None else None
        kwargs[key] = v
    return kind(**kwargs)


def released() -> LotusConfig:
    """The released 3D-LOTUS++ motion planner config (464 tensors, 68,683,189 parameters)."""
    return LotusConfig().validate()
