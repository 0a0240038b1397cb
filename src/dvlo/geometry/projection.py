"""Projections of LiDAR points: onto the cylindrical range grid (spec §1) and into the camera through calib.txt.

Shapes: points are `[B, N, 3]` (or `[N, 3]` for a single scan), grids are `[B, C, H, W]`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from dvlo.geometry.se3 import rows_times


@dataclass(frozen=True)
class CylindricalGrid:
    """The HDL-64E pseudo-image geometry (spec architecture.md §1)."""

    height: int = 64  # beams
    width: int = 1800  # azimuth bins: 360° / 0.2°
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    # "fixed": v = H-1-floor(...), one row per beam, grids of every level line up (our default).
    # "literal": v = H-floor(...) as the public code writes it; rows 1..64 clamped, row 0 nearly empty.
    row_mode: Literal["fixed", "literal"] = "fixed"

    def scaled(self, height: int, width: int) -> "CylindricalGrid":
        """The same field of view on a coarser grid, for re-projection at pyramid level l."""
        return CylindricalGrid(height, width, self.fov_up_deg, self.fov_down_deg, self.row_mode)


def coordinates(xyz: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """x, y, z and range r of `[..., N, 3]` points, each a contiguous `[..., N]`.

    One copy into planar form first: elementwise math on the interleaved rows of an [N, 3] array does not
    vectorise (profiled, 115k points, one thread: atan2 2.1 ms strided vs 0.26 ms contiguous; the range 1.5 ms by
    `norm(dim=-1)` vs 0.2 ms). r is sqrt(x² + y² + z²), equal to `norm` within 1 ulp.
    """
    return _planar_coordinates(xyz.movedim(-1, 0).contiguous())


def _planar_coordinates(xyz: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`coordinates` of planar points `[3, ..., N]`, which are planar already (no copy)."""
    x, y, z = xyz  # [..., N] each
    return x, y, z, (x * x + y * y + z * z).sqrt()


def cylindrical_pixels(xyz: Tensor, grid: CylindricalGrid) -> tuple[Tensor, Tensor]:
    """Row and column of each point: `[..., N, 3]` -> (v `[..., N]`, u `[..., N]`), int64, inside the grid."""
    return _pixels(*coordinates(xyz), grid)


def cylindrical_pixels_planar(xyz: Tensor, grid: CylindricalGrid) -> tuple[Tensor, Tensor]:
    """`cylindrical_pixels` of planar points `[3, N]` (the direct alignment's layout), with no copy."""
    return _pixels(*_planar_coordinates(xyz), grid)


def _pixels(x: Tensor, y: Tensor, z: Tensor, r: Tensor, grid: CylindricalGrid) -> tuple[Tensor, Tensor]:
    r = r.clamp_min(1e-8)
    # Column: u = floor((π − atan2(y, x)) / (2π/W)); forward (+x) lands at W/2. atan2 = −π gives u = W: wrap it.
    # (The wrap is a float remainder: int64 `%` does not vectorise and took 1.3 ms for 115k points.)
    u = torch.floor((math.pi - torch.atan2(y, x)) / (2 * math.pi / grid.width)).remainder_(grid.width).long()
    fov = math.radians(grid.fov_up_deg - grid.fov_down_deg)
    step = fov / (grid.height - 1)
    beam = torch.floor((torch.asin((z / r).clamp(-1.0, 1.0)) - math.radians(grid.fov_down_deg)) / step).long()
    offset = 1 if grid.row_mode == "fixed" else 0
    v = (grid.height - offset - beam).clamp(0, grid.height - 1)
    return v, u


def cylindrical_index(xyz: Tensor, valid: Tensor, grid: CylindricalGrid) -> Tensor:
    """For every grid pixel, the index of the point that fills it, or −1: `[B, N, 3]`, `[B, N]` -> `[B, H, W]`.

    When several points share a pixel the nearest one wins; among equally near points the lowest index wins.
    Both rules are order-free reductions, so the result is deterministic on CPU and GPU (the public code keeps
    whichever scatter write lands last).
    """
    B, N, _ = xyz.shape
    HW = grid.height * grid.width
    x, y, z, r = coordinates(xyz.detach())  # the pixel choice is discrete: no gradient through it
    v, u = _pixels(x, y, z, r, grid)
    pix = v * grid.width + u  # [B, N]
    rng = torch.where(valid, r, math.inf)
    # 1) nearest range per pixel.
    best_rng = torch.full((B, HW), math.inf, dtype=rng.dtype, device=rng.device)
    best_rng = best_rng.scatter_reduce(1, pix, rng, reduce="amin", include_self=True)
    # 2) among the points at that range, the lowest index.
    is_best = valid & (rng == best_rng.gather(1, pix))
    idx = torch.arange(N, device=xyz.device).expand(B, N)
    cand = torch.where(is_best, idx, torch.full_like(idx, N))
    best_idx = torch.full((B, HW), N, dtype=torch.long, device=xyz.device)
    best_idx = best_idx.scatter_reduce(1, pix, cand, reduce="amin", include_self=True)
    best_idx = torch.where(best_idx == N, torch.full_like(best_idx, -1), best_idx)
    return best_idx.view(B, grid.height, grid.width)


