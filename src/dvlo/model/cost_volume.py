"""Attentive two-stage cost volume (spec architecture.md §6; PWCLO-Net's design, on grids).

Stage 1, f1 -> f2: each f1 point takes its K_q nearest f2 points (exact kNN inside a window of the f2 grid centred
at the same pixel), builds the 10-d geometry [p, q, q − p, |q − p|], and forms
    h = MLP[128, 64, 64]([geo, f1_p, f2_q]),   w = softmax_K(MLP[128, 64]([FC(geo), h])),   e_p = Σ_K w ⊙ h.
Stage 2, within f1: K = 4 random neighbours in a 3×5 window of the f1 grid, weights from
MLP[128, 64]([FC(geo), f1_p, e_nbr]) and output Σ_K w ⊙ e_nbr (64 channels).

Difference from the public code (noted as the spec asks): the stage-1 window wraps its columns, like every other
window here (the public kNN kernel did not wrap and capped the distance at 100 m; a 360° sensor has no seam).
Invalid slots are set to −inf before each softmax; a centre with no valid slot gets a zero embedding.
The concatenations are ordered [geo, f2_q, f1_p] and [FC(geo), e_nbr, f1_p]: f1_p is the same for all K
neighbours, so it enters the first layer once per centre (`SharedMLP(context=...)`) instead of being copied K times.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dvlo.model.compaction import Centres, flat_source
from dvlo.model.neighbors import gather_points, select_knn, select_random_k, window_candidates, window_table
from dvlo.model.set_conv import PointLevel, shared_mlp


def masked_softmax(logits: Tensor, ok: Tensor) -> Tensor:
    """Softmax over K of `[B, C, K, L]` with slots ok `[B, K, L]` False excluded; all-zero weights if none is ok.

    A finite fill (not −inf) keeps an empty neighbourhood from producing 0/0 = NaN in forward and backward.
    """
    w = logits.masked_fill(~ok[:, None], torch.finfo(logits.dtype).min).softmax(2)  # [B, C, K, L]
    return w * ok[:, None].to(w.dtype)


def geometry(p: Tensor, q: Tensor) -> Tensor:
    """The 10-d vector [p, q, q − p, |q − p|] of centre p `[B, 3, L]` and neighbours q `[B, 3, K, L]`."""
    p = p[:, :, None].expand_as(q)  # [B, 3, K, L]
    d = q - p
    # sqrt of a clamped square: |0| appears (the centre itself) and sqrt'(0) would be inf.
    dist = d.square().sum(1, keepdim=True).clamp_min(1e-12).sqrt()  # [B, 1, K, L]
    return torch.cat((p, q, d, dist), 1)  # [B, 10, K, L]


class AttentiveCostVolume(nn.Module):
    """Cost volume between f1 and f2 on the same H×W grid: `[B, C1, H, W]`, `[B, C2, H, W]` -> `[B, 64, H, W]`."""

    def __init__(
        self,
        f1_ch: int,
        f2_ch: int,
        window: tuple[int, int],  # stage-1 window in the f2 grid (spec §6 table)
        k: int,  # K_q nearest f2 points
        mlp: tuple[int, ...] = (128, 64, 64),
        attn_mlp: tuple[int, ...] = (128, 64),
        stage2_window: tuple[int, int] = (3, 5),
        stage2_k: int = 4,
        stage2_radius: float = 4.5,
        seed: int = 0,
    ):
        super().__init__()
        if attn_mlp[-1] != mlp[-1]:
            raise ValueError(f"attention width {attn_mlp[-1]} must equal the cost width {mlp[-1]} (per-channel w)")
        self.window, self.k, self.seed = window, k, seed
        self.stage2_window, self.stage2_k, self.stage2_radius = stage2_window, stage2_k, stage2_radius
        self.out_ch = mlp[-1]
        geo_ch = attn_mlp[-1]
        self.h_mlp = shared_mlp(10 + f2_ch + f1_ch, mlp)  # h = MLP[128,64,64]([geo, f2_q, f1_p])
        self.geo1 = shared_mlp(10, (geo_ch,))  # FC(geo) -> 64
        self.attn1 = shared_mlp(geo_ch + mlp[-1], attn_mlp)  # MLP[128,64]([FC(geo), h])
        self.geo2 = shared_mlp(10, (geo_ch,))
        self.attn2 = shared_mlp(geo_ch + mlp[-1] + f1_ch, attn_mlp)  # MLP[128,64]([FC(geo), e_nbr, f1_p])

    def forward(self, f1: PointLevel, f2: PointLevel) -> Tensor:
        B, C1, H, W = f1.feat.shape
        L = H * W
        p1 = f1.xyz.reshape(B, 3, L)  # [B, 3, L]
        v1 = f1.valid.reshape(B, L)
        # In eval only f1's valid centres are computed (exact: the others get a zero embedding either way).
        centres = Centres(v1, compact=not self.training)
        p, feat = centres.take(p1), centres.take(f1.feat.reshape(B, C1, L))  # [1, 3, M], [1, C1, M]

        # Stage 1: K_q nearest f2 points in the window, attention over them.
        table = window_table((H, W), (H, W), self.window, device=p1.device)  # [S, L]
        win = window_candidates(f2.xyz.reshape(B, 3, L), f2.valid.reshape(B, L), p1, table)
        idx, ok = select_knn(win, self.k)  # [B, K, L]
        ok = centres.take(ok & v1[:, None])  # [1, K, M]
        src2 = flat_source(torch.cat((f2.xyz.reshape(B, 3, L), f2.feat.reshape(B, -1, L)), 1))  # [1, 3+C2, B·L]
        nbr = gather_points(src2, centres.take_index(idx, L))  # [1, 3+C2, K, M]
        geo = geometry(p, nbr[:, :3])  # [1, 10, K, M]
        h = self.h_mlp(torch.cat((geo, nbr[:, 3:]), 1), context=feat)  # [1, 64, K, M] on [geo, f2_q, f1_p]
        w = masked_softmax(self.attn1(torch.cat((self.geo1(geo), h), 1)), ok)  # [1, 64, K, M]
        e = centres.put((w * h).sum(2))  # [B, 64, L]

        # Stage 2: smooth e over K random f1 neighbours within the radius.
        table2 = window_table((H, W), (H, W), self.stage2_window, device=p1.device)
        win2 = window_candidates(p1, v1, p1, table2, self.stage2_radius)
        idx2, ok2 = select_random_k(win2, self.stage2_k, self.training, self.seed)  # [B, K2, L]
        ok2 = centres.take(ok2 & v1[:, None])  # [1, K2, M]
        nbr2 = gather_points(flat_source(torch.cat((p1, e), 1)), centres.take_index(idx2, L))  # [1, 3+64, K2, M]
        geo2 = geometry(p, nbr2[:, :3])
        e_nbr = nbr2[:, 3:]  # [1, 64, K2, M]
        logits = self.attn2(torch.cat((self.geo2(geo2), e_nbr), 1), context=feat)  # on [FC(geo), e_nbr, f1_p]
        out = centres.put((masked_softmax(logits, ok2) * e_nbr).sum(2))  # [B, 64, L]
        return out.view(B, self.out_ch, H, W)


__all__ = ["AttentiveCostVolume", "geometry", "masked_softmax"]
