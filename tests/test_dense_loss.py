"""The auxiliary dense motion loss (`dvlo train --dense-aux-weight`, not the paper's; `dvlo.train.dense_loss`)."""

from __future__ import annotations

import csv
import json
import math

import pytest
import torch

from dvlo.geometry import se3_from_qt
from dvlo.model.set_conv import PointLevel
from dvlo.train.config import TrainConfig
from dvlo.train.dense_loss import dense_loss, level_dense_loss
from test_train import _train, raw_root  # noqa: F401 (raw_root is a fixture)

IDENTITY_Q, ZERO_T = torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.zeros(3)
YAW_90 = torch.tensor([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])  # 90° about z


def _level(points: list[list[float]], valid: list[bool]) -> PointLevel:
    """One frame's points `[N, 3]` as a 1×N level grid (features unused)."""
    xyz = torch.tensor(points, dtype=torch.float32).T.reshape(1, 3, 1, -1)  # [1, 3, 1, N]
    return PointLevel(xyz, torch.tensor(valid).reshape(1, 1, -1), torch.zeros(1, 1, 1, len(points)))


def _batch(*levels: PointLevel) -> PointLevel:
    return PointLevel(*(torch.cat([getattr(l, k) for l in levels]) for k in ("xyz", "valid", "feat")))


def test_hand_computed_values_and_invalid_points_count_nothing():
    """Pair 1: identity estimate, T_gt a 90° yaw: a point r from the z axis is moved 2·r·sin(45°) = r·√2 off, so
    (1, 0, 0) and (0, 2, 0) give √2 and 2√2, mean 1.5·√2; the invalid point 10 m out would add 10·√2 if it counted.
    Pair 2: estimate 1 m up, T_gt the identity: 1 m for every point. The batch mean is (1.5·√2 + 1) / 2, and the
    four levels weighted (0.2, 0.4, 0.8, 1.6) give 3 times that."""
    pair1 = _level([[1, 0, 0], [0, 2, 0], [10, 0, 0]], [True, True, False])
    pair2 = _level([[3, 4, 0], [0, 0, 5], [7, 7, 7]], [True, True, True])
    level = _batch(pair1, pair2)
    q = torch.stack((IDENTITY_Q, IDENTITY_Q))
    t = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T_gt = torch.stack((se3_from_qt(YAW_90, ZERO_T), torch.eye(4)))
    want = (1.5 * math.sqrt(2) + 1) / 2
    assert level_dense_loss(q, t, level, T_gt).item() == pytest.approx(want, rel=1e-6)
    total, parts = dense_loss([q] * 4, [t] * 4, [level] * 4, T_gt, (0.2, 0.4, 0.8, 1.6))
    assert total.item() == pytest.approx(3.0 * want, rel=1e-6)
    assert parts["dense_l3"] == pytest.approx(want, rel=1e-6)
    # Where an invalid point lies (the grid holds 0 there, or anything) changes nothing.
    moved = _batch(pair1, pair2)
    moved.xyz[0, :, 0, 2] = torch.tensor([-50.0, 20.0, 3.0])
    assert level_dense_loss(q, t, moved, T_gt).item() == level_dense_loss(q, t, level, T_gt).item()
    # The right estimate costs nothing, and q and −q are one rotation.
    q_gt = torch.stack((YAW_90, IDENTITY_Q))
    assert level_dense_loss(q_gt, torch.zeros(2, 3), level, T_gt).item() == pytest.approx(0.0, abs=1e-6)
    assert level_dense_loss(-q, t, level, T_gt).item() == pytest.approx(want, rel=1e-6)


def test_pairs_without_points_are_left_out_and_an_empty_batch_gives_zero():
    full = _level([[3, 4, 0]], [True])
    empty = _level([[3, 4, 0]], [False])
    q, t = IDENTITY_Q[None].repeat(2, 1), torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 9.0]])
    T_gt = torch.eye(4).repeat(2, 1, 1)
    assert level_dense_loss(q, t, _batch(full, empty), T_gt).item() == pytest.approx(2.0)  # pair 2 has no point
    t.requires_grad_()
    zero = level_dense_loss(q, t, _batch(empty, empty), T_gt)
    zero.backward()
    assert zero.item() == 0.0 and torch.equal(t.grad, torch.zeros(2, 3))


