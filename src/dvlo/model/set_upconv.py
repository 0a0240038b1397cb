"""Set upconv: bring a coarse embedding (or mask) up to a finer grid (spec architecture.md §6, refinement step 4).

Each fine pixel (h, w) looks at a 7×15 window of the coarser grid centred at (h // s_h, w // s_w), keeps K = 8 random
valid coarse points within the radius (9 / 6 / 3 m into l2 / l1 / l0), runs MLP[128, 64] on
[Δxyz, coarse feature], max-pools over K, concatenates the dense f1 features of the fine pixel and applies MLP[64].
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from dvlo.model.compaction import Centres, flat_source
from dvlo.model.neighbors import select_random_k, upsample_candidates, window_table
from dvlo.model.set_conv import PointLevel, shared_mlp


class Neighbours(NamedTuple):
    """The K coarse neighbours of the listed fine pixels, as `SetUpConv.neighbours` finds them."""

    centres: Centres  # the fine pixels searched (eval: the valid ones)
    index: Tensor  # [1, K, M] coarse point, the batch items side by side (`flat_source`)
    ok: Tensor  # [1, K, M] bool


class SetUpConv(nn.Module):
    """(coarse level, its features `[B, C, Hc, Wc]`, fine level) -> features `[B, D, Hf, Wf]` on the fine grid."""

    def __init__(
        self,
        coarse_ch: int,
        fine_ch: int,
        stride: tuple[int, int],  # fine -> coarse stride between the two levels
        window: tuple[int, int] = (7, 15),
        k: int = 8,
        radius: float = 9.0,
        mlp: tuple[int, ...] = (128, 64),
        mlp2: tuple[int, ...] = (64,),
        seed: int = 0,
    ):
        super().__init__()
        # True: every centre is computed in eval too (no valid-centre compaction), so that no shape depends on the
        # data; set through `DVLO.set_static_shapes`
        self.static_shapes = False
        self.stride, self.window, self.k, self.radius, self.seed = stride, window, k, radius, seed
        self.mlp = shared_mlp(3 + coarse_ch, mlp)  # on [Δxyz, coarse feature]
        self.mlp2 = shared_mlp(mlp[-1] + fine_ch, mlp2)  # on [pooled, dense f1 feature]
        self.out_ch = mlp2[-1]

    def neighbours(self, coarse: PointLevel, fine: PointLevel) -> Neighbours:
        """K coarse neighbours of every fine pixel (in eval: of every valid one).

        Depends only on the two grids, so the embedding and mask upconvs of one level share it (one search).
        """
        B, _, Hc, Wc = coarse.xyz.shape
        Hf, Wf = fine.xyz.shape[-2:]
        valid = fine.valid.reshape(B, Hf * Wf)  # [B, L]
        # In eval only the valid fine pixels are searched and computed (exact: the others carry zeros either way).
        centres = Centres(valid, compact=not (self.training or self.static_shapes))
        table = window_table((Hc, Wc), (Hf, Wf), self.window, self.stride, upsample=True, device=valid.device)
        win = upsample_candidates(coarse.xyz.reshape(B, 3, Hc * Wc), coarse.valid.reshape(B, Hc * Wc),
                                  fine.xyz.reshape(B, 3, Hf * Wf), table, self.radius, centres)
        index, ok = select_random_k(win, self.k, self.training, self.seed)  # [1, K, M] each
        return Neighbours(centres, index, ok & centres.take(valid[:, None]))

    def forward(
        self,
        coarse: PointLevel,
        coarse_feat: Tensor,
        fine: PointLevel,
        nbrs: Neighbours | None = None,
    ) -> Tensor:
        B, C, Hc, Wc = coarse_feat.shape
        Hf, Wf = fine.xyz.shape[-2:]
        L = Hf * Wf
        centres, index, ok = self.neighbours(coarse, fine) if nbrs is None else nbrs  # index, ok: [1, K, M]
        src = torch.cat((coarse.xyz.reshape(B, 3, Hc * Wc), coarse_feat.reshape(B, C, Hc * Wc)), 1)  # [B, 3+C, Nc]
        ctr = centres.take(fine.xyz.reshape(B, 3, L))  # [1, 3, M]
        # MLP on [Δxyz, coarse feature] of each slot, its first layer applied to the B·Nc coarse points before the
        # gather (a quarter of the fine pixels, and K = 8 slots each)
        pooled = self.mlp.pooled(flat_source(src), index, ok, ctr)  # [1, 64, M]
        dense = centres.take(fine.feat.reshape(B, -1, L))  # [1, Cf, M]
        out = self.mlp2(torch.cat((pooled, dense), 1)[..., None])[..., 0]  # [1, D, M]
        valid = centres.take(fine.valid.reshape(B, 1, L)).to(out.dtype)  # [1, 1, M]
        return centres.put(out * valid).view(B, self.out_ch, Hf, Wf)  # invalid fine pixels carry nothing


__all__ = ["Neighbours", "SetUpConv"]
