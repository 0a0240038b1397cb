"""The 3D scene-flow branch, PointPWC-like (spec scene-flow.md, 3D branch).

- First layer: MLP 3 -> 16 -> 16 on all N points.
- Levels: the prefixes of one FPS order of pc (N/2 .. N/32 points: 4096 .. 256 for 8192), so every level's points
  are a subset of the finer level's. The FPS order is computed in the data pipeline (`dvlo.flow.ops.fps_order`).
- Encoder level: an MLP on the finer level's features, then PointConv (k = 16) onto this level's points.
- Decoder level: warp pc2 backwards by the interpolated flow (kNN-3 inverse-distance weights), point cost volume
  (k = 16), an estimator giving the residual flow.

All coordinates are in the network's 3D space (the parallel-projection space by default, or metres).
Layouts: points [B, N, 3], features [B, C, N], neighbours [B, C, N, K].
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dvlo.flow.config import FlowNetConfig
from dvlo.flow.ops import gather, gather_points, idw_interpolate, knn

LEAKY = 0.1


def mlp1d(channels: tuple[int, ...], act_last: bool = True) -> nn.Sequential:
    """Shared per-point MLP: 1×1 Conv1d + LeakyReLU per layer, on [B, C, N]."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(channels[:-1], channels[1:])):
        layers.append(nn.Conv1d(a, b, 1))
        if act_last or i < len(channels) - 2:
            layers.append(nn.LeakyReLU(LEAKY))
    return nn.Sequential(*layers)


class WeightNet(nn.Module):
    """PointConv's weight net: relative xyz [B, 3, M, K] -> weights [B, W, M, K] (PointPWC: 3 -> 8 -> 8 -> W)."""

    def __init__(self, c_out: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, 8, 1), nn.ReLU(), nn.Conv2d(8, 8, 1), nn.ReLU(), nn.Conv2d(8, c_out, 1))

    def forward(self, rel: Tensor) -> Tensor:
        return self.net(rel)


class PointConv(nn.Module):
    """PointConv (Wu et al.): features of the k nearest source points, weighted by a net of their offsets.

    out_m = Linear( Σ_k [f_k, Δ_k] ⊗ W(Δ_k) ), the sum over the K neighbours of each centre m.
    """

    def __init__(self, c_in: int, c_out: int, k: int, c_weight: int) -> None:
        super().__init__()
        self.k = k
        self.weightnet = WeightNet(c_weight)
        self.linear = nn.Linear((c_in + 3) * c_weight, c_out)
        self.act = nn.LeakyReLU(LEAKY)

    def forward(self, centres: Tensor, points: Tensor, feats: Tensor, idx: Tensor | None = None) -> Tensor:
        """centres [B, M, 3], points [B, N, 3], feats [B, C, N] -> [B, C_out, M]."""
        if idx is None:
            idx = knn(centres, points, self.k).to(centres.device)  # [B, M, K]
        rel = (gather(points, idx) - centres[:, :, None]).permute(0, 3, 1, 2)  # [B, 3, M, K]
        nb = torch.cat((gather_points(feats, idx), rel), dim=1)  # [B, C+3, M, K]
        w = self.weightnet(rel)  # [B, W, M, K]
        out = torch.einsum("bcmk,bwmk->bmcw", nb, w).flatten(2)  # [B, M, (C+3)·W]
        return self.act(self.linear(out)).transpose(1, 2)  # [B, C_out, M]


class CostVolume3D(nn.Module):
    """PointPWC's point cost volume (k = 16), patch-to-patch in two stages.

    1. point-to-patch: each pc1 point's k nearest warped-pc2 points, h = MLP([f1, f2_k, Δ]), summed with weights
       from a weight net of Δ (averaged over k);
    2. patch-to-point: the same weighted mean of stage-1 costs over the pc1 point's own k neighbours.
    """

    def __init__(self, c_feat: int, c_out: int, k: int) -> None:
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(nn.Conv2d(2 * c_feat + 3, c_out, 1), nn.LeakyReLU(LEAKY),
                                 nn.Conv2d(c_out, c_out, 1), nn.LeakyReLU(LEAKY))
        self.weight1 = WeightNet(c_out)
        self.weight2 = WeightNet(c_out)

    def forward(self, p1: Tensor, f1: Tensor, p2: Tensor, f2: Tensor, self_idx: Tensor) -> Tensor:
        """p1 [B, N, 3], f1 [B, C, N], p2 (warped) [B, M, 3], f2 [B, C, M], self_idx [B, N, K] -> [B, C_out, N]."""
        idx = knn(p1, p2, self.k).to(p1.device)  # [B, N, K]
        rel = (gather(p2, idx) - p1[:, :, None]).permute(0, 3, 1, 2)  # [B, 3, N, K]
        f1k = f1[..., None].expand(-1, -1, -1, idx.shape[2])  # [B, C, N, K]
        h = self.mlp(torch.cat((f1k, gather_points(f2, idx), rel), dim=1))  # [B, C_out, N, K]
        cost = (self.weight1(rel) * h).mean(-1)  # [B, C_out, N]
        rel_self = (gather(p1, self_idx) - p1[:, :, None]).permute(0, 3, 1, 2)  # [B, 3, N, K]
        return (self.weight2(rel_self) * gather_points(cost, self_idx)).mean(-1)  # [B, C_out, N]


