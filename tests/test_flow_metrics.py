"""Scene-flow metrics on hand-made predictions, and `dvlo flow evaluate` end to end on tiny written splits."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import assert_clean_error
from test_flow_data import write_sim_root, write_things_split

from dvlo.flow.evaluate import ZeroFlowPredictor, evaluate_flow
from dvlo.flow.metrics import COUNT_KEYS, METRIC_KEYS, FlowMetrics, sample_metrics
from dvlo.flow.sample import FlowPrediction, FlowSample
from dvlo.flow.sim import SimFlowDataset
from dvlo.flow.things import FlyingThings3DSubset


def _pair_a():
    """2x2 image, gt flow 0; errors 0.5 px, 3 px, invalid (mask), exactly 1 px. 4 points, errors 0.01, 0.04 (occluded),
    exactly 0.05, 0.2 m."""
    gt2d = np.zeros((2, 2, 2))
    pred2d = np.array([[[0.5, 0.0], [0.0, 3.0]], [[9.0, 9.0], [0.6, 0.8]]])  # last one: norm exactly 1.0
    valid = np.array([[True, True], [False, True]])
    gt3d = np.zeros((4, 3))
    pred3d = np.array([[0.01, 0, 0], [0, 0.04, 0], [0, 0, 0.05], [0.2, 0, 0]])
    occ = np.array([False, True, False, False])
    return pred2d, gt2d, valid, pred3d, gt3d, occ


def _pair_b():
    """1x1 image predicted exactly; 1 point predicted exactly (gt non-zero, so zero error is not trivial)."""
    gt2d = np.array([[[2.0, -1.0]]])
    gt3d = np.array([[0.3, 0.1, -0.2]])
    return gt2d.copy(), gt2d, np.ones((1, 1), bool), gt3d.copy(), gt3d, np.zeros(1, bool)


def test_metrics_on_hand_made_predictions():
    m = FlowMetrics()
    m.update(*_pair_a())
    r = m.result()
    assert r["epe2d"] == pytest.approx((0.5 + 3.0 + 1.0) / 3)
    assert r["acc1px"] == pytest.approx(1 / 3)  # EPE exactly 1 px does not count: "< 1 px"
    assert r["epe3d"] == pytest.approx((0.01 + 0.04 + 0.05 + 0.2) / 4)  # occluded point included
    assert r["epe3d_noc"] == pytest.approx((0.01 + 0.05 + 0.2) / 3)
    assert r["acc05"] == pytest.approx(2 / 4)  # 0.05 m exactly does not count: "< 0.05 m"
    assert (r["n_pairs"], r["n_pixels"], r["n_points"], r["n_points_noc"]) == (1, 3, 4, 3)


def test_pooled_over_the_split_not_mean_of_means():
    m = FlowMetrics()
    m.update(*_pair_a())
    m.update(*_pair_b())
    r = m.result()
    assert r["epe2d"] == pytest.approx(4.5 / 4)  # pooled: 4 valid pixels
    assert r["acc1px"] == pytest.approx(2 / 4)
    assert r["epe3d"] == pytest.approx(0.30 / 5)
    assert r["epe3d_noc"] == pytest.approx(0.26 / 4)
    assert r["acc05"] == pytest.approx(3 / 5)
    # The per-pair means give other numbers, and are not what is returned.
    per = [_per_pair(p) for p in (_pair_a(), _pair_b())]
    mean_of_means = np.mean([p["epe2d"] for p in per])
    assert mean_of_means == pytest.approx(0.75) and mean_of_means != pytest.approx(r["epe2d"])
    assert np.mean([p["epe3d"] for p in per]) != pytest.approx(r["epe3d"])
    assert set(r) == set(METRIC_KEYS + COUNT_KEYS)


def _per_pair(arrays):
    pred2d, gt2d, valid, pred3d, gt3d, occ = arrays
    h, w = gt2d.shape[:2]
    s = FlowSample("x", np.zeros((h, w, 3), np.uint8), np.zeros((h, w, 3), np.uint8), gt3d, gt3d, gt3d, occ, gt2d,
                   valid, np.zeros((h, w), bool), np.eye(3))
    return sample_metrics(s, FlowPrediction(pred2d, pred3d))


def test_metric_applies_the_250px_mask_and_takes_batches_and_tensors():
    import torch

    pred2d, gt2d, valid, pred3d, gt3d, occ = _pair_a()
    gt_big = gt2d.copy()
    gt_big[0, 0] = (300.0, 0.0)  # a "valid" pixel with ||gt|| >= 250 px is still left out
    m = FlowMetrics()
    m.update(pred2d, gt_big, valid, pred3d, gt3d, occ)
    assert m.result()["n_pixels"] == 2
    # A batch of two identical pairs, as torch tensors, equals two single updates.
    single, batched = FlowMetrics(), FlowMetrics()
    for _ in range(2):
        single.update(*_pair_a())
    t = [torch.as_tensor(np.stack([a, a])) for a in _pair_a()]
    batched.update(*t)
    assert batched.result() == pytest.approx(single.result())
    assert batched.result()["n_pairs"] == 2
    with pytest.raises(ValueError, match="3D shapes"):
        FlowMetrics().update(pred2d, gt2d, valid, pred3d[:3], gt3d, occ)


def test_empty_metrics_are_none():
    r = FlowMetrics().result()
    assert all(r[k] is None for k in METRIC_KEYS) and r["n_pairs"] == 0


# ------------------------------------------------------------------------------------------- the CLI


def _expected_zero(dataset) -> dict:
    """The zero baseline's numbers, computed straight from the ground truth: pooled mean |gt| and shares."""
    n2 = s2 = a2 = n3 = s3 = a3 = nn = sn = 0.0
    for i in range(len(dataset)):
        s = dataset[i]
        g2 = np.linalg.norm(s.flow2d.astype(np.float64), axis=-1)[s.flow2d_valid]
        g3 = np.linalg.norm(s.flow3d.astype(np.float64), axis=-1)
        n2, s2, a2 = n2 + g2.size, s2 + g2.sum(), a2 + (g2 < 1).sum()
        n3, s3, a3 = n3 + g3.size, s3 + g3.sum(), a3 + (g3 < 0.05).sum()
        nn, sn = nn + (~s.occ3d).sum(), sn + g3[~s.occ3d].sum()
    return {"epe2d": s2 / n2, "acc1px": a2 / n2, "epe3d": s3 / n3, "epe3d_noc": sn / nn, "acc05": a3 / n3,
            "n_pairs": len(dataset), "n_pixels": n2, "n_points": n3, "n_points_noc": nn}


