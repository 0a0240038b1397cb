"""Bidirectional camera-LiDAR fusion of one site (spec scene-flow.md, Fusion).

A fusion site takes the 2D branch's map F_2d [B, C2, H, W] and the 3D branch's features F_3d [B, C3, N] of one
level and returns both fused, each direction computed from the unfused inputs (CamLiFlow's bidirectional form).

image -> points, `fusion="dvlo"`: F_3d <- GlobalFuser(LocalFuser(F_2d, uv), F_3d), DVLO's clustering Local Fuser
    with region blocks of a fixed size (18×15 feature pixels) at every level, and its adaptive Global Fuser
    (architecture.md §4-5). Detach rule: only the F_2d entering the Local Fuser is detached (a config value); the
    Local Fuser's output is never detached, so its parameters learn from the 3D loss.
image -> points, `fusion="camliflow"`: bilinear F_2d at the points (detached, as CamLiFlow), 1×1 alignment, then
    selective-kernel fusion.
points -> image (both): CamLiFlow's learned interpolation: every pixel takes its nearest projected point, the pixel
    offset goes through a small score net, the score weights the point's feature; selective-kernel fusion merges it
    with F_2d. CamLiFlow detaches F_3d here; DVLO's variant does not (spec Detach rule: "ours does not").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.ops import gather_points, knn
from dvlo.model.global_fuser import build_global_fuser
from dvlo.model.local_fuser import build_local_fuser, feature_coords, sample_at_grid

LEAKY = 0.1


@dataclass
class FrameGeometry:
    """Where one frame's level points land in its image (shared by every fusion site of that level)."""

    uv: Tensor  # [B, N, 2] pixel (u, v) in the padded network image, pixel centres at integers
    fusable: Tensor  # [B, N] bool: in front of the camera and inside the unpadded image
    input_hw: tuple[int, int]  # padded network image size (Hp, Wp)
    _links: dict = field(default_factory=dict)  # per feature size: nearest point of each pixel

    def pixel_links(self, hw: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """For a map of size hw: nearest fusable point of every pixel [B, H·W] and the pixel - point offset in that
        map's pixels [B, 2, H, W]. Index-only kNN in 2D, cached per size (the points do not change)."""
        if hw not in self._links:
            b, dev = self.uv.shape[0], self.uv.device
            xy = feature_coords(self.uv, self.input_hw, hw)  # [B, N, 2] in feature pixels
            xy = torch.where(self.fusable[..., None], xy, 1e6)  # non-fusable points are never the nearest
            ys, xs = torch.meshgrid(torch.arange(hw[0], device=dev), torch.arange(hw[1], device=dev), indexing="ij")
            pix = torch.stack((xs, ys), -1).reshape(1, -1, 2).to(xy.dtype).expand(b, -1, -1)  # [B, H·W, 2]
            idx = knn(pix, xy, 1)[..., 0].to(dev)  # [B, H·W]
            near = torch.gather(xy, 1, idx[..., None].expand(-1, -1, 2))  # [B, H·W, 2]
            offset = (pix - near).clamp(-hw[1], hw[1]).transpose(1, 2).reshape(b, 2, *hw)  # [B, 2, H, W]
            self._links[hw] = (idx, offset)
        return self._links[hw]


class SKFusion(nn.Module):
    """Selective-kernel fusion (CamLiFlow): global average pooling of the sum, FC layers, then a per-channel
    softmax over the two inputs weighs them. Works on [B, C, H, W] and [B, C, N]."""

    def __init__(self, channels: int, reduction: int) -> None:
        super().__init__()
        hidden = max(channels // reduction, 8)
        self.fc = nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(), nn.Linear(hidden, 2 * channels))

    def forward(self, a: Tensor, b: Tensor) -> Tensor:
        s = (a + b).flatten(2).mean(-1)  # [B, C] global average pooling
        w = self.fc(s).view(a.shape[0], 2, a.shape[1]).softmax(dim=1)  # [B, 2, C]
        shape = (a.shape[0], a.shape[1]) + (1,) * (a.dim() - 2)
        return w[:, 0].view(shape) * a + w[:, 1].view(shape) * b


def align(c_in: int, c_out: int, dims: int) -> nn.Sequential:
    conv = nn.Conv2d if dims == 2 else nn.Conv1d
    return nn.Sequential(conv(c_in, c_out, 1), nn.LeakyReLU(LEAKY))


class RegionLocalFuser(nn.Module):
    """DVLO's Local Fuser on an unordered point set, with the region fold chosen per map size.

    The fold gives blocks of `block` (18×15) feature pixels at every level (spec Fusion: 144×240 -> 8×16, ...,
    9×15 -> 1×1); a map that the fold does not divide is padded by the fuser (RegionPartition). Points are a
    1×N "grid" for the fuser.
    """

    def __init__(self, kind: str, channels: int, block: tuple[int, int]) -> None:
        super().__init__()
        self.block = tuple(block)
        self.fuser = build_local_fuser(kind, channels, (1, 1))

    def fold(self, hw: tuple[int, int]) -> tuple[int, int]:
        return max(1, math.ceil(hw[0] / self.block[0])), max(1, math.ceil(hw[1] / self.block[1]))

    def forward(self, f2d: Tensor, geo: FrameGeometry) -> Tensor:
        # The wrapped fuser reads its fold from `.regions` at call time; it is a pure function of the map size.
        self.fuser.regions = self.fold(tuple(f2d.shape[2:]))
        out = self.fuser(f2d, geo.uv[:, None], geo.fusable[:, None], geo.input_hw)  # [B, C2, 1, N]
        return out


class BiFusion(nn.Module):
    """One fusion site: (F_2d [B, C2, H, W], F_3d [B, C3, N], geometry) -> both fused, same shapes."""

    def __init__(self, c2d: int, c3d: int, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.mode = cfg.fusion
        self.detach_local = cfg.detach_2d_into_local_fuser
        if self.mode == "dvlo":
            self.local = RegionLocalFuser(cfg.local_fuser, c2d, cfg.region_block)
            self.global_ = build_global_fuser(cfg.global_fuser, c3d, c2d)
        elif self.mode == "camliflow":
            self.to3d_align = align(c2d, c3d, 1)
            self.to3d_sk = SKFusion(c3d, cfg.sk_reduction)
        else:
            raise ValueError(f"unknown fusion {self.mode!r}")
        # points -> image: CamLiFlow's learned interpolation + selective-kernel fusion (both modes)
        h = cfg.interp_score_channels
        self.score = nn.Sequential(nn.Conv2d(2, h, 1), nn.LeakyReLU(LEAKY), nn.Conv2d(h, c3d, 1), nn.Sigmoid())
        self.to2d_align = align(c3d, c2d, 2)
        self.to2d_sk = SKFusion(c2d, cfg.sk_reduction)

    def image_to_points(self, f2d: Tensor, f3d: Tensor, geo: FrameGeometry) -> Tensor:
        if self.mode == "dvlo":
            f_l = self.local(f2d.detach() if self.detach_local else f2d, geo)  # [B, C2, 1, N]
            return self.global_(f3d[:, :, None], f_l, geo.fusable[:, None])[:, :, 0]  # [B, C3, N]
        uv = torch.where(geo.fusable[..., None], geo.uv, 0.0)[:, None]  # [B, 1, N, 2]
        sampled = sample_at_grid(f2d.detach(), uv, geo.input_hw)[:, :, 0]  # [B, C2, N] CamLiFlow detaches
        sampled = sampled * geo.fusable[:, None]
        return self.to3d_sk(f3d, self.to3d_align(sampled))

    def points_to_image(self, f2d: Tensor, f3d: Tensor, geo: FrameGeometry) -> Tensor:
        b, _, h, w = f2d.shape
        idx, offset = geo.pixel_links((h, w))  # [B, H·W], [B, 2, H, W]
        src = f3d.detach() if self.mode == "camliflow" else f3d
        nearest = gather_points(src, idx).view(b, -1, h, w)  # [B, C3, H, W] each pixel's nearest point
        interp = self.score(offset) * nearest  # [B, C3, H, W] learned interpolation
        return self.to2d_sk(f2d, self.to2d_align(interp))

    def forward(self, f2d: Tensor, f3d: Tensor, geo: FrameGeometry) -> tuple[Tensor, Tensor]:
        return self.points_to_image(f2d, f3d, geo), self.image_to_points(f2d, f3d, geo)
