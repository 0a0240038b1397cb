"""Dense motion loss: an auxiliary training loss, not the paper's (off by default: `TrainConfig.dense_aux_weight` 0).

Why it exists: the paper's loss (spec architecture.md §7) gives each pair seven numbers to fit per level, an L1 on t
and a distance on q, with a fixed exchange rate between them. The odometry metric does not weigh them that way: a
rotation error of θ moves a point r metres away by about θ·r, so t_rel grows with rotation error times distance.
This loss asks, at every level l, that the level's estimated transform T_l move each of the level's own points of
frame i to where the ground truth moves it:

    D_l = mean_b mean_{p valid in f1's level l} ‖T_l p − T_gt p‖₂,     total = Σ_l w_l · D_l,

with the pose loss's level weights w_l (0.2, 0.4, 0.8, 1.6) and added to it as `dense_aux_weight` × total.

Why this form and not a target on the cost volume's per-point embedding: it needs no new head or parameter (the
state dict, and so every checkpoint, stays the paper network's), it is exact geometry (no matching, no threshold),
and it measures what the metric measures. It is a lever-arm-weighted pose loss: the thousands of point targets of
a pair are functions of the same seven pose numbers, so it changes how the pose error is weighed (rotation by the
distance of the points the network actually sees, translation and rotation coupled), not how many independent
targets there are. The norm is not squared, so that one far point's error does not dominate (the gradient of each
point's term has unit length in the displacement, like an L1); its gradient at a zero displacement is 0. q and −q
give the same matrix, so no quaternion sign rule is needed.
"""

from __future__ import annotations

from torch import Tensor

from dvlo.geometry import se3_from_qt, transform_points
from dvlo.model.set_conv import PointLevel


def level_dense_loss(q: Tensor, t: Tensor, level: PointLevel, T_gt: Tensor) -> Tensor:
    """Mean over the batch of each pair's mean ‖T p − T_gt p‖ over its valid points of `level` (frame i, LiDAR
    frame), T = (q `[B, 4]`, t `[B, 3]`). Pairs without a valid point are left out; 0 if no pair has one."""
    B = q.shape[0]
    p = level.xyz.reshape(B, 3, -1).transpose(1, 2)  # [B, L, 3]
    valid = level.valid.reshape(B, -1).to(p.dtype)  # [B, L]
    moved = transform_points(se3_from_qt(q, t), p)  # [B, L, 3] where the estimate puts them
    truth = transform_points(T_gt.to(p.dtype), p)  # [B, L, 3] where the ground truth puts them
    dist = (moved - truth).norm(dim=-1) * valid  # [B, L]; invalid pixels (xyz 0 there) count nothing
    n = valid.sum(1)  # [B]
    has = n > 0
    if not bool(has.any()):
        return dist.sum() * 0.0
    return (dist.sum(1)[has] / n[has]).mean()


def dense_loss(quats: list[Tensor], trans: list[Tensor], f1: list[PointLevel], T_gt: Tensor,
               level_weights: tuple[float, ...]) -> tuple[Tensor, dict[str, float]]:
    """Σ_l w_l · D_l over the levels l0..l3 (`quats`, `trans`, `f1` and `level_weights` finest first) -> the total
    and each level's mean distance in metres (`dense_l0` ... `dense_l3`), for the log."""
    total = quats[0].new_zeros(())
    parts: dict[str, float] = {}
    for level, (w, q, t, points) in enumerate(zip(level_weights, quats, trans, f1)):
        d = level_dense_loss(q, t, points, T_gt)
        total = total + w * d
        parts[f"dense_l{level}"] = float(d.detach())
    return total, parts


__all__ = ["dense_loss", "level_dense_loss"]
