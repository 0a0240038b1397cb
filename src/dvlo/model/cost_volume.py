"""Attentive two-stage cost volume (spec architecture.md §6; PWCLO-Net's design, on grids).

Stage 1, f1 -> f2: each f1 point takes its K_q nearest f2 points (exact kNN inside a window of the f2 grid centred
at the same pixel), builds the 10-d geometry [p, q, q − p, |q − p|], and forms
    h = MLP[128, 64, 64]([geo, f1_p, f2_q]),   w = softmax_K(MLP[128, 64]([FC(geo), h])),   e_p = Σ_K w ⊙ h.
Stage 2, within f1: K = 4 random neighbours in a 3×5 window of the f1 grid, weights from
MLP[128, 64]([FC(geo), f1_p, e_nbr]) and output Σ_K w ⊙ e_nbr (64 channels).

Difference from the public code (noted as the spec asks): the stage-1 window wraps its columns, like every other
window here (the public kNN kernel did not wrap and capped the distance at 100 m; a 360° sensor has no seam).
Invalid slots are set to −inf before each softmax; a centre with no valid slot gets a zero embedding.
The first layers' inputs are ordered [geo, f2_q, f1_p] and [FC(geo), e_nbr, f1_p] (the checkpoints' layout).

How it is computed (the same numbers as the formulas, to float rounding; a test compares them):
- the first layers are linear, and most of their inputs belong to a centre (p, f1_p) or to one source point (q,
  f2_q, e_nbr), not to a slot: W·[p, q, q − p, |q − p|] = (W_p − W_d)·p + (W_q + W_d)·q + w_n·|q − p|. So each
  source point and each centre is multiplied once, the products are gathered per slot, and only |q − p| (and, in
  stage 2, FC(geo)) is multiplied per slot. For the first l2 cost volume (K = 32, 138 inputs) that removes nearly
  all of h's first layer; BN still sees each slot's full product, so training is unchanged;
- the slots run channels-last (`[K·M, C]` rows, `SharedMLP.rows`): the gather copies whole rows, and the row-major
  products were 1.5× faster than channel-first ones on an AMD EPYC (module `set_conv`, `SharedMLP.rows`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dvlo.model.compaction import Centres, flat_source
from dvlo.model.neighbors import select_knn, select_random_k, window_candidates, window_table
from dvlo.model.set_conv import PointLevel, shared_mlp


def masked_softmax(logits: Tensor, ok: Tensor) -> Tensor:
    """Softmax over K of channels-last `[K, M, C]` with slots ok `[K, M]` False excluded; all-zero weights if none
    is ok.

    A finite fill (not −inf) keeps an empty neighbourhood from producing 0/0 = NaN in forward and backward.
    """
    w = logits.masked_fill(~ok[..., None], torch.finfo(logits.dtype).min).softmax(0)  # [K, M, C]
    return w * ok[..., None].to(w.dtype)


def split_geometry(w: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A linear layer's columns `[D, 10]` on the geometry [p, q, q − p, |q − p|] as terms on p, on q and on
    |q − p|: W·geo = (W_p − W_d)·p + (W_q + W_d)·q + w_n·|q − p|. -> `[D, 3]`, `[D, 3]`, `[D]`"""
    wp, wq, wd, wn = w[:, 0:3], w[:, 3:6], w[:, 6:9], w[:, 9]
    return wp - wd, wq + wd, wn


def distance(q: Tensor, p: Tensor) -> Tensor:
    """|q − p| of neighbours q `[K, M, 3]` and centres p `[M, 3]` -> `[K·M, 1]`.

    sqrt of a clamped square: |0| appears (the centre itself) and sqrt'(0) would be inf.
    """
    return (q - p).square().sum(-1).clamp_min(1e-12).sqrt().view(-1, 1)


