"""Projection-aware set conv and the four-level point pyramid (spec architecture.md §2).

A set conv at stride (s_h, s_w) keeps input pixel (h·s_h, w·s_w) as centre, takes the valid neighbours within the
radius from a kh×kw window around it (columns wrap, rows zero-padded), keeps K of them at random, runs
`[xyz_nbr − xyz_ctr, feat_nbr]` through a shared MLP (1×1 conv + BN + ReLU per layer) and max-pools over K.

Departure from the public code (spec §2): empty slots are excluded from the max by a mask (the public code lets
them enter as [−p_c, 0]); an invalid centre, or one with no valid neighbour, gives a zero feature.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dvlo.model.neighbors import gather_points, select_random_k, strided_centres, window_candidates, window_table


class SharedMLP(nn.Module):
    """1×1 conv + BN + ReLU per layer (spec §2, §6.5: every MLP, the last before a softmax included).

    Input `[B, C, *spatial]` (grids `[B, C, H, W]` or neighbours `[B, C, K, L]`), output `[B, D, *spatial]`.
    The parameters are ordinary `nn.Conv2d` / `nn.BatchNorm2d` modules, but the forward runs the 1×1 conv as one
    matmul over the flattened positions, and in eval folds BN into the weights (W' = γ/σ · W, b' = β − γμ/σ):
    profiling the streaming step showed `conv2d` 1×1 at ~2.5× the cost of the matmul and BN as a separate pass.
    """

    def __init__(self, in_ch: int, widths: tuple[int, ...]):
        super().__init__()
        chs = (in_ch, *widths)
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 1, bias=False) for a, b in zip(chs[:-1], chs[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm2d(b) for b in widths)
        self.out_ch = widths[-1]
        self._folded: dict[int, tuple[tuple, Tensor, Tensor]] = {}  # layer -> (key, W', b'), see _layer_weights

    def forward(self, x: Tensor) -> Tensor:
        """`x` `[B, C, *spatial]` -> `[B, D, *spatial]`."""
        B, _, *spatial = x.shape
        h = x.flatten(2)  # [B, C, N] (flatten, not reshape(B, C, -1): N may be 0, no centre valid)
        for i in range(len(self.convs)):
            w, shift = self._layer_weights(i)
            h = self._norm_relu(i, channel_matmul(w, h), shift)  # [B, D, N]
        return h.view(B, self.out_ch, *spatial)

    def pooled(self, src: Tensor, index: Tensor, ok: Tensor, centre: Tensor | None = None) -> Tensor:
        """Max over K of the MLP on the slots `[src_nbr − (centre, 0…)]`, slots with ok False excluded.

        `src` `[B, C, N]` holds every source point (xyz first when `centre` is given), `index`/`ok` `[B, K, L]`
        pick K slots per centre, `centre` `[B, 3, L]` is subtracted from each slot's xyz. Equal to
        `masked_max(forward(gather_points(src, index) − centre, zeroed where not ok), ok)`, computed faster:
        - the first layer is linear, W·(x_j − c) = (W·x)_j − W_xyz·c, so it multiplies each source point once
          (N·C·D) instead of every slot (K·L·C·D); for the set upconvs, with N a quarter of L and K = 8, that
          was most of their work;
        - it runs channels-last (`[slots, D]`), so the gather copies whole rows of D floats: the channel-first
          gather cost as much as the matmuls (profiled).
        Empty slots still enter BatchNorm as the zero input they are in the gather-first form. -> `[B, D, L]`
        """
        B, C, N = src.shape
        K, L = index.shape[-2:]
        if not transform_first(N, C, K, L):  # the first set conv: 3 channels of all 64×1800 pixels
            nbr = gather_points(src, index)  # [B, C, K, L]
            x = nbr if centre is None else torch.cat((nbr[:, :3] - centre[:, :, None], nbr[:, 3:]), 1)
            return masked_max(self(x * ok[:, None].to(x.dtype)), ok)
        inplace = not torch.is_grad_enabled()  # in-place ops reuse buffers; only where autograd needs nothing
        m = ok[..., None].to(src.dtype)  # [B, K, L, 1]
        w, shift = self._layer_weights(0)
        y = torch.matmul(src.transpose(1, 2), w.t())  # [B, N, D]: the first layer, once per source point
        rows = (index.clamp_min(0) + N * torch.arange(B, device=index.device)[:, None, None]).reshape(-1)  # [B·K·L]
        D = y.shape[-1]
        h = y.reshape(B * N, D).index_select(0, rows).view(B, K, L, D)  # [B, K, L, D]
        per_centre = None if centre is None else torch.matmul(centre.transpose(1, 2), w[:, :3].t())[:, None]
        if self.training:  # BN takes batch statistics, which must see empty slots as the zero input they were
            h = (h if per_centre is None else h - per_centre) * m
            h = self._norm_relu(0, h.view(B * K * L, D), None)
        else:  # empty slots only need to stay out of the max (below); the folded shift joins the centre term
            b = shift if per_centre is None else shift - per_centre  # [D] or [B, 1, L, D]
            h = (h.add_(b) if inplace else h + b).view(B * K * L, D).relu_()
        h = self.rows(h, start=1).view(B, K, L, self.out_ch)
        h = h.mul_(m) if inplace else h * m  # ReLU output ≥ 0: zeroing the empty slots excludes them from the max
        return max_of_relu(h, 1).transpose(1, 2).contiguous()  # [B, D, L]

    def rows(self, h: Tensor, start: int = 0) -> Tensor:
        """Layers `start`.. on channels-last rows `[N, C]` -> `[N, D]`.

        Channels-last, because the slot MLPs are matrix products with many rows: on the AMD EPYC host (MKL, one
        thread) `[N, C] @ [C, D]` ran at 46-66 GFLOP/s where the channel-first `[D, C] @ [C, N]` of the same size
        ran at 31-41 (N = 13710 slots, C, D = 64 or 128).
        """
        for i in range(start, len(self.convs)):
            w, shift = self._layer_weights(i)
            if self.training:
                h = self._norm_relu(i, torch.mm(h, w.t()), None)
            else:
                h = torch.addmm(shift, h, w.t()).relu_()  # the shift added inside the matmul, not in a pass
        return h

    def first_layer(self, widths: tuple[int, ...]) -> tuple[tuple[Tensor, ...], Tensor | None]:
        """The first layer's matrix split into the column blocks of the input parts `widths`, for a caller that
        multiplies each part where it is cheapest (once per point, once per centre) and adds them up. With the
        shift (eval: BN folded, None in training) and `activate(0, ·)` that is the layer."""
        w, shift = self._layer_weights(0)
        return w.split(widths, 1), shift

    def activate(self, i: int, z: Tensor) -> Tensor:
        """BN + ReLU of layer i on its product z `[N, D]` (channels-last); in eval z must include the folded
        shift. In place where autograd allows."""
        if self.training:  # z may be a column block of a wider product: BN on a strided [N, D] is 3× slower
            return self._norm_relu(i, z.contiguous(), None)
        return z.relu_() if not torch.is_grad_enabled() else z.relu()

    def _layer_weights(self, i: int) -> tuple[Tensor, Tensor | None]:
        """Layer i's 1×1 conv as a matrix `[D, C]`, BN folded in eval (W' = γ/σ·W), and the folded shift b'.

        Without autograd the folded pair is kept until a tensor it comes from changes (its storage or its version
        counter, which every in-place update bumps): folding all 83 layers of the paper network took 7 ms a
        frame on one thread, all of it small ops. Parameters made in inference mode have no version counter, so
        theirs is folded every time.
        """
        if self.training:
            return self.convs[i].weight.flatten(1), None  # [D, C]
        bn = self.norms[i]
        key = None
        # Only without autograd history (a cached pair must not outlive its graph), and not when compiling: the
        # compiled graph folds the weights itself, and the cache's pointer key cannot be traced.
        if not torch.is_grad_enabled() and not torch.compiler.is_compiling():
            try:
                key = (bn.eps, *((t.data_ptr(), t._version) for t in
                                 (self.convs[i].weight, bn.weight, bn.bias, bn.running_mean, bn.running_var)))
            except RuntimeError:  # "Inference tensors do not track version counter": folded every time
                pass
            cached = self._folded.get(i)
            if key is not None and cached is not None and cached[0] == key:
                return cached[1], cached[2]
        scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)  # [D]
        w = self.convs[i].weight.flatten(1)  # [D, C]
        folded = w * scale[:, None], bn.bias - bn.running_mean * scale  # b' = β − γμ/σ
        if key is not None:
            self._folded[i] = (key, *folded)
        return folded

    def _norm_relu(self, i: int, h: Tensor, shift: Tensor | None) -> Tensor:
        """BN (batch statistics in training, the folded shift in eval) and ReLU, in place, of `[B, D, N]` (or, in
        training, of channels-last `[N, D]`)."""
        if shift is None:
            bn = self.norms[i]
            h = F.batch_norm(h, bn.running_mean, bn.running_var, bn.weight, bn.bias, True, bn.momentum, bn.eps)
        else:
            h += shift[:, None]
        return h.relu_()


def channel_matmul(w: Tensor, x: Tensor) -> Tensor:
    """`w` `[D, C]` applied to every position of `x` `[B, C, N]` -> `[B, D, N]`.

    `torch.matmul` of a matrix and a batch transposes both and copies x into rows first, and its backward
    reduces the broadcast matrix slowly: profiled in training, a fifth of the step's copies, and 2-5× the time
    of `mm` (B = 1, the eval and flattened layouts) or `bmm` on the expanded matrix (docs/performance-log.md).
    """
    if x.shape[0] == 1:
        return torch.mm(w, x[0])[None]
    return torch.bmm(w.expand(x.shape[0], -1, -1), x)


def transform_first(n_src: int, channels: int, k: int, centres: int) -> bool:
    """Whether `SharedMLP.pooled` applies the first layer before the gather: when multiplying the N source points
    and gathering D-wide rows (N·C·D + K·L·D) is cheaper than gathering C-wide slots and multiplying them all
    (≈ K·L·C·D). False only for the first set conv (3 channels of every pixel, as many slots as pixels)."""
    return n_src * channels + k * centres < k * centres * channels


def shared_mlp(in_ch: int, widths: tuple[int, ...]) -> SharedMLP:
    return SharedMLP(in_ch, widths)


def masked_max(x: Tensor, ok: Tensor) -> Tensor:
    """Max over the K axis of `[B, C, K, L]` ignoring slots with ok `[B, K, L]` False; 0 where none is ok.

    The inputs come out of a ReLU (≥ 0), so zeroing the excluded slots excludes them from the max exactly, and an
    empty neighbourhood gives 0 by itself.
    """
    m = ok[:, None].to(x.dtype)
    x = x * m if torch.is_grad_enabled() else x.mul_(m)  # in place only where autograd does not need x
    return max_of_relu(x, 2)  # [B, C, L]


class _MaxOfReLU(torch.autograd.Function):
    """`amax` over one axis, with a backward of one pass: the gradient goes to every slot equal to the max.

    `amax`'s own backward also counts the tied slots and splits the gradient between them, in five passes over the
    slots and a copy (profiled: with the copy that followed it, about 5 % of a small preset training step). Here
    the ties are zeros from the ReLU (empty slots, inactive channels), whose gradient the ReLU stops either way;
    equal positive values at two slots of one centre would need two identical neighbours.
    """

    @staticmethod
    def forward(ctx, x: Tensor, dim: int) -> Tensor:
        y = x.amax(dim)
        ctx.save_for_backward(x, y)
        ctx.dim = dim
        return y

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None]:
        x, y = ctx.saved_tensors
        return torch.where(x == y.unsqueeze(ctx.dim), grad.unsqueeze(ctx.dim), 0.0), None


def max_of_relu(x: Tensor, dim: int) -> Tensor:
    """Max over `dim` of a ReLU output (x ≥ 0); the same values as `amax`, with a faster backward (`_MaxOfReLU`)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _MaxOfReLU.apply(x, dim)
    return x.amax(dim)


