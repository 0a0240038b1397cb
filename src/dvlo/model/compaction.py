"""Valid-centre compaction: run per-centre work on the valid grid pixels only (an exact speed-up in eval).

A level's grid `[B, C, H, W]` has empty pixels (no LiDAR return, or nothing warped onto them): on drive 0013 about
a third of the l0 pixels of the warped f1. The cost volume and the set upconvs give those centres a zero output, yet
dense code runs their K neighbours through every MLP. `Centres` lists the valid centres of the whole batch as one
flat axis, so the per-slot MLPs see `[1, C, K, M]` with M the number of valid centres, and puts the results back
into a zeroed `[B, D, L]`.

Compaction is used only where it changes no number: in eval, where BatchNorm is a fixed affine map. In training
BatchNorm takes statistics over all slots, the empty centres' included, so `Centres(valid, compact=False)` keeps
every centre (still on one flat axis: the statistics over `[1, C, K, B·L]` equal those over `[B, C, K, L]`).
"""

from __future__ import annotations

import torch
from torch import Tensor


class Centres:
    """The centres of a `[B, L]` validity mask as one flat axis: all B·L of them, or only the valid ones."""

    def __init__(self, valid: Tensor, compact: bool):
        self.B, self.L = valid.shape
        flat = valid.reshape(-1)  # [B·L]
        # nonzero is a CPU-GPU sync point on CUDA; a dense batch (compact=False) needs none.
        self.rows: Tensor | None = flat.nonzero().squeeze(1) if compact else None  # [M] into B·L

    def take(self, x: Tensor) -> Tensor:
        """Per-centre values `[B, C, L]` -> `[1, C, M]`."""
        C = x.shape[1]
        flat = x.transpose(0, 1).reshape(C, self.B * self.L)  # [C, B·L] (a view when B == 1)
        return (flat if self.rows is None else flat.index_select(1, self.rows))[None]

    def take_index(self, index: Tensor, n_src: int) -> Tensor:
        """Neighbour indices `[B, K, L]` into each batch item's n_src source points (−1: none) -> `[1, K, M]`
        into the flattened `[1, C, B·n_src]` of `flat_source`; −1 reads point 0 of its own item, as `gather_points`
        does."""
        offset = n_src * torch.arange(self.B, device=index.device)[:, None, None]  # [B, 1, 1]
        return self.take(index.clamp_min(0) + offset)

    def put(self, y: Tensor) -> Tensor:
        """`[1, D, M]` -> `[B, D, L]`, zero at the centres left out."""
        D = y.shape[1]
        if self.rows is None:
            flat = y[0]  # [D, B·L]
        else:
            flat = y.new_zeros(D, self.B * self.L).index_copy_(1, self.rows, y[0])  # [D, B·L]
        return flat.view(D, self.B, self.L).transpose(0, 1).contiguous()  # [B, D, L]

    def put_rows(self, y: Tensor) -> Tensor:
        """Channels-last `[M, D]` -> `[B·L, D]`, zero at the centres left out."""
        if self.rows is None:
            return y
        return y.new_zeros(self.B * self.L, y.shape[1]).index_copy_(0, self.rows, y)


def flat_source(x: Tensor) -> Tensor:
    """Source points `[B, C, N]` -> `[1, C, B·N]`, the batch items side by side (for `Centres.take_index`)."""
    B, C, N = x.shape
    return x.transpose(0, 1).reshape(1, C, B * N)


__all__ = ["Centres", "flat_source"]