def test_zero_baseline_through_cli_on_things(run_cli, tmp_path):
    write_things_split(tmp_path / "ft3d", "val", n_frames=3)
    out = tmp_path / "run"
    r = run_cli("flow", "evaluate", "--data", tmp_path / "ft3d", "--format", "things", "--split", "val",
                "--baseline", "zero", "--out", out, "--no-progress")
    assert r.code == 0, r.err
    assert "EPE2D" in r.out and "ACC.05" in r.out
    got = json.loads((out / "metrics.json").read_text())
    assert list(got) == list(METRIC_KEYS + COUNT_KEYS)
    expected = _expected_zero(FlyingThings3DSubset(tmp_path / "ft3d", "val", mode="val"))
    assert got == pytest.approx(expected)
    assert got["n_pairs"] == 2 and got["n_points"] == 2 * 8192 and got["n_pixels"] == 45 + 48
    assert [p.name for p in out.iterdir()] == ["metrics.json"]  # no temp file left behind
    # And the library path gives the same numbers.
    lib = evaluate_flow(FlyingThings3DSubset(tmp_path / "ft3d", "val"), ZeroFlowPredictor(), progress=False)
    assert lib == pytest.approx(got)


def test_zero_baseline_through_cli_on_sim(run_cli, tmp_path):
    write_sim_root(tmp_path / "sim")
    out = tmp_path / "run"
    r = run_cli("flow", "evaluate", "--data", tmp_path / "sim", "--format", "sim", "--baseline", "zero",
                "--out", out, "--limit", "1")
    assert r.code == 0, r.err
    got = json.loads((out / "metrics.json").read_text())
    ds = SimFlowDataset(tmp_path / "sim")
    ds.pairs = ds.pairs[:1]
    assert got == pytest.approx(_expected_zero(ds))
    assert got["epe3d"] > 0.5  # the ego-motion: zero flow is not the truth for static points


def test_cli_bad_input_is_a_clean_error_and_writes_nothing(run_cli, tmp_path):
    out = tmp_path / "run"
    args = ("--baseline", "zero", "--out", out)
    r = run_cli("flow", "evaluate", "--data", tmp_path / "nothing", "--format", "things", *args)
    assert_clean_error(r, "nothing/val", "split folder not found")
    assert not out.exists()

    root = tmp_path / "ft3d"
    write_things_split(root, "val")
    bad = root / "val/disparity/left/0000001.pfm"
    bad.write_bytes(bad.read_bytes()[:-7])  # truncated: a corrupt PFM
    r = run_cli("flow", "evaluate", "--data", root, *args)
    assert_clean_error(r, "0000001.pfm", "PFM data is")
    assert not out.exists()

    r = run_cli("flow", "evaluate", "--data", root, "--checkpoint", tmp_path / "ck.pt", "--out", out)
    assert_clean_error(r, "ck.pt", "checkpoint not found")
    r = run_cli("flow", "evaluate", "--data", root, "--out", out)
    assert_clean_error(r, "--baseline zero")
    r = run_cli("flow", "evaluate", "--data", root, "--format", "sim", *args)
    assert_clean_error(r, "extras", "dvlo simulate --with-flow")
    write_sim_root(tmp_path / "sim")
    r = run_cli("flow", "evaluate", "--data", tmp_path / "sim", "--format", "sim", "--split", "val", *args)
    assert_clean_error(r, "sequence 'val' has no scene-flow extras")
    assert not out.exists()
