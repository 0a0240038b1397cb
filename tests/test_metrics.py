"""The KITTI segment metric, ATE and RPE on hand-computable cases and on real KITTI ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ODOM_POSES

from dvlo.errors import DvloInputError
from dvlo.geometry.numpy_se3 import rot_x, rot_y, rot_z, se3
from dvlo.metrics import ate_rmse, evaluate_sequence, evaluate_trajectories, kitti_segment_errors, rpe_stats
from dvlo.metrics.kitti import SEGMENT_LENGTHS, path_distances, segment_pairs
from dvlo.trajectory import read_kitti_poses

DEG_PER_100M = 180.0 / math.pi * 100.0


def straight(n: int, step: float, axis: int = 2) -> np.ndarray:
    """n poses moving `step` m a frame along `axis` (z = forward in camera 0), no rotation.  # [n, 4, 4]"""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, axis, 3] = step * np.arange(n)
    return T


def chain(first: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """W_0 = first, W_i = W_{i-1} rel_{i-1}.  # [n, 4, 4]"""
    out = [first]
    for T in rel:
        out.append(out[-1] @ T)
    return np.array(out)


@pytest.fixture(scope="module")
def gt00(real_data) -> np.ndarray:
    return read_kitti_poses(ODOM_POSES / "00.txt")[:1500]


# ---- KITTI segment metric --------------------------------------------------------------------------------------


def test_identical_real_trajectory_gives_zero(gt00):
    errors = kitti_segment_errors(gt00, gt00.copy())
    assert len(errors) > 500  # many segments of every length on 00's first 1500 frames
    assert set(errors[:, 1]) == set(SEGMENT_LENGTHS)
    m = evaluate_sequence(gt00, gt00.copy())
    assert m.segments == len(errors)
    assert 0.0 <= m.t_rel < 1e-6 and 0.0 <= m.r_rel < 1e-6
    assert m.ate_rmse < 1e-9 and m.ate_rmse_unaligned == 0.0
    assert m.rpe_trans_mean < 1e-9 and m.rpe_rot_mean < 1e-5


def test_segment_selection_hand_built():
    # 12 m a frame along x: d_i = 12 i, 360 m in all. First frames 0, 10, 20, 30; l is the first i with 12 i > d_f + L.
    gt = straight(31, 12.0, axis=0)
    est = gt.copy()
    est[:, :3, 3] *= 1.1  # 10 % too long: |t(Err)| = 0.1 (d_l - d_f), divided by the nominal L
    rows = kitti_segment_errors(gt, est)
    expected = [  # (f, L, l) -> t_err = 0.1 * 12 (l - f) / L
        (0, 100, 9), (0, 200, 17), (0, 300, 26),
        (10, 100, 19), (10, 200, 27),
        (20, 100, 29),
    ]  # fmt: skip
    assert rows[:, :2].tolist() == [[f, L] for f, L, _ in expected]
    np.testing.assert_allclose(rows[:, 2], [0.108, 0.102, 0.104, 0.108, 0.102, 0.108], rtol=1e-12)
    np.testing.assert_allclose(rows[:, 3], 0.0, atol=1e-12)
    f, L, l = segment_pairs(path_distances(gt))
    assert l.tolist() == [e[2] for e in expected]


def test_last_frame_is_first_with_strictly_greater_distance():
    # 10 m steps: d_10 = 100 exactly, which is not > 100, so the segment (0, 100) ends at frame 11, not 10.
    gt = straight(25, 10.0)
    est = gt.copy()
    est[:, :3, 3] *= 1.1
    rows = kitti_segment_errors(gt, est)
    assert rows[:, :2].tolist() == [[0, 100], [0, 200], [10, 100]]  # (20, 100) needs d > 300 m: none
    np.testing.assert_allclose(rows[:, 2], [0.1 * 110 / 100, 0.1 * 210 / 200, 0.1 * 110 / 100], rtol=1e-12)


def test_constant_scale_error_on_straight_path():
    v, s = 0.87, 1.02  # L / v is never near an integer, so l - f = floor(L / v) + 1 for every L
    gt = straight(1160, v)  # 1008.3 m
    est = gt.copy()
    est[:, :3, 3] *= s
    rows = kitti_segment_errors(gt, est)
    m = evaluate_sequence(gt, est)
    # Spec check: t_rel ~ 100 |s - 1|; the overshoot of the last frame past d_f + L makes it slightly larger.
    assert m.t_rel == pytest.approx(100 * abs(s - 1), rel=1e-2)
    expected = [(math.floor(L / v) + 1) * v * abs(s - 1) / L for L in rows[:, 1]]
    np.testing.assert_allclose(rows[:, 2], expected, rtol=1e-9)
    assert m.t_rel == pytest.approx(100 * np.mean(expected), rel=1e-10)
    assert m.r_rel < 1e-6


def test_constant_yaw_rate_error_by_hand():
    # GT: 1 m a frame straight ahead, 1001 frames (1 km). Estimate: the same step plus a yaw of w each frame.
    n, w = 1001, 1e-3
    gt = straight(n, 1.0)
    est = chain(np.eye(4), [se3(rot_y(w), [0.0, 0.0, 1.0])] * (n - 1))
    rows = kitti_segment_errors(gt, est)
    # d_i = i exactly, so d_{f+L} = d_f + L is not > it: l = f + L + 1, and the rotation error over the segment
    # is w (l - f) = w (L + 1). A segment exists when l <= n - 1.
    expected = [(f, L, w * (L + 1) / L) for f in range(0, n, 10) for L in SEGMENT_LENGTHS if f + L + 1 <= n - 1]
    assert rows[:, :2].tolist() == [[f, L] for f, L, _ in expected]
    np.testing.assert_allclose(rows[:, 3], [e[2] for e in expected], rtol=1e-9)
    r_rel = np.mean([e[2] for e in expected]) * DEG_PER_100M
    assert evaluate_sequence(gt, est).r_rel == pytest.approx(r_rel, rel=1e-9)
    assert r_rel == pytest.approx(w * DEG_PER_100M, rel=0.01)  # ~5.73 deg/100 m, a bit more from the +1 frame
    # Translation: over k = L + 1 frames the estimate moves sum_j rot_y(j w) e_z = (sum sin jw, 0, sum cos jw),
    # GT (0, 0, k); Err = (E_f^-1 E_l)^-1 (G_f^-1 G_l) has |t| = |t_gt - t_est| (the rotation does not change it).
    def t_err(L: float) -> float:
        j = np.arange(L + 1)
        return math.hypot(np.sin(j * w).sum(), (L + 1) - np.cos(j * w).sum()) / L

    np.testing.assert_allclose(rows[:, 2], [t_err(L) for _, L, _ in expected], rtol=1e-9)


def test_different_lengths_refused():
    gt = straight(20, 1.0)
    with pytest.raises(DvloInputError, match="20") as e:
        kitti_segment_errors(gt, gt[:19], est_path="runs/x/07.txt")
    assert "07.txt" in str(e.value) and "same length" in str(e.value)


def test_short_path_has_no_segments():
    gt = straight(50, 1.0)  # 49 m
    m = evaluate_sequence(gt, gt)
    assert m.segments == 0 and m.t_rel is None and m.r_rel is None
    assert m.path_length == pytest.approx(49.0)


def test_mean_and_pooled_differ_and_match_direct_computation():
    a_gt = straight(31, 12.0, axis=0)  # 6 segments (see the hand-built case)
    a_est = a_gt.copy()
    a_est[:, :3, 3] *= 1.1
    b_gt = straight(25, 10.0)  # 3 segments
    rel = [se3(rot_y(2e-3), [0.0, 0.0, 13.0])] * 24  # 30 % too long and turning
    b_est = chain(np.eye(4), rel)
    c_gt = straight(30, 1.0)  # 29 m: no segments, left out of t_rel / r_rel
    metrics = evaluate_trajectories({"a": (a_gt, a_est), "b": (b_gt, b_est), "c": (c_gt, c_gt)})
    ea, eb = kitti_segment_errors(a_gt, a_est), kitti_segment_errors(b_gt, b_est)
    assert (len(ea), len(eb)) == (6, 3)
    seq = metrics["sequences"]
    assert seq["a"]["t_rel"] == pytest.approx(100 * np.mean([0.108, 0.102, 0.104, 0.108, 0.102, 0.108]), rel=1e-12)
    assert seq["b"]["t_rel"] == pytest.approx(100 * eb[:, 2].mean(), rel=1e-12)
    assert seq["c"]["t_rel"] is None and seq["c"]["segments"] == 0
    mean, pooled = metrics["mean"], metrics["pooled"]
    assert mean["t_rel"] == pytest.approx((seq["a"]["t_rel"] + seq["b"]["t_rel"]) / 2, rel=1e-12)
    assert mean["r_rel"] == pytest.approx((ea[:, 3].mean() + eb[:, 3].mean()) / 2 * DEG_PER_100M, rel=1e-12)
    assert pooled["t_rel"] == pytest.approx(100 * np.concatenate([ea[:, 2], eb[:, 2]]).mean(), rel=1e-12)
    assert pooled["r_rel"] == pytest.approx(np.concatenate([ea[:, 3], eb[:, 3]]).mean() * DEG_PER_100M, rel=1e-12)
    assert abs(mean["t_rel"] - pooled["t_rel"]) > 1.0  # b's 3 segments weigh more in the mean than pooled
    assert pooled["segments"] == 9
    assert mean["sequences_used"] == pooled["sequences_used"] == 2
    assert mean["sequences_total"] == pooled["sequences_total"] == 3
    # The other values average over all three sequences.
    assert mean["ate_rmse"] == pytest.approx(np.mean([seq[k]["ate_rmse"] for k in "abc"]), rel=1e-12)


def test_by_length_partitions_the_segments(gt00):
    est = gt00.copy()
    est[:, :3, 3] *= 1.01
    d = evaluate_sequence(gt00, est).to_dict()
    assert sum(v["segments"] for v in d["by_length"].values()) == d["segments"]
    assert list(d["by_length"]) == [f"{L:g}" for L in SEGMENT_LENGTHS]


# ---- ATE and RPE -----------------------------------------------------------------------------------------------


def test_ate_rigidly_moved_trajectory(gt00):
    T = se3(rot_z(0.3) @ rot_x(-0.2), [5.0, -3.0, 40.0])
    est = T @ gt00  # the whole trajectory in another world frame
    assert ate_rmse(gt00, est, align=True) < 1e-8
    assert ate_rmse(gt00, est, align=False) > 10.0


def test_ate_known_offset_and_alignment_never_hurts(gt00):
    est = gt00.copy()
    est[:, :3, 3] += [1.0, 2.0, 2.0]
    assert ate_rmse(gt00, est, align=False) == pytest.approx(3.0, rel=1e-12)
    assert ate_rmse(gt00, est, align=True) < 1e-8
    rng = np.random.default_rng(1)
    noisy = gt00.copy()
    noisy[:, :3, 3] += rng.normal(0.0, 0.5, size=(len(gt00), 3))
    aligned, unaligned = ate_rmse(gt00, noisy), ate_rmse(gt00, noisy, align=False)
    assert aligned <= unaligned
    assert aligned == pytest.approx(0.5 * math.sqrt(3), rel=0.05)  # alignment cannot remove zero-mean noise


def test_rpe_hand_case():
    gt = straight(4, 1.0)
    dz, yaw = [0.1, 0.1, 0.4], [0.01, 0.01, 0.04]  # per-frame errors of the estimate's relative motions
    est = chain(np.eye(4), [se3(rot_y(a), [0.0, 0.0, 1.0 + e]) for e, a in zip(dz, yaw)])
    r = rpe_stats(gt, est)
    assert r.trans_mean == pytest.approx(0.2, rel=1e-9) and r.trans_median == pytest.approx(0.1, rel=1e-9)
    assert r.rot_mean == pytest.approx(math.degrees(0.02), rel=1e-9)
    assert r.rot_median == pytest.approx(math.degrees(0.01), rel=1e-9)


def test_rpe_axes_separates_a_bias_from_noise(gt00):
    """A fixed error E applied to every relative motion of a real trajectory is all bias: its translation and
    rotation vector come back as the per-axis means, with zero spread; alternating ±E is all spread, zero mean."""
    from dvlo.metrics.trajectory import rotation_vectors, rpe_axes

    gt = gt00[:200]
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]  # [n-1, 4, 4]
    E = se3(rot_z(math.radians(0.15)) @ rot_y(math.radians(-0.05)), [0.01, -0.02, 0.25])  # roll, yaw, speed
    biased = rpe_axes(gt, chain(gt[0], rel @ E))
    np.testing.assert_allclose(biased["t_mean"], [0.01, -0.02, 0.25], atol=1e-9)
    np.testing.assert_allclose(biased["r_mean_deg"], np.degrees(rotation_vectors(E[:3, :3])), atol=1e-9)
    np.testing.assert_allclose(biased["t_std"] + biased["r_std_deg"], 0.0, atol=1e-9)
    # small-angle check of the rotation vector itself: about z by 0.15°, about y by −0.05°
    np.testing.assert_allclose(np.degrees(rotation_vectors(E[:3, :3])), [0.0, -0.05, 0.15], atol=1e-4)
    signs = np.where(np.arange(len(rel)) % 2 == 0, 1, -1)
    noisy = rpe_axes(gt, chain(gt[0], [T @ (E if s > 0 else np.linalg.inv(E)) for T, s in zip(rel, signs)]))
    assert abs(noisy["t_mean"][2]) < 0.01 and noisy["t_std"][2] == pytest.approx(0.25, rel=1e-2)
    np.testing.assert_allclose(rotation_vectors(np.eye(3)), 0.0)


