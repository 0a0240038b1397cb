"""Local Fuser (paper §3.2, eq. 3-4; spec §4) and the alternatives of the paper's ablation (tables 5 and 6).

All four variants share one interface:

    forward(img_feat [B, C, H_I, W_I], uv [B, H_l, W_l, 2], fusable [B, H_l, W_l] bool, input_hw (Hp, Wp))
        -> F_L [B, C, H_l, W_l], zeros where not fusable (spec §4 step 6, default placement)

`uv` holds the (u', v') pixel coordinates of each LiDAR-grid pixel's point in the padded input image at full
resolution; only fusable pixels are read (others may hold anything, NaN included).

Coordinate convention (spec §4 step 2). The projection P2·Tr·X puts the centre of image pixel k at coordinate k
(KITTI / OpenCV), so the padded image spans [-0.5, Wp - 0.5]. Every feature map covers that same extent, so with
`grid_sample(align_corners=False)` (whose -1..1 spans the outer edges of the corner pixels) one normalisation
serves every level: x_norm = (2u' + 1) / Wp - 1, which on a map of W_I columns (level scale s = W_I / Wp) is the
feature-pixel coordinate x_f = (u' + 0.5)·s - 0.5. `padding_mode="border"` keeps points within half a pixel of the
image edge from blending in zeros.

Variants (`build_local_fuser(kind, ...)`):
- "cluster"   the paper's clustering fuser, exactly spec §4 steps 1-5;
- "attention" Swin-like windowed cross-attention: centres query the pseudo points of their region (table 6);
- "conv"      EPNet-like LI-Fusion: conv on F_I, sample at the point, learned gate, 1×1 conv (table 6);
- "none"      no Local Fuser ("w/o LoF", table 5): F_L = 1×1 projection of F_I sampled at the point.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

LocalFuserKind = Literal["cluster", "attention", "conv", "none"]


# --------------------------------------------------------------------------------------------------- coordinates
def pixel_to_grid(uv: Tensor, input_hw: tuple[int, int]) -> Tensor:
    """(u', v') in padded-image pixels -> grid_sample coordinates in [-1, 1] (align_corners=False, see top)."""
    h, w = input_hw
    gx = (2.0 * uv[..., 0] + 1.0) / w - 1.0
    gy = (2.0 * uv[..., 1] + 1.0) / h - 1.0
    return torch.stack((gx, gy), dim=-1)  # [..., 2]


def feature_coords(uv: Tensor, input_hw: tuple[int, int], feat_hw: tuple[int, int]) -> Tensor:
    """(u', v') in padded-image pixels -> continuous (x, y) on a feature map, pixel centres at integers."""
    scale = uv.new_tensor([feat_hw[1] / input_hw[1], feat_hw[0] / input_hw[0]])  # level scale (W_I/Wp, H_I/Hp)
    return (uv + 0.5) * scale - 0.5  # [..., 2]


def sample_at_grid(img_feat: Tensor, uv: Tensor, input_hw: tuple[int, int]) -> Tensor:
    """Bilinear F_I at every LiDAR-grid pixel's (u', v'): [B, C, H_I, W_I], [B, H_l, W_l, 2] -> [B, C, H_l, W_l]."""
    # Normalise in at least float32 (a half-precision u' near 1296 would be off by up to a pixel), then match F_I.
    uv = uv.to(torch.promote_types(uv.dtype, torch.float32))
    grid = pixel_to_grid(uv, input_hw).to(img_feat.dtype)  # [B, H_l, W_l, 2]
    return F.grid_sample(img_feat, grid, mode="bilinear", padding_mode="border", align_corners=False)


def _safe_uv(uv: Tensor, fusable: Tensor) -> Tensor:
    # Non-fusable pixels (behind the camera, empty) may carry inf/NaN; grid_sample's backward would spread them into
    # the image gradient even where the output is masked, so they are replaced before any sampling.
    return torch.where(fusable[..., None], torch.nan_to_num(uv, nan=0.0, posinf=0.0, neginf=0.0), 0.0)


