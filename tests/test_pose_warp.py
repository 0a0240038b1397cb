"""Pose composition (§6.6), warping and re-projection (§6 steps 1-2), and the loss (§7) against known transforms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from conftest import RAW_DATE, RAW_DRIVE

from dvlo.geometry import matrix_to_quat, quat_conj, quat_mul, se3_from_qt
from dvlo.geometry.numpy_se3 import rot_z
from dvlo.model import DVLOConfig, batch_frames
from dvlo.model.inputs import range_image_inputs
from dvlo.model.loss import DVLOLoss
from dvlo.model.set_conv import PointLevel
from dvlo.model.warping import compose_refinement, reproject, warp_level, warp_points


def random_pose(B, g):
    q = torch.randn(B, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return q, torch.randn(B, 3, generator=g, dtype=torch.float64)


def test_compose_formula_is_matrix_product():
    g = torch.Generator().manual_seed(0)
    dq, dt = random_pose(5, g)
    q, t = random_pose(5, g)
    q2, t2 = compose_refinement(dq, dt, q, t)
    # the paper's formula written out: q^l = Δq q^{l+1}; [0, t^l] = Δq [0, t^{l+1}] Δq⁻¹ + [0, Δt]
    t_pure = torch.cat((torch.zeros(5, 1, dtype=t.dtype), t), -1)
    sandwich = quat_mul(quat_mul(dq, t_pure), quat_conj(dq))
    assert torch.allclose(q2, quat_mul(dq, q))
    assert torch.allclose(sandwich[:, 0], torch.zeros(5, dtype=t.dtype), atol=1e-12)
    assert torch.allclose(t2, sandwich[:, 1:] + dt)
    assert torch.allclose(se3_from_qt(q2, t2), se3_from_qt(dq, dt) @ se3_from_qt(q, t), atol=1e-12)


def test_warp_points_matches_matrix_and_keeps_empty_pixels_empty():
    g = torch.Generator().manual_seed(1)
    q, t = random_pose(2, g)
    xyz = torch.randn(2, 3, 4, 6, generator=g, dtype=torch.float64)
    valid = torch.rand(2, 4, 6, generator=g) < 0.5
    xyz = xyz * valid[:, None]
    out = warp_points(xyz, valid, q, t)
    T = se3_from_qt(q, t)
    ref = torch.einsum("bij,bjhw->bihw", T[:, :3, :3], xyz) + T[:, :3, 3, None, None]
    assert torch.allclose(out[valid[:, None].expand_as(out)], ref[valid[:, None].expand_as(ref)])
    assert (out[~valid[:, None].expand_as(out)] == 0).all()  # not t: masked by the valid mask


@pytest.fixture(scope="module")
def real_scan(real_data):
    from dvlo.data.kitti_raw import KittiRawDrive

    drive = KittiRawDrive(RAW_DATE, RAW_DRIVE)
    return drive.scan(0), drive.calib


@pytest.mark.parametrize("preset", ["paper", "small"])
def test_identity_warp_reproduces_every_level_grid(real_scan, preset):
    scan, calib = real_scan
    cfg = DVLOConfig.paper() if preset == "paper" else DVLOConfig.small()
    grid = range_image_inputs(batch_frames([scan], None, calib, cfg), cfg)
    q = torch.tensor([[1.0, 0, 0, 0]])
    t = torch.zeros(1, 3)
    for (sh, sw), hw in zip(cfg.level_strides, cfg.level_hw):
        xyz, valid = grid.xyz[:, :, ::sh, ::sw], grid.valid[:, ::sh, ::sw]
        assert tuple(xyz.shape[-2:]) == hw
        feat = torch.randn(1, 5, *hw) * valid[:, None]
        out = warp_level(PointLevel(xyz, valid, feat), q, t, cfg.grid.scaled(*hw))
        assert valid.float().mean() > 0.25  # many pixels hold a point (30 m filter empties some)
        assert torch.equal(out.valid, valid), (hw, (out.valid != valid).sum())
        assert torch.allclose(out.xyz, xyz, atol=1e-5)
        assert torch.allclose(out.feat, feat)  # features travel with their points


@pytest.mark.parametrize("k", [1, 7, -30])
def test_known_yaw_shifts_columns(k):
    cfg = DVLOConfig.paper()
    H, W = cfg.level_hw[1]  # 8×113: a level whose width does not divide 1800
    grid = cfg.grid.scaled(H, W)
    # one point at the centre of every pixel, 10 m away (invert u = floor((π − atan2)/Δu), fixed row formula)
    du = 2 * math.pi / W
    dv = math.radians(grid.fov_up_deg - grid.fov_down_deg) / (H - 1)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    az = math.pi - (u + 0.5) * du
    el = math.radians(grid.fov_down_deg) + (H - 1 - v + 0.5) * dv
    xyz = 10.0 * torch.stack((el.cos() * az.cos(), el.cos() * az.sin(), el.sin()))[None].double()  # [1, 3, H, W]
    valid = torch.ones(1, H, W, dtype=torch.bool)
    feat = torch.arange(H * W, dtype=torch.float64).view(1, 1, H, W)
    level = PointLevel(xyz, valid, feat)
    same = reproject(xyz, valid, feat, grid)
    assert torch.equal(same.feat, feat)  # sanity: the construction puts each point in its own pixel
    yaw = k * du  # rotating by +yaw raises atan2 by yaw, so the column drops by k
    q = matrix_to_quat(torch.from_numpy(rot_z(yaw))[None])
    out = warp_level(level, q, torch.zeros(1, 3, dtype=torch.float64), grid)
    assert out.valid.all()
    assert torch.equal(out.feat, torch.roll(feat, shifts=-k, dims=-1))


def test_loss_hand_computed():
    loss = DVLOLoss()  # k_x = 0, k_q = −2.5, weights 0.2/0.4/0.8/1.6 for l0..l3
    T = torch.from_numpy(np.eye(4))[None].float()
    T[0, :3, 3] = torch.tensor([1.0, 0.0, 0.0])
    q_gt = torch.tensor([[1.0, 0, 0, 0]])
    # perfect at every level: L = Σ w (0 + k_x + 0 + k_q) = 3.0 · (−2.5)
    total, _ = loss([q_gt] * 4, [T[:, :3, 3]] * 4, T)
    assert total.item() == pytest.approx(3.0 * -2.5)
    # t off by (0.3, 0, 0) at l0 only: L_t = 0.1 (mean over 3 axes), weighted 0.2 · exp(0)
    t_bad = T[:, :3, 3] + torch.tensor([0.3, 0.0, 0.0])
    total2, parts = loss([q_gt] * 4, [t_bad] + [T[:, :3, 3]] * 3, T)
    assert parts["l0_t"] == pytest.approx(0.1)
    assert total2.item() == pytest.approx(3.0 * -2.5 + 0.2 * 0.1)
    # a sign-flipped quaternion is the same rotation: no rotation loss
    total3, parts3 = loss([-q_gt] * 4, [T[:, :3, 3]] * 4, T)
    assert parts3["l0_q"] == pytest.approx(0.0)