def test_rpe_axes_gain_measures_how_much_of_the_motion_is_followed(gt00):
    """Relative motions of a real trajectory with their yaw scaled by 0.67 and their forward step by 0.8 come back
    as gains 0.67 and 0.8 (the other axes 1); an axis whose true motion never varies has no gain (None)."""
    from dvlo.metrics.trajectory import relative_motions, rotation_vectors, rpe_axes

    gt = gt00[:400]  # turns and speed changes
    rel = relative_motions(gt)  # [n-1, 4, 4]
    rv = rotation_vectors(rel[:, :3, :3])  # [n-1, 3] rad
    est_rel = []
    for T, yaw in zip(rel, rv[:, 1]):
        # KITTI's rotations are nearly pure yaw, so rot_y(−0.33·yaw)·R leaves 0.67 of the yaw and the rest as it was
        E = T.copy()
        E[:3, :3] = rot_y(-0.33 * yaw) @ T[:3, :3]
        E[2, 3] *= 0.8
        est_rel.append(E)
    axes = rpe_axes(gt, chain(gt[0], est_rel))
    assert axes["r_gain"][1] == pytest.approx(0.67, abs=0.01)
    assert axes["t_gain"][2] == pytest.approx(0.8, abs=1e-9)
    assert axes["t_gain"][0] == pytest.approx(1.0, abs=1e-9)
    straight = chain(np.eye(4), [se3(np.eye(3), [0.0, 0.0, 1.0])] * 20)  # constant speed, no turn
    flat = rpe_axes(straight, chain(np.eye(4), [se3(np.eye(3), [0.0, 0.0, 0.9])] * 20))
    assert flat["t_gain"] == [None, None, None] and flat["r_gain"] == [None, None, None]


def test_agrees_with_kiss_icp_devkit_port(gt00):
    # KISS-ICP ships a C++ port of the devkit (float results; its rotation uses pi ~ 3.14 and deg/m) and an
    # Eigen::umeyama ATE: an independent implementation to agree with.
    from kiss_icp.metrics import absolute_trajectory_error, sequence_error

    rel = np.linalg.inv(gt00[:-1]) @ gt00[1:]  # [n-1, 4, 4]
    rel = se3(rot_y(5e-5)) @ rel
    rel[:, :3, 3] *= 1.004
    est = chain(gt00[0], rel)
    m = evaluate_sequence(gt00, est)
    t_kiss, r_kiss = sequence_error(gt00, est)
    assert m.t_rel == pytest.approx(t_kiss, rel=1e-6)
    assert m.r_rel == pytest.approx(r_kiss * 100 * 3.14 / math.pi, rel=1e-6)
    assert m.ate_rmse == pytest.approx(absolute_trajectory_error(gt00, est)[1], rel=1e-6)