def point_rows(x: Tensor) -> Tensor:
    """Per-point values `[B, C, N]` -> rows `[B·N, C]`, the batch items one after the other (a view)."""
    return flat_source(x)[0].t()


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
        knn_max_dist: float | None = None,  # stage 1: no f2 neighbour farther than this (m); None = no cap
    ):
        super().__init__()
        # True: every centre is computed in eval too (no valid-centre compaction), so that no shape depends on the
        # data; set through `DVLO.set_static_shapes`
        self.static_shapes = False
        if attn_mlp[-1] != mlp[-1]:
            raise ValueError(f"attention width {attn_mlp[-1]} must equal the cost width {mlp[-1]} (per-channel w)")
        self.window, self.k, self.seed, self.knn_max_dist = window, k, seed, knn_max_dist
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
        C2 = f2.feat.shape[1]
        L = H * W
        p1 = f1.xyz.reshape(B, 3, L)  # [B, 3, L]
        v1 = f1.valid.reshape(B, L)
        # In eval only f1's valid centres are computed (exact: the others get a zero embedding either way).
        centres = Centres(v1, compact=not (self.training or self.static_shapes))
        p = centres.take(p1)[0].t()  # [M, 3] centre points
        f1_p = centres.take(f1.feat.reshape(B, C1, L))[0].t()  # [M, C1]
        M = p.shape[0]

        # Stage 1: K_q nearest f2 points in the window, attention over them.
        table = window_table((H, W), (H, W), self.window, device=p1.device)  # [S, L]
        win = window_candidates(f2.xyz.reshape(B, 3, L), f2.valid.reshape(B, L), p1, table, self.knn_max_dist)
        idx, ok = select_knn(win, self.k)  # [B, K, L]
        K = idx.shape[1]
        ok = centres.take(ok & v1[:, None])[0]  # [K, M]
        nbr = centres.take_index(idx, L)[0].reshape(-1)  # [K·M] into the B·L f2 points
        (h_geo, h_f2, h_f1), h_shift = self.h_mlp.first_layer((10, C2, C1))  # h's input: [geo, f2_q, f1_p]
        (g_geo,), g_shift = self.geo1.first_layer((10,))
        hp, hq, hn = split_geometry(h_geo)
        gp, gq, gn = split_geometry(g_geo)
        Dh = h_geo.shape[0]
        # One product per f2 point, [q, f2_q] -> h's and FC(geo)'s terms (FC(geo) has none on f2_q) ...
        at_f2 = point_rows(torch.cat((f2.xyz.reshape(B, 3, L), f2.feat.reshape(B, C2, L)), 1))  # [B·L, 3 + C2]
        q2_rows = point_rows(f2.xyz.reshape(B, 3, L)).contiguous()  # [B·L, 3]: see q1_rows
        on_point = torch.cat((torch.cat((hq, h_f2), 1), F.pad(gq, (0, C2))))  # [Dh + 64, 3 + C2]
        # ... one per centre, [p, f1_p] (FC(geo) has none on f1_p) ...
        on_centre = torch.cat((torch.cat((hp, h_f1), 1), F.pad(gp, (0, C1))))  # [Dh + 64, 3 + C1]
        per_centre = torch.cat((p, f1_p), 1) @ on_centre.t()  # [M, Dh + 64]
        if h_shift is not None:  # eval: the folded BN shift joins the per-centre term
            per_centre += torch.cat((h_shift, g_shift))
        # ... gathered per slot, plus the one per-slot term, w_n·|q − p|. (In place: index_select's backward
        # needs only the index.)
        z = (at_f2 @ on_point.t()).index_select(0, nbr)  # [K·M, Dh + 64]
        z.unflatten(0, (K, M)).add_(per_centre)
        z.addcmul_(distance(q2_rows.index_select(0, nbr).view(K, M, 3), p), torch.cat((hn, gn)))
        h = self.h_mlp.rows(self.h_mlp.activate(0, z[:, :Dh]), start=1)  # [K·M, 64]
        fc_geo = self.geo1.activate(0, z[:, Dh:])  # [K·M, 64]
        w = masked_softmax(self.attn1.rows(torch.cat((fc_geo, h), 1)).unflatten(0, (K, M)), ok)  # [K, M, 64]
        e = (w * h.unflatten(0, (K, M))).sum(0)  # [M, 64]

        # Stage 2: smooth e over K random f1 neighbours within the radius.
        table2 = window_table((H, W), (H, W), self.stage2_window, device=p1.device)
        win2 = window_candidates(p1, v1, p1, table2, self.stage2_radius)
        idx2, ok2 = select_random_k(win2, self.stage2_k, self.training, self.seed)  # [B, K2, L]
        K2 = idx2.shape[1]
        ok2 = centres.take(ok2 & v1[:, None])[0]  # [K2, M]
        nbr2 = centres.take_index(idx2, L)[0].reshape(-1)  # [K2·M] into the B·L f1 points
        (a_geo, a_e, a_f1), a_shift = self.attn2.first_layer((self.geo2.out_ch, self.out_ch, C1))
        (g2_geo,), g2_shift = self.geo2.first_layer((10,))
        g2p, g2q, g2n = split_geometry(g2_geo)
        E = self.out_ch
        # Per f1 point: q, e_q and their terms in FC(geo) and in attn2's first layer, gathered per slot.
        e_rows = centres.put_rows(e)  # [B·L, 64], zero at invalid pixels
        # Contiguous: index_select from a strided source takes an elementwise path (l0, one thread: 0.84 ms for the
        # f2 points' rows, 0.13 ms from a contiguous copy).
        q1_rows = point_rows(p1).contiguous()  # [B·L, 3]
        e_nbr = e_rows.index_select(0, nbr2).view(K2, M, E)  # [K2, M, 64]
        geo_centre = p @ g2p.t() if g2_shift is None else torch.addmm(g2_shift, p, g2p.t())  # [M, 64]
        zg = (q1_rows @ g2q.t()).index_select(0, nbr2)  # [K2·M, 64]
        zg.unflatten(0, (K2, M)).add_(geo_centre)
        fc_geo2 = self.geo2.activate(0, zg.addcmul_(distance(q1_rows.index_select(0, nbr2).view(K2, M, 3), p), g2n))
        a_centre = f1_p @ a_f1.t() if a_shift is None else torch.addmm(a_shift, f1_p, a_f1.t())  # [M, Da]
        za = (e_rows @ a_e.t()).index_select(0, nbr2)  # [K2·M, Da]: attn2's term on e_nbr
        za.unflatten(0, (K2, M)).add_(a_centre)
        logits = self.attn2.rows(self.attn2.activate(0, za.addmm_(fc_geo2, a_geo.t())), start=1)  # [K2·M, 64]
        out = (masked_softmax(logits.unflatten(0, (K2, M)), ok2) * e_nbr).sum(0)  # [M, 64]
        return centres.put(out.t()[None]).view(B, E, H, W)


__all__ = ["AttentiveCostVolume", "masked_softmax", "split_geometry"]