def test_gradient_reaches_every_levels_pose_and_pulls_it_towards_the_truth():
    torch.manual_seed(0)
    B, H, W = 2, 4, 16
    xyz = torch.randn(B, 3, H, W) * 10
    valid = torch.rand(B, H, W) > 0.3
    level = PointLevel(xyz, valid, torch.zeros(B, 1, H, W))
    T_gt = se3_from_qt(torch.tensor([[0.999, 0.01, -0.02, 0.03]] * B), torch.tensor([[1.2, -0.1, 0.05]] * B))
    quats = [IDENTITY_Q.repeat(B, 1).requires_grad_() for _ in range(4)]
    trans = [torch.zeros(B, 3, requires_grad=True) for _ in range(4)]
    total, _ = dense_loss(quats, trans, [level] * 4, T_gt, (0.2, 0.4, 0.8, 1.6))
    total.backward()
    for x in quats + trans:
        assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    # Each level's gradient scales with its weight, and a step against it lowers the loss.
    assert (trans[3].grad / trans[0].grad).flatten() == pytest.approx([8.0] * 6, rel=1e-5)
    with torch.no_grad():
        before = level_dense_loss(quats[0], trans[0], level, T_gt)
        after = level_dense_loss(quats[0] - 1e-3 * quats[0].grad, trans[0] - 0.1 * trans[0].grad, level, T_gt)
    assert after < before


def test_an_old_train_config_without_the_field_loads_with_the_papers_loss():
    cfg = TrainConfig(data="x").model_dump(mode="json")
    assert cfg.pop("dense_aux_weight") == 0.0
    assert TrainConfig.model_validate(cfg).dense_aux_weight == 0.0
    with pytest.raises(ValueError):
        TrainConfig(data="x", dense_aux_weight=-1.0)


def _rows(run_dir):
    """The training rows of a run's log, without the throughput (which is timing, not training)."""
    with open(run_dir / "log.csv") as f:
        return [{k: v for k, v in r.items() if k != "pairs_per_s"} for r in csv.DictReader(f) if r["loss"]]


def test_training_weight_zero_is_the_papers_loss_and_a_weight_enters_the_gradient(
        raw_root, tmp_path, run_cli, one_thread):  # noqa: F811
    from dvlo.checkpoint import load_checkpoint, read_checkpoint
    from dvlo.model.config import DVLOConfig

    _train(run_cli, raw_root, tmp_path / "paper", "--max-steps", "2")
    _train(run_cli, raw_root, tmp_path / "zero", "--max-steps", "2", "--dense-aux-weight", "0")
    _train(run_cli, raw_root, tmp_path / "dense", "--max-steps", "2", "--dense-aux-weight", "1")
    paper, zero, dense = (_rows(tmp_path / r) for r in ("paper", "zero", "dense"))
    # Weight 0: the same log (no dense columns) and the same weights, bit for bit.
    assert paper == zero and "dense" not in paper[0]
    a, b = (read_checkpoint(tmp_path / r / "last.pt")["state_dict"] for r in ("paper", "zero"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Weight 1: step 1 has the same forward (the logged loss is the paper's), its gradient differs, so step 2 does.
    assert float(dense[0]["loss"]) == float(paper[0]["loss"])
    assert float(dense[1]["loss"]) != float(paper[1]["loss"])
    assert all(float(r["dense"]) > 0 and float(r["dense_l0"]) > 0 for r in dense)
    # Recorded in config.json and in the checkpoints; the network's config is the paper's, so the weights load
    # (and `--init` a run) as the small preset.
    assert json.loads((tmp_path / "dense" / "config.json").read_text())["train"]["dense_aux_weight"] == 1.0
    _, extra = load_checkpoint(tmp_path / "dense" / "last.pt", expected_config=DVLOConfig.small())
    assert extra["dense_aux_weight"] == 1.0
    # A run folder written before the field existed resumes with the paper's loss.
    saved = tmp_path / "paper" / "config.json"
    old = json.loads(saved.read_text())
    del old["train"]["dense_aux_weight"]
    saved.write_text(json.dumps(old))
    _train(run_cli, raw_root, tmp_path / "paper", "--resume", "--max-steps", "3")
    assert [int(r["step"]) for r in _rows(tmp_path / "paper")] == [1, 2, 3] and "dense" not in _rows(saved.parent)[0]
