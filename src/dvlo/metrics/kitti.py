"""The KITTI odometry segment metric (t_rel, r_rel), as the devkit's `evaluate_odometry.cpp` computes it.

Implemented exactly as spec/evaluation.md "KITTI segment metric" says, in float64. The numbered comments below are
the spec's steps. No matplotlib here: plots live in `dvlo.viz`.
"""

from __future__ import annotations

import numpy as np

from dvlo.errors import DvloInputError
from dvlo.trajectory import check_rotations

# Spec step 2: first frames every 10 frames, segment lengths 100..800 m.
STEP_SIZE = 10
SEGMENT_LENGTHS = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)

# Columns of the [S, 4] array that `kitti_segment_errors` returns.
COL_FIRST, COL_LENGTH, COL_T_ERR, COL_R_ERR = 0, 1, 2, 3


def no_segments_note(path_length: float) -> str:
    """What a table or plot says instead of t_rel / r_rel for a path without any devkit segment."""
    if path_length < SEGMENT_LENGTHS[0]:
        return f"no segments (path {path_length:.1f} m < {SEGMENT_LENGTHS[0]:g} m)"
    return f"no segments (path {path_length:.1f} m)"


def check_pair(
    gt: np.ndarray, est: np.ndarray, est_path=None, gt_path=None
) -> tuple[np.ndarray, np.ndarray]:
    """Both trajectories as float64 [n, 4, 4]; refuse different lengths (spec: "refuse otherwise").

    Also refuses poses whose 3x3 part is not (nearly) a rotation: the metric inverts every pose, and a singular or
    mirrored matrix means a broken file, not a large error.
    """
    gt = np.asarray(gt, dtype=np.float64)
    est = np.asarray(est, dtype=np.float64)
    for name, a, path in (("ground truth", gt, gt_path), ("estimate", est, est_path)):
        if a.ndim != 3 or a.shape[1:] != (4, 4):
            raise DvloInputError(path, f"{name} poses must be [n, 4, 4], got {list(a.shape)}")
        check_rotations(a, path, f"{name} pose")
    if len(gt) != len(est):
        raise DvloInputError(
            est_path, f"estimate has {len(est)} poses but the ground truth has {len(gt)}: they must be the same length"
        )
    return gt, est


def path_distances(gt: np.ndarray) -> np.ndarray:
    """Step 1: d_0 = 0, d_i = d_{i-1} + |t(G_i) - t(G_{i-1})|, from the ground truth only.  # [n]"""
    steps = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)  # [n-1]
    # np.cumsum adds sequentially, like the devkit's running sum.
    return np.concatenate([[0.0], np.cumsum(steps)])


def rotation_error(R_err: np.ndarray) -> np.ndarray:
    """acos(clamp((trace(R) - 1) / 2, -1, 1)) in radians, for [..., 3, 3] (or [..., 4, 4]) matrices."""
    tr = R_err[..., 0, 0] + R_err[..., 1, 1] + R_err[..., 2, 2]
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def segment_pairs(dist: np.ndarray, lengths=SEGMENT_LENGTHS, step: int = STEP_SIZE):
    """Step 2: every (first frame f, length L, last frame l) with l the first index where d_l > d_f + L.

    Ordered as the devkit loops: first frames outer, lengths inner. Returns three arrays  # [S]
    """
    n = len(dist)
    first = np.arange(0, n, step)  # [F]
    lengths = np.asarray(lengths, dtype=np.float64)  # [K]
    f = np.repeat(first, len(lengths))  # [F*K]
    L = np.tile(lengths, len(first))  # [F*K]
    # d is non-decreasing, so searchsorted(side="right") is the first index with d_l > d_f + L; n means none.
    last = np.searchsorted(dist, dist[f] + L, side="right")  # [F*K]
    keep = last < n
    return f[keep], L[keep], last[keep]


def kitti_segment_errors(gt: np.ndarray, est: np.ndarray, est_path=None) -> np.ndarray:
    """All segment errors of one sequence -> [S, 4] rows (first_frame, length L [m], t_err [1], r_err [rad/m]).

    Step 3: Err = (E_f^-1 E_l)^-1 (G_f^-1 G_l); t_err = |t(Err)| / L, r_err = angle(Err) / L, both divided by the
    nominal L. Inverses are general 4x4 inverses, as the devkit's: KITTI's 6-digit poses are not exactly
    orthonormal, and a rigid inverse (R^T) would then not give 0 for identical inputs.
    """
    gt, est = check_pair(gt, est, est_path)
    f, L, l = segment_pairs(path_distances(gt))
    if len(f) == 0:
        return np.zeros((0, 4), dtype=np.float64)
    delta_gt = np.linalg.inv(gt[f]) @ gt[l]  # [S, 4, 4]
    delta_est = np.linalg.inv(est[f]) @ est[l]  # [S, 4, 4]
    err = np.linalg.inv(delta_est) @ delta_gt  # [S, 4, 4]
    t_err = np.linalg.norm(err[:, :3, 3], axis=1) / L  # [S]
    r_err = rotation_error(err[:, :3, :3]) / L  # [S]
    return np.stack([f.astype(np.float64), L, t_err, r_err], axis=1)  # [S, 4]


def t_rel_percent(errors: np.ndarray) -> float | None:
    """Step 4: 100 * mean(t_err) over the given segments, in %; None without segments (never NaN)."""
    return None if len(errors) == 0 else float(100.0 * np.mean(errors[:, COL_T_ERR]))


def r_rel_deg_per_100m(errors: np.ndarray) -> float | None:
    """Step 4: mean(r_err) * 180/pi * 100, in deg/100 m; None without segments (never NaN)."""
    return None if len(errors) == 0 else float(np.mean(errors[:, COL_R_ERR]) * 180.0 / np.pi * 100.0)


def errors_by_length(errors: np.ndarray) -> dict[float, dict[str, float | int]]:
    """Mean errors per segment length, as the devkit's `*_tl.txt` plots: {L: {segments, t_rel %, r_rel deg/100m}}.

    Only lengths that have at least one segment appear.
    """
    out: dict[float, dict[str, float | int]] = {}
    for L in SEGMENT_LENGTHS:
        sel = errors[errors[:, COL_LENGTH] == L]  # [S_L, 4]
        if len(sel):
            out[L] = {"segments": int(len(sel)), "t_rel": t_rel_percent(sel), "r_rel": r_rel_deg_per_100m(sel)}
    return out
