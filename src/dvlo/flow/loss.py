"""Multi-scale scene-flow loss (spec scene-flow.md, Loss): Σ_l w_l · mean ‖pred − gt‖₂, w = [8, 4, 2, 1, 0.5]
from the finest level to the coarsest, on both branches.

- 2D: every level's flow is given at the original image size (`SceneFlowNet.to_full_image`), and the mean runs over
  the valid pixels at full resolution (the sample's mask and ‖gt‖ < 250 px, as the metric).
- 3D: in metres. The full-N output is compared with every point's ground truth; a coarser level with the ground
  truth of its FPS-prefix points.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.network import FlowInputs, FlowOutput
from dvlo.flow.ops import gather
from dvlo.flow.sample import FLOW_MAX_NORM


def loss_2d(out: FlowOutput, x: FlowInputs, weights: tuple[float, ...]) -> tuple[Tensor, list[Tensor]]:
    gt = x.flow2d  # [B, 2, H0, W0]
    mask = x.flow2d_valid & (gt.norm(dim=1) < FLOW_MAX_NORM)  # [B, H0, W0]
    count = mask.sum().clamp_min(1)
    terms = [((pred - gt).norm(dim=1) * mask).sum() / count for pred in out.flow2d]  # EPE over valid pixels
    return sum(w * t for w, t in zip(weights, terms)), terms


def loss_3d(out: FlowOutput, x: FlowInputs, weights: tuple[float, ...]) -> tuple[Tensor, list[Tensor]]:
    terms = []
    for pred, idx in zip(out.flow3d, out.index3d):
        gt = x.flow3d if idx is None else gather(x.flow3d, idx)  # [B, N_l, 3]
        terms.append((pred - gt).norm(dim=-1).mean())
    return sum(w * t for w, t in zip(weights, terms)), terms


def flow_loss(out: FlowOutput, x: FlowInputs, cfg: FlowNetConfig) -> tuple[Tensor, dict[str, float]]:
    """Total loss and its parts (for logging): loss, loss2d, loss3d, epe2d_l0.., epe3d_l0.."""
    l2, t2 = loss_2d(out, x, cfg.loss_weights)
    l3, t3 = loss_3d(out, x, cfg.loss_weights)
    total = cfg.loss_weight_2d * l2 + cfg.loss_weight_3d * l3
    parts = {"loss": float(total.detach()), "loss2d": float(l2.detach()), "loss3d": float(l3.detach())}
    parts.update({f"epe2d_l{i}": float(t.detach()) for i, t in enumerate(t2)})
    parts.update({f"epe3d_l{i}": float(t.detach()) for i, t in enumerate(t3)})
    return total, parts


def finite_or_raise(loss: Tensor) -> Tensor:
    if not torch.isfinite(loss):
        raise FloatingPointError("scene-flow loss is not finite")
    return loss