class Encoder3DLevel(nn.Module):
    """MLP on the finer level's features, then PointConv (k = 16) onto this level's FPS prefix."""

    def __init__(self, c_in: int, c_out: int, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.mlp = mlp1d((c_in, c_out))
        self.conv = PointConv(c_out, c_out, cfg.k_pointconv, cfg.weightnet_channels)

    def forward(self, centres: Tensor, points: Tensor, feats: Tensor) -> Tensor:
        return self.conv(centres, points, self.mlp(feats))  # [B, C_out, M]


class Decoder3DLevel(nn.Module):
    """Warp, cost volume, estimator; split like the 2D level so fusion can act between the steps."""

    def __init__(self, c_feat: int, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.k_interp = cfg.k_interp
        c_est = cfg.est3d_channels[-1]
        self.cost = CostVolume3D(c_feat, cfg.cost3d_channels, cfg.k_cost)
        self.mlp = mlp1d((c_feat + cfg.cost3d_channels + 3 + c_est, *cfg.est3d_channels))
        self.conv = PointConv(c_est, c_est, cfg.k_pointconv, cfg.weightnet_channels)
        self.head = nn.Conv1d(c_est, 3, 1)

    def warp(self, p1: Tensor, p2: Tensor, up_flow: Tensor) -> Tensor:
        """Backward warp of pc2: each pc2 point moves back by the flow of its 3 nearest moved pc1 points (IDW)."""
        moved = p1 + up_flow.transpose(1, 2)  # [B, N, 3]
        back = idw_interpolate(p2, moved, up_flow, self.k_interp)  # [B, 3, M]
        return p2 - back.transpose(1, 2)  # [B, M, 3]

    def correlate(self, p1: Tensor, f1: Tensor, p2: Tensor, f2: Tensor, up_flow: Tensor, self_idx: Tensor) -> Tensor:
        """Steps 1-2: -> cost volume [B, C_cost, N]."""
        return self.cost(p1, f1, self.warp(p1, p2, up_flow), f2, self_idx)

    def estimate(self, p1: Tensor, f1: Tensor, cost: Tensor, up_flow: Tensor, up_feat: Tensor,
                 self_idx: Tensor) -> Tensor:
        """Step 3's body: the estimator feature [B, C_est, N]."""
        x = self.mlp(torch.cat((f1, cost, up_flow, up_feat), dim=1))  # [B, C_est, N]
        return self.conv(p1, p1, x, self_idx)

    def finish(self, feat: Tensor, up_flow: Tensor) -> Tensor:
        return up_flow + self.head(feat)  # [B, 3, N]


class Branch3D(nn.Module):
    def __init__(self, cfg: FlowNetConfig) -> None:
        super().__init__()
        self.first = mlp1d((3, *cfg.mlp3d_first))
        ins = (cfg.mlp3d_first[-1], *cfg.enc3d_channels[:-1])
        self.encoder = nn.ModuleList(Encoder3DLevel(a, b, cfg) for a, b in zip(ins, cfg.enc3d_channels))
        self.levels = nn.ModuleList(Decoder3DLevel(c, cfg) for c in cfg.enc3d_channels)  # finest first
        self.k_interp = cfg.k_interp

    def upsample(self, fine: Tensor, coarse: Tensor, flow: Tensor, feat: Tensor) -> tuple[Tensor, Tensor]:
        """Coarser level's flow and estimator feature at this level's points (kNN-3 IDW): [B, 3, N], [B, C, N]."""
        both = idw_interpolate(fine, coarse, torch.cat((flow, feat), dim=1), self.k_interp)
        return both[:, :3], both[:, 3:]
