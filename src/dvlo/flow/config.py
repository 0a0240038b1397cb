"""Configuration of the camera-LiDAR scene-flow network (spec scene-flow.md): CamLiFlow's PWC form with DVLO's fusion.

Per-level tuples are ordered finest first (level 0 = 1/4 image resolution and the first FPS level, the spec's
"Level pairs" table top to bottom). `FlowNetConfig()` holds the spec's numbers; `FlowNetConfig.small()` is the CPU
preset. The config is frozen: modules read it, never change it; it round-trips through JSON and every checkpoint.
"""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, model_validator

Pair = tuple[int, int]


class FlowNetConfig(BaseModel):
    """Scene-flow network, inputs and loss (spec scene-flow.md)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # ---- inputs ------------------------------------------------------------------------------------------------
    image_scale: float = 1.0  # images are resized by this factor before padding (1.0: the spec's full size)
    image_multiple: int = 64  # ... then padded bottom/right to a multiple of this (960×540 -> 960×576)
    n_points: int = 8192  # points per cloud (spec Inputs: 8192 drawn from the back-projected depth)
    parallel_space: bool = True  # run the 3D branch in CamLiFlow's inverse-depth parallel-projection space
    parallel_stride: int = 32  # W' = round(W / 32), H' = round(H / 32) in that space (spec Inputs)

    # ---- 2D branch (PWC) ---------------------------------------------------------------------------------------
    enc2d_channels: tuple[int, ...] = (16, 32, 64, 96, 128, 192)  # six stride-2 residual blocks, 1/2 .. 1/64
    corr_radius: int = 4  # max displacement of the local correlation: (2·4+1)² = 81 channels
    est2d_channels: tuple[int, ...] = (128, 128, 96, 64, 32)  # dense (DenseNet-style) flow estimator
    context_channels: tuple[int, ...] = (128, 128, 128, 96, 64, 32)  # dilated context network ...
    context_dilations: tuple[int, ...] = (1, 2, 4, 8, 16, 1)  # ... and its dilations (spec 2D branch)

    # ---- 3D branch (PointPWC-like) -----------------------------------------------------------------------------
    mlp3d_first: tuple[int, ...] = (16, 16)  # first layer, MLP 3 -> 16 -> 16 on all points
    level_fraction: tuple[int, ...] = (2, 4, 8, 16, 32)  # level l keeps n_points / this (8192 -> 4096 .. 256)
    enc3d_channels: tuple[int, ...] = (32, 64, 96, 128, 192)  # per level: MLP then PointConv (spec 3D branch)
    k_pointconv: int = 16  # neighbours of PointConv
    k_cost: int = 16  # neighbours of the point cost volume
    k_interp: int = 3  # kNN of the inverse-distance-weighted flow interpolation and warping
    cost3d_channels: int = 64  # point cost volume width
    est3d_channels: tuple[int, ...] = (128, 64)  # point flow estimator MLP (then PointConv, then 3 outputs)
    weightnet_channels: int = 16  # PointConv weight net output (PointPWC: 16)

    # ---- fusion (spec Fusion) ----------------------------------------------------------------------------------
    fusion: Literal["dvlo", "camliflow"] = "dvlo"  # image->point: DVLO's Local+Global Fuser, or CamLiFlow's
    local_fuser: Literal["cluster", "attention", "conv", "none"] = "cluster"  # DVLO Local Fuser (architecture §4)
    global_fuser: Literal["adaptive", "gated", "none"] = "adaptive"  # DVLO Global Fuser (architecture §5)
    region_block: Pair = (18, 15)  # region blocks of 18×15 feature pixels at every level (960×576: folds 8×16..1×1)
    detach_2d_into_local_fuser: bool = True  # spec Detach rule: detach only the 2D features entering the fuser
    interp_score_channels: int = 16  # hidden width of the point->image learned-interpolation score net
    sk_reduction: int = 4  # selective-kernel fusion: FC bottleneck = channels / this (min 8)

    # ---- loss (spec Loss and training) -------------------------------------------------------------------------
    loss_weights: tuple[float, ...] = (8.0, 4.0, 2.0, 1.0, 0.5)  # finest -> coarsest, both branches
    loss_weight_2d: float = 1.0  # total = w2d · L2D + w3d · L3D
    loss_weight_3d: float = 1.0

    @model_validator(mode="after")
    def _check(self) -> FlowNetConfig:
        n = len(self.enc3d_channels)
        if len(self.enc2d_channels) != n + 1:
            raise ValueError("enc2d_channels needs one more entry (the 1/2 level) than enc3d_channels")
        if len(self.level_fraction) != n or len(self.loss_weights) != n:
            raise ValueError("level_fraction, loss_weights and enc3d_channels need one entry per level")
        if list(self.level_fraction) != sorted(self.level_fraction):
            raise ValueError("level_fraction must grow from finest to coarsest (levels are FPS prefixes)")
        if self.n_points // self.level_fraction[-1] < self.k_pointconv:
            raise ValueError(f"the coarsest level has fewer than k_pointconv={self.k_pointconv} points")
        if len(self.context_channels) != len(self.context_dilations):
            raise ValueError("context_channels and context_dilations differ in length")
        if self.image_multiple % 64:
            raise ValueError("image_multiple must be a multiple of 64 (the 1/64 pyramid level)")
        if not 0 < self.image_scale <= 4:
            raise ValueError("image_scale must be in (0, 4]")
        return self

    @property
    def num_levels(self) -> int:
        return len(self.enc3d_channels)

    @property
    def level_points(self) -> tuple[int, ...]:
        """Points per level, finest first: 4096, 2048, 1024, 512, 256 for 8192."""
        return tuple(self.n_points // f for f in self.level_fraction)

    @classmethod
    def small(cls, **overrides: Any) -> FlowNetConfig:
        """CPU training: 2048 points, images halved (the sim's 1241×376 -> 640×192), narrower layers."""
        base = dict(
            image_scale=0.5,
            n_points=2048,
            enc2d_channels=(8, 16, 32, 48, 64, 96),
            est2d_channels=(48, 48, 32, 32, 16),
            context_channels=(32, 32, 32, 24, 16, 16),
            enc3d_channels=(16, 32, 48, 64, 96),
            mlp3d_first=(16, 16),
            cost3d_channels=32,
            est3d_channels=(48, 32),
            weightnet_channels=8,
        )
        return cls(**{**base, **overrides})

    @classmethod
    def tiny(cls, **overrides: Any) -> FlowNetConfig:
        """Unit tests: 512 points and the narrowest layers (images are whatever the test builds)."""
        base = dict(n_points=512, enc2d_channels=(8, 8, 16, 16, 24, 24), est2d_channels=(16, 16, 16, 8, 8),
                    context_channels=(16, 16, 16, 8, 8, 8), enc3d_channels=(8, 16, 16, 24, 24),
                    est3d_channels=(16, 16), cost3d_channels=16, image_scale=1.0)
        return cls.small(**{**base, **overrides})

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FlowNetConfig:
        return cls.model_validate(d)

    @classmethod
    def from_json(cls, text: str) -> FlowNetConfig:
        return cls.model_validate_json(text)


PRESETS = {"paper": FlowNetConfig, "small": FlowNetConfig.small}