# ------------------------------------------------------------------------------------------------------ regions
class RegionPartition:
    """Swin-style fold of an H×W map into fold_h×fold_w regions (spec §4 step 3), padding H, W up to the fold."""

    def __init__(self, height: int, width: int, fold: tuple[int, int]) -> None:
        self.h, self.w = height, width
        self.fh, self.fw = fold
        self.rh, self.rw = -(-height // self.fh), -(-width // self.fw)  # region size, ceil division
        self.hp, self.wp = self.rh * self.fh, self.rw * self.fw  # padded map size

    @property
    def num_regions(self) -> int:
        return self.fh * self.fw

    def split(self, x: Tensor) -> Tensor:
        """Channels-last [B, H, W, C] -> [B·R, P, C] with P = rh·rw pseudo points per region (padding is zeros).

        Channels-last, because the regroup then moves runs of rw·C contiguous floats; from [B, C, H, W] it would
        gather single floats (this copy was most of the cluster fuser's CPU time).
        """
        b, c = x.shape[0], x.shape[3]
        if (self.hp, self.wp) != (self.h, self.w):  # the default grids fold evenly: no copy for a zero pad
            x = F.pad(x, (0, 0, 0, self.wp - self.w, 0, self.hp - self.h))  # [B, hp, wp, C]
        x = x.view(b, self.fh, self.rh, self.fw, self.rw, c)
        return x.permute(0, 1, 3, 2, 4, 5).reshape(b * self.num_regions, self.rh * self.rw, c)

    def merge(self, y: Tensor, batch: int) -> Tensor:
        """[B·R, P] -> [B, H, W] (the inverse of split for per-pseudo-point values, padding cropped)."""
        y = y.view(batch, self.fh, self.fw, self.rh, self.rw).permute(0, 1, 3, 2, 4)
        return y.reshape(batch, self.hp, self.wp)[:, : self.h, : self.w]

    def real(self, batch: int, device: torch.device) -> Tensor:
        """[B·R, P] bool: True for pseudo points that are real pixels, False for the fold padding."""
        rows = torch.arange(self.hp, device=device) < self.h  # [hp]
        cols = torch.arange(self.wp, device=device) < self.w  # [wp]
        inside = (rows[:, None] & cols[None, :]).view(self.fh, self.rh, self.fw, self.rw)
        return inside.permute(0, 2, 1, 3).reshape(self.num_regions, -1).repeat(batch, 1)

    def region_of(self, xy: Tensor) -> Tensor:
        """Region index of continuous feature coordinates [N, 2]: the region of the nearest feature pixel."""
        ix = torch.floor(xy[:, 0] + 0.5).long().clamp(0, self.w - 1)
        iy = torch.floor(xy[:, 1] + 0.5).long().clamp(0, self.h - 1)
        return (iy // self.rh) * self.fw + ix // self.rw  # [N]


class CentreGroups(NamedTuple):
    """Centres sorted into (batch, region) groups and padded to the largest group of this batch (no fixed caps)."""

    table: Tensor  # [G, K] long: index of the centre in each slot (into the N centres), N for a dummy slot
    valid: Tensor  # [G, K] bool: slot holds a real centre
    cell: Tensor  # [N] long: flat slot group·K + slot of each centre in the table, 0 for a non-member


def group_centres(group: Tensor, num_groups: int, bucket: bool = False) -> CentreGroups:
    """Sort N centres by group id and lay them out as a padded [G, K] table, K = the largest count (dynamic).

    A group id of `num_groups` or more marks a non-member (with static shapes every grid pixel is a candidate
    centre, and the non-fusable ones are left out this way). `bucket` rounds K up to a power of two (at least 8), so
    that compiled code sees a handful of table shapes instead of one per frame; the extra slots are dummies, which
    change no result.
    """
    n = group.numel()
    group = group.clamp_max(num_groups)  # [N]: every non-member in one spare group
    # (index_add, not bincount, whose output size depends on the data and would break a compiled graph)
    counts = group.new_zeros(num_groups + 1).index_add_(0, group, torch.ones_like(group))  # [G + 1]
    k = _table_width(counts[:num_groups], bucket)
    order = torch.argsort(group, stable=True)  # [N]
    starts = torch.cumsum(counts, 0) - counts  # [G + 1] first sorted position of each group
    slot = torch.empty_like(group)
    slot[order] = torch.arange(n, device=group.device) - starts[group[order]]
    member = group < num_groups
    cell = torch.where(member, group * k + slot, num_groups * k)  # [N]: non-members all write the one spare cell
    table = torch.full((num_groups * k + 1,), n, dtype=torch.long, device=group.device)
    table = table.index_put_((cell,), torch.arange(n, device=group.device))[:-1].view(num_groups, k)
    return CentreGroups(table, table < n, torch.where(member, cell, 0))


@torch.compiler.disable  # the one shape that the data decides: compiled code breaks its graph here, knowingly
def _table_width(counts: Tensor, bucket: bool) -> int:
    k = max(int(counts.max()) if counts.numel() else 0, 1)  # one host sync; K >= 1 keeps empty batches shaped
    return max(8, 1 << (k - 1).bit_length()) if bucket else k


class _Centres(NamedTuple):
    b: Tensor  # [N] batch index of each centre (row-major order of the LiDAR grid)
    h: Tensor  # [N] its row on the LiDAR grid
    w: Tensor  # [N] its column
    groups: CentreGroups
    part: RegionPartition
    fusable: Tensor | None  # [B, H_l, W_l] with static shapes (every pixel a centre, N = B·H_l·W_l); None: N fusable


def _locate_centres(
    img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int], fold: tuple[int, int], static: bool
) -> _Centres:
    """Fusable points become cluster centres (spec §4 step 2), grouped by the region their (u', v') falls in.

    `static`: every LiDAR-grid pixel is a centre and the non-fusable ones belong to no group, so that no shape but
    the table's (bucketed) K depends on the data; otherwise only the fusable pixels are (fewer, faster in eager).
    """
    bsz, _, hi, wi = img_feat.shape
    part = RegionPartition(hi, wi, fold)
    if static:
        b, h, w = (i.flatten() for i in torch.meshgrid(*(torch.arange(n, device=fusable.device)
                                                          for n in fusable.shape), indexing="ij"))  # [N] each
    else:
        b, h, w = fusable.nonzero(as_tuple=True)  # [N] each
    xy = feature_coords(uv[b, h, w], input_hw, (hi, wi))  # [N, 2]
    group = b * part.num_regions + part.region_of(xy)  # [N]
    if static:
        group = torch.where(fusable.flatten(), group, bsz * part.num_regions)  # non-fusable: no group
    groups = group_centres(group, bsz * part.num_regions, bucket=static)
    return _Centres(b, h, w, groups, part, fusable if static else None)


def _at_centres(grid_map: Tensor, centres: _Centres) -> Tensor:
    """A LiDAR-grid map [B, C, H_l, W_l] read at the N centres -> [N, C]."""
    x = grid_map.permute(0, 2, 3, 1)  # [B, H_l, W_l, C]
    return x.reshape(-1, x.shape[3]) if centres.fusable is not None else x[centres.b, centres.h, centres.w]


def _place(values: Tensor, centres: _Centres, like: Tensor, grid_hw: tuple[int, int]) -> Tensor:
    """Per-centre features [N, C] -> LiDAR-grid map [B, C, H_l, W_l], zeros elsewhere (spec §4 step 6)."""
    if centres.fusable is not None:  # static: the N centres are the grid's pixels, in order
        out = values.view(like.shape[0], grid_hw[0], grid_hw[1], values.shape[1])  # [B, H_l, W_l, C]
        out = torch.where(centres.fusable[..., None], out, 0.0)
    else:
        out = values.new_zeros(like.shape[0], grid_hw[0], grid_hw[1], values.shape[1])  # [B, H_l, W_l, C]
        out = out.index_put((centres.b, centres.h, centres.w), values)
    return out.permute(0, 3, 1, 2).contiguous()  # [B, C, H_l, W_l]


# ----------------------------------------------------------------------------------------- cluster (the paper)
class _Assignment(NamedTuple):
    centre: Tensor  # [G, P] long: assigned centre (index into the N fusable points), N where none
    assigned: Tensor  # [G, P] bool: pseudo point is a real pixel and its region has a centre
    sim: Tensor  # [G, P] cosine similarity to the assigned centre (0 where unassigned), differentiable
    v_pp: Tensor  # [G, P, C] value projection of the pseudo points
    v_c: Tensor  # [N, C] value projection of the centres
    centres: _Centres


class ClusterLocalFuser(nn.Module):
    """Clustering-based Local Fuser (paper §3.2, eq. 3-4; spec §4 steps 1-5)."""

    def __init__(self, channels: int, regions: tuple[int, int]) -> None:
        super().__init__()
        self.channels = channels
        self.regions = tuple(regions)  # region fold (fold_h, fold_w) of the feature map
        # f (similarity) and v (value) as one 1×1 conv with 2C outputs, applied as a matrix to channels-last maps.
        self.fv = nn.Conv2d(channels, 2 * channels, kernel_size=1)
        self.alpha = nn.Parameter(torch.tensor(1.0))  # similarity scale, eq. 3 (init 1, spec §4 step 5)
        self.beta = nn.Parameter(torch.tensor(0.0))  # similarity shift, eq. 3 (init 0)
        self.proj = nn.Linear(channels, channels)  # final 1×1 projection (spec §4 step 5)
        self.static_shapes = False  # see `_locate_centres`; set through `DVLO.set_static_shapes`

    def _assign(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> _Assignment:
        c = self.channels
        uv = _safe_uv(uv, fusable)
        w_fv, b_fv = self.fv.weight.flatten(1), self.fv.bias  # [2C, C], [2C]
        centres = _locate_centres(img_feat, uv, fusable, input_hw, self.regions, self.static_shapes)
        f_img = _at_centres(sample_at_grid(img_feat, uv, input_hw), centres)  # [N, C]
        # F_c is sampled first and projected after: bilinear weights sum to 1, so this equals sampling the projected
        # map, and only the N centres are projected.
        f_c, v_c = F.linear(f_img, w_fv, b_fv).split(c, dim=1)  # [N, C] each
        fv = F.linear(img_feat.permute(0, 2, 3, 1), w_fv, b_fv)  # [B, H_I, W_I, 2C] channels-last
        f_pp, v_pp = centres.part.split(fv).split(c, dim=2)  # [G, P, C] each: step 1, pseudo points per region
        groups = centres.groups
        f_c = torch.cat((F.normalize(f_c, dim=1), f_c.new_zeros(1, c)))[groups.table]  # [G, K, C], dummies zero
        sim = torch.einsum("gpc,gkc->gpk", F.normalize(f_pp, dim=2), f_c)  # [G, P, K] cosine s_ij, step 4
        # Dummy slots get -inf so they never win; the argmax is over s (spec: the public code's argmax over
        # σ(αs+β) differs only when α < 0).
        sim = sim + torch.where(groups.valid, 0.0, float("-inf"))[:, None, :]  # (adding is 8x faster than masked_fill)
        s_best, k_best = sim.max(dim=2)  # [G, P]
        assigned = centres.part.real(img_feat.shape[0], img_feat.device) & groups.valid.any(dim=1, keepdim=True)
        centre = groups.table.gather(1, k_best)  # [G, P]
        s_best = torch.where(assigned, s_best, 0.0)  # drop the -inf of centre-less regions (no NaN in backward)
        return _Assignment(centre, assigned, s_best, v_pp, v_c, centres)

    def forward(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> Tensor:
        a = self._assign(img_feat, uv, fusable, input_hw)
        n, c = a.v_c.shape
        # Every pseudo point is summed, unassigned ones with weight 0 into a dummy row N: cheaper than gathering
        # the assigned ones, which are nearly all of them.
        weight = torch.sigmoid(self.alpha * a.sim + self.beta) * a.assigned  # [G, P] σ(α s_ij + β), eq. 3
        idx = torch.where(a.assigned, a.centre, n).flatten()  # [G·P] centre of each pseudo point, N if none
        contrib = (weight[..., None] * a.v_pp).flatten(0, 1).to(a.v_c.dtype)  # [G·P, C] (cast: autocast mixes dtypes)
        # [N, C] v(F_c) + Σ_j σ(.) v(F_pp^j), and X = 1 + Σ_j σ(.)
        num = torch.cat((a.v_c, a.v_c.new_zeros(1, c))).index_add(0, idx, contrib)[:n]
        den = weight.new_ones(n + 1).index_add(0, idx, weight.flatten())[:n]  # [N]
        f_l = self.proj(num / den[:, None])  # [N, C], eq. 3-4 then the final projection
        return _place(f_l, a.centres, img_feat, fusable.shape[1:])

    @torch.no_grad()
    def assign(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> Tensor:
        """Cluster of every pseudo point (paper fig. 7): [B, H_I, W_I] long, the flat LiDAR-grid index h·W_l + w of
        its assigned centre, -1 where its region has no centre."""
        a = self._assign(img_feat, uv, fusable, input_hw)
        ce = a.centres
        flat = ce.h * fusable.shape[2] + ce.w  # [N]
        lut = torch.cat((flat, flat.new_full((1,), -1)))  # [N + 1]: dummy index N -> -1
        per_pp = torch.where(a.assigned, lut[a.centre], -1)  # [G, P]
        return ce.part.merge(per_pp, img_feat.shape[0])  # [B, H_I, W_I]


# ---------------------------------------------------------------------------------- attention (table 6 ablation)
class AttentionLocalFuser(nn.Module):
    """Swin-like windowed cross-attention: each centre (query) attends to the pseudo points of its region.

    q from the bilinearly sampled F_c, k and v from the pseudo points, softmax over the region's real pixels,
    multi-head with head width 16 (1/2/4/8 heads at 16/32/64/128 channels), then F_c + out-projection (residual)
    and the final 1×1 projection.
    """

    def __init__(self, channels: int, regions: tuple[int, int], head_dim: int = 16) -> None:
        super().__init__()
        self.channels = channels
        self.regions = tuple(regions)
        self.heads = max(1, channels // head_dim)
        if channels % self.heads:
            raise ValueError(f"channels {channels} not divisible into {self.heads} heads")
        self.q = nn.Linear(channels, channels)
        # No key bias: q·b_k is the same for every key of a query, so softmax cancels it (it would get no gradient).
        self.k = nn.Conv2d(channels, channels, kernel_size=1, bias=False)
        self.v = nn.Conv2d(channels, channels, kernel_size=1)
        self.out = nn.Linear(channels, channels)
        self.proj = nn.Linear(channels, channels)
        self.static_shapes = False  # see `_locate_centres`; set through `DVLO.set_static_shapes`

    def forward(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> Tensor:
        c, nh = self.channels, self.heads
        uv = _safe_uv(uv, fusable)
        centres = _locate_centres(img_feat, uv, fusable, input_hw, self.regions, self.static_shapes)
        groups = centres.groups
        f_c = _at_centres(sample_at_grid(img_feat, uv, input_hw), centres)  # [N, C]
        q = torch.cat((self.q(f_c), f_c.new_zeros(1, c)))[groups.table]  # [G, K, C] (dummy queries are zeros)
        x = img_feat.permute(0, 2, 3, 1)  # [B, H_I, W_I, C] channels-last view: the 1×1 convs as matrices
        k = centres.part.split(F.linear(x, self.k.weight.flatten(1)))  # [G, P, C]
        v = centres.part.split(F.linear(x, self.v.weight.flatten(1), self.v.bias))  # [G, P, C]
        g, kk, p = q.shape[0], q.shape[1], k.shape[1]
        q = q.view(g, kk, nh, c // nh).transpose(1, 2)  # [G, nh, K, hd]
        k = k.reshape(g, p, nh, c // nh).transpose(1, 2)  # [G, nh, P, hd]
        v = v.reshape(g, p, nh, c // nh).transpose(1, 2)  # [G, nh, P, hd]
        real = centres.part.real(img_feat.shape[0], img_feat.device)  # [G, P]
        # Regions made only of fold padding hold no centre; letting them attend to their padding keeps softmax finite.
        keys = real | ~real.any(dim=1, keepdim=True)  # [G, P]
        o = F.scaled_dot_product_attention(q, k, v, attn_mask=keys[:, None, None, :])  # [G, nh, K, hd]
        o = o.transpose(1, 2).reshape(g * kk, c)[groups.cell]  # [N, C] back to the centres (non-members: anything)
        return _place(self.proj(f_c + self.out(o)), centres, img_feat, fusable.shape[1:])


# ---------------------------------------------------------------------------------------- conv (table 6 ablation)
class ConvLocalFuser(nn.Module):
    """EPNet-like LI-Fusion (convolution-based local fusion).

    EPNet predicts a per-point weight from point and image features, sigmoid(fc(tanh(fc(F_I) + fc(F_P)))). Here the
    fuser sees only the image side, so: a 3×3 conv + BN + ReLU gives each image pixel its local neighbourhood (the
    convolutional counterpart of a cluster), F_I is sampled bilinearly at (u', v'), the gate is
    sigmoid(fc2(tanh(fc1(F_s)))) with fc1: C -> C/4 (EPNet's reduction), and a 1×1 projection follows.
    """

    def __init__(self, channels: int, regions: tuple[int, int]) -> None:
        super().__init__()
        self.regions = tuple(regions)  # unused: convolution has no regions; kept for the shared interface
        self.conv = nn.Sequential(
            nn.Conv2d(channels, channels, kernel_size=3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.ReLU(inplace=True),
        )
        hidden = max(1, channels // 4)
        self.gate = nn.Sequential(
            nn.Conv2d(channels, hidden, kernel_size=1), nn.Tanh(), nn.Conv2d(hidden, 1, kernel_size=1), nn.Sigmoid()
        )
        self.proj = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> Tensor:
        f_s = sample_at_grid(self.conv(img_feat), _safe_uv(uv, fusable), input_hw)  # [B, C, H_l, W_l]
        f_l = self.proj(f_s * self.gate(f_s))  # [B, C, H_l, W_l]
        return torch.where(fusable[:, None], f_l, 0.0)


# ------------------------------------------------------------------------------------- none ("w/o LoF", table 5)
class NoLocalFuser(nn.Module):
    """Without Local Fuser: F_L = 1×1 projection of F_c (F_I sampled at (u', v')), fused by the Global Fuser."""

    def __init__(self, channels: int, regions: tuple[int, int]) -> None:
        super().__init__()
        self.regions = tuple(regions)  # unused, shared interface
        self.proj = nn.Conv2d(channels, channels, kernel_size=1)

    def forward(self, img_feat: Tensor, uv: Tensor, fusable: Tensor, input_hw: tuple[int, int]) -> Tensor:
        f_c = sample_at_grid(img_feat, _safe_uv(uv, fusable), input_hw)  # [B, C, H_l, W_l]
        return torch.where(fusable[:, None], self.proj(f_c), 0.0)


_LOCAL_FUSERS: dict[str, type[nn.Module]] = {
    "cluster": ClusterLocalFuser,
    "attention": AttentionLocalFuser,
    "conv": ConvLocalFuser,
    "none": NoLocalFuser,
}


def build_local_fuser(kind: LocalFuserKind, channels: int, regions: tuple[int, int]) -> nn.Module:
    """The Local Fuser of one level: `channels` image channels in and out, `regions` the (fold_h, fold_w) fold."""
    if kind not in _LOCAL_FUSERS:
        raise ValueError(f"unknown local fuser {kind!r}; expected one of {sorted(_LOCAL_FUSERS)}")
    return _LOCAL_FUSERS[kind](channels, tuple(regions))


__all__ = [
    "LocalFuserKind",
    "build_local_fuser",
    "ClusterLocalFuser",
    "AttentionLocalFuser",
    "ConvLocalFuser",
    "NoLocalFuser",
    "RegionPartition",
    "group_centres",
    "pixel_to_grid",
    "feature_coords",
    "sample_at_grid",
]
