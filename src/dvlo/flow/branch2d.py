"""The 2D optical-flow branch, PWC form (spec scene-flow.md, 2D branch).

- Encoder: six stride-2 residual blocks, 16/32/64/96/128/192 channels at 1/2 .. 1/64.
- Decoder level (1/64 up to 1/4): warp frame 2's features backwards by the upsampled flow, local correlation
  (max displacement 4 -> 81 channels), a dense (DenseNet-connected) estimator giving a residual flow, then a
  dilated context network (dilations 1, 2, 4, 8, 16, 1) adding a second residual.
- Output: convex upsampling ×4 (RAFT) from 1/4 to the full (padded) resolution.

Flows at a level are in that level's pixels: ×2 when going one level finer, ×4 at the convex upsampling.
The decoder is split into `correlate`, `estimate` and `finish` so the network can fuse the cost volume and the
estimator features with the 3D branch in between (spec Fusion).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.ops import backward_warp, correlation

LEAKY = 0.1  # LeakyReLU slope of PWC-Net


def conv(c_in: int, c_out: int, k: int = 3, stride: int = 1, dilation: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, k, stride, padding=dilation * (k // 2), dilation=dilation)]
    if act:
        layers.append(nn.LeakyReLU(LEAKY))
    return nn.Sequential(*layers)


class ResBlock(nn.Module):
    """Stride-2 residual block: conv3×3/2 -> conv3×3, plus a 1×1/2 shortcut."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.body = nn.Sequential(conv(c_in, c_out, stride=2), conv(c_out, c_out, act=False))
        self.skip = nn.Conv2d(c_in, c_out, 1, stride=2)

    def forward(self, x: Tensor) -> Tensor:
        return F.leaky_relu(self.body(x) + self.skip(x), LEAKY)


class Encoder2D(nn.Module):
    """Six stride-2 residual blocks; `block(i, x)` runs one so fusion can sit between levels."""

    def __init__(self, channels: tuple[int, ...]) -> None:
        super().__init__()
        ins = (3, *channels[:-1])
        self.blocks = nn.ModuleList(ResBlock(a, b) for a, b in zip(ins, channels))

    def block(self, i: int, x: Tensor) -> Tensor:
        return self.blocks[i](x)  # [B, C_i, H / 2^(i+1), W / 2^(i+1)]


class DenseEstimator(nn.Module):
    """PWC's DenseNet-connected estimator body; a last conv makes the fixed-width estimator feature."""

    def __init__(self, c_in: int, channels: tuple[int, ...]) -> None:
        super().__init__()
        layers, c = [], c_in
        for w in channels[:-1]:
            layers.append(conv(c, w))
            c += w  # dense connection: every layer sees all earlier outputs
        self.layers = nn.ModuleList(layers)
        self.out = conv(c, channels[-1])

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layers:
            x = torch.cat((layer(x), x), dim=1)  # [B, c + w, H, W]
        return self.out(x)  # [B, C_est, H, W]


class ContextNet(nn.Module):
    """Dilated context network of PWC-Net: residual flow from the estimator feature and the flow."""

    def __init__(self, c_in: int, channels: tuple[int, ...], dilations: tuple[int, ...]) -> None:
        super().__init__()
        layers, c = [], c_in + 2
        for w, d in zip(channels, dilations):
            layers.append(conv(c, w, dilation=d))
            c = w
        layers.append(conv(c, 2, act=False))
        self.net = nn.Sequential(*layers)

    def forward(self, feat: Tensor, flow: Tensor) -> Tensor:
        return self.net(torch.cat((feat, flow), dim=1))  # [B, 2, H, W]


class ConvexUpsampler(nn.Module):
    """RAFT's convex upsampling ×4: each fine pixel is a softmax-weighted mix of its 3×3 coarse neighbours."""

    def __init__(self, c_in: int, factor: int = 4) -> None:
        super().__init__()
        self.factor = factor
        self.mask = nn.Sequential(conv(c_in, 2 * c_in), nn.Conv2d(2 * c_in, 9 * factor * factor, 1))

    def forward(self, flow: Tensor, feat: Tensor) -> Tensor:
        b, _, h, w = flow.shape
        f = self.factor
        mask = self.mask(feat).view(b, 1, 9, f, f, h, w).softmax(dim=2)  # [B, 1, 9, f, f, H, W]
        # Replicate padding (RAFT pads with zeros): a border pixel then mixes real flows only, so a constant field
        # stays constant everywhere.
        padded = F.pad(f * flow, (1, 1, 1, 1), mode="replicate")  # [B, 2, H+2, W+2]
        nb = F.unfold(padded, kernel_size=3).view(b, 2, 9, 1, 1, h, w)  # [B, 2, 9, 1, 1, H, W]
        up = (mask * nb).sum(dim=2)  # [B, 2, f, f, H, W]
        return up.permute(0, 1, 4, 2, 5, 3).reshape(b, 2, h * f, w * f)  # [B, 2, f·H, f·W]


class Decoder2DLevel(nn.Module):
    """One PWC decoder level; channels: pyramid c_feat, estimator feature c_est."""

    def __init__(self, c_feat: int, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.radius = cfg.corr_radius
        n_corr = (2 * cfg.corr_radius + 1) ** 2
        c_est = cfg.est2d_channels[-1]
        self.estimator = DenseEstimator(c_feat + n_corr + 2 + c_est, cfg.est2d_channels)
        self.head = conv(c_est, 2, act=False)
        self.context = ContextNet(c_est, cfg.context_channels, cfg.context_dilations)

    def correlate(self, f1: Tensor, f2: Tensor, up_flow: Tensor) -> Tensor:
        """Steps 1-2: warp f2 by the upsampled flow, 81-channel correlation: -> [B, 81, H, W]."""
        return F.leaky_relu(correlation(f1, backward_warp(f2, up_flow), self.radius), LEAKY)

    def estimate(self, f1: Tensor, corr: Tensor, up_flow: Tensor, up_feat: Tensor) -> Tensor:
        """Step 3's body: the estimator feature [B, C_est, H, W] (fused with 3D before the head)."""
        return self.estimator(torch.cat((f1, corr, up_flow, up_feat), dim=1))

    def finish(self, feat: Tensor, up_flow: Tensor) -> Tensor:
        """Step 3's head (residual flow), then step 4, the context network: -> flow [B, 2, H, W]."""
        flow = up_flow + self.head(feat)
        return flow + self.context(feat, flow)


class Branch2D(nn.Module):
    """Encoder, one decoder level per fused level (1/4 .. 1/64) and the convex upsampler."""

    def __init__(self, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.encoder = Encoder2D(cfg.enc2d_channels)
        self.levels = nn.ModuleList(Decoder2DLevel(c, cfg) for c in cfg.enc2d_channels[1:])  # finest first
        self.upsampler = ConvexUpsampler(cfg.est2d_channels[-1])

    @staticmethod
    def upsample(flow: Tensor, feat: Tensor, hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Coarser level's flow (×2, in this level's pixels) and estimator feature, resized to hw."""
        scale = flow.new_tensor([hw[1] / flow.shape[3], hw[0] / flow.shape[2]]).view(1, 2, 1, 1)
        up_flow = F.interpolate(flow, size=hw, mode="bilinear", align_corners=False) * scale
        return up_flow, F.interpolate(feat, size=hw, mode="bilinear", align_corners=False)
