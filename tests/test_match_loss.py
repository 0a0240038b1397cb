"""The auxiliary feature correspondence loss (`dvlo train --match-weight`, not the paper's)."""

from __future__ import annotations

import csv

import torch

from dvlo.geometry import CylindricalGrid
from dvlo.model.warping import reproject
from dvlo.train.config import MatchLossConfig
from dvlo.train.match_loss import level_match_loss, match_loss
from test_train import _train, raw_root  # noqa: F401 (raw_root is a fixture)

GRID = CylindricalGrid(8, 64)


def _level(xyz: torch.Tensor, feat: torch.Tensor):
    """Points `[3, N]` with features `[C, N]` projected onto GRID, as a pyramid level."""
    n = xyz.shape[1]
    return reproject(xyz.view(1, 3, 1, n), torch.ones(1, 1, n, dtype=torch.bool), feat.view(1, -1, 1, n), GRID)


def _scene(n: int = 400, channels: int = 64):
    g = torch.Generator().manual_seed(0)
    az = torch.rand(n, generator=g) * 6.28
    xyz = torch.stack((10 * torch.cos(az), 10 * torch.sin(az), torch.rand(n, generator=g) * 2 - 3))  # [3, N]
    return xyz, torch.randn(channels, n, generator=g)


def test_distinct_features_find_their_own_point_and_a_wrong_pose_does_not():
    xyz, feat = _scene()
    f = _level(xyz, feat)
    cfg = MatchLossConfig(weight=1.0, temperature=0.02)
    right = level_match_loss(f, f, torch.eye(4)[None], GRID, cfg)
    T = torch.eye(4)
    T[1, 3] = 3.0  # 3 m sideways: the nearest candidate of each moved point is another point
    wrong = level_match_loss(f, f, T[None], GRID, cfg.model_copy(update={"max_dist": 10.0}))
    assert right is not None and wrong is not None
    assert right.item() < 0.05, right  # random 64-d features: only the point itself has cosine 1
    assert wrong.item() > 1.0, wrong


def test_gradient_reaches_both_frames_features_and_empty_frames_give_zero():
    xyz, feat = _scene()
    feat1, feat2 = feat.clone().requires_grad_(), feat.clone().requires_grad_()
    f1 = _level(xyz, feat1)
    f2 = _level(xyz + torch.tensor([[0.3], [0.0], [0.0]]), feat2)  # frame i−1 sees the points 0.3 m further on
    T = torch.eye(4)
    T[0, 3] = 0.3
    match_loss([f1], [f2], T[None], [GRID], MatchLossConfig(weight=1.0, levels=(0,))).backward()
    for g in (feat1.grad, feat2.grad):
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0
    empty = _level(xyz, feat)
    empty.valid[:] = False
    zero = match_loss([empty], [empty], torch.eye(4)[None], [GRID], MatchLossConfig(weight=1.0, levels=(0,)))
    assert zero.item() == 0.0


def test_training_with_the_match_loss_logs_it(raw_root, tmp_path, run_cli, one_thread):  # noqa: F811
    _train(run_cli, raw_root, tmp_path / "m", "--match-weight", "0.1", "--max-steps", "2")
    with open(tmp_path / "m" / "log.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["loss"]]
    assert len(rows) == 2 and all(float(r["match"]) > 0 for r in rows)
