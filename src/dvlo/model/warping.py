"""Warp f1 by the current pose estimate and re-project it onto the level grid (spec architecture.md §6, steps 1-2).

P' = q P q⁻¹ + t for the valid f1 points of level l (multiplied by the valid mask, or empty pixels would turn into
t), then P' is projected with the same cylindrical projection onto the level's H_l×W_l grid
(`CylindricalGrid.scaled`), carrying the f1 features. The nearest point wins a shared pixel (deterministic,
`dvlo.geometry.cylindrical_index`). The pixel choice is discrete, but the gathered xyz stay differentiable in
(q, t), so gradients flow through the coarse pose.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dvlo.geometry import CylindricalGrid, compose_qt, cylindrical_index, gather_to_grid, quat_rotate
from dvlo.model.set_conv import PointLevel


def warp_points(xyz: Tensor, valid: Tensor, q: Tensor, t: Tensor) -> Tensor:
    """`[B, 3, H, W]` points, `[B, H, W]` valid, pose (q `[B, 4]`, t `[B, 3]`) -> warped `[B, 3, H, W]`, 0 if empty."""
    B, _, H, W = xyz.shape
    p = xyz.reshape(B, 3, H * W).transpose(1, 2)  # [B, N, 3]
    p = quat_rotate(q[:, None], p) + t[:, None]  # [B, N, 3]
    p = p * valid.reshape(B, H * W, 1).to(p.dtype)
    return p.transpose(1, 2).reshape(B, 3, H, W)


def reproject(xyz: Tensor, valid: Tensor, feat: Tensor, grid: CylindricalGrid) -> PointLevel:
    """Project the points of `[B, 3, H, W]` (with their `[B, C, H, W]` features) onto `grid` -> a new PointLevel."""
    B, C, H, W = feat.shape
    pts = xyz.reshape(B, 3, H * W).transpose(1, 2)  # [B, N, 3]
    index = cylindrical_index(pts, valid.reshape(B, H * W), grid)  # [B, H_g, W_g], −1 where empty
    values = torch.cat((pts, feat.reshape(B, C, H * W).transpose(1, 2)), -1)  # [B, N, 3+C]
    grid_values = gather_to_grid(values, index)  # [B, 3+C, H_g, W_g]
    return PointLevel(grid_values[:, :3], index >= 0, grid_values[:, 3:])


def warp_level(level: PointLevel, q: Tensor, t: Tensor, grid: CylindricalGrid) -> PointLevel:
    """Warp one f1 level by (q, t) and re-project it onto its own grid (spec §6, refinement steps 1-2)."""
    return reproject(warp_points(level.xyz, level.valid, q, t), level.valid, level.feat, grid)


def compose_refinement(dq: Tensor, dt: Tensor, q: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Paper eq. 12-13: q^l = Δq ⊗ q^{l+1}, t^l = Δq [0, t^{l+1}] Δq⁻¹ + Δt — the matrix product T(Δ) · T^{l+1}."""
    return compose_qt(dq, dt, q, t)


__all__ = ["compose_refinement", "reproject", "warp_level", "warp_points"]
