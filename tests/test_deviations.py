"""Our deviations from the paper and the public code are config values: each test shows the other setting gives
the paper's (or the public code's) behaviour, and that the default is ours (README, "Deviations")."""

from __future__ import annotations

import pytest
import torch

from dvlo.checkpoint import load_checkpoint, shipped_checkpoint
from dvlo.geometry import se3_from_qt
from dvlo.model import DVLO
from dvlo.model.config import DVLOConfig
from dvlo.model.cost_volume import AttentiveCostVolume
from dvlo.model.global_fuser import build_global_fuser
from dvlo.model.image_pyramid import ImagePyramid
from dvlo.model.loss import DVLOLoss
from dvlo.model.pose_head import PoseHead
from dvlo.model.set_conv import PointLevel


@pytest.mark.parametrize("form, signed", [("bn_relu", False), ("conv", True)])
def test_image_block_second_conv(form, signed):
    """"bn_relu" (ours) ends every block in a ReLU; "conv" (the public code's BasicBlock) stops after the conv."""
    torch.manual_seed(0)
    pyramid = ImagePyramid((4, 8, 8, 8), second_form=form).eval()
    feats = pyramid(torch.randn(1, 3, 48, 96))
    assert all(bool((f < 0).any()) == signed for f in feats)
    keys = set(pyramid.state_dict())
    assert ("blocks.0.conv2.1.running_mean" in keys) == (form == "bn_relu")  # BN after conv2 only in ours
    assert ("blocks.0.conv2.bias" in keys) == (form == "conv")


def test_loss_quaternion_sign():
    """q and −q are one rotation: "nearest" (ours) gives them the same L_q, "as_predicted" (the paper's eq. 14)
    compares q itself, so −q_gt costs ‖2 q_gt‖ = 2."""
    q_gt, t = torch.tensor([[0.9, 0.1, -0.3, 0.2]]), torch.zeros(1, 3)
    q_gt = q_gt / q_gt.norm()
    T_gt = se3_from_qt(q_gt, t)
    for sign, want in (("nearest", 0.0), ("as_predicted", 2.0)):
        loss = DVLOLoss(quat_sign=sign)
        _, parts = loss([-q_gt] * 4, [t] * 4, T_gt)
        assert parts["l0_q"] == pytest.approx(want, abs=1e-5), sign


def test_pose_head_init():
    """"identity" (ours) starts at q = (1, 0, 0, 0), t ≈ 0 for any input; "default" is PyTorch's Linear init."""
    torch.manual_seed(0)
    x = torch.randn(5, 16)
    q_id, t_id = PoseHead(16, 32, 0.0, "identity").eval()(x)
    q_def, t_def = PoseHead(16, 32, 0.0, "default").eval()(x)
    assert q_id[:, 0].min() > 0.99 and q_def[:, 0].min() < 0.9  # |w| = cos(θ/2): within 16° of the identity or not
    assert t_id.abs().max() < t_def.abs().max() / 3


def _levels(scale: float):
    torch.manual_seed(0)
    valid = torch.ones(1, 4, 12, dtype=torch.bool)
    xyz = torch.randn(1, 3, 4, 12) * scale
    return PointLevel(xyz, valid, torch.randn(1, 6, 4, 12)), PointLevel(xyz + 0.1, valid, torch.randn(1, 6, 4, 12))


def test_cost_volume_knn_cap():
    """The public code's 100 m cap changes nothing for points within max_radius_xy (30 m), and a cap below every
    distance leaves the stage-1 cost volume without neighbours."""
    f1, f2 = _levels(10.0)
    nets = {cap: AttentiveCostVolume(6, 6, (3, 5), 4, (8, 8), (8, 8), knn_max_dist=cap).eval()
            for cap in (None, 100.0, 1e-3)}
    for net in nets.values():
        net.load_state_dict(nets[None].state_dict())
    out = {cap: net(f1, f2) for cap, net in nets.items()}
    assert torch.equal(out[None], out[100.0])
    assert not torch.allclose(out[None], out[1e-3])


def test_gated_image_conv():
    """The public code's extra 1×1 conv on F_L: C·C + C more parameters in the gated fuser, and only there."""
    def count(m):
        return sum(p.numel() for p in m.parameters())

    assert count(build_global_fuser("gated", 16, 8, True)) - count(build_global_fuser("gated", 16, 8)) == 8 * 8 + 8
    with pytest.raises(ValueError):
        build_global_fuser("adaptive", 16, 8, True)


# Config fields added after the first checkpoints were written (runs 1-19 and their resume states lack them).
LATER_FIELDS = ("image_block_second", "head_init", "loss_quat_sign", "gated_image_conv")


def test_paper_settings_build_and_checkpoints_without_the_later_fields_load(tmp_path):
    """Every deviation switched to the paper's side builds a network; the shipped checkpoint loads into the default
    (ours) config, and so does one saved before these fields existed (their defaults are what it trained with)."""
    cfg = DVLOConfig.small(image_block_second="conv", loss_quat_sign="as_predicted", head_init="default",
                           cv_knn_max_dist=100.0, global_fusion="gated", gated_image_conv=True)
    assert DVLO(cfg).config.cv_knn_max_dist == 100.0
    model, _ = load_checkpoint(shipped_checkpoint(), expected_config=DVLOConfig.small())
    assert model.config == DVLOConfig.small()
    payload = torch.load(shipped_checkpoint(), map_location="cpu", weights_only=False)
    payload["config"] = {k: v for k, v in payload["config"].items() if k not in LATER_FIELDS}
    torch.save(payload, tmp_path / "old.pt")
    model, _ = load_checkpoint(tmp_path / "old.pt", expected_config=DVLOConfig.small())
    assert model.config == DVLOConfig.small()
