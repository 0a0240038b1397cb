"""A tiny overfit: the network fits three fixed synthetic pairs with known relative poses (no simulator needed).

The total loss can be negative (the learnable k_x, k_q terms), so the check is on the pose errors it is made of:
Σ over levels of (L_t + L_q) must fall below half of its starting value.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_model_grad import synthetic_pair, tiny_config

from dvlo.geometry.numpy_se3 import rot_z, se3
from dvlo.model import DVLO
from dvlo.model.inputs import FrameBatch

STEPS = 50  # the pose error is at ~10 % of its start by then (measured)


pytestmark = pytest.mark.usefixtures("one_thread")


def cat_batches(batches: list[FrameBatch]) -> FrameBatch:
    # all synthetic scans have the same N here, so plain concatenation is a valid batch
    return FrameBatch(
        torch.cat([b.points for b in batches]), torch.cat([b.valid for b in batches]),
        torch.cat([b.image for b in batches]), torch.cat([b.image_hw for b in batches]),
        torch.cat([b.P2 for b in batches]), torch.cat([b.Tr for b in batches]),
    )


def pose_error(parts: dict[str, float]) -> float:
    return sum(parts[f"l{l}_t"] + parts[f"l{l}_q"] for l in range(4))


def test_overfits_three_pairs():
    torch.manual_seed(0)
    cfg = tiny_config(head_dropout=0.0)  # dropout off: we want to see the fit, not the regulariser
    motions = [
        se3(rot_z(0.04), np.array([1.2, 0.1, 0.0])),
        se3(rot_z(-0.03), np.array([0.4, -0.2, 0.05])),
        se3(rot_z(0.0), np.array([-0.8, 0.3, -0.05])),
    ]
    pairs = [synthetic_pair(cfg, T, seed=i) for i, T in enumerate(motions)]
    src = cat_batches([p[0] for p in pairs])
    tgt = cat_batches([p[1] for p in pairs])
    T_gt = torch.cat([p[2] for p in pairs])
    model = DVLO(cfg).train()
    opt = torch.optim.Adam(model.param_groups(0.0), lr=3e-3)
    errors = []
    for _ in range(STEPS):
        out = model(src, tgt)
        loss, parts = model.compute_loss(out, T_gt)
        assert torch.isfinite(loss)
        opt.zero_grad()
        loss.backward()
        opt.step()
        errors.append(pose_error(parts))
    start, end = np.mean(errors[:3]), np.mean(errors[-5:])
    assert end < 0.5 * start, (start, end, errors[::10])
