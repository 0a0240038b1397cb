"""Feature correspondence loss: an auxiliary training loss, not the paper's (off by default: weight 0).

Why it exists: where the LiDAR is degenerate (a tunnel's walls look the same one metre on), the camera still sees
the motion, but the trained fused features did not carry it. `benchmarks/feature_probe.py` on the straight tunnel
drive 43: the images' colour at the LiDAR points finds each pair's forward motion to 1-2 cm by a brute-force shift
search, while the shipped checkpoint's features F_G find what the geometry finds (no motion), with camera images
and with black ones alike. The pose loss alone never made the image branch describe the wall's texture.

What it asks: the fused feature of a point p of frame i must pick out, among the points of frame i−1 around where
the ground truth puts it, the one nearest to T_gt·p. At level l, T_gt·p is projected onto f2's level grid (the
cylindrical projection of the warping), the kh×kw window of f2 pixels around that pixel are the candidates, the
valid candidate nearest in 3D is the target (if within `max_dist`), and the loss is the cross entropy of
softmax(cos(F1(p), F2(q_j)) / τ) over the valid candidates: InfoNCE with the window's other points as negatives.
Along a tunnel wall the geometry cannot tell these candidates apart; the texture can.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dvlo.geometry import CylindricalGrid, cylindrical_pixels, transform_points
from dvlo.model.set_conv import PointLevel
from dvlo.train.config import MatchLossConfig


def level_match_loss(f1: PointLevel, f2: PointLevel, T_gt: Tensor, grid: CylindricalGrid,
                     cfg: MatchLossConfig) -> Tensor | None:
    """Cross entropy of the correspondence of one level (f1 = frame i, f2 = frame i−1, T_gt `[B, 4, 4]`: i -> i−1),
    averaged over the f1 points that have a target; None if none has."""
    B, C, H, W = f1.feat.shape
    L = H * W
    kh, kw = cfg.window
    S = kh * kw
    with torch.no_grad():  # the targets and candidates are geometry: no gradient
        p = f1.xyz.reshape(B, 3, L).transpose(1, 2)  # [B, L, 3]
        moved = transform_points(T_gt, p)  # [B, L, 3] in f2's frame
        v, u = cylindrical_pixels(moved, grid)  # [B, L] each
        dv = torch.arange(kh, device=v.device) - kh // 2
        du = torch.arange(kw, device=v.device) - kw // 2
        rows = v[..., None, None] + dv[:, None]  # [B, L, kh, 1]
        cols = (u[..., None, None] + du) % W  # [B, L, 1, kw]: columns wrap, as every window here
        inside = ((rows >= 0) & (rows < H)).expand(B, L, kh, kw).reshape(B, L, S)
        flat = (rows.clamp(0, H - 1) * W + cols).reshape(B, L * S)  # [B, L·S] f2 pixel of each candidate
        ok = inside & f2.valid.reshape(B, L).gather(1, flat).view(B, L, S)  # [B, L, S]
        q = f2.xyz.reshape(B, 3, L).gather(2, flat[:, None].expand(B, 3, L * S)).view(B, 3, L, S)
        d2 = (q - moved.transpose(1, 2)[..., None]).square().sum(1).masked_fill(~ok, torch.inf)  # [B, L, S]
        best, target = d2.min(-1)  # [B, L]
        has = f1.valid.reshape(B, L) & (best <= cfg.max_dist**2)  # [B, L]
    if not bool(has.any()):
        return None
    a = F.normalize(f1.feat.reshape(B, C, L), dim=1)  # [B, C, L]
    b = F.normalize(f2.feat.reshape(B, C, L), dim=1).gather(2, flat[:, None].expand(B, C, L * S)).view(B, C, L, S)
    logits = (a[..., None] * b).sum(1) / cfg.temperature  # [B, L, S]
    logits = logits.masked_fill(~ok, -1e4)  # finite: softmax weight 0 without inf − inf in the backward
    return F.cross_entropy(logits[has], target[has])


def match_loss(f1: list[PointLevel], f2: list[PointLevel], T_gt: Tensor, grids: list[CylindricalGrid],
               cfg: MatchLossConfig) -> Tensor:
    """Mean of `level_match_loss` over `cfg.levels` (levels without a target are left out; 0 if none has one)."""
    parts = [level_match_loss(f1[l], f2[l], T_gt, grids[l], cfg) for l in cfg.levels]
    parts = [x for x in parts if x is not None]
    return torch.stack(parts).mean() if parts else f1[0].feat.sum() * 0.0


__all__ = ["level_match_loss", "match_loss"]