@dataclass
class PointLevel:
    """One pyramid level of one frame: the grid's points, which pixels hold one, and their features."""

    xyz: Tensor  # [B, 3, H, W] point coordinates (0 where empty)
    valid: Tensor  # [B, H, W] bool
    feat: Tensor  # [B, C, H, W] features (F_G after fusion), 0 at invalid pixels


class SetConv(nn.Module):
    """One projection-aware set conv: (xyz, valid, feat) at H×W -> the same at ceil(H/s_h)×ceil(W/s_w)."""

    def __init__(
        self,
        in_ch: int,
        mlp: tuple[int, ...],
        window: tuple[int, int],
        stride: tuple[int, int],
        k: int,
        radius: float,
        seed: int = 0,
    ):
        super().__init__()
        self.in_ch, self.window, self.stride, self.k, self.radius, self.seed = in_ch, window, stride, k, radius, seed
        self.mlp = shared_mlp(3 + in_ch, mlp)
        self.out_ch = mlp[-1]

    def forward(self, xyz: Tensor, valid: Tensor, feat: Tensor | None) -> PointLevel:
        B, _, H, W = xyz.shape
        ctr_xyz, ctr_valid = strided_centres(xyz, valid, self.stride)  # [B, 3, Ho, Wo], [B, Ho, Wo]
        Ho, Wo = ctr_xyz.shape[-2:]
        table = window_table((H, W), (Ho, Wo), self.window, self.stride, device=xyz.device)  # [S, L]
        src_xyz = xyz.reshape(B, 3, H * W)  # [B, 3, HW]
        ctr = ctr_xyz.reshape(B, 3, Ho * Wo)  # [B, 3, L]
        win = window_candidates(src_xyz, valid.reshape(B, H * W), ctr, table, self.radius)
        index, ok = select_random_k(win, self.k, self.training, self.seed)  # [B, K, L] each
        ok = ok & ctr_valid.reshape(B, 1, Ho * Wo)  # an invalid centre gives a zero feature
        src = src_xyz if feat is None else torch.cat((src_xyz, feat.reshape(B, -1, H * W)), 1)  # [B, 3+C, HW]
        # MLP on [xyz_nbr − xyz_ctr, feat_nbr] of each slot; empty slots enter as zeros and are masked from the max
        out = self.mlp.pooled(src, index, ok, ctr)  # [B, D, L]
        return PointLevel(ctr_xyz, ctr_valid, out.view(B, self.out_ch, Ho, Wo))


class PointPyramid(nn.Module):
    """The point branch: four set convs l0..l3 (spec §2 table); weights shared between the two frames.

    The pyramid is exposed level by level (`levels[l]`) because the fusion of level l feeds level l+1.
    """

    def __init__(
        self,
        strides: tuple[tuple[int, int], ...],
        windows: tuple[tuple[int, int], ...],
        ks: tuple[int, ...],
        radii: tuple[float, ...],
        mlps: tuple[tuple[int, ...], ...],
        seed: int = 0,
    ):
        super().__init__()
        in_chs = (0, *(m[-1] for m in mlps[:-1]))  # l0 sees only xyz offsets (its input features are zeros)
        self.levels = nn.ModuleList(
            SetConv(c, m, win, s, k, r, seed + i)
            for i, (c, m, win, s, k, r) in enumerate(zip(in_chs, mlps, windows, strides, ks, radii))
        )

    @property
    def channels(self) -> tuple[int, ...]:
        return tuple(level.out_ch for level in self.levels)


__all__ = ["PointLevel", "PointPyramid", "SetConv", "SharedMLP", "masked_max", "shared_mlp"]