def gather_to_grid(values: Tensor, index: Tensor) -> Tensor:
    """Scatter per-point values onto the grid: `[B, N, C]` with index `[B, H, W]` -> `[B, C, H, W]`, 0 where empty.

    Gathered from planar rows `[B, C, N]`, which the grid layout wants anyway: on the interleaved `[B, N, C]` the
    gather, the empty-pixel mask and the final transpose took 4.4 ms for the 64×1800 range image (C = 3) and
    0.48 ms for a warped l0 (C = 19), planar 2.1 and 0.32 ms (one thread).
    """
    B, H, W = index.shape
    C = values.shape[-1]
    flat = index.view(B, 1, H * W)
    planar = values.movedim(-1, -2).contiguous()  # [B, C, N]
    picked = planar.gather(2, flat.clamp_min(0).expand(B, C, H * W)) * (flat >= 0).to(values.dtype)  # [B, C, HW]
    return picked.view(B, C, H, W)


def range_image(xyz: Tensor, valid: Tensor, grid: CylindricalGrid) -> tuple[Tensor, Tensor]:
    """The xyz pseudo image of spec §1: `[B, N, 3]` -> (xyz grid `[B, 3, H, W]`, point index `[B, H, W]`)."""
    index = cylindrical_index(xyz, valid, grid)
    return gather_to_grid(xyz, index), index


@dataclass(frozen=True)
class FusionBox:
    """Camera-frame box of fusable points; the public code's default (spec §1). None disables it."""

    x: tuple[float, float] = (-40.0, 40.0)
    y: tuple[float, float] = (-1.0, 3.0)
    z: tuple[float, float] = (0.0, 70.4)


def project_to_image(xyz_velo: Tensor, P: Tensor, Tr: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Project velodyne points through x_img = P · Tr · [X; 1].

    `xyz_velo` `[..., N, 3]`, `P` `[..., 3, 4]`, `Tr` `[..., 4, 4]` ->
    (pixel coordinates u', v' `[..., N, 2]`, depth `[..., N]` (third row of P·Tr·X), camera xyz `[..., N, 3]`).
    Pixel coordinates of points at or behind the image plane are returned as they come; `fusion_mask` drops them.
    """
    cam = rows_times(xyz_velo, Tr[..., :3, :3]) + Tr[..., None, :3, 3]  # [..., N, 3]
    img = rows_times(cam, P[..., :3, :3]) + P[..., None, :3, 3]  # [..., N, 3]
    depth = img[..., 2]
    uv = img[..., :2] / torch.where(depth.abs() < 1e-9, torch.full_like(depth, 1e-9), depth)[..., None]
    return uv, depth, cam


def project_planar(xyz_velo: Tensor, P: Tensor, Tr: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """`project_to_image` for planar points `[B, 3, N]` (the range grid's layout) -> (u', v' `[B, 2, N]`, depth
    `[B, N]`, camera xyz `[B, 3, N]`).

    Planar, the two 3×3 products are `[3, 3] @ [3, N]` matrix products: 0.8 ms for a 64×1800 grid on one thread,
    where the row form's `[N, 3] @ [3, 3]` took 2.5-3 ms each (a product with 3 columns does not vectorise).
    """
    cam = torch.baddbmm(Tr[:, :3, 3:], Tr[:, :3, :3], xyz_velo)  # [B, 3, N]
    img = torch.baddbmm(P[:, :3, 3:], P[:, :3, :3], cam)  # [B, 3, N]
    depth = img[:, 2]
    uv = img[:, :2] / torch.where(depth.abs() < 1e-9, torch.full_like(depth, 1e-9), depth)[:, None]
    return uv, depth, cam


def fusion_mask(
    uv: Tensor,
    depth: Tensor,
    cam: Tensor,
    image_hw: tuple[int, int] | Tensor,
    box: FusionBox | None = FusionBox(),
) -> Tensor:
    """Points that may act as cluster centres (spec §1): in front, inside the unpadded image, depth ≥ 0, in the box.

    `image_hw` is one (H, W) or a `[B, 2]` tensor of per-sample sizes (images of different sizes in one batch).
    """
    hw = torch.as_tensor(image_hw, device=uv.device, dtype=uv.dtype)
    if hw.dim() == 2:  # [B, 2] -> [B, 1, 2] to broadcast over N
        hw = hw[:, None, :]
    h, w = hw[..., 0], hw[..., 1]
    mask = (cam[..., 2] > 0) & (depth >= 0)
    mask &= (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    if box is not None:
        for axis, (lo, hi) in enumerate((box.x, box.y, box.z)):
            mask &= (cam[..., axis] >= lo) & (cam[..., axis] <= hi)
    return mask
