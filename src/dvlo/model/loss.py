"""Multi-level pose loss with learnable weights (spec architecture.md §7, paper eq. 14-15).

Per level: L^l = L_t · exp(−k_x) + k_x + L_q · exp(−k_q) + k_q, with
    L_t = mean |t − t_gt| (element-wise L1 over batch and axes),  L_q = mean_b ‖q_gt − q / ‖q‖‖₂,
and k_x, k_q learnable scalars shared by the levels (initialised 0.0 and −2.5).
Total: 1.6·L(l3) + 0.8·L(l2) + 0.4·L(l1) + 0.2·L(l0).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dvlo.geometry import quat_normalize
from dvlo.geometry.se3 import qt_from_se3


class DVLOLoss(nn.Module):
    """`(quats, trans)` per level (l0..l3) and ground truth T_gt `[B, 4, 4]` (f1 -> f2, LiDAR frame) -> loss."""

    def __init__(self, level_weights: tuple[float, ...] = (0.2, 0.4, 0.8, 1.6), k_x: float = 0.0, k_q: float = -2.5,
                 quat_sign: str = "nearest"):
        super().__init__()
        if quat_sign not in ("nearest", "as_predicted"):
            raise ValueError(f"unknown quaternion sign rule {quat_sign!r}; expected 'nearest' or 'as_predicted'")
        self.nearest_sign = quat_sign == "nearest"
        self.level_weights = tuple(level_weights)  # l0..l3
        self.k_x = nn.Parameter(torch.tensor(float(k_x)))
        self.k_q = nn.Parameter(torch.tensor(float(k_q)))

    def level_loss(self, q: Tensor, t: Tensor, q_gt: Tensor, t_gt: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        l_t = (t - t_gt).abs().mean()
        l_q = (q_gt - quat_normalize(q)).norm(dim=-1).mean()
        return l_t * torch.exp(-self.k_x) + self.k_x + l_q * torch.exp(-self.k_q) + self.k_q, l_t, l_q

    def forward(self, quats: list[Tensor], trans: list[Tensor], T_gt: Tensor) -> tuple[Tensor, dict[str, float]]:
        q_gt, t_gt = qt_from_se3(T_gt.to(quats[0].dtype))  # q_gt with w ≥ 0
        total = quats[0].new_zeros(())
        parts: dict[str, float] = {}
        for level, (w, q, t) in enumerate(zip(self.level_weights, quats, trans)):
            if self.nearest_sign:  # q and −q are one rotation; compare with the sign nearer q_gt (not the paper's)
                q = torch.where((q * q_gt).sum(-1, keepdim=True) < 0, -q, q)
            loss, l_t, l_q = self.level_loss(q, t, q_gt, t_gt)
            total = total + w * loss
            parts[f"l{level}_t"] = float(l_t.detach())
            parts[f"l{level}_q"] = float(l_q.detach())
        parts["total"] = float(total.detach())
        return total, parts


__all__ = ["DVLOLoss"]
