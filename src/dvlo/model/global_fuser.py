"""Global Fuser (paper §3.3, eq. 5-7; spec §5) and the ablation alternatives.

All variants: forward(F_P [B, D, H, W], F_L [B, C, H, W], fusable [B, H, W] bool) -> F_G [B, D, H, W], on the LiDAR
pseudo-image grid of one level. F_L is never detached (spec §5, §8): gradients reach the Local Fuser and the image
pyramid through every variant.

- "adaptive" (the paper, default): F_L' = LeakyReLU(conv1×1(F_L)) maps F_L to D channels (spec §5);
  A_P = sigmoid(conv1×1(F_P)), A_L = sigmoid(conv1×1(F_L')), F_G = (A_P ⊙ F_P + A_L ⊙ F_L') / (A_P + A_L).
  The paper's "MLP" is per pixel (no global pooling: "global" refers to fusing over the whole pseudo image after the
  region-limited Local Fuser), and eq. 7 uses F_L directly, which presumes C = D; the spec's 1×1 map to D covers
  C != D. The weights are per element (D channels), as eq. 7's ⊙ says.
- "gated" (the public code's, CamLiFlow-style; spec §5 list): both inputs aligned by 1×1 conv + LeakyReLU(0.1),
  two heads give 2 channels each through a sigmoid, their sum is softmaxed over the 2 channels -> one weight per
  pixel per modality, weighted sum. The public code also runs an extra 1×1 conv on F_L before the alignment:
  `image_conv=True` (DVLOConfig.gated_image_conv) keeps it, off by default.
- "none" ("w/o GoF", table 5): the local fused features are used directly: F_G = F_L' at fusable pixels and F_P
  elsewhere (F_L' = F_L mapped to D when C != D, else F_L itself).

"adaptive" and "gated" fuse at every pixel, as eq. 5-7 do; at non-fusable pixels F_L holds zeros (or F_P, with the
caller's other placement, spec §4 step 6) and the learned weights decide. `fusable` is used only by "none".
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

GlobalFuserKind = Literal["adaptive", "gated", "none"]

LEAKY_SLOPE = 0.1  # LeakyReLU slope of the alignment convs (the public code's Conv2dNormRelu default)


def _align(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel_size=1), nn.LeakyReLU(LEAKY_SLOPE))


class AdaptiveGlobalFuser(nn.Module):
    """The paper's adaptive fusion, eq. 5-7."""

    def __init__(self, point_channels: int, image_channels: int) -> None:
        super().__init__()
        self.align = _align(image_channels, point_channels)  # F_L -> F_L' with D channels
        self.mlp_p = nn.Conv2d(point_channels, point_channels, kernel_size=1)  # MLP of eq. 5
        self.mlp_l = nn.Conv2d(point_channels, point_channels, kernel_size=1)  # MLP of eq. 6

    def forward(self, f_p: Tensor, f_l: Tensor, fusable: Tensor) -> Tensor:
        f_l = self.align(f_l)  # [B, D, H, W]
        # Eq. 7 with the division guarded exactly: A_P / (A_P + A_L) is the two-way softmax of (log A_P, log A_L),
        # so the weights are computed from log-sigmoids. Same values as the literal ratio, but finite and correct
        # even where both sigmoids underflow to 0 (a clamp_min would return ~0 there instead of the ratio).
        log_a = torch.stack((F.logsigmoid(self.mlp_p(f_p)), F.logsigmoid(self.mlp_l(f_l))))  # [2, B, D, H, W]
        w = log_a.softmax(dim=0)  # [2, B, D, H, W]: A_P/(A_P+A_L), A_L/(A_P+A_L)
        return w[0] * f_p + w[1] * f_l  # [B, D, H, W]


class GatedGlobalFuser(nn.Module):
    """The public code's gated fusion (CamLiFlow style), offered as a config value (spec §5)."""

    def __init__(self, point_channels: int, image_channels: int, image_conv: bool = False) -> None:
        super().__init__()
        # The public code's extra 1×1 conv on F_L (linear, before the alignment's conv + LeakyReLU).
        self.image_conv = nn.Conv2d(image_channels, image_channels, kernel_size=1) if image_conv else nn.Identity()
        self.align_l = _align(image_channels, point_channels)
        self.align_p = _align(point_channels, point_channels)
        self.head_l = nn.Sequential(nn.Conv2d(point_channels, 2, kernel_size=1), nn.Sigmoid())
        self.head_p = nn.Sequential(nn.Conv2d(point_channels, 2, kernel_size=1), nn.Sigmoid())

    def forward(self, f_p: Tensor, f_l: Tensor, fusable: Tensor) -> Tensor:
        f_l = self.align_l(self.image_conv(f_l))  # [B, D, H, W]
        f_p = self.align_p(f_p)  # [B, D, H, W]
        w = torch.softmax(self.head_l(f_l) + self.head_p(f_p), dim=1)  # [B, 2, H, W]: (image, point) weights
        return f_l * w[:, 0:1] + f_p * w[:, 1:2]  # [B, D, H, W]


class NoGlobalFuser(nn.Module):
    """Without Global Fuser: local fused features replace the point features where fusable."""

    def __init__(self, point_channels: int, image_channels: int) -> None:
        super().__init__()
        self.align = nn.Identity() if image_channels == point_channels else _align(image_channels, point_channels)

    def forward(self, f_p: Tensor, f_l: Tensor, fusable: Tensor) -> Tensor:
        return torch.where(fusable[:, None], self.align(f_l), f_p)  # [B, D, H, W]


_GLOBAL_FUSERS: dict[str, type[nn.Module]] = {
    "adaptive": AdaptiveGlobalFuser,
    "gated": GatedGlobalFuser,
    "none": NoGlobalFuser,
}


def build_global_fuser(kind: GlobalFuserKind, point_channels: int, image_channels: int,
                       gated_image_conv: bool = False) -> nn.Module:
    """The Global Fuser of one level: F_P with `point_channels` (D), F_L with `image_channels` (C), output D.
    `gated_image_conv`: the public code's extra 1×1 conv on F_L, for the "gated" fuser only."""
    if kind not in _GLOBAL_FUSERS:
        raise ValueError(f"unknown global fuser {kind!r}; expected one of {sorted(_GLOBAL_FUSERS)}")
    if kind == "gated":
        return GatedGlobalFuser(point_channels, image_channels, gated_image_conv)
    if gated_image_conv:
        raise ValueError("gated_image_conv applies to the 'gated' global fuser only")
    return _GLOBAL_FUSERS[kind](point_channels, image_channels)


__all__ = [
    "GlobalFuserKind",
    "build_global_fuser",
    "AdaptiveGlobalFuser",
    "GatedGlobalFuser",
    "NoGlobalFuser",
]
