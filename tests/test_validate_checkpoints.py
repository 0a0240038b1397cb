"""scripts/validate_checkpoints.py's frame-by-frame comparison of two estimates of the same drives."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import load_script


def _straight(n: int, step: float) -> np.ndarray:
    """n cam0 poses driving `step` m a frame along z."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 2, 3] = step * np.arange(n)
    return poses


def test_paired_rpe_by_hand():
    """Drive x (11 poses, 10 frame pairs): A exact, B 0.1 m a frame short. Drive y (31 poses): A 0.2 m a frame
    long, B exact. Per drive B − A is +0.1 and −0.2 m; pooled over the 40 frame pairs (10·0.1 − 30·0.2) / 40 =
    −0.125 m; its standard error from the two drives' frame-weighted spread: weights 1/4, 3/4, deviations +0.225,
    −0.075, so sqrt((0.0625·0.050625 + 0.5625·0.005625)·2) = 0.1125 m. No rotation error anywhere."""
    vc = load_script("validate_checkpoints")
    gt_x, gt_y = _straight(11, 1.0), _straight(31, 1.0)
    a = {"x": (gt_x, gt_x), "y": (gt_y, _straight(31, 1.2))}
    b = {"x": (gt_x, _straight(11, 0.9)), "y": (gt_y, gt_y)}
    cmp = vc.paired_rpe(a, b)
    assert cmp["drives"]["x"]["d_rpe_t"] == pytest.approx(0.1)
    assert cmp["drives"]["y"]["d_rpe_t"] == pytest.approx(-0.2)
    assert cmp["d_rpe_t"] == pytest.approx(-0.125)
    assert cmp["d_rpe_t_se"] == pytest.approx(0.1125)
    assert cmp["d_rpe_r"] == pytest.approx(0.0, abs=1e-9)
    assert (cmp["drives_b_better_t"], cmp["drives_total"]) == (1, 2)


def test_one_drive_takes_its_standard_error_from_blocks_of_frames():
    """One drive of 20 frame pairs: A exact, B's steps long by 0.1, 0.3, 0.1, 0.3 m in blocks of 5. Pooled B − A is
    0.2 m; the blocks' means 0.1, 0.3, 0.1, 0.3 have a standard deviation of sqrt(4 · 0.01 / 3), so the standard
    error is that over sqrt(4): 0.0577 m."""
    vc = load_script("validate_checkpoints")
    gt = _straight(21, 1.0)
    est = gt.copy()
    est[1:, 2, 3] = np.cumsum(1.0 + np.repeat([0.1, 0.3, 0.1, 0.3], 5))
    cmp = vc.paired_rpe({"x": (gt, gt)}, {"x": (gt, est)})
    assert cmp["d_rpe_t"] == pytest.approx(0.2)
    assert cmp["d_rpe_t_se"] == pytest.approx(np.sqrt(0.04 / 3) / 2)
    assert cmp["se_from"] == "5-frame blocks"
    assert cmp["d_rpe_r_se"] == pytest.approx(0.0, abs=1e-9)


def test_median_rpe_sees_past_one_lost_frame():
    """One drive of 20 frame pairs: A 0.05 m a frame long everywhere, B exact but for one frame that goes 2 m
    backwards (3 m off). B's mean is worse (+0.1 m), its median is 0: one lost frame sets the whole mean."""
    vc = load_script("validate_checkpoints")
    gt = _straight(21, 1.0)
    a = _straight(21, 1.05)
    b = gt.copy()
    b[10:, 2, 3] -= 3.0  # frame pair 9 -> 10 moves −2 m instead of +1
    cmp = vc.paired_rpe({"x": (gt, a)}, {"x": (gt, b)})
    assert cmp["d_rpe_t"] == pytest.approx(3.0 / 20 - 0.05)
    assert cmp["median_rpe_t_a"] == pytest.approx(0.05)
    assert cmp["median_rpe_t_b"] == pytest.approx(0.0, abs=1e-9)
    assert cmp["median_rpe_r_b"] == pytest.approx(0.0, abs=1e-9)
